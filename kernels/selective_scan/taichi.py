"""Taichi selective scan (Mamba S6): forward and chunked-recompute backward, CPU and CUDA.

Same algorithm and layout as ``warp.py`` (see there): one loop iteration runs one channel (b, d) through
the sequence with its N-state in registers; the forward saves the state every ``CHUNK`` steps, the backward
recomputes each chunk from its saved start into scratch rows and runs the reverse recurrence.

The parallel loop runs over channels. On the CPU the backward's scratch rows and its dB/dC partial sums
are per thread (``ti.global_thread_idx()``), so accumulating is plain adds; the partials are summed
afterwards. On CUDA the scratch rows are per channel and dB/dC accumulate with atomics.
"""

# No ``from __future__ import annotations``: Taichi reads kernel annotations as objects.

from collections.abc import Sequence
from typing import Any

import taichi as ti
import torch

from unilion.kernels import taichi_runtime

CHUNK = 64  # steps between saved states


@ti.func
def _exp_poly(x):
    # float32 exp without branches or libm calls: Cody-Waite reduction, degree-6 polynomial, 2^k via bits
    x = ti.min(ti.max(x, -87.0), 88.0)
    k = ti.floor(x * 1.44269504088896341 + 0.5)
    r = x - k * 0.693359375 + k * 2.12194440e-4
    p = 1.9875691500e-4
    p = p * r + 1.3981999507e-3
    p = p * r + 8.3334519073e-3
    p = p * r + 4.1665795894e-2
    p = p * r + 1.6666665459e-1
    p = p * r + 5.0000001201e-1
    p = p * r * r + r + 1.0
    return p * ti.bit_cast((ti.cast(k, ti.i32) + 127) << 23, ti.f32)


@ti.func
def _exp(x, dt: ti.template()):
    result = ti.cast(0, dt)
    if ti.static(dt == ti.f32):
        result = _exp_poly(x)
    else:
        result = ti.exp(x)
    return result


@ti.func
def _sigmoid(x, dt: ti.template()):
    return 1.0 / (1.0 + _exp(-x, dt))


@ti.func
def _softplus(x, dt: ti.template()):
    # torch's softplus (threshold 20) with an accurate log1p(e^x) = log(w) * e / (w - 1), w = 1 + e
    e = _exp(ti.min(x, 20.0), dt)
    w = 1.0 + e
    lp = e
    if w != 1.0:
        lp = ti.log(w) * e / (w - 1.0)
    if x > 20.0:
        lp = x
    return lp


@ti.func
def _delta(delta: ti.template(), i, bias, use_softplus, dt: ti.template()):
    x = delta[i] + bias
    if use_softplus != 0:
        x = _softplus(x, dt)
    return x


@ti.func
def _row(arr: ti.template(), i, n: ti.template()):
    return ti.Vector([arr[i, j] for j in ti.static(range(n))])


@ti.func
def _row_of(arr: ti.template(), w, i, n: ti.template()):
    return ti.Vector([arr[w, i, j] for j in ti.static(range(n))])


