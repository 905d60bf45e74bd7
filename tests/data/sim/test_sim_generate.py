"""`mmcd-data generate`: reproducible bytes, bad arguments, interrupted runs (docs/generator.md
§8)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.data import app
from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.sim import generate as gen
from mmcd_data.sim.generate import GenerateConfig, accident_prone, parse_scenarios, run
from mmcd_data.sim.sensors import CameraSpec, LidarSpec


def _cfg(out: Path, **kw) -> GenerateConfig:
    base = dict(
        out=out,
        scenarios=("red_light", "aerial_overtaking"),
        trials=2,
        frames=4,
        background=4,
        lidar=LidarSpec(channels=16, azimuths=64),
        camera=CameraSpec(48, 36),
        workers=1,
        progress=False,
    )
    return GenerateConfig(**{**base, **kw})


def _digests(folder: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.mcap"))
    }


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    run(_cfg(tmp_path / "a"))
    run(_cfg(tmp_path / "b", workers=2))
    a, b = _digests(tmp_path / "a"), _digests(tmp_path / "b")
    assert len(a) == 4 and a == b
    rec = read_recording(tmp_path / "a" / "red_light-0000.mcap")
    assert rec.info.source == "mmcd-sim" and rec.info.seed == 0 and rec.info.scenario == "red_light"
    assert rec.hazard and len(rec.actions) == 4


def test_different_seeds_differ(tmp_path):
    run(_cfg(tmp_path / "a", scenarios=("left_turn",), trials=1))
    run(_cfg(tmp_path / "b", scenarios=("left_turn",), trials=1, seed=1))
    ra = read_recording(tmp_path / "a" / "left_turn-0000.mcap")
    rb = read_recording(tmp_path / "b" / "left_turn-0000.mcap")
    assert _digests(tmp_path / "a") != _digests(tmp_path / "b")
    assert not np.allclose(ra.poses[schema.EGO][0].value, rb.poses[schema.EGO][0].value)
    assert ra.images[schema.EGO][0].value != rb.images[schema.EGO][0].value


def test_scenario_names_and_accident_mix():
    assert parse_scenarios("all") == schema.GROUND_SCENARIOS
    assert parse_scenarios("aerial") == schema.AERIAL_SCENARIOS
    assert parse_scenarios("red_light,all") == ("red_light", "overtaking", "left_turn")
    assert sum(accident_prone(i, 0.5) for i in range(24)) == 12
    assert sum(accident_prone(i, 0.25) for i in range(12)) == 3
    with pytest.raises(UserError, match="unknown scenario nope"):
        GenerateConfig(out=Path("x"), scenarios=("nope",))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenario", "nope"], "unknown scenario"),
        (["--trials", "0"], "--trials must be at least 1"),
        (["--image-size", "big"], "--image-size"),
    ],
)
def test_bad_arguments_one_line_error(tmp_path, args, message):
    result = CliRunner().invoke(app, ["generate", "--out", str(tmp_path / "o"), *args])
    assert result.exit_code == 2
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0]


def test_unwritable_output_one_line_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = CliRunner().invoke(
        app, ["generate", "--out", str(blocker), "--trials", "1", "--frames", "1"]
    )
    assert result.exit_code == 2
    assert result.output.strip().count("\n") == 0 and "not a folder" in result.output
    # /proc refuses new folders even to root, unlike a chmod-ed folder
    with pytest.raises(UserError, match="cannot create output folder"):
        run(_cfg(Path("/proc/mmcd-generate-test")))


@pytest.mark.parametrize("error", [RuntimeError("boom"), KeyboardInterrupt()])
def test_interrupted_run_leaves_only_complete_files(tmp_path, monkeypatch, error):
    """The second trial fails halfway through its write: no part of it is kept. A failing trial is
    reported by its id once the others have landed; an interrupt stops the run there."""
    real_simulate = gen.simulate
    calls = []

    def simulate_then_break(spec):
        trial = real_simulate(spec)
        calls.append(spec.index)
        if len(calls) == 2:  # a frame that cannot be encoded, after others were written
            trial.frames[-1].agents[schema.EGO].lidar = "not an array"
        return trial

    monkeypatch.setattr(gen, "simulate", simulate_then_break)
    monkeypatch.setattr(gen, "write_trial", _raising_writer(error))
    with pytest.raises(
        KeyboardInterrupt if isinstance(error, KeyboardInterrupt) else UserError
    ) as e:
        run(_cfg(tmp_path, scenarios=("overtaking",), trials=3))
    files = sorted(
        p.name for p in tmp_path.iterdir() if not p.name.startswith(schema.RESOLVED_CONFIG)
    )
    if isinstance(error, KeyboardInterrupt):
        assert files == ["overtaking-0000.mcap"]
    else:
        assert str(e.value).startswith(
            "1 of 3 trials failed"
        ) and "overtaking-0001 (RuntimeError: boom)" in str(e.value)
        assert files == ["overtaking-0000.mcap", "overtaking-0002.mcap"]
    assert len(read_recording(tmp_path / files[0]).actions) == 4


def _raising_writer(error):
    from mmcd_data.mcap.trial_io import write_trial

    def write(trial, path):
        try:
            write_trial(trial, path)
        except Exception:
            raise error from None

    return write
