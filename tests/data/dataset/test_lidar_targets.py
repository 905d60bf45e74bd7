"""Training targets from the recording's own LiDAR (mmcd_data.dataset.lidar_targets,
docs/data-contract.md
§4.3): a known point lands at its pixel and depth and in its bird's-eye cell; `split` writes them
into the train split of every case with RGB and nowhere else; a sample without a LiDAR gets none
and the card and `fit` say so; the heads change the loss, not the deployed model, and resume
exactly."""

from __future__ import annotations

import json

from support import model_fixtures as fx
import numpy as np
import pytest
import torch
from support.split_fixtures import build_dataset

from mmcd_data import schema
from mmcd_data.dataset import card, lidar_targets, manifest, samples, shards
from mmcd_data.inspect.verify import verify
from mmcd_data.split import cases
from mmcd_data.split.trials import SplitConfig, run
from mmcd_model.data import loader
from mmcd_model.data.batch import model_view
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation import evaluate
from mmcd_model.nets import auxiliary
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.model import build_model
from mmcd_model.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CAMERA = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}
# camera (optical: z forward, x right, y down) → base_link, 1 m forward and 1.5 m up
CAMERA_MOUNT = np.array(
    [[0.0, 0.0, 1.0, 1.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.5], [0.0, 0.0, 0.0, 1.0]]
)
LIDAR_MOUNT = np.array(fx.lidar_mount(2.0))
LIDAR = {"depth": 1.0, "occupancy": 1.0}


def _meta(poses: dict[str, np.ndarray]) -> dict:
    return {
        "agents": {
            a: {
                "pose": p.tolist(),
                "lidar_mount": LIDAR_MOUNT.tolist(),
                "camera_mount": CAMERA_MOUNT.tolist(),
                "camera": CAMERA,
            }
            for a, p in poses.items()
        }
    }


def test_a_point_lands_at_its_pixel_and_depth_the_nearest_one_wins():
    # base_link (11, -1, 1): 10 m ahead of the camera, 1 m right, 0.5 m below it, i.e. optical
    # (1, 0.5, 10) → pixel (500 · 0.1 + 320, 500 · 0.05 + 240) = (370, 265) of 640 × 480
    near = np.array([11.0, -1.0, 1.0]) - LIDAR_MOUNT[:3, 3]  # in the LiDAR frame
    far = np.array([21.0, -2.0, 0.5]) - LIDAR_MOUNT[:3, 3]  # optical (2, 1, 20): the same pixel
    behind = np.array([-5.0, 0.0, 1.0]) - LIDAR_MOUNT[:3, 3]
    cloud = np.array([[*far, 0.0], [*near, 0.0], [*behind, 0.0]], np.float32)
    out = lidar_targets.sample_lidar_targets(
        {"ego": cloud}, _meta({"ego": np.eye(4)}), ["ego"], "t"
    )
    depth = out["ego.target_depth.npy"]
    assert depth.shape == schema.TARGET_DEPTH_SHAPE and depth.dtype == schema.DEPTH_DTYPE
    row, col = int(265 / 480 * 48), int(370 / 640 * 64)
    assert depth[row, col] == 10000  # mm, the nearer of the two
    assert np.count_nonzero(depth) == 1  # the point behind the camera is nowhere
    encoded = samples.encode_array(depth)
    assert shards.npy_problem(encoded, schema.npy_layout("ego.target_depth.npy")) is None


def test_every_agents_returns_land_in_their_cell_of_the_ego_frame():
    yaw = np.pi / 2
    cav = np.array(fx.pose(20.0, 5.0, yaw))  # 20 m ahead, 5 m left, facing left
    # 3 m ahead of cav1 at 1 m, 0 m and 4 m above its ground: world (20, 8) → cell (10, 11)
    cloud = np.array(
        [[3, 0, -1, 0], [3, 0, -2, 0], [3, 0, 2, 0], [3, 0, 2, 0], [100, 0, -1, 0]], np.float32
    )
    meta = _meta({"ego": np.eye(4), "cav1": cav})
    grid = lidar_targets.sample_lidar_targets({"cav1": cloud}, meta, [], "t")[
        schema.MEMBER_TARGET_OCCUPANCY
    ]
    assert grid.shape == schema.OCCUPANCY_SHAPE and grid.dtype == schema.OCCUPANCY_DTYPE
    assert grid[:, 10, 11].tolist() == [1, 1, 2]  # the road, a vehicle's height, above
    assert grid.sum() == 4  # 100 m ahead is off the grid


def test_only_a_vehicle_high_thing_is_occupied_a_wall_is_seen_and_not():
    grid = torch.zeros(1, *schema.OCCUPANCY_SHAPE, dtype=torch.uint8)
    grid[0, :, 0, 0] = torch.tensor([3, 5, 0])  # road and a car's side
    grid[0, :, 0, 1] = torch.tensor([2, 9, 4])  # a wall: returns above a vehicle's height
    grid[0, :, 0, 2] = torch.tensor([0, 1, 0])  # one stray return
    grid[0, :, 0, 3] = torch.tensor([6, 0, 0])  # free road
    occupied, seen = auxiliary.occupancy_truth(grid)
    assert occupied[0, :5].tolist() == [True, False, False, False, False]
    assert seen[0, :5].tolist() == [True, True, True, True, False]


