"""COOPERNAUT / AutoCast folder layout (docs/data-contract.md §2.3), built here as AutoCastSim's
DataLogger writes it."""

from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest
from support.coopernaut_episode import (
    BOX_LOC,
    BRAKE,
    CAV,
    EGO,
    EXTENT_XY,
    EXTENT_Z,
    FRAMES,
    LANDMARKS_RH,
    TRUCK,
    actor_speed,
    build_episode,
    carla_state,
)

from mmcd_data.errors import DataError
from mmcd_data.sources import FORMAT_COOPERNAUT, SourceOptions, discover, load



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


def _wrap(rad):
    return (rad + np.pi) % (2 * np.pi) - np.pi


def _expected_box(actor, i):
    """The ground-truth box of `actor` at frame i, worked out in CARLA's frame, then y negated."""
    (x, y, z), yaw = carla_state(actor, i)
    (lx, ly, lz), (ex, ey) = BOX_LOC[actor], EXTENT_XY[actor]
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    centre_lh = (x + c * lx - s * ly, y + s * lx + c * ly, z + lz)
    yaw_rh = _wrap(-np.radians(yaw))
    return {
        "center": [centre_lh[0], -centre_lh[1], centre_lh[2]],
        "size": [2 * ex, 2 * ey, 2 * EXTENT_Z[actor]],
        "yaw": yaw_rh,
        "velocity": [actor_speed(actor) * np.cos(yaw_rh), actor_speed(actor) * np.sin(yaw_rh), 0.0],
    }


def test_ingested_episode_lists_the_actors_right_handed(tmp_path):
    import webdataset as wds

    from mmcd_data import schema
    from mmcd_data.ingest.dataset import IngestConfig, run

    ep = build_episode(tmp_path / "cn")
    run(IngestConfig(sources=(str(ep),), out=str(tmp_path / "ds"), progress=False))
    urls = sorted(str(p) for p in (tmp_path / "ds" / schema.SHARDS_DIR).glob("*.tar"))
    metas = sorted(
        (json.loads(s["meta.json"]) for s in wds.WebDataset(urls, shardshuffle=False)),
        key=lambda meta: meta["t_ns"],
    )
    assert len(metas) == len(FRAMES)
    for i, meta in enumerate(metas):
        actors = meta[schema.META_ACTORS]
        # the walker and the street barrier are not vehicles; the ego is listed
        assert [a["id"] for a in actors] == [EGO, CAV, TRUCK]
        assert [a["class"] for a in actors] == ["car", "car", "truck"]
        for a, actor in zip(actors, (EGO, CAV, TRUCK), strict=True):
            want = _expected_box(actor, i)
            assert np.allclose(a["center"], want["center"], atol=1e-4), (i, actor)
            assert np.allclose(a["size"], want["size"]) and a["yaw"] == pytest.approx(
                want["yaw"], abs=1e-4
            )
            assert np.allclose(a["velocity"], want["velocity"], atol=1e-4), (i, actor)
            assert set(a[schema.META_LIDAR_RETURNS]) == {"ego", "cav1"}
        # the ego's box is its converted transform applied to the box offset (y negated)
        pose = np.array(meta["agents"]["ego"]["pose"])
        assert np.allclose(pose @ [0.25, -0.0, 0.75, 1.0], [*actors[0]["center"], 1.0], atol=1e-4)
    first = {a["id"]: a for a in metas[0][schema.META_ACTORS]}
    # CARLA (5, −2, 0), yaw 25°, box offset (0.25, 0, 0.75) → ours, y to the left, yaw −25°
    assert first[EGO]["center"] == pytest.approx([5.2266, 1.8943, 0.75], abs=1e-4)
    assert first[EGO]["yaw"] == pytest.approx(-0.4363, abs=1e-4)
    # CARLA (28, 6, 0), yaw 200°, offset (0.1, 0.2, 1.5) → (27.9744, −5.7779, 1.5), yaw −200° = 160°
    assert first[CAV]["center"] == pytest.approx([27.9744, -5.7779, 1.5], abs=1e-4)
    assert first[CAV]["yaw"] == pytest.approx(2.7925, abs=1e-4)
    # CARLA yaw −90° (facing −y, to the right) → +90°, along our +y; velocity likewise
    assert first[TRUCK]["center"] == pytest.approx([40.0, -3.0, 2.0], abs=1e-4)
    assert first[TRUCK]["velocity"] == pytest.approx([0.0, 6.0, 0.0], abs=1e-4)


