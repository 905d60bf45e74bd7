"""LiDAR model (paper §III-B.2): COOPERNAUT's Point Transformer encoder and keypoint fusion.

Follows COOPERNAUT (Cui et al. 2022, `models/point_transformer.py`): per vehicle, points
(x, y, z, intensity) → MLP → [transition down → Point Transformer block] × 2, taking
N → 512 → 128 keypoints with 128-d features (the paper's "two transformer blocks"). The
message a vehicle shares is its keypoints, 128 × (128 feature + 3 xyz) float32. The ego moves
each collaborator's keypoint xyz into its own LiDAR frame, merges them with its own keypoints,
runs one Point Transformer block over the merged set and max-pools → f_lidar (128-d).

Deviations, each for the 2-core CPU budget or for exact masking:
- no Point Transformer block at the raw-point resolution (COOPERNAUT's `transformer1`);
- one encoder shared by all vehicles (COOPERNAUT has a second `backbone_other`);
- LayerNorm instead of BatchNorm in the transition-down MLPs, applied after the max-pool, so
  padding or masked agents can never leak into another sample through batch statistics;
- the fusion block attends over the merged keypoints directly (COOPERNAUT voxel-pools and
  subsamples them first); absent agents' keypoints are excluded from every neighbourhood.
The layer's first linear maps are applied per point before gathering neighbours
(W·(p_i − p_j) = W p_i − W p_j), the same function at a fraction of the cost.
"""

from __future__ import annotations

import math

import torch
from torch import nn

POINT_CHANNELS = 4  # x, y, z, intensity (schema.LIDAR_COLUMNS)
XYZ = 3


