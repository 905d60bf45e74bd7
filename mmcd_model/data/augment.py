"""Training-time augmentation of a batch (the batch contract of mmcd_model.data.loader), seeded.

Only transforms that keep left and right meaningful: no horizontal flip (a left turn is not
the mirror image of a right one, and the hazard's side decides the brake). Per image: brightness
and contrast jitter, a grey version (the channel mean) with a given probability, and a small
translation (edge pixels repeated); per cloud: Gaussian jitter
of x, y, z and dropout of a fraction of the points (replaced by copies of others, so the count
stays `lidar_points`). Masks and transforms are never changed, so absent agents stay absent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from mmcd_model.nets import batch_keys as BK


@dataclass(frozen=True)
class Augment:
    color: float = 0.0  # brightness / contrast factors drawn from [1 − c, 1 + c]
    # Probability that an image is replaced by its grey version. The generator paints cars and
    # lights scenes at random per trial, so colour tells trials apart: grey copies push an RGB
    # model from "which trial is this" towards shapes and places (BENCHMARKS.md, "RGB recipe").
    grayscale: float = 0.0
    shift_px: int = 0  # translation drawn from [−s, s] px in x and y
    point_jitter_m: float = 0.0  # σ of the xyz noise in metres
    point_dropout: float = 0.0  # fraction of points replaced

    @property
    def active(self) -> bool:
        return bool(self.color or self.grayscale or self.shift_px or self.point_jitter_m or self.point_dropout)


def apply(batch: dict, aug: Augment, gen: torch.Generator) -> dict:
    if not aug.active:
        return batch
    out = dict(batch)
    if BK.RGB in batch:
        out[BK.RGB] = _images(batch[BK.RGB], aug, gen)
    if BK.LIDAR in batch:
        out[BK.LIDAR] = _points(batch[BK.LIDAR], aug, gen)
    return out


def _images(rgb: torch.Tensor, aug: Augment, gen: torch.Generator) -> torch.Tensor:
    b, v, c, h, w = rgb.shape
    x = rgb.reshape(b * v, c, h, w)
    if aug.color:
        gain = 1 + aug.color * (2 * torch.rand(b * v, 1, 1, 1, generator=gen) - 1)
        contrast = 1 + aug.color * (2 * torch.rand(b * v, 1, 1, 1, generator=gen) - 1)
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * contrast + mean * gain
    if aug.grayscale:
        grey = torch.rand(b * v, 1, 1, 1, generator=gen) < aug.grayscale
        x = torch.where(grey, x.mean(dim=1, keepdim=True).expand_as(x), x)
    if aug.shift_px:
        s = aug.shift_px
        padded = torch.nn.functional.pad(x, (s, s, s, s), mode="replicate")
        offsets = torch.randint(0, 2 * s + 1, (b * v, 2), generator=gen)
        x = torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offsets.tolist())])
    return x.reshape(b, v, c, h, w)


def _points(lidar: torch.Tensor, aug: Augment, gen: torch.Generator) -> torch.Tensor:
    b, v, p, c = lidar.shape
    x = lidar.reshape(b * v, p, c).clone()
    if aug.point_dropout:
        drop = torch.rand(b * v, p, generator=gen) < aug.point_dropout
        source = torch.randint(0, p, (b * v, p), generator=gen)
        rows = torch.where(drop, source, torch.arange(p).expand(b * v, p))
        x = torch.gather(x, 1, rows.unsqueeze(-1).expand(-1, -1, c))
    if aug.point_jitter_m:
        x[..., :3] += aug.point_jitter_m * torch.randn(b * v, p, 3, generator=gen)
    return x.reshape(b, v, p, c)
