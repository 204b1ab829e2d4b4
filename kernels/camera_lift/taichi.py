"""Taichi camera lift and depth projection.

The same plan as the Warp backend: one kernel per (batch, camera, pixel) for top-K selection (an unrolled
insertion list), unprojection and the voxel key; the sort-based Taichi unique; a row scatter (atomic on
CUDA, voxel-range owned shards with plain adds on the CPU); a per-pixel backward. Geometry is float64 in the
reference's operation order (Taichi runs with fast_math off, so nothing is contracted into fused
multiply-adds). Probabilities are compared in float64 (exact for float32 inputs, so the order is the same).
"""

# No ``from __future__ import annotations``: Taichi reads the kernels' annotations as objects.
from typing import Any

import taichi as ti
import torch

from unilion.kernels import taichi_runtime
from unilion.kernels.camera_lift.reference import MIN_DEPTH, LiftGrid
from unilion.kernels.hash_unique.taichi import decode_keys, unique_keys


@ti.func
def _voxel_key(p, geometry: ti.template(), b: ti.i64, z_size: ti.i64, y_size: ti.i64, x_size: ti.i64) -> ti.i64:
    # geometry [3, 3] float64: rows range_min, voxel_size, grid size (x, y, z); as voxelize's taichi kernel
    valid = True
    cell = ti.Vector([0, 0, 0], dt=ti.i64)
    for a in ti.static(range(3)):
        c = ti.floor((p[a] - geometry[0, a]) / geometry[1, a])
        inside = c >= 0 and c < geometry[2, a]  # False for NaN / Inf
        valid = valid and inside
        if inside:
            cell[a] = ti.cast(c, ti.i64)
    key = ti.cast(-1, ti.i64)
    if valid:
        key = ((b * z_size + cell[2]) * y_size + cell[1]) * x_size + cell[0]
    return key


