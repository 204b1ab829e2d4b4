"""BEV backbone (SPEC 4.8): ResSECOND (residual SECOND, as LION / HEDNet's BaseBEVResBackbone) + SECONDFPN
(per-level up- or down-sampling to one stride, concatenated)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from unilion.model.config import ModelConfig

BN_EPS = 1e-3  # OpenPCDet / mmdet3d BEV norms: eps 1e-3, momentum 0.01
BN_MOMENTUM = 0.01


def _bn(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class BasicBlock(nn.Module):
    """Residual block: conv3x3(stride) -> BN -> ReLU -> conv3x3 -> BN, + identity (1x1 conv(stride) -> BN when
    ``downsample``), -> ReLU. (B, in, H, W) -> (B, out, H / stride, W / stride)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, downsample: bool = False) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _bn(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = _bn(out_channels)
        self.relu = nn.ReLU()
        if not downsample and (stride != 1 or in_channels != out_channels):
            raise ValueError("downsample: a block that changes the stride or the width needs the projection")
        self.downsample = (nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                                         _bn(out_channels)) if downsample else None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return self.relu(out + identity)


class ResSECOND(nn.Module):
    """Levels of residual blocks: level i = BasicBlock(stride ``layer_strides[i]``, with projection) followed by
    ``layer_nums[i]`` BasicBlocks at ``num_filters[i]`` channels. (B, in, H, W) -> list of (B, F_i, H / s_i, W / s_i)
    with s_i the product of the strides so far."""

    def __init__(self, in_channels: int, layer_nums: Sequence[int] = (1, 2, 2), layer_strides: Sequence[int] = (1, 2, 2),
                 num_filters: Sequence[int] = (128, 128, 256)) -> None:
        super().__init__()
        if not len(layer_nums) == len(layer_strides) == len(num_filters):
            raise ValueError("layer_nums, layer_strides, num_filters: expected one entry per level each")
        inputs = [in_channels, *num_filters[:-1]]
        self.blocks = nn.ModuleList(
            nn.Sequential(BasicBlock(inputs[i], num_filters[i], layer_strides[i], downsample=True),
                          *(BasicBlock(num_filters[i], num_filters[i]) for _ in range(layer_nums[i])))
            for i in range(len(layer_nums)))
        self.out_channels = tuple(int(f) for f in num_filters)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return outs


class SECONDFPN(nn.Module):
    """Brings each level to one stride and concatenates: ``upsample_strides[i]`` >= 1 -> ConvTranspose2d (kernel =
    stride = s), < 1 -> Conv2d (kernel = stride = 1 / s); each -> BN -> ReLU at ``out_channels[i]``.
    list of (B, C_i, H_i, W_i) -> (B, sum(out_channels), H, W)."""

    def __init__(self, in_channels: Sequence[int], out_channels: Sequence[int] = (128, 128, 128),
                 upsample_strides: Sequence[float] = (0.5, 1, 2)) -> None:
        super().__init__()
        if not len(in_channels) == len(out_channels) == len(upsample_strides):
            raise ValueError("in_channels, out_channels, upsample_strides: expected one entry per level each")
        deblocks = []
        for c_in, c_out, stride in zip(in_channels, out_channels, upsample_strides):
            if stride >= 1:
                conv: nn.Module = nn.ConvTranspose2d(c_in, c_out, int(stride), stride=int(stride), bias=False)
            else:
                k = round(1 / stride)
                conv = nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
            deblocks.append(nn.Sequential(conv, _bn(c_out), nn.ReLU()))
        self.deblocks = nn.ModuleList(deblocks)
        self.out_channels = int(sum(out_channels))

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        if len(features) != len(self.deblocks):
            raise ValueError(f"features: expected {len(self.deblocks)} levels, got {len(features)}")
        return torch.cat([deblock(x) for deblock, x in zip(self.deblocks, features)], dim=1)


class BEVBackbone(nn.Module):
    """ResSECOND + SECONDFPN: (B, in_channels, Y, X) -> (B, sum(num_upsample_filters), Y / 2, X / 2) at the paper
    config ((B, 256, 360, 360) -> (B, 384, 180, 180))."""

    def __init__(self, in_channels: int, layer_nums: Sequence[int] = (1, 2, 2), layer_strides: Sequence[int] = (1, 2, 2),
                 num_filters: Sequence[int] = (128, 128, 256), upsample_strides: Sequence[float] = (0.5, 1, 2),
                 num_upsample_filters: Sequence[int] = (128, 128, 128)) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.backbone = ResSECOND(in_channels, layer_nums, layer_strides, num_filters)
        self.neck = SECONDFPN(num_filters, num_upsample_filters, upsample_strides)
        self.out_channels = self.neck.out_channels

    @classmethod
    def from_config(cls, config: ModelConfig) -> BEVBackbone:
        """From a ``ModelConfig`` (``bev``; input channels = dim * output Z)."""
        bev = config.bev
        return cls(config.bev_in_channels, bev.layer_nums, bev.layer_strides, bev.num_filters,
                   bev.upsample_strides, bev.num_upsample_filters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"x: expected (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        return self.neck(self.backbone(x))
