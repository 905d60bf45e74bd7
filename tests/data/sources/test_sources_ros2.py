"""ROS 2 recordings (carla-ros-bridge layout): a bag written here with the real message
definitions, and the real bags of the shared fixtures folder written by other tools
(tests/support/fixtures_path.py; skipped without it, failed in CI)."""

from __future__ import annotations

from support import REPO
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import webdataset as wds
import yaml
from mcap_ros2.decoder import DecoderFactory
from support.ros2_synthetic import (
    BRAKE_RAW,
    CAV_MOUNT,
    EGO_MOUNT,
    LANDMARKS,
    OBJECTS_TOPIC,
    PERIOD_NS,
    SIM_T0_NS,
    cav_pose,
    ego_pose,
    object_truth,
    write_carla_bag,
)

from mmcd_data import schema
from mmcd_data.errors import DataError, UserError
from mmcd_data.ingest.dataset import IngestConfig, run
from mmcd_data.sources import FORMAT_ROSBAG2, SourceItem, SourceOptions, discover, load
from mmcd_data.sources.ros2_bag import bag_files, merge_messages
from mmcd_data.sources.ros2_decode import compressed_to_jpeg, image_to_jpeg, pointcloud_to_xyzi
from mmcd_data.sources.topic_map import TopicMap, load_topic_map

ROOT = REPO


def _world(rec, agent, k):
    scan, pose = rec.lidar[agent][k].value, rec.poses[agent][k].value
    xyz1 = np.column_stack([scan[:, :3], np.ones(len(scan))])
    return (pose @ rec.lidar_mounts[agent] @ xyz1.T).T[:, :3]


def _check_scene(rec):
    assert rec.agents == ["ego", "cav1"]  # ego_vehicle → ego, hero2 → cav1
    for agent, truth_pose in (("ego", ego_pose), ("cav1", cav_pose)):
        assert [s.t_ns for s in rec.lidar[agent]] == [
            SIM_T0_NS + i * PERIOD_NS for i in range(5)
        ]  # header stamps
        for k in range(5):
            assert np.allclose(rec.poses[agent][k].value, truth_pose(k), atol=1e-9)
            # points placed with pose and mount land on the world landmarks
            assert np.allclose(_world(rec, agent, k), LANDMARKS, atol=1e-4)
            assert np.allclose(rec.lidar[agent][k].value[:, 3], [0.0, 0.1, 0.2], atol=1e-6)
    assert np.allclose(rec.lidar_mounts["ego"], EGO_MOUNT, atol=1e-9)
    assert np.allclose(rec.lidar_mounts["cav1"], CAV_MOUNT, atol=1e-9)


