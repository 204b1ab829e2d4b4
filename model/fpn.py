"""Camera FPN neck to stride 8: BEVFusion's GeneralizedLSSFPN (top-down, concatenating the upsampled coarser
level with each lateral input before the 1x1 lateral conv)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(in_channels: int, out_channels: int, kernel_size: int) -> nn.Sequential:
    """mmcv ConvModule with BN2d + ReLU (conv without bias)."""
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU())


class GeneralizedLSSFPN(nn.Module):
    """Inputs [C_0 (finest), ..., C_L (coarsest)] -> the finest level's map with ``out_channels``.

    Top-down for i = L-1 .. 0: x_i = fpn_conv_i(lateral_conv_i(cat(C_i, up(x_{i+1})))), with x_L = C_L and ``up``
    bilinear (align_corners False) to C_i's size; lateral 1x1, fpn 3x3, each conv -> BN -> ReLU. With ResNet-50's
    (512, 1024, 2048) at strides 8/16/32 this is BEVFusion's camera neck; it returns the stride-8 output.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int = 256) -> None:
        super().__init__()
        if len(in_channels) < 2:
            raise ValueError(f"in_channels: expected at least two levels, got {list(in_channels)}")
        levels = len(in_channels) - 1
        self.lateral_convs = nn.ModuleList(
            conv_bn_relu(in_channels[i] + (in_channels[i + 1] if i == levels - 1 else out_channels), out_channels, 1)
            for i in range(levels))
        self.fpn_convs = nn.ModuleList(conv_bn_relu(out_channels, out_channels, 3) for _ in range(levels))
        self.in_channels, self.out_channels = tuple(in_channels), out_channels

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        if len(features) != len(self.in_channels):
            raise ValueError(f"features: expected {len(self.in_channels)} levels, got {len(features)}")
        x = features[-1]
        for i in range(len(self.lateral_convs) - 1, -1, -1):
            up = F.interpolate(x, size=features[i].shape[-2:], mode="bilinear", align_corners=False)
            x = self.fpn_convs[i](self.lateral_convs[i](torch.cat([features[i], up], dim=1)))
        return x
