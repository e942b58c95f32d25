"""Pre-activation "WideResNet" backbones of the official MegaPose code (M ``models/wide_resnet.py``).

Selected by ``backbone_str`` ``"resnet34"`` (WideResNet34), ``"resnet18"`` (WideResNet18) and
``"resnet34_width=W"``. They differ from torchvision's ResNet:

- ``conv1`` is 5×5, stride 2, padding 2 (no bias), then BN, ReLU, maxpool 3/2/1;
- blocks are pre-activation (``BasicBlockV2``); the shortcut of a downsampling block is a bare 1×1
  convolution (key ``downsample.weight``) applied to the *activated* input;
- there is no final BN/ReLU, no pooling and no ``fc``: ``forward`` returns the 4-D layer4 map
  [B, 512·w, H/32, W/32]; the pose network averages it over H×W.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn


from .resnet import conv3x3, init_weights

__all__ = ["BasicBlockV2", "WideResNet", "WideResNet18", "WideResNet34"]

STAGE_DEPTHS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}


class BasicBlockV2(nn.Module):
    """Pre-activation block ("Identity Mappings in Deep Residual Networks").

    a = relu(bn1(x)); shortcut = downsample(a) if downsampling else x;
    out = conv2(relu(bn2(conv1(a)))) + shortcut.
    """

    expansion = 1

    def __init__(
        self, inplanes: int, planes: int, stride: int = 1, downsample: Optional[nn.Module] = None
    ) -> None:
        super().__init__()
        self.bn1 = nn.BatchNorm2d(inplanes)
        self.conv1 = conv3x3(inplanes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv2 = conv3x3(planes, planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = F.relu(self.bn1(x))
        shortcut = x if self.downsample is None else self.downsample(a)
        out = F.relu(self.bn2(self.conv1(a)))
        return self.conv2(out) + shortcut


class WideResNet(nn.Module):
    """Stem + four stages of ``BasicBlockV2``; widths (64, 128, 256, 512) × ``width``.

    ``forward(x [B, C, H, W]) -> [B, n_features, h, w]`` (no pooling); ``n_features = int(512·width)``.
    """

    def __init__(
        self,
        layers: Sequence[int],
        width: float = 1.0,
        n_inputs: int = 3,
        maxpool: bool = True,
    ) -> None:
        super().__init__()
        assert len(layers) == 4, f"expected 4 stage depths, got {layers}"
        widths = [int(v * width) for v in (64, 128, 256, 512)]
        self.inplanes = widths[0]
        self.conv1 = nn.Conv2d(n_inputs, widths[0], kernel_size=5, stride=2, padding=2, bias=False)
        self.bn1 = nn.BatchNorm2d(widths[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1) if maxpool else nn.Identity()
        self.layer1 = self._make_layer(widths[0], layers[0], stride=1)
        self.layer2 = self._make_layer(widths[1], layers[1], stride=2)
        self.layer3 = self._make_layer(widths[2], layers[2], stride=2)
        self.layer4 = self._make_layer(widths[3], layers[3], stride=2)
        self.n_input_channels = n_inputs
        self.n_features = int(512 * width)
        init_weights(self)

    def _make_layer(self, planes: int, n_blocks: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes:
            downsample = nn.Conv2d(self.inplanes, planes, kernel_size=1, stride=stride, bias=False)
        blocks = [BasicBlockV2(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes
        blocks += [BasicBlockV2(planes, planes) for _ in range(1, n_blocks)]
        return nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class WideResNet18(WideResNet):
    """Official ``backbone_str="resnet18"``: stages (2, 2, 2, 2)."""

    def __init__(self, n_inputs: int = 3, width: float = 1.0) -> None:
        super().__init__(STAGE_DEPTHS[18], width=width, n_inputs=n_inputs)


class WideResNet34(WideResNet):
    """Official ``backbone_str="resnet34"`` (width 1) and ``"resnet34_width=W"``: stages (3, 4, 6, 3)."""

    def __init__(self, n_inputs: int = 3, width: float = 1.0) -> None:
        super().__init__(STAGE_DEPTHS[34], width=width, n_inputs=n_inputs)
