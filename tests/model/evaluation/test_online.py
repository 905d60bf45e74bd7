"""A trained model in the loop (mmcd_model/evaluation/online.py, docs/model.md §13): the batch a
model gets for a live frame of an episode is the batch eval's loader gives for the same frame of
the recorded trial, tensor for tensor (`torch.equal`), because both are made by the same calls
(mmcd_data/ingest/canonical.py, the case mask, the loader's decoder).

The world: two tiny red_light trials with depth, generated, ingested twice (the defaults, and a
LiDAR budget and a communication range that bite), split into cases A–D and the solo ones; a
Case C model fitted for one epoch with the LiDAR input stage on, untrained models of the other
cases and an AML student saved as their fits save them. The test trial is then driven again as
an episode by the expert (so its frames are the recorded ones), and every frame the policy is
shown is compared with the shards. What a live frame lacks is its label (what the policy is
about to decide) and the ground truth a recording adds with it (action, hazard, actors): those
are left out of the comparison, and no model reads them.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from support import model_fixtures as fx
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.model import app as model_app
from mmcd_data import schema
from mmcd_data.dataset.shards import iter_shard
from mmcd_data.errors import UserError
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.recording.sync import SyncConfig
from mmcd_data.sim.episode import EpisodeOptions, run_episode, run_episodes
from mmcd_data.sim.generate import GenerateConfig, trial_specs
from mmcd_data.sim.generate import run as generate
from mmcd_data.sim.policies import Expert
from mmcd_data.sim.sensors import CameraSpec, LidarSpec
from mmcd_model.data import loader
from mmcd_model.evaluation import online, perturb
from mmcd_model.evaluation.metrics import predictions
from mmcd_model.evaluation.online import LidarFailure, load_model_policy
from mmcd_model.families import stg
from mmcd_model.nets import checkpoint as ck
from mmcd_model.nets.batch_keys import BRAKE, KEY, LIDAR_MASK
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.model import build_model

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FRAMES = 6
SENSORS = dict(lidar=LidarSpec(channels=8, azimuths=32), camera=CameraSpec(32, 24))
CUT = SyncConfig(max_points=64, comm_range_m=40.5)  # ~160 returns a scan; cavs at 33–58 m
SIZES = {**fx.TINY_MODEL, "keypoints": (32, 16)}
STAGE = {"lidar_roi": (-5.0, 60.0, -20.0, 20.0, 0.3, 2.5), "lidar_voxel": 0.5}
# case folder → (family, model sizes) of the untrained checkpoints
UNTRAINED = {
    "A": ("mmcd", {"view_pose": True}),
    "B": ("mmcd", STAGE),
    "D": ("mmcd", {}),
    "C-solo": ("mmcd", {}),
    "D-solo": ("aml", {}),  # AML trains on D-solo; its student is A-solo's RGB model
}
GROUND_TRUTH = (
    schema.META_ACTION,
    schema.META_HAZARD,
    schema.META_HAZARD_ACTOR,
    schema.META_ACTORS,
)
RUNNER = CliRunner()


def invoke(app, *args) -> None:
    result = RUNNER.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output


class Watching:
    """The expert, asking for the sensors: the episode drives the recorded trial's frames, and
    every observation the policy is shown is kept."""

    name, needs_sensors = "watching", True

    def __init__(self) -> None:
        self.expert, self.seen = Expert(), []

    def reset(self) -> None:
        self.expert.reset()
        self.seen = []

    def decide(self, obs) -> bool:
        self.seen.append(obs)
        return self.expert.decide(obs)


def untrained(path, case: str, family: str, sizes: dict) -> None:
    """A checkpoint as fit writes one (`ck.save_checkpoint`: the model, its config, the case)."""
    mcfg = ModelConfig.for_case(schema.case(case), "test", **SIZES, **sizes)
    torch.manual_seed(len(case))
    ck.save_checkpoint(
        path,
        {
            "model": build_model(mcfg).state_dict(),
            "model_config": mcfg.to_dict(),
            "config": {"fit": {"family": family}, "case": case},
            "epoch": 0,
            "step": 0,
        },
    )


@pytest.fixture(scope="module")
def world(module_tmp_path, one_torch_thread):
    root = module_tmp_path
    gen = GenerateConfig(
        root / "src",
        scenarios=("red_light",),
        trials=2,
        frames=FRAMES,
        background=4,
        workers=1,
        depth=True,
        progress=False,
        **SENSORS,
    )
    generate(gen)
    cut = ("--max-points", CUT.max_points, "--comm-range", CUT.comm_range_m)
    for name, extra in (("ds", ()), ("cut", cut)):
        ingest = ("ingest", root / "src", "--out", root / name, "--min-shards", 1, "--no-progress")
        invoke(data_app, *ingest, *extra)
    cases = [a for c in ("A", "B", "C", "D", "C-solo", "D-solo") for a in ("--case", c)]
    split = ("--train", 1, "--test", 1, "--min-shards", 1, "--no-progress")
    invoke(data_app, "split", root / "ds", *cases, *split)
    invoke(data_app, "split", root / "cut", "--case", "C", *split)
    preset = fx.tiny_preset(root / "tiny.toml", epochs=1, model={**fx.TINY_MODEL, **STAGE})
    ckpts = {}
    for name, data in (("C", root / "ds"), ("cut-C", root / "cut")):
        invoke(model_app, "fit", "--data", data / "cases" / "C", "--out", root / name,
               "--preset", preset, "--val-trials", 0)  # fmt: skip
        ckpts[name] = root / name / "best.pt"
    for case, (family, sizes) in UNTRAINED.items():
        ckpts[case] = root / f"{case}.pt"
        untrained(ckpts[case], case, family, sizes)
    test_tar = next((root / "ds" / "cases" / "C" / "test").glob("*.tar"))
    trial_id = next(iter_shard(test_tar))["__key__"].rsplit("_", 1)[0]
    spec = next(s for s in trial_specs(gen) if schema.trial_id(s.scenario, s.index) == trial_id)
    watching = Watching()
    run_episode(spec, watching, EpisodeOptions(time_limit_s=FRAMES / spec.rate_hz))
    assert [o.frame for o in watching.seen] == list(range(FRAMES))
    return {"root": root, "ckpts": ckpts, "spec": spec, "seen": watching.seen}


def dataset_samples(folder) -> dict[str, dict]:
    return {s["__key__"]: s for tar in sorted(folder.glob("*.tar")) for s in iter_shard(tar)}


def loader_batches(split_folder, spec: loader.SampleSpec) -> dict[str, dict]:
    """Per sample key, the batch of one eval's loader gives for it from the shards."""
    urls = [str(p) for p in sorted(split_folder.glob("*.tar"))]
    return {d[KEY]: loader.collate([d]) for d in loader.decoded(urls, spec)}


