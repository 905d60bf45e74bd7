"""Model configuration: the sizes `build_model` needs, resolved from a preset and a case.

The modalities a model uses come from the case (DESIGN §4), never from a separate flag:
`ModelConfig.for_case` is the one place that turns a case into `use_rgb` / `use_lidar`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from mmcd_data import schema
from mmcd_model.resnet import TRUNK_CHANNELS, TRUNK_STRIDE


@dataclass(frozen=True)
class ModelConfig:
    use_rgb: bool = True
    use_lidar: bool = True
    collaborative: bool = True  # False: the non-collaborative (-solo) setting, ego only
    max_agents: int = schema.MAX_AGENTS  # V in the batch: ego + up to 4 collaborators
    # RGB model (paper §III-B.1)
    image_size: int = 224
    rgb_feature_dim: int = 256
    self_attention: bool = True  # ablation: Table "with / without self-attention"
    attention_heads: int = 4
    aggregator: str = "cross_attention"  # or "concat" (ablation: Table "cross-attention vs concat")
    aggregator_dim: int = 256  # d of W^Q, W^K, W^V
    # LiDAR model (COOPERNAUT-style Point Transformer)
    lidar_points: int = 2048
    keypoints: tuple[int, int] = (512, 128)
    lidar_feature_dim: int = 128  # keypoint feature width; f_lidar is their max-pool, same width
    lidar_neighbors: int = 16  # k of the kNN grouping and vector attention (Zhao et al. 2021: 16)
    # Decision model
    mlp_hidden: int = 256

    def __post_init__(self) -> None:
        if not (self.use_rgb or self.use_lidar):
            raise ValueError("a model needs at least one modality")
        if self.aggregator not in ("cross_attention", "concat"):
            raise ValueError(f"aggregator must be 'cross_attention' or 'concat', not {self.aggregator!r}")
        if self.image_size < TRUNK_STRIDE:
            raise ValueError(f"image_size must be at least {TRUNK_STRIDE} (the trunk's stride), got {self.image_size}")
        if self.max_agents < 1:
            raise ValueError(f"max_agents must be at least 1, got {self.max_agents}")
        if TRUNK_CHANNELS % self.attention_heads:
            raise ValueError(f"attention_heads must divide the trunk's {TRUNK_CHANNELS} channels, got {self.attention_heads}")
        kp = self.keypoints
        if not kp or any(a <= b for a, b in zip(kp, kp[1:])) or kp[-1] < 1:
            raise ValueError(f"keypoints must be a decreasing sequence of counts, got {kp}")
        if self.lidar_points < kp[-1]:
            raise ValueError(f"lidar_points ({self.lidar_points}) is fewer than the {kp[-1]} keypoints")
        if self.lidar_feature_dim % 2 ** len(kp):
            raise ValueError(f"lidar_feature_dim must be divisible by {2 ** len(kp)}, got {self.lidar_feature_dim}")
        if self.lidar_neighbors < 1:
            raise ValueError(f"lidar_neighbors must be positive, got {self.lidar_neighbors}")

    @classmethod
    def for_case(cls, case: schema.Case, split: str = "train", **sizes) -> "ModelConfig":
        mods = case.modalities(split)
        return cls(
            use_rgb=schema.MODALITY_RGB in mods,
            use_lidar=schema.MODALITY_LIDAR in mods,
            collaborative=not case.solo,
            **sizes,
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["keypoints"] = list(self.keypoints)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        if "keypoints" in d:
            d["keypoints"] = tuple(d["keypoints"])
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(sorted(unknown))}")
        return cls(**d)
