"""Compare training recipes of an RGB model on a larger validation set than the main job's.

    python bench/rgb_recipe.py --data DATASET/cases/A --val-trials 4 --epochs 6 --lr 3e-4 --grayscale 0.5 --color 0.4

The main job holds out 2 train trials per scenario (one accident-prone, one normal), so its
validation score moves by whole trials and cannot rank recipes. This bench holds out
`--val-trials` per scenario (stratified by braking, seed 0, `mmcd_model.training.validation`) and
trains on the rest with the trainer of `mmcd-model fit` (`mmcd_model.training.trainer.Trainer`: the
decoded cache, its batch order, the preset's schedule, clipping, balanced brake weight and
augmentation, with the options below put over the preset). After every epoch it prints, in
eval mode, the balanced accuracy ((ADR + drive-frame recall) / 2, 0.5 for any constant answer)
of the validation trials and of every 8th frame of the training trials, and the spread of the
validation logits (≈ 0 when the model gives one answer for everything). The test split is not
read. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mmcd_model.data import augment, loader
from mmcd_model.data import cache as decoded_cache
from mmcd_model.data.case_folder import open_split
from mmcd_model.evaluation.metrics import balanced_accuracy
from mmcd_model.nets.model import build_model
from mmcd_model.training import distributed, train, train_order, validation
from mmcd_model.training.trainer import Trainer, predict


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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

    cfg = train.fit_config(
        str(a.data),
        "unused",
        a.preset,
        epochs=a.epochs,
        frame_stride=a.frame_stride,
        lr=a.lr,
        rgb_lr_scale=a.rgb_lr_scale,
        seed=a.seed,
        device="cpu",
        augment={"color": a.color, "grayscale": a.grayscale, "shift_px": a.shift_px},
    )
    split = open_split(a.data, "train")
    mcfg = train.model_config(cfg, split.case)
    cached = decoded_cache.open_or_build(split, loader.spec_for(mcfg), a.cache)
    flags = validation.trial_flags(cached.trials, cached.scenarios, cached.brake)
    held = validation.held_out(validation.make_pin(flags, a.val_trials, 0))
    in_val = np.array([t in held for t in cached.trials])
    val_rows = np.flatnonzero(
        in_val & loader.on_stride(cached.frames, cfg.frame_stride)
    )  # as fit scores them
    train_rows = np.flatnonzero(~in_val)
    seen_rows = train_rows[
        loader.on_stride(cached.frames[train_rows], 8)
    ]  # a sample of the training frames
    ranks = distributed.start("cpu")
    plan = train_order.make_plan(
        train_rows, cached.frames[train_rows], cfg.frame_stride, cfg.batch_size, 1, 1, cfg.seed
    )
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg)
    optimizer = train.make_optimizer(model, cfg.lr, cfg.rgb_lr_scale)
    weight = train.resolve_brake_weight(
        cfg.brake_weight,
        cached.brake[train_rows],
        [cached.scenarios[i] for i in train_rows],
        a.data,
    )
    trainer = Trainer(
        cfg,
        mcfg,
        model,
        optimizer,
        plan,
        cached,
        ranks,
        augment.Augment(**cfg.augment),
        brake_weight=weight,
    )
    started, rows = time.perf_counter(), []
    for epoch in range(cfg.epochs):
        loss = trainer.epoch(epoch)["loss"]
        val_logits = predict(model, cached, val_rows, mcfg, ranks.device)
        seen_logits = predict(model, cached, seen_rows, mcfg, ranks.device)
        row = {
            "epoch": epoch + 1,
            "loss": loss,
            "seconds": time.perf_counter() - started,
            "val_balanced": balanced_accuracy(val_logits, torch.from_numpy(cached.brake[val_rows])),
            "val_logit_std": float(val_logits.std()),
            "train_balanced": balanced_accuracy(
                seen_logits, torch.from_numpy(cached.brake[seen_rows])
            ),
        }
        rows.append(row)
        print(
            f"epoch {row['epoch']}  loss {row['loss']:.3f}  val balanced {row['val_balanced']:.3f} "
            f"(logit sd {row['val_logit_std']:.2f})  train balanced {row['train_balanced']:.3f}  "
            f"{row['seconds']:.0f} s",
            flush=True,
        )
    print(
        json.dumps(
            {
                "args": {k: str(v) for k, v in vars(a).items()},
                "val_trials": sorted(held),
                "epochs": rows,
            }
        )
    )


if __name__ == "__main__":
    main()