def recorded_part(meta: dict) -> dict:
    """meta.json less what a recording adds once the frame is decided: the label, the action and
    the ground truth (the hazard, the actors)."""
    left_out = (*GROUND_TRUTH, schema.META_BRAKE, schema.META_BRAKE_RAW)
    return {k: v for k, v in meta.items() if k not in left_out}


def assert_same_batch(live: dict, recorded: dict) -> None:
    """Every key of the loader's batch, equal; the label aside (a live frame has none)."""
    assert set(live) == set(recorded)
    for name, value in recorded.items():
        if name == BRAKE:
            continue
        if isinstance(value, torch.Tensor):
            assert value.dtype == live[name].dtype and torch.equal(live[name], value), name
        else:
            assert live[name] == value, name


def test_ingest_defaults_are_the_loop_s():
    assert IngestConfig(sources=(), out="ds").sync() == online.SYNC


@pytest.mark.parametrize("dataset, sync", [("ds", online.SYNC), ("cut", CUT)])
def test_a_live_frame_is_the_sample_ingest_wrote(world, dataset, sync):
    """Member for member the bytes of the dataset's shards (JPEG, LiDAR after the budget, depth),
    and meta.json's poses, mounts, intrinsics and distances; in the cut dataset the budget and the
    range both bite, and the live frame is cut alike."""
    recorded = dataset_samples(world["root"] / dataset / schema.SHARDS_DIR)
    budget_bit = range_bit = False
    for obs in world["seen"]:
        live = online.live_sample(obs, sync)
        rec = recorded[live["__key__"]]
        assert sorted(live) == sorted(rec)
        for name in rec:
            if name not in ("__key__", schema.MEMBER_META, schema.MEMBER_BRAKE):
                assert live[name] == rec[name], name
        live_meta, rec_meta = (
            json.loads(live[schema.MEMBER_META]),
            json.loads(rec[schema.MEMBER_META]),
        )
        assert recorded_part(live_meta) == recorded_part(rec_meta)
        assert live_meta[schema.META_ACTION] == {} and live[schema.MEMBER_BRAKE] == b"0"
        assert not set(GROUND_TRUTH[1:]) & set(live_meta)  # no hazard, no actors
        range_bit |= set(obs.agents) != set(live_meta[schema.META_AGENTS])
        budget_bit |= any(len(a.lidar) > sync.max_points for a in obs.agents.values())
    assert (budget_bit and range_bit) == (dataset == "cut")


