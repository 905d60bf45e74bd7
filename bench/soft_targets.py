"""What a KD teacher teaches: how often it brakes on the frames its student trains on, against
the label, by scenario and kind of frame.

    python bench/soft_targets.py RUNS/cpu/C [--ckpt best.pt]

The teacher's checkpoint, in eval mode as `eval` scores and as its soft targets are computed
(mmcd_model.training.trainer.teacher_logits), on every frame of its train split's decoded cache
(the fit's own `--cache`). Rows per scenario: the drive frames and the brake frames of
accident-prone trials (a trial with some brake frame) and the frames of normal trials, each with
the share the teacher brakes on (logit ≥ 0), its mean soft target σ(z / t) at the preset's KD
temperature, and the share where some camera has the hazard in view (the `target_seen` target,
docs/data-contract.md §3.3): a soft target the RGB student can act on only where a camera sees
the hazard. The test split is not read. Ends with one JSON line.
"""

from __future__ import annotations

from pathlib import Path

import harness  # a sibling in bench/
import numpy as np
import torch
from generalisation_gap import open_run, train_cache  # a sibling in bench/

from mmcd_model.nets import batch_keys as BK
from mmcd_model.training import validation
from mmcd_model.training.trainer import predict

KINDS = ("accident-prone, drive frames", "accident-prone, brake frames", "normal trials")


def measure(folder: Path, ckpt: str) -> dict:
    model, _, mcfg, fit = open_run(folder, ckpt)
    cached = train_cache(folder, fit, mcfg)
    rows = np.arange(len(cached))
    z = predict(model, cached, rows, mcfg, torch.device("cpu")).numpy()
    soft = 1.0 / (1.0 + np.exp(-z / float(fit["kd_temperature"])))
    brake = cached.brake > 0.5
    seen = np.asarray(cached.arrays[BK.TARGET_SEEN]).astype(bool)
    flags = validation.trial_flags(cached.trials, cached.scenarios, cached.brake)
    prone = np.array([flags[s][t] for s, t in zip(cached.scenarios, cached.trials)])
    scenarios = np.array(cached.scenarios)
    out: dict = {"run": str(folder), "checkpoint": ckpt, "temperature": fit["kd_temperature"]}
    for name in sorted(set(cached.scenarios)):
        here = scenarios == name
        kinds = (here & prone & ~brake, here & prone & brake, here & ~prone)
        out[name] = {
            kind: {
                "frames": int(sel.sum()),
                "teacher_brakes": float((z[sel] >= 0).mean()) if sel.any() else None,
                "mean_soft_target": float(soft[sel].mean()) if sel.any() else None,
                "hazard_in_view": float(seen[sel].mean()) if sel.any() else None,
            }
            for kind, sel in zip(KINDS, kinds)
        }
    return out


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument("run", type=Path, help="the teacher's fit folder (mmcd-model fit --out)")
    p.add_argument("--ckpt", default="best.pt", help="its checkpoint (what a student reads)")
    a = p.parse_args()
    torch.set_num_threads(2)
    r = measure(a.run, a.ckpt)
    harness.print_header(
        ["scenario", "frames", "teacher brakes", "mean soft target", "hazard in some camera"]
    )
    for name in (k for k in r if isinstance(r[k], dict)):
        for kind in KINDS:
            c = r[name][kind]
            if c["frames"]:
                harness.print_row(
                    [
                        f"{name}, {kind}",
                        c["frames"],
                        f"{c['teacher_brakes']:.2f}",
                        f"{c['mean_soft_target']:.2f}",
                        f"{c['hazard_in_view']:.2f}",
                    ]
                )
    harness.finish(r)


if __name__ == "__main__":
    main()
