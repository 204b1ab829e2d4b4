"""Depth net with LiDAR-depth input (BEVFusion's DepthLSSTransform): a sparse LiDAR depth map through a small
strided conv branch, concatenated with the image features, then three 2-D convs -> depth logits + context
features. Also the depth supervision (BEVDepth-style one-hot bins, binary cross-entropy)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def _bn_relu(channels: int) -> list[nn.Module]:
    return [nn.BatchNorm2d(channels), nn.ReLU()]


class DepthNet(nn.Module):
    """(image features (B', C_in, h, w), LiDAR depth (B', 1, 8h, 8w) in metres, 0 = none)
    -> (depth logits (B', num_bins, h, w), features (B', out_channels, h, w)).

    Depth branch: conv1x1 (1 -> c/8) -> conv5x5 stride 4 (-> c/2) -> conv5x5 stride 2 (-> c = ``depth_channels``),
    each with BN + ReLU (stride 8 in all). Depth net: conv3x3 (C_in + c -> C_in) -> BN -> ReLU -> conv3x3 -> BN ->
    ReLU -> conv1x1 (-> num_bins + out_channels, with bias).
    """

    def __init__(self, in_channels: int, num_bins: int, out_channels: int, depth_channels: int = 64) -> None:
        super().__init__()
        c = depth_channels
        self.depth_branch = nn.Sequential(
            nn.Conv2d(1, max(1, c // 8), 1), *_bn_relu(max(1, c // 8)),
            nn.Conv2d(max(1, c // 8), max(1, c // 2), 5, stride=4, padding=2), *_bn_relu(max(1, c // 2)),
            nn.Conv2d(max(1, c // 2), c, 5, stride=2, padding=2), *_bn_relu(c))
        self.net = nn.Sequential(
            nn.Conv2d(in_channels + c, in_channels, 3, padding=1), *_bn_relu(in_channels),
            nn.Conv2d(in_channels, in_channels, 3, padding=1), *_bn_relu(in_channels),
            nn.Conv2d(in_channels, num_bins + out_channels, 1))
        self.num_bins, self.out_channels = num_bins, out_channels

    def forward(self, features: torch.Tensor, lidar_depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.depth_branch(lidar_depth)
        if d.shape[-2:] != features.shape[-2:]:
            raise ValueError(f"lidar_depth: expected 8x the feature size {tuple(features.shape[-2:])}, got "
                             f"{tuple(lidar_depth.shape[-2:])}")
        out = self.net(torch.cat([features, d], dim=1))
        return out[:, : self.num_bins], out[:, self.num_bins:]


def depth_targets(lidar_depth: torch.Tensor, stride: int, depth_bins: Sequence[float]) -> torch.Tensor:
    """Depth-bin labels at the feature resolution: int64 (..., H / stride, W / stride), -1 where none.

    lidar_depth float (..., H, W) in metres (0 = no return). Each stride x stride patch takes its nearest return
    d; label = floor((d - start) / step) (BEVDepth's one-hot binning), kept when in [0, D)."""
    start, stop, step = (float(v) for v in depth_bins)
    num_bins = len(torch.arange(start, stop, step, dtype=torch.float64))
    *lead, height, width = lidar_depth.shape
    if height % stride or width % stride:
        raise ValueError(f"lidar_depth: size {(height, width)} is not a multiple of stride {stride}")
    d = lidar_depth.reshape(-1, height // stride, stride, width // stride, stride)
    d = torch.where(d > 0, d, torch.full_like(d, torch.inf)).amin(dim=(2, 4))
    label = torch.floor((d - start) / step)
    valid = torch.isfinite(label) & (label >= 0) & (label < num_bins)
    label = torch.where(valid, label, torch.full_like(label, -1)).long()
    return label.reshape(*lead, height // stride, width // stride)


def depth_loss(depth_probs: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the depth softmax against one-hot labels, summed over bins and averaged over the
    labelled pixels (0 when none). depth_probs float (B, N, D, h, w); labels int64 (B, N, h, w), -1 = none."""
    num_bins = depth_probs.shape[2]
    probs = depth_probs.movedim(2, -1).reshape(-1, num_bins)
    labels = labels.reshape(-1)
    valid = labels >= 0
    target = F.one_hot(labels[valid], num_bins).to(probs.dtype)
    with torch.autocast(probs.device.type, enabled=False):  # BCE refuses to run under autocast
        total = F.binary_cross_entropy(probs[valid].float(), target.float(), reduction="sum")
    return total / valid.sum().clamp(min=1)
