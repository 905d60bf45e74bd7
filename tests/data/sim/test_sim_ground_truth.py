"""Ground-truth actor boxes: recorded per frame, every actor there, and the hazard's box holds
every LiDAR return the generator cast on it (what a consumer's point-in-box count relies on)."""

from __future__ import annotations

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.sim import sensors
from mmcd_data.sim import simulate as sim
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.sensors import CameraSpec


def _in_box(points_world: np.ndarray, box: dict) -> np.ndarray:
    c, s = np.cos(box["yaw"]), np.sin(box["yaw"])
    d = points_world[:, :3] - np.asarray(box["center"])
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    return np.all(np.abs(local) <= np.asarray(box["size"]) / 2, axis=1)


@pytest.mark.parametrize("scenario", ["left_turn", "aerial_overtaking"])
def test_hazard_box_contains_every_hazard_return(monkeypatch, scenario):
    casts = []  # per lidar_points call: (points in the sensor frame, actor of each return)
    real = sensors.lidar_points

    def recording(*args, **kwargs):
        points, actor = real(*args, **kwargs)
        casts.append((points, actor))
        return points, actor

    monkeypatch.setattr(sensors, "lidar_points", recording)
    cfg = GenerateConfig(
        out="unused",
        scenarios=(scenario,),
        trials=1,
        frames=30,
        background=4,
        camera=CameraSpec(48, 36),
        accident=True,
        progress=False,
    )
    trial = sim.simulate(trial_specs(cfg)[0])
    calls = iter(casts)
    checked = 0
    for f in trial.frames:
        ids = [a["id"] for a in f.actors["actors"]]
        assert len(ids) == len(set(ids)) and f.actors["hazard"] == f.hazard["actor"]
        box = next((a for a in f.actors["actors"] if a["id"] == f.actors["hazard"]), None)
        for name in sorted(f.agents, key=schema.agent_sort_key):  # the order _sense casts them in
            points, actor = next(calls)
            assert np.array_equal(points, f.agents[name].lidar)
            if box is None:
                continue
            on_hazard = actor == f.actors["hazard"]
            assert int(on_hazard.sum()) == f.hazard["agents"][name]["lidar_returns"]
            world = (
                f.agents[name].pose
                @ trial.lidar_mounts[name]
                @ np.c_[points[on_hazard, :3], np.ones(int(on_hazard.sum()))].T
            ).T
            assert _in_box(world, box).all(), (
                f"frame {f.index}, {name}: a hazard return outside its box"
            )
            checked += int(on_hazard.sum())
    assert checked > 200  # the test saw real hits, not an empty trial


def test_boxes_follow_the_actors():
    cfg = GenerateConfig(
        out="unused",
        scenarios=("overtaking",),
        trials=2,
        frames=6,
        background=3,
        camera=CameraSpec(32, 24),
        accident=True,
        progress=False,
    )
    trial = sim.simulate(trial_specs(cfg)[1])
    dt = 1 / trial.info.rate_hz
    for a, b in zip(trial.frames, trial.frames[1:]):
        by_id = {x["id"]: x for x in b.actors["actors"]}
        for x in a.actors["actors"]:
            assert x["class"] in schema.ACTOR_CLASSES
            moved = np.subtract(by_id[x["id"]]["center"], x["center"])
            # the box moves by about its velocity times the frame period (IDM changes it a little)
            assert np.allclose(moved, np.asarray(x["velocity"]) * dt, atol=0.15)
    ego = trial.frames[0].actors["actors"][0]
    assert np.allclose(ego["center"][:2], trial.frames[0].agents[schema.EGO].pose[:2, 3], atol=0.1)
