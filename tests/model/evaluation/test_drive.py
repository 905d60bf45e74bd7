"""`mmcd-model drive` (docs/model.md §12): reference policies drive fresh episodes of the built-in
simulator through the command line; the rates, their Wilson intervals, latency, recording and
determinism. Sensors are rendered only where a test records or a policy reads them, at a tiny
size, so the whole file runs in seconds."""

from __future__ import annotations

import hashlib
import json
import math
import sys
import types
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.errors import USAGE
from cli.model import app
from mmcd_data import schema
from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.report.metrics import wilson_interval
from mmcd_data.sim.episode import EXPERT_BRAKE
from mmcd_data.sim.policies import Expert
from mmcd_model.evaluation import drive as drive_module
from mmcd_model.evaluation.drive import DRIVE_SEED, DriveConfig
from mmcd_model.evaluation.drive_policies import failure_label, short_labels
from mmcd_model.evaluation.drive_report import DRIVE_JSON, DRIVE_MD, DRIVE_PNG

REFERENCE = ("--policy", "expert", "--policy", "never-brake", "--policy", "always-brake")
TINY = (
    *("--background", "4", "--image-size", "32x24"),
    *("--lidar-channels", "8", "--lidar-azimuths", "32"),
)


def drive(tmp_path: Path, *args: str, name: str = "out"):
    out = tmp_path / name
    res = CliRunner().invoke(app, ["drive", "--out", str(out), "--no-progress", *args])
    assert res.exit_code == 0, res.output
    return out, json.loads((out / DRIVE_JSON).read_text()), res.output


def episodes_of(result: dict, label: str) -> list[dict]:
    return [e for e in result["episodes"] if e["policy"] == label]


def test_wilson_interval_known_values():
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((1 - 0.2775, 1.0), abs=1e-4)
    assert wilson_interval(1, 1)[1] == 1.0 and wilson_interval(1, 1)[0] == pytest.approx(
        0.2065, 1e-3
    )
    assert all(math.isnan(v) for v in wilson_interval(0, 0))  # no rate measured
    with pytest.raises(ValueError, match="0 ≤ k ≤ n"):
        wilson_interval(3, 2)


def test_checkpoints_are_labelled_by_the_parts_that_tell_them_apart():
    runs = ("/w/runs/cpu/C/best.pt", "/w/runs/cpu/D/best.pt", "/w/other/C/best.pt")
    assert short_labels(runs) == {
        "/w/runs/cpu/C/best.pt": "cpu/C/best.pt",
        "/w/runs/cpu/D/best.pt": "D/best.pt",
        "/w/other/C/best.pt": "other/C/best.pt",
    }
    assert short_labels(("best.pt",)) == {"best.pt": "best.pt"}


def test_a_failure_and_a_fallback_are_in_the_label():
    assert failure_label(None, None) == ""
    assert failure_label(("all", None, None, 0), None) == "+lidar-off(all)"
    assert failure_label(("ego", 1.0, 0.25, 0), "r/D/best.pt") == (
        "+lidar-off(ego from 1 s p 0.25)+fallback(D/best.pt)"
    )


