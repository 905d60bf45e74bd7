"""Choose a recipe on every training trial: K-fold validation over the train split's trials.

    python bench/kfold.py --data DATASET/cases/D --out runs/kfold/NAME --preset cpu
        [--teacher C/best.pt] [--seed 0] [--folds 6] [--cache DIR] [--ckpt last.pt] [--nested]
        [--set KEY=VALUE ...]

The main job's validation holds out 2 train trials per scenario, one accident-prone and one
normal, so at the red light its score rests on one runner; holding out 4 leaves too few runners
to learn from (BENCHMARKS.md, "Targets about every vehicle"). Here fold k holds out the k-th
accident-prone and the k-th normal train trial of every scenario (sorted by id, the pairs of the
main job's validation), `mmcd-model fit` trains on the rest as the main job does (2 validation
trials per scenario, so each fit sees the main job's number of trials and chooses its epoch on
its own fold), and every train trial is scored once, by the fit that did not train on it:
balanced accuracy = (ADR + drive-frame recall) / 2 per scenario over all of them, in eval mode,
on every `frame_stride`-th frame. The test split is not read. `best.pt` is the epoch the fold's
fit chose on those same trials, so its score is optimistic (the same for every recipe);
`--ckpt last.pt` scores the last epoch instead. K = the number of accident-prone
train trials per scenario (6 in the built-in set) scores each once; fewer folds leave some
unscored.

`--nested` scores the recipe itself, its epoch choice included: fold k's trials are left out of
the fit entirely (`prepare(..., exclude=...)`), and the fit validates on fold k + 1's pair, so it
trains on 2 trials per scenario fewer than the main job and its `best.pt` is chosen without the
scored trials: the honest score of "hold out 2, keep the best epoch", to set against a recipe
without validation trials (`val_trials = 0`, whose out-of-fold score is `--ckpt last.pt` without
`--nested`). `--ckpt last.pt --nested` on the same fits gives the last epoch of 2 trials fewer.

A KD student's teacher was fitted on all train trials, the held-out ones too: the
student never sees their labels, but its soft targets come from a model that did. Ends with one
JSON line. `--set` is `mmcd-model fit --set` (a preset line over the preset, e.g.
`--set model.message_tokens=24`), so a recipe that differs from a preset by a few lines needs
no preset file of its own.
"""

from __future__ import annotations

from pathlib import Path

import harness  # a sibling in bench/
import numpy as np
import pyarrow.parquet as pq
import torch
from generalisation_gap import balanced, open_run, train_cache

from mmcd_data import schema
from mmcd_data.io.atomic import write_json
from mmcd_data.split import pins
from mmcd_model.data import cache as decoded_cache
from mmcd_model.data import loader
from mmcd_model.evaluation.metrics import OVERALL, metrics_by_scenario
from mmcd_model.training import train, validation
from mmcd_model.training.trainer import predict


def train_trials(case: Path) -> dict[str, tuple[list[str], list[str]]]:
    """scenario → (accident-prone, normal) train trials of a case folder, each sorted by id."""
    table = pq.read_table(
        case / schema.MANIFEST, columns=["trial_id", "scenario", "brake", "shard"]
    )
    rows = [r for r in table.to_pylist() if r["shard"].split("/")[0] == "train"]
    flags = validation.trial_flags(
        tuple(r["trial_id"] for r in rows), tuple(r["scenario"] for r in rows),
        [r["brake"] for r in rows],
    )  # fmt: skip
    return {
        s: (sorted(t for t, b in f.items() if b), sorted(t for t, b in f.items() if not b))
        for s, f in flags.items()
    }


def fold_pin(trials: dict[str, tuple[list[str], list[str]]], k: int, seed: int) -> dict:
    """The validation pin of fold k: the k-th accident-prone and normal trial per scenario."""
    return {
        "format": pins.VALIDATION_FORMAT,
        "seed": seed,
        "per_scenario": 2,
        "scenarios": {s: [prone[k], normal[k]] for s, (prone, normal) in trials.items()},
    }


