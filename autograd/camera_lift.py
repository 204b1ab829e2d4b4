"""Camera lift with top-K depth (image features -> camera voxels), LiDAR-to-image depth maps, and the
sensor-misalignment tool.

Geometry conventions (pixel grid, image / BEV augmentation) are in ``unilion.autograd.camera_geometry``;
the exact arithmetic every backend follows is in ``unilion.kernels.camera_lift.reference``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from unilion.autograd import camera_geometry as geometry
from unilion.autograd import checks
from unilion.autograd.camera_geometry import MISALIGNMENT_LEVELS, perturb_extrinsics
from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.autograd.voxelize import check_grid
from unilion.kernels import current_backend, kernel, kernel_inputs
from unilion.kernels.camera_lift.reference import LiftGrid

__all__ = ["MISALIGNMENT_LEVELS", "camera_lift", "perturb_extrinsics", "project_points_to_cameras"]

_OP = "camera_lift"


class CameraLiftFn(torch.autograd.Function):
    """Inputs checked, in the compute dtype (float32 / float64): depth_probs [B, N, D, H, W], features
    [B, N, C, H, W]; params float64 [B*N, 18]. Returns (voxel features [M, C], coords int32 [M, 4])."""

    @staticmethod
    def forward(ctx, depth_probs: torch.Tensor, features: torch.Tensor, params: torch.Tensor, grid: LiftGrid,
                backend: str):
        batch, cams, channels, height, width = features.shape
        depth_probs, features = kernel_inputs(backend, depth_probs, features)
        probs = depth_probs.contiguous()
        rows = features.permute(0, 1, 3, 4, 2).reshape(batch * cams * height * width, channels)
        rows = rows.contiguous()
        for_backward = any(ctx.needs_input_grad[:2])  # False: no autograd graph (plain inputs), nothing to keep
        coords, out, inverse, bins, weights = kernel(_OP, "lift_forward", backend)(probs, rows, params, grid,
                                                                                   for_backward)
        ctx.grid, ctx.backend, ctx.probs_shape = grid, backend, tuple(probs.shape)
        ctx.features_shape = tuple(features.shape)
        if for_backward:
            ctx.save_for_backward(rows, inverse, bins, weights)
        ctx.mark_non_differentiable(coords)
        ctx.set_materialize_grads(False)  # no zero-filled [M, 4] gradient for the coords (a launch on CUDA)
        return out, coords

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor | None, _grad_coords: torch.Tensor | None):
        if grad_out is None:
            return None, None, None, None, None
        rows, inverse, bins, weights = ctx.saved_tensors
        need_probs, need_features = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        (grad_out,) = kernel_inputs(ctx.backend, grad_out)
        grad_rows, grad_probs = kernel(_OP, "lift_backward", ctx.backend)(
            grad_out.contiguous(), rows, inverse, bins, weights, ctx.probs_shape, ctx.grid, need_features, need_probs)
        grad_features = None
        if grad_rows is not None:
            batch, cams, channels, height, width = ctx.features_shape
            grad_features = grad_rows.view(batch, cams, height, width, channels).permute(0, 1, 4, 2, 3)
        return grad_probs, grad_features, None, None, None


def camera_lift(depth_probs: torch.Tensor, features: torch.Tensor, cam2ego: torch.Tensor,
                intrinsics: torch.Tensor, img_aug_rot: torch.Tensor | None, img_aug_trans: torch.Tensor | None,
                bev_aug: torch.Tensor | None, depth_bins: Sequence[float] = (1.0, 60.0, 0.5),
                feature_stride: int = 8, point_range: Sequence[float] = (-54.0, -54.0, -3.0, 54.0, 54.0, 5.0),
                voxel_size: Sequence[float] = (0.3, 0.3, 0.25), k: int = 4, weight_by_prob: bool = True, *,
                backend: str | None = None) -> SparseVoxels:
    """Lift multi-view image features to camera voxels through each pixel's K most probable depths.

    depth_probs float (B, N, D, H, W) (a softmax over D = len(arange(*depth_bins)) bins at depths
    start + bin * step); features float (B, N, C, H, W) at 1/feature_stride of the image; cam2ego (B, N, 4, 4);
    intrinsics (B, N, 3, 3); img_aug_rot (B, N, 3, 3) and img_aug_trans (B, N, 3) (None: no image
    augmentation); bev_aug (B, 4, 4) (None: identity). Each pixel keeps its k most probable bins (ties: the
    lower bin), unprojects them (see ``camera_geometry`` for the conventions), voxelizes the ego points
    (half-open point_range, voxel_size) and sums the candidates that share a voxel: feature * probability, or
    the feature alone when ``weight_by_prob`` is False. Candidates outside the range are dropped.

    Returns SparseVoxels: coords sorted by key, C channels in the dtype of features * depth_probs,
    spatial_shape from the range, batch_size B. Differentiable in features and depth_probs (through the kept
    candidates; the selection itself is piecewise constant). Probabilities must be finite.
    """
    checks.tensor("depth_probs", depth_probs, ndim=5, dtypes=checks.FLOAT_DTYPES)
    checks.tensor("features", features, ndim=5, dtypes=checks.FLOAT_DTYPES)
    batch, cams, num_bins, height, width = depth_probs.shape
    if features.shape[:2] != depth_probs.shape[:2] or features.shape[3:] != depth_probs.shape[3:]:
        raise ValueError(f"features: expected shape ({batch}, {cams}, C, {height}, {width}) to match depth_probs, "
                         f"got {tuple(features.shape)}")
    checks.same_device([("depth_probs", depth_probs), ("features", features)])
    if batch < 1 or cams < 1:
        raise ValueError(f"depth_probs: expected at least one sample and one camera, got {tuple(depth_probs.shape)}")
    depth_bins = geometry.check_depth_bins(depth_bins)
    expected_bins = geometry.num_depth_bins(depth_bins)
    if num_bins != expected_bins:
        raise ValueError(f"depth_probs: expected {expected_bins} depth bins for depth_bins {depth_bins}, "
                         f"got {num_bins}")
    checks.positive_int("feature_stride", feature_stride)
    point_range, voxel_size, shape = check_grid(point_range, voxel_size)
    checks.positive_int("k", k)
    if k > num_bins:
        raise ValueError(f"k: expected at most the {num_bins} depth bins, got {k}")
    if not isinstance(weight_by_prob, bool):
        raise TypeError(f"weight_by_prob: expected a bool, got {type(weight_by_prob).__name__}")
    device = depth_probs.device
    bev_aug = geometry.check_bev_aug(bev_aug, batch, device)
    cameras = geometry.check_cameras(cam2ego, intrinsics, img_aug_rot, img_aug_trans, device, batch, cams,
                                     bev_aug=bev_aug)
    name = current_backend(backend)

    params = geometry.lift_params(cameras, device)
    grid = LiftGrid(geometry.pixel_steps(height, width, feature_stride), depth_bins[0], depth_bins[2], k,
                    point_range[:3], voxel_size, shape, weight_by_prob)
    compute = torch.float64 if torch.float64 in (depth_probs.dtype, features.dtype) else torch.float32
    out, coords = CameraLiftFn.apply(depth_probs.to(compute), features.to(compute), params, grid, name)
    out = out.to(torch.promote_types(depth_probs.dtype, features.dtype))
    return SparseVoxels(out, coords, shape, batch, validate=False)


def project_points_to_cameras(points: torch.Tensor, batch_idx: torch.Tensor, cam2ego: torch.Tensor,
                              intrinsics: torch.Tensor, img_aug_rot: torch.Tensor | None,
                              img_aug_trans: torch.Tensor | None, image_size: Sequence[int], *,
                              backend: str | None = None) -> torch.Tensor:
    """Sparse LiDAR depth maps: depth float32 (B, N, H, W), the nearest return per pixel, 0 where none.

    points float (P, >=3) in the ego frame; batch_idx int (P,) in [0, B); cameras as ``camera_lift`` (B, N
    from cam2ego); image_size (H, W) of the (augmented) image. Points at depth <= 1 mm (behind the camera)
    or not finite are dropped; pixel = floor of the augmented pixel coordinates. Not differentiable.
    """
    checks.tensor("points", points, ndim=2, dtypes=(torch.float32, torch.float64))
    if points.shape[1] < 3:
        raise ValueError(f"points: expected at least 3 columns (x, y, z), got shape {tuple(points.shape)}")
    checks.tensor("batch_idx", batch_idx, ndim=1, dtypes=checks.INDEX_DTYPES, shape=(points.shape[0],))
    checks.same_device([("points", points), ("batch_idx", batch_idx)])
    image_size = checks.int_tuple("image_size", image_size, 2)
    cameras = geometry.check_cameras(cam2ego, intrinsics, img_aug_rot, img_aug_trans, points.device,
                                     need_cam2ego_inverse=True)
    batch, cams = cameras.cam2ego.shape[:2]
    if points.shape[0]:
        low, high = torch.stack(torch.aminmax(batch_idx)).tolist()
        if low < 0 or high >= batch:
            raise ValueError(f"batch_idx: entries must lie in [0, {batch}) (the batch size of cam2ego)")
    params = geometry.projection_params(cameras, points.device)
    return kernel(_OP, "project_depth", current_backend(backend))(
        points.detach().contiguous(), batch_idx.long().contiguous(), params, batch, cams, image_size)