def test_bridge_bag_reads_into_agents_frames_poses_and_brake(tmp_path):
    path = write_carla_bag(tmp_path / "drive.mcap")
    items = discover([str(tmp_path)], SourceOptions())
    assert items == [SourceItem(str(path), FORMAT_ROSBAG2)]
    rec = load(items[0], SourceOptions(scenario="left_turn"))
    _check_scene(rec)
    assert (
        rec.info.scenario == "left_turn"
        and rec.info.trial_id == "left_turn-drive"
        and rec.info.rate_hz == 10.0
    )
    # brake from CarlaEgoVehicleStatus.control (the command topic says 0 throughout)
    assert [a.value["brake"] for a in rec.actions] == [int(b >= 0.5) for b in BRAKE_RAW]
    assert np.allclose([a.value["brake_raw"] for a in rec.actions], BRAKE_RAW, atol=1e-6)
    assert all(a.value["speed"] == 5.0 for a in rec.actions)
    assert rec.speeds["cav1"][0].value == 2.0
    img = cv2.imdecode(np.frombuffer(rec.images["ego"][2].value, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (24, 32, 3) and abs(int(img[5, 5, 2]) - 80) <= 3  # bgra8 red channel = 40·i
    assert rec.cameras["ego"].fx == 16.0 and rec.cameras["ego"].cy == 12.0


def test_left_handed_bag_is_converted_at_the_edge(tmp_path):
    write_carla_bag(tmp_path / "native.mcap", left_handed=True)
    raw = load(SourceItem(str(tmp_path / "native.mcap"), FORMAT_ROSBAG2), SourceOptions())
    assert not np.allclose(
        _world(raw, "ego", 0), LANDMARKS, atol=1e-2
    )  # read as is, the geometry is mirrored
    toml = tmp_path / "map.toml"
    toml.write_text("left_handed = true\nbrake_threshold = 0.9\n")
    rec = load(
        SourceItem(str(tmp_path / "native.mcap"), FORMAT_ROSBAG2),
        SourceOptions(topic_map=str(toml)),
    )
    _check_scene(rec)
    assert [a.value["brake"] for a in rec.actions] == [
        int(b >= 0.9) for b in BRAKE_RAW
    ]  # TOML threshold


def test_action_falls_back_to_the_control_command(tmp_path):
    write_carla_bag(tmp_path / "cmd.mcap", with_status=False)
    rec = load(SourceItem(str(tmp_path / "cmd.mcap"), FORMAT_ROSBAG2), SourceOptions())
    assert [a.value["brake_raw"] for a in rec.actions] == [0.0] * 5
    assert all(a.value["speed"] == 5.0 for a in rec.actions)  # from the ego odometry


def test_rosbag2_directory_split_over_files_reads_as_one(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    write_carla_bag(bag / "bag_0.mcap", frames=5)
    shutil.copy(bag / "bag_0.mcap", bag / "bag_1.mcap")
    (bag / "metadata.yaml").write_text(
        yaml.safe_dump(
            {
                "rosbag2_bagfile_information": {
                    "storage_identifier": "mcap",
                    "relative_file_paths": ["bag_0.mcap", "bag_1.mcap"],
                }
            }
        )
    )
    items = discover([str(tmp_path)], SourceOptions())
    assert items == [SourceItem(str(bag), FORMAT_ROSBAG2)]
    rec = load(items[0], SourceOptions())
    assert len(rec.lidar["ego"]) == 10 and rec.info.trial_id == "unknown-bag"


def test_split_fixture_merges_in_time_order(shared_fixtures):
    bag = shared_fixtures / "rosbag2-split"
    files = bag_files(bag)
    assert [Path(f).name for f in files] == [f"wbag_{i}.mcap" for i in range(5)]
    total = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"][
        "message_count"
    ]
    for order in (files, files[::-1]):  # the merge orders by time, not by the order files are given
        times = [m.message.log_time for m in merge_messages(order)]
        assert len(times) == total == 6074
        assert times == sorted(times)
    assert {m.file_index for m in merge_messages(files, topics=["AAA"])} == set(range(5))


@pytest.mark.parametrize(
    "name", ["rosbag2-talker", "rosbag2-split", "ros2-compressed-image/lerobot.mcap"]
)
def test_bags_without_the_needed_topics_are_refused(name, shared_fixtures):
    items = discover([str(shared_fixtures / name)], SourceOptions())
    assert [i.fmt for i in items] == [FORMAT_ROSBAG2]
    with pytest.raises(DataError) as err:
        load(items[0], SourceOptions())
    msg = str(err.value)
    assert (
        "missing an ego camera or LiDAR" in msg and "an ego pose" in msg and "an ego action" in msg
    )
    expected = {
        "rosbag2-talker": "/topic (std_msgs/msg/String)",
        "rosbag2-split": "AAA (std_msgs/msg/String)",
        "ros2-compressed-image/lerobot.mcap": (
            "vid1/episode_000000/CompressedImage (sensor_msgs/msg/CompressedImage)"
        ),
    }
    assert expected[name] in msg


def test_mapped_camera_of_a_real_bag_decodes_and_the_rest_is_named_missing(
    tmp_path, shared_fixtures
):
    path = shared_fixtures / "ros2-compressed-image" / "lerobot.mcap"
    toml = tmp_path / "map.toml"
    toml.write_text('[topics]\n"vid1/episode_000000/CompressedImage" = "ego.camera"\n')
    with pytest.raises(DataError) as err:
        load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions(topic_map=str(toml)))
    assert "camera or LiDAR" not in str(err.value) and "an ego pose" in str(err.value)
    factory, decoders, shapes = DecoderFactory(), {}, set()
    for m in merge_messages([str(path)], topics=["vid1/episode_000000/CompressedImage"]):
        decode = decoders.setdefault(m.channel.schema_id, factory.decoder_for("cdr", m.schema))
        jpeg = compressed_to_jpeg(decode(m.message.data))
        shapes.add(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape)
    assert len(decoders) == 1 and len(shapes) == 1 and next(iter(shapes))[2] == 3


def test_truncated_bag_is_a_data_error(tmp_path):
    path = write_carla_bag(tmp_path / "t.mcap")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(DataError) as err:
        load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions())
    assert str(path) in str(err.value)