def held_out_logits(
    folder: Path, held: frozenset[str], ckpt: str
) -> tuple[torch.Tensor, torch.Tensor, list]:
    """The fold's checkpoint on its held-out trials: logits, labels and scenarios per frame."""
    model, _, mcfg, fit = open_run(folder, ckpt)
    cached = train_cache(folder, fit, mcfg)
    rows = np.flatnonzero(
        np.array([t in held for t in cached.trials])
        & loader.on_stride(cached.frames, int(fit["frame_stride"]))
    )
    logits = predict(model, cached, rows, mcfg, torch.device("cpu"))
    return logits, torch.from_numpy(cached.brake[rows]), [cached.scenarios[i] for i in rows]


def main() -> None:
    p = harness.parser(__doc__, out="one fit folder per fold goes here")
    p.add_argument("--data", type=Path, required=True, help="a case folder (…/cases/D)")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--teacher", help="the KD student's teacher (case D)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--folds", type=int, default=6)
    p.add_argument("--cache", type=Path, help="decoded-cache folder (default OUT/cache)")
    p.add_argument(
        "--set", dest="preset_set", action="append", default=[], metavar="KEY=VALUE",
        help="a preset line over the preset, as `mmcd-model fit --set` (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--ckpt",
        default="best.pt",
        help="best.pt (its epoch chosen on the fold's own held-out trials: optimistic) or last.pt",
    )
    p.add_argument(
        "--nested", action="store_true",
        help="leave fold k out of its fit and validate on fold k + 1 (see above)",
    )  # fmt: skip
    a = p.parse_args()
    cache = decoded_cache.cache_root(a.cache, a.out)
    trials = train_trials(a.data)
    short = {s: min(map(len, t)) for s, t in trials.items() if min(map(len, t)) < a.folds}
    if short:
        raise SystemExit(
            f"{a.data}: fewer accident-prone or normal train trials than folds: {short}"
        )
    logits, labels, scenarios = [], [], []
    for k in range(a.folds):
        folder = a.out / f"fold-{k}"
        scored = fold_pin(trials, k, a.seed)
        pin = fold_pin(trials, (k + 1) % a.folds, a.seed) if a.nested else scored
        write_json(a.out / f"fold-{k}-pin.json", pin)
        if not (folder / "best.pt").is_file():
            options = {"teacher": a.teacher} if a.teacher else {}
            cfg = train.fit_config(
                str(a.data), str(folder), a.preset, seed=a.seed, val_trials=2,
                val_pin=str(a.out / f"fold-{k}-pin.json"), cache=str(cache),
                preset_set=tuple(a.preset_set), **options,
            )  # fmt: skip
            exclude = validation.held_out(scored) if a.nested else frozenset()
            train.run_as_writer(
                cfg, lambda cfg, ranks, ex=exclude: train.train(train.prepare(cfg, ranks, ex))
            )
        got = held_out_logits(folder, validation.held_out(scored), a.ckpt)
        logits.append(got[0])
        labels.append(got[1])
        scenarios += got[2]
    z, y = torch.cat(logits), torch.cat(labels)
    by = metrics_by_scenario(z, y, scenarios)
    out = {"data": str(a.data), "preset": a.preset, "seed": a.seed, "folds": a.folds}
    out["set"] = a.preset_set
    out["checkpoint"], out["nested"] = a.ckpt, a.nested
    out["overall"] = {"balanced": balanced(z, y), **by[OVERALL]}
    harness.print_header(["scenario", "out-of-fold ADR / IR", "balanced"])
    for name in sorted(set(scenarios)):
        sel = torch.tensor([s == name for s in scenarios])
        out[name] = {"balanced": balanced(z[sel], y[sel]), **by[name]}
    for name in [*sorted(set(scenarios)), OVERALL]:
        r = out[name if name != OVERALL else "overall"]
        harness.print_row([name, f"{r['adr']:.3f} / {r['ir']:.3f}", f"{r['balanced']:.3f}"])
    harness.finish(out)


if __name__ == "__main__":
    main()