@ti.kernel
def _forward(n: ti.template(), dt: ti.template(), batch: ti.i32, dim: ti.i32, length: ti.i32,
             group_size: ti.i32, groups: ti.i32, use_softplus: ti.i32, has_z: ti.i32, save: ti.i32,
             u: ti.types.ndarray(ndim=1), delta: ti.types.ndarray(ndim=1), A: ti.types.ndarray(ndim=2),
             Bt: ti.types.ndarray(ndim=2), Ct: ti.types.ndarray(ndim=2), D: ti.types.ndarray(ndim=1),
             z: ti.types.ndarray(ndim=1), bias: ti.types.ndarray(ndim=1), out: ti.types.ndarray(ndim=1),
             last: ti.types.ndarray(ndim=2), states: ti.types.ndarray(ndim=2)):
    for row in range(batch * dim):
        b = row // dim
        d = row % dim
        base = row * length
        bc = (b * groups + d // group_size) * length
        a = _row(A, d, n)
        dd = D[d]
        db = bias[d]
        h = ti.Vector.zero(dt, n)
        nchunks = (length + CHUNK - 1) // CHUNK
        for k in range(nchunks):
            if save != 0:
                for j in ti.static(range(n)):
                    states[row * nchunks + k, j] = h[j]
            for t in range(k * CHUNK, ti.min(k * CHUNK + CHUNK, length)):
                step = _delta(delta, base + t, db, use_softplus, dt)
                ut = u[base + t]
                decay = ti.Vector([_exp(step * a[j], dt) for j in ti.static(range(n))])
                h = decay * h + (step * ut) * _row(Bt, bc + t, n)
                y = h.dot(_row(Ct, bc + t, n)) + dd * ut
                if has_z != 0:
                    zt = z[base + t]
                    y = y * zt * _sigmoid(zt, dt)
                out[base + t] = y
        for j in ti.static(range(n)):
            last[row, j] = h[j]


@ti.kernel
def _backward(n: ti.template(), dt: ti.template(), cuda: ti.template(), batch: ti.i32, dim: ti.i32,
              length: ti.i32, group_size: ti.i32, groups: ti.i32, use_softplus: ti.i32, has_z: ti.i32,
              has_dlast: ti.i32,
              u: ti.types.ndarray(ndim=1), delta: ti.types.ndarray(ndim=1), A: ti.types.ndarray(ndim=2),
              Bt: ti.types.ndarray(ndim=2), Ct: ti.types.ndarray(ndim=2), D: ti.types.ndarray(ndim=1),
              z: ti.types.ndarray(ndim=1), bias: ti.types.ndarray(ndim=1), states: ti.types.ndarray(ndim=2),
              dout: ti.types.ndarray(ndim=1), dlast: ti.types.ndarray(ndim=2),
              hs: ti.types.ndarray(ndim=3), decays: ti.types.ndarray(ndim=3), dts: ti.types.ndarray(ndim=2),
              du: ti.types.ndarray(ndim=1), ddelta: ti.types.ndarray(ndim=1), dz: ti.types.ndarray(ndim=1),
              dBt: ti.types.ndarray(ndim=3), dCt: ti.types.ndarray(ndim=3), dA_rows: ti.types.ndarray(ndim=2),
              dD_rows: ti.types.ndarray(ndim=1), dbias_rows: ti.types.ndarray(ndim=1)):
    for row in range(batch * dim):
        # w: this row's slot in the scratch rows and, on the CPU, in the per-thread dB/dC partial sums
        w = row
        if ti.static(not cuda):
            w = ti.global_thread_idx()
        b = row // dim
        d = row % dim
        base = row * length
        bc = (b * groups + d // group_size) * length
        a = _row(A, d, n)
        dd = D[d]
        db = bias[d]
        carry = ti.Vector.zero(dt, n)
        if has_dlast != 0:
            carry = _row(dlast, row, n)
        dA_acc = ti.Vector.zero(dt, n)
        dD_acc = ti.cast(0, dt)
        dbias_acc = ti.cast(0, dt)
        nchunks = (length + CHUNK - 1) // CHUNK
        for kr in range(nchunks):
            k = nchunks - 1 - kr
            t0 = k * CHUNK
            t1 = ti.min(t0 + CHUNK, length)
            h = _row(states, row * nchunks + k, n)
            for t in range(t0, t1):
                step = _delta(delta, base + t, db, use_softplus, dt)
                decay = ti.Vector([_exp(step * a[j], dt) for j in ti.static(range(n))])
                h = decay * h + (step * u[base + t]) * _row(Bt, bc + t, n)
                for j in ti.static(range(n)):
                    hs[w, t - t0, j] = h[j]
                    decays[w, t - t0, j] = decay[j]
                dts[w, t - t0] = step
            for tr in range(t0, t1):
                t = t1 - 1 - (tr - t0)
                i = t - t0
                h = _row_of(hs, w, i, n)
                step = dts[w, i]
                ut = u[base + t]
                bt = _row(Bt, bc + t, n)
                ct = _row(Ct, bc + t, n)
                dy = dout[base + t]
                if has_z != 0:
                    zt = z[base + t]
                    sg = _sigmoid(zt, dt)
                    y = ct.dot(h) + dd * ut
                    dz[base + t] = dy * y * sg * (1.0 + zt * (1.0 - sg))
                    dy = dy * zt * sg
                g = carry + dy * ct
                dtu = step * ut
                for j in ti.static(range(n)):
                    if ti.static(cuda):
                        ti.atomic_add(dCt[0, bc + t, j], dy * h[j])
                        ti.atomic_add(dBt[0, bc + t, j], dtu * g[j])
                    else:  # this thread's own partial sums: plain adds
                        dCt[w, bc + t, j] = dCt[w, bc + t, j] + dy * h[j]
                        dBt[w, bc + t, j] = dBt[w, bc + t, j] + dtu * g[j]
                gb = g.dot(bt)
                # exp(delta A) * h_{t-1} = h_t - delta u B_t: the decay term without h_{t-1}
                ga = g * (h - dtu * bt)
                dA_acc += step * ga
                ddt = ut * gb + ga.dot(a)
                du[base + t] = dy * dd + step * gb
                dD_acc += dy * ut
                if use_softplus != 0:
                    ddt = ddt * _sigmoid(delta[base + t] + db, dt)
                ddelta[base + t] = ddt
                dbias_acc += ddt
                carry = _row_of(decays, w, i, n) * g
        for j in ti.static(range(n)):
            dA_rows[row, j] = dA_acc[j]
        dD_rows[row] = dD_acc
        dbias_rows[row] = dbias_acc


def _dtype(t: torch.Tensor) -> Any:
    return ti.f64 if t.dtype == torch.float64 else ti.f32


def _cpu_threads() -> int:
    return max(1, ti.lang.impl.current_cfg().cpu_max_num_threads)


def _inputs(u: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor | None,
            z: torch.Tensor | None, delta_bias: torch.Tensor | None) -> list[torch.Tensor]:
    """Kernel inputs: A, B and C transposed to (batch * groups * L, N) rows, zeros for a missing D or
    delta_bias, u standing in for a missing z (never read)."""
    dim = u.shape[1]
    n = A.shape[1]
    zeros = u.new_zeros(dim)
    Bt = B.transpose(-1, -2).reshape(-1, n).contiguous()
    Ct = C.transpose(-1, -2).reshape(-1, n).contiguous()
    return [A, Bt, Ct, zeros if D is None else D, (u if z is None else z).reshape(-1),
            zeros if delta_bias is None else delta_bias]


def _contiguous(*tensors: torch.Tensor | None) -> tuple[torch.Tensor | None, ...]:
    """The per-step inputs as the kernels index them (flat over (batch, dim, L))."""
    return tuple(None if t is None else t.contiguous() for t in tensors)


def forward(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
            D: torch.Tensor | None, z: torch.Tensor | None, delta_bias: torch.Tensor | None,
            delta_softplus: bool, save_for_backward: bool
            ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor] | None]:
    """-> (out (batch, dim, L), last state (batch, dim, N), (chunk start states (batch, dim, L/CHUNK, N),) or
    None)."""
    u, delta, z = _contiguous(u, delta, z)
    batch, dim, length = u.shape
    groups, n = B.shape[1], A.shape[1]
    out = torch.empty_like(u)
    last = u.new_zeros(batch, dim, n)
    nchunks = -(-length // CHUNK)
    states = u.new_empty(batch, dim, nchunks if save_for_backward else 0, n)
    if batch * dim == 0:
        return out, last, (states,) if save_for_backward else None
    with taichi_runtime.on_device(u):
        A_, Bt, Ct, D_, z_, bias = _inputs(u, A, B, C, D, z, delta_bias)
        _forward(n, _dtype(u), batch, dim, length, dim // groups, groups, int(delta_softplus), int(z is not None),
                 int(save_for_backward), u.reshape(-1), delta.reshape(-1), A_, Bt, Ct, D_, z_, bias,
                 out.reshape(-1), last.reshape(-1, n), states.reshape(-1, n))
    return out, last, (states,) if save_for_backward else None


def backward(grad_out: torch.Tensor, grad_last: torch.Tensor | None, u: torch.Tensor, delta: torch.Tensor,
             A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor | None, z: torch.Tensor | None,
             delta_bias: torch.Tensor | None, delta_softplus: bool, saved: Sequence[torch.Tensor] | None
             ) -> tuple[torch.Tensor | None, ...]:
    """-> (du, ddelta, dA, dB, dC, dD, dz, ddelta_bias), None where the input is None. ``saved``: ``forward``'s
    (chunk start states,), None to recompute it."""
    u, delta, z, grad_out = _contiguous(u, delta, z, grad_out)
    batch, dim, length = u.shape
    groups, n = B.shape[1], A.shape[1]
    (states,) = forward(u, delta, A, B, C, D, z, delta_bias, delta_softplus, True)[2] if saved is None else saved
    du = torch.empty_like(u)
    ddelta = torch.empty_like(u)
    dz = torch.empty_like(u) if z is not None else u.new_empty(1)
    dA_rows = u.new_zeros(batch, dim, n)
    dD_rows = u.new_zeros(batch, dim)
    dbias_rows = u.new_zeros(batch, dim)
    cuda = u.device.type == "cuda"
    with taichi_runtime.on_device(u):
        # CPU: scratch rows and dB/dC partial sums per thread; CUDA: scratch per channel, dB/dC by atomics
        slots = batch * dim if cuda else _cpu_threads()
        partials = 1 if cuda else slots
        dBt = u.new_zeros(partials, batch * groups * length, n)
        dCt = u.new_zeros(partials, batch * groups * length, n)
        if batch * dim > 0:
            rows = min(CHUNK, max(length, 1))
            hs = u.new_empty(slots, rows, n)
            decays = u.new_empty(slots, rows, n)
            dts = u.new_empty(slots, rows)
            dlast = grad_last.reshape(-1, n).contiguous() if grad_last is not None else u.new_zeros(1, n)
            A_, Bt, Ct, D_, z_, bias = _inputs(u, A, B, C, D, z, delta_bias)
            _backward(n, _dtype(u), cuda, batch, dim, length, dim // groups, groups, int(delta_softplus),
                      int(z is not None), int(grad_last is not None), u.reshape(-1), delta.reshape(-1), A_, Bt, Ct,
                      D_, z_, bias, states.reshape(-1, n), grad_out.contiguous().reshape(-1), dlast, hs, decays, dts,
                      du.reshape(-1), ddelta.reshape(-1), dz.reshape(-1), dBt, dCt, dA_rows.reshape(-1, n),
                      dD_rows.reshape(-1), dbias_rows.reshape(-1))
    dBt = dBt.sum(0).view(batch, groups, length, n)
    dCt = dCt.sum(0).view(batch, groups, length, n)
    return (du, ddelta, dA_rows.sum(0), dBt.transpose(-1, -2).contiguous(), dCt.transpose(-1, -2).contiguous(),
            dD_rows.sum(0) if D is not None else None, dz if z is not None else None,
            dbias_rows.sum(0) if delta_bias is not None else None)