@pytest.mark.parametrize("name", ["C", "cut-C", *UNTRAINED])
def test_the_model_s_batch_is_the_loader_s(world, name):
    """The case mask, the loader's member filter, decoder and input stage: one frame's batch from
    the loop equals the loader's from the case's test shards, every tensor."""
    model = online.load_online_model(world["ckpts"][name])
    dataset, sync = ("cut", CUT) if name == "cut-C" else ("ds", online.SYNC)
    folder = world["root"] / dataset / schema.CASES_DIR / model.case.folder / "test"
    recorded = loader_batches(folder, model.spec)
    for obs in world["seen"]:
        live = model.batch(online.live_sample(obs, sync))
        assert_same_batch(live, recorded[live[KEY][0]])
    staged = name in ("C", "cut-C", "B")  # the LiDAR input stage was exercised
    assert model.spec.lidar_roi == (STAGE["lidar_roi"] if staged else ())


@pytest.mark.parametrize("name", ["C", "B", "D", "D-solo"])
def test_the_policy_decides_as_eval_does(world, name):
    """The policy's logits are eval's on the loader's batches (the same model, eval mode), and its
    brake is σ(logit) ≥ 0.5."""
    path = world["ckpts"][name]
    policy = load_model_policy(path)
    assert policy.needs_sensors
    decisions = [policy.decide(obs) for obs in world["seen"]]
    model, saved = ck.load_checkpoint(path)
    model.eval()
    mcfg = ck.model_config_of(saved, path)
    folder = world["root"] / "ds" / schema.CASES_DIR / saved["config"]["case"] / "test"
    with torch.no_grad():
        logits = torch.cat(
            [model(b) for b in loader_batches(folder, loader.spec_for(mcfg)).values()]
        )
    assert torch.equal(torch.tensor(policy.logits), logits)
    assert decisions == predictions(logits).tolist()


def test_lidar_failure_is_stress_s_restricted_to_the_agents_chosen(world):
    model = online.load_online_model(world["ckpts"]["C"])
    batch = model.batch(online.live_sample(world["seen"][0]))
    mask = batch[LIDAR_MASK]
    assert mask[0, :4].all()  # the ego and three collaborators
    gone = {a: LidarFailure(a).apply(batch)[LIDAR_MASK] for a in online.FAILED_AGENTS}
    assert torch.equal(gone["all"], torch.zeros_like(mask))
    assert torch.equal(gone["ego"][0, 1:], mask[0, 1:]) and not gone["ego"][0, 0]
    assert gone["collaborators"][0, 0] and not gone["collaborators"][0, 1:].any()
    half = LidarFailure("all", probability=0.5, seed=3).apply(batch)[LIDAR_MASK]
    assert torch.equal(half, perturb.lidar_failure(0.5, {}, batch, 3)[1][LIDAR_MASK])
    late = LidarFailure("ego", from_s=0.3)
    assert [late.active(f, 10.0) for f in range(5)] == [False, False, False, True, True]
    with pytest.raises(UserError, match="expected one of ego, collaborators, all"):
        LidarFailure("cav1")
    with pytest.raises(UserError, match=r"in \[0, 1\]"):
        LidarFailure("all", probability=1.5)


def test_lidar_failure_in_the_policy_and_the_fallback(world):
    """From 0.3 s the ego's LiDAR is gone: the model decides as stress's receiver would (its
    messages, the ego's LiDAR masked out); with a fallback, the RGB model decides from frame 3 on,
    exactly as it decides alone."""
    ckpts, seen = world["ckpts"], world["seen"]
    plain = load_model_policy(ckpts["C"])
    failed = load_model_policy(ckpts["C"], lidar_failure=LidarFailure("ego", from_s=0.3))
    for obs in seen:
        plain.decide(obs)
        failed.decide(obs)
    assert failed.logits[:3] == plain.logits[:3] and failed.logits[3:] != plain.logits[3:]
    model = online.load_online_model(ckpts["C"])
    view = model.batch(online.live_sample(seen[4]))
    with torch.no_grad():
        masked = {**view, LIDAR_MASK: view[LIDAR_MASK].clone()}
        masked[LIDAR_MASK][0, 0] = False
        expected = model.model.decide(model.model.encode(view), masked)
    assert failed.logits[4] == float(expected[0])
    student = load_model_policy(ckpts["D"])
    alone = [student.decide(obs) for obs in seen]
    switching = load_model_policy(
        ckpts["C"], lidar_failure=LidarFailure("all", from_s=0.3), fallback=ckpts["D"]
    )
    decided = [switching.decide(obs) for obs in seen]
    assert switching.switched_at == 3
    assert switching.logits == plain.logits[:3] + student.logits[3:]
    assert decided[3:] == alone[3:]
    switching.reset()
    assert switching.switched_at is None
    with pytest.raises(UserError, match="give a LiDAR failure"):
        load_model_policy(ckpts["C"], fallback=ckpts["D"])
    with pytest.raises(UserError, match="uses RGB only"):
        load_model_policy(ckpts["A"], lidar_failure=LidarFailure("ego"), fallback=ckpts["D"])
    with pytest.raises(UserError, match="collaborators' LiDARs never"):
        load_model_policy(
            ckpts["C"], lidar_failure=LidarFailure("collaborators"), fallback=ckpts["D"]
        )


