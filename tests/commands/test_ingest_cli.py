"""The `mmcd-data ingest` command line: thin over ingest.run, one-line errors."""

import json

from support.synthetic_trial import make_trial
from typer.testing import CliRunner

from cli.data import app
from mmcd_data import schema
from mmcd_data.mcap.trial_io import write_trial


def test_cli_ingest_writes_dataset_and_saves_config(tmp_path):
    write_trial(make_trial(n_frames=3, n_points=100), tmp_path / "t.mcap")
    res = CliRunner().invoke(
        app,
        [
            "ingest",
            str(tmp_path / "t.mcap"),
            "--out",
            str(tmp_path / "ds"),
            "--max-points",
            "50",
            "--comm-range",
            "80",
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "1 trials" in res.output and "3 samples" in res.output
    config = json.loads((tmp_path / "ds" / schema.RESOLVED_CONFIG).read_text())
    assert config["sync"]["max_points"] == 50 and config["sync"]["comm_range_m"] == 80.0


def test_cli_ingest_missing_source_is_one_line_error(tmp_path):
    res = CliRunner().invoke(
        app, ["ingest", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "ds"), "--no-progress"]
    )
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "nope.mcap" in lines[0]
    assert not (tmp_path / "ds").exists()


def test_cli_ingest_rejects_bad_numbers(tmp_path):
    res = CliRunner().invoke(
        app, ["ingest", str(tmp_path), "--out", str(tmp_path / "ds"), "--comm-range", "-1"]
    )
    assert res.exit_code == 2 and "comm-range" in res.output


def test_cli_require_refuses_a_trial_without_the_modality(tmp_path):
    t = make_trial(n_frames=3)
    for f in t.frames:
        f.agents["ego"].rgb_jpeg = None
    write_trial(t, tmp_path / "t.mcap")
    write_trial(make_trial(n_frames=3, trial_id="overtaking-0001"), tmp_path / "u.mcap")
    res = CliRunner().invoke(
        app,
        [
            "ingest",
            str(tmp_path / "t.mcap"),
            str(tmp_path / "u.mcap"),
            "--out",
            str(tmp_path / "ds"),
            "--require",
            "rgb,lidar",
            "--no-progress",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "1 trials" in res.output
    (q,) = [
        json.loads(line) for line in (tmp_path / "ds" / schema.QUARANTINE).read_text().splitlines()
    ]
    assert q["path"] == str(tmp_path / "t.mcap") and "--require names ego.rgb" in q["problem"]
    res = CliRunner().invoke(
        app,
        [
            "ingest",
            str(tmp_path / "u.mcap"),
            "--out",
            str(tmp_path / "x"),
            "--require",
            "sonar",
            "--no-progress",
        ],
    )
    assert (
        res.exit_code == 2 and "--require 'sonar'" in res.output and not (tmp_path / "x").exists()
    )
