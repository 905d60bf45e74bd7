"""The optional depth channel (docs/data-contract.md §2.1, §3.2; docs/generator.md §4): the
generator's depth images and a ROS 2 depth camera travel through ingest into the shards, equal
within 1 mm; without depth nothing about a trial's channels changes."""

from __future__ import annotations

import io
import tarfile
from types import SimpleNamespace

import numpy as np
import pytest
from support.ros2_synthetic import depth_metres, write_carla_bag

from mmcd_data import schema
from mmcd_data.dataset import shards
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest
from mmcd_data.inspect.verify import verify
from mmcd_data.mcap import profile as mp
from mmcd_data.mcap.trial_io import channel_layout, read_recording
from mmcd_data.sim import sensors
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.sim.simulate import TrialSpec, simulate
from mmcd_data.sources.ros2_decode import depth_image_mm

SMALL = dict(
    frames=3,
    rate_hz=10.0,
    n_background=1,
    lidar=LidarSpec(channels=8, azimuths=32),
    camera=CameraSpec(width=40, height=30),
)


def shard_members(root, suffix):
    """{key/member: bytes} of every shard member ending in `suffix`, read with the checked
    reader."""
    out = {}
    for path in sorted((root / schema.SHARDS_DIR).glob("*.tar")):
        for sample in shards.iter_shard(path):
            out.update(
                {f"{sample['__key__']}/{k}": v for k, v in sample.items() if k.endswith(suffix)}
            )
    return out


@pytest.fixture(scope="module")
def depth_dataset(module_tmp_path):
    root = module_tmp_path
    cfg = GenerateConfig(
        out=root / "src",
        scenarios=("red_light",),
        trials=1,
        frames=3,
        background=1,
        workers=1,
        lidar=SMALL["lidar"],
        camera=SMALL["camera"],
        progress=False,
        depth=True,
    )
    generate(cfg)
    ingest(
        IngestConfig(
            sources=(str(root / "src"),), out=str(root / "ds"), progress=False, min_shards=1
        )
    )
    return root, trial_specs(cfg)[0]


def test_depth_image_is_optical_axis_depth_of_the_camera_rays():
    spec = CameraSpec(width=4, height=2)
    dirs = spec.directions()
    t = np.full(len(dirs), 10.0, np.float32)
    t[0], t[1] = np.inf, 70.0  # a miss, and a hit beyond 65.535 m: both "no return"
    depth = sensors.depth_image(spec, dirs, t)
    assert depth.shape == (2, 4) and depth.dtype == np.uint16
    assert depth[0, 0] == 0 and depth[0, 1] == 0
    assert np.array_equal(depth.ravel()[2:], np.rint(10_000 * dirs[2:, 2]).astype(np.uint16))


def test_generated_depth_round_trips_through_mcap_ingest_and_shards(depth_dataset):
    root, spec = depth_dataset
    trial = simulate(spec)
    src = read_recording(root / "src" / "red_light-0000.mcap")
    assert set(src.depth) == {a for f in trial.frames for a in f.agents}
    members = shard_members(root / "ds", schema.DEPTH_SUFFIX)
    assert len(members) == sum(len(f.agents) for f in trial.frames)
    for frame in trial.frames:
        key = schema.sample_key(trial.info.trial_id, frame.index)
        for agent, obs in frame.agents.items():
            got = decode_npy(members[f"{key}/{schema.member(schema.MEMBER_DEPTH, agent)}"])
            assert got.dtype == schema.DEPTH_DTYPE and got.shape == (30, 40)
            assert (
                np.abs(got.astype(np.int64) - obs.depth_mm.astype(np.int64)).max() <= 1
            )  # within 1 mm
            assert (got > 0).mean() > 0.3  # the road and the scene, not an empty image
    assert verify(root / "ds") == []


def test_depth_rides_with_the_camera_in_case_masks():
    assert schema.member_modality(schema.member(schema.MEMBER_DEPTH, "cav1")) == (
        "cav1",
        schema.MODALITY_RGB,
    )


def test_without_depth_the_trial_has_no_depth_channel():
    trial = simulate(TrialSpec("red_light", 0, 0, True, **SMALL))
    views = [obs for f in trial.frames for obs in f.agents.values()]
    assert views and all(obs.depth_mm is None for obs in views)
    assert all(kind != mp.DEPTH for _, kind in channel_layout(trial))


def test_ros2_depth_camera_is_read_as_millimetres_and_ingested(tmp_path):
    write_carla_bag(tmp_path / "bag.mcap", frames=3, depth=True)
    ingest(
        IngestConfig(
            sources=(str(tmp_path / "bag.mcap"),),
            out=str(tmp_path / "ds"),
            progress=False,
            min_shards=1,
        )
    )
    members = shard_members(tmp_path / "ds", schema.DEPTH_SUFFIX)
    assert len(members) == 3 and all(k.endswith("/ego.depth.npy") for k in members)
    for i, (_, data) in enumerate(sorted(members.items())):
        got, want = decode_npy(data).astype(np.float64), depth_metres(i) * 1000.0
        assert got[0, 0] == 0  # NaN: no return
        assert np.abs(got.ravel()[1:] - want.ravel()[1:]).max() <= 1.0


def _image_msg(values: np.ndarray, encoding: str, big: bool = False) -> SimpleNamespace:
    h, w = values.shape
    return SimpleNamespace(
        encoding=encoding,
        is_bigendian=big,
        height=h,
        width=w,
        step=w * values.dtype.itemsize,
        data=values.tobytes(),
    )


def test_ros2_depth_encodings():
    mm = np.array([[0, 1, 65535], [1234, 7, 9]], ">u2")
    assert np.array_equal(depth_image_mm(_image_msg(mm, "16UC1", big=True)), mm.astype(np.uint16))
    metres = np.array([[1.2344, -1.0, np.inf], [70.0, 0.0004, 3.0]], "<f4")
    assert depth_image_mm(_image_msg(metres, "32FC1")).tolist() == [[1234, 0, 0], [0, 0, 3000]]
    with pytest.raises(ValueError, match="not supported"):
        depth_image_mm(_image_msg(np.zeros((2, 2), np.uint8), "mono8"))


def test_verify_refuses_a_depth_member_that_is_not_uint16(tmp_path):
    bad = io.BytesIO()
    np.save(bad, np.zeros((3, 4), np.float32), allow_pickle=False)
    assert "not a 2-D" in shards.npy_problem(bad.getvalue(), schema.npy_layout("ego.depth.npy"))
    tar_path = tmp_path / "x.tar"
    with tarfile.open(tar_path, "w") as tar:
        info = tarfile.TarInfo("t-0000_000000.ego.depth.npy")
        info.size = len(bad.getvalue())
        tar.addfile(info, io.BytesIO(bad.getvalue()))
    with pytest.raises(ValueError, match="depth"):
        list(shards.checked_members(tar_path))