@ti.kernel
def _lift_candidates(probs: ti.types.ndarray(ndim=3), params: ti.types.ndarray(dtype=ti.f64, ndim=2),
                     geometry: ti.types.ndarray(dtype=ti.f64, ndim=2), cams: ti.i32, width: ti.i32,
                     step_v: ti.f64, step_u: ti.f64, depth_start: ti.f64, depth_step: ti.f64,
                     z_size: ti.i64, y_size: ti.i64, x_size: ti.i64, weight_by_prob: ti.i32, k: ti.template(),
                     scalar: ti.template(),
                     keys: ti.types.ndarray(dtype=ti.i64, ndim=1), bins: ti.types.ndarray(dtype=ti.i32, ndim=1),
                     weights: ti.types.ndarray(ndim=1)):
    # probs [B*N, D, H*W]; one iteration per (b*N + n, pixel)
    hw = probs.shape[2]
    for t in range(probs.shape[0] * hw):
        bn = t // hw
        pix = t - bn * hw
        best = ti.Vector([-ti.math.inf] * k, dt=ti.f64)
        best_bin = ti.Vector([j for j in range(k)], dt=ti.i32)  # valid bins even if a slot stays unfilled
        for d in range(probs.shape[1]):
            p = ti.cast(probs[bn, d, pix], ti.f64)
            if p > best[k - 1]:  # strict: a later (higher) bin never displaces an equal one
                carry = p
                carry_bin = d
                moving = False
                for j in ti.static(range(k)):
                    if moving or carry > best[j]:
                        held = best[j]
                        held_bin = best_bin[j]
                        best[j] = carry
                        best_bin[j] = carry_bin
                        carry = held
                        carry_bin = held_bin
                        moving = True
        row = pix // width
        u = ti.cast(pix - row * width, ti.f64) * step_u
        v = ti.cast(row, ti.f64) * step_v
        u2 = params[bn, 12] * u + params[bn, 13] * v + params[bn, 14]
        v2 = params[bn, 15] * u + params[bn, 16] * v + params[bn, 17]
        ray = ti.Vector([params[bn, 0] * u2 + params[bn, 1] * v2 + params[bn, 2],
                         params[bn, 3] * u2 + params[bn, 4] * v2 + params[bn, 5],
                         params[bn, 6] * u2 + params[bn, 7] * v2 + params[bn, 8]], dt=ti.f64)
        b = ti.cast(bn // cams, ti.i64)
        for j in ti.static(range(k)):
            dist = depth_start + ti.cast(best_bin[j], ti.f64) * depth_step
            point = ti.Vector([params[bn, 9] + dist * ray[0], params[bn, 10] + dist * ray[1],
                               params[bn, 11] + dist * ray[2]], dt=ti.f64)
            q = t * k + j
            keys[q] = _voxel_key(point, geometry, b, z_size, y_size, x_size)
            bins[q] = best_bin[j]
            weights[q] = ti.cast(best[j], scalar) if weight_by_prob else ti.cast(1.0, scalar)


@ti.kernel
def _add_candidates(rows: ti.types.ndarray(ndim=2), inverse: ti.types.ndarray(dtype=ti.i64, ndim=1),
                    weights: ti.types.ndarray(ndim=1), k: ti.i32, out: ti.types.ndarray(ndim=2)):
    # CUDA: one thread per (candidate, channel), atomic adds
    for q, c in ti.ndrange(inverse.shape[0], rows.shape[1]):
        voxel = inverse[q]
        if 0 <= voxel < out.shape[0]:
            ti.atomic_add(out[voxel, c], rows[q // k, c] * weights[q])


@ti.kernel
def _add_candidates_owned(rows: ti.types.ndarray(ndim=2), inverse: ti.types.ndarray(dtype=ti.i64, ndim=1),
                          weights: ti.types.ndarray(ndim=1), k: ti.i32, shards: ti.i32,
                          out: ti.types.ndarray(ndim=2)):
    # CPU: float atomics are compare-and-swap loops there, so instead shard s owns the voxels
    # [M * s / shards, M * (s + 1) / shards) and adds their candidates with plain stores, in candidate order
    ti.loop_config(block_dim=1)
    for s in range(shards):
        first = ti.cast(out.shape[0], ti.i64) * s // shards
        end = ti.cast(out.shape[0], ti.i64) * (s + 1) // shards
        for q in range(inverse.shape[0]):
            voxel = inverse[q]
            if first <= voxel < end:
                w = weights[q]
                for c in range(rows.shape[1]):
                    out[voxel, c] = out[voxel, c] + rows[q // k, c] * w


@ti.kernel
def _lift_backward(grad_out: ti.types.ndarray(ndim=2), rows: ti.types.ndarray(ndim=2),
                   inverse: ti.types.ndarray(dtype=ti.i64, ndim=1), bins: ti.types.ndarray(dtype=ti.i32, ndim=1),
                   weights: ti.types.ndarray(ndim=1), depth_bins: ti.i32, hw: ti.i32, k: ti.template(),
                   need_rows: ti.template(), need_probs: ti.template(), scalar: ti.template(),
                   grad_rows: ti.types.ndarray(ndim=2), grad_probs: ti.types.ndarray(ndim=1)):
    # one iteration per pixel: its grad_rows row is its own (plain stores, written once); grad_probs takes an
    # atomic per kept bin, which only -inf / NaN probabilities could make collide
    for t in range(rows.shape[0]):
        dots = ti.Vector([0.0] * k, dt=ti.f64)
        for c in range(rows.shape[1]):
            acc = ti.cast(0.0, ti.f64)
            feature = rows[t, c]
            for j in ti.static(range(k)):
                voxel = inverse[t * k + j]
                if 0 <= voxel < grad_out.shape[0]:
                    g = grad_out[voxel, c]
                    acc += g * weights[t * k + j]
                    dots[j] += feature * g
            if ti.static(need_rows):
                grad_rows[t, c] = ti.cast(acc, scalar)
        if ti.static(need_probs):
            bn = t // hw
            pix = t - bn * hw
            for j in ti.static(range(k)):
                voxel = inverse[t * k + j]
                if 0 <= voxel < grad_out.shape[0]:
                    flat = (bn * depth_bins + bins[t * k + j]) * hw + pix
                    ti.atomic_add(grad_probs[flat], ti.cast(dots[j], scalar))


def _scalar(dtype: torch.dtype) -> Any:
    return ti.f64 if dtype == torch.float64 else ti.f32


def lift_forward(depth_probs: torch.Tensor, rows: torch.Tensor, params: torch.Tensor, grid: LiftGrid,
                 for_backward: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lift and merge; arguments and results as the reference's ``lift_forward`` (always all five)."""
    batch, cams, depth_bins, height, width = depth_probs.shape
    pixels, channels = rows.shape
    device = rows.device
    keys, bins, weights = grid.candidate_buffers(pixels, rows.dtype, device)
    z_size, y_size, x_size = grid.spatial_shape
    geometry = torch.tensor((grid.range_min, grid.voxel_size, (x_size, y_size, z_size)), dtype=torch.float64,
                            device=device)
    with taichi_runtime.on_device(rows):
        _lift_candidates(depth_probs.view(batch * cams, depth_bins, height * width), params, geometry, cams, width,
                         *grid.pixel_step, grid.depth_start, grid.depth_step, z_size, y_size, x_size,
                         int(grid.weight_by_prob), grid.k, _scalar(rows.dtype), keys, bins, weights)
    unique, inverse, _ = unique_keys(keys)
    out = torch.zeros((unique.shape[0], channels), dtype=rows.dtype, device=device)
    if channels and unique.shape[0]:
        with taichi_runtime.on_device(rows):
            if device.type == "cuda":
                _add_candidates(rows, inverse, weights, grid.k, out)
            else:
                shards = max(1, min(torch.get_num_threads(), unique.shape[0] // 1024))
                _add_candidates_owned(rows, inverse, weights, grid.k, shards, out)
    return decode_keys(unique, grid.spatial_shape), out, inverse, bins, weights


def lift_backward(grad_out: torch.Tensor, rows: torch.Tensor, inverse: torch.Tensor, bins: torch.Tensor,
                  weights: torch.Tensor, probs_shape: tuple[int, ...], grid: LiftGrid, need_rows: bool,
                  need_probs: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients (grad_rows [P, C] or None, grad_probs [B, N, D, H, W] or None); see the reference."""
    need_probs = need_probs and grid.weight_by_prob
    pixels, channels = rows.shape
    grad_rows = torch.empty_like(rows) if need_rows else None  # every row is written
    grad_probs = rows.new_zeros(probs_shape) if need_probs else None
    if pixels and channels and (need_rows or need_probs):
        with taichi_runtime.on_device(rows):
            _lift_backward(grad_out, rows, inverse, bins, weights, probs_shape[2], probs_shape[3] * probs_shape[4],
                           grid.k, need_rows, need_probs, _scalar(rows.dtype),
                           grad_rows if need_rows else rows.new_zeros((1, 1)),
                           grad_probs.view(-1) if need_probs else rows.new_zeros(1))
    return grad_rows, grad_probs


@ti.kernel
def _project(points: ti.types.ndarray(ndim=2), batch_idx: ti.types.ndarray(dtype=ti.i64, ndim=1),
             params: ti.types.ndarray(dtype=ti.f64, ndim=2), batch: ti.i32, cams: ti.i32, height: ti.i32,
             width: ti.i32, depth: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    # one iteration per (point, camera): atomic min of the depth into its pixel (min is order-free)
    for i, n in ti.ndrange(points.shape[0], cams):
        b = ti.cast(batch_idx[i], ti.i32)
        if 0 <= b < batch:
            r = b * cams + n
            x = ti.cast(points[i, 0], ti.f64)
            y = ti.cast(points[i, 1], ti.f64)
            z = ti.cast(points[i, 2], ti.f64)
            d = params[r, 8] * x + params[r, 9] * y + params[r, 10] * z + params[r, 11]
            if d > MIN_DEPTH:
                u0 = (params[r, 0] * x + params[r, 1] * y + params[r, 2] * z + params[r, 3]) / d
                v0 = (params[r, 4] * x + params[r, 5] * y + params[r, 6] * z + params[r, 7]) / d
                col = ti.floor(params[r, 12] * u0 + params[r, 13] * v0 + params[r, 14])
                line = ti.floor(params[r, 15] * u0 + params[r, 16] * v0 + params[r, 17])
                if 0 <= col < width and 0 <= line < height:  # False for NaN / Inf
                    flat = (r * height + ti.cast(line, ti.i32)) * width + ti.cast(col, ti.i32)
                    ti.atomic_min(depth[flat], ti.cast(d, ti.f32))


def project_depth(points: torch.Tensor, batch_idx: torch.Tensor, params: torch.Tensor, batch: int, cams: int,
                  image_size: tuple[int, int]) -> torch.Tensor:
    """Nearest LiDAR return per pixel: depth float32 [B, N, H, W], 0 where none; see the reference."""
    height, width = image_size
    depth = torch.full((batch * cams * height * width,), torch.inf, dtype=torch.float32, device=points.device)
    if points.shape[0] and cams:
        with taichi_runtime.on_device(points):
            _project(points, batch_idx, params, batch, cams, height, width, depth)
    return depth.masked_fill_(depth == torch.inf, 0.0).view(batch, cams, height, width)
