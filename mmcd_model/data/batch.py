"""The batch helpers fit, eval, stress and the baselines share: what a model is given of a batch,
and a batch moved to a device. They live below training and evaluation so that evaluating never
needs the trainer (docs/architecture.md §2)."""

from __future__ import annotations

import torch

from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets.config import ModelConfig


def model_view(batch: dict, mcfg: ModelConfig) -> dict:
    """The batch as a model sees it: a student never receives the LiDAR its teacher gets, and no
    model receives the auxiliary targets (training-only, mmcd_model.nets.auxiliary)."""
    drop = set(BK.TARGET_KEYS)
    if not mcfg.use_lidar:
        drop |= {BK.LIDAR, BK.LIDAR_MASK}
    if not mcfg.use_rgb:
        drop |= {BK.RGB, BK.RGB_MASK}
    return {k: v for k, v in batch.items() if k not in drop}


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