def test_a_model_policy_drives_an_episode_deterministically(world):
    """Twice the same episode, with and without a seeded per-frame LiDAR failure."""
    spec, path = world["spec"], world["ckpts"]["C"]
    options = EpisodeOptions(time_limit_s=0.5)
    for failure in (None, LidarFailure("all", probability=0.5, seed=1)):
        first = run_episode(spec, load_model_policy(path, lidar_failure=failure), options)
        again = run_episode(spec, load_model_policy(path, lidar_failure=failure), options)
        assert first == again and len(first.trace.brake) == 5
    same = load_model_policy(path, lidar_failure=LidarFailure("all", probability=0.5, seed=1))
    other = load_model_policy(path, lidar_failure=LidarFailure("all", probability=0.5, seed=2))
    for obs in world["seen"]:
        same.decide(obs)
        other.decide(obs)
    assert same.logits != other.logits  # the seed chooses which LiDARs fail


def test_stg_in_the_loop_reads_the_graphs_eval_reads(world, tmp_path):
    """An STG checkpoint fitted on case A drives: each live frame's merged graph is the one eval
    builds for the same recorded frame (every agent's detections from its depth and the frame's
    ground-truth boxes, over the window), tensor for tensor, and it decides as eval scores. An
    episode without depth is refused on its first frame, in one line."""
    root = world["root"]
    invoke(model_app, "fit", "--data", root / "ds" / "cases" / "A", "--out", tmp_path / "stg",
           "--family", "stg")  # fmt: skip
    path = tmp_path / "stg" / "best.pt"
    policy = load_model_policy(path)
    offline = stg.load_graph_set(root / "ds" / "cases" / "A" / "test", policy.cfg)
    policy.reset()
    decisions = [policy.decide(obs) for obs in world["seen"]]
    assert len(policy.items) == len(offline.items) == FRAMES
    assert any(len(item.x) for item in offline.items)  # something is detected
    for live, recorded in zip(policy.items, offline.items, strict=True):
        for name in ("x", "collaborator", "edges", "edge_type"):
            assert torch.equal(getattr(live, name), getattr(recorded, name)), name
        assert live.message_bytes == recorded.message_bytes
    p = stg.predict_stg(policy.model, offline)
    assert decisions == [bool(v >= 0.5) for v in p]
    # in lockstep with an MMCD model, each drives as it does alone
    options = EpisodeOptions(time_limit_s=1.0)
    both = [path, world["ckpts"]["C"]]
    together = run_episodes(world["spec"], [load_model_policy(c) for c in both], options)
    assert together == [run_episode(world["spec"], load_model_policy(c), options) for c in both]
    no_depth = dataclasses.replace(world["spec"], depth=False)
    with pytest.raises(UserError) as e:
        run_episode(no_depth, load_model_policy(path), EpisodeOptions(time_limit_s=0.2))
    assert "\n" not in str(e.value)
    assert "ego.depth.npy" in str(e.value) and "--depth" in str(e.value)
    with pytest.raises(UserError, match="STG cannot be the fallback"):
        load_model_policy(world["ckpts"]["C"], lidar_failure=LidarFailure("ego"), fallback=path)


def test_a_checkpoint_of_another_case_s_model_is_refused(world, tmp_path):
    path = tmp_path / "odd.pt"
    saved = ck.read_checkpoint(world["ckpts"]["A"])
    ck.save_checkpoint(path, {**saved, "config": {**saved["config"], "case": "B"}})
    with pytest.raises(UserError, match="case B's test split holds lidar"):
        load_model_policy(path)
