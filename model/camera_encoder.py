"""Camera encoder (SPEC 4.2): multi-view images -> camera voxels.

image backbone (torchvision ResNet / Swin-T) -> GeneralizedLSSFPN (stride 8) -> depth net with the LiDAR sparse
depth map as an extra input -> softmax over D depth bins + context features -> top-K camera lift -> LayerNorm.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from unilion.autograd import checks
from unilion.autograd.camera_geometry import num_depth_bins
from unilion.autograd.camera_lift import camera_lift, project_points_to_cameras
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.voxelize import check_grid
from unilion.model.config import ModelConfig
from unilion.model.depth_net import DepthNet, depth_loss, depth_targets
from unilion.model.fpn import GeneralizedLSSFPN
from unilion.model.image_backbone import ImageBackbone

FEATURE_STRIDE = 8


class CameraEncoding(NamedTuple):
    """Output of ``CameraEncoder``."""

    voxels: SparseVoxels  # camera voxels: features [M, C] (LayerNorm'd), coords sorted by key
    depth_probs: torch.Tensor  # float (B, N, D, H / 8, W / 8), softmax over D
    lidar_depth: torch.Tensor  # float32 (B, N, H, W): nearest LiDAR return per pixel in metres, 0 where none


class CameraEncoder(nn.Module):
    """Multi-view images -> camera voxels on the LiDAR voxel grid.

    ``backbone`` / ``weights``: see ``ImageBackbone`` (a local file, or None for random init; no download).
    Output features: ``out_channels`` (the model dim). Geometry conventions: ``unilion.autograd.camera_geometry``.
    """

    def __init__(self, point_range: Sequence[float], voxel_size: Sequence[float], out_channels: int = 128,
                 backbone: str = "resnet50", weights: str | Path | None = None, fpn_channels: int = 256,
                 depth_channels: int = 64, depth_bins: Sequence[float] = (1.0, 60.0, 0.5), top_k: int = 4,
                 depth_loss_weight: float = 0.05) -> None:
        super().__init__()
        self.point_range, self.voxel_size, self.spatial_shape = check_grid(point_range, voxel_size)
        self.depth_bins = tuple(float(v) for v in depth_bins)
        self.num_bins = num_depth_bins(self.depth_bins)
        checks.positive_int("top_k", top_k)
        if top_k > self.num_bins:
            raise ValueError(f"top_k: expected at most the {self.num_bins} depth bins, got {top_k}")
        self.top_k, self.depth_loss_weight = top_k, float(depth_loss_weight)
        self.backbone = ImageBackbone(backbone, weights)
        self.neck = GeneralizedLSSFPN(self.backbone.out_channels, fpn_channels)
        self.depth_net = DepthNet(fpn_channels, self.num_bins, out_channels, depth_channels)
        self.norm = nn.LayerNorm(out_channels)
        self.out_channels = out_channels

    @classmethod
    def from_config(cls, config: ModelConfig) -> CameraEncoder:
        """From a ``ModelConfig`` (``grid``, ``dim``, ``camera``)."""
        grid, cam = config.grid, config.camera
        return cls(grid.point_range, grid.voxel_size, config.dim, cam.backbone, cam.weights,
                   cam.fpn_channels, cam.depth_channels, cam.depth_bins, cam.top_k, cam.depth_loss_weight)

    def lidar_depth(self, points: torch.Tensor | None, batch_idx: torch.Tensor | None, cam2ego: torch.Tensor,
                    intrinsics: torch.Tensor, img_aug_rot: torch.Tensor | None, img_aug_trans: torch.Tensor | None,
                    bev_aug: torch.Tensor | None, image_size: tuple[int, int]) -> torch.Tensor:
        """Sparse depth maps float32 (B, N, H, W) of the LiDAR points (0 everywhere when ``points`` is None).

        Points are in the augmented (BEV) frame; ``bev_aug`` is undone before projecting with cam2ego."""
        batch, cams = cam2ego.shape[:2]
        if points is None:
            return torch.zeros((batch, cams, *image_size), dtype=torch.float32, device=cam2ego.device)
        if batch_idx is None:
            raise ValueError("batch_idx: required with points")
        xyz = points[:, :3].detach()
        if bev_aug is not None and points.shape[0]:
            inverse = torch.linalg.inv(bev_aug.detach().double())[batch_idx.long()]  # (P, 4, 4)
            xyz = (inverse[:, :3, :3] @ xyz.double()[:, :, None]).squeeze(-1) + inverse[:, :3, 3]
        return project_points_to_cameras(xyz, batch_idx, cam2ego, intrinsics, img_aug_rot, img_aug_trans,
                                         image_size)

    def forward(self, images: torch.Tensor, cam2ego: torch.Tensor, intrinsics: torch.Tensor,
                img_aug_rot: torch.Tensor | None = None, img_aug_trans: torch.Tensor | None = None,
                bev_aug: torch.Tensor | None = None, points: torch.Tensor | None = None,
                batch_idx: torch.Tensor | None = None) -> CameraEncoding:
        """images float (B, N, 3, H, W), normalised, H and W multiples of 8; cam2ego (B, N, 4, 4); intrinsics
        (B, N, 3, 3); img_aug_rot (B, N, 3, 3) / img_aug_trans (B, N, 3) (None: none); bev_aug (B, 4, 4) (None:
        identity); points float (P, >= 3) in the augmented LiDAR frame with batch_idx (P,), for the depth input
        (None: no LiDAR depth). Returns the camera voxels, the depth softmax and the LiDAR depth maps."""
        checks.tensor("images", images, ndim=5, dtypes=checks.FLOAT_DTYPES)
        batch, cams, channels, height, width = images.shape
        if channels != 3 or height % FEATURE_STRIDE or width % FEATURE_STRIDE:
            raise ValueError(f"images: expected (B, N, 3, H, W) with H, W multiples of {FEATURE_STRIDE}, got "
                             f"{tuple(images.shape)}")
        lidar_depth = self.lidar_depth(points, batch_idx, cam2ego, intrinsics, img_aug_rot, img_aug_trans, bev_aug,
                                       (height, width))
        feats = self.neck(self.backbone(images.reshape(batch * cams, 3, height, width)))
        depth = lidar_depth.reshape(batch * cams, 1, height, width).to(feats.dtype)
        logits, context = self.depth_net(feats, depth)
        h, w = feats.shape[-2:]
        if (h * FEATURE_STRIDE, w * FEATURE_STRIDE) != (height, width):
            raise ValueError(f"images: the backbone gave a {h}x{w} map for {height}x{width} images (expected /8)")
        depth_probs = logits.softmax(dim=1).reshape(batch, cams, self.num_bins, h, w)
        context = context.reshape(batch, cams, self.out_channels, h, w)
        voxels = camera_lift(depth_probs, context, cam2ego, intrinsics, img_aug_rot, img_aug_trans, bev_aug,
                             self.depth_bins, FEATURE_STRIDE, self.point_range, self.voxel_size, self.top_k)
        voxels = voxels.replace(features=self.norm(voxels.features))
        return CameraEncoding(voxels, depth_probs, lidar_depth)

    def depth_loss(self, encoding: CameraEncoding) -> torch.Tensor:
        """``depth_loss_weight`` x BCE of the depth softmax against the LiDAR depth bins (a scalar; 0 when no
        pixel has a return in range)."""
        labels = depth_targets(encoding.lidar_depth, FEATURE_STRIDE, self.depth_bins)
        return self.depth_loss_weight * depth_loss(encoding.depth_probs, labels)
