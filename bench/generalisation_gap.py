"""How well trained models separate brake from drive on the frames they learnt from, against the
held-out validation trials: the gap says whether a model that fails on its test split learnt
nothing (both low) or learnt its training trials only (train high, validation at chance).

    python bench/generalisation_gap.py RUNS/cpu/C RUNS/cpu/D RUNS/cpu/A RUNS/cpu/C-solo
        [--ckpt last.pt]

For each fit folder (`mmcd-model fit --out`): its checkpoint, scored in eval mode, as `eval`
scores, on its train split's decoded cache (the fit's `--cache`, which it reuses): the training
trials (every `--every`-th frame) and the validation trials of its `validation.json` (the
frames validation scores, every `frame_stride`-th; a fit without validation trials,
`val_trials = 0`, has no such file and no validation column). Balanced accuracy = (ADR + drive-frame
recall) / 2: 0.5 for any constant answer. The test split is not read. Ends with one JSON line.
"""

from __future__ import annotations

from pathlib import Path

import harness  # a sibling in bench/
import numpy as np
import torch

from mmcd_data.report.metrics import balanced_accuracy
from mmcd_data.report.missing import MISSING
from mmcd_model.data import cache as decoded_cache
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation.metrics import OVERALL, metrics_by_scenario, predictions
from mmcd_model.nets import checkpoint as ck
from mmcd_model.training import validation
from mmcd_model.training.trainer import predict


def balanced(logits: torch.Tensor, targets: torch.Tensor) -> float:
    """The balanced accuracy of the logits' decisions (`mmcd_data.report.metrics`)."""
    return balanced_accuracy(predictions(logits).cpu().numpy(), targets.cpu().numpy() > 0.5)


def score(model, cached, rows: np.ndarray, mcfg) -> dict:
    logits = predict(model, cached, rows, mcfg, torch.device("cpu"))
    targets = torch.from_numpy(cached.brake[rows])
    scenarios = [cached.scenarios[i] for i in rows]
    by = metrics_by_scenario(logits, targets, scenarios)
    out = {
        "frames": int(len(rows)),
        "balanced": balanced(logits, targets),
        "adr": by[OVERALL]["adr"],
        "ir": by[OVERALL]["ir"],
    }
    for name in sorted(set(scenarios)):
        sel = torch.tensor([s == name for s in scenarios])
        out[name] = balanced(logits[sel], targets[sel])
    return out


def open_run(folder: Path, ckpt_name: str):
    """A fit folder's checkpoint in eval mode (as `eval` scores it), its model config and the
    fit settings it was trained with."""
    model, ckpt = ck.load_checkpoint(folder / ckpt_name)
    model.eval()
    return model, ckpt, ck.model_config_of(ckpt, folder / ckpt_name), ckpt["config"]["fit"]


def train_cache(folder: Path, fit: dict, mcfg):
    """The fit's own decoded cache of its train split (its `--cache`, default FOLDER/cache),
    which carries the auxiliary targets as every training cache does."""
    split = open_split(Path(fit["data"]), "train")
    root = decoded_cache.cache_root(fit.get("cache"), folder)
    return decoded_cache.open_or_build(split, loader.spec_for(mcfg, targets=True), root)


def measure(folder: Path, ckpt_name: str, every: int) -> dict:
    model, ckpt, mcfg, fit = open_run(folder, ckpt_name)
    cached = train_cache(folder, fit, mcfg)
    pin = folder / "validation.json"
    held = validation.held_out(validation.read_pin(pin)) if pin.is_file() else frozenset()
    trials, frames = cached.trials, cached.frames
    in_val = np.array([t in held for t in trials])
    val_rows = np.flatnonzero(in_val & loader.on_stride(frames, int(fit["frame_stride"])))
    train_rows = np.flatnonzero(~in_val & loader.on_stride(frames, every))
    return {
        "run": str(folder),
        "checkpoint": ckpt_name,
        "epoch": int(ckpt["epoch"]),
        "train": score(model, cached, train_rows, mcfg),
        "validation": score(model, cached, val_rows, mcfg) if held else None,
    }


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument("runs", nargs="+", type=Path, help="fit output folders")
    p.add_argument(
        "--ckpt", default="last.pt", help="checkpoint in each folder (last.pt or best.pt)"
    )
    p.add_argument(
        "--every", type=int, default=4, help="score every k-th frame of the training trials"
    )
    a = p.parse_args()
    torch.set_num_threads(2)
    results = [measure(folder, a.ckpt, a.every) for folder in a.runs]
    harness.print_header(
        [
            "run",
            "epoch",
            "train frames",
            "train balanced acc",
            "val frames",
            "val balanced acc",
            "val per scenario",
        ]
    )
    for r in results:
        t, v = r["train"], r["validation"]
        row = [r["run"], r["epoch"], t["frames"], f"{t['balanced']:.3f}"]
        if v is None:  # no validation trials
            harness.print_row([*row, 0, MISSING, MISSING])
            continue
        per = ", ".join(
            f"{k} {v[k]:.2f}" for k in sorted(v) if k not in ("frames", "balanced", "adr", "ir")
        )
        harness.print_row([*row, v["frames"], f"{v['balanced']:.3f}", per])
    harness.finish(results)


if __name__ == "__main__":
    main()