def test_default_topic_map_file_matches_the_built_in_one():
    assert load_topic_map(str(ROOT / "manifests" / "topic_map_carla.toml")) == TopicMap()


def test_bad_topic_map_is_a_one_line_user_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[topics]\n"/x" = "driver.camera"\n')
    with pytest.raises(UserError, match="agent.stream"):
        load_topic_map(str(bad))
    bad.write_text("ego = 'x'\n")
    with pytest.raises(UserError, match="unknown keys ego"):
        load_topic_map(str(bad))


def _field(name, offset, datatype):
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1)


def test_pointcloud2_by_offset_datatype_padding_and_density():
    pts = np.array([[1.0, 2.0, 3.0, 9.0], [np.nan, 0.0, 0.0, 1.0], [4.0, 5.0, 6.0, 7.0]])
    step, width = 40, 3  # x,y,z float64 at 8,16,24; intensity uint16 at 2; padding around them
    rows = np.zeros((1, width * step + 8), np.uint8)  # row_step with 8 bytes of row padding
    for i, p in enumerate(pts):
        base = i * step
        rows[0, base + 8 : base + 32] = np.frombuffer(np.array(p[:3], ">f8").tobytes(), np.uint8)
        rows[0, base + 2 : base + 4] = np.frombuffer(np.array([p[3]], ">u2").tobytes(), np.uint8)
    msg = SimpleNamespace(
        fields=[
            _field("intensity", 2, 4),
            _field("x", 8, 8),
            _field("y", 16, 8),
            _field("z", 24, 8),
        ],
        is_bigendian=True,
        point_step=step,
        row_step=width * step + 8,
        height=1,
        width=width,
        data=rows.tobytes(),
        is_dense=False,
    )
    out = pointcloud_to_xyzi(msg)
    assert out.dtype == np.float32 and out.tolist() == [
        [1, 2, 3, 9],
        [4, 5, 6, 7],
    ]  # invalid point dropped
    msg.is_dense = True
    assert (
        len(pointcloud_to_xyzi(msg)) == 3
    )  # a dense cloud keeps what it says is valid (validation judges NaN)
    msg.fields = msg.fields[1:]
    with pytest.raises(ValueError, match="lacks field"):
        pointcloud_to_xyzi(msg)


@pytest.mark.parametrize(
    "encoding,channels", [("rgb8", 3), ("bgr8", 3), ("rgba8", 4), ("mono8", 1)]
)
def test_image_encodings_become_jpeg(encoding, channels):
    h, w = 8, 6
    data = np.full((h, w * channels + 2), 200, np.uint8)  # step with 2 bytes of padding per row
    msg = SimpleNamespace(
        encoding=encoding, height=h, width=w, step=w * channels + 2, data=data.tobytes()
    )
    img = cv2.imdecode(np.frombuffer(image_to_jpeg(msg), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (h, w, 3) and abs(int(img.mean()) - 200) <= 2
    msg.encoding = "32FC1"
    with pytest.raises(ValueError, match="not supported"):
        image_to_jpeg(msg)


def test_corrupt_cdr_message_is_a_data_error(tmp_path):
    from mcap.writer import Writer as McapWriter

    from mmcd_data.sources.ros_msgdefs import full_definition, ros_type

    path = tmp_path / "corrupt.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2")
        for topic, name, payload in (
            ("/carla/ego_vehicle/lidar", "sensor_msgs/PointCloud2", b"\x00\x01\x00\x00\xff"),
            ("/carla/ego_vehicle/odometry", "nav_msgs/Odometry", b"\x00\x01"),
            ("/carla/ego_vehicle/vehicle_status", "carla_msgs/CarlaEgoVehicleStatus", b""),
        ):
            sid = w.register_schema(ros_type(name), "ros2msg", full_definition(name).encode())
            cid = w.register_channel(topic, "cdr", sid)
            w.add_message(cid, 10, payload, 10)
        w.finish()
    with pytest.raises(DataError) as err:
        load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions())
    assert (
        err.value.path == str(path)
        and "undecodable message on /carla/ego_vehicle/" in err.value.problem
    )


def test_roles_can_be_named_in_the_topic_map(tmp_path):
    write_carla_bag(tmp_path / "drive.mcap")
    toml = tmp_path / "map.toml"
    toml.write_text('[roles]\nhero2 = "uav1"\n')
    rec = load(
        SourceItem(str(tmp_path / "drive.mcap"), FORMAT_ROSBAG2), SourceOptions(topic_map=str(toml))
    )
    assert rec.agents == ["ego", "uav1"]