def _edit_frame(ep, frame, edit):
    f = ep / "measurements" / f"{frame:05d}.json"
    m = json.loads(f.read_text())
    edit(m["other_actors"])
    f.write_text(json.dumps(m, sort_keys=True, indent=4))
    return f


def test_box_without_offset_or_velocity_vector(tmp_path):
    """Without `loc_*` the box stands on the actor's origin (centre at z + extent_z); without
    `velocity_vec` the planar speed is along the heading; without a type a vehicle is a car."""
    ep = build_episode(tmp_path)

    def edit(actors):
        cav = actors[str(CAV)]
        del cav["velocity_vec"]
        for k in ("loc_x", "loc_y", "loc_z"):
            del cav["bounding_box"][k]
        del actors[str(TRUCK)]["type"]

    _edit_frame(ep, FRAMES[0], edit)
    rec = load(discover([str(ep)], SourceOptions())[0], SourceOptions())
    assert [s.t_ns for s in rec.actors] == [s.t_ns for s in rec.lidar["ego"]]
    msg = rec.actors[0].value
    assert msg["hazard"] is None
    boxes = {a["id"]: a for a in msg["actors"]}
    assert sorted(boxes) == [EGO, CAV, TRUCK] and boxes[TRUCK]["class"] == "car"
    yaw = np.radians(160.0)
    assert boxes[CAV]["center"] == pytest.approx([28.0, -6.0, 1.5], abs=1e-4)
    assert boxes[CAV]["velocity"] == pytest.approx(
        [5 * np.cos(yaw), 5 * np.sin(yaw), 0.0], abs=1e-4
    )
    assert rec.actors[1].value["actors"][1] == {
        "id": CAV,
        "class": "car",
        **{k: pytest.approx(v, abs=1e-4) for k, v in _expected_box(CAV, 1).items()},
    }


def _set(actor, key, value):
    def edit(actors):
        box = actors[str(actor)]["bounding_box"]
        if value is None:
            del box[key]
        else:
            box[key] = value

    return edit


@pytest.mark.parametrize(
    "actor,edit,field,reason",
    [
        (CAV, lambda a: a[str(CAV)].pop("bounding_box"), "bounding_box", "missing"),
        (TRUCK, lambda a: a[str(TRUCK)].pop("bounding_box"), "bounding_box", "missing"),
        (
            TRUCK,
            lambda a: a[str(TRUCK)].update(bounding_box=[1, 2]),
            "bounding_box",
            "is a list, not an object",
        ),
        (TRUCK, _set(TRUCK, "extent_z", None), "bounding_box.extent_z", "missing"),
        (TRUCK, _set(TRUCK, "extent_x", "wide"), "bounding_box.extent_x", "'wide' is not a number"),
        (TRUCK, _set(TRUCK, "extent_y", -1.3), "bounding_box.extent_y", "is outside [0.01, 50.0]"),
        (TRUCK, _set(TRUCK, "loc_z", float("nan")), "bounding_box.loc_z", "nan is not finite"),
        (TRUCK, _set(TRUCK, "loc_y", None), "bounding_box.loc_y", "missing"),
    ],
)
def test_malformed_bounding_box_leaves_out_the_ground_truth_with_a_note(
    tmp_path, actor, edit, field, reason
):
    """The boxes are optional: one malformed vehicle (frame 2 of 4) leaves out every frame's
    boxes, the note naming the file and field; the LiDAR, camera, poses and action stay."""
    ep = build_episode(tmp_path)
    bad = _edit_frame(ep, FRAMES[2], edit)
    rec = load(discover([str(ep)], SourceOptions())[0], SourceOptions())
    assert rec.actors == []
    assert [len(rec.lidar[a]) for a in ("ego", "cav1")] == [4, 4] and len(rec.images["ego"]) == 4
    assert len(rec.poses["cav1"]) == 4 and len(rec.actions) == 4
    note = rec.notes["objects_left_out"]
    assert note.startswith(
        f"ground-truth objects left out: other_actors of {bad}: other_actors.{actor}.{field}: "
    )
    assert reason in note and note.endswith("(trial kept: ground-truth objects is optional)")


def test_a_box_that_places_a_lidar_is_required(tmp_path):
    """The first box of an agent's vehicle places its LiDAR (`extent_z`): without it the episode
    is refused, as any required stream's fault is."""
    ep = build_episode(tmp_path)
    bad = _edit_frame(ep, FRAMES[0], lambda a: a[str(CAV)].pop("bounding_box"))
    with pytest.raises(DataError) as err:
        load(discover([str(ep)], SourceOptions())[0], SourceOptions())
    assert err.value.path == str(bad) and "bounding_box" in err.value.problem
