"""Round trip (docs/architecture.md §4): generated trials → ingest → split → read back with the
plain webdataset library. Every manifest sample is there once, arrays equal what the generator
recorded, no key or trial is on both sides of a split, and a Case D test shard carries no LiDAR."""

import json

import numpy as np
import pytest
import webdataset as wds

from mmcd_data import schema
from mmcd_data.dataset.manifest import read_manifest
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest
from mmcd_data.inspect.verify import verify
from mmcd_data.mcap.trial_io import read_recording
from mmcd_data.sim.generate import GenerateConfig
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_data.split.trials import SplitConfig
from mmcd_data.split.trials import run as split

SCENARIOS = ("overtaking", "aerial_left_turn")


@pytest.fixture(scope="module")
def dataset(module_tmp_path):
    root = module_tmp_path
    paths = generate(
        GenerateConfig(
            out=root / "src",
            scenarios=SCENARIOS,
            trials=2,
            frames=4,
            background=2,
            workers=1,
            lidar=LidarSpec(channels=16, azimuths=64),
            camera=CameraSpec(width=48, height=32),
            progress=False,
        )
    )
    ingest(
        IngestConfig(
            sources=(str(root / "src"),), out=str(root / "ds"), progress=False, min_shards=2
        )
    )
    return root, paths


def read_all(urls):
    return list(wds.WebDataset(sorted(str(u) for u in urls), shardshuffle=False))


def test_every_manifest_sample_once_and_arrays_as_recorded(dataset):
    root, paths = dataset
    ds = root / "ds"
    rows = read_manifest(ds / schema.MANIFEST)
    got = read_all((ds / schema.SHARDS_DIR).glob("*.tar"))
    keys = [g["__key__"] for g in got]
    assert len(keys) == len(set(keys)) and sorted(keys) == [r["key"] for r in rows]
    by_key = {g["__key__"]: g for g in got}
    assert {r["scenario"] for r in rows} == set(SCENARIOS) and len(paths) == 4
    for path in paths:
        rec = read_recording(path)
        ego_t = [s.t_ns for s in rec.lidar["ego"]]
        trial_rows = [r for r in rows if r["trial_id"] == rec.info.trial_id]
        assert [r["t_ns"] for r in trial_rows] == ego_t  # a frame per ego scan, none dropped
        for r in trial_rows:
            sample, meta = by_key[r["key"]], json.loads(by_key[r["key"]]["meta.json"])
            for agent in r["agents"]:
                scan = next(s.value for s in rec.lidar[agent] if s.t_ns == r["t_ns"])
                image = next(s.value for s in rec.images[agent] if s.t_ns == r["t_ns"])
                assert np.array_equal(decode_npy(sample[f"{agent}.lidar.npy"]), scan)
                assert sample[f"{agent}.rgb.jpg"] == image
                assert meta["agents"][agent]["distance_m"] <= schema.DEFAULT_COMM_RANGE_M
            action = next(s.value for s in rec.actions if s.t_ns == r["t_ns"])
            assert int(sample["brake.cls"]) == r["brake"] == action["brake"] == meta["brake"]
            assert meta["hazard"] == next(s.value for s in rec.hazard if s.t_ns == r["t_ns"])
            actors = next(s.value for s in rec.actors if s.t_ns == r["t_ns"])
            assert actors["hazard"] == meta["hazard"]["actor"]
            if actors["hazard"] is None:
                assert schema.META_HAZARD_ACTOR not in meta
            else:
                box = meta[schema.META_HAZARD_ACTOR]
                assert box == next(a for a in actors["actors"] if a["id"] == actors["hazard"])
                assert (
                    box["class"] in schema.ACTOR_CLASSES
                    and len(box["center"]) == len(box["size"]) == 3
                )
    assert any(schema.META_HAZARD_ACTOR in json.loads(s["meta.json"]) for s in got)
    assert verify(ds) == []


def test_meta_lists_the_vehicles_near_the_ego_with_each_agent_s_lidar_returns_on_them(dataset):
    """The counts are the points of each agent's (here whole) scan inside the box: for the hazard
    they hold the generator's own hit count from geometry ids, and a few more where the box
    reaches the road."""
    root, paths = dataset
    compared = 0
    for sample in read_all((root / "ds" / schema.SHARDS_DIR).glob("*.tar")):
        meta = json.loads(sample["meta.json"])
        actors = meta[schema.META_ACTORS]
        ego_xy = np.asarray(meta["agents"]["ego"]["pose"])[:2, 3]
        assert actors and all(
            np.hypot(*(np.asarray(a["center"][:2]) - ego_xy)) <= schema.ACTOR_RANGE_M
            and set(a[schema.META_LIDAR_RETURNS]) == set(meta["agents"])
            for a in actors
        )
        hazard = meta.get(schema.META_HAZARD_ACTOR)
        if hazard is None:
            continue
        listed = next(a for a in actors if a["id"] == hazard["id"])
        for agent, counts in meta["hazard"]["agents"].items():
            in_box, hits = listed[schema.META_LIDAR_RETURNS][agent], counts["lidar_returns"]
            assert hits <= in_box <= hits + 4  # every hit, and the odd return off the road under it
            compared += counts["lidar_returns"] > 0
    assert compared  # some agent's LiDAR hit some hazard


def test_split_sides_disjoint_and_case_d_test_has_no_lidar(dataset):
    root, _ = dataset
    ds = root / "ds"
    split(SplitConfig(dataset=ds, cases=("D",), train=1, test=1, seed=0))
    case = ds / schema.CASES_DIR / "D"
    train = read_all((case / "train").glob("*.tar"))
    test = read_all((case / "test").glob("*.tar"))
    assert train and test
    train_keys, test_keys = {s["__key__"] for s in train}, {s["__key__"] for s in test}
    assert not train_keys & test_keys
    trial_of = lambda k: schema.parse_sample_key(k)[0]  # noqa: E731
    assert not {trial_of(k) for k in train_keys} & {trial_of(k) for k in test_keys}
    assert all(not k.endswith(schema.LIDAR_SUFFIX) for s in test for k in s)
    assert any(k.endswith(schema.LIDAR_SUFFIX) for s in train for k in s)
    assert train_keys | test_keys == {r["key"] for r in read_manifest(ds / schema.MANIFEST)}
    assert verify(ds) == []


def test_the_card_counts_the_frames_that_carry_the_auxiliary_targets_ground_truth(dataset):
    root, _ = dataset
    card = (root / "ds" / schema.DATASET_CARD).read_text()
    metas = [
        json.loads(s["meta.json"])
        for s in read_all((root / "ds" / schema.SHARDS_DIR).glob("*.tar"))
    ]
    assert "Ground truth for the auxiliary perception targets" in card
    for scenario in SCENARIOS:
        mine = [m for m in metas if m["scenario"] == scenario]
        boxes = sum(schema.META_HAZARD_ACTOR in m for m in mine)
        row = f"| {scenario} | {len(mine)} | {boxes} | {len(mine)} |"
        assert row in card, row