def test_reference_policies_through_the_cli(tmp_path):
    """The expert clears every trial; never braking collides in every accident-prone trial and
    clears every normal one; always braking runs out of time. Fresh trials, the seed said."""
    out, result, output = drive(tmp_path, *REFERENCE, "--trials", "2")
    assert result["seed"] == DRIVE_SEED != 0 and f"seed {DRIVE_SEED}" in output
    assert (out / DRIVE_MD).read_text() in output and (out / DRIVE_PNG).stat().st_size > 0
    assert [p["label"] for p in result["policies"]] == ["expert", "never-brake", "always-brake"]
    assert len(result["episodes"]) == 3 * 3 * 2  # policies × scenarios × trials
    for e in episodes_of(result, "expert"):
        assert e["outcome"] == "success" and e["collided_actor"] is None
        assert e["time_to_clear_ratio"] == 1.0
    for e in episodes_of(result, "never-brake"):
        assert e["outcome"] == ("collision" if e["accident"] else "success"), e
        assert e["accident"] == (e["index"] % 2 == 1)
    assert {e["outcome"] for e in episodes_of(result, "always-brake")} == {"timeout"}
    aggregates = result["aggregates"]
    assert set(aggregates["expert"]) == {*schema.GROUND_SCENARIOS, "all"}
    reckless = aggregates["never-brake"]["all"]
    assert reckless["accident"]["collision"] == {
        "k": 3,
        "n": 3,
        "rate": 1.0,
        "low": pytest.approx(wilson_interval(3, 3)[0]),
        "high": 1.0,
    }
    assert reckless["normal"]["success"]["rate"] == 1.0
    assert reckless["all"]["collision"]["rate"] == 0.5
    assert reckless["accident"]["min_gap_m"] == {"n": 3, "mean": 0.0, "min": 0.0}
    expert = aggregates["expert"]["all"]
    assert (
        expert["all"]["time_to_clear"]["ratio"] == 1.0 and expert["normal"]["min_gap_m"]["n"] == 0
    )
    assert expert["accident"]["min_gap_m"]["min"] > 0
    stuck = aggregates["always-brake"]["all"]["all"]
    assert stuck["timeout"]["rate"] == 1.0 and stuck["brake_share"] == 1.0
    assert stuck["time_to_clear"] == {"n": 0, "mean_s": None, "expert_mean_s": None, "ratio": None}


def test_same_seed_same_drive_json_whatever_the_workers(tmp_path):
    args = ("--policy", "never-brake", "--policy", "expert", "--scenario", "red_light")
    args += ("--trials", "2", *TINY)
    a, _, _ = drive(tmp_path, *args, name="a")
    b, _, _ = drive(tmp_path, *args, "--workers", "2", name="b")
    assert (a / DRIVE_JSON).read_bytes() == (b / DRIVE_JSON).read_bytes()
    c, other, _ = drive(tmp_path, *args, "--seed", "1001", name="c")
    assert other["seed"] == 1001 and (c / DRIVE_JSON).read_bytes() != (a / DRIVE_JSON).read_bytes()


def test_latency_delays_every_decision_by_k_frames_and_record_writes_trials(tmp_path):
    """Recorded with a latency of k frames, the action's brake is the expert's decision k frames
    earlier (the expert recorded beside it decides on the same frames, with its own hysteresis, as
    the delayed one does) and always braking drives its first k frames; the episodes are the
    same recorded or not."""
    k = 3
    args = ("--policy", "expert", "--policy", "always-brake", "--latency-frames", str(k))
    args += ("--scenario", "red_light", "--trials", "2", *TINY)
    out, result, _ = drive(tmp_path, *args, "--record", name="recorded")
    assert [p["label"] for p in result["policies"]] == [
        f"expert+latency{k}",
        f"always-brake+latency{k}",
    ]
    for e in result["episodes"]:
        rec = read_recording(out / e["recording"])
        assert rec.info.trial_id == schema.trial_id(e["scenario"], e["index"])
        assert rec.info.seed == DRIVE_SEED and len(rec.actions) == e["frame"]  # decided frames
        assert len(rec.lidar[schema.EGO]) == e["frame"] and rec.images[schema.EGO]
        brake = [a.value["brake"] for a in rec.actions]
        expert = [a.value[EXPERT_BRAKE] for a in rec.actions]
        assert brake[:k] == [0] * k
        if e["policy"].startswith("expert"):
            assert brake[k:] == expert[:-k]
            assert any(expert) == e["accident"]  # it brakes for the hazard, only there
        else:
            assert brake[k:] == [1] * (len(brake) - k)
            assert e["brake_share"] == pytest.approx((len(brake) - k) / len(brake))
    plain, unrecorded, _ = drive(tmp_path, *args, name="plain")
    assert not (plain / drive_module.TRIALS_DIR).exists()
    for e in result["episodes"]:
        del e["recording"]
    assert result["episodes"] == unrecorded["episodes"]


