"""Reference camera lift with top-K depth and LiDAR-to-image depth projection, in plain PyTorch.

The per-camera geometry comes precomputed, float64, one row of ``PARAMS`` numbers per (batch, camera):

- lift rows: M (3x3 row-major) = bev_rot @ cam_rot @ inv(K); o (3) = bev_rot @ cam_t + bev_t; the inverse
  image-augmentation affine A (2x3 row-major).
- projection rows: P (3x4 row-major) = K @ ego2cam[:3]; the image-augmentation affine F (2x3 row-major).

Lift of candidate (b, n, row i, column j, kept bin): image pixel u = j * step_u, v = i * step_v;
u' = A0 . (u, v, 1), v' = A1 . (u, v, 1); ray r = M @ (u', v', 1); depth d = start + bin * step;
p = o + d * r; voxel = floor((p - range_min) / voxel_size), kept when inside [0, grid) on every axis.
Every backend evaluates exactly these float64 operations in this order (left to right sums, no fused
multiply-adds), which is what keeps the voxel coords bit-identical across backends.

The K kept bins of a pixel are its most probable ones in the order (probability descending, bin
ascending): ties go to the lower bin. Candidate q = pixel * K + rank, pixel = (b * N + n) * H * W + i * W + j.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from unilion.kernels.hash_unique.reference import unique_keys
from unilion.kernels.keys import decode_keys
from unilion.kernels.scatter_reduce.reference import gather_rows

PARAMS = 18  # float64 numbers per camera row, lift and projection alike
MIN_DEPTH = 1e-3  # metres: projected points at or below this depth (behind the camera) are dropped


class LiftGrid(NamedTuple):
    """Static settings of one lift."""

    pixel_step: tuple[float, float]  # (step_v, step_u): image pixel of feature row i / column j
    depth_start: float
    depth_step: float
    k: int
    range_min: tuple[float, float, float]  # (x, y, z)
    voxel_size: tuple[float, float, float]  # (x, y, z)
    spatial_shape: tuple[int, int, int]  # (Z, Y, X)
    weight_by_prob: bool

    def candidate_buffers(self, pixels: int, dtype: torch.dtype, device: torch.device
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Uninitialised (keys int64, bins int32, weights ``dtype``) [pixels * k] that a kernel backend fills."""
        q = pixels * self.k
        return (torch.empty(q, dtype=torch.int64, device=device), torch.empty(q, dtype=torch.int32, device=device),
                torch.empty(q, dtype=dtype, device=device))


