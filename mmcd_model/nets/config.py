"""Model configuration: the sizes `build_model` needs, resolved from a preset and a case.

The modalities a model uses come from the case (docs/data-contract.md §4), never from a separate
flag: `ModelConfig.for_case` is the one place that turns a case into `use_rgb` / `use_lidar`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from mmcd_data import schema
from mmcd_data.errors import UserError
from mmcd_model.nets import message, message_codec
from mmcd_model.nets.resnet import TRUNKS, TrunkShape


@dataclass(frozen=True)
class ModelConfig:
    use_rgb: bool = True
    use_lidar: bool = True
    collaborative: bool = True  # False: the non-collaborative (-solo) setting, ego only
    max_agents: int = schema.MAX_AGENTS  # V in the batch: ego + up to 4 collaborators
    # RGB model (paper §III-B.1)
    image_size: int = 224  # input width in px
    image_height: int = 0  # input height in px; 0 = square (the paper's 224 × 224)
    rgb_feature_dim: int = 256
    # The trunk (mmcd_model.nets.resnet.TRUNKS): "resnet18" is the paper's; "small" is a narrower
    # ResNet whose last stage keeps stride 16, for two CPU cores (docs/model.md §1).
    rgb_trunk: str = "resnet18"
    # Each view's pose in the ego frame (x, y, z, yaw: 16 bytes a collaborator sends) embedded and
    # added to its feature before aggregation; False is the paper's aggregator, which gets
    # features without poses (docs/model.md §1).
    view_pose: bool = False
    self_attention: bool = True  # ablation: Table "with / without self-attention"
    attention_heads: int = 4
    aggregator: str = "cross_attention"  # or "concat" (ablation: Table "cross-attention vs concat")
    aggregator_dim: int = 256  # d of W^Q, W^K, W^V
    # LiDAR model (COOPERNAUT-style Point Transformer)
    lidar_points: int = 2048
    # The LiDAR stage (mmcd_model.data.preprocess): a box (x_min, x_max, y_min, y_max,
    # z_min, z_max) in metres in the ego's ground frame (base_link: x forward, z up from the road).
    # Each agent keeps the returns inside it, which with z_min above the road drops the ground,
    # and samples lidar_points of those. Empty = the raw cloud (the paper's setting).
    lidar_roi: tuple[float, ...] = ()
    lidar_voxel: float = 0.0  # after the ROI, one return per voxel of this side (m); 0 = off
    keypoints: tuple[int, int] = (512, 128)
    lidar_feature_dim: int = 128  # keypoint feature width; f_lidar is their max-pool, same width
    lidar_neighbors: int = 16  # k of the kNN grouping and vector attention (Zhao et al. 2021: 16)
    # Decision model
    mlp_hidden: int = 256
    # The collaborator message (mmcd_model.nets.message, docs/model.md §2, "The collaborator
    # message"); the defaults are the paper's message: every keypoint, the full widths, float32.
    message_tokens: int = 0  # LiDAR keypoints sent: the top-k by a learnt score; 0 = all
    # How those k are made: "score" (the top-k, message.TokenSelector) or "pool" (the k farthest,
    # each pooling its neighbours, message.TokenPool); no effect without message_tokens.
    message_token_choice: str = "score"
    message_lidar_dim: int = 0  # keypoint feature values sent (the ego expands); 0 = all
    message_rgb_dim: int = 0  # RGB feature values sent (the ego expands); 0 = all
    # How the narrowing maps start and what the sender may do (message.Squeeze): "linear",
    # "projection" or "mlp"; no effect without message_lidar_dim / message_rgb_dim.
    message_squeeze: str = "linear"
    message_codec: str = "float32"  # float32 | float16 | int8 | int4; lossy ones train in the loop
    message_pose: str = "float32"  # the view pose's 4 values: float32 (16 B) or float16 (8 B)
    message_budget: int = 0  # bytes per collaborator a message may take; 0 = no limit

    def __post_init__(self) -> None:
        if not (self.use_rgb or self.use_lidar):
            raise UserError("a model needs at least one modality")
        if self.aggregator not in ("cross_attention", "concat"):
            raise UserError(
                f"aggregator must be 'cross_attention' or 'concat', not {self.aggregator!r}"
            )
        if self.rgb_trunk not in TRUNKS:
            raise UserError(f"rgb_trunk must be one of {', '.join(TRUNKS)}, not {self.rgb_trunk!r}")
        stride, channels = self.trunk_shape.stride, self.trunk_shape.channels
        if min(self.image_size, self.image_shape[0]) < stride:
            raise UserError(
                f"image_size and image_height must be at least {stride} (the trunk's stride), "
                f"got {self.image_size} × {self.image_shape[0]}"
            )
        roi = self.lidar_roi
        if roi and (len(roi) != 6 or not all(lo < hi for lo, hi in zip(roi[::2], roi[1::2]))):
            raise UserError(
                "lidar_roi must be (x_min, x_max, y_min, y_max, z_min, z_max) with min < max, "
                f"got {roi}"
            )
        if self.max_agents < 1:
            raise UserError(f"max_agents must be at least 1, got {self.max_agents}")
        if channels % self.attention_heads:
            raise UserError(
                f"attention_heads must divide the trunk's {channels} channels, "
                f"got {self.attention_heads}"
            )
        kp = self.keypoints
        if not kp or any(a <= b for a, b in zip(kp, kp[1:])) or kp[-1] < 1:
            raise UserError(f"keypoints must be a decreasing sequence of counts, got {kp}")
        if self.lidar_voxel < 0:
            raise UserError(f"lidar_voxel must be ≥ 0, got {self.lidar_voxel}")
        if self.lidar_points < kp[-1]:
            raise UserError(
                f"lidar_points ({self.lidar_points}) is fewer than the {kp[-1]} keypoints"
            )
        if self.lidar_feature_dim % 2 ** len(kp):
            raise UserError(
                f"lidar_feature_dim must be divisible by {2 ** len(kp)}, "
                f"got {self.lidar_feature_dim}"
            )
        if self.lidar_neighbors < 1:
            raise UserError(f"lidar_neighbors must be positive, got {self.lidar_neighbors}")
        self._check_message()

    def _check_message(self) -> None:
        for name, limit in (
            ("message_tokens", self.keypoints[-1]),
            ("message_lidar_dim", self.lidar_feature_dim),
            ("message_rgb_dim", self.rgb_feature_dim),
        ):
            value = getattr(self, name)
            if not 0 <= value <= limit:
                raise UserError(f"{name} must be between 0 (all) and {limit}, got {value}")
        for name, allowed in (
            ("message_codec", message_codec.CODECS),
            ("message_token_choice", message.TOKEN_CHOICES),
            ("message_squeeze", message.SQUEEZES),
            ("message_pose", message.POSE_CODECS),
        ):
            if getattr(self, name) not in allowed:
                raise UserError(
                    f"{name} must be one of {', '.join(allowed)}, not {getattr(self, name)!r}"
                )
        if self.message_budget < 0:
            raise UserError(f"message_budget must be ≥ 0 (0: no limit), got {self.message_budget}")
        layout = message.layout_of(self)
        if self.message_budget and layout.bytes > self.message_budget:
            parts = ", ".join(f"{k} {v} B" for k, v in layout.sizes().items())
            raise UserError(
                f"a collaborator's message is {layout.bytes} B ({parts}), over message_budget = "
                f"{self.message_budget} B: lower message_tokens, message_lidar_dim, "
                "message_rgb_dim or choose a smaller message_codec"
            )

    @property
    def trunk_shape(self) -> TrunkShape:
        return TRUNKS[self.rgb_trunk]

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of the RGB input."""
        return (self.image_height or self.image_size, self.image_size)

    @classmethod
    def for_case(cls, case: schema.Case, split: str = "train", **sizes) -> ModelConfig:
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
        d["lidar_roi"] = list(self.lidar_roi)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        for name in ("keypoints", "lidar_roi"):
            if name in d:
                d[name] = tuple(d[name])
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise UserError(f"unknown model config keys: {', '.join(sorted(unknown))}")
        return cls(**d)


def modalities_of(mcfg: ModelConfig) -> frozenset[str]:
    """The modalities a model reads, as the case folders name them."""
    return frozenset(
        m
        for m, on in ((schema.MODALITY_RGB, mcfg.use_rgb), (schema.MODALITY_LIDAR, mcfg.use_lidar))
        if on
    )
