"""The decoded cache: the same batch as decoding, rebuilt on a changed shard, verified on open."""

from __future__ import annotations

import errno

from support import model_fixtures as fx
import numpy as np
import pytest
import torch

from cli.errors import UserError
from mmcd_model.data import cache, loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.nets.config import ModelConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _spec(roi=()):
    mcfg = ModelConfig(
        image_size=48, image_height=32, lidar_points=48, keypoints=(32, 16), lidar_roi=roi
    )
    return loader.spec_for(mcfg)


def test_cached_batch_equals_decoded_batch(tmp_path):
    split = open_split(fx.write_case(tmp_path, "C", agents=("ego", "cav2", "cav1")) / "train")
    spec = _spec(roi=(-50.0, 50.0, -50.0, 50.0, -5.0, 5.0))
    c = cache.open_or_build(split, spec, tmp_path / "cache")
    assert len(c) == split.n_samples == 24 and c.arrays["rgb"].dtype == np.uint8
    rows = np.array([5, 0, 17, 3])
    decoded = {s["key"]: s for s in loader.decoded([str(s.path) for s in split.shards], spec)}
    expected = loader.collate([decoded[c.keys[i]] for i in rows])
    got = c.batch(rows)
    assert got["key"] == expected["key"] and got["scenario"] == expected["scenario"]
    for name in ("rgb", "rgb_mask", "lidar", "lidar_mask", "lidar_to_ego", "brake"):
        assert got[name].dtype == expected[name].dtype and torch.equal(got[name], expected[name]), (
            name
        )
    assert got["rgb"].shape == (4, 5, 3, 32, 48)


def test_changed_shard_rebuilds_and_damaged_cache_is_refused(tmp_path):
    folder = fx.write_case(tmp_path, "A")
    spec = _spec()
    first = cache.open_or_build(open_split(folder / "train"), spec, tmp_path / "cache")
    assert (
        cache.open_or_build(open_split(folder / "train"), spec, tmp_path / "cache").folder
        == first.folder
    )
    shard = sorted((folder / "train").glob("*.tar"))[0]
    members = fx.sample(
        "overtaking-0000", "overtaking", 0, ("ego", "cav1", "cav2"), fx.schema.case("A"), "train"
    )
    changed = {k: v for k, v in members.items()}
    fx.write_tar(shard, changed)  # a different shard: one sample instead of three
    rebuilt = cache.open_or_build(open_split(folder / "train"), spec, tmp_path / "cache")
    assert rebuilt.folder != first.folder and len(rebuilt) == len(first) - 2
    rgb = rebuilt.folder / "rgb.npy"
    damaged = bytearray(rgb.read_bytes())
    damaged[-1] ^= 0xFF
    rgb.write_bytes(bytes(damaged))
    with pytest.raises(UserError, match=r"rgb.npy: cache array is missing or damaged"):
        cache.open_or_build(open_split(folder / "train"), spec, tmp_path / "cache")
    assert not list((tmp_path / "cache").glob(".*.partial"))


def test_full_disk_is_an_error_before_any_write(tmp_path, monkeypatch):
    """A memory-mapped write into a sparse file on a full disk is a SIGBUS, not an exception:
    the arrays are reserved first, so a full disk is a UserError and leaves no folder behind."""
    split = open_split(fx.write_case(tmp_path, "A") / "train")
    written = []
    decode = cache.decode_sample_uint8
    monkeypatch.setattr(cache, "decode_sample_uint8", lambda *a: written.append(1) or decode(*a))

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(cache.os, "posix_fallocate", full)
    with pytest.raises(
        UserError,
        match=r"cache/A-train-\w+: cannot reserve .* MiB for the decoded cache array "
        r".*No space left",
    ):
        cache.open_or_build(split, _spec(), tmp_path / "cache")
    assert written == [] and list((tmp_path / "cache").iterdir()) == []
    monkeypatch.undo()
    assert len(cache.open_or_build(split, _spec(), tmp_path / "cache")) == split.n_samples


def test_the_cache_root_is_the_given_folder_else_the_run_folders_own(tmp_path):
    run = tmp_path / "run"
    assert cache.cache_root(None, run) == run / "cache"
    assert cache.cache_root("", str(run)) == run / "cache"  # a preset's unset `cache`
    assert cache.cache_root(tmp_path / "shared", run) == tmp_path / "shared"
    assert cache.cache_root(str(tmp_path / "shared"), run) == tmp_path / "shared"
