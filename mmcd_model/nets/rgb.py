"""RGB model (paper §III-B.1): a per-vehicle RGB encoder and the ego's RGB aggregator.

Encoder: ResNet-18 feature map → multi-head self-attention over its H'×W' positions → three
conv + ReLU layers → flatten → FC → 256. Aggregator: the ego's feature queries the
collaborators' features (cross-attention); the concatenation aggregator is the ablation of the
paper's Table "Cross-attention vs. Concatenation". Beyond the paper (both off in its preset): a
narrower trunk (`ModelConfig.rgb_trunk`) and each view's pose in the ego frame embedded into its
feature before aggregation (`ViewPoseEmbedding`), so the ego knows where a view comes from.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from mmcd_model.nets.message import quantize_pose
from mmcd_model.nets.resnet import RESNET18, ResNetTrunk, TrunkShape

# The paper gives no widths for the three conv layers: halve per layer from the trunk's channels
# (256, 128, 64 after ResNet-18's 512).
CONV_DIVISORS = (2, 4, 8)
POSE_SCALE_M = 50.0  # view positions are given to the embedding in units of 50 m


class SpatialSelfAttention(nn.Module):
    """Multi-head self-attention over the positions of a feature map, with a learned positional
    embedding, a residual and LayerNorm (the paper: "self-attention on the feature map to
    dynamically compute the importance of features at different locations")."""

    def __init__(self, channels: int, positions: int, heads: int) -> None:
        super().__init__()
        self.position = nn.Parameter(torch.zeros(1, positions, channels))
        nn.init.trunc_normal_(self.position, std=0.02)
        self.attention = nn.MultiheadAttention(channels, heads, batch_first=True)
        self.norm = nn.LayerNorm(channels)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        n, c, h, w = fmap.shape
        tokens = fmap.flatten(2).transpose(1, 2)  # (N, H'·W', C)
        if tokens.shape[1] != self.position.shape[1]:
            raise ValueError(
                f"feature map has {h}×{w} positions but the encoder was built for "
                f"{self.position.shape[1]}: images must have the configured image_size"
            )
        x = tokens + self.position
        attended, _ = self.attention(x, x, x, need_weights=False)
        out = self.norm(tokens + attended)  # (N, H'·W', C)
        return out.transpose(1, 2).reshape(n, c, h, w)  # (N, C, H', W')


class RGBEncoder(nn.Module):
    """(N, 3, H, W) ImageNet-normalised images → (N, feature_dim) per-vehicle features."""

    def __init__(
        self,
        image_shape: tuple[int, int],
        feature_dim: int,
        self_attention: bool,
        heads: int,
        trunk: TrunkShape = RESNET18,
    ) -> None:
        super().__init__()
        self.map_shape = (
            trunk.output_size(image_shape[0]),
            trunk.output_size(image_shape[1]),
        )  # (H', W')
        positions = self.map_shape[0] * self.map_shape[1]
        self.image_shape = tuple(image_shape)
        self.feature_dim = feature_dim
        self.trunk = ResNetTrunk(trunk)
        # Ablation (paper Table "with / without self-attention"): None skips the block.
        self.attention = (
            SpatialSelfAttention(trunk.channels, positions, heads) if self_attention else None
        )
        layers: list[nn.Module] = []
        in_channels = trunk.channels
        for out_channels in (trunk.channels // d for d in CONV_DIVISORS):
            layers += [nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.ReLU(inplace=True)]
            in_channels = out_channels
        self.convs = nn.Sequential(*layers)
        # Flatten rather than pool: where a hazard is in the image matters for braking.
        self.fc = nn.Linear(in_channels * positions, feature_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.features_and_map(images)[0]

    def features_and_map(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, feature_dim) features and the attended trunk map (N, C, H', W') they come from
        (what the training-only auxiliary heads read, mmcd_model.nets.auxiliary)."""
        if tuple(images.shape[-2:]) != self.image_shape:
            raise ValueError(
                f"images are {tuple(images.shape[-2:])} (H, W) but the encoder was built for "
                f"{self.image_shape[0]}×{self.image_shape[1]}"
            )
        fmap = self.trunk(images)  # (N, C, H', W')
        if self.attention is not None:
            fmap = self.attention(fmap)
        reduced = self.convs(fmap)  # (N, C/8, H', W')
        return self.fc(reduced.flatten(1)), fmap  # (N, C/8·H'·W') → (N, feature_dim)


def pose_features(to_ego: torch.Tensor, codec: str = "float32") -> torch.Tensor:
    """(..., 4, 4) view → ego transforms → (..., 5): x, y, z in units of POSE_SCALE_M, cos and sin
    of the yaw. What a collaborator sends is its x, y, z and yaw: 4 values as `codec` (float32,
    16 bytes, or float16, 8), which the ego uses as decoded."""
    sent = quantize_pose(pose_message(to_ego), codec)
    t, yaw = sent[..., :3] / POSE_SCALE_M, sent[..., 3:]
    return torch.cat((t, torch.cos(yaw), torch.sin(yaw)), dim=-1)


def pose_message(to_ego: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) view → ego transforms → (..., 4): the x, y, z and yaw a collaborator sends."""
    yaw = torch.atan2(to_ego[..., 1, 0], to_ego[..., 0, 0]).unsqueeze(-1)
    return torch.cat((to_ego[..., :3, 3], yaw), dim=-1)


class ViewPoseEmbedding(nn.Module):
    """Where a view comes from, added to its feature: f_v + MLP(pose_v in the ego frame). The
    paper's aggregator gets features without poses, so a collaborator's "car ahead, 20 m" means
    the same wherever that collaborator stands; with the pose it can be placed (the ego's own pose
    is the identity, so its embedding is a constant the aggregator can learn around)."""

    def __init__(self, feature_dim: int, hidden: int = 64, pose_codec: str = "float32") -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(5, hidden), nn.ReLU(), nn.Linear(hidden, feature_dim))
        self.pose_codec = pose_codec

    def forward(self, features: torch.Tensor, to_ego: torch.Tensor) -> torch.Tensor:
        """features (B, V, C), to_ego (B, V, 4, 4) → (B, V, C)."""
        return features + self.mlp(pose_features(to_ego.to(features.dtype), self.pose_codec))


class CrossAttentionAggregator(nn.Module):
    """Paper §III-B.1, RGB aggregator:
    Q = f_ego W^Q, K = F_collab W^K, V = F_collab W^V, A = softmax(QKᵀ/√d), f_agg = AV,
    f_rgb = f_ego W_ego + f_agg W_agg.

    Absent collaborators get −inf scores, so they take no part in the softmax. With no
    collaborator at all the ego path alone is used: f_rgb = f_ego W_ego (W_agg has no bias, so
    this is the same as f_agg = 0).
    """

    def __init__(self, feature_dim: int, attention_dim: int) -> None:
        super().__init__()
        self.w_q = nn.Linear(feature_dim, attention_dim, bias=False)
        self.w_k = nn.Linear(feature_dim, attention_dim, bias=False)
        self.w_v = nn.Linear(feature_dim, attention_dim, bias=False)
        self.w_ego = nn.Linear(feature_dim, feature_dim)
        self.w_agg = nn.Linear(attention_dim, feature_dim, bias=False)
        self.scale = 1.0 / math.sqrt(attention_dim)

    def forward(
        self, f_ego: torch.Tensor, f_collab: torch.Tensor, collab_mask: torch.Tensor
    ) -> torch.Tensor:
        """f_ego (B, C), f_collab (B, N, C), collab_mask (B, N) True where present → (B, C)."""
        # Absent rows are replaced, not multiplied, by zero: 0 · NaN would still be NaN.
        f_collab = torch.where(collab_mask.unsqueeze(-1), f_collab, torch.zeros_like(f_collab))
        q = self.w_q(f_ego).unsqueeze(1)  # (B, 1, d)
        k, v = self.w_k(f_collab), self.w_v(f_collab)  # (B, N, d)
        scores = (q @ k.transpose(1, 2)).squeeze(1) * self.scale  # (B, N)
        scores = scores.masked_fill(~collab_mask, float("-inf"))
        anyone = collab_mask.any(dim=1, keepdim=True)  # (B, 1)
        # A row with nobody would be softmax(all −inf) = NaN: give it finite scores, then zero it.
        scores = torch.where(anyone, scores, torch.zeros_like(scores))
        attention = torch.softmax(scores, dim=1) * anyone  # (B, N)
        f_agg = (attention.unsqueeze(1) @ v).squeeze(1)  # (B, d)
        return self.w_ego(f_ego) + self.w_agg(f_agg)


class ConcatAggregator(nn.Module):
    """Ablation of the paper's Table "Cross-attention vs. Concatenation": a fixed-slot
    concatenation [f_ego ‖ f_cav1 ‖ … ‖ f_cavN] → linear → C, the plain alternative to
    attention. An absent collaborator's slot is zero, so it contributes nothing (the linear
    layer's bias is applied once): a masked collaborator equals one left out, and with no
    collaborator the ego path alone remains."""

    def __init__(self, feature_dim: int, collaborator_slots: int) -> None:
        super().__init__()
        self.slots = collaborator_slots
        self.project = nn.Linear((1 + collaborator_slots) * feature_dim, feature_dim)

    def forward(
        self, f_ego: torch.Tensor, f_collab: torch.Tensor, collab_mask: torch.Tensor
    ) -> torch.Tensor:
        b, n, c = f_collab.shape
        if n > self.slots:
            raise ValueError(f"{n} collaborators but the concat aggregator has {self.slots} slots")
        filled = torch.where(
            collab_mask.unsqueeze(-1), f_collab, torch.zeros_like(f_collab)
        )  # (B, N, C)
        padding = f_collab.new_zeros(b, self.slots - n, c)  # (B, slots − N, C)
        slots = torch.cat((filled, padding), dim=1).reshape(b, self.slots * c)  # (B, slots·C)
        return self.project(torch.cat((f_ego, slots), dim=1))  # (B, (1 + slots)·C) → (B, C)


class RGBModel(nn.Module):
    """Every present vehicle encodes its own image; the ego aggregates them → f_rgb (B, C)."""

    def __init__(
        self, encoder: RGBEncoder, aggregator: nn.Module, pose: ViewPoseEmbedding | None = None
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.aggregator = aggregator
        self.pose = pose  # None: the paper's aggregator, without view poses

    def encode_present(self, images: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """images (B, V, 3, H, W), mask (B, V) → features (B, V, C), zero where absent."""
        return self.encode_present_with_maps(images, mask)[0]

    def encode_present_with_maps(
        self, images: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As `encode_present`, with the trunk maps of the present images (P, C', H', W') in
        row-major (sample, agent) order of `mask`.

        Only present images go through the encoder: absent slots cost nothing and cannot
        touch the trunk's batch-norm statistics."""
        b, v = mask.shape
        flat = images.reshape(b * v, *images.shape[2:])  # (B·V, 3, H, W)
        present = mask.reshape(b * v)  # (B·V,)
        encoded, maps = self.encoder.features_and_map(flat[present])  # (P, C), P = present images
        features = encoded.new_zeros(b * v, encoded.shape[1])
        features = features.index_put((present.nonzero().squeeze(1),), encoded)  # (B·V, C)
        return features.reshape(b, v, -1), maps  # (B, V, C)

    def place(
        self, features: torch.Tensor, mask: torch.Tensor, to_ego: torch.Tensor | None
    ) -> torch.Tensor:
        """The ego's side, before aggregation: each present view's pose embedded into its feature
        (unchanged without a pose embedding); absent views stay zero."""
        if self.pose is None:
            return features
        if to_ego is None:
            raise ValueError("this RGB model embeds view poses: the batch must carry lidar_to_ego")
        placed = self.pose(features, to_ego)
        return torch.where(mask.unsqueeze(-1), placed, torch.zeros_like(placed))

    def aggregate(
        self, features: torch.Tensor, mask: torch.Tensor, to_ego: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The ego's side: features (B, V, C) as `encode_present` gives them, mask (B, V), the
        views' poses (B, V, 4, 4) when the model embeds them → (B, C)."""
        return self.place_and_aggregate(features, mask, to_ego)[1]

    def place_and_aggregate(
        self, features: torch.Tensor, mask: torch.Tensor, to_ego: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`aggregate`, also returning the placed per-view features (B, V, C) it aggregated."""
        placed = self.place(features, mask, to_ego)
        return placed, self.aggregator(placed[:, 0], placed[:, 1:], mask[:, 1:])

    def forward(
        self, images: torch.Tensor, mask: torch.Tensor, to_ego: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.aggregate(self.encode_present(images, mask), mask, to_ego)  # (B, C)
