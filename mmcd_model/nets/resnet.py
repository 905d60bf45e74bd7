"""ResNet-18 trunk (He et al. 2016) with torchvision's exact parameter and buffer names.

The RGB encoder of the paper (§III-B.1) uses ResNet-18 as its visual backbone. torchvision is
not a dependency, so the trunk is written here; its module tree mirrors
`torchvision.models.resnet18` (conv1, bn1, layer1..layer4 of BasicBlocks with conv1, bn1, conv2,
bn2, downsample.0, downsample.1) so that a torchvision state dict loads unchanged with
`load_torchvision_weights`. The classifier head (`fc`) is not part of the trunk.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mmcd_data.errors import UserError

RESNET18_LAYERS = (2, 2, 2, 2)  # BasicBlocks per stage
RESNET18_WIDTHS = (64, 128, 256, 512)
HEAD_PREFIX = "fc."  # torchvision's classifier: present in its state dict, ignored here


class BasicBlock(nn.Module):
    """Two 3×3 convolutions with a residual; a 1×1 projection when the shape changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


@dataclass(frozen=True)
class TrunkShape:
    """A ResNet of BasicBlocks: stage widths, blocks per stage, and whether the last stage halves
    the map again. ResNet-18 is (64, 128, 256, 512), (2, 2, 2, 2), stride 32; a narrower one
    (`SMALL`) costs a fraction of its multiply-adds, and a last stage at stride 1 keeps a map of
    twice the side, so a 96 × 72 input gives 6 × 5 positions where ResNet-18 gives 3 × 3."""

    widths: tuple[int, ...] = RESNET18_WIDTHS
    blocks: tuple[int, ...] = RESNET18_LAYERS
    last_stride: int = 2

    def __post_init__(self) -> None:
        if len(self.widths) != 4 or len(self.blocks) != 4 or min(self.widths + self.blocks) < 1:
            raise ValueError(
                "a trunk has 4 stages of positive widths and blocks, "
                f"got {self.widths}, {self.blocks}"
            )
        if self.last_stride not in (1, 2):
            raise ValueError(f"last_stride must be 1 or 2, got {self.last_stride}")

    @property
    def channels(self) -> int:
        return self.widths[-1]

    @property
    def stride(self) -> int:
        return 16 * self.last_stride

    def output_size(self, image_size: int) -> int:
        """Side of the feature map for an input side: stride-2 stages (conv1, maxpool, layer2,
        layer3 and layer4 when last_stride = 2), each ⌈n/2⌉."""
        if image_size < self.stride:
            raise ValueError(f"image size must be at least {self.stride} px, got {image_size}")
        side = image_size
        for _ in range(4 + (self.last_stride == 2)):  # k odd, padding k//2
            side = (side - 1) // 2 + 1
        return side


RESNET18 = TrunkShape()
TRUNKS = {"resnet18": RESNET18, "small": TrunkShape((24, 48, 96, 128), (1, 1, 1, 1), last_stride=1)}


class ResNetTrunk(nn.Module):
    """(N, 3, H, W) → (N, C, H', W'): a ResNet without avgpool and fc. With the default shape it
    is torchvision's resnet18 to the parameter name, so its weights load
    (`load_torchvision_weights`)."""

    def __init__(self, shape: TrunkShape = RESNET18) -> None:
        super().__init__()
        self.shape = shape
        self.conv1 = nn.Conv2d(3, shape.widths[0], 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(shape.widths[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_channels = shape.widths[0]
        for i, (blocks, width) in enumerate(zip(shape.blocks, shape.widths)):
            stride = 1 if i == 0 else shape.last_stride if i == 3 else 2
            layer = [BasicBlock(in_channels, width, stride)]
            layer += [BasicBlock(width, width) for _ in range(blocks - 1)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*layer))
            in_channels = width
        self._init_weights()

    def _init_weights(self) -> None:
        # torchvision's initialisation, so a from-scratch trunk trains like theirs.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def ResNet18Trunk() -> ResNetTrunk:  # noqa: N802 (torchvision's name for the default trunk)
    return ResNetTrunk(RESNET18)


def trunk_output_size(image_size: int) -> int:
    """Side of ResNet-18's feature map for an input side (five stride-2 stages, each ⌈n/2⌉)."""
    return RESNET18.output_size(image_size)


def load_torchvision_weights(trunk: nn.Module, path: str | Path) -> None:
    """Load a torchvision `resnet18` state dict file into `trunk` (a ResNet-18-shaped one); the
    `fc.*` head is ignored.

    Strict on everything else: a missing, unexpected or mis-shaped tensor is a UserError
    naming the file. Loaded with `weights_only=True`: never unpickles arbitrary objects.
    """
    path = Path(path)
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise
    except Exception as e:  # corrupt file, pickle of a non-tensor object, ...
        raise UserError(f"{path}: not a loadable state dict ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise UserError(f"{path}: expected a state dict of tensors (torchvision resnet18)")
    trunk_state = {k: v for k, v in state.items() if not k.startswith(HEAD_PREFIX)}
    expected = trunk.state_dict()
    missing = sorted(set(expected) - set(trunk_state))
    unexpected = sorted(set(trunk_state) - set(expected))
    if missing or unexpected:
        raise UserError(
            f"{path}: not a resnet18 state dict: {len(missing)} missing keys "
            f"{missing[:3]}, {len(unexpected)} unexpected keys {unexpected[:3]}"
        )
    wrong = [k for k, v in trunk_state.items() if v.shape != expected[k].shape]
    if wrong:
        k = wrong[0]
        raise UserError(
            f"{path}: {len(wrong)} tensors have the wrong shape, e.g. {k} "
            f"{tuple(trunk_state[k].shape)} (expected {tuple(expected[k].shape)})"
        )
    trunk.load_state_dict(trunk_state, strict=True)
