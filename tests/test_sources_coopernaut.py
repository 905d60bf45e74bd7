"""COOPERNAUT / AutoCast folder layout (docs/data-contract.md §2.3), built here as AutoCastSim's
DataLogger writes it."""

from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest

from mmcd_data.errors import DataError
from mmcd_data.sources import FORMAT_COOPERNAUT, SourceOptions, discover, load

EGO, CAV = 259, 260
FRAMES = (100, 101, 102, 103)
BRAKE = (0.0, 0.2, 0.7, 1.0)
EXTENT_Z = {EGO: 0.75, CAV: 1.5}
LANDMARKS_RH = np.array(
    [[20.0, 3.0, 0.5], [12.0, -6.0, 1.5], [30.0, 1.0, 0.0]]
)  # ours: y to the left


def _yaw(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _carla_state(actor, i):
    """CARLA (left-handed) location and yaw in degrees of each actor at frame i."""
    return {EGO: ((5.0 + i, -2.0, 0.0), 25.0), CAV: ((28.0, 6.0 - i, 0.0), 200.0)}[actor]


def _npy_points(actor, i):
    """What AutoCast stores: landmarks in the LiDAR's CARLA frame (yawed +90°, on the roof), z
    negated."""
    (loc, yaw) = _carla_state(actor, i)
    landmarks_lh = LANDMARKS_RH * [1, -1, 1]
    vehicle = (_yaw(yaw).T @ (landmarks_lh - loc).T).T
    sensor = (_yaw(90.0).T @ (vehicle - [0.0, 0.0, 2 * EXTENT_Z[actor] + 0.5]).T).T
    sensor[:, 2] *= -1
    return sensor.astype(np.float32)


def _actor(actor, i):
    (x, y, z), yaw = _carla_state(actor, i)
    return {
        "type": "vehicle.tesla.model3",
        "velocity": 4.0 + actor - EGO,
        "transform": {"x": x, "y": y, "z": z, "roll": 0.0, "pitch": 0.0, "yaw": yaw},
        "bounding_box": {
            "loc_x": 0,
            "loc_y": 0,
            "loc_z": 0,
            "extent_x": 2,
            "extent_y": 1,
            "extent_z": EXTENT_Z[actor],
        },
    }


def build_episode(root):
    ep = root / "AutoCast_6" / "Train" / "3" / "episode_00003"
    for sub in ("measurements", f"{EGO}_LIDAR", f"{CAV}_LIDAR", f"{EGO}_RGB", f"{EGO}_LIDARFused"):
        (ep / sub).mkdir(parents=True)
    (ep / "config.json").write_text("{}")
    for i, frame in enumerate(FRAMES):
        (x, y, z), yaw = _carla_state(EGO, i)
        m = {
            "ego_vehicle_id": EGO,
            "brake": BRAKE[i],
            "throttle": 0.4,
            "steer": -0.1,
            "ego_vehicle_can_speed": 4.0,
            "ego_velocity": {"vx": 4.0, "vy": 0.0, "vz": 0.0},
            "ego_vehicle_transform": {
                "x": x,
                "y": y,
                "z": z,
                "roll": 0.0,
                "pitch": 0.0,
                "yaw": yaw,
            },
            "other_actors": {str(a): _actor(a, i) for a in (EGO, CAV)},
        }
        (ep / "measurements" / f"{frame:05d}.json").write_text(
            json.dumps(m, sort_keys=True, indent=4)
        )
        for a in (EGO, CAV):
            np.save(ep / f"{a}_LIDAR" / f"{frame:05d}.npy", _npy_points(a, i))
        np.save(ep / f"{EGO}_LIDARFused" / f"{frame:05d}.npy", np.zeros((2, 3), np.float32))
        img = np.full((16, 16, 3), 30 * i, np.uint8)
        cv2.imwrite(str(ep / f"{EGO}_RGB" / f"{frame:05d}.png"), img)
    return ep


def test_episode_loads_with_poses_mounts_and_handedness(tmp_path):
    ep = build_episode(tmp_path)
    items = discover([str(tmp_path)], SourceOptions())
    assert [(i.path, i.fmt) for i in items] == [(str(ep), FORMAT_COOPERNAUT)]
    rec = load(items[0], SourceOptions())
    assert rec.info.scenario == "overtaking" and rec.info.source == "coopernaut"
    assert rec.info.trial_id == "overtaking-Train-3-episode_00003" and rec.info.rate_hz == 20.0
    assert rec.agents == ["ego", "cav1"]
    assert [s.t_ns for s in rec.lidar["ego"]] == [f * 50_000_000 for f in FRAMES]  # frame / 20 Hz
    for agent in ("ego", "cav1"):
        for k in range(len(FRAMES)):
            pts = rec.lidar[agent][k].value
            assert pts.dtype == np.float32 and pts.shape == (3, 4) and not pts[:, 3].any()
            world = (
                rec.poses[agent][k].value
                @ rec.lidar_mounts[agent]
                @ np.c_[pts[:, :3], np.ones(3)].T
            ).T
            assert np.allclose(world[:, :3], LANDMARKS_RH, atol=1e-4)
    assert rec.poses["ego"][0].value[1, 3] == 2.0  # CARLA y = −2 (right) → ours +2 (left)
    assert [a.value["brake"] for a in rec.actions] == [0, 0, 1, 1]
    assert [a.value["brake_raw"] for a in rec.actions] == list(BRAKE)
    assert rec.actions[0].value["speed"] == 4.0 and rec.speeds["cav1"][0].value == 5.0
    img = cv2.imdecode(np.frombuffer(rec.images["ego"][2].value, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (16, 16, 3) and abs(int(img.mean()) - 60) <= 2
    assert rec.cameras["ego"].fx == pytest.approx(8.0)  # fov 90°: f = w / 2
    assert "cav1" not in rec.images


def test_threshold_and_scenario_options(tmp_path):
    ep = build_episode(tmp_path)
    rec = load(
        discover([str(ep)], SourceOptions())[0],
        SourceOptions(brake_threshold=0.15, scenario="left_turn"),
    )
    assert [a.value["brake"] for a in rec.actions] == [
        0,
        1,
        1,
        1,
    ] and rec.info.scenario == "left_turn"


@pytest.mark.parametrize("payload", ["raw_pickle", "object_array"])
def test_pickle_where_npy_should_be_is_refused(tmp_path, payload):
    ep = build_episode(tmp_path)
    bad = ep / f"{CAV}_LIDAR" / f"{FRAMES[1]:05d}.npy"
    if payload == "raw_pickle":
        bad.write_bytes(pickle.dumps({"points": [1, 2, 3]}))
    else:
        np.save(bad, np.array([{"a": 1}], dtype=object))  # np.save pickles object arrays
    with pytest.raises(DataError) as err:
        load(discover([str(ep)], SourceOptions())[0], SourceOptions())
    assert err.value.path == str(bad) and "unpickle" in err.value.problem


def test_missing_ego_lidar_folder_and_bad_json(tmp_path):
    ep = build_episode(tmp_path)
    (ep / "measurements" / f"{FRAMES[2]:05d}.json").write_text("{not json")
    with pytest.raises(DataError, match="measurements JSON"):
        load(discover([str(ep)], SourceOptions())[0], SourceOptions())
    for f in (ep / f"{EGO}_LIDAR").iterdir():
        f.unlink()
    (ep / f"{EGO}_LIDAR").rmdir()
    with pytest.raises(DataError, match=f"no {EGO}_LIDAR folder"):
        load(discover([str(ep)], SourceOptions())[0], SourceOptions())


@pytest.mark.parametrize("scene,name", [(6, "overtaking"), (8, "left_turn"), (10, "red_light")])
def test_autocast_scene_numbers_name_the_scenario(tmp_path, scene, name):
    from mmcd_data.sources.coopernaut import scenario_of

    ep = tmp_path / f"AutoCast_{scene}" / "Val" / "7" / "episode_00001"
    ep.mkdir(parents=True)
    assert scenario_of(ep, SourceOptions()) == (name, ["Val", "7", "episode_00001"])