def test_a_sample_without_lidar_or_mounts_gets_no_targets():
    meta = _meta({"ego": np.eye(4)})
    assert lidar_targets.sample_lidar_targets({}, meta, ["ego"], "t") == {}
    del meta["agents"]["ego"]["camera_mount"]
    cloud = np.zeros((4, 4), np.float32)
    got = lidar_targets.sample_lidar_targets({"ego": cloud}, meta, ["ego"], "t")
    assert set(got) == {schema.MEMBER_TARGET_OCCUPANCY}  # a grid, but no camera to project into


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "ds"
    build_dataset(root, {"overtaking": [True, False], "left_turn": [True, False]})
    return root


def _members(folder):
    found = {}
    for split in schema.SPLITS:
        found[split] = {n for t in (folder / split).glob("*.tar") for s in shards.iter_shard(t)
                        for n in s if not n.startswith("__")}  # fmt: skip
    return found


def test_split_writes_targets_into_the_train_splits_of_cases_with_rgb_only(dataset):
    run(SplitConfig(dataset=dataset, cases=("A", "B", "D", "C-solo"), train=1, test=1))
    root = dataset / schema.CASES_DIR
    a, b, d, solo = (_members(root / c) for c in ("A", "B", "D", "C-solo"))
    depth = {n for n in a["train"] if n.endswith(schema.TARGET_DEPTH_SUFFIX)}
    assert depth == {f"{n.split('.')[0]}.target_depth.npy" for n in a["train"] if "rgb" in n}
    assert schema.MEMBER_TARGET_OCCUPANCY in a["train"] and not a["train"] & {
        n for n in a["train"] if n.endswith(schema.LIDAR_SUFFIX)
    }  # Case A keeps no LiDAR byte: the targets come from the parent sample's
    for found in (a, b, d, solo):
        assert not any("target" in n for n in found["test"])
    assert not any("target" in n for n in b["train"])  # a LiDAR-only case trains no RGB model
    assert {n for n in solo["train"] if "target" in n} == {
        "ego.target_depth.npy",
        schema.MEMBER_TARGET_OCCUPANCY,
    }
    rows = manifest.read_manifest(root / "A" / schema.MANIFEST)
    assert {tuple(r["modalities"]) for r in rows} == {("rgb",)}  # a target is no modality
    text = (root / "A" / schema.DATASET_CARD).read_text()
    assert "Training targets from the LiDAR" in text and "`target_occupancy.npy`" in text
    assert verify(dataset) == []
    config = json.loads((root / "A" / schema.RESOLVED_CONFIG).read_text())
    assert config["command"]["lidar_targets"] is True


def test_no_lidar_targets_and_a_dataset_without_lidar_give_none_and_the_card_says_so(dataset):
    run(SplitConfig(dataset=dataset, cases=("A",), train=1, test=1, lidar_targets=False))
    assert not any("target" in n for n in _members(dataset / schema.CASES_DIR / "A")["train"])
    # a sample whose agents have cameras and no LiDAR (an RGB-only recording): no targets
    sample = next(shards.iter_shard(sorted((dataset / schema.SHARDS_DIR).glob("*.tar"))[0]))
    rgb_only = {k: v for k, v in sample.items() if not k.endswith(schema.LIDAR_SUFFIX)}
    masked = cases.mask_sample(rgb_only, schema.case("A"), "train", targets=True)
    assert not any("target" in n for n in masked)
    rows = [{"trial_id": "t", "scenario": "s", "sizes": dict.fromkeys(masked, 1)}]
    assert card.lidar_target_counts(rows)["s"] == {
        "trials": 1,
        "depth_trials": 0,
        "occupancy_trials": 0,
        "images_with_depth": "0 %",
    }


def test_a_target_is_never_allowed_in_a_test_split_and_must_have_its_layout(tmp_path):
    for name in ("ego.target_depth.npy", schema.MEMBER_TARGET_OCCUPANCY):
        assert cases.member_allowed(name, schema.case("A"), "train")
        assert not cases.member_allowed(name, schema.case("D"), "test")
        assert not cases.member_allowed(name, schema.case("B"), "train")
    assert not cases.member_allowed("cav1.target_depth.npy", schema.case("C", solo=True), "train")
    wrong = samples.encode_array(np.zeros((3, 4), schema.DEPTH_DTYPE))
    assert "not a (48, 64)" in shards.npy_problem(wrong, schema.npy_layout("ego.target_depth.npy"))


# --- the heads ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(module_tmp_path):
    root = module_tmp_path
    made = {
        name: fx.write_case(root / "lidar", name, lidar_targets=True, visible_to=("cav1",))
        for name in ("A", "C")
    }
    both = fx.write_case(root / "both", "A", lidar_targets=True, ground_truth=True)
    bare = fx.write_case(root / "bare", "A")
    return made, both, bare, fx.tiny_preset(root / "tiny.toml", epochs=2)


