"""Occlusion is real and labels are sane, measured from what the generator records
(docs/generator.md §7).

Small trials (30 frames, coarse camera, few background cars) so the file runs in seconds; the
LiDAR keeps the generator's default 32 × 256 rays since hit counts are what is measured.
"""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.sensors import CameraSpec
from mmcd_data.sim.simulate import simulate


def _trials(scenario: str, accident: bool, n: int = 2):
    cfg = GenerateConfig(
        out="unused",
        scenarios=(scenario,),
        trials=n,
        frames=30,
        background=6,
        camera=CameraSpec(64, 48),
        accident=accident,
        progress=False,
    )
    return [simulate(spec) for spec in trial_specs(cfg)]


@pytest.fixture(scope="module", params=schema.GROUND_SCENARIOS)
def accident_trials(request):
    return request.param, _trials(request.param, accident=True)


def _brake_frames(trials):
    return [f for t in trials for f in t.frames if f.action["brake"]]


def test_collaborators_see_the_hazard_the_ego_cannot(accident_trials):
    scenario, trials = accident_trials
    brakes = _brake_frames(trials)
    assert len(brakes) >= 8, f"{scenario}: too few brake frames to judge ({len(brakes)})"
    outseen, unseen = 0, 0
    for f in brakes:
        counts = f.hazard["agents"]
        assert f.hazard["actor"] == f.action["cause"] is not None
        ego = counts[schema.EGO]["lidar_returns"]
        best_other = max(c["lidar_returns"] for a, c in counts.items() if a != schema.EGO)
        outseen += best_other > ego
        unseen += ego == 0 and counts[schema.EGO]["pixels"] == 0
    assert outseen / len(brakes) > 0.6, (
        f"{scenario}: a collaborator sees more in only {outseen}/{len(brakes)}"
    )
    assert unseen / len(brakes) >= 0.3, f"{scenario}: ego blind in only {unseen}/{len(brakes)}"


def test_label_is_the_recorded_action_and_the_motion(accident_trials):
    scenario, trials = accident_trials
    for t in trials:
        speeds = [f.action["speed"] for f in t.frames]
        for f, v_next in zip(t.frames, speeds[1:]):
            a = f.action
            assert a["brake"] == int(a["brake_raw"] >= schema.DEFAULT_BRAKE_THRESHOLD)
            assert a["speed"] == pytest.approx(f.agents[schema.EGO].speed)
            if a["brake"]:  # braking: the ego slows (or stays stopped), never speeds up
                assert v_next <= a["speed"] + 1e-9 and a["throttle"] == 0.0
        assert any(f.action["brake"] for f in t.frames), (
            f"{t.info.trial_id}: accident-prone without a brake"
        )


@pytest.mark.parametrize("scenario", schema.GROUND_SCENARIOS)
def test_normal_trials_rarely_brake(scenario):
    trials = _trials(scenario, accident=False, n=2)
    frames = [f for t in trials for f in t.frames]
    share = np.mean([f.action["brake"] for f in frames])
    assert share <= 0.1, f"{scenario}: normal trials brake in {share:.0%} of frames"
    assert all(f.hazard["actor"] is None for f in frames if not f.action["brake"])


def test_collaborators_are_within_range_and_named():
    for scenario in ("overtaking", "aerial_red_light"):
        (trial,) = _trials(scenario, accident=True, n=1)
        for f in trial.frames:
            ego = f.agents[schema.EGO].pose[:3, 3]
            for name, a in f.agents.items():
                assert schema.is_agent(name)
                assert np.linalg.norm(a.pose[:3, 3] - ego) <= trial.info.comm_range_m
        names = set(trial.agents)
        if scenario.startswith("aerial_"):
            assert names == {schema.EGO, "cav1", "uav1"}
            uav_z = trial.frames[0].agents["uav1"].pose[2, 3]
            assert 22.0 - 2.5 <= uav_z <= 30.0 + 2.5  # station height and its drift
        else:
            assert 2 <= len(names) <= 1 + schema.MAX_GROUND_COLLABORATORS
