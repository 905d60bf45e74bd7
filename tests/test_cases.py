"""Case masks of paper §IV-A applied physically to samples, manifests and shards."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from mmcd_data import cases, samples, schema

REPO = Path(__file__).resolve().parents[1]


def sample(agents=("ego", "cav1", "cav2")) -> dict:
    s = {"__key__": "overtaking-0000_000003", schema.MEMBER_BRAKE: b"1"}
    for a in agents:
        s[schema.member(schema.MEMBER_RGB, a)] = f"jpeg-{a}".encode()
        s[schema.member(schema.MEMBER_LIDAR, a)] = f"npy-{a}".encode()
    meta = {
        "scenario": "overtaking", "brake_raw": 0.9,
        "agents": {a: {"speed": 1.0, "distance_m": 0.0, "modalities": ["lidar", "rgb"]} for a in agents},
        "hazard": {"actor": 7, "agents": {a: {"lidar_returns": 3, "pixels": 10} for a in agents}},
    }
    s[schema.MEMBER_META] = samples.encode_json(meta)
    return s


def test_cases_toml_agrees_with_schema():
    declared = tomllib.loads((REPO / "manifests" / "cases.toml").read_text())
    assert set(declared["modalities"]) == set(schema.MODALITIES)
    assert declared["solo_agents"] == [schema.EGO]
    got = {n: (frozenset(c["train"]), frozenset(c["test"])) for n, c in declared["cases"].items()}
    assert got == schema.CASE_MODALITIES


@pytest.mark.parametrize("c", schema.ALL_CASES, ids=lambda c: c.folder)
def test_mask_keeps_exactly_the_allowed_members(c):
    for split in schema.SPLITS:
        masked = cases.mask_sample(sample(), c, split)
        assert masked["__key__"] == "overtaking-0000_000003"
        assert masked[schema.MEMBER_BRAKE] == b"1" and schema.MEMBER_META in masked
        agents = [schema.EGO] if c.solo else ["ego", "cav1", "cav2"]
        expected = {schema.member(schema.MEMBER_BY_MODALITY[m], a) for a in agents for m in c.modalities(split)}
        assert set(masked) - {"__key__", schema.MEMBER_BRAKE, schema.MEMBER_META} == expected
        for name in expected:
            assert masked[name] == sample()[name]


def test_case_d_test_has_no_lidar_but_train_has():
    d = schema.case("D")
    assert not any(n.endswith(schema.LIDAR_SUFFIX) for n in cases.mask_sample(sample(), d, "test"))
    assert sum(n.endswith(schema.LIDAR_SUFFIX) for n in cases.mask_sample(sample(), d, "train")) == 3


def test_solo_meta_lists_only_the_ego():
    masked = cases.mask_sample(sample(), schema.case("C-solo"), "train")
    meta = json.loads(masked[schema.MEMBER_META])
    assert list(meta["agents"]) == [schema.EGO] and meta["brake_raw"] == 0.9
    assert list(meta["hazard"]["agents"]) == [schema.EGO]
    assert all(n.startswith("ego.") for n in masked if n not in ("__key__", schema.MEMBER_META, schema.MEMBER_BRAKE))


def test_meta_names_only_the_kept_modalities():
    s = sample()
    # Case C keeps everything: meta.json is the very same bytes.
    assert cases.mask_sample(s, schema.case("C"), "test")[schema.MEMBER_META] == s[schema.MEMBER_META]
    meta = json.loads(cases.mask_sample(s, schema.case("D"), "test")[schema.MEMBER_META])
    assert {a: v["modalities"] for a, v in meta["agents"].items()} == {a: ["rgb"] for a in ("ego", "cav1", "cav2")}


def test_an_unknown_member_is_an_error_not_a_silent_drop():
    s = {**sample(), "cav1.depth.png": b"x"}
    with pytest.raises(ValueError, match="unexpected sample member 'cav1.depth.png'"):
        cases.mask_sample(s, schema.case("A"), "train")
