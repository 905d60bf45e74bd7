"""What can go wrong between the vehicles and the ego's decision, applied at the ego's receiver.

Every vehicle encodes its own sensors (`MMCDModel.encode`); a perturbation changes what reaches
the ego's side (`MMCDModel.decide`): the messages, the masks saying who is present, and the
transforms that move collaborator keypoints into the ego frame. Agent 0 is the ego.

- `lidar_failure` (p): each vehicle's LiDAR, the ego's included, is missing with probability p,
  independently: its `lidar_mask` is False (a model masks absent inputs; a sample with no LiDAR
  at all gets f_lidar = 0).
- `dropout` (p): each collaborator's whole message (RGB and LiDAR) is lost with probability p.
- `pose_translation` (σ_t m) and `pose_yaw` (σ_yaw °): the collaborator pose the ego uses is off
  by Gaussian noise, x and y in the collaborator's frame or a yaw about its z axis
  (`lidar_to_ego` ← `lidar_to_ego` · Δ). The paper's stated limitation (§V) is that poses are exact.
- `latency` (k frames): the collaborators' messages are those of frame t − k of the same trial
  (at 10 Hz, 0.1 s per frame; at the trial's start the first frame), placed from the ego's
  current pose: T = (ego_t → world)⁻¹ · (ego_{t−k} → world) · lidar_to_ego_{t−k}. The ego's own
  data is current.
- `compression` (form): every collaborator message goes through
  `mmcd_model.evaluation.message_codec` (float32, float16, int8) and is decoded before aggregation.

Draws are seeded by (seed, perturbation, sample key) alone, so results depend neither on the
batch size nor on the order. The same draws serve every strength of a perturbation (common
random numbers): the LiDARs failed at p = 0.25 are among those failed at p = 0.5, and the pose
error at σ = 1 m is twice that at 0.5 m, so a curve's steps come from the strength, not from
fresh noise.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import torch

from mmcd_data.errors import UserError
from mmcd_model.evaluation import message_codec
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets.batch_keys import EGO_INDEX, LIDAR_MASK, LIDAR_TO_EGO, RGB_MASK

EGO_TO_WORLD = BK.EGO_TO_WORLD  # the loader's (B, 4, 4) ego LiDAR → world


@dataclass(frozen=True)
class Perturbation:
    name: str
    parameter: str  # axis label of its curves
    strengths: tuple
    collaborators_only: bool  # does nothing without collaborators


PERTURBATIONS = {
    p.name: p
    for p in (
        Perturbation("lidar_failure", "p (each LiDAR missing)", (0.0, 0.25, 0.5, 0.75, 1.0), False),
        Perturbation(
            "dropout", "p (each collaborator's message lost)", (0.0, 0.25, 0.5, 0.75, 1.0), True
        ),
        Perturbation("pose_translation", "σ_t (m, x and y)", (0.0, 0.2, 0.5, 1.0, 2.0), True),
        Perturbation("pose_yaw", "σ_yaw (degrees)", (0.0, 1.0, 2.0, 5.0), True),
        Perturbation("latency", "k (frames stale, 10 Hz)", (0, 1, 2, 5), True),
        Perturbation("compression", "message form", message_codec.CODECS, True),
    )
}


def check_names(names) -> tuple[str, ...]:
    unknown = [n for n in names if n not in PERTURBATIONS]
    if unknown:
        raise UserError(
            f"unknown perturbation {', '.join(map(repr, unknown))}: use {', '.join(PERTURBATIONS)}"
        )
    return tuple(names)


def draws(
    seed: int, name: str, keys: list[str], shape: tuple[int, ...], normal: bool
) -> np.ndarray:
    """(B, *shape) uniform [0, 1) or standard normal draws, one generator per sample key."""
    out = np.empty((len(keys), *shape))
    for i, key in enumerate(keys):
        digest = hashlib.blake2b(f"{seed}\0{name}\0{key}".encode(), digest_size=16).digest()
        rng = np.random.default_rng(np.random.SeedSequence(int.from_bytes(digest, "little")))
        out[i] = rng.standard_normal(shape) if normal else rng.random(shape)
    return out


def _with(batch: dict, **changes) -> dict:
    return {**batch, **changes}


def lidar_failure(p: float, messages: dict, batch: dict, seed: int) -> tuple[dict, dict]:
    if LIDAR_MASK not in batch:
        return messages, batch  # an RGB-only model has no LiDAR to lose
    mask = batch[LIDAR_MASK]
    failed = torch.from_numpy(
        draws(seed, "lidar_failure", batch[BK.KEY], (mask.shape[1],), False) < p
    )
    return messages, _with(batch, **{LIDAR_MASK: mask & ~failed.to(mask.device)})


def dropout(p: float, messages: dict, batch: dict, seed: int) -> tuple[dict, dict]:
    v = next(batch[k].shape[1] for k in (RGB_MASK, LIDAR_MASK) if k in batch)
    lost = torch.from_numpy(draws(seed, "dropout", batch[BK.KEY], (v,), False) < p)
    lost[:, EGO_INDEX] = False  # the ego's own sensors are not sent over the link
    changes = {
        k: batch[k] & ~lost.to(batch[k].device) for k in (RGB_MASK, LIDAR_MASK) if k in batch
    }
    return messages, _with(batch, **changes)


def _pose_noise(batch: dict, delta: np.ndarray) -> dict:
    """lidar_to_ego · Δ for the collaborators; delta (B, V, 4, 4)."""
    to_ego = batch[LIDAR_TO_EGO]
    d = torch.from_numpy(delta).to(to_ego)
    d[:, EGO_INDEX] = torch.eye(4, dtype=to_ego.dtype)  # the ego's own frame is exact
    return _with(batch, **{LIDAR_TO_EGO: to_ego @ d})


def pose_translation(sigma_m: float, messages: dict, batch: dict, seed: int) -> tuple[dict, dict]:
    b, v = batch[LIDAR_TO_EGO].shape[:2]
    z = draws(seed, "pose_translation", batch[BK.KEY], (v, 2), True)
    delta = np.tile(np.eye(4), (b, v, 1, 1))
    delta[..., :2, 3] = sigma_m * z
    return messages, _pose_noise(batch, delta)


def pose_yaw(sigma_deg: float, messages: dict, batch: dict, seed: int) -> tuple[dict, dict]:
    b, v = batch[LIDAR_TO_EGO].shape[:2]
    yaw = math.radians(sigma_deg) * draws(seed, "pose_yaw", batch[BK.KEY], (v,), True)  # (B, V)
    delta = np.tile(np.eye(4), (b, v, 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    delta[..., 0, 0], delta[..., 0, 1], delta[..., 1, 0], delta[..., 1, 1] = c, -s, s, c
    return messages, _pose_noise(batch, delta)


def latency(
    messages: dict, batch: dict, stale_messages: dict, stale: dict, same: torch.Tensor
) -> tuple[dict, dict]:
    """Collaborator slots from `stale` (the batch of frame t − k, row for row); `same` (B,) is
    True where that is frame t itself (k = 0 or the trial's first frame): nothing changes there."""
    out_messages = {
        m: torch.cat((t[:, :1], stale_messages[m][:, 1:]), dim=1) for m, t in messages.items()
    }
    changes = {
        k: torch.cat((batch[k][:, :1], stale[k][:, 1:]), dim=1)
        for k in (RGB_MASK, LIDAR_MASK)
        if k in batch
    }
    now, then = batch[EGO_TO_WORLD].double(), stale[EGO_TO_WORLD].double()  # (B, 4, 4)
    motion = torch.linalg.inv(now) @ then  # ego LiDAR frame at t − k → at t
    placed = (motion.unsqueeze(1) @ stale[LIDAR_TO_EGO].double()).to(
        batch[LIDAR_TO_EGO].dtype
    )  # (B, V, 4, 4)
    placed = torch.where(same.view(-1, 1, 1, 1).to(placed.device), stale[LIDAR_TO_EGO], placed)
    changes[LIDAR_TO_EGO] = torch.cat((batch[LIDAR_TO_EGO][:, :1], placed[:, 1:]), dim=1)
    return out_messages, _with(batch, **changes)


def compression(codec: str, messages: dict, batch: dict) -> tuple[dict, dict]:
    """Every present collaborator's message through the codec and back."""
    out = {}
    for modality, tensor in messages.items():
        mask = batch[f"{modality}_mask"]
        coded = tensor.clone()
        for b, v in mask[:, 1:].nonzero().tolist():
            coded[b, v + 1] = message_codec.roundtrip(modality, tensor[b, v + 1], codec)[0]
        out[modality] = coded
    return out, batch


RANDOM = {
    "lidar_failure": lidar_failure,
    "dropout": dropout,
    "pose_translation": pose_translation,
    "pose_yaw": pose_yaw,
}