def _same_actors(got, truth, atol=1e-9):
    assert got["hazard"] is None
    assert [(a["id"], a["class"]) for a in got["actors"]] == [(a["id"], a["class"]) for a in truth]
    for a, b in zip(got["actors"], truth):
        for key in ("center", "size", "velocity"):
            assert np.allclose(a[key], b[key], atol=atol), (a["id"], key, a[key], b[key])
        assert a["yaw"] == pytest.approx(b["yaw"], abs=atol), a["id"]


def test_objects_become_the_actors_of_meta_json_and_a_bag_without_them_has_none(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_carla_bag(src / "boxes.mcap", frames=3, objects=True)
    write_carla_bag(src / "plain.mcap", frames=3)
    rec = load(SourceItem(str(src / "boxes.mcap"), FORMAT_ROSBAG2), SourceOptions())
    assert [s.t_ns for s in rec.actors] == [SIM_T0_NS + i * PERIOD_NS for i in range(3)]
    for i, s in enumerate(rec.actors):  # the pedestrian (103) skipped, the far car (104) kept
        _same_actors(s.value, object_truth(i))
    assert load(SourceItem(str(src / "plain.mcap"), FORMAT_ROSBAG2), SourceOptions()).actors == []

    run(IngestConfig(sources=(str(src),), out=str(tmp_path / "ds"), progress=False))
    urls = sorted(str(p) for p in (tmp_path / "ds" / schema.SHARDS_DIR).glob("*.tar"))
    metas = {
        s["__key__"]: json.loads(s["meta.json"]) for s in wds.WebDataset(urls, shardshuffle=False)
    }
    assert len(metas) == 6
    for i in range(3):
        meta = metas[schema.sample_key("unknown-boxes", i)]
        near = [a for a in object_truth(i) if a["id"] != 104]  # 240 m from the ego
        _same_actors({"hazard": None, "actors": meta[schema.META_ACTORS]}, near, atol=1e-6)
        returns = {a["id"]: a[schema.META_LIDAR_RETURNS] for a in meta[schema.META_ACTORS]}
        # the landmark under the parked truck is one return of each LiDAR; nothing else is boxed
        assert returns == {
            100: {"ego": 0, "cav1": 0},
            101: {"ego": 0, "cav1": 0},
            102: {"ego": 1, "cav1": 1},
        }
        assert schema.META_HAZARD_ACTOR not in meta
        plain = metas[schema.sample_key("unknown-plain", i)]
        assert schema.META_ACTORS not in plain and schema.META_HAZARD_ACTOR not in plain


def test_left_handed_objects_are_converted_with_the_poses(tmp_path):
    path = write_carla_bag(tmp_path / "native.mcap", left_handed=True, objects=True)
    raw = load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions())
    cav = raw.actors[0].value["actors"][1]
    assert cav["center"][1] == pytest.approx(4.0) and cav["velocity"][1] == pytest.approx(-5.0)
    toml = tmp_path / "map.toml"
    toml.write_text("left_handed = true\n")
    rec = load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions(topic_map=str(toml)))
    _check_scene(rec)
    for i, s in enumerate(rec.actors):
        _same_actors(s.value, object_truth(i))


def test_the_objects_topic_comes_from_the_topic_map(tmp_path):
    path = write_carla_bag(
        tmp_path / "attached.mcap",
        frames=3,
        objects=True,
        objects_topic="/carla/ego_vehicle/objects",
    )
    item = SourceItem(str(path), FORMAT_ROSBAG2)
    assert load(item, SourceOptions()).actors == []  # not the default topic
    toml = tmp_path / "map.toml"
    toml.write_text('objects_topic = "/carla/ego_vehicle/objects"\n')
    rec = load(item, SourceOptions(topic_map=str(toml)))
    _same_actors(rec.actors[2].value, object_truth(2))
    toml.write_text('objects_pose = "center"\nobjects_topic = "/carla/ego_vehicle/objects"\n')
    centred = load(item, SourceOptions(topic_map=str(toml))).actors[0].value["actors"][0]
    assert centred["center"] == pytest.approx(ego_pose(0)[:3, 3].tolist())  # the pose as is
    toml.write_text('objects_topic = ""\n')
    default_bag = write_carla_bag(tmp_path / "boxes.mcap", frames=3, objects=True)
    item = SourceItem(str(default_bag), FORMAT_ROSBAG2)
    assert load(item, SourceOptions(topic_map=str(toml))).actors == []  # "" reads none
    toml.write_text('objects_topic = "/carla/ego_vehicle/odometry"\n')
    rec = load(item, SourceOptions(topic_map=str(toml)))  # an optional stream: kept, noted
    assert rec.actors == [] and len(rec.lidar["ego"]) == 3
    assert rec.notes["objects_left_out"] == (
        f"ground-truth objects left out: /carla/ego_vehicle/odometry in {default_bag}: it is "
        "nav_msgs/msg/Odometry, not derived_object_msgs/msg/ObjectArray; set the topic map's "
        'objects_topic to the bag\'s ObjectArray topic, or "" to read no ground-truth boxes '
        "(trial kept: ground-truth objects is optional)"
    )
    toml.write_text('objects_pose = "top"\n')
    with pytest.raises(UserError, match="objects_pose must be one of bottom, center"):
        load_topic_map(str(toml))


