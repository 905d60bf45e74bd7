"""The MMCD model (paper §III-B): RGB model, LiDAR model and the decision model, in that order.

`build_model(cfg)` is the one place a `ModelConfig` becomes modules; the constructors below take
sizes and modules only. A batch is a dict (the loader's contract, agent 0 is the ego):

    rgb          (B, V, 3, H, W) float, ImageNet-normalised     iff the model uses RGB
    rgb_mask     (B, V) bool, True where that agent's image exists
    lidar        (B, V, P, 4) float, x y z intensity in the agent's LiDAR frame   iff LiDAR
    lidar_mask   (B, V) bool
    lidar_to_ego (B, V, 4, 4) float, agent LiDAR frame → ego LiDAR frame (identity for the ego)
    brake        (B,) float 0/1;  scenario, key: list[str]

A model never reads the keys of a modality it does not use (a Case D student never sees LiDAR).
"""

from __future__ import annotations

import torch
from torch import nn

from mmcd_model.nets import message

# The batch keys (one spelling for loader, model, trainer, eval and stress), re-exported here for
# the model's users.
from mmcd_model.nets.batch_keys import (  # noqa: F401
    BRAKE,
    EGO_INDEX,
    KEY,
    LIDAR,
    LIDAR_MASK,
    LIDAR_TO_EGO,
    RGB,
    RGB_MASK,
    SCENARIO,
)
from mmcd_model.nets.config import ModelConfig
from mmcd_model.nets.lidar import KeypointFusion, LiDARModel, PointEncoder
from mmcd_model.nets.rgb import (
    ConcatAggregator,
    CrossAttentionAggregator,
    RGBEncoder,
    RGBModel,
    ViewPoseEmbedding,
    pose_message,
)

# Message key: the collaborator's pose in the ego frame (x, y, z, yaw), sent when the RGB model
# embeds view poses (mmcd_model.nets.message).
POSE = message.POSE


class BatchError(ValueError):
    """A batch that does not fit the model: missing modality, wrong shape, no ego observation.
    Not a user error: the loader builds batches for the model from a checked case folder
    (`case_folder.check_modalities`), so one that does not fit is a bug, shown with its
    traceback (cli/errors.py)."""


class DecisionMLP(nn.Module):
    """Paper §III-B.3: p = MLP(f_rgb ‖ f_lidar) (or the one available); three layers → one
    brake logit (σ(logit) = p; the loss takes the logit for numerical stability)."""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.layers(features).squeeze(-1)  # (B, 1) → (B,)


