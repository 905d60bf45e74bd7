"""The STG family's fit and eval for `mmcd-model fit --family stg`, `mmcd-model eval` and
`reproduce` (mmcd_model.families.dispatch): a thin layer over mmcd_model/families/stg.py that
gives STG a run folder like any other family's: `best.pt` (a plain checkpoint: STGNet's weights and
its `STGConfig`, pickle-free) and `metrics.json` with the keys `evaluate` writes (ADR and IR
per scenario and overall, PS, frames, timing, memory).

STG keeps its own recipe (`stg.STGConfig`: epochs, batch, AdamW, class weighting;
docs/model.md "Baselines: STG"); the run gives it the seed and the variant (a `-solo` case is the
single-vehicle one). PS is `stg.ps_bytes` on the test split: the mean serialized bytes of one
collaborator's graph message (none in the single-vehicle variant: nothing is sent).
"""

from __future__ import annotations

import tarfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_data.io import writer_lock
from mmcd_data.io.atomic import write_json
from mmcd_data.io.strict_json import to_plain
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation import evaluate
from mmcd_model.evaluation.metrics import OVERALL, metrics_by_scenario
from mmcd_model.families import stg
from mmcd_model.nets import checkpoint as ck
from mmcd_model.training.config import fit_record

CKPT = "best.pt"


def stg_config(case, seed: int) -> stg.STGConfig:
    stg.check_case(case)
    return stg.STGConfig(collaborative=not case.solo, seed=seed)


def missing_depth(case_folder: str | Path) -> str | None:
    """Why STG cannot run on this case folder (its train shards hold no depth image), or None;
    read from the shards' tar headers only, shard by shard until one holds depth (a set may have
    depth in some trials only: the others are left out, `stg.GraphSet.usage`)."""
    split = open_split(case_folder, "train")
    for shard in split.shards:
        with tarfile.open(shard.path) as tar:
            if any(name.endswith(schema.DEPTH_SUFFIX) for name in tar.getnames()):
                return None
    return (
        f"{split.folder} holds no depth images; "
        "STG needs a set generated with `mmcd-data generate --depth` "
        "(or ingested with depth cameras)"
    )


def fit_stg(cfg) -> dict:
    """Train STG on the case folder's train split → OUT/best.pt, holding OUT's writer lock as
    every fit does (docs/reliability.md §7); a finished run with the same settings (and
    `resume`) is kept."""
    with writer_lock.held(cfg.out, "mmcd-model fit"):
        return _fit(cfg)


def _fit(cfg) -> dict:
    out = Path(cfg.out)
    split = open_split(cfg.data, "train")
    scfg = stg_config(split.case, cfg.seed)
    path = out / CKPT
    settings = {"data": str(cfg.data), "seed": cfg.seed, "stg": to_plain(asdict(scfg))}
    if path.exists():
        saved = ck.read_checkpoint(path)["config"]
        if not cfg.resume:
            raise UserError(
                f"{path}: the output folder already holds a run; pass --resume or use another --out"
            )
        if saved.get("settings") != settings:
            raise UserError(f"{path}: was trained with other settings; use another --out")
        return {"out": str(out), "history": saved.get("history", [])}
    started = time.perf_counter()
    train = stg.load_graph_set(split.folder, scfg)
    print(train.usage(split.folder), flush=True)
    model, history = stg.fit_stg(train, scfg)
    print(
        f"STG: {scfg.epochs} epochs in {time.perf_counter() - started:.1f} s, "
        f"last loss {history[-1]:.4f}",
        flush=True,
    )
    # config["fit"] is the FitConfig, as train.run saves it: its `family` is what `mmcd-model eval`
    # dispatches on (families.checkpoint_family).
    ck.save_checkpoint(
        path,
        {
            "model": model.state_dict(),
            "model_config": {"family": stg.FAMILY, "stg": settings["stg"]},
            "config": {
                "fit": to_plain(fit_record(cfg)),
                "case": split.case.folder,
                "settings": settings,
                "history": history,
                "trials_used": list(train.used_trials),
                "trials_without_depth": list(train.skipped_trials),
            },
            "epoch": scfg.epochs,
            "step": 0,
        },
    )
    return {"out": str(out), "history": history}


def evaluate_stg(cfg: evaluate.EvalConfig) -> dict:
    """An STG checkpoint on a test split → metrics.json in `evaluate`'s layout, and its table."""
    path = Path(cfg.ckpt)
    saved = ck.read_checkpoint(path)
    scfg = stg.saved_config(saved["model_config"], path)
    split = open_split(cfg.data, "test")
    stg.check_case(split.case)
    model = stg.build_stg(scfg)
    ck.load_weights(model, saved["model"], path)
    started = time.perf_counter()
    test = stg.load_graph_set(
        split.folder, scfg
    )  # refuses a folder of the other variant (solo / connected)
    print(test.usage(split.folder), flush=True)
    p = torch.from_numpy(np.asarray(stg.predict_stg(model, test), dtype=np.float32)).clamp(
        1e-7, 1 - 1e-7
    )
    seconds = time.perf_counter() - started
    brake = torch.from_numpy(test.brake)
    by_scenario = metrics_by_scenario(torch.logit(p), brake, list(test.scenarios), cfg.threshold)
    ps = int(round(stg.ps_bytes(test)))
    usage, children = evaluate.peak_memory_mib()
    result = {
        "checkpoint": str(cfg.ckpt),
        "data": split.named_as,
        "case": split.case.folder,
        "trained_on": saved["config"].get("case"),
        "family": stg.FAMILY,
        "model_config": saved["model_config"],
        "config": asdict(cfg),
        "scenarios": {k: v for k, v in by_scenario.items() if k != OVERALL},
        "overall": by_scenario[OVERALL],
        "ps_bytes": {"graph": ps} if ps else {},
        "ps_bytes_total": ps or None,
        "ps_source": ps_source(scfg, ps),
        "trials_used": list(test.used_trials),  # STG scores the trials with depth only
        "trials_without_depth": list(test.skipped_trials),
        "n_frames": len(test.brake),
        "n_brake_frames": int(brake.sum()),
        "seconds": seconds,
        "samples_per_s": len(test.brake) / max(seconds, 1e-9),
        "peak_rss_mib": usage,
        "peak_rss_workers_mib": children,
        "device": "cpu",
    }  # graphs this small: CPU always
    write_json(cfg.out_path, to_plain(result))
    print(evaluate.table(result))
    return result


def ps_source(scfg: stg.STGConfig, ps: int) -> str:
    if not scfg.collaborative:
        return "nothing sent (one vehicle)"
    return "mean serialized graph message of a collaborator" if ps else "none in the data"
