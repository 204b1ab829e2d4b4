"""Warp backend of the fan ray cast: one thread per ray walks its direction's pairs (``raycast.FanPairs``) in
order and keeps the nearest hit. Compiled without floating-point contraction (``fuse_fp`` off) and fed the
same float64 inputs, it rounds as ``raycast.resolve_fans_numpy`` does: results are bit-identical.

Warp runs a CPU launch on one thread; the kernels are imported (and Warp initialised) on first use only.
"""

# No ``from __future__ import annotations``: Warp evaluates kernel annotations.
from typing import Any

import numpy as np

from unilion.kernels import warp_runtime

from .prisms import Prisms
from .raycast import FACE_TOP, FanPairs, Hits

wp = warp_runtime.warp()
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

INF = wp.constant(wp.float64(np.inf))
TOP = wp.constant(FACE_TOP)


@wp.func
def pair_hit(oz: wp.float64, k: wp.float64, s_in: wp.float64, s_out: wp.float64, z0: wp.float64,
             z1: wp.float64) -> wp.vec2d:
    """(s of the hit or inf, 1 if it is on the entry wall else 0) of a ray of slope ``k`` through one pair."""
    z_in = oz + k * s_in
    if z_in >= z0 and z_in <= z1:
        return wp.vec2d(s_in, wp.float64(1.0))
    if z_in > z1 and k < wp.float64(0.0):
        s_top = (z1 - oz) / k
        if s_top <= s_out:
            return wp.vec2d(s_top, wp.float64(0.0))
    return wp.vec2d(INF, wp.float64(0.0))


@wp.func
def ground_distance(oz: wp.float64, k: wp.float64, max_s: wp.float64) -> wp.float64:
    """As ``raycast.ground_distance`` for one ray."""
    s = INF
    if k < wp.float64(0.0):
        s = oz / -k
    if not (s <= max_s):
        s = INF
    return s


@wp.func
def resolve_fan(a: int, oz: wp.float64, max_s: wp.float64, slope: wp.array2d(dtype=wp.float64),
                offsets: wp.array(dtype=wp.int64), s_in: wp.array(dtype=wp.float64),
                s_out: wp.array(dtype=wp.float64), face: wp.array(dtype=wp.int8), z0: wp.array(dtype=wp.float64),
                z1: wp.array(dtype=wp.float64), prism: wp.array(dtype=wp.int64), out_s: wp.array2d(dtype=wp.float64),
                out_prism: wp.array2d(dtype=wp.int64), out_face: wp.array2d(dtype=wp.int8)):
    """First hits of fan ``a`` (row a of ``slope`` and of the outputs): the ground, then its pairs in order,
    a hit replacing the current one when nearer or as near (a later pair beats an earlier one and the ground)."""
    n_k = slope.shape[1]
    kk = int(0)
    while kk < n_k:
        out_s[a, kk] = ground_distance(oz, slope[a, kk], max_s)
        out_prism[a, kk] = wp.int64(-1)
        out_face[a, kk] = wp.int8(-1)
        kk += 1
    j = int(offsets[a])
    end = int(offsets[a + 1])
    while j < end:
        si = s_in[j]
        so = s_out[j]
        lo = z0[j]
        hi = z1[j]
        kk = int(0)
        while kk < n_k:
            h = pair_hit(oz, slope[a, kk], si, so, lo, hi)
            if h[0] < INF and h[0] <= out_s[a, kk]:
                out_s[a, kk] = h[0]
                out_prism[a, kk] = prism[j]
                if h[1] > wp.float64(0.0):
                    out_face[a, kk] = face[j]
                else:
                    out_face[a, kk] = wp.int8(TOP)
            kk += 1
        j += 1


@wp.kernel
def resolve_kernel(oz: wp.float64, max_s: wp.float64, slope: wp.array2d(dtype=wp.float64),
                   offsets: wp.array(dtype=wp.int64), s_in: wp.array(dtype=wp.float64),
                   s_out: wp.array(dtype=wp.float64), face: wp.array(dtype=wp.int8), z0: wp.array(dtype=wp.float64),
                   z1: wp.array(dtype=wp.float64), prism: wp.array(dtype=wp.int64),
                   out_s: wp.array2d(dtype=wp.float64), out_prism: wp.array2d(dtype=wp.int64),
                   out_face: wp.array2d(dtype=wp.int8)):
    # one thread per fan (direction)
    resolve_fan(wp.tid(), oz, max_s, slope, offsets, s_in, s_out, face, z0, z1, prism, out_s, out_prism, out_face)


def warp_array(a: np.ndarray, dtype: Any) -> Any:
    """A zero-copy CPU Warp view of ``a`` (made contiguous first if needed)."""
    return wp.array(np.ascontiguousarray(a), dtype=dtype, device="cpu", copy=False)


def pair_arrays(pairs: FanPairs, prisms: Prisms) -> list[Any]:
    """Warp views of the pair table in kernel argument order (offsets, s_in, s_out, face, z0, z1, prism)."""
    return [warp_array(pairs.offsets, wp.int64), warp_array(pairs.s_in, wp.float64),
            warp_array(pairs.s_out, wp.float64), warp_array(pairs.face, wp.int8),
            warp_array(prisms.z0[pairs.prism], wp.float64), warp_array(prisms.z1[pairs.prism], wp.float64),
            warp_array(pairs.prism, wp.int64)]


def resolve_fans(oz: float, slope: np.ndarray, max_s: float, pairs: FanPairs, prisms: Prisms) -> Hits:
    """Warp twin of ``raycast.resolve_fans_numpy`` (the ground distances from ``max_s``; bit-identical)."""
    n_a, n_k = slope.shape
    s = np.empty((n_a, n_k), np.float64)
    prism_of = np.empty((n_a, n_k), np.int64)
    face_of = np.empty((n_a, n_k), np.int8)
    if n_a * n_k:
        wp.launch(resolve_kernel, dim=n_a, device="cpu",
                  inputs=[wp.float64(oz), wp.float64(max_s), warp_array(slope, wp.float64),
                          *pair_arrays(pairs, prisms), warp_array(s, wp.float64),
                          warp_array(prism_of, wp.int64), warp_array(face_of, wp.int8)])
    return Hits(s=s, prism=prism_of, face=face_of)