def top_k_bins(depth_probs: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """depth_probs [B, N, D, H, W] (finite) -> (bins int64 [Q], probabilities [Q]) of the kept candidates."""
    probs = depth_probs.movedim(2, -1).reshape(-1, depth_probs.shape[2])  # [P, D]
    kth = torch.topk(probs, k, dim=1).values[:, -1:]
    above = probs > kth
    tied = probs == kth
    # torch.topk's choice among equal values is unspecified: keep every bin above the k-th largest value,
    # then the lowest tied bins up to k
    keep = above | (tied & (tied.cumsum(1) <= k - above.sum(1, keepdim=True)))
    bins = keep.nonzero()[:, 1].view(-1, k)  # ascending per pixel, so the stable sort puts ties lower-bin first
    kept, order = torch.sort(probs.gather(1, bins), dim=1, descending=True, stable=True)
    return bins.gather(1, order).reshape(-1), kept.reshape(-1)


def candidate_keys(bins: torch.Tensor, params: torch.Tensor, shape: tuple[int, ...], grid: LiftGrid
                   ) -> torch.Tensor:
    """Voxel key of every candidate, int64 [Q] (-1 outside the range). shape: (B, N, D, H, W) of the probs."""
    batch, cams, _, height, width = shape
    k = grid.k
    step_v, step_u = grid.pixel_step
    dev = params.device
    prm = params.view(batch * cams, 1, 1, 1, PARAMS).unbind(-1)  # each [B*N, 1, 1, 1]
    u = (torch.arange(width, dtype=torch.float64, device=dev) * step_u).view(1, 1, width, 1)
    v = (torch.arange(height, dtype=torch.float64, device=dev) * step_v).view(1, height, 1, 1)
    u2 = prm[12] * u + prm[13] * v + prm[14]
    v2 = prm[15] * u + prm[16] * v + prm[17]
    depth = grid.depth_start + bins.view(batch * cams, height, width, k).double() * grid.depth_step
    valid = torch.ones(depth.shape, dtype=torch.bool, device=dev)
    cells = []
    for axis, size in enumerate((grid.spatial_shape[2], grid.spatial_shape[1], grid.spatial_shape[0])):
        ray = prm[3 * axis] * u2 + prm[3 * axis + 1] * v2 + prm[3 * axis + 2]
        point = prm[9 + axis] + depth * ray
        cell = torch.floor((point - grid.range_min[axis]) / grid.voxel_size[axis])
        valid &= (cell >= 0) & (cell < size)  # False for NaN / Inf too
        cells.append(torch.where(valid, cell, torch.zeros_like(cell)).long())
    z_size, y_size, x_size = grid.spatial_shape
    b = (torch.arange(batch * cams, device=dev) // cams).view(-1, 1, 1, 1)
    keys = ((b * z_size + cells[2]) * y_size + cells[1]) * x_size + cells[0]
    return torch.where(valid, keys, torch.full_like(keys, -1)).reshape(-1)


def lift_forward(depth_probs: torch.Tensor, rows: torch.Tensor, params: torch.Tensor, grid: LiftGrid,
                 for_backward: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Lift and merge.

    depth_probs float [B, N, D, H, W]; rows [B*N*H*W, C] the features pixel-major, same dtype; params float64
    [B*N, PARAMS] lift rows. -> (coords int32 [M, 4] sorted by key, features [M, C], inverse int64 [Q]
    (voxel of each candidate, -1 outside), bins int32 [Q], weights [Q] (kept probability, or 1)). With
    ``for_backward`` False a backend may return None for the last three (what only the backward reads).
    """
    bins, probs = top_k_bins(depth_probs, grid.k)
    keys = candidate_keys(bins, params, tuple(depth_probs.shape), grid)
    unique, inverse, _ = unique_keys(keys)
    weights = probs if grid.weight_by_prob else torch.ones_like(probs)
    out = rows.new_zeros((unique.shape[0], rows.shape[1]))
    for rank in range(grid.k):  # one rank at a time keeps the [P, C] temporaries, not [Q, C]
        index = inverse[rank::grid.k]
        valid = index >= 0
        out.index_add_(0, index[valid], rows[valid] * weights[rank::grid.k][valid, None])
    return decode_keys(unique, grid.spatial_shape), out, inverse, bins.to(torch.int32), weights


def lift_backward(grad_out: torch.Tensor, rows: torch.Tensor, inverse: torch.Tensor, bins: torch.Tensor,
                  weights: torch.Tensor, probs_shape: tuple[int, ...], grid: LiftGrid, need_rows: bool,
                  need_probs: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients (grad_rows [P, C] or None, grad_probs [B, N, D, H, W] or None) from grad_out [M, C].

    grad_rows[p] = sum over p's kept candidates of weight * grad_out[voxel];
    grad_probs[b, n, bin, pixel] = rows[p] . grad_out[voxel] for kept bins (weight_by_prob only), else 0.
    """
    need_probs = need_probs and grid.weight_by_prob
    pixels = rows.shape[0]
    depth_bins, hw = probs_shape[2], probs_shape[3] * probs_shape[4]
    grad_rows = torch.zeros_like(rows) if need_rows else None
    grad_probs = rows.new_zeros(probs_shape) if need_probs else None
    pixel = torch.arange(pixels, device=rows.device)
    for rank in range(grid.k):
        g = gather_rows(grad_out, inverse[rank::grid.k])  # zero rows for candidates outside the range
        if grad_rows is not None:
            grad_rows += g * weights[rank::grid.k, None]
        if grad_probs is not None:
            flat = ((pixel // hw) * depth_bins + bins[rank::grid.k].long()) * hw + pixel % hw
            grad_probs.view(-1).index_add_(0, flat, (rows * g).sum(dim=1))
    return grad_rows, grad_probs


def project_depth(points: torch.Tensor, batch_idx: torch.Tensor, params: torch.Tensor, batch: int, cams: int,
                  image_size: tuple[int, int]) -> torch.Tensor:
    """Nearest LiDAR return per pixel: depth float32 [B, N, H, W], 0 where none.

    points float [P, >=3] (ego x, y, z); batch_idx int64 [P] in [0, B); params float64 [B*N, PARAMS]
    projection rows. Camera point (x', y', d) = P @ (x, y, z, 1), kept when d > MIN_DEPTH; pixel
    (u0, v0) = (x' / d, y' / d), augmented (u, v) = F @ (u0, v0, 1), column floor(u), row floor(v).
    """
    height, width = image_size
    depth = torch.full((batch * cams * height * width,), torch.inf, dtype=torch.float32, device=points.device)
    if points.shape[0] and cams:
        xyz = points[:, :3].double()
        row = batch_idx[:, None] * cams + torch.arange(cams, device=points.device)  # [P, N] camera row
        prm = params[row].unbind(-1)  # each [P, N]
        x, y, z = (xyz[:, axis, None] for axis in range(3))
        image = [prm[4 * r] * x + prm[4 * r + 1] * y + prm[4 * r + 2] * z + prm[4 * r + 3] for r in range(3)]
        d = image[2]
        valid = d > MIN_DEPTH
        u0, v0 = image[0] / d, image[1] / d
        col = torch.floor(prm[12] * u0 + prm[13] * v0 + prm[14])
        line = torch.floor(prm[15] * u0 + prm[16] * v0 + prm[17])
        valid &= (col >= 0) & (col < width) & (line >= 0) & (line < height)  # False for NaN / Inf
        flat = (row * height + torch.where(valid, line, 0).long()) * width + torch.where(valid, col, 0).long()
        depth.scatter_reduce_(0, flat[valid], d[valid].float(), reduce="amin")
    return depth.masked_fill_(depth == torch.inf, 0.0).view(batch, cams, height, width)
