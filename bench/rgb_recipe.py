"""Compare training recipes of an RGB model on a larger validation set than the main job's.

    python bench/rgb_recipe.py --data DATASET/cases/A --val-trials 4 --epochs 6 --lr 3e-4 --grayscale 0.5 --color 0.4

The main job holds out 2 train trials per scenario (one accident-prone, one normal), so its
validation score moves by whole trials and cannot rank recipes. This bench holds out
`--val-trials` per scenario (stratified by braking, seed 0, `mmcd_model.validation`), trains
on the rest as `mmcd-model fit` does (the decoded cache, its batch order, cosine rate with
warm-up, clipping at 5, balanced brake weight, `mmcd_model.augment`), and after every epoch
prints, in eval mode, the balanced accuracy ((ADR + drive-frame recall) / 2, 0.5 for any
constant answer) of the validation trials and of every 8th frame of the training trials, and
the spread of the validation logits (≈ 0 when the model gives one answer for everything).
`--weight-decay` uses AdamW; `--agent-dropout` hides that share of the collaborators' images
per sample. The test split is not read. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mmcd_model import augment, data, train, train_order, validation
from mmcd_model import batch_keys as BK
from mmcd_model import cache as decoded_cache
from mmcd_model.case_folder import open_split
from mmcd_model.kd import bce_loss
from mmcd_model.model import build_model
from mmcd_model.trainer import model_view, predict


def balanced(logits: torch.Tensor, targets: torch.Tensor) -> float:
    brake = targets > 0.5
    return 0.5 * (float((logits[brake] >= 0).float().mean()) + float((logits[~brake] < 0).float().mean()))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="a case folder (its train split is read)")
    p.add_argument("--preset", default="cpu", help="model sizes and batch size from this preset")
    p.add_argument("--val-trials", type=int, default=4)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--frame-stride", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.0)
    p.add_argument("--color", type=float, default=0.2)
    p.add_argument("--grayscale", type=float, default=0.0)
    p.add_argument("--shift-px", type=int, default=4)
    p.add_argument("--agent-dropout", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache", type=Path, default=Path("bench-cache"))
    a = p.parse_args()
    torch.set_num_threads(a.threads)

    cfg = train.fit_config(str(a.data), "unused", a.preset)
    split = open_split(a.data, "train")
    mcfg = train.model_config(cfg, split.case)
    cached = decoded_cache.open_or_build(split, data.spec_for(mcfg), a.cache)
    flags = validation.trial_flags(cached.trials, cached.scenarios, cached.brake)
    held = validation.held_out(validation.make_pin(flags, a.val_trials, 0))
    in_val = np.array([t in held for t in cached.trials])
    val_rows = np.flatnonzero(in_val & (cached.frames % 2 == 0))
    train_rows = np.flatnonzero(~in_val)
    seen_rows = train_rows[cached.frames[train_rows] % 8 == 0]
    plan = train_order.make_plan(train_rows, cached.frames[train_rows], a.frame_stride, cfg.batch_size, 1, 1, a.seed)
    torch.manual_seed(a.seed)
    model = build_model(mcfg)
    opt = (torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=a.weight_decay) if a.weight_decay
           else torch.optim.Adam(model.parameters(), lr=a.lr))
    weight = train.resolve_brake_weight("balanced", cached.brake[train_rows], a.data)
    aug = augment.Augment(color=a.color, grayscale=a.grayscale, shift_px=a.shift_px)
    total, step, started, rows = plan.steps * a.epochs, 0, time.perf_counter(), []
    for epoch in range(a.epochs):
        model.train()
        losses = []
        for i, batch_rows in enumerate(plan.batches(epoch)):
            for group in opt.param_groups:
                group["lr"] = train_order.learning_rate(a.lr, "cosine", 0.05, step, total)
            gen = plan.generator(epoch, i, 0)
            batch = augment.apply(cached.batch(batch_rows), aug, gen)
            if a.agent_dropout and BK.RGB_MASK in batch:
                hide = torch.rand(batch[BK.RGB_MASK].shape, generator=gen) < a.agent_dropout
                hide[:, 0] = False  # the ego's camera is always there
                batch[BK.RGB_MASK] = batch[BK.RGB_MASK] & ~hide
            loss = bce_loss(model(model_view(batch, mcfg)), batch[BK.BRAKE], weight)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            step += 1
            losses.append(float(loss.detach()))
        val_logits = predict(model, cached, val_rows, mcfg, torch.device("cpu"))
        seen_logits = predict(model, cached, seen_rows, mcfg, torch.device("cpu"))
        row = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "seconds": time.perf_counter() - started,
               "val_balanced": balanced(val_logits, torch.from_numpy(cached.brake[val_rows])),
               "val_logit_std": float(val_logits.std()),
               "train_balanced": balanced(seen_logits, torch.from_numpy(cached.brake[seen_rows]))}
        rows.append(row)
        print(f"epoch {row['epoch']}  loss {row['loss']:.3f}  val balanced {row['val_balanced']:.3f} "
              f"(logit sd {row['val_logit_std']:.2f})  train balanced {row['train_balanced']:.3f}  "
              f"{row['seconds']:.0f} s", flush=True)
    print(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "val_trials": sorted(held), "epochs": rows}))


if __name__ == "__main__":
    main()