def _fit(case, out, preset, **kw):
    return train.run(train.fit_config(str(case), str(out), str(preset), **kw))


def test_the_depth_target_pools_to_the_trunk_map_mean_and_nearest():
    mm = torch.zeros(1, 4, 4, dtype=torch.int32)
    mm[0, 0, 0], mm[0, 0, 1], mm[0, 3, 3] = 2000, 8000, 5000  # two returns in cell (0, 0)
    truth, hit = auxiliary.depth_truth(mm, (2, 2))
    assert hit.tolist() == [[[True, False], [False, True]]]
    assert torch.allclose(truth[0, :, 0, 0], torch.log(torch.tensor([4.0, 2.0])))  # √(2·8), 2
    assert torch.allclose(truth[0, :, 1, 1], torch.log(torch.tensor([5.0, 5.0])))


def test_heads_change_the_loss_and_not_the_deployed_model(world, tmp_path):
    made, _, _, preset = world
    cfg = train.fit_config(str(made["A"]), "unused", str(preset), aux=LIDAR)
    mcfg = train.model_config(cfg, schema.case("A"))
    split = open_split(made["A"] / "train")
    batch = next(loader.eval_batches(split.shards, loader.spec_for(mcfg, targets=True), 6, 0))
    assert batch[BK.TARGET_DEPTH_KNOWN][:, :3].all() and batch[BK.TARGET_OCCUPANCY_KNOWN].all()
    assert batch[BK.TARGET_DEPTH].gt(0).any() and batch[BK.TARGET_OCCUPANCY][:, 0].gt(0).any()
    torch.manual_seed(0)
    model = build_model(mcfg).eval()
    heads = auxiliary.AuxiliaryHeads(mcfg.trunk_shape.channels, mcfg.rgb_feature_dim, lidar=True)
    with_heads = auxiliary.TrainingModel(model, heads, train.active_aux(cfg, mcfg)).eval()
    with torch.no_grad():
        logits, terms = with_heads(model_view(batch, mcfg), {k: batch[k] for k in BK.TARGET_KEYS})
        assert torch.equal(logits, model(model_view(batch, mcfg)))
    assert set(terms) == {"depth", "occupancy"} and all(float(t) > 0 for t in terms.values())

    _fit(made["A"], tmp_path / "aux", preset, aux=LIDAR)
    _fit(made["A"], tmp_path / "plain", preset)
    best = ck.read_checkpoint(tmp_path / "aux" / "best.pt")
    plain = ck.read_checkpoint(tmp_path / "plain" / "best.pt")
    assert (
        "heads" not in best
        and "depth.weight" in ck.read_checkpoint(tmp_path / "aux" / "last.pt")["heads"]
    )
    assert best["model"].keys() == plain["model"].keys()
    assert best["metrics"]["history"][0]["loss"] != plain["metrics"]["history"][0]["loss"]
    test = str(made["A"] / "test")
    got = [
        evaluate.run(
            evaluate.EvalConfig(str(tmp_path / r / "best.pt"), test, str(tmp_path / f"{r}.json"))
        )
        for r in ("aux", "plain")
    ]
    assert got[0]["ps_bytes"] == got[1]["ps_bytes"]


def test_a_run_with_the_lidar_heads_resumes_exactly(world, tmp_path, monkeypatch):
    made, _, _, preset = world
    recipe = dict(aux=LIDAR, lr_schedule="cosine", warmup=0.2)
    _fit(made["C"], tmp_path / "straight", preset, **recipe)
    fx.interrupted_then_resumed(
        lambda resume: _fit(made["C"], tmp_path / "stopped", preset, resume=resume, **recipe),
        monkeypatch,
    )
    a = ck.read_checkpoint(tmp_path / "straight" / "last.pt")
    b = ck.read_checkpoint(tmp_path / "stopped" / "last.pt")
    for part in ("model", "heads"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    assert "occupancy.weight" in a["heads"]


def test_lidar_heads_without_ground_truth_train_only_where_no_ground_truth_head_does(
    world, tmp_path, capsys
):
    made, both, bare, preset = world
    asked = {"cell": 1.0, "state": 1.0, **LIDAR, "lidar_heads": "without_ground_truth"}
    _fit(both, tmp_path / "both", preset, aux=asked, epochs=1)
    _fit(made["A"], tmp_path / "lidar", preset, aux=asked, epochs=1)
    _fit(bare, tmp_path / "bare", preset, aux=asked, epochs=1)
    active = {
        r: json.loads((tmp_path / r / schema.RESOLVED_CONFIG).read_text())["aux_active"]
        for r in ("both", "lidar", "bare")
    }
    assert (active["both"]["cell"], active["both"]["depth"]) == (1.0, 0.0)  # the simulator's
    assert (active["lidar"]["cell"], active["lidar"]["depth"]) == (0.0, 1.0)  # the LiDAR's
    assert not any(v for k, v in active["bare"].items() if k != "lidar_heads")
    said = capsys.readouterr().err
    assert "auxiliary heads depth off: no sample of" in said and "target_depth.npy" in said
    with pytest.raises(Exception, match="lidar_heads"):
        auxiliary.AuxWeights(lidar_heads="sometimes")
