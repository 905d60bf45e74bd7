"""The collaborator message (docs/model.md §2, "The collaborator message"): what a vehicle
sends, how it is made small, and what the ego does with it.

Sender side, per vehicle, each step a switch of `ModelConfig` (all off is the paper's message):
- `message_tokens` k: of the LiDAR encoder's K keypoints, the k with the highest learnt score
  (a linear score of each keypoint's feature). The kept features are multiplied by σ(score),
  so the score learns through what it keeps. With `message_token_choice = "pool"` instead, the
  k farthest keypoints, each with what its neighbours saw pooled into it (`TokenPool`).
- `message_lidar_dim` d and `message_rgb_dim` r: a linear map to d (keypoint features) or r
  (the RGB feature) values; the ego maps them back to the model's width (`Squeeze.receive`), so
  only the sender's side is narrow. `message_squeeze` says how the two maps start (at random,
  or as a projection and its transpose) and whether the sender bends the feature first (`Squeeze`).
- `message_codec`: how the features cross the link (`message_codec`: float32, float16, int8,
  int4); keypoint xyz never coarser than int8. `message_pose`: the pose's four values as float32
  or float16.
The link: every collaborator's message goes through the codec. In training, its rounding in the
forward pass with the identity as gradient (quantisation-aware training); in eval, the real bytes,
`MessageLayout.encode` then `decode`, so a model is scored on what was decoded. The ego's own
features never cross the link and are never narrowed: the ego's side gets them whole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from mmcd_model.nets import message_codec
from mmcd_model.nets.lidar import TransitionDown, farthest_point_sample, gather

XYZ = 3
POSE = "pose"  # the collaborator's pose in the ego frame: x, y, z, yaw
POSE_VALUES = 4
LIDAR_FEATURES, LIDAR_XYZ = "lidar_features", "lidar_xyz"
POSE_CODECS = ("float32", "float16")


@dataclass(frozen=True)
class Part:
    """One tensor of the message: its name, shape and codec."""

    name: str
    shape: tuple[int, ...]
    codec: str

    @property
    def count(self) -> int:
        return math.prod(self.shape)

    @property
    def bytes(self) -> int:
        return message_codec.size(self.codec, self.count)


def modality_of(part: str) -> str:
    """The message key a part belongs to: the LiDAR's features and xyz are both "lidar"."""
    return "lidar" if part in (LIDAR_FEATURES, LIDAR_XYZ) else part


def xyz_codec(codec: str) -> str:
    """Keypoint positions are never coded coarser than int8: 16 levels over a 65 m box are 4 m."""
    return "int8" if codec == "int4" else codec


