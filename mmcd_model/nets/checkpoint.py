"""Checkpoints: everything to rebuild a model and continue its run, no pickle
(docs/reliability.md §3).

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts, so it loads with
`torch.load(weights_only=True)`:
`{format, model, optimizer, step, epoch, config, model_config, metrics, rng}`; the optimizer and
rng entries are in a run's `last.pt` only (mmcd_model.training.train), as resuming is all they
serve.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from mmcd_data.errors import UserError
from mmcd_data.io.atomic import atomic_path
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.model import build_model

FORMAT = "mmcd.checkpoint/1"
REQUIRED = ("model", "model_config", "config", "epoch", "step")
MMCD_FAMILY = "mmcd"  # the family of a checkpoint that names none


def save_checkpoint(path: Path, ckpt: dict) -> None:
    """Write `ckpt` to `path` whole or not at all; a failed write (a full disk: torch reports it as
    a RuntimeError of its stream writer) is an error naming the file, and the earlier file stays."""
    try:
        with atomic_path(path) as tmp:
            torch.save({"format": FORMAT, **ckpt}, tmp)
    except (OSError, RuntimeError) as e:
        free = shutil.disk_usage(Path(path).parent).free
        raise UserError(
            f"{path}: could not write the checkpoint ({str(e).splitlines()[0][:160]}; "
            f"{free / 2**20:.1f} MiB free)"
        ) from None


def read_checkpoint(path: Path) -> dict:
    """The checkpoint dict, or a one-line error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a damaged or foreign file
        raise UserError(
            f"{path}: not a readable checkpoint "
            f"({type(e).__name__}: {str(e).splitlines()[0][:160]})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UserError(f"{path}: not an mmcd checkpoint (expected format {FORMAT!r})")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise UserError(f"{path}: checkpoint lacks {', '.join(missing)}")
    return ckpt


def family_of(ckpt: dict) -> str:
    """The name of the model family that trained a checkpoint: the `family` of the FitConfig every
    family's fit saves in config["fit"]; a checkpoint from before families is an MMCD one. Here,
    below eval and the families, so that what reads a checkpoint without dispatching on it (the
    closed loop, mmcd_model/evaluation/online.py) reads the same name the dispatch does."""
    config = ckpt.get("config")
    fit_config = config.get("fit") if isinstance(config, dict) else None
    return fit_config.get("family", MMCD_FAMILY) if isinstance(fit_config, dict) else MMCD_FAMILY


def model_config_of(ckpt: dict, path: Path) -> ModelConfig:
    try:
        return ModelConfig.from_dict(ckpt["model_config"])
    except (TypeError, ValueError, UserError) as e:
        raise UserError(f"{path}: bad model_config in checkpoint ({e})") from None


def load_weights(model: torch.nn.Module, state: dict, path: Path) -> None:
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).replace("\n", " ")[:300]
        raise UserError(
            f"{path}: checkpoint weights do not fit this model shape ({first})"
        ) from None


def load_checkpoint(path: Path) -> tuple[torch.nn.Module, dict]:
    """Rebuild the model from the checkpoint alone: its model_config, then its weights."""
    ckpt = read_checkpoint(path)
    model = build_model(model_config_of(ckpt, path))
    load_weights(model, ckpt["model"], path)
    return model, ckpt


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
