"""Training batches from case shards, in an order that is a pure function of (seed, epoch, slots).

A *slot* is one loader worker of one rank (world_size × max(1, workers) slots). Each epoch the
sorted shard list is permuted with the same seed on every rank and slot s takes every S-th shard,
so no slot is left without data, and every slot yields exactly `steps` chunks of
`batch_size / S` samples (cycling its shards when short). A global batch is one chunk from every
slot, so a one-process run with 2 workers and a two-process run with 1 worker each see the same
global batches.

`--resume` restarts an epoch from its beginning and gets the same chunks; the distributed test
relies on the one-process / two-process equality above.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from dataclasses import dataclass, replace

import torch

from mmcd_data.errors import UserError
from mmcd_model.case_folder import ShardInfo
from mmcd_model.data import SampleSpec, chunks, decode_sample, raw_samples, shuffled


@dataclass(frozen=True)
class TrainPlan:
    shards: tuple[ShardInfo, ...]
    spec: SampleSpec
    batch_size: int  # global: one chunk of batch_size // slots from every slot
    slots: int  # world_size × max(1, workers)
    seed: int
    shuffle_buffer: int

    @property
    def chunk(self) -> int:
        return self.batch_size // self.slots

    @property
    def n_samples(self) -> int:
        """Frames one epoch draws: all of them / frame stride."""
        return sum(len(s.keys) for s in self.shards) // self.spec.frame_stride

    @property
    def steps(self) -> int:
        """Optimiser steps per epoch (the same every epoch): about one pass over its frames."""
        return max(1, self.n_samples // self.batch_size)

    def epoch_spec(self, epoch: int) -> SampleSpec:
        """With a frame stride k, epoch e takes the frames ≡ e (mod k): k epochs see every frame."""
        return replace(self.spec, frame_offset=epoch % self.spec.frame_stride)

    def _kept(self, shard: ShardInfo, spec: SampleSpec) -> int:
        return sum(1 for k in shard.keys if spec.keeps_key(k))

    def slot_shards(self, epoch: int, slot: int, cycle: int = 0) -> list[ShardInfo]:
        rng = random.Random(f"{self.seed}/{epoch}")  # the same permutation on every rank
        order = sorted(self.shards, key=lambda s: str(s.path))
        rng.shuffle(order)
        mine = order[slot :: self.slots]
        if cycle:
            random.Random(f"{self.seed}/{epoch}/{slot}/{cycle}").shuffle(mine)
        return mine

    def slot_stream(self, epoch: int, slot: int) -> Iterator[dict]:
        """Exactly `steps` collated chunks for one slot of one epoch."""
        spec = self.epoch_spec(epoch)
        if sum(self._kept(s, spec) for s in self.slot_shards(epoch, slot)) == 0:
            names = ", ".join(s.path.name for s in self.slot_shards(epoch, slot))
            raise UserError(f"loader slot {slot} gets shards with no kept frames ({names})")

        def cycling() -> Iterator[dict]:
            cycle = 0
            while True:
                yield from raw_samples([str(s.path) for s in self.slot_shards(epoch, slot, cycle)], spec)
                cycle += 1

        rng = random.Random(f"{self.seed}/{epoch}/{slot}/shuffle")
        raws = shuffled(cycling(), self.shuffle_buffer, rng)
        needed = self.steps * self.chunk
        samples = (decode_sample(r, spec) for _, r in zip(range(needed), raws))
        yield from chunks(samples, self.chunk, drop_last=True)


def make_plan(shards, spec: SampleSpec, batch_size: int, world_size: int, workers: int, seed: int,
              shuffle_buffer: int) -> TrainPlan:
    slots = world_size * max(1, workers)
    if len(shards) < slots:
        raise UserError(
            f"{len(shards)} shards cannot feed {world_size} ranks × {max(1, workers)} loader workers "
            f"= {slots} slots: use fewer ranks or workers, or split the case into more shards"
        )
    if batch_size % slots:
        raise UserError(f"batch size {batch_size} must be a multiple of ranks × workers = {slots}")
    plan = TrainPlan(tuple(shards), spec, batch_size, slots, seed, shuffle_buffer)
    if plan.n_samples == 0:
        raise UserError(f"no frames kept from {len(shards)} shards (frame stride {spec.frame_stride})")
    return plan


class _Slots(torch.utils.data.IterableDataset):
    def __init__(self, plan: TrainPlan, epoch: int, slots: list[int]):
        self.plan, self.epoch, self.slots = plan, epoch, slots

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        yield from self.plan.slot_stream(self.epoch, self.slots[0 if info is None else info.id])


def train_steps(plan: TrainPlan, epoch: int, rank: int, workers: int) -> Iterator[list[dict]]:
    """Per optimiser step, this rank's chunks (one per worker, in worker order)."""
    per_rank = max(1, workers)
    slots = [rank * per_rank + w for w in range(per_rank)]
    loader = torch.utils.data.DataLoader(
        _Slots(plan, epoch, slots), batch_size=None, num_workers=workers,
        prefetch_factor=4 if workers else None,
    )
    # With batch_size=None the DataLoader takes items from its workers strictly in turn, and every
    # slot yields the same number of chunks, so chunk i*per_rank + w comes from worker w.
    it = iter(loader)
    for _ in range(plan.steps):
        yield [next(it) for _ in range(per_rank)]
