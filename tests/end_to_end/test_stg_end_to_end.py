"""STG end to end, as a user runs it (docs/model.md §9, §10): `mmcd-data generate --depth` on a tiny
set, ingest, split case A and A-solo, `mmcd-model fit --family stg`, and `mmcd-model eval`, which
finds each checkpoint's family itself (an MMCD checkpoint of the same case beside it). The run
folder holds `best.pt` and a metrics.json with every key an MMCD eval writes; PS is the mean
length of the collaborators' messages, rebuilt here from mmcd_model/families/object_graph.py
alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import model_fixtures as fx
from typer.testing import CliRunner

from cli.data import app as data_app
from cli.model import app as model_app
from mmcd_data import schema
from mmcd_data.dataset import sample_meta
from mmcd_data.dataset.samples import decode_npy
from mmcd_data.dataset.shards import iter_shard
from mmcd_data.errors import UserError
from mmcd_model.evaluation import evaluate
from mmcd_model.families import dispatch
from mmcd_model.families import object_graph as og
from mmcd_model.nets import checkpoint as ck

pytestmark = pytest.mark.usefixtures("one_torch_thread")

RUNNER = CliRunner()


def invoke(app, args):
    result = RUNNER.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def world(module_tmp_path, one_torch_thread):
    """A red_light set with depth: 2 accident-prone trials of 10 frames (both brake from about
    frame 5, so the test split has brake and drive frames), one for train and one for test;
    STG fitted on A and A-solo, a tiny MMCD model on A."""
    root = module_tmp_path
    invoke(
        data_app,
        [
            "generate",
            "--out",
            root / "src",
            "--scenario",
            "red_light",
            "--trials",
            2,
            "--frames",
            10,
            "--background",
            2,
            "--workers",
            1,
            "--image-size",
            "64x48",
            "--lidar-azimuths",
            16,
            "--lidar-channels",
            4,
            "--accident-share",
            1,
            "--depth",
            "--no-progress",
        ],
    )
    ds = root / "ds"
    invoke(data_app, ["ingest", root / "src", "--out", ds, "--min-shards", 1, "--no-progress"])
    invoke(
        data_app,
        [
            "split",
            ds,
            "--case",
            "A",
            "--case",
            "A-solo",
            "--train",
            1,
            "--test",
            1,
            "--min-shards",
            1,
        ],
    )
    cases = ds / schema.CASES_DIR
    for case in ("A", "A-solo"):
        invoke(
            model_app,
            ["fit", "--data", cases / case, "--out", root / f"stg-{case}", "--family", "stg"],
        )
    preset = fx.tiny_preset(root / "tiny.toml", epochs=1)
    invoke(
        model_app,
        [
            "fit",
            "--data",
            cases / "A",
            "--out",
            root / "mmcd-A",
            "--preset",
            preset,
            "--val-trials",
            0,
        ],
    )
    return root, ds


def eval_cli(ckpt, data):
    invoke(model_app, ["eval", "--ckpt", ckpt, "--data", data])
    return json.loads((ckpt.parent / evaluate.METRICS_FILE).read_text())


def collaborator_message_lengths(ds, split_folder, spec: og.GraphSpec) -> list[int]:
    """len(serialize(graph)) of every collaborator's message on a split, built from the shards'
    depth and meta members and the canonical trials' actors with object_graph's public steps."""
    views, times = {}, {}
    for tar in sorted(split_folder.glob("*.tar")):
        for sample in iter_shard(tar):
            meta = sample_meta.decode(sample[schema.MEMBER_META], sample["__key__"])
            key = (meta[schema.META_TRIAL_ID], int(meta[schema.META_FRAME]))
            times[key] = int(meta[schema.META_T_NS])
            for agent, entry in sample_meta.agents(meta).items():
                depth = sample.get(schema.member(schema.MEMBER_DEPTH, agent))
                if agent != schema.EGO and depth is not None:
                    views[key + (agent,)] = og.View(
                        np.asarray(entry[schema.META_POSE]),
                        np.asarray(entry[schema.META_CAMERA_MOUNT]),
                        entry[schema.META_CAMERA],
                        decode_npy(depth),
                    )
    actors = {
        t: og.actors_by_time(ds / schema.TRIALS_DIR / schema.TRIAL_FILE.format(trial_id=t))
        for t, _ in times
    }
    detections = {
        (t, f, a): og.detect(v, actors[t].get(times[(t, f)], []), spec, og.noise_rng(t, f, a))
        for (t, f, a), v in views.items()
    }
    lengths = []
    for (t, f, a), view in sorted(views.items()):
        window = [detections.get((t, k, a)) for k in range(f - spec.window + 1, f + 1)]
        lengths.append(len(og.serialize(og.vehicle_graph(a, window, view.pose, 10.0, spec))))
    return lengths


def test_stg_run_folder_and_metrics(world):
    root, ds = world
    run = root / "stg-A"
    assert (run / "best.pt").is_file()
    metrics = eval_cli(run / "best.pt", ds / schema.CASES_DIR / "A" / "test")
    mmcd = eval_cli(root / "mmcd-A" / "best.pt", ds / schema.CASES_DIR / "A" / "test")
    assert set(mmcd) - set(metrics) == set()  # every key eval writes for MMCD, STG writes too
    assert metrics["family"] == "stg" and metrics["case"] == "A" and metrics["n_frames"] == 10
    assert 0 < metrics["n_brake_frames"] < 10
    for m in (metrics["overall"], *metrics["scenarios"].values()):
        assert isinstance(m["adr"], float) and 0.0 <= m["adr"] <= 1.0
        assert isinstance(m["ir"], float) and 0.0 <= m["ir"] <= 1.0
    lengths = collaborator_message_lengths(ds, ds / schema.CASES_DIR / "A" / "test", og.GraphSpec())
    assert lengths and min(lengths) >= og.HEADER.size
    assert (
        metrics["ps_bytes"]
        == {"graph": round(np.mean(lengths))}
        == {"graph": metrics["ps_bytes_total"]}
    )
    assert metrics["ps_source"] == "mean serialized graph message of a collaborator"


def test_single_vehicle_variant_sends_nothing(world):
    root, ds = world
    metrics = eval_cli(root / "stg-A-solo" / "best.pt", ds / schema.CASES_DIR / "A-solo" / "test")
    assert metrics["ps_bytes"] == {} and metrics["ps_bytes_total"] is None
    assert (
        metrics["ps_source"] == "nothing sent (one vehicle)"
        and 0.0 <= metrics["overall"]["ir"] <= 1.0
    )


def test_eval_dispatches_on_the_checkpoint_s_family(world):
    root, ds = world
    assert dispatch.checkpoint_family(root / "stg-A" / "best.pt") == "stg"
    assert dispatch.checkpoint_family(root / "mmcd-A" / "best.pt") == "mmcd"
    mmcd = eval_cli(root / "mmcd-A" / "best.pt", ds / schema.CASES_DIR / "A" / "test")
    assert (
        "family" not in mmcd and mmcd["model_config"]["image_size"] == fx.TINY_MODEL["image_size"]
    )
    # the connected STG on the single-vehicle test split: one line naming the mismatch
    wrong = RUNNER.invoke(
        model_app,
        [
            "eval",
            "--ckpt",
            str(root / "stg-A" / "best.pt"),
            "--data",
            str(ds / schema.CASES_DIR / "A-solo" / "test"),
        ],
    )
    assert wrong.exit_code == 2 and "solo" in wrong.output and "Traceback" not in wrong.output


def test_a_checkpoint_from_before_families_is_mmcd_and_an_unknown_family_is_refused(tmp_path):
    bare = {"model": {}, "model_config": {}, "epoch": 0, "step": 0}
    ck.save_checkpoint(tmp_path / "old.pt", bare | {"config": {"fit": {"data": "x"}}})
    assert dispatch.checkpoint_family(tmp_path / "old.pt") == "mmcd"
    ck.save_checkpoint(tmp_path / "odd.pt", bare | {"config": {"fit": {"family": "gnn"}}})
    with pytest.raises(UserError, match="odd.pt.*unknown model family 'gnn'"):
        dispatch.checkpoint_family(tmp_path / "odd.pt")
