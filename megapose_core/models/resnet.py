"""ResNet-18/34 with torchvision's layout and parameter names, and a free number of input channels.

The official MegaPose backbone ``vanilla_resnet34`` is a copy of torchvision's ResNet with an
``n_input_channels`` argument (M ``models/torchvision_resnet.py``). Attribute names here are the
checkpoint keys (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0``, ``fc``), so the
published weights load without any renaming. torchvision itself is not used.

Shapes for a [B, C, 240, 320] input: conv1 → 120×160, maxpool → 60×80, layer1 60×80, layer2 30×40,
layer3 15×20, layer4 8×10, global average pool → [B, 512], ``fc`` → [B, num_classes].
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

__all__ = ["BasicBlock", "ResNet", "conv1x1", "conv3x3", "resnet18", "resnet34"]


def conv3x3(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    """3×3 convolution, padding 1, no bias."""
    return nn.Conv2d(in_planes, out_planes, kernel_size=3, stride=stride, padding=1, bias=False)


def conv1x1(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    """1×1 convolution, no bias."""
    return nn.Conv2d(in_planes, out_planes, kernel_size=1, stride=stride, bias=False)



def init_weights(module: nn.Module) -> None:
    """torchvision's ResNet initialisation (irrelevant when weights are loaded): He-normal convs, unit BN."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

class BasicBlock(nn.Module):
    """Post-activation residual block: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)).

    The stride sits on ``conv1``; ``downsample`` (Sequential(conv1x1, BN)) maps the shortcut when the
    stride or the width changes.
    """

    expansion = 1

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: Optional[nn.Module] = None
    ) -> None:
        super().__init__()
        self.conv1 = conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + shortcut)


class ResNet(nn.Module):
    """torchvision ResNet (BasicBlock variant) with ``n_input_channels`` inputs.

    Args:
        layers: number of blocks in layer1..layer4 ([2, 2, 2, 2] ResNet-18, [3, 4, 6, 3] ResNet-34).
        num_classes: size of the final ``fc`` (MegaPose uses 512, the backbone's feature size).
        n_input_channels: channels of the input tensor (only ``conv1`` depends on it).

    ``forward(x [B, C, H, W]) -> [B, num_classes]``; ``n_features`` is the output size.
    """

    def __init__(
        self, layers: Sequence[int], num_classes: int = 1000, n_input_channels: int = 3
    ) -> None:
        super().__init__()
        assert len(layers) == 4, f"expected 4 stage depths, got {layers}"
        self.inplanes = 64
        self.conv1 = nn.Conv2d(n_input_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, layers[0], stride=1)
        self.layer2 = self._make_layer(128, layers[1], stride=2)
        self.layer3 = self._make_layer(256, layers[2], stride=2)
        self.layer4 = self._make_layer(512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512 * BasicBlock.expansion, num_classes)
        self.n_input_channels = n_input_channels
        self.n_features = num_classes
        # torchvision's initialisation (irrelevant when weights are loaded).
        init_weights(self)

    def _make_layer(self, planes: int, n_blocks: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * BasicBlock.expansion:
            downsample = nn.Sequential(
                conv1x1(self.inplanes, planes * BasicBlock.expansion, stride),
                nn.BatchNorm2d(planes * BasicBlock.expansion),
            )
        blocks = [BasicBlock(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * BasicBlock.expansion
        blocks += [BasicBlock(self.inplanes, planes) for _ in range(1, n_blocks)]
        return nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        x = torch.flatten(self.avgpool(x), 1)
        return self.fc(x)


def resnet18(num_classes: int = 1000, n_input_channels: int = 3) -> ResNet:
    """ResNet-18 (torchvision layout), random weights."""
    return ResNet([2, 2, 2, 2], num_classes=num_classes, n_input_channels=n_input_channels)


def resnet34(num_classes: int = 1000, n_input_channels: int = 3) -> ResNet:
    """ResNet-34 (torchvision layout), random weights. MegaPose: ``resnet34(512, C_in)``."""
    return ResNet([3, 4, 6, 3], num_classes=num_classes, n_input_channels=n_input_channels)
