"""Nothing valid is lost for an optional stream (docs/reliability.md §1, docs/data-contract.md
§2.3, §3.6): a carla-ros-bridge bag whose depth camera has its own size, calibration and mount is
kept with the depth registered to the camera, or without the depth and with a note; an invalid
objects topic or a semantic LiDAR costs that stream only; a required stream's fault still refuses
the trial. The card says which trials have depth and ground-truth boxes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support.ros2_synthetic import (
    CAMERA_MOUNT,
    DEPTH_BEHIND_MOUNT,
    DEPTH_PLANE_M,
    DEPTH_TOPIC,
    OBJECTS_TOPIC,
    write_carla_bag,
)

from mmcd_data import schema
from mmcd_data.dataset import shards
from mmcd_data.dataset.card import optional_streams
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.errors import DataError
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest
from mmcd_data.sources import FORMAT_ROSBAG2, SourceItem, SourceOptions, load

# the measured case: an 80 × 60 depth camera beside a 160 × 120 rgb_front
BIG, SMALL = (160, 120), (80, 60)
OWN_DEPTH = dict(depth=True, camera_size=BIG, depth_size=SMALL)
REGISTERABLE = dict(
    OWN_DEPTH, depth_info=True, depth_mount=DEPTH_BEHIND_MOUNT, camera_mount=CAMERA_MOUNT
)


def read(path, **options):
    return load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions(**options))


def run_ingest(tmp_path, *bags):
    out = tmp_path / "ds"
    ingest(IngestConfig(sources=tuple(map(str, bags)), out=str(out), progress=False, min_shards=1))
    lines = (out / schema.QUARANTINE).read_text().splitlines()
    # hero2 has no camera: its `absent: cav1.rgb` note is presence's, not ours
    return out, [json.loads(line) for line in lines if "absent" not in json.loads(line)]


def members(ds, suffix):
    out = {}
    for path in sorted((ds / schema.SHARDS_DIR).glob("*.tar")):
        for sample in shards.iter_shard(path):
            out |= {f"{sample['__key__']}/{k}": v for k, v in sample.items() if k.endswith(suffix)}
    return out


@pytest.mark.parametrize("async_tf", [False, True])
@pytest.mark.parametrize("with_status", [True, False])
def test_depth_of_its_own_size_calibration_and_mount_is_registered(tmp_path, async_tf, with_status):
    """Sync and async /tf, action from the status or the command only: the 80 × 60 depth 0.5 m
    behind the camera sees its wall at 8 + i m, the 160 × 120 camera at 7.5 + i m, everywhere."""
    bag = write_carla_bag(
        tmp_path / "own.mcap", frames=3, async_tf=async_tf, with_status=with_status, **REGISTERABLE
    )
    rec = read(bag)
    assert [s.value.shape for s in rec.depth["ego"]] == [BIG[::-1]] * 3
    for i, s in enumerate(rec.depth["ego"]):
        assert np.all(s.value == round((DEPTH_PLANE_M - 0.5 + i) * 1000))
    assert rec.notes == {
        "ego_depth_registered": f"ego depth registered: {DEPTH_TOPIC} in {bag}: 80x60 with its "
        "own camera_info and mount ('ego_vehicle/depth_front'), reprojected into the 160x120 "
        "camera ('ego_vehicle/rgb_front'), the nearest return per pixel; 100 % of the camera's "
        "pixels have depth"
    }


def test_a_registered_depth_is_ingested_at_the_camera_size_and_the_card_counts_it(tmp_path):
    bag = write_carla_bag(tmp_path / "own.mcap", frames=3, **REGISTERABLE)
    ds, quarantine = run_ingest(tmp_path, bag)
    depth = members(ds, schema.DEPTH_SUFFIX)
    assert len(depth) == 3
    for i, (_, data) in enumerate(sorted(depth.items())):
        assert np.all(decode_npy(data) == 7_500 + 1_000 * i)
    assert [(q["severity"], q["note"], q["trial_id"]) for q in quarantine] == [
        ("note", "ego_depth_registered", "unknown-own")
    ]
    card = (ds / schema.DATASET_CARD).read_text()
    assert "| `ego depth registered` | in 1 trial(s) |" in card
    assert "| unknown | 1 | 1 | 0 |" in card  # trials, with depth, with ground-truth boxes


@pytest.mark.parametrize(
    "extra,needs",
    [
        (
            {},
            "its own calibration (/carla/ego_vehicle/depth_front/camera_info, "
            "sensor_msgs/msg/CameraInfo) and its mount (a transform to its frame "
            "'ego_vehicle/depth_front' in /tf) and the camera's mount (a transform to "
            "'ego_vehicle/rgb_front' in /tf)",
        ),
        (
            {"depth_info": True, "camera_mount": CAMERA_MOUNT},
            "its mount (a transform to its frame 'ego_vehicle/depth_front' in /tf)",
        ),
        (
            {"depth_mount": DEPTH_BEHIND_MOUNT, "camera_mount": CAMERA_MOUNT},
            "its own calibration (/carla/ego_vehicle/depth_front/camera_info, "
            "sensor_msgs/msg/CameraInfo)",
        ),
    ],
)
def test_depth_that_cannot_be_registered_is_left_out_with_a_note(tmp_path, extra, needs):
    bag = write_carla_bag(tmp_path / "own.mcap", frames=3, **OWN_DEPTH, **extra)
    rec = read(bag)
    assert rec.depth == {} and len(rec.images["ego"]) == len(rec.lidar["ego"]) == 3
    assert rec.notes["ego_depth_left_out"] == (
        f"ego depth left out: {DEPTH_TOPIC} in {bag}: 80x60 beside the 160x120 camera, not "
        f"registered to it; registering it needs {needs}, which the bag lacks (trial kept: ego "
        "depth is optional)"
    )


def test_the_measured_bag_is_kept_without_depth_and_the_quarantine_says_why(tmp_path):
    """The bag of the report: 80 × 60 depth beside 160 × 120, no calibration or mount of its own.
    It was refused whole; now RGB, LiDAR, poses and action are ingested, the depth is a note."""
    bag = write_carla_bag(tmp_path / "measured.mcap", frames=3, **OWN_DEPTH)
    ds, quarantine = run_ingest(tmp_path, bag)
    assert members(ds, schema.DEPTH_SUFFIX) == {}
    assert len(members(ds, ".rgb.jpg")) == 3 and len(members(ds, ".lidar.npy")) == 6
    (note,) = quarantine
    assert note["severity"] == "note" and note["note"] == "ego_depth_left_out"
    assert note["path"] == str(bag) and note["stage"] == "load"
    assert note["problem"].startswith(f"ego depth left out: {DEPTH_TOPIC} in {bag}: 80x60 ")
    card = (ds / schema.DATASET_CARD).read_text()
    assert "| `ego depth left out` | in 1 trial(s) |" in card
    assert "| unknown | 1 | 0 | 0 |" in card


def test_a_depth_message_that_does_not_decode_leaves_the_depth_out(tmp_path):
    def mono8_at_frame_1(topic, i, msg):
        if topic == DEPTH_TOPIC and i == 1:
            msg["encoding"] = "mono8"

    bag = write_carla_bag(tmp_path / "b.mcap", frames=3, depth=True, edit_message=mono8_at_frame_1)
    rec = read(bag)
    assert rec.depth == {} and len(rec.images["ego"]) == 3
    note = rec.notes["ego_depth_left_out"]
    assert note.startswith(f"ego depth left out: {DEPTH_TOPIC} in {bag}: message at log time ")
    assert "depth image encoding 'mono8' not supported" in note


def test_an_invalid_objects_topic_keeps_the_trial_without_actors(tmp_path):
    def not_a_box(i, msg):
        if i == 1:
            msg["objects"][2]["shape"] = {"type": 3, "dimensions": [3.2, 1.3]}

    bad = write_carla_bag(tmp_path / "bad.mcap", frames=3, objects=True, edit_objects=not_a_box)
    ds, quarantine = run_ingest(tmp_path, bad)
    metas = [json.loads(v) for v in members(ds, schema.MEMBER_META).values()]
    assert len(metas) == 3 and all(schema.META_ACTORS not in m for m in metas)
    (note,) = quarantine
    assert note["note"] == "objects_left_out" and note["severity"] == "note"
    assert note["problem"].startswith(
        f"ground-truth objects left out: {OBJECTS_TOPIC} in {bad}: message at log time "
    )
    assert "objects[2] (id 102) shape.type 3 is not BOX (1)" in note["problem"]
    card = (ds / schema.DATASET_CARD).read_text()
    assert "| `objects left out` | in 1 trial(s) |" in card
    assert "| unknown | 1 | 0 | 0 |" in card


def test_objects_outside_the_world_frame_are_left_out(tmp_path):
    def in_the_vehicle_frame(i, msg):
        msg["header"]["frame_id"] = "ego_vehicle"

    bag = write_carla_bag(
        tmp_path / "f.mcap", frames=3, objects=True, edit_objects=in_the_vehicle_frame
    )
    rec = read(bag)
    assert rec.actors == [] and "is not a world frame" in rec.notes["objects_left_out"]


@pytest.mark.parametrize(
    "topic,agents_with_lidar",
    [
        ("/carla/ego_vehicle/semantic_lidar", ["ego", "cav1"]),  # by its name: never read
        ("/carla/hero2/lidar", ["ego"]),  # by its fields: hero2's only cloud is semantic
    ],
)
def test_a_semantic_lidar_is_ignored_with_a_note(tmp_path, topic, agents_with_lidar):
    bag = write_carla_bag(tmp_path / "s.mcap", frames=3, semantic_lidar=topic)
    rec = read(bag)
    assert sorted(rec.lidar, key=schema.agent_sort_key) == agents_with_lidar
    assert rec.agents == ["ego", "cav1"] and all(len(v) == 3 for v in rec.lidar.values())
    assert rec.notes["semantic_lidar_ignored"] == (
        f"semantic LiDAR ignored: {topic} in {bag}: CARLA's semantic LiDAR (fields x, y, z, "
        "CosAngle, ObjIdx, ObjTag) has no intensity, so it is not a LiDAR of the contract "
        "(x, y, z, intensity) (trial kept: it is optional)"
    )


def _break_camera(topic, i, msg):
    if topic == "/carla/ego_vehicle/rgb_front/image" and i == 1:
        msg["data"] = msg["data"][:10]


@pytest.mark.parametrize(
    "broken,words",
    [
        ({"ego_mount": np.full((4, 4), np.nan)}, "transform ego_vehicle → ego_vehicle/lidar"),
        ({"edit_message": _break_camera}, "/carla/ego_vehicle/rgb_front/image"),
        ({"odom_quat_scale": 2.0}, "odometry pose: quaternion"),
    ],
)
def test_a_required_stream_that_does_not_fit_still_refuses_the_trial(tmp_path, broken, words):
    """Beside an optional stream that would be noted (the unregistrable depth), a fault of a
    required one (the ego LiDAR's mount, a camera image, the ego pose) refuses the bag."""
    bag = write_carla_bag(tmp_path / "r.mcap", frames=3, **OWN_DEPTH, **broken)
    with pytest.raises(DataError) as err:
        read(bag)
    assert words in err.value.problem, err.value.problem


def test_the_card_table_only_where_there_is_something_to_say():
    full = {"red_light": {"trials": 3, "depth_trials": 0, "actors_trials": 3}}
    assert optional_streams(full, []) == {}  # generated without depth: the card as before
    noted = [{"severity": "note", "note": "ego_depth_left_out", "path": "x"}]
    assert optional_streams(full, noted) == {"optional_streams": full}
    absent = [{"severity": "note", "absent": "ego.rgb", "path": "x"}]
    assert optional_streams(full, absent) == {}
    depth = {"a": {"trials": 2, "depth_trials": 1, "actors_trials": 2}}
    no_boxes = {"a": {"trials": 2, "depth_trials": 0, "actors_trials": 1}}
    assert optional_streams(depth, []) and optional_streams(no_boxes, [])


def test_a_depth_camera_of_the_camera_size_elsewhere_is_registered_with_the_camera_intrinsics(
    tmp_path,
):
    """Same size, no camera_info of its own (the bridge's default calibration), but /tf says it
    sits 0.5 m behind the camera: registered, not taken as is. The default bag's depth (no mount
    of its own) and one whose own camera_info and mount equal the camera's are taken as they
    are."""
    behind = write_carla_bag(
        tmp_path / "behind.mcap",
        frames=2,
        depth=True,
        depth_mount=DEPTH_BEHIND_MOUNT,
        camera_mount=CAMERA_MOUNT,
    )
    rec = read(behind)
    assert "ego_depth_registered" in rec.notes
    as_is = read(write_carla_bag(tmp_path / "plain.mcap", frames=2, depth=True))
    same = read(
        write_carla_bag(
            tmp_path / "same.mcap",
            frames=2,
            depth=True,
            depth_info=True,
            depth_mount=CAMERA_MOUNT,
            camera_mount=CAMERA_MOUNT,
        )
    )
    assert as_is.notes == same.notes == {}
    for a, b, c in zip(as_is.depth["ego"], same.depth["ego"], rec.depth["ego"]):
        assert np.array_equal(a.value, b.value) and a.value.shape == c.value.shape
        assert not np.array_equal(a.value, c.value)  # moved: every pixel 0.5 m nearer, or none
        seen = c.value > 0
        assert seen.mean() > 0.5  # the depth camera behind sees what the camera sees
    # the depth pixel through the optical axis, (16, 12), lands on the camera's (16, 12): the
    # 0.5 m shift along the shared axis leaves it there (u = 16 + 0.5 z / (z − 0.5) < 17) and
    # takes 0.5 m off its depth
    assert rec.depth["ego"][0].value[12, 16] == as_is.depth["ego"][0].value[12, 16] - 500
