"""The one seed from text (mmcd_data/io/text_seed.py) gives every site the seed its own digest
gave before, so the generator's trials, ingest's LiDAR subsets, the split, the loader's point
subsets, STG's detection noise and stress's draws are unchanged (docs/reliability.md §4)."""

from __future__ import annotations

import hashlib
import zlib

import numpy as np
import pytest

from mmcd_data import schema
from mmcd_data.io.text_seed import BLAKE2B_128, CRC32, seed_from_text
from mmcd_data.recording.sync import downsample
from mmcd_data.sim.simulate import trial_rng

TEXTS = ["", "overtaking", "left_turn/accident", "trial-0003/17/cav1", "ünïcode/ß", "a\0b"]


def sha256_64(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


@pytest.mark.parametrize("text", TEXTS)
def test_each_digest_is_the_one_its_sites_used(text):
    assert seed_from_text(text) == sha256_64(text)
    assert seed_from_text(text, digest=CRC32) == zlib.crc32(text.encode())
    blake = hashlib.blake2b(text.encode(), digest_size=16).digest()
    assert seed_from_text(text, digest=BLAKE2B_128) == int.from_bytes(blake, "little")


@pytest.mark.parametrize(
    ("seed", "scenario", "stratum"), [(0, "overtaking", "accident"), (7, "left_turn", "normal")]
)
def test_the_sites_texts_are_joined_as_they_were(seed, scenario, stratum):
    # the split's strata (split/trials.py)
    assert seed_from_text(seed, scenario, stratum) == sha256_64(f"{seed}/{scenario}/{stratum}")
    # STG's detection noise (families/object_graph.py), with a numpy frame number
    frame = np.int64(seed + 3)
    assert seed_from_text("stg", scenario, frame, "cav1") == sha256_64(
        f"stg/{scenario}/{frame}/cav1"
    )
    # stress's draws (evaluation/perturb.py): NUL-separated
    key = f"{scenario}-0001/000{seed}"
    blake = hashlib.blake2b(f"{seed}\0{stratum}\0{key}".encode(), digest_size=16).digest()
    assert seed_from_text(seed, stratum, key, sep="\0", digest=BLAKE2B_128) == int.from_bytes(
        blake, "little"
    )
    # the auxiliary-learnability bench's samples
    assert seed_from_text(key, seed, digest=CRC32) == zlib.crc32(f"{key}/{seed}".encode())


@pytest.mark.parametrize(("seed", "scenario", "index"), [(0, "overtaking", 0), (3, "left_turn", 9)])
def test_a_generated_trials_draws_are_unchanged(seed, scenario, index):
    before = np.random.default_rng(
        np.random.SeedSequence([seed, zlib.crc32(scenario.encode()), index])
    )
    assert np.array_equal(trial_rng(seed, scenario, index).random(16), before.random(16))


def test_ingests_lidar_subset_is_unchanged():
    points = np.zeros((500, len(schema.LIDAR_COLUMNS)), schema.LIDAR_DTYPE)
    points[:, 0] = np.arange(500)
    for text in ("overtaking-0000/cav1/1000", "x"):
        keep = np.sort(
            np.random.default_rng(sha256_64(text)).choice(500, 64, replace=False, shuffle=False)
        )
        assert np.array_equal(downsample(points, 64, text), points[keep])


def test_an_unknown_digest_is_refused():
    with pytest.raises(ValueError, match="unknown seed digest"):
        seed_from_text("x", digest="md5")
