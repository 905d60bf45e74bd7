"""The loader: batch contract, member filtering before reading, deterministic slots, case checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from support import model_fixtures as fx

from cli.errors import UserError
from mmcd_data import schema
from mmcd_data.errors import DataError
from mmcd_model.data import loader
from mmcd_model.data.case_folder import check_collaboration, check_modalities, open_split
from mmcd_model.nets.config import ModelConfig
from mmcd_model.training import train_order

# One intra-op thread (tests/conftest.py): on a shared 2-core runner more threads spin.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def spec(use_rgb=True, use_lidar=True, collaborative=True, **kw) -> loader.SampleSpec:
    return loader.SampleSpec(
        use_rgb,
        use_lidar,
        collaborative,
        kw.pop("max_agents", 5),
        kw.pop("image_shape", (16, 16)),
        kw.pop("lidar_points", 32),
        **kw,
    )


def test_batch_contract_shapes_masks_and_order(tmp_path):
    folder = fx.write_case(tmp_path, "C", agents=("ego", "cav2", "cav1"))
    split = open_split(folder / "train")
    batch = next(loader.eval_batches(split.shards, spec(), batch_size=4, workers=0))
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
    raw = next(
        loader.raw_samples([str(next(iter(sorted((folder / "train").glob("*.tar")))))], spec())
    )
    meta = json.loads(raw["meta.json"])
    t = loader.lidar_to_ego(meta, "cav1", True, "x")
    ego, cav = meta["agents"]["ego"], meta["agents"]["cav1"]
    # a point at the cav's LiDAR origin lands where the cav's LiDAR is, seen from the ego's LiDAR
    world = np.asarray(cav["pose"]) @ np.asarray(cav["lidar_mount"]) @ [0, 0, 0, 1]
    expected = np.linalg.inv(np.asarray(ego["pose"]) @ np.asarray(ego["lidar_mount"])) @ world
    np.testing.assert_allclose(t @ [0, 0, 0, 1], expected, atol=1e-5)
    assert abs(t[1, 3] - 2.0) < 1e-5  # cav1 is 2 m to the left in the fixture


def test_point_sampling_is_deterministic_and_pads():
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    a = loader.sample_points(pts, 6, "k/ego")
    assert np.array_equal(a, loader.sample_points(pts, 6, "k/ego"))
    assert len({tuple(r) for r in a}) == 6  # no repeats when there are enough points
    padded = loader.sample_points(pts, 25, "k/ego")
    assert padded.shape == (25, 4) and {tuple(r) for r in padded} == {tuple(r) for r in pts}
    assert not np.array_equal(loader.sample_points(pts, 6, "k/cav1"), a)


def test_rgb_only_loader_never_reads_lidar_bytes(tmp_path, monkeypatch):
    folder = fx.write_case(tmp_path, "C", corrupt_lidar=True)  # every lidar member is garbage
    split = open_split(folder / "train")
    with pytest.raises(UserError, match="not a plain .npy"):
        next(loader.eval_batches(split.shards, spec(), 4, 0))
    seen: list[str] = []
    keeps = loader.SampleSpec.keeps_member
    monkeypatch.setattr(
        loader.SampleSpec, "keeps_member", lambda self, f: seen.append(f) or keeps(self, f)
    )
    batches = list(loader.eval_batches(split.shards, spec(use_lidar=False), 4, 0))
    assert sum(len(b["key"]) for b in batches) == split.n_samples
    assert all("lidar" not in b and "lidar_mask" not in b for b in batches)
    assert any(f.endswith(schema.LIDAR_SUFFIX) for f in seen)  # offered by the tar reader ...
    raws = list(loader.raw_samples([str(s.path) for s in split.shards], spec(use_lidar=False)))
    assert not any(m.endswith(schema.LIDAR_SUFFIX) for r in raws for m in r)  # ... and never read


def test_solo_spec_keeps_only_the_ego(tmp_path):
    folder = fx.write_case(tmp_path, "A")
    split = open_split(folder / "test")
    batch = next(
        loader.eval_batches(split.shards, spec(use_lidar=False, collaborative=False), 2, 0)
    )
    assert batch["rgb"].shape[1] == 1 and batch["rgb_mask"].all()


def test_on_stride_keeps_one_phase_of_the_frames():
    frames = np.arange(7)
    assert loader.on_stride(frames, 3).tolist() == [True, False, False, True, False, False, True]
    assert (
        loader.on_stride(frames, 3, phase=4).tolist() == loader.on_stride(frames - 1, 3).tolist()
    )  # phase mod stride
    assert (
        loader.on_stride(frames, 1).all() and loader.on_stride(5, 5) and not loader.on_stride(5, 2)
    )


def test_frame_stride_filters_by_name():
    s = spec(frame_stride=3)
    assert s.keeps_member("left_turn-0001_000003.ego.rgb.jpg")
    assert not s.keeps_member("left_turn-0001_000004.meta.json")
    assert not s.keeps_member("left_turn-0001_000003.unknown.txt")


def _plan(n=24, stride=1, batch=4, world=1, chunks=1, seed=3):
    frames = np.arange(n) % 6
    return train_order.make_plan(np.arange(n), frames, stride, batch, world, chunks, seed)


def test_two_chunks_in_one_rank_equal_two_ranks_of_one_chunk():
    one, two = _plan(chunks=2), _plan(world=2)
    assert (
        one.steps == two.steps == 6 and one.chunk == two.chunk == 2 and one.slots == two.slots == 2
    )
    for batch_one, batch_two in zip(one.batches(1), two.batches(1)):
        single = [rows.tolist() for _, rows in one.rank_chunks(batch_one, 0, 2)]
        ranks = [rows.tolist() for r in (0, 1) for _, rows in two.rank_chunks(batch_two, r, 1)]
        assert single == ranks
    assert np.array_equal(one.batches(1), _plan(chunks=2).batches(1))  # deterministic
    assert not np.array_equal(one.batches(1), one.batches(2))  # reshuffled per epoch
    assert sorted(one.batches(1).ravel().tolist()) == list(range(24))  # one pass per epoch
    g1, g2 = one.generator(1, 2, 0), one.generator(1, 2, 0)
    assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))
    assert not torch.equal(
        torch.rand(3, generator=one.generator(1, 2, 1)),
        torch.rand(3, generator=one.generator(1, 2, 0)),
    )


def test_batch_must_split_into_slots():
    with pytest.raises(UserError, match=r"batch size 6 must be a multiple of ranks × chunks = 4"):
        _plan(batch=6, world=2, chunks=2)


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
    # a config.json that does not name a known case is refused, never read around to the name
    config = d / schema.RESOLVED_CONFIG
    for record, problem in [
        ({"solo": True}, "no 'case' (case folder config)"),
        ({"case": {"name": "B"}}, "'case' is an object, not a string"),
        ({"case": "B", "solo": "yes"}, "'solo' is a string, not true or false"),
        ({"case": "E"}, "unknown case 'E'"),
    ]:
        config.write_text(json.dumps(record))
        with pytest.raises(DataError) as refused:
            open_split(d / "test")
        assert str(refused.value).startswith(f"{config}: {problem}")
    config.write_text("{not json")
    with pytest.raises(DataError, match="config.json: not a JSON case folder config"):
        open_split(d / "test")
    config.write_text(json.dumps({"case": "B"}))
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


def test_frame_stride_rotates_per_epoch_so_every_frame_is_used():
    plan = _plan(stride=2, batch=2)
    assert plan.n_samples == 12 and plan.steps == 6
    epochs = [set(plan.batches(e).ravel().tolist()) for e in (0, 1)]
    assert {i % 6 % 2 for i in epochs[0]} == {0} and {i % 6 % 2 for i in epochs[1]} == {1}
    assert len(epochs[0] | epochs[1]) == 24  # two epochs of stride 2 see all 24 frames once


def test_learning_rate_warms_up_then_decays_to_zero():
    lr = [train_order.learning_rate(1e-3, "cosine", 0.1, s, 100) for s in range(100)]
    assert lr[0] == pytest.approx(1e-4) and lr[9] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lr[9:], lr[10:])) and lr[-1] < 1e-6
    assert train_order.learning_rate(1e-3, "constant", 0.1, 5, 100) == 1e-3
