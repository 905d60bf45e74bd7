"""One process or many: `torchrun --nproc_per_node N -m cli.model fit ...` sets WORLD_SIZE,
RANK and LOCAL_RANK; without them the same code runs as one process (docs/model.md §6).

gloo on CPU, nccl on GPU. Only rank 0 writes files; statistics are summed over ranks.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Ranks:
    rank: int
    world_size: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def pick_device(preference: str) -> torch.device:
    if preference == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(preference)


def start(preference: str = "auto") -> Ranks:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = pick_device(preference)
    if world <= 1:
        return Ranks(0, 1, device)
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size(), device)


def stop(ranks: Ranks) -> None:
    if ranks.distributed and dist.is_initialized():
        dist.destroy_process_group()


def all_sum(values: torch.Tensor, ranks: Ranks) -> torch.Tensor:
    """Element-wise sum over ranks (float64 on the rank's device for the collective)."""
    if not ranks.distributed:
        return values
    t = values.to(ranks.device, torch.float64)
    dist.all_reduce(t)
    return t.cpu()


def wrap(model: torch.nn.Module, ranks: Ranks) -> torch.nn.Module:
    if not ranks.distributed:
        return model
    ids = [ranks.device.index] if ranks.device.type == "cuda" else None
    # Unused parameters happen legitimately (e.g. the aggregator on a batch with no collaborator).
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=ids, find_unused_parameters=True
    )


def no_sync(model: torch.nn.Module, last: bool):
    """Skip the gradient all-reduce on all but the last chunk of a step."""
    if last or not isinstance(model, torch.nn.parallel.DistributedDataParallel):
        return contextlib.nullcontext()
    return model.no_sync()


def barrier(ranks: Ranks) -> None:
    if ranks.distributed:
        dist.barrier()
