"""The one eval-mode loop: models in eval mode, no gradients, batches in the order they come, the
models' modes restored afterwards. Fit's validation score and the KD teacher's targets
(`mmcd_model.training.trainer.predict`), `mmcd-model eval` and `mmcd-model stress` all run
through it, so a frame gets the same logit whichever command scores it. It lives below training
and evaluation, which do not import each other (docs/architecture.md §2).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import torch

from mmcd_model.data.batch import to_device

Item = TypeVar("Item")
Out = TypeVar("Out")


@contextmanager
def eval_mode(*models: torch.nn.Module) -> Iterator[None]:
    """`models` in eval mode under `torch.no_grad`; each model's mode is restored on the way out,
    so scoring a model in the middle of its training leaves it training."""
    modes = [m.training for m in models]
    for m in models:
        m.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        for m, training in zip(models, modes):
            m.train(training)


def eval_loop(
    models: Iterable[torch.nn.Module], items: Iterable[Item], step: Callable[[Item], Out]
) -> list[Out]:
    """`step(item)` for each item in order, with `models` in eval mode: the loop itself, for a
    caller whose step is more than one forward pass (stress's grid of cells per chunk)."""
    with eval_mode(*models):
        return [step(item) for item in items]


def predict_batches(
    model: torch.nn.Module,
    batches: Iterable[dict],
    device: torch.device,
    forward: Callable[[torch.nn.Module, dict], torch.Tensor] | None = None,
    each: Callable[[dict, torch.Tensor], None] | None = None,
) -> torch.Tensor:
    """The model's outputs over `batches`, concatenated in their order, as float32 on the CPU:
    each batch moved to `device`, then `forward(model, batch)` (default `model(batch)`).
    `each(batch, outputs)` sees every batch on the device with its outputs, for what a caller
    keeps beside them (targets, scenarios, a message). An empty `batches` gives an empty tensor."""

    def step(batch: dict) -> torch.Tensor:
        batch = to_device(batch, device)
        out = (model(batch) if forward is None else forward(model, batch)).float().cpu()
        if each is not None:
            each(batch, out)
        return out

    outputs = eval_loop((model,), batches, step)
    return torch.cat(outputs) if outputs else torch.zeros(0)
