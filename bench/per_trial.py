"""Per trial, what trained models decide: of each trial's brake frames, how many each model brakes
on, and of its drive frames, how many it brakes on wrongly — to tell a model that learnt the
hazard (it brakes in every accident-prone trial, test or train) from one that learnt its
training trials (every brake frame of a training trial, none of a test trial's).

    python bench/per_trial.py --split test --scenario red_light RUNS/cpu/C RUNS/cpu/D RUNS/cpu/A

For each fit folder (`mmcd-model fit --out`): its `best.pt`, scored in eval mode as `eval` scores,
on the chosen split of the case folder it was trained on (every frame). A test split is decoded
into `--cache` (default: a `per-trial-cache` folder beside the first run); the train split reuses
the fit's own cache. Rows: trials of the scenario; per model `hits/brake frames  false/drive
frames  mean brake-frame logit`. Ends with one JSON line.
"""

from __future__ import annotations

from pathlib import Path

import harness  # a sibling in bench/
import numpy as np
import torch
from generalisation_gap import open_run, train_cache  # a sibling in bench/

from mmcd_model.data import cache as decoded_cache
from mmcd_model.data import loader
from mmcd_model.data.case_folder import open_split
from mmcd_model.training.trainer import predict


def per_trial(folder: Path, split_name: str, scenario: str, test_cache: Path) -> dict:
    model, _, mcfg, fit = open_run(folder, "best.pt")
    if split_name == "train":
        cached = train_cache(folder, fit, mcfg)
    else:  # decoded without the auxiliary targets, as eval decodes a test split
        split = open_split(Path(fit["data"]), split_name)
        cached = decoded_cache.open_or_build(split, loader.spec_for(mcfg), test_cache)
    rows = np.array([i for i, s in enumerate(cached.scenarios) if s == scenario], dtype=np.int64)
    if rows.size == 0:
        raise SystemExit(f"{folder}: no {scenario!r} frames in its {split_name} split")
    brake_logit = predict(model, cached, rows, mcfg, torch.device("cpu")).numpy()
    brake = cached.brake[rows].astype(bool)
    trials = np.array([cached.trials[i] for i in rows])
    out = {}
    for trial in sorted(set(trials)):
        m = trials == trial
        b, said = brake[m], brake_logit[m] > 0
        out[trial] = {
            "brake_frames": int(b.sum()),
            "hits": int((said & b).sum()),
            "drive_frames": int((~b).sum()),
            "false_brakes": int((said & ~b).sum()),
            "mean_brake_logit": float(brake_logit[m][b].mean()) if b.any() else None,
        }
    return out


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument("runs", nargs="+", type=Path, help="fit output folders")
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--scenario", required=True, help="e.g. red_light")
    p.add_argument("--cache", type=Path, help="decoded cache of the test split")
    a = p.parse_args()
    torch.set_num_threads(2)
    test_cache = a.cache or a.runs[0].parent / "per-trial-cache"
    results = {str(f): per_trial(f, a.split, a.scenario, test_cache) for f in a.runs}
    names = list(results)
    harness.print_header(["trial", *(Path(n).name for n in names)])
    for trial in results[names[0]]:
        cells = []
        for n in names:
            r = results[n][trial]
            logit = "" if r["mean_brake_logit"] is None else f"  {r['mean_brake_logit']:+.2f}"
            cells.append(
                f"{r['hits']}/{r['brake_frames']}  {r['false_brakes']}/{r['drive_frames']}{logit}"
            )
        harness.print_row([trial, *cells])
    harness.finish(results)


if __name__ == "__main__":
    main()
