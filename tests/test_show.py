"""`mmcd-data show`: a contact sheet of the expected size, one-line errors for bad input."""

from __future__ import annotations

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from cli.data import app
from mmcd_data.mcap_io import read_recording, write_trial
from mmcd_data.show import SHEET_SIZE_PX, ShowConfig, default_frame, frame_times, render_sheet, run
from synthetic_trial import make_trial


def test_sheet_renders_at_the_expected_size(tmp_path):
    trial = make_trial(n_frames=4, brake_frames=(2,))
    trial.frames[1].hazard["position"] = [0.0, 0.0, 0.0]
    write_trial(trial, tmp_path / "t.mcap")
    out = run(ShowConfig(str(tmp_path / "t.mcap"), str(tmp_path / "sheet.png")))
    img = Image.open(out)
    assert img.size == SHEET_SIZE_PX
    pixels = np.asarray(img.convert("RGB"))
    assert pixels.std() > 10  # something was drawn
    rec = read_recording(tmp_path / "t.mcap")
    assert default_frame(rec, frame_times(rec)) == 2  # the first brake frame
    assert render_sheet(rec, 1)[:8] == b"\x89PNG\r\n\x1a\n"


def test_default_frame_is_the_middle_without_braking(tmp_path):
    write_trial(make_trial(n_frames=5, brake_frames=()), tmp_path / "t.mcap")
    rec = read_recording(tmp_path / "t.mcap")
    assert default_frame(rec, frame_times(rec)) == 2


def test_cli_writes_the_sheet_and_refuses_bad_input(tmp_path):
    write_trial(make_trial(), tmp_path / "t.mcap")
    runner = CliRunner()
    ok = runner.invoke(app, ["show", str(tmp_path / "t.mcap"), "--out", str(tmp_path / "s.png"), "--frame", "0"])
    assert ok.exit_code == 0 and (tmp_path / "s.png").exists()
    for args, needle in (([str(tmp_path / "absent.mcap")], "absent.mcap"),
                         ([str(tmp_path / "t.mcap"), "--frame", "9"], "out of range")):
        res = runner.invoke(app, ["show", *args, "--out", str(tmp_path / "x.png")])
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        assert res.exit_code == 2 and len(lines) == 1 and needle in lines[0] and lines[0].startswith("error:")
    assert not (tmp_path / "x.png").exists()