def farthest_point_sample(xyz: torch.Tensor, count: int) -> torch.Tensor:
    """xyz (M, N, 3) → indices (M, count) of iterative farthest points, starting at point 0.

    Deterministic, so a cloud always yields the same keypoints."""
    m, n, _ = xyz.shape
    chosen = torch.zeros(m, count, dtype=torch.long, device=xyz.device)
    nearest = torch.full((m, n), float("inf"), device=xyz.device)
    farthest = torch.zeros(m, dtype=torch.long, device=xyz.device)
    rows = torch.arange(m, device=xyz.device)
    with torch.no_grad():
        for i in range(count):
            chosen[:, i] = farthest
            centre = xyz[rows, farthest].unsqueeze(1)  # (M, 1, 3)
            nearest = torch.minimum(nearest, (xyz - centre).square().sum(-1))  # (M, N)
            farthest = nearest.argmax(dim=1)
    return chosen


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (M, N, C), index (M, S[, k]) → (M, S[, k], C)."""
    m, c = values.shape[0], values.shape[-1]
    flat = index.reshape(m, -1, 1).expand(-1, -1, c)  # (M, S·k, C)
    return torch.gather(values, 1, flat).reshape(*index.shape, c)


def nearest_neighbours(
    query: torch.Tensor, source: torch.Tensor, k: int, source_valid: torch.Tensor | None = None
) -> torch.Tensor:
    """query (M, S, 3), source (M, N, 3) → indices (M, S, k) of the k nearest valid sources."""
    # Exact differences, not the |a|² + |b|² − 2ab matmul form: that one is off by ~1e-3 at
    # LiDAR ranges, so a point would not reliably be its own nearest neighbour. Same speed here.
    distance = torch.cdist(query, source, compute_mode="donot_use_mm_for_euclid_dist")  # (M, S, N)
    if source_valid is not None:
        distance = distance.masked_fill(~source_valid.unsqueeze(1), float("inf"))
    return distance.topk(k, dim=-1, largest=False).indices


class TransitionDown(nn.Module):
    """Farthest-point sampling + kNN grouping + shared MLP on [p_j − p_i, f_j] + max-pool
    (Zhao et al. 2021 §3.3; COOPERNAUT's PointNetSetAbstraction with knn=True)."""

    def __init__(self, in_dim: int, out_dim: int, samples: int, neighbours: int) -> None:
        super().__init__()
        self.samples, self.neighbours = samples, neighbours
        self.from_xyz = nn.Linear(XYZ, out_dim, bias=False)
        self.from_features = nn.Linear(in_dim, out_dim)
        self.linear2 = nn.Linear(out_dim, out_dim)
        self.norm = nn.LayerNorm(out_dim)
        self.relu = nn.ReLU()

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.around(
            xyz, features, farthest_point_sample(xyz, min(self.samples, xyz.shape[1]))
        )

    def around(
        self, xyz: torch.Tensor, features: torch.Tensor, index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The stage at given centres, index (M, S) into the N points (`forward`: the farthest
        points), for a caller that needs the index itself."""
        n = xyz.shape[1]
        centres = gather(xyz, index)  # (M, S, 3)
        group = nearest_neighbours(centres, xyz, min(self.neighbours, n))  # (M, S, k)
        per_point = self.from_xyz(xyz) + self.from_features(features)  # (M, N, D)
        h = self.relu(
            gather(per_point, group) - self.from_xyz(centres).unsqueeze(2)
        )  # (M, S, k, D)
        pooled = self.linear2(h).max(dim=2).values  # (M, S, D)
        # LayerNorm after the pool, not per neighbour as PointNet++'s BN: k times fewer to
        # normalise.
        return centres, self.relu(self.norm(pooled))  # (M, S, 3), (M, S, D)


class PointTransformerBlock(nn.Module):
    """Vector self-attention over k nearest neighbours (Zhao et al. 2021, eq. 3), with
    COOPERNAUT's block layout: fc1 → attention → fc2 + residual.

    y_i = Σ_j softmax_j(γ(φ(x_i) − ψ(x_j) + δ_ij) / √d) ⊙ (α(x_j) + δ_ij), δ_ij = θ(p_i − p_j).
    """

    def __init__(self, dim: int, neighbours: int) -> None:
        super().__init__()
        self.neighbours = neighbours
        self.fc1, self.fc2 = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.w_q = nn.Linear(dim, dim, bias=False)
        self.w_k = nn.Linear(dim, dim, bias=False)
        self.w_v = nn.Linear(dim, dim, bias=False)
        self.delta1, self.delta2 = nn.Linear(XYZ, dim), nn.Linear(dim, dim)
        self.gamma = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.relu = nn.ReLU()
        self.scale = 1.0 / math.sqrt(dim)

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor, valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """xyz (M, S, 3), features (M, S, D), valid (M, S) or None → (M, S, D).

        Invalid points are never anyone's neighbour; their own outputs are meaningless."""
        # never more neighbours than the sample with the fewest valid points has (≥ the ego's)
        k = min(self.neighbours, xyz.shape[1] if valid is None else int(valid.sum(dim=1).min()))
        nbr = nearest_neighbours(xyz, xyz, k, valid)  # (M, S, k)
        x = self.fc1(features)
        q = self.w_q(x).unsqueeze(2)  # (M, S, 1, D)
        keys, values = gather(self.w_k(x), nbr), gather(self.w_v(x), nbr)  # (M, S, k, D)
        p = nn.functional.linear(xyz, self.delta1.weight)  # (M, S, D): θ's first layer per point
        delta = self.relu(p.unsqueeze(2) - gather(p, nbr) + self.delta1.bias)  # (M, S, k, D)
        delta = self.delta2(delta)
        hidden = self.gamma[1](self.gamma[0](q - keys + delta))  # (M, S, k, D)
        # γ's last layer with the 1/√d scale folded into its weights: no pass over (M, S, k, D)
        logits = nn.functional.linear(
            hidden, self.gamma[2].weight * self.scale, self.gamma[2].bias * self.scale
        )
        weights = torch.softmax(logits, dim=2)  # over the k neighbours, per channel
        out = (weights * (values + delta)).sum(dim=2)  # (M, S, D)
        return self.fc2(out) + features


class PointEncoder(nn.Module):
    """One vehicle's cloud (M, N, 4) → its message (M, K, D + 3): keypoint features ‖ xyz."""

    def __init__(self, feature_dim: int, keypoints: tuple[int, int], neighbours: int) -> None:
        super().__init__()
        stages = len(keypoints)
        dims = [
            feature_dim // 2 ** (stages - i) for i in range(stages + 1)
        ]  # COOPERNAUT: 32, 64, 128
        self.keypoints = keypoints[-1]
        self.feature_dim = feature_dim
        self.embed = nn.Sequential(
            nn.Linear(POINT_CHANNELS, dims[0]), nn.ReLU(), nn.Linear(dims[0], dims[0])
        )
        self.down = nn.ModuleList(
            TransitionDown(dims[i], dims[i + 1], keypoints[i], neighbours) for i in range(stages)
        )
        self.blocks = nn.ModuleList(
            PointTransformerBlock(dims[i + 1], neighbours) for i in range(stages)
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.shape[1] < self.keypoints:
            raise ValueError(
                f"a cloud of {points.shape[1]} points cannot give {self.keypoints} keypoints"
            )
        xyz, features = points[..., :XYZ].contiguous(), self.embed(points)  # (M, N, 3), (M, N, D0)
        for down, block in zip(self.down, self.blocks):
            xyz, features = down(xyz, features)  # (M, S_i, 3), (M, S_i, D_i)
            features = block(xyz, features)
        return torch.cat((features, xyz), dim=-1)  # (M, K, D + 3)


def to_ego_frame(xyz: torch.Tensor, lidar_to_ego: torch.Tensor) -> torch.Tensor:
    """xyz (B, V, K, 3) in each agent's LiDAR frame, transforms (B, V, 4, 4) → ego frame."""
    rotation, translation = lidar_to_ego[..., :3, :3], lidar_to_ego[..., :3, 3]
    return xyz @ rotation.transpose(-1, -2) + translation.unsqueeze(2)  # (B, V, K, 3)


class KeypointFusion(nn.Module):
    """Ego-side merge (paper §III-B.2): all present agents' keypoints in the ego frame →
    Point Transformer block over the merged set → max-pool over present keypoints → (B, D)."""

    def __init__(self, feature_dim: int, neighbours: int) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.block = PointTransformerBlock(feature_dim, neighbours)

    def forward(
        self,
        messages: torch.Tensor,
        mask: torch.Tensor,
        lidar_to_ego: torch.Tensor,
        collaborator_keypoints: int | None = None,
    ) -> torch.Tensor:
        """`collaborator_keypoints` k: a collaborator's slot holds keypoints in its first k rows
        only (a message of k keypoints, mmcd_model.nets.message); None: all K."""
        b, v, k, _ = messages.shape  # (B, V, K, D + 3)
        features, xyz = messages[..., : self.feature_dim], messages[..., self.feature_dim :]
        xyz = to_ego_frame(xyz, lidar_to_ego)  # (B, V, K, 3)
        present = mask.unsqueeze(2).expand(b, v, k)  # (B, V, K)
        if collaborator_keypoints is not None:
            held = torch.arange(k, device=mask.device) < collaborator_keypoints  # (K,)
            held = torch.cat((torch.ones_like(held).unsqueeze(0), held.expand(v - 1, k)))
            present = present & held  # (B, V, K): the ego's all, a collaborator's first k
        # An absent agent's transform may be anything (even NaN): pin its keypoints to 0 so
        # nothing non-finite can reach the gradients through the rows masked out below.
        xyz = torch.where(present.unsqueeze(-1), xyz, torch.zeros_like(xyz))
        valid = present.reshape(b, v * k)  # (B, V·K)
        merged = self.block(
            xyz.reshape(b, v * k, XYZ), features.reshape(b, v * k, -1), valid
        )  # (B, V·K, D)
        merged = merged.masked_fill(~valid.unsqueeze(-1), float("-inf"))
        return merged.max(dim=1).values  # (B, D)


class LiDARModel(nn.Module):
    """Every present vehicle encodes its own cloud; the ego fuses the messages → f_lidar."""

    def __init__(self, encoder: PointEncoder, fusion: KeypointFusion) -> None:
        super().__init__()
        self.encoder = encoder
        self.fusion = fusion

    def encode_present(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """points (B, V, P, 4), mask (B, V) → messages (B, V, K, D + 3), zero where absent."""
        b, v = mask.shape
        flat = points.reshape(b * v, *points.shape[2:])  # (B·V, P, 4)
        present = mask.reshape(b * v)  # (B·V,)
        if not bool(present.any()):  # every LiDAR failed: nothing to encode
            width = self.encoder.feature_dim + XYZ
            return points.new_zeros(b, v, self.encoder.keypoints, width)  # (B, V, K, D + 3)
        encoded = self.encoder(flat[present])  # (M, K, D + 3), M = present clouds
        messages = encoded.new_zeros(b * v, *encoded.shape[1:])
        messages = messages.index_put((present.nonzero().squeeze(1),), encoded)  # (B·V, K, D + 3)
        return messages.reshape(b, v, *encoded.shape[1:])  # (B, V, K, D + 3)

    def fuse(
        self,
        messages: torch.Tensor,
        mask: torch.Tensor,
        lidar_to_ego: torch.Tensor,
        collaborator_keypoints: int | None = None,
    ) -> torch.Tensor:
        """The ego's side: messages (B, V, K, D + 3), mask (B, V), transforms → f_lidar (B, D).

        A sample in which no vehicle has LiDAR (the ego's failed, no collaborator's arrived)
        gets f_lidar = 0, as an absent collaborator contributes nothing to the RGB aggregator."""
        anyone = mask.any(dim=1)  # (B,)
        k = collaborator_keypoints
        if bool(anyone.all()):
            return self.fusion(messages, mask, lidar_to_ego, k)
        out = messages.new_zeros(mask.shape[0], self.fusion.feature_dim)  # (B, D)
        if bool(anyone.any()):
            out[anyone] = self.fusion(messages[anyone], mask[anyone], lidar_to_ego[anyone], k)
        return out

    def forward(
        self, points: torch.Tensor, mask: torch.Tensor, lidar_to_ego: torch.Tensor
    ) -> torch.Tensor:
        return self.fuse(self.encode_present(points, mask), mask, lidar_to_ego)  # (B, D)