def _set(path, value):
    def edit(i, msg):
        if i == 1:
            *head, last = path
            node = msg
            for key in head:
                node = node[key]
            node[last] = value

    return edit


@pytest.mark.parametrize(
    "edit,words",
    [
        (
            _set(("objects", 1, "shape", "dimensions"), [4.6, float("nan"), 1.5]),
            "objects[1] (id 101) shape.dimensions (4.6, nan, 1.5) is not finite",
        ),
        (
            _set(("objects", 2, "shape"), {"type": 3, "dimensions": [3.2, 1.3]}),
            "objects[2] (id 102) shape.type 3 is not BOX (1)",
        ),
        (
            _set(("objects", 2, "shape", "dimensions"), [8.0, 2.6]),
            "objects[2] (id 102) shape.dimensions (8.0, 2.6) has 2 value(s); a BOX has 3",
        ),
        (
            _set(("objects", 0, "shape", "dimensions"), [460.0, 200.0, 150.0]),
            "objects[0] (id 100) shape.dimensions (460.0, 200.0, 150.0): a side is outside",
        ),
        (
            _set(("objects", 0, "twist", "linear", "y"), float("inf")),
            "objects[0] (id 100) twist.linear (10.0, inf, 0.0) is not finite",
        ),
        (
            _set(("objects", 1, "pose", "orientation"), {"x": 0, "y": 0, "z": 0, "w": 2.0}),
            "objects[1] (id 101) pose: quaternion (0.0, 0.0, 0.0, 2.0) has norm 2",
        ),
        (_set(("objects", 1, "id"), 100), "objects[1] (id 100): id 100 is listed twice"),
        (
            _set(("header", "frame_id"), "ego_vehicle"),
            "header.frame_id 'ego_vehicle' is not a world frame (map or world)",
        ),
        (
            _set(("header", "stamp"), {"sec": 0, "nanosec": 500}),
            "time goes backwards in actors of /carla/objects at message 1: 500 ns",
        ),
    ],
)
def test_malformed_objects_are_left_out_with_a_note_naming_the_field(tmp_path, edit, words):
    """The objects are optional: one malformed message leaves out every frame's boxes (not only
    its own: a trial's ground truth is whole or absent), and the trial is kept with its sensors."""
    path = write_carla_bag(tmp_path / "bad.mcap", frames=3, objects=True, edit_objects=edit)
    rec = load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions())
    assert rec.actors == [] and len(rec.lidar["ego"]) == 3 and len(rec.images["ego"]) == 3
    note = rec.notes["objects_left_out"]
    assert note.startswith(f"ground-truth objects left out: {OBJECTS_TOPIC} in {path}: ")
    assert words in note and note.endswith("(trial kept: ground-truth objects is optional)")
    # the quaternion normalised in the boxes is not noted: the boxes were not kept
    assert "quaternions_normalised" not in rec.notes


def test_objects_of_no_vehicle_class_are_skipped_unread(tmp_path):
    def walker_without_box(i, msg):
        msg["objects"][3]["shape"] = {"type": 0, "dimensions": []}  # the pedestrian

    path = write_carla_bag(
        tmp_path / "w.mcap", frames=3, objects=True, edit_objects=walker_without_box
    )
    rec = load(SourceItem(str(path), FORMAT_ROSBAG2), SourceOptions())
    _same_actors(rec.actors[1].value, object_truth(1))
