"""Compare training recipes of an RGB model on a larger validation set than the main job's.

    python bench/rgb_recipe.py --data DATASET/cases/A --val-trials 4 --epochs 6 --lr 3e-4
        --grayscale 0.5 --color 0.4

The main job holds out 2 train trials per scenario (one accident-prone, one normal), so its
validation score moves by whole trials and cannot rank recipes. This bench holds out `--val-
trials` per scenario (stratified by braking, seed 0, `mmcd_model.training.validation`) and trains
on the rest, set up by `mmcd_model.training.prepare.prepare` as `mmcd-model fit` is (the decoded
cache, its batch order, the preset's schedule, clipping, balanced brake weight, augmentation and
auxiliary heads, with the options below put over the preset). After every epoch it prints, in eval
mode, the balanced accuracy ((ADR + drive-frame recall) / 2, 0.5 for any constant answer) of the
validation trials and of every 8th frame of the training trials, and the spread of the validation
logits (≈ 0 when the model gives one answer for everything). The test split is not read. Ends with
one JSON line.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import harness  # a sibling in bench/
import torch
from generalisation_gap import balanced  # a sibling in bench/

from mmcd_model.data import loader
from mmcd_model.training import train, validation
from mmcd_model.training.trainer import predict


def main() -> None:
    p = harness.parser(__doc__)
    p.add_argument(
        "--data", type=Path, required=True, help="a case folder (its train split is read)"
    )
    p.add_argument("--preset", default="cpu", help="the recipe the options below change")
    p.add_argument("--val-trials", type=int, default=4)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--frame-stride", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--rgb-lr-scale", type=float, default=1.0)
    p.add_argument("--color", type=float, default=0.2)
    p.add_argument("--grayscale", type=float, default=0.0)
    p.add_argument("--shift-px", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache", type=Path, default=Path("bench-cache"))
    a = p.parse_args()
    torch.set_num_threads(a.threads)

    with tempfile.TemporaryDirectory(prefix="mmcd-rgb-recipe-") as out:
        cfg = train.fit_config(
            str(a.data),
            out,
            a.preset,
            epochs=a.epochs,
            frame_stride=a.frame_stride,
            lr=a.lr,
            rgb_lr_scale=a.rgb_lr_scale,
            seed=a.seed,
            device="cpu",
            val_trials=a.val_trials,
            val_pin=None,
            cache=str(a.cache),
            augment={"color": a.color, "grayscale": a.grayscale, "shift_px": a.shift_px},
        )
        run = train.prepare(cfg)  # as `mmcd-model fit` sets up, without writing a run folder
        measure(a, run)


def measure(a, run: train.Run) -> None:
    cfg, model, mcfg, data = run.cfg, run.model, run.mcfg, run.data
    cached, val_rows, device = data.cached, data.val_rows, run.ranks.device
    held = validation.held_out(data.validation_pin)
    # a sample of the training frames
    seen_rows = data.train_rows[loader.on_stride(cached.frames[data.train_rows], 8)]
    trainer = run.trainer
    started, rows = time.perf_counter(), []
    for epoch in range(cfg.train.epochs):
        loss = trainer.epoch(epoch)["loss"]
        val_logits = predict(model, cached, val_rows, mcfg, device)
        seen_logits = predict(model, cached, seen_rows, mcfg, device)
        row = {
            "epoch": epoch + 1,
            "loss": loss,
            "seconds": time.perf_counter() - started,
            "val_balanced": balanced(val_logits, torch.from_numpy(cached.brake[val_rows])),
            "val_logit_std": float(val_logits.std()),
            "train_balanced": balanced(seen_logits, torch.from_numpy(cached.brake[seen_rows])),
        }
        rows.append(row)
        print(
            f"epoch {row['epoch']}  loss {row['loss']:.3f}  val balanced {row['val_balanced']:.3f} "
            f"(logit sd {row['val_logit_std']:.2f})  train balanced {row['train_balanced']:.3f}  "
            f"{row['seconds']:.0f} s",
            flush=True,
        )
    harness.finish(
        {
            "args": {k: str(v) for k, v in vars(a).items()},
            "val_trials": sorted(held),
            "epochs": rows,
        }
    )


if __name__ == "__main__":
    main()
