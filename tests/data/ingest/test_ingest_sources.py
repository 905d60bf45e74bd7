"""Ingest of the other source kinds, through the adapters: a ROS 2 bag of two vehicles, the real
fixture bags (refused, nothing left behind), COOPERNAUT episodes (and a pickle in one)."""

import json
import pickle

import numpy as np
import pytest
import webdataset as wds
from support.ros2_synthetic import (
    BRAKE_RAW,
    CAV_MOUNT,
    EGO_MOUNT,
    LANDMARKS,
    cav_pose,
    ego_pose,
    write_carla_bag,
)
from support.synthetic_trial import make_trial
from support.coopernaut_episode import BRAKE, CAV, FRAMES, build_episode

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_manifest
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig, run
from mmcd_data.mcap.trial_io import write_trial


def ingest(src, out, **kw):
    return run(IngestConfig(sources=tuple(str(s) for s in src), out=str(out), progress=False, **kw))


def samples(ds):
    urls = sorted(str(p) for p in (ds / schema.SHARDS_DIR).glob("*.tar"))
    return {s["__key__"]: s for s in wds.WebDataset(urls, shardshuffle=False)}


def to_world(meta_agent, points):
    """A sample's LiDAR points in the world, from the meta.json pose and mount alone."""
    m = np.array(meta_agent["pose"]) @ np.array(meta_agent["lidar_mount"])
    return (m[:3, :3] @ points[:, :3].T).T + m[:3, 3]


def test_ros2_bag_of_two_vehicles_ingests_into_frames(tmp_path):
    bag = write_carla_bag(tmp_path / "carla.mcap", frames=5, left_handed=True)
    (tmp_path / "map.toml").write_text("left_handed = true\n")
    report = ingest([bag], tmp_path / "ds", topic_map=str(tmp_path / "map.toml"))
    rows = read_manifest(tmp_path / "ds" / schema.MANIFEST)
    assert report.samples == len(rows) == 5 and {tuple(r["agents"]) for r in rows} == {
        ("ego", "cav1")
    }
    assert [r["brake"] for r in rows] == [
        int(b >= 0.5) for b in BRAKE_RAW
    ]  # from the status message
    got = samples(tmp_path / "ds")
    for i, r in enumerate(rows):
        s = got[r["key"]]
        meta = json.loads(s["meta.json"])
        assert np.allclose(meta["brake_raw"], BRAKE_RAW[i], atol=1e-6)
        assert np.allclose(meta["agents"]["cav1"]["pose"], cav_pose(i), atol=1e-6)
        assert np.allclose(meta["agents"]["ego"]["lidar_mount"], EGO_MOUNT, atol=1e-6)
        assert np.allclose(meta["agents"]["cav1"]["lidar_mount"], CAV_MOUNT, atol=1e-6)
        # handedness converted and poses applied: both vehicles' points land on the same world
        # landmarks
        for agent in ("ego", "cav1"):
            assert np.allclose(
                to_world(meta["agents"][agent], decode_npy(s[f"{agent}.lidar.npy"])),
                LANDMARKS,
                atol=1e-4,
            )
        assert meta["agents"]["cav1"]["distance_m"] == pytest.approx(
            np.linalg.norm(cav_pose(i)[:3, 3] - ego_pose(i)[:3, 3]), abs=1e-6
        )
        assert s["ego.rgb.jpg"][:2] == b"\xff\xd8"


@pytest.mark.parametrize("name", ["rosbag2-talker", "ros2-compressed-image/lerobot.mcap"])
def test_real_bags_without_needed_topics_refused_leaving_nothing(tmp_path, name, shared_fixtures):
    with pytest.raises(UserError) as err:
        ingest([shared_fixtures / name], tmp_path / "ds")
    msg = str(err.value)
    assert "\n" not in msg and "missing an ego camera or LiDAR" in msg and "found" in msg.lower()
    assert not (tmp_path / "ds").exists()


def test_real_bag_refused_beside_a_good_trial_is_quarantined(tmp_path, shared_fixtures):
    write_trial(make_trial(n_frames=3), tmp_path / "good.mcap")
    report = ingest([tmp_path / "good.mcap", shared_fixtures / "rosbag2-split"], tmp_path / "ds")
    assert report.trials == ["overtaking-0000"]
    (q,) = [
        json.loads(line) for line in (tmp_path / "ds" / schema.QUARANTINE).read_text().splitlines()
    ]
    assert (
        q["stage"] == "load"
        and "rosbag2-split" in q["path"]
        and "AAA (std_msgs/msg/String)" in q["problem"]
    )


def test_coopernaut_episode_ingests(tmp_path):
    ep = build_episode(tmp_path / "cn")
    report = ingest([ep], tmp_path / "ds")
    rows = read_manifest(tmp_path / "ds" / schema.MANIFEST)
    assert len(report.trials) == 1 and rows[0]["scenario"] == "overtaking"  # AutoCast_6
    assert len(rows) == len(FRAMES) and [r["brake"] for r in rows] == [int(b >= 0.5) for b in BRAKE]
    assert [r["t_ns"] - rows[0]["t_ns"] for r in rows] == [
        i * 50_000_000 for i in range(len(FRAMES))
    ]  # 20 Hz
    got = samples(tmp_path / "ds")
    for r in rows:
        meta = json.loads(got[r["key"]]["meta.json"])
        assert set(meta["agents"]) == {"ego", "cav1"}
        worlds = [
            to_world(meta["agents"][a], decode_npy(got[r["key"]][f"{a}.lidar.npy"]))
            for a in ("ego", "cav1")
        ]
        assert np.allclose(
            worlds[0], worlds[1], atol=1e-4
        )  # both see the same landmarks once converted


def test_coopernaut_pickle_where_npy_should_be_is_quarantined(tmp_path):
    ep = build_episode(tmp_path / "cn")
    bad = ep / f"{CAV}_LIDAR" / f"{FRAMES[1]:05d}.npy"
    bad.write_bytes(pickle.dumps({"points": [1, 2, 3]}))
    write_trial(make_trial(n_frames=3), tmp_path / "good.mcap")
    report = ingest([tmp_path / "good.mcap", ep], tmp_path / "ds")
    assert report.trials == ["overtaking-0000"]
    (q,) = [
        json.loads(line) for line in (tmp_path / "ds" / schema.QUARANTINE).read_text().splitlines()
    ]
    assert q["path"] == str(bad) and "unpickle" in q["problem"] and q["stage"] == "load"