@dataclass(frozen=True)
class MessageLayout:
    """The parts one collaborator sends, in the order they are sent."""

    parts: tuple[Part, ...]

    @property
    def bytes(self) -> int:
        return sum(p.bytes for p in self.parts)

    def sizes(self) -> dict[str, int]:
        """PS per message key ("pose", "rgb", "lidar"), the LiDAR's two parts together."""
        out: dict[str, int] = {}
        for p in self.parts:
            out[modality_of(p.name)] = out.get(modality_of(p.name), 0) + p.bytes
        return out

    def encoded_sizes(self, message: dict[str, torch.Tensor]) -> dict[str, int]:
        """As `sizes`, measured: the length of each part's bytes as `encode` writes them."""
        tensors, out = self.tensors(message), {}
        for p in self.parts:
            sent = len(message_codec.encode(tensors[p.name], p.codec))
            out[modality_of(p.name)] = out.get(modality_of(p.name), 0) + sent
        return out

    def roundtrip(self, message: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What the ego holds after `message` crossed the link: decode(encode(message))."""
        return self.decode(self.encode(message))

    def cut(self, modality: str, slot: torch.Tensor) -> list[torch.Tensor]:
        """A slot (..., C) or (..., K, D + 3) → the tensors of this layout's parts it holds:
        RGB its first r values; LiDAR the first k keypoints' first d features and their xyz."""
        if modality != "lidar":
            return [slot[..., : self.parts[0].shape[0]]]
        k, d = self.parts[0].shape
        return [slot[..., :k, :d], slot[..., :k, -XYZ:]]

    def join(self, modality: str, pieces: list[torch.Tensor]) -> torch.Tensor:
        """The parts' tensors → the message of `modality` as sent: (..., r) or (..., k, d + 3)."""
        return pieces[0] if modality != "lidar" else torch.cat(pieces, dim=-1)

    def lay(self, modality: str, sent: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        """A message as sent → laid into the shape of `slot`, zeros elsewhere (differentiable)."""
        pad = torch.nn.functional.pad
        if modality != "lidar":
            return pad(sent, (0, slot.shape[-1] - sent.shape[-1]))
        features = pad(sent[..., :-XYZ], (0, slot.shape[-1] - sent.shape[-1]))
        keypoints = torch.cat((features, sent[..., -XYZ:]), dim=-1)  # (..., k, D + 3)
        return pad(keypoints, (0, 0, 0, slot.shape[-2] - sent.shape[-2]))

    def carrying(self, modality: str) -> MessageLayout:
        """The parts that carry `modality` ("pose", "rgb" or "lidar")."""
        return MessageLayout(tuple(p for p in self.parts if modality_of(p.name) == modality))

    def with_codec(self, codec: str) -> MessageLayout:
        """The same parts with the features (and xyz) sent as `codec`; the pose as it was."""
        return MessageLayout(
            tuple(
                p
                if p.name == POSE
                else Part(p.name, p.shape, xyz_codec(codec) if p.name == LIDAR_XYZ else codec)
                for p in self.parts
            )
        )

    def tensors(self, message: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """{"pose", "rgb", "lidar"} → one tensor per part."""
        out = {}
        for p in self.parts:
            if p.name == LIDAR_FEATURES:
                out[p.name] = message["lidar"][..., :-XYZ]
            elif p.name == LIDAR_XYZ:
                out[p.name] = message["lidar"][..., -XYZ:]
            else:
                out[p.name] = message[p.name]
            if tuple(out[p.name].shape) != p.shape:
                raise ValueError(
                    f"message part {p.name} is {tuple(out[p.name].shape)}, the layout says "
                    f"{p.shape}"
                )
        return out

    def encode(self, message: dict[str, torch.Tensor]) -> bytes:
        """One collaborator's message → the bytes it sends."""
        tensors = self.tensors(message)
        return b"".join(message_codec.encode(tensors[p.name], p.codec) for p in self.parts)

    def decode(self, payload: bytes) -> dict[str, torch.Tensor]:
        """The bytes the ego received → {"pose", "rgb", "lidar"} float32 tensors."""
        if len(payload) != self.bytes:
            raise ValueError(f"a message of this layout is {self.bytes} B, got {len(payload)} B")
        parts, at = {}, 0
        for p in self.parts:
            parts[p.name] = message_codec.decode(payload[at : at + p.bytes], p.codec, p.shape)
            at += p.bytes
        out = {k: v for k, v in parts.items() if k not in (LIDAR_FEATURES, LIDAR_XYZ)}
        if LIDAR_FEATURES in parts:
            out["lidar"] = torch.cat((parts[LIDAR_FEATURES], parts[LIDAR_XYZ]), dim=-1)
        return out


def layout_of(cfg) -> MessageLayout:
    """The message a `ModelConfig`'s collaborator sends."""
    parts = []
    if cfg.use_rgb and cfg.view_pose:
        parts.append(Part(POSE, (POSE_VALUES,), cfg.message_pose))
    if cfg.use_rgb:
        parts.append(Part("rgb", (cfg.message_rgb_dim or cfg.rgb_feature_dim,), cfg.message_codec))
    if cfg.use_lidar:
        k = cfg.message_tokens or cfg.keypoints[-1]
        d = cfg.message_lidar_dim or cfg.lidar_feature_dim
        parts.append(Part(LIDAR_FEATURES, (k, d), cfg.message_codec))
        parts.append(Part(LIDAR_XYZ, (k, XYZ), xyz_codec(cfg.message_codec)))
    return MessageLayout(tuple(parts))


SQUEEZES = ("linear", "projection", "mlp")
TOKEN_CHOICES = ("score", "pool")


class Squeeze(nn.Module):
    """A feature of `width` values sent as `sent` values: a map on the sender (`squeeze`), its
    expansion back to `width` on the ego (`receive`).

    `kind` (ModelConfig.message_squeeze) says how the two start and what the sender may do:
    - "linear": two linear maps with PyTorch's default (random) weights, so at the start the
      ego's view of a collaborator's feature is a random mix of its values;
    - "projection": the same maps started as an orthonormal projection and its transpose, so
      `receive(send(x))` starts as x's nearest point in a d-dimensional subspace: the ego holds
      the collaborator's feature as nearly as d values can say it from the first step;
    - "mlp": "projection" after a residual two-layer MLP on the sender, x + MLP(x), its last
      layer at zero so it starts as "projection": the sender may bend its feature non-linearly
      into what d values carry, which no map on the ego's side can do after the projection
      dropped it."""

    def __init__(self, width: int, sent: int, kind: str = "linear") -> None:
        super().__init__()
        self.send = nn.Linear(width, sent)
        self.receive = nn.Linear(sent, width)
        self.refine = None
        if kind == "linear":
            return
        with torch.no_grad():
            nn.init.orthogonal_(self.send.weight)  # (sent, width), orthonormal rows
            self.receive.weight.copy_(self.send.weight.t())
            self.send.bias.zero_()
            self.receive.bias.zero_()
        if kind == "mlp":
            self.refine = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width))
            nn.init.zeros_(self.refine[-1].weight)
            nn.init.zeros_(self.refine[-1].bias)

    @property
    def sent(self) -> int:
        return self.send.out_features

    def squeeze(self, features: torch.Tensor) -> torch.Tensor:
        """(..., width) → the (..., sent) values a vehicle sends."""
        if self.refine is not None:
            features = features + self.refine(features)
        return self.send(features)


class TokenSelector(nn.Module):
    """(M, K, D + 3) keypoints → the `keep` with the highest learnt score, features × σ(score)."""

    def __init__(self, feature_dim: int, keep: int) -> None:
        super().__init__()
        self.keep = keep
        self.score = nn.Linear(feature_dim, 1)

    def forward(self, keypoints: torch.Tensor) -> torch.Tensor:
        features, xyz = keypoints[..., :-XYZ], keypoints[..., -XYZ:]
        score = self.score(features).squeeze(-1)  # (..., K)
        top = score.topk(self.keep, dim=-1).indices  # (..., k), highest first
        kept = torch.gather(score, -1, top)
        pick = top.unsqueeze(-1)
        features = torch.gather(features, -2, pick.expand(*top.shape, features.shape[-1]))
        xyz = torch.gather(xyz, -2, pick.expand(*top.shape, XYZ))
        return torch.cat((features * torch.sigmoid(kept).unsqueeze(-1), xyz), dim=-1)


class TokenPool(nn.Module):
    """(..., K, D + 3) keypoints → `keep` tokens that summarise them all: the `keep` farthest
    keypoints, each its own feature plus a transition-down stage's max-pool over its
    `neighbours` nearest keypoints (`lidar.TransitionDown`, the encoder's own downsampling).
    Where `TokenSelector` drops the keypoints it does not keep, and what they saw with them, here
    every keypoint within reach of a kept one reaches the ego through it; the sum keeps a token in
    the space of the encoder's features, which the ego's own keypoints are in."""

    def __init__(self, feature_dim: int, keep: int, neighbours: int) -> None:
        super().__init__()
        self.keep = keep
        self.down = TransitionDown(feature_dim, feature_dim, keep, neighbours)

    def forward(self, keypoints: torch.Tensor) -> torch.Tensor:
        lead, (k, width) = keypoints.shape[:-2], keypoints.shape[-2:]
        flat = keypoints.reshape(-1, k, width)  # (M, K, D + 3)
        features, xyz = flat[..., :-XYZ], flat[..., -XYZ:].contiguous()
        index = farthest_point_sample(xyz, self.keep)  # (M, k)
        centres, pooled = self.down.around(xyz, features, index)  # (M, k, 3), (M, k, D)
        tokens = torch.cat((gather(features, index) + pooled, centres), dim=-1)
        return tokens.reshape(*lead, self.keep, width)


class MessageCompression(nn.Module):
    """The sender's steps, the link and the ego's steps for the collaborators' slots (agent 1 on)
    of a batch's messages; the ego's slot (agent 0) is its own full feature throughout.

    Between `outgoing` and `receive` (what `MMCDModel.encode` gives and `decide` takes, so
    stress can lose, delay or recode messages there) a collaborator's slot holds what it sent,
    laid into the slot's full shape: RGB in its first r values, LiDAR in its first k keypoints
    (features in their first d values, xyz in the last 3), zeros elsewhere."""

    def __init__(
        self,
        layout: MessageLayout,
        rgb: Squeeze | None,
        tokens: TokenSelector | TokenPool | None,
        lidar: Squeeze | None,
    ) -> None:
        super().__init__()
        self.layout = layout
        self.rgb, self.tokens, self.lidar = rgb, tokens, lidar
        self.lossy = any(p.codec != "float32" for p in layout.parts if p.name != POSE)
        self.narrowed = any(m is not None for m in (rgb, tokens, lidar))

    @property
    def collaborator_keypoints(self) -> int | None:
        """How many of a collaborator's keypoint slots hold keypoints (None: all)."""
        return None if self.tokens is None else self.tokens.keep

    def send_rgb(self, features: torch.Tensor) -> torch.Tensor:
        """(..., C) → what a vehicle sends, (..., r)."""
        return features if self.rgb is None else self.rgb.squeeze(features)

    def send_lidar(self, keypoints: torch.Tensor) -> torch.Tensor:
        """(..., K, D + 3) → what a vehicle sends, (..., k, d + 3)."""
        if self.tokens is not None:
            keypoints = self.tokens(keypoints)
        if self.lidar is None:
            return keypoints
        return torch.cat((self.lidar.squeeze(keypoints[..., :-XYZ]), keypoints[..., -XYZ:]), dim=-1)

    def outgoing(self, messages: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every vehicle's full features {"rgb": (B, V, C), "lidar": (B, V, K, D + 3)} → the
        collaborators' slots as they sent them (laid into the full shape), the ego's as it is."""
        if not self.narrowed:
            return messages
        out = dict(messages)
        for m, t in messages.items():
            send = self.send_rgb if m == "rgb" else self.send_lidar
            sent = self.layout.carrying(m).lay(m, send(t[:, 1:]), t[:, 1:])
            out[m] = torch.cat((t[:, :1], sent), dim=1)
        return out

    def receive(self, messages: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The collaborators' slots as received → the model's full width, for the ego's side."""
        if not self.narrowed:
            return messages
        out = dict(messages)
        if self.rgb is not None and "rgb" in out:
            t, r = out["rgb"], self.rgb.sent
            out["rgb"] = torch.cat((t[:, :1], self.rgb.receive(t[:, 1:, :r])), dim=1)
        if self.lidar is not None and "lidar" in out:
            t = out["lidar"]
            d = self.lidar.sent
            features = self.lidar.receive(t[:, 1:, :, :d])  # zero slots beyond k: masked later
            out["lidar"] = torch.cat(
                (t[:, :1], torch.cat((features, t[:, 1:, :, -XYZ:]), dim=-1)), dim=1
            )
        return out

    def link(self, messages: dict[str, torch.Tensor], masks: dict[str, torch.Tensor]) -> dict:
        """The collaborators' slots as sent → as the ego holds them. `masks` {"rgb": (B, V) bool,
        …}: who sent that part."""
        if not self.lossy:
            return messages  # float32 is lossless: decode(encode(x)) == x
        if self.training:
            return {m: self._fake(m, t) for m, t in messages.items()}
        return through_link(self.layout, messages, masks)

    def _fake(self, modality: str, t: torch.Tensor) -> torch.Tensor:
        carrying = self.layout.carrying(modality)
        slots = t[:, 1:]
        coded = {
            p.name: message_codec.fake_quantize(piece, p.codec, dims=len(p.shape))
            for p, piece in zip(carrying.parts, carrying.cut(modality, slots))
        }
        joined = carrying.join(modality, [coded[p.name] for p in carrying.parts])
        return torch.cat((t[:, :1], carrying.lay(modality, joined, slots)), dim=1)


def through_link(layout: MessageLayout, messages: dict, masks: dict) -> dict:
    """messages {"rgb": (B, V, …), "lidar": …} as sent → as decoded from the bytes of `layout`,
    for every collaborator whose mask (B, V) is set; the ego's slot (agent 0) as it was."""
    out = {}
    for m, t in messages.items():
        carrying = layout.carrying(m)
        coded = t.clone()
        for b, v in masks[m][:, 1:].nonzero().tolist():
            slot = t[b, v + 1]
            sent = carrying.join(m, carrying.cut(m, slot))
            decoded = carrying.roundtrip({m: sent})[m].to(t)
            coded[b, v + 1] = carrying.lay(m, decoded, slot)
        out[m] = coded
    return out


def build_compression(cfg) -> MessageCompression:
    """The message steps a `ModelConfig` asks for (none: the paper's message).

    Their weights are drawn from a generator of their own, seeded from the run's seed, and the
    global one is left as it was: a run with them draws the same initial weights elsewhere and
    the same data order as a run without them, so two messages compare on the message alone, and
    a solo model, which sends nothing, trains as without them."""
    rgb = tokens = lidar = None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(torch.initial_seed() + MESSAGE_SEED_OFFSET)
        if cfg.use_rgb and cfg.message_rgb_dim:
            rgb = Squeeze(cfg.rgb_feature_dim, cfg.message_rgb_dim, cfg.message_squeeze)
        if cfg.use_lidar and cfg.message_tokens and cfg.message_token_choice == "pool":
            tokens = TokenPool(cfg.lidar_feature_dim, cfg.message_tokens, cfg.lidar_neighbors)
        elif cfg.use_lidar and cfg.message_tokens:
            tokens = TokenSelector(cfg.lidar_feature_dim, cfg.message_tokens)
        if cfg.use_lidar and cfg.message_lidar_dim:
            lidar = Squeeze(cfg.lidar_feature_dim, cfg.message_lidar_dim, cfg.message_squeeze)
    return MessageCompression(layout_of(cfg), rgb, tokens, lidar)


MESSAGE_SEED_OFFSET = 7919  # the message steps' generator: the run's seed + this


def quantize_pose(pose: torch.Tensor, codec: str) -> torch.Tensor:
    """The pose values (..., 4) as the ego decodes them (float16 rounds to nearest even in torch
    and in NumPy alike, so this equals `message_codec.decode(encode(pose))`)."""
    return pose if codec == "float32" else pose.half().float().to(pose.dtype)
