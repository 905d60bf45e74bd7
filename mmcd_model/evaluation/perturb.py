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
  `mmcd_model.nets.message_codec` (float32, float16, int8, int4) and is decoded before aggregation
  (then through the model's own link, which leaves a message the model sends as float32 as it is).
- `link` (a channel, `Link`): the collaborators of a frame broadcast their messages one after
  another on one channel of R Mbit/s at 10 Hz. A message of S bytes takes 8·S/R seconds, so a
  frame period carries ⌊0.1 s · R / (8·S)⌋ of them (the link's capacity; the rest of that frame's
  collaborators are not heard). A message travels as ⌈S / 1400⌉ packets and is lost when any of
  them is (broadcast has no retransmission): 1 − (1 − p)^packets. The i-th message arrives
  d + (i + 1)·8·S/R after the frame; one that misses the frame period (0.1 s) is used at the next
  frame, i.e. one frame stale, as `latency` places it.

Draws are seeded by (seed, perturbation, sample key) alone, so results depend neither on the
batch size nor on the order. The same draws serve every strength of a perturbation (common
random numbers): the LiDARs failed at p = 0.25 are among those failed at p = 0.5, and the pose
error at σ = 1 m is twice that at 0.5 m, so a curve's steps come from the strength, not from
fresh noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from mmcd_data.errors import UserError
from mmcd_data.io.text_seed import BLAKE2B_128, seed_from_text
from mmcd_model.nets import batch_keys as BK
from mmcd_model.nets import message_codec
from mmcd_model.nets.batch_keys import EGO_INDEX, LIDAR_MASK, LIDAR_TO_EGO, RGB_MASK
from mmcd_model.nets.message import MessageLayout, through_link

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
        Perturbation(
            "link", "channel (5 % packet loss, 10 ms delay, 10 Hz)", ("6 Mbit/s", "27 Mbit/s"), True
        ),
    )
}


@dataclass(frozen=True)
class Link:
    """A broadcast V2X channel shared by a frame's collaborators (see the module doc). 6 Mbit/s
    is DSRC / IEEE 802.11p's default data rate on a 10 MHz channel, 27 Mbit/s its highest."""

    mbit_s: float
    packet_loss: float = 0.05
    delay_s: float = 0.010  # access and processing, before the first message's airtime
    packet_bytes: int = 1400  # payload per packet
    period_s: float = 0.1  # 10 Hz frames

    def airtime_s(self, message_bytes: int) -> float:
        return 8 * message_bytes / (self.mbit_s * 1e6)

    def capacity(self, message_bytes: int) -> int:
        """Collaborators whose messages fit in one frame period."""
        return int(self.period_s // self.airtime_s(message_bytes))

    def packets(self, message_bytes: int) -> int:
        return -(-message_bytes // self.packet_bytes)

    def message_loss(self, message_bytes: int) -> float:
        return 1 - (1 - self.packet_loss) ** self.packets(message_bytes)

    def late(self, message_bytes: int, order: torch.Tensor) -> torch.Tensor:
        """Bool: the `order`-th message of a frame (0-based) arrives after the frame period."""
        arrival = self.delay_s + (order + 1).double() * self.airtime_s(message_bytes)
        return arrival > self.period_s

    def facts(self, message_bytes: int) -> dict:
        return {
            "message_bytes": message_bytes,
            "packets": self.packets(message_bytes),
            "message_loss": self.message_loss(message_bytes),
            "airtime_ms": 1e3 * self.airtime_s(message_bytes),
            "collaborators_per_frame": self.capacity(message_bytes),
        }


LINKS = {"6 Mbit/s": Link(6.0), "27 Mbit/s": Link(27.0)}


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
        entropy = seed_from_text(seed, name, key, sep="\0", digest=BLAKE2B_128)
        rng = np.random.default_rng(np.random.SeedSequence(entropy))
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


def compression(
    codec: str, messages: dict, batch: dict, layout: MessageLayout
) -> tuple[dict, dict]:
    """Every present collaborator's message through `layout` sent as `codec`, and back (then
    through the model's own link, which leaves a float32 model's message as it is)."""
    masks = {m: batch[f"{m}_mask"] for m in messages}
    return through_link(layout.with_codec(codec), messages, masks), batch


def link(
    channel: Link,
    message_bytes: int,
    messages: dict,
    batch: dict,
    seed: int,
    one_frame_old: tuple[dict, dict],
) -> tuple[dict, dict]:
    """What reaches the ego over `channel` when every collaborator sends `message_bytes`;
    `one_frame_old` is `latency`'s output for k = 1 (each collaborator's message of frame t − 1,
    placed from the ego's current pose), used where a message arrived too late."""
    masks = [batch[k] for k in (RGB_MASK, LIDAR_MASK) if k in batch]
    sending = torch.stack(masks).any(dim=0)[:, 1:]  # (B, V − 1): who has something to send
    order = sending.long().cumsum(dim=1) - 1  # its place in the frame's queue
    heard = sending & (order < channel.capacity(message_bytes))
    u = torch.from_numpy(draws(seed, "link", batch[BK.KEY], (sending.shape[1],), False))
    heard &= (u >= channel.message_loss(message_bytes)).to(heard.device)
    late = heard & channel.late(message_bytes, order).to(heard.device)
    ego = torch.zeros_like(heard[:, :1])
    late, heard = torch.cat((ego, late), dim=1), torch.cat((~ego, heard), dim=1)  # (B, V)
    old_messages, old = one_frame_old

    def pick(now: torch.Tensor, then: torch.Tensor) -> torch.Tensor:
        where = late.view(*late.shape, *([1] * (now.ndim - 2)))
        return torch.where(where, then, now)

    out = {m: pick(t, old_messages[m]) for m, t in messages.items()}
    changes = {k: pick(batch[k], old[k]) & heard for k in (RGB_MASK, LIDAR_MASK) if k in batch}
    if LIDAR_TO_EGO in batch:
        changes[LIDAR_TO_EGO] = pick(batch[LIDAR_TO_EGO], old[LIDAR_TO_EGO])
    return out, _with(batch, **changes)


RANDOM = {
    "lidar_failure": lidar_failure,
    "dropout": dropout,
    "pose_translation": pose_translation,
    "pose_yaw": pose_yaw,
}