def test_a_long_latency_changes_the_outcome(tmp_path):
    """Three seconds late (the expert's own look-ahead), braking comes too late at the red light."""
    args = ("--policy", "expert", "--scenario", "red_light", "--trials", "2", "--background", "4")
    _, prompt, _ = drive(tmp_path, *args, name="prompt")
    _, late, _ = drive(tmp_path, *args, "--latency-frames", "30", name="late")
    assert [e["outcome"] for e in prompt["episodes"]] == ["success", "success"]
    assert [e["outcome"] for e in late["episodes"]] == ["success", "collision"]  # normal, accident


class Watching(Expert):
    """A model policy stand-in: the expert's decisions, from a policy that reads the sensors."""

    needs_sensors = True

    def __init__(self, name: str):
        super().__init__()
        self.name, self.views = name, 0

    def decide(self, obs):
        assert obs.agents and schema.EGO in obs.agents  # rendered, because it asked
        self.views += 1
        return super().decide(obs)


def test_a_checkpoint_policy_gets_its_options_and_the_sensors(tmp_path, monkeypatch):
    """`--ckpt` goes through `online.load_model_policy` with the device, the LiDAR failure and
    the fallback (here a stand-in module, so the test does not depend on a trained model)."""
    calls = []

    class LidarFailure:
        def __init__(self, agents, from_s, probability, seed=0):
            self.args = (agents, from_s, probability, seed)

    def load_model_policy(ckpt, *, device="cpu", lidar_failure=None, fallback=None):
        calls.append((ckpt, device, lidar_failure.args, fallback))
        return Watching(f"model {ckpt.name}")

    online = types.ModuleType("mmcd_model.evaluation.online")
    online.LidarFailure, online.load_model_policy = LidarFailure, load_model_policy
    monkeypatch.setitem(sys.modules, online.__name__, online)
    ckpt, fallback = tmp_path / "best.pt", tmp_path / "student.pt"
    ckpt.write_bytes(b"weights")
    fallback.write_bytes(b"weights")
    _, result, _ = drive(
        tmp_path,
        *("--ckpt", str(ckpt), "--policy", "expert", "--device", "cpu"),
        *("--lidar-failure", "ego", "--lidar-failure-from-s", "1.5"),
        *("--fallback", str(fallback), "--scenario", "left_turn", "--trials", "2", *TINY),
    )
    assert calls == [(ckpt, "cpu", ("ego", 1.5, None, DRIVE_SEED), fallback)]  # loaded once
    model = result["policies"][1]
    assert model["ckpt"] == str(ckpt) and model["device"] == "cpu"
    # the parts of the path that tell it apart, and what it drove with
    fell_back = f"{fallback.parent.name}/{fallback.name}"
    assert model["label"] == (
        f"{ckpt.parent.name}/{ckpt.name}+lidar-off(ego from 1.5 s)+fallback({fell_back})"
    )
    assert model["ckpt_sha256"] == hashlib.sha256(b"weights").hexdigest()
    assert model["lidar_failure"] == {
        "agents": "ego",
        "from_s": 1.5,
        "probability": None,
        "seed": DRIVE_SEED,
    }
    by_policy = {
        p: [e["outcome"] for e in episodes_of(result, p)] for p in ("expert", model["label"])
    }
    assert by_policy["expert"] == by_policy[model["label"]] == ["success", "success"]


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ("--policy", "sometimes"),
            "unknown policy sometimes; expected one of expert, never-brake, always-brake "
            "(or a checkpoint with --ckpt)",
        ),
        ((), "name a policy to drive: --policy NAME or --ckpt CHECKPOINT"),
        (("--policy", "expert", "--policy", "expert"), "policy expert given twice"),
        (
            ("--policy", "expert", "--lidar-failure", "ego"),
            "--lidar-failure and --fallback change a model policy's input: give --ckpt",
        ),
        (("--ckpt", "nope.pt"), "nope.pt: no such checkpoint file"),
        (("--policy", "expert", "--scenario", "roundabout"), "unknown scenario roundabout"),
        (("--policy", "expert", "--trials", "0"), "--trials must be at least 1, got 0"),
    ],
)
def test_bad_requests_are_one_line_and_exit_2(tmp_path, args, message):
    res = CliRunner().invoke(app, ["drive", "--out", str(tmp_path / "o"), *args])
    assert res.exit_code == USAGE, res.output
    assert res.output.strip().splitlines()[0].startswith(f"error: {message}"), res.output
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_without_options_drive_is_drive_configs_defaults(monkeypatch, tmp_path):
    seen = {}

    def fake_run(cfg):
        seen["cfg"] = cfg

    monkeypatch.setattr(drive_module, "run", fake_run)
    res = CliRunner().invoke(app, ["drive", "--out", str(tmp_path), "--policy", "expert"])
    assert res.exit_code == 0, res.output
    assert seen["cfg"] == DriveConfig(out=str(tmp_path), policies=("expert",))
    assert seen["cfg"].scenarios == schema.GROUND_SCENARIOS and seen["cfg"].seed == DRIVE_SEED


