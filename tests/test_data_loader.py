"""The loader: batch contract, member filtering before reading, deterministic slots, case checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import model_fixtures as fx
from cli.errors import UserError
from mmcd_data import schema
from mmcd_model import data, slots
from mmcd_model.case_folder import check_collaboration, check_modalities, open_split
from mmcd_model.config import ModelConfig

# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")



def spec(use_rgb=True, use_lidar=True, collaborative=True, **kw) -> data.SampleSpec:
    return data.SampleSpec(use_rgb, use_lidar, collaborative, kw.pop("max_agents", 5), kw.pop("image_size", 16),
                           kw.pop("lidar_points", 32), **kw)


def test_batch_contract_shapes_masks_and_order(tmp_path):
    folder = fx.write_case(tmp_path, "C", agents=("ego", "cav2", "cav1"))
    split = open_split(folder / "train")
    batch = next(data.eval_batches(split.shards, spec(), batch_size=4, workers=0))
    assert batch["rgb"].shape == (4, 5, 3, 16, 16) and batch["rgb"].dtype == torch.float32
    assert batch["lidar"].shape == (4, 5, 32, 4)
    assert batch["lidar_to_ego"].shape == (4, 5, 4, 4)
    assert batch["rgb_mask"].tolist()[0] == [True, True, True, False, False]
    assert batch["lidar_mask"].tolist()[0] == [True, True, True, False, False]
    assert batch["brake"].tolist() == [1.0, 0.0, 0.0, 1.0]  # frames 0..3, brake every 3rd
    assert batch["key"][0] == "overtaking-0000_000000" and batch["scenario"][0] == "overtaking"
    assert torch.equal(batch["lidar_to_ego"][0, 0], torch.eye(4))
    assert torch.equal(batch["lidar_to_ego"][0, 3], torch.eye(4))  # padding
    # ImageNet-normalised: a red brake frame has a high red channel, a low blue one
    assert batch["rgb"][0, 0, 0].mean() > 0.5 and batch["rgb"][0, 0, 2].mean() < 0.0


def test_lidar_to_ego_follows_poses_and_mounts(tmp_path):
    folder = fx.write_case(tmp_path, "C", agents=("ego", "cav1"))
    raw = next(data.raw_samples([str(next(iter(sorted((folder / "train").glob("*.tar")))))], spec()))
    meta = json.loads(raw["meta.json"])
    t = data.lidar_to_ego(meta, "cav1", True, "x")
    ego, cav = meta["agents"]["ego"], meta["agents"]["cav1"]
    # a point at the cav's LiDAR origin lands where the cav's LiDAR is, seen from the ego's LiDAR
    world = np.asarray(cav["pose"]) @ np.asarray(cav["lidar_mount"]) @ [0, 0, 0, 1]
    expected = np.linalg.inv(np.asarray(ego["pose"]) @ np.asarray(ego["lidar_mount"])) @ world
    np.testing.assert_allclose(t @ [0, 0, 0, 1], expected, atol=1e-5)
    assert abs(t[1, 3] - 2.0) < 1e-5  # cav1 is 2 m to the left in the fixture


def test_point_sampling_is_deterministic_and_pads():
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    a = data.sample_points(pts, 6, "k/ego")
    assert np.array_equal(a, data.sample_points(pts, 6, "k/ego"))
    assert len({tuple(r) for r in a}) == 6  # no repeats when there are enough points
    padded = data.sample_points(pts, 25, "k/ego")
    assert padded.shape == (25, 4) and {tuple(r) for r in padded} == {tuple(r) for r in pts}
    assert not np.array_equal(data.sample_points(pts, 6, "k/cav1"), a)


def test_rgb_only_loader_never_reads_lidar_bytes(tmp_path, monkeypatch):
    folder = fx.write_case(tmp_path, "C", corrupt_lidar=True)  # every lidar member is garbage
    split = open_split(folder / "train")
    with pytest.raises(UserError, match="not a plain .npy"):
        next(data.eval_batches(split.shards, spec(), 4, 0))
    seen: list[str] = []
    keeps = data.SampleSpec.keeps_member
    monkeypatch.setattr(data.SampleSpec, "keeps_member", lambda self, f: seen.append(f) or keeps(self, f))
    batches = list(data.eval_batches(split.shards, spec(use_lidar=False), 4, 0))
    assert sum(len(b["key"]) for b in batches) == split.n_samples
    assert all("lidar" not in b and "lidar_mask" not in b for b in batches)
    assert any(f.endswith(schema.LIDAR_SUFFIX) for f in seen)  # offered by the tar reader ...
    raws = list(data.raw_samples([str(s.path) for s in split.shards], spec(use_lidar=False)))
    assert not any(m.endswith(schema.LIDAR_SUFFIX) for r in raws for m in r)  # ... and never read


def test_solo_spec_keeps_only_the_ego(tmp_path):
    folder = fx.write_case(tmp_path, "A")
    split = open_split(folder / "test")
    batch = next(data.eval_batches(split.shards, spec(use_lidar=False, collaborative=False), 2, 0))
    assert batch["rgb"].shape[1] == 1 and batch["rgb_mask"].all()


def test_frame_stride_filters_by_name():
    s = spec(frame_stride=3)
    assert s.keeps_member("left_turn-0001_000003.ego.rgb.jpg")
    assert not s.keeps_member("left_turn-0001_000004.meta.json")
    assert not s.keeps_member("left_turn-0001_000003.unknown.txt")


def _keys(steps):
    return [sorted(k for chunk in step for k in chunk["key"]) for step in steps]


def test_two_slots_in_one_rank_equal_two_ranks_of_one_slot(tmp_path):
    folder = fx.write_case(tmp_path, "A", per_shard=2)
    shards = open_split(folder / "train").shards
    s = spec(use_lidar=False)
    one = slots.make_plan(shards, s, batch_size=4, world_size=1, workers=2, seed=3, shuffle_buffer=4)
    two = slots.make_plan(shards, s, batch_size=4, world_size=2, workers=1, seed=3, shuffle_buffer=4)
    assert one.steps == two.steps == 6 and one.chunk == two.chunk == 2
    single = _keys(slots.train_steps(one, epoch=1, rank=0, workers=2))
    r0, r1 = (list(slots.train_steps(two, epoch=1, rank=r, workers=1)) for r in (0, 1))
    union = [sorted(a[0]["key"] + b[0]["key"]) for a, b in zip(r0, r1)]
    assert single == union
    assert _keys(slots.train_steps(one, epoch=1, rank=0, workers=2)) == single  # deterministic
    assert _keys(slots.train_steps(one, epoch=2, rank=0, workers=2)) != single  # reshuffled per epoch
    every = {k for step in single for k in step}
    assert len(every) >= 0.75 * one.n_samples  # about one pass per epoch


def test_too_few_shards_for_ranks_and_workers(tmp_path):
    folder = fx.write_case(tmp_path, "A", per_shard=100)  # one shard per split
    shards = open_split(folder / "train").shards
    with pytest.raises(UserError, match=r"1 shards cannot feed 2 ranks × 2 loader workers = 4 slots"):
        slots.make_plan(shards, spec(), 4, world_size=2, workers=2, seed=0, shuffle_buffer=0)


def test_case_checks(tmp_path):
    d = fx.write_case(tmp_path, "D")
    test_split = open_split(d / "test")
    assert test_split.case.name == "D" and test_split.modalities == {"rgb"}
    assert open_split(d / "train").modalities == {"rgb", "lidar"}
    student = ModelConfig.for_case(test_split.case, "test")
    check_modalities(test_split, frozenset({"rgb"}), exact=True)
    teacher = frozenset({"rgb", "lidar"})
    with pytest.raises(UserError, match="needs lidar.*wrong case"):
        check_modalities(test_split, teacher, exact=True)
    c = open_split(fx.write_case(tmp_path, "C") / "test")
    with pytest.raises(UserError, match="wrong case"):
        check_modalities(c, frozenset({"rgb"}), exact=True)
    with pytest.raises(UserError, match="does not match a solo"):
        check_collaboration(c, collaborative=False)
    assert student.use_rgb and not student.use_lidar


def test_case_folder_errors(tmp_path):
    d = fx.write_case(tmp_path, "D", config=False)
    assert open_split(d / "test").case.name == "D"  # from the folder name
    (d / schema.RESOLVED_CONFIG).write_text(json.dumps({"case": "B"}))
    assert open_split(d / "test").case.name == "B"  # the saved config wins over the name
    bad = tmp_path / "cases" / "weird"
    (bad / "test").mkdir(parents=True)
    with pytest.raises(UserError, match="not a case folder"):
        open_split(bad / "test")
    lying = open_split(d / "train")  # config says B (LiDAR only) but shards carry RGB
    with pytest.raises(UserError, match="hold rgb which case B masks"):
        check_modalities(lying, frozenset({"lidar"}), exact=False)
    (d / "train" / "part-00000.tar").write_bytes(b"not a tar")
    with pytest.raises(UserError, match="part-00000.tar: not a readable tar"):
        open_split(d / "train")


def test_frame_stride_rotates_per_epoch_so_every_frame_is_used(tmp_path):
    folder = fx.write_case(tmp_path, "A", per_shard=4)
    plan = slots.make_plan(open_split(folder / "train").shards, spec(use_lidar=False, frame_stride=2), batch_size=2,
                          world_size=1, workers=0, seed=0, shuffle_buffer=0)
    assert plan.n_samples == 12 and plan.steps == 6
    epochs = [{k for step in slots.train_steps(plan, e, 0, 0) for c in step for k in c["key"]} for e in (0, 1)]
    assert {data.frame_of(k) % 2 for k in epochs[0]} == {0} and {data.frame_of(k) % 2 for k in epochs[1]} == {1}
    assert len(epochs[0] | epochs[1]) == 24  # two epochs of stride 2 see all 24 frames once
