"""Does a fit's `bev` head (mmcd_model.nets.auxiliary) place the vehicles of held-out trials, and
does a decision from its grid carry over to them?

    python bench/bev_head.py RUN [RUN ...]

For each fit folder trained with the `bev` head (`last.pt` keeps the heads): the head's grid
predicted in eval mode on every `frame_stride`-th frame of the train split's decoded cache (the
fit's `--cache`), against the true grid of the vehicles some view sees (the cache's targets):
occupied cells found (recall) and predicted cells that are occupied (precision), on the
training trials and on the validation trials of its `validation.json`. Then, per scenario, the
learnability probe's boosted trees (`oracle_classifier`, balanced classes, no tuning) fitted on
the training trials and scored on the validation trials, once on the predicted grid and once on
the true one: balanced accuracy = (ADR + drive-frame recall) / 2. The test split is not read.
Ends with one JSON line.
"""

from __future__ import annotations

from pathlib import Path

import harness  # a sibling in bench/
import numpy as np
import torch
from generalisation_gap import open_run, train_cache

from mmcd_data.probe.learnability import oracle_classifier
from mmcd_data.report.metrics import balanced_accuracy
from mmcd_model.data import loader
from mmcd_model.nets import auxiliary
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import checkpoint as ck
from mmcd_model.training import validation
from mmcd_model.training.trainer import predict


def heads_of(folder: Path, mcfg) -> auxiliary.AuxiliaryHeads:
    state = ck.read_checkpoint(folder / "last.pt").get("heads")
    if not state or "bev.weight" not in state:
        raise SystemExit(f"{folder / 'last.pt'}: no bev head (fit with the preset's aux bev > 0)")
    heads = auxiliary.AuxiliaryHeads(mcfg.trunk_shape.channels, mcfg.rgb_feature_dim)
    heads.load_state_dict({k: v for k, v in state.items() if not k.startswith("distill.")})
    return heads.eval()


def trees(x: np.ndarray, y: np.ndarray, fit: np.ndarray, scored: np.ndarray) -> float:
    said = oracle_classifier(0).fit(x[fit], y[fit]).predict(x[scored]).astype(bool)
    return round(balanced_accuracy(said, y[scored]), 4)


def measure(folder: Path) -> dict:
    model, _, mcfg, fit = open_run(folder, "last.pt")
    heads = heads_of(folder, mcfg)
    cached = train_cache(folder, fit, mcfg)
    rows = np.flatnonzero(loader.on_stride(cached.frames, int(fit["frame_stride"])))
    grid = predict(
        model, cached, rows, mcfg, torch.device("cpu"),
        forward=lambda m, view: heads.bev(m.forward_parts(view)[1]["rgb"]),
    ).numpy()  # fmt: skip
    keys = (BK.TARGET_BEV_STATE, BK.TARGET_BEV_VALID)
    truth = auxiliary.bev_truth(
        {k: torch.from_numpy(np.asarray(cached.arrays[k][rows])) for k in keys}
    )[0]
    truth = truth.numpy()
    found = grid[:, : auxiliary.BEV.cells] > 0
    held = validation.held_out(validation.read_pin(folder / "validation.json"))
    val = np.array([cached.trials[i] in held for i in rows])
    y = cached.brake[rows] > 0.5
    scenarios = np.array([cached.scenarios[i] for i in rows])
    out: dict = {"run": str(folder)}
    for part, sel in (("train", ~val), ("validation", val)):
        hit = (found[sel] & truth[sel]).sum()
        out[part] = {
            "recall": round(float(hit / max(truth[sel].sum(), 1)), 4),
            "precision": round(float(hit / max(found[sel].sum(), 1)), 4),
        }
    for name in sorted(set(scenarios)):
        fit_rows, scored = ~val & (scenarios == name), val & (scenarios == name)
        out[name] = {
            "predicted": trees(grid, y, fit_rows, scored),
            "true": trees(truth.astype(np.float32), y, fit_rows, scored),
        }
    return out


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument("runs", nargs="+", type=Path, help="fit output folders with a bev head")
    a = p.parse_args()
    torch.set_num_threads(2)
    results = [measure(r) for r in a.runs]
    harness.print_header(
        [
            "run",
            "train recall / precision",
            "validation recall / precision",
            "trees on the predicted grid → validation",
            "on the true grid",
        ]
    )
    for r in results:
        names = [k for k in r if k not in ("run", "train", "validation")]
        cells = [
            ", ".join(f"{n} {r[n][kind]:.2f}" for n in names) for kind in ("predicted", "true")
        ]
        harness.print_row(
            [
                r["run"],
                f"{r['train']['recall']:.2f} / {r['train']['precision']:.2f}",
                f"{r['validation']['recall']:.2f} / {r['validation']['precision']:.2f}",
                *cells,
            ]
        )
    harness.finish(results)


if __name__ == "__main__":
    main()