def test_an_untrained_checkpoint_drives_through_the_real_online_policy(tmp_path):
    """End to end, with `online.load_model_policy` itself: a Case D model, saved as fit saves one,
        drives a tiny episode from its live frames (tests/model/evaluation/test_online.py holds the
        policy to eval's
    decisions; here only the plumbing is checked)."""
    pytest.importorskip("mmcd_model.evaluation.online")
    import torch
    from support import model_fixtures as fx

    from mmcd_model.nets import checkpoint as ck
    from mmcd_model.nets.config import ModelConfig
    from mmcd_model.nets.model import build_model

    mcfg = ModelConfig.for_case(schema.case("D"), "test", **fx.TINY_MODEL)
    torch.manual_seed(0)
    ckpt = tmp_path / "D.pt"
    ck.save_checkpoint(
        ckpt,
        {
            "model": build_model(mcfg).state_dict(),
            "model_config": mcfg.to_dict(),
            "config": {"fit": {"family": "mmcd"}, "case": "D"},
            "epoch": 0,
            "step": 0,
        },
    )
    args = ("--ckpt", str(ckpt), "--device", "cpu", "--scenario", "red_light", "--trials", "1")
    _, result, _ = drive(tmp_path, *args, *TINY)
    (episode,) = result["episodes"]
    assert episode["policy"] == f"{ckpt.parent.name}/{ckpt.name}" and episode["outcome"] in (
        "success",
        "collision",
        "timeout",
    )
    assert result["policies"][0]["device"] == "cpu" and result["config"]["device"] == "cpu"


def test_a_recorded_expert_episode_is_the_trial_generate_records():
    """Frame for frame, the recording of the expert's episode is `simulate`'s trial (the same
    views, actions, hazard counts and boxes), its action with the watching expert's brake beside,
    which is the expert's own."""
    from mmcd_data.sim.episode import EpisodeOptions, episode_spec, record_episode
    from mmcd_data.sim.sensors import CameraSpec, LidarSpec
    from mmcd_data.sim.simulate import simulate

    frames = 10  # red_light-0001 (tiny) starts braking on frame 5
    tiny = dict(background=4, lidar=LidarSpec(channels=8, azimuths=32), camera=CameraSpec(32, 24))
    spec = episode_spec("red_light", 1, frames=frames, **tiny)
    episode, recorded = record_episode(spec, Expert(), EpisodeOptions(time_limit_s=1.0))
    generated = simulate(spec)
    assert episode.outcome == "timeout" and len(recorded.frames) == frames
    assert 0 < sum(f.action["brake"] for f in recorded.frames) < frames
    for mine, theirs in zip(recorded.frames, generated.frames, strict=True):
        assert mine.action.pop(EXPERT_BRAKE) == mine.action["brake"]
        assert (mine.index, mine.t_ns, mine.action) == (theirs.index, theirs.t_ns, theirs.action)
        assert (mine.hazard, mine.actors) == (theirs.hazard, theirs.actors)
        assert {a: v.rgb_jpeg for a, v in mine.agents.items()} == {
            a: v.rgb_jpeg for a, v in theirs.agents.items()
        }
    assert recorded.cameras == generated.cameras and recorded.info.origin.endswith("of expert")