class MMCDModel(nn.Module):
    """forward(batch) → brake logits (B,). `rgb` / `lidar` is None when that modality is unused."""

    def __init__(
        self,
        rgb: RGBModel | None,
        lidar: LiDARModel | None,
        decision: DecisionMLP,
        max_agents: int,
        collaborative: bool,
        compression: message.MessageCompression,
    ) -> None:
        super().__init__()
        if rgb is None and lidar is None:
            raise ValueError("an MMCD model needs an RGB or a LiDAR model")
        self.rgb, self.lidar, self.decision = rgb, lidar, decision
        self.message = compression  # what crosses the link (no parameters: the paper's message)
        self.max_agents = max_agents if collaborative else 1
        self.collaborative = collaborative

    @property
    def modalities(self) -> frozenset[str]:
        return frozenset(
            m for m, part in ((RGB, self.rgb), (LIDAR, self.lidar)) if part is not None
        )

    # --- §III-B.1 and §III-B.2, vehicle side: what every present agent sends ------------------
    def encode(self, batch: dict) -> dict[str, torch.Tensor]:
        """Each present agent's message per modality the model uses: {"rgb": (B, V, C),
        "lidar": (B, V, K, D + 3)}, zero where absent; a collaborator's slot holds what it sends
        (`message.MessageCompression`: r ≤ C values, k ≤ K keypoints of d ≤ D features).
        `decide` is the ego's side, so a receiver can lose, delay or compress messages in between
        (`mmcd_model.evaluation.perturb`)."""
        return self._encode(batch, None)

    def _encode(self, batch: dict, parts: dict | None) -> dict[str, torch.Tensor]:
        messages = {}
        if self.rgb is not None:
            images = _require(batch, RGB, ndim=5)  # (B, V, 3, H, W)
            mask = self._mask(batch, RGB_MASK, images)
            messages[RGB], maps = self.rgb.encode_present_with_maps(images, mask)
            if parts is not None:
                parts["rgb_maps"] = maps  # (P, C', H', W'), P = present images
        if self.lidar is not None:
            points = _require(batch, LIDAR, ndim=4)  # (B, V, P, 4)
            messages[LIDAR] = self.lidar.encode_present(
                points, self._mask(batch, LIDAR_MASK, points)
            )
        # A solo model's own features never cross a link: it computes exactly as a model without
        # the message steps, which only say what it would send.
        if not self.collaborative:
            return messages
        return self._present(self.message.outgoing(messages), batch)

    def _present(self, messages: dict[str, torch.Tensor], batch: dict) -> dict:
        """The slots of absent agents at 0 again, after a step with biases (message.py)."""
        if not self.message.narrowed:
            return messages
        return {m: _zero_absent(t, batch[f"{m}_mask"]) for m, t in messages.items()}

    # --- ego side: RGB aggregation, LiDAR fusion, §III-B.3 decision -----------------------------
    def decide(self, messages: dict[str, torch.Tensor], batch: dict) -> torch.Tensor:
        """Messages (as `encode` gives them) + the batch's masks and poses → brake logits (B,).
        The collaborators' messages cross the link first (`message.MessageCompression.link`)."""
        return self._decide(messages, batch, None)

    def _decide(
        self, messages: dict[str, torch.Tensor], batch: dict, parts: dict | None
    ) -> torch.Tensor:
        if self.collaborative:  # a solo model's messages cross no link (_encode)
            masks = {m: batch[f"{m}_mask"] for m in messages}
            received = self.message.receive(self.message.link(messages, masks))
            messages = self._present(received, batch)
        embeddings = []
        if self.rgb is not None:
            features = messages[RGB]  # (B, V, C)
            mask = self._mask(batch, RGB_MASK, features)
            to_ego = self._to_ego(batch, mask) if self.rgb.pose is not None else None
            placed, f_rgb = self.rgb.place_and_aggregate(
                features, mask, to_ego
            )  # (B, V, C), (B, 256)
            embeddings.append(f_rgb)
            if parts is not None:
                parts.update(rgb_views=features, rgb_placed=placed, rgb=f_rgb)
        if self.lidar is not None:
            keypoints = messages[LIDAR]  # (B, V, K, D + 3)
            mask = self._mask(batch, LIDAR_MASK, keypoints)
            embeddings.append(
                self.lidar.fuse(
                    keypoints,
                    mask,
                    self._to_ego(batch, mask),
                    self.message.collaborator_keypoints if self.collaborative else None,
                )
            )  # (B, D_lidar)
        return self.decision(torch.cat(embeddings, dim=1))  # (B, 256 + D_lidar) → (B,)

    def forward(self, batch: dict) -> torch.Tensor:
        return self.decide(self.encode(batch), batch)

    def forward_parts(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The logits and what training-only heads read (mmcd_model.nets.auxiliary): "rgb_maps" (the
        present images' trunk maps), "rgb_views" (B, V, C) per-view features as sent, "rgb_placed"
        (the same with their poses embedded) and "rgb" (B, C), the aggregated f_rgb."""
        parts: dict[str, torch.Tensor] = {}
        logits = self._decide(self._encode(batch, parts), batch, parts)
        return logits, parts

    def _to_ego(self, batch: dict, mask: torch.Tensor) -> torch.Tensor:
        to_ego = _require(batch, LIDAR_TO_EGO, ndim=4)  # (B, V, 4, 4)
        if to_ego.shape != (*mask.shape, 4, 4):
            raise BatchError(
                f"{LIDAR_TO_EGO} is {tuple(to_ego.shape)}, expected {(*mask.shape, 4, 4)}"
            )
        return to_ego

    def collaborator_message(
        self, batch: dict, agent: int, sample: int = 0
    ) -> dict[str, torch.Tensor]:
        """What `agent` of batch item `sample` sends the ego before coding: {"rgb": (r,)} and/or
        {"lidar": (k, d + 3)} float32, per the modalities this model uses, and {"pose": (4,)} when
        the RGB model embeds view poses; `message_bytes` codes it as it crosses the link.
        Computed as at deployment (eval mode, no gradient); the model's mode is restored
        afterwards."""
        message = {}
        was_training = self.training
        self.eval()
        try:
            self._encode_message(batch, agent, sample, message)
        finally:
            self.train(was_training)
        return message

    def _encode_message(self, batch: dict, agent: int, sample: int, message: dict) -> None:
        with torch.no_grad():
            if self.rgb is not None:
                images = _require(batch, RGB, ndim=5)
                self._check_present(batch, RGB_MASK, images, agent, sample)
                message[RGB] = self.message.send_rgb(
                    self.rgb.encoder(images[sample, agent].unsqueeze(0))
                )[0]  # (1, C) → (r,)
                if self.rgb.pose is not None:  # its pose in the ego frame: x, y, z, yaw
                    message[POSE] = pose_message(
                        _require(batch, LIDAR_TO_EGO, ndim=4)[sample, agent].float()
                    )
            if self.lidar is not None:
                points = _require(batch, LIDAR, ndim=4)
                self._check_present(batch, LIDAR_MASK, points, agent, sample)
                message[LIDAR] = self.message.send_lidar(
                    self.lidar.encoder(points[sample, agent].unsqueeze(0))
                )[0]  # (k, d + 3)

    def message_bytes(self, message: dict[str, torch.Tensor]) -> bytes:
        """A `collaborator_message` as the bytes that cross the link (its PS is their length)."""
        return self.message.layout.encode(message)

    def _mask(self, batch: dict, key: str, data: torch.Tensor) -> torch.Tensor:
        mask = _require(batch, key, ndim=2)
        if mask.dtype != torch.bool or mask.shape != data.shape[:2]:
            raise BatchError(
                f"{key} must be a bool tensor of shape {tuple(data.shape[:2])}, "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        v = mask.shape[1]
        if v > self.max_agents:
            setting = "collaborative" if self.collaborative else "non-collaborative (ego only)"
            raise BatchError(
                f"batch has {v} agents but this {setting} model takes at most {self.max_agents}"
            )
        # The ego's LiDAR may fail (a sample without any LiDAR gets f_lidar = 0, see
        # LiDARModel.fuse); its camera is the one input every model here relies on.
        if key != LIDAR_MASK and not bool(mask[:, EGO_INDEX].all()):
            raise BatchError(
                f"{key}: the ego (agent {EGO_INDEX}) observation is missing in some samples"
            )
        return mask

    def _check_present(
        self, batch: dict, key: str, data: torch.Tensor, agent: int, sample: int
    ) -> None:
        mask = self._mask(batch, key, data)
        if not (0 <= sample < mask.shape[0] and 0 <= agent < mask.shape[1]):
            raise BatchError(f"no agent {agent} in sample {sample}: batch is {tuple(mask.shape)}")
        if not bool(mask[sample, agent]):
            raise BatchError(
                f"agent {agent} of sample {sample} has no {key.removesuffix('_mask')} observation"
            )


def _zero_absent(messages: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, V, …) messages with the slots of absent agents (mask (B, V) False) set to 0."""
    shape = (*mask.shape, *([1] * (messages.ndim - mask.ndim)))
    return torch.where(mask.view(shape), messages, torch.zeros_like(messages))


def _require(batch: dict, key: str, ndim: int) -> torch.Tensor:
    if key not in batch:
        raise BatchError(f"batch has no {key!r}, which this model needs")
    value = batch[key]
    if not isinstance(value, torch.Tensor) or value.ndim != ndim:
        shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise BatchError(f"batch {key!r} must be a {ndim}-d tensor, got {shape}")
    return value


def build_model(cfg: ModelConfig) -> MMCDModel:
    """The one builder: ModelConfig → MMCDModel with the modules the case needs."""
    rgb = lidar = None
    if cfg.use_rgb:
        encoder = RGBEncoder(
            cfg.image_shape,
            cfg.rgb_feature_dim,
            cfg.self_attention,
            cfg.attention_heads,
            cfg.trunk_shape,
        )
        if cfg.aggregator == "concat":
            slots = cfg.max_agents - 1 if cfg.collaborative else 0
            aggregator = ConcatAggregator(cfg.rgb_feature_dim, slots)
        else:
            aggregator = CrossAttentionAggregator(cfg.rgb_feature_dim, cfg.aggregator_dim)
        pose = (
            ViewPoseEmbedding(cfg.rgb_feature_dim, pose_codec=cfg.message_pose)
            if cfg.view_pose
            else None
        )
        rgb = RGBModel(encoder, aggregator, pose)
    if cfg.use_lidar:
        encoder = PointEncoder(cfg.lidar_feature_dim, cfg.keypoints, cfg.lidar_neighbors)
        lidar = LiDARModel(encoder, KeypointFusion(cfg.lidar_feature_dim, cfg.lidar_neighbors))
    in_dim = cfg.rgb_feature_dim * cfg.use_rgb + cfg.lidar_feature_dim * cfg.use_lidar
    decision = DecisionMLP(in_dim, cfg.mlp_hidden)
    # Drawn from their own generator (message.build_compression): the rest as without them.
    compression = message.build_compression(cfg)
    return MMCDModel(rgb, lidar, decision, cfg.max_agents, cfg.collaborative, compression)
