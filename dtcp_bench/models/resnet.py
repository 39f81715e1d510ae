"""A BasicBlock ResNet (18/34) image encoder whose module names and state-dict keys are torchvision's.

Two changes from torchvision, both optional: a configurable base width (16 instead of 64, for CPU), and
``layer4_stride=1``. With torchvision's stride 2 in layer4 a 128×128 image ends as a 4×4 map, too coarse for
TCP's spatial attention; setting layer4's stride to 1 (its first conv and its 1×1 downsample) gives 8×8 and
changes no parameter shape, so torchvision weights still load strictly. Dropping the max-pool instead would
also give 8×8 but at 4× the cost of every layer.
"""

from __future__ import annotations

import math

import torch
from torch import nn

# BasicBlocks per stage: torchvision's 18 and 34, and a 10 (one block per stage, same key names)
RESNET_LAYERS = {10: (1, 1, 1, 1), 18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}


def feature_map_size(image_size: tuple[int, int], layer4_stride: int = 2) -> tuple[int, int]:
    """(H', W') of layer4 for an (H, W) input: every stride-2 step (conv1, max-pool, layer2-4) rounds up."""
    halvings = 4 + (layer4_stride == 2)
    height, width = image_size
    for _ in range(halvings):
        height, width = math.ceil(height / 2), math.ceil(width / 2)
    return height, width


def _conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3×3 convs with a residual; ``downsample`` (1×1 conv + BN) when the shape changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(in_channels, out_channels, stride)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(out_channels, out_channels)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetEncoder(nn.Module):
    """ResNet-18/34 returning ``(embedding, feature_map)`` as TCP's modified torchvision ResNet does.

    ``embedding``: the fc head after global average pooling, (B, embedding_dim); TCP keeps the ImageNet fc.
    ``feature_map``: layer4's output, (B, 8·base_width, H', W'), non-negative (blocks end in ReLU).
    """

    def __init__(
        self,
        depth: int = 18,
        base_width: int = 16,
        layer4_stride: int = 2,
        embedding_dim: int = 1000,
    ) -> None:
        super().__init__()
        if depth not in RESNET_LAYERS:
            raise ValueError(f"ResNet depth must be one of {sorted(RESNET_LAYERS)}, got {depth}")
        blocks = RESNET_LAYERS[depth]
        widths = [base_width * 2**i for i in range(4)]
        strides = (1, 2, 2, layer4_stride)
        self.conv1 = nn.Conv2d(3, base_width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        in_channels = base_width
        stages = []
        for width, stride, count in zip(widths, strides, blocks, strict=True):
            layers = [BasicBlock(in_channels, width, stride)]
            layers += [BasicBlock(width, width) for _ in range(count - 1)]
            stages.append(nn.Sequential(*layers))
            in_channels = width
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(in_channels, embedding_dim)
        self.out_channels = in_channels
        self.layer4_stride = layer4_stride
        for module in self.modules():  # torchvision's initialisation
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(image))))
        feature_map = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        embedding = self.fc(torch.flatten(self.avgpool(feature_map), 1))
        return embedding, feature_map
