"""Training batches from the decoded cache, in an order that is a pure function of (seed, epoch).

Each epoch takes the train samples whose frame index ≡ epoch (mod frame_stride;
`data.on_stride`) (neighbouring 10 Hz frames are near-duplicates; k epochs see every frame),
permutes them with a generator seeded by (seed, epoch) and cuts `steps` global batches of
`batch_size`. A global batch is split into `slots` = ranks × chunks equal chunks, chunk s going
to rank s // chunks; each chunk is one forward / backward (batch-norm normalises each chunk
alone), so one process with 2 chunks and two ranks with 1 chunk each compute the same gradients.
Augmentation draws from a generator seeded by (seed, epoch, step, slot), so it too is the same
in both and on `--resume`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from mmcd_data.errors import UserError
from mmcd_model.data.loader import on_stride


@dataclass(frozen=True)
class TrainPlan:
    index: np.ndarray  # (N,) cache rows of the training samples (validation trials removed)
    frames: np.ndarray  # (N,) their frame numbers
    frame_stride: int
    batch_size: int  # global
    slots: int  # ranks × chunks per rank
    seed: int

    @property
    def chunk(self) -> int:
        return self.batch_size // self.slots

    def kept(self, epoch: int) -> np.ndarray:
        return self.index[on_stride(self.frames, self.frame_stride, phase=epoch)]

    @property
    def n_samples(self) -> int:
        """Frames one epoch draws (the fewest of any frame offset, so every epoch has as many
        steps)."""
        return min(len(self.kept(e)) for e in range(self.frame_stride))

    @property
    def steps(self) -> int:
        """Optimiser steps per epoch: one pass over this epoch's frames, the last partial batch
        dropped."""
        return max(1, self.n_samples // self.batch_size)

    def batches(self, epoch: int) -> np.ndarray:
        """(steps, batch_size) cache rows of this epoch's global batches."""
        kept = self.kept(epoch)
        order = np.random.default_rng([self.seed, epoch]).permutation(kept)
        need = self.steps * self.batch_size
        if len(order) < need:  # fewer frames than one batch: cycle them
            order = np.resize(order, need)
        return order[:need].reshape(self.steps, self.batch_size)

    def rank_chunks(
        self, batch: np.ndarray, rank: int, chunks: int
    ) -> list[tuple[int, np.ndarray]]:
        """(slot, rows) of the chunks this rank computes for one global batch."""
        return [
            (s, batch[s * self.chunk : (s + 1) * self.chunk])
            for s in range(rank * chunks, (rank + 1) * chunks)
        ]

    def generator(self, epoch: int, step: int, slot: int) -> torch.Generator:
        return torch.Generator().manual_seed(
            int(np.random.SeedSequence([self.seed, epoch, step, slot]).generate_state(1)[0])
        )


def make_plan(
    index: np.ndarray,
    frames: np.ndarray,
    frame_stride: int,
    batch_size: int,
    world_size: int,
    chunks: int,
    seed: int,
) -> TrainPlan:
    slots = world_size * max(1, chunks)
    if batch_size % slots:
        raise UserError(f"batch size {batch_size} must be a multiple of ranks × chunks = {slots}")
    plan = TrainPlan(np.asarray(index), np.asarray(frames), frame_stride, batch_size, slots, seed)
    if plan.n_samples == 0:
        raise UserError(
            f"no training frames kept ({len(index)} samples, frame stride {frame_stride})"
        )
    return plan


def learning_rate(base: float, schedule: str, warmup: float, step: int, total: int) -> float:
    """The rate of optimiser step `step` (0-based) of `total`: 'constant' (the paper's Adam at
    1e-3) or 'cosine': linear warm-up over the first `warmup` fraction of the steps, then a
    half-cosine to zero (Loshchilov & Hutter 2017, SGDR, without restarts)."""
    if schedule == "constant":
        return base
    warm = max(1, round(warmup * total))
    if step < warm:
        return base * (step + 1) / warm
    progress = (step - warm) / max(1, total - warm)
    return base * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
