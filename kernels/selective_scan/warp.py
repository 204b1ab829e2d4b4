"""Warp selective scan (Mamba S6): forward and chunked-recompute backward, one source for CPU and CUDA.

The sequence is cut into chunks of ``chunk`` steps; a thread runs one channel (b, d) over one chunk or over
all of them with its N-state in registers (an N-vector). The forward saves the state at the start of every
chunk; the backward walks a chunk in reverse, recomputes its states from the saved start (in sub-chunks of
``sub`` steps) and runs the reverse recurrence over them. Memory:
inputs, the (batch, dim, L / chunk, N) chunk states and the gradients; never the (batch, dim, L, N) state.
The pointwise parts (bias + softplus of delta, the silu(z) gate and their derivatives) are fused in.

Two schedules (``Plan``):
- sequential (CPU): one thread per channel walks every chunk. Warp runs a CPU launch on one thread, so the
  channels are cut into contiguous shards that run concurrently on a small thread pool (a Warp CPU launch
  releases the GIL). float32 CPU kernels vectorise: the N-wide state update (branch-free polynomial exp;
  compiled with reassociation so the C.h reduction vectorises too) and, per chunk, the pointwise
  softplus/sigmoid/silu, computed over the chunk's steps into thread-local arrays before the recurrence.
- chunk-parallel (CUDA): one thread per (chunk, channel), as a linear recurrence splits: a chunk run from a
  zero state ends in ``local_end``; the true end is ``local_end + exp(A * sum(dt)) * start``. Forward: (1)
  every chunk's local end and sum(dt), (2) one thread per (channel, state) carries the states across the
  chunks, (3) every chunk reruns from its true start and writes y. Backward likewise for the reverse carry
  dL/dh: (1) every chunk's local carry from zero (needs only dy, C and dt), (2) the carry across chunks,
  (3) ``chunk_backward``: every chunk recomputes its states from its saved start, a sub-chunk of ``sub``
  steps at a time held in registers, and runs the reverse recurrence. The CUDA default keeps the sub-chunk
  starts of that recompute (``Plan.keep_starts``), sums dB/dC over a warp's channels with shuffles
  (``Plan.shuffle``) and runs a (chunk, channel) on two threads with half of the states each
  (``Plan.split``); its forward's output pass loads 8 steps' inputs ahead (``Plan.prefetch``). These
  kernels compute the pointwise factors per step and keep no per-thread arrays (nothing in CUDA local memory
  but the kept starts; ``bench/cuda_resources.py`` checks), and read u, delta, z, dy of any strides:
  time-major ones (the mixer's) load coalesced. dA, dD, d(delta_bias) are summed per (channel, chunk) row
  and reduced after the launch.
Shards and thread blocks hold whole (batch, group) blocks of one chunk, so the dB/dC rows a shard adds into
(Warp's CPU atomics are plain adds) are its own; on CUDA a block of ``block`` channels of one (batch,
group) sums its dB/dC with warp shuffles (``Plan.shuffle``) or tile reductions before one atomic per state
(when the group size allows; otherwise channels are numbered batch-fastest, so a warp's 32 threads add into 32
different batch rows).

Layout handed to the kernels: u, delta, z, out and their gradients as flat spans with a (batch, dim, L) strides
table (contiguous for the sequential schedule); A as (dim,) N-vectors; B, C transposed to (batch, groups, L)
rows of N-vectors; D, delta_bias (dim,).
"""

# No ``from __future__ import annotations``: Warp evaluates kernel annotations, some of them closure types.
import contextlib
import dataclasses
import functools
import os
import re
import types
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels import warp_runtime

CHUNK = 64           # CPU: steps between saved states (backward memory: L / CHUNK states per channel)
SUB_CPU = 64         # CPU: steps recomputed into thread-local storage at a time (one sub-chunk per chunk)
CHUNK_CUDA = 64      # CUDA: 64x2 (kept starts, shuffles, split) beat 32x2 by 3 % fwd+bwd on an H100 (bench/RESULTS.md)
SUB_CUDA = 2         # CUDA: a sub-chunk's states stay in registers (4 spills to local memory: bench/cuda_resources.py)
PREFETCH_CUDA = 8    # CUDA forward: steps whose inputs the output pass loads ahead (Plan.prefetch; bench/RESULTS.md)
BACKWARD_REGISTERS_CUDA = 128  # CUDA backward: chunk_backward's register cap (Plan.backward_registers; bench/RESULTS.md)
PASS_REGISTERS_CUDA = 64  # CUDA chunk_ends / chunk_carries: 72 registers uncapped; 64 keeps 4 blocks of 256 an SM
BLOCK = 32           # CUDA backward: channels per thread block whose dB/dC are summed before the atomics
# Rows of the strides table a launch gets: (batch, dim, L) element strides of each per-step array.
U, DELTA, Z, OUT, DOUT, DU, DDELTA, DZ = range(8)


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a launch walks the sequence: ``parallel`` one thread per (chunk, channel), else per channel."""

    parallel: bool
    chunk: int
    sub: int
    fast_math: bool = False  # CUDA: compile with fast math (exp as one ex2.approx; no effect on the CPU)
    block_reduce: bool = True  # CUDA backward: sum dB/dC over a block's channels before the atomics
    keep_starts: bool = False  # chunk-parallel backward: keep the sub-chunk start states (thread-local memory)
    #                            instead of recomputing each from the chunk start (quadratic in chunk / sub)
    by_state: bool = False  # chunk-parallel backward: loop over the N states outside the chunk's (unrolled)
    #                         steps, scalar states in registers (``chunk_backward_states``); ``sub`` unused
    shuffle: bool = False  # CUDA backward's block reduction of dB/dC: warp shuffles (power-of-two N <= 16) rather
    #                        than tile sums (on in the CUDA default: 11 % off chunk_backward on an H100)
    split: int = 1  # chunk-parallel backward: threads per (chunk, channel), each with N / split states (1, 2 or
    #                 4 <= N where the shuffled reduction applies, else 1: CUDA, power-of-two N <= 16, 32 | group size)
    partials: bool = False  # chunk-parallel CUDA backward with the shuffled reduction: each warp stores its dB/dC
    #                         sums to a slice of its own (plain stores), summed over the slices after the launch:
    #                         no atomics, and the same dB/dC every run
    backward_registers: int = 0  # CUDA chunk_backward: a register cap (``__maxnreg__``; 0: the compiler's choice,
    #                              153 for the default plan's other settings, so 12 warps an SM): fewer registers,
    #                              more warps, spills (the CUDA default: BACKWARD_REGISTERS_CUDA)
    keep_every: int = 1  # with keep_starts: a sub-chunk start is kept every ``keep_every`` sub-chunks (1 / keep_every
    #                      of the local memory); the starts between are recomputed from it in the reverse walk
    piece: int = 0  # chunk-parallel: the forward saves the state every ``piece`` steps (chunk / piece states a chunk,
    #               memory O(batch dim N L / piece)) and ``chunk_backward`` walks a chunk piece by piece, the piece's
    #               piece / sub sub-chunk starts held in registers (constant rows, read by selects), where
    #               ``keep_starts`` keeps a chunk's starts in local memory (2 KB of traffic a thread at 64x2 on
    #               CUDA); 0: off
    recompute_pieces: bool = False  # with ``piece``: the forward saves only the chunk start states (as without pieces)
    #                                 and the backward recomputes the piece states from them first (``piece_starts``,
    #                                 a transient buffer): the forward and its saved memory stay the default's
    prefetch: int = 1  # chunk-parallel forward's output pass: per-step inputs of ``prefetch`` steps are loaded
    #                    (and their pointwise factors computed) before those steps' recurrence runs, so their
    #                    load latencies overlap (1: step by step). 8: that pass 0.79 -> 0.64 ms on an H100; the
    #                    same in chunk_ends / chunk_carries made them slower (0.46 -> 0.61, 0.56 -> 0.83 ms)

    def __post_init__(self) -> None:
        if self.chunk < 1 or self.sub < 1 or self.chunk % self.sub:
            raise ValueError(f"plan: chunk ({self.chunk}) must be a positive multiple of sub ({self.sub})")
        if self.split not in (1, 2, 4):
            raise ValueError(f"plan: split must be 1, 2 or 4, got {self.split}")
        if not 1 <= self.prefetch <= 16:
            raise ValueError(f"plan: prefetch must be in [1, 16], got {self.prefetch}")
        if self.backward_registers and not 32 <= self.backward_registers <= 255:
            raise ValueError(f"plan: backward_registers must be 0 or in [32, 255], got {self.backward_registers}")
        if self.keep_every != 1 and not (self.keep_starts and self.parallel and not self.piece and not self.by_state
                                         and 2 <= self.keep_every <= 8):
            raise ValueError(f"plan: keep_every ({self.keep_every}) other than 1 needs keep_starts on the "
                             f"chunk-parallel schedule without piece or by_state, and must be in [2, 8]")
        if self.recompute_pieces and not (self.piece and self.chunk > self.piece):
            raise ValueError(f"plan: recompute_pieces needs a piece ({self.piece}) shorter than the chunk "
                             f"({self.chunk})")
        if self.piece and not (self.parallel and not self.by_state and self.chunk % self.piece == 0
                               and self.piece % self.sub == 0 and self.piece // self.sub <= 16):
            raise ValueError(f"plan: piece ({self.piece}) needs the chunk-parallel schedule without by_state, must "
                             f"divide chunk ({self.chunk}), be a multiple of sub ({self.sub}) and hold at most 16 "
                             f"sub-chunks")

    @staticmethod
    def from_name(name: str) -> "Plan":
        """A plan from its name (the benches' ``--warp-plans``, ``UNILION_SCAN_PLAN``): ``seq`` (one thread per
        channel) or ``CHUNKxSUB`` (chunk-parallel), then flags: f fast math, a plain atomics for dB/dC (CUDA), s keep
        the sub-chunk starts, b backward state by state, w dB/dC block sums by warp shuffles, p / q two / four
        threads per (chunk, channel) in the chunk-parallel backward (need w), r per-warp dB/dC slices instead of
        atomics (``partials``; needs w), c the backward recomputes the piece states (``recompute_pieces``; needs kN);
        then optional ``eN`` (``prefetch``), ``mN`` (``backward_registers``), ``kN``
        (``piece``), ``gN`` (``keep_every``), in that order. E.g. the CUDA default is ``64x2fswpe8m128``."""
        match = re.fullmatch(rf"(seq|\d+x\d+)([{_PLAN_FLAGS}]*)(?:e(\d+))?(?:m(\d+))?(?:k(\d+))?(?:g(\d+))?", name)
        if match is None:
            raise ValueError(f"plan name {name!r}: expected seq or CHUNKxSUB, flags from {_PLAN_FLAGS!r}, then "
                             f"optional eN, mN, kN, gN")
        spec, flags, prefetch, registers, piece, every = match.groups()
        chunk, sub = (CHUNK, SUB_CPU) if spec == "seq" else map(int, spec.split("x"))
        return Plan(spec != "seq", chunk, sub, fast_math="f" in flags, block_reduce="a" not in flags,
                    keep_starts="s" in flags, by_state="b" in flags, shuffle="w" in flags,
                    split=4 if "q" in flags else 2 if "p" in flags else 1, partials="r" in flags,
                    prefetch=int(prefetch or 1), backward_registers=int(registers or 0), piece=int(piece or 0),
                    keep_every=int(every or 1), recompute_pieces="c" in flags)

    @staticmethod
    def for_device(device: torch.device) -> "Plan":
        """The default plan of a device: chunk-parallel on CUDA, sequential over the chunks on the CPU; or, on every
        device, the plan ``use_plan`` set (initially the one named by ``UNILION_SCAN_PLAN``, if set)."""
        chosen = _chosen[0]
        if chosen is not None:
            return chosen
        return _DEFAULT_CUDA if device.type == "cuda" else _DEFAULT_CPU  # built once: a Plan's checks cost 2.5 us

    def chunks(self, length: int) -> int:
        return -(-length // self.chunk)

    def pieces(self, length: int) -> int:
        """Piece start states a channel (``piece``: what the forward saves, or the backward recomputes with
        ``recompute_pieces``); 0 where a chunk is one piece or there are none."""
        has_pieces = self.parallel and self.piece and self.chunk > self.piece
        return self.chunks(length) * (self.chunk // self.piece) if has_pieces else 0

    def saved_states(self, length: int) -> int:
        """States the forward saves a channel for the backward: one a chunk, or one a piece (``piece``, unless the
        backward recomputes them: ``recompute_pieces``)."""
        pieces = self.pieces(length)
        return pieces if pieces and not self.recompute_pieces else self.chunks(length)


# fast math: 8-10 % faster on an H200 (2026-12-13), results within 4e-7 of the precise build; kept sub-chunk starts,
# warp shuffles and two threads per (chunk, channel): chunk_backward 7.05 -> 4.0 ms on an H100; its register cap of
# 128 (from 153): 4.18 -> 3.86 ms (H100, 2026-12-14; caps of 112 and 96 gave 4.14, 4.28 ms)
_DEFAULT_CUDA = Plan(True, CHUNK_CUDA, SUB_CUDA, True, keep_starts=True, shuffle=True, split=2,
                     prefetch=PREFETCH_CUDA, backward_registers=BACKWARD_REGISTERS_CUDA)
_DEFAULT_CPU = Plan(False, CHUNK, SUB_CPU)
_PLAN_FLAGS = "afsbwpqrc"
_chosen: list[Plan | None] = [Plan.from_name(os.environ["UNILION_SCAN_PLAN"]) if os.environ.get("UNILION_SCAN_PLAN")
                              else None]


@contextlib.contextmanager
def use_plan(plan: Plan | None) -> Iterator[None]:
    """Within the block, ``plan`` replaces every device's default plan (None: the defaults). A call's forward and
    its backward must run under the same plan: the saved states' layout depends on it."""
    previous, _chosen[0] = _chosen[0], plan
    try:
        yield
    finally:
        _chosen[0] = previous


# x from the lane ``lane ^ lanes`` of the warp (CUDA; the CPU never calls it: its launches are one thread wide)
_SHFL_XOR = """
#if defined(__CUDA_ARCH__)
    return __shfl_xor_sync(0xffffffffu, x, lanes);
#else
    return x;
#endif
"""
def _row_loader(length: int) -> str:
    """Native body of ``getp`` on CUDA: a float32 row of ``length`` (a multiple of 4) as 16-byte loads (the rows
    start on 16 bytes: ``_aligned``)."""
    loads = "".join(f"q = p[{k}]; r.c[{4 * k}] = q.x; r.c[{4 * k + 1}] = q.y; r.c[{4 * k + 2}] = q.z; "
                    f"r.c[{4 * k + 3}] = q.w;\n" for k in range(length // 4))
    return (f"wp::vec_t<{length}, wp::float32> r;\n"
            f"const float4* p = reinterpret_cast<const float4*>(arr.data + i);\nfloat4 q;\n{loads}return r;")


# first[i] += x, or second[i] += x if pick_second: one atomic without a branch on CUDA (the CPU's launches add into
# rows of their own, as Warp's CPU atomics do: plain adds)
_ADD_EITHER = """
#if defined(__CUDA_ARCH__)
    atomicAdd((pick_second ? second.data : first.data) + i, x);
#else
    (pick_second ? second.data : first.data)[i] += x;
#endif
"""
_CPU_FLAGS = "-march=native -mprefer-vector-width=512 -mreassociate -fno-signed-zeros -ffp-contract=fast"


@functools.cache
def _kernels(n: int, scalar_name: str, cuda: bool, gated: bool, tiled: bool, chunk: int, sub: int,
             fast_math: bool, chunk_parallel: bool, keep_starts: bool = False, by_state: bool = False,
             shuffle: bool = False, split: int = 1, prefetch: int = 1, partials: bool = False,
             backward_registers: int = 0, piece: int = 0, every: int = 1,
             recompute_pieces: bool = False) -> types.SimpleNamespace:
    """Kernels for state size ``n``, scalar type ``float32``/``float64``, device kind, whether the output is
    gated by silu(z), whether the backward reduces dB/dC over the channels of a thread block before its
    atomics (CUDA, blocks of ``BLOCK`` channels of one (batch, group)), chunk and sub-chunk lengths, fast
    math (CUDA), whether the schedule is chunk-parallel (whose kernels read per-step arrays of any strides),
    and how its backward walks a chunk (``Plan.keep_starts``, ``Plan.by_state``, ``Plan.shuffle``; ``split``
    threads per (chunk, channel) in ``chunk_backward``, each with N / split states, which needs the shuffled
    block reduction; ``prefetch`` steps whose inputs the chunk-parallel forward's output pass loads at a
    time; ``partials``: ``chunk_backward`` stores each warp's dB/dC sums to that warp's slice instead of adding
    them atomically, see ``Plan.partials``; ``backward_registers``: ``chunk_backward``'s register cap, 0 for none)."""
    wp = warp_runtime.warp()
    scalar = getattr(wp, scalar_name)
    vec = wp.types.vector(length=n, dtype=scalar)
    pn = n // split  # states per thread of chunk_backward
    pvec = vec if split == 1 else wp.types.vector(length=pn, dtype=scalar)
    CHUNK = chunk  # noqa: N806 (a compile-time constant of the kernels below)
    nsub = CHUNK // sub
    sub_states = wp.types.matrix(shape=(nsub, n), dtype=scalar)
    sub_rows = wp.types.matrix(shape=(sub, n), dtype=scalar)
    psub_rows = sub_rows if split == 1 else wp.types.matrix(shape=(sub, pn), dtype=scalar)
    chunk_steps = wp.types.vector(length=CHUNK, dtype=scalar)
    sub_steps = wp.types.vector(length=sub, dtype=scalar)
    pieces = chunk // piece if piece else 1  # states the chunk-parallel forward saves a chunk (Plan.piece)
    piece_subs = piece // sub if piece else 1
    forward_pieces = 1 if recompute_pieces else pieces  # the states a chunk the forward saves (Plan.recompute_pieces)
    piece_states = wp.types.matrix(shape=(piece_subs, pn), dtype=scalar)
    # the forward's kept and chunk_backward's saved states: element-wise piece states with pieces, else state rows
    kept_array = wp.array(dtype=scalar) if forward_pieces > 1 else wp.array(dtype=vec)
    saved_array = wp.array(dtype=scalar) if pieces > 1 else wp.array(dtype=pvec)
    every_states = wp.types.matrix(shape=(-(-nsub // every), pn), dtype=scalar)  # kept starts (Plan.keep_every)
    scalar2 = wp.types.vector(length=2, dtype=scalar)
    pre_steps = wp.types.vector(length=prefetch, dtype=scalar)
    poly = scalar_name == "float32" and not cuda
    # by_state unrolls a chunk's steps (its per-step rows then live in registers)
    options = {"enable_backward": False, "max_unroll": max(16, n, chunk if by_state else 0)}
    if not cuda:
        options["cpu_compiler_flags"] = _CPU_FLAGS
    elif fast_math:
        options["fast_math"] = True
    one = scalar(1.0)
    zero = scalar(0.0)
    strided = chunk_parallel  # reads any strides; the sequential (CPU) schedule gets contiguous arrays, unit steps

    @wp.func(inline=True)
    def exp_poly(x: scalar) -> scalar:
        # float32 exp without branches or libm calls (so it vectorises): Cody-Waite reduction by ln 2,
        # degree-6 polynomial, scale by 2^k through the exponent bits. (No magic-number rounding: the
        # module is compiled with reassociation, which would fold it away.)
        x = wp.min(wp.max(x, scalar(-87.0)), scalar(88.0))
        k = wp.floor(x * scalar(1.44269504088896341) + scalar(0.5))
        r = x - k * scalar(0.693359375) + k * scalar(2.12194440e-4)
        p = scalar(1.9875691500e-4)
        p = p * r + scalar(1.3981999507e-3)
        p = p * r + scalar(8.3334519073e-3)
        p = p * r + scalar(4.1665795894e-2)
        p = p * r + scalar(1.6666665459e-1)
        p = p * r + scalar(5.0000001201e-1)
        p = p * r * r + r + one
        return p * wp.cast((wp.int32(k) + 127) << 23, scalar)

    @wp.func(inline=True)
    def exp1(x: scalar) -> scalar:
        if wp.static(poly):
            return exp_poly(x)
        return wp.exp(x)

    @wp.func(inline=True)
    def softplus1(x: scalar) -> scalar:
        # torch's softplus (threshold 20). Vectorisable form: max(x, 0) + log1p(e), e = exp(-|x|), with
        # log1p(e) = 2 atanh(s), s = e / (2 + e) <= 1/3, as an odd series in s (error < 2e-8 relative).
        if wp.static(poly):
            e = exp_poly(-wp.abs(x))
            s = e / (scalar(2.0) + e)
            s2 = s * s
            p = scalar(1.0 / 13.0)
            p = p * s2 + scalar(1.0 / 11.0)
            p = p * s2 + scalar(1.0 / 9.0)
            p = p * s2 + scalar(1.0 / 7.0)
            p = p * s2 + scalar(1.0 / 5.0)
            p = p * s2 + scalar(1.0 / 3.0)
            p = p * s2 + one
            return wp.max(x, zero) + scalar(2.0) * s * p
        e = wp.exp(wp.min(x, scalar(20.0)))
        w = one + e
        lp = wp.where(w == one, e, wp.log(w) * e / (w - one))  # accurate log1p(e)
        return wp.where(x > scalar(20.0), x, lp)

    @wp.func(inline=True)
    def sigmoid1(x: scalar) -> scalar:
        return one / (one + exp1(-x))

    @wp.func(inline=True)
    def softplus_sigmoid(x: scalar) -> scalar2:
        """(softplus(x), sigmoid(x)): on the exp path from one exp, sigmoid = e / (1 + e) with e = exp(x)."""
        if wp.static(poly):
            return scalar2(softplus1(x), sigmoid1(x))
        e = wp.exp(wp.min(x, scalar(20.0)))
        w = one + e
        lp = wp.where(w == one, e, wp.log(w) * e / (w - one))  # accurate log1p(e)
        return scalar2(wp.where(x > scalar(20.0), x, lp), e / w)

    def vector_map(scalar_fn: Any, vt: Any, length: int, name: str) -> Any:
        def apply(x: vt) -> vt:
            r = vt()
            for i in range(length):
                r[i] = scalar_fn(x[i])
            return r

        apply.__name__ = apply.__qualname__ = f"{name}{length}"
        return wp.func(apply, inline=True)

    vexp = vector_map(exp1, vec, n, "vexp")
    pvexp = vexp if split == 1 else vector_map(exp1, pvec, pn, "vexp")

    # CUDA: one ex2 under fast math, where exp(x) is an ex2 of x log2(e): a multiply saved a state and step
    @wp.func_native("return exp2f(x);" if scalar_name == "float32" else "return exp2(x);")
    def exp2_native(x: scalar) -> scalar: ...

    # A decay exp(dt a) as the kernels compute it: on CUDA exp2(dt a2) with a2 = a log2(e), scaled once per
    # thread; elsewhere exp(dt a2) with a2 = a. chunk_backward takes exp2((dt log2(e)) a) instead: one multiply
    # more a step, 8 registers fewer (no scaled copy of A); at its register cap 378 -> 373.5 SASS instructions a
    # step and 1128 -> 1096 B of stack (sm_90, with the shared reverse walk; bench/RESULTS.md)
    vdecay = vector_map(exp2_native, vec, n, "vexp2_") if cuda else vexp
    pvdecay = vdecay if split == 1 else (vector_map(exp2_native, pvec, pn, "vexp2_") if cuda else pvexp)
    log2e = scalar(1.4426950408889634 if cuda else 1.0)

    @wp.func(inline=True)
    def channel(c: int, batch: int, dim: int, batch_major: int) -> wp.vec2i:
        if batch_major != 0:
            return wp.vec2i(c // dim, c % dim)
        return wp.vec2i(c % batch, c // batch)

    # Pointwise maps over a chunk's steps. Loops over time, not over the state: they vectorise. (Warp
    # passes vectors by value, so each returns its result.)
    @wp.func(inline=True)
    def load_chunk(arr: wp.array(dtype=scalar), at: wp.vec2i, t0: int, t1: int, shift: scalar) -> chunk_steps:
        r = chunk_steps()
        for i in range(t1 - t0):
            r[i] = arr[ix(at, t0 + i)] + shift
        return r

    @wp.func(inline=True)
    def map_softplus(x: chunk_steps) -> chunk_steps:
        for i in range(CHUNK):
            x[i] = softplus1(x[i])
        return x

    @wp.func(inline=True)
    def map_sigmoid(x: chunk_steps) -> chunk_steps:
        for i in range(CHUNK):
            x[i] = sigmoid1(x[i])
        return x

    @wp.func(inline=True)
    def silu1(x: scalar) -> scalar:
        return x * sigmoid1(x)

    @wp.func(inline=True)
    def dsilu1(x: scalar) -> scalar:
        sg = sigmoid1(x)
        return sg * (one + x * (one - sg))

    @wp.func(inline=True)
    def map_silu(x: chunk_steps) -> chunk_steps:
        for i in range(CHUNK):
            x[i] = silu1(x[i])
        return x

    @wp.func(inline=True)
    def map_dsilu(x: chunk_steps) -> chunk_steps:
        for i in range(CHUNK):
            x[i] = dsilu1(x[i])
        return x

    @wp.func(inline=True)
    def step_dt(delta: wp.array(dtype=scalar), at: wp.vec2i, t: int, shift: scalar, use_softplus: int) -> scalar:
        """delta_t (+ bias, softplus'd if asked) of one step: the chunk-parallel kernels compute the pointwise
        factors per step (GPU threads need no time-vectorised chunk arrays, which would live in local memory)."""
        x = get(delta, ix(at, t)) + shift
        if use_softplus != 0:
            x = softplus1(x)
        return x

    @wp.func(inline=True)
    def work_item(tid: int, batch: int, dim: int, length: int, batch_major: int, parallel: int) -> wp.vec4i:
        """-> (b, d, first chunk, end chunk) of thread ``tid``: one chunk (parallel) or all of them."""
        nchunks = (length + CHUNK - 1) // CHUNK
        c = tid
        k_lo = 0
        k_hi = nchunks
        if parallel != 0:
            c = tid % (batch * dim)
            k_lo = tid // (batch * dim)
            k_hi = k_lo + 1
        bd = channel(c, batch, dim, batch_major)
        return wp.vec4i(bd[0], bd[1], k_lo, k_hi)

    @wp.func(inline=True)
    def offsets(item: wp.vec4i, dim: int, length: int, group_size: int, groups: int) -> wp.vec2i:
        """-> (row b * dim + d, its first row in Bt/Ct) of a work item."""
        return wp.vec2i(item[0] * dim + item[1], (item[0] * groups + item[1] // group_size) * length)

    @wp.func(inline=True)
    def chunk_span(item: wp.vec4i, length: int) -> wp.vec2i:
        """-> (first step, end step) of a chunk-parallel work item's chunk."""
        t0 = item[2] * CHUNK
        return wp.vec2i(t0, wp.min(t0 + CHUNK, length))

    @wp.func(inline=True)
    def place(strides: wp.vec3i, item: wp.vec4i) -> wp.vec2i:
        """-> (element of step 0, elements per step) of channel (b, d) in a (batch, dim, L) array of strides."""
        return wp.vec2i(item[0] * strides[0] + item[1] * strides[1], strides[2])

    @wp.func(inline=True)
    def ix(at: wp.vec2i, t: int) -> int:
        """Element of step ``t`` of a channel placed at ``at`` (unit step on the CPU: loops vectorise)."""
        if wp.static(strided):
            return at[0] + t * at[1]
        return at[0] + t

    # dB/dC of one step, summed over a warp's 32 channels (one (batch, group), same step) before the atomics.
    # Shuffles (power-of-two N <= 16): the 2N values of a lane are halved log2(2N) times, each lane keeping
    # one half and adding its partner's (xor lane) other half, so lane l ends with value l mod 2N summed over
    # its 2N-lane group; log2(32 / 2N) more shuffles add the groups. 31 shuffles at N = 16, no shared memory
    # and no block syncs (a tile sum walks the N outputs one 5-shuffle reduction at a time between syncs).
    # With ``split`` lanes per channel (adjacent lanes, each N / split states) the halvings skip the lowest
    # lane bits, which tell the lane's share of the states.
    shuffled = tiled and shuffle and n <= 16 and n & (n - 1) == 0
    if split != 1 and not (shuffled and split in (2, 4) and n >= split):
        raise ValueError(f"split {split}: needs 2 or 4 (<= N) and the shuffled block reduction (CUDA, power-of-two "
                         f"N <= 16)")
    if partials and not (shuffled and chunk_parallel):
        raise ValueError("partials: needs the chunk-parallel schedule and the shuffled block reduction")

    @wp.func_native(_SHFL_XOR)
    def shfl_xor(x: scalar, lanes: int) -> scalar: ...

    # Raw element access to the flat, contiguous arrays every kernel here gets: ``arr[i]`` would also wrap a
    # negative index and scale by the array's byte stride (about 7 integer instructions an access on CUDA).
    @wp.func_native("return arr.data[i];")
    def get(arr: wp.array(dtype=scalar), i: int) -> scalar: ...

    @wp.func_native("arr.data[i] = x;")
    def put(arr: wp.array(dtype=scalar), i: int, x: scalar): ...

    @wp.func_native(_ADD_EITHER)
    def add_either(first: wp.array(dtype=scalar), second: wp.array(dtype=scalar), pick_second: int, i: int,
                   x: scalar): ...

    def row_body(length: int) -> str:
        return _row_loader(length) if cuda and scalar_name == "float32" and length % 4 == 0 else "return arr.data[i];"

    @wp.func_native(row_body(n))
    def getv(arr: wp.array(dtype=vec), i: int) -> vec: ...

    @wp.func_native(row_body(pn))
    def getp(arr: wp.array(dtype=pvec), i: int) -> pvec: ...

    def halving(width: int, parts: int) -> Any:
        vin = wp.types.vector(length=2 * width, dtype=scalar)
        vout = wp.types.vector(length=width, dtype=scalar)
        bit = width * parts

        def halve(v: vin, lane: int) -> vout:
            upper = (lane & bit) != 0
            r = vout()
            for i in range(width):
                r[i] = wp.where(upper, v[i + width], v[i]) + shfl_xor(wp.where(upper, v[i], v[i + width]), bit)
            return r

        halve.__name__ = halve.__qualname__ = f"halve{width}_{parts}"  # one function each, not overloads
        return wp.func(halve)

    @wp.func(inline=True)
    def lane_fold(x: scalar) -> scalar:
        """Sum over the 32 / 2N lane groups of a partial held by every group."""
        for k in range(5):
            if (1 << k) >= 2 * n:
                x += shfl_xor(x, 1 << k)
        return x

    def block_adder(vt: Any, length: int, parts: int, store: bool = False) -> Any:
        """add(dCt, dBt, dC_flat, dB_flat, step, dc, db, tid, base): dC[step] += dc, dB[step] += db for a thread's
        ``length`` = N / parts states (share tid % parts), summed over the block's channels first when tiled.
        ``store`` (shuffled only): the warp's sums are stored at ``base`` + their index, not added."""
        pair = wp.types.vector(length=2 * length, dtype=scalar)
        h16, h8, h4, h2, h1 = (halving(w, parts) for w in (16, 8, 4, 2, 1))

        def lane_sum(v: pair, lane: int) -> scalar:
            # -> value (lane / parts) % 2 length of v, summed over the lanes of the same share
            if wp.static(length == 16):
                return h1(h2(h4(h8(h16(v, lane), lane), lane), lane), lane)[0]
            if wp.static(length == 8):
                return lane_fold(h1(h2(h4(h8(v, lane), lane), lane), lane)[0])
            if wp.static(length == 4):
                return lane_fold(h1(h2(h4(v, lane), lane), lane)[0])
            if wp.static(length == 2):
                return lane_fold(h1(h2(v, lane), lane)[0])
            if wp.static(length == 1):  # (static branches: Warp compiles statements after a return)
                return lane_fold(h1(v, lane)[0])
            return zero

        lane_sum.__name__ = lane_sum.__qualname__ = f"lane_sum{length}_{parts}"
        lane_sum = wp.func(lane_sum, inline=True)

        def add(dCt: wp.array(dtype=vt), dBt: wp.array(dtype=vt), dC_flat: wp.array(dtype=scalar),
                dB_flat: wp.array(dtype=scalar), step: int, dc: vt, dbv: vt, tid: int, base: int):
            if wp.static(shuffled):
                lane = tid & 31
                v = pair()
                for i in range(length):
                    v[i] = dc[i]
                    v[length + i] = dbv[i]
                total = lane_sum(v, lane)
                slot = lane // parts
                state = step * n + (lane % parts) * length + slot % length
                if wp.static(store):
                    if slot < length:
                        dC_flat[base + state] = total
                    elif slot < 2 * length:
                        dB_flat[base + state] = total
                elif wp.static(32 // parts == 2 * length):  # every lane holds one sum: one atomic, no branch
                    add_either(dC_flat, dB_flat, int(slot >= length), state, total)
                elif slot < 2 * length:
                    add_either(dC_flat, dB_flat, int(slot >= length), state, total)
            elif wp.static(tiled):
                wp.tile_atomic_add(dC_flat, wp.tile_sum(wp.tile(dc), axis=1), offset=step * n)
                wp.tile_atomic_add(dB_flat, wp.tile_sum(wp.tile(dbv), axis=1), offset=step * n)
            else:
                wp.atomic_add(dCt, step, dc)
                wp.atomic_add(dBt, step, dbv)

        add.__name__ = add.__qualname__ = f"{'store' if store else 'add'}_dC_dB{length}_{parts}"
        return wp.func(add, inline=True)

    add_dC_dB = block_adder(vec, n, 1)
    add_dC_dB_share = add_dC_dB if split == 1 and not partials else block_adder(pvec, pn, split, partials)

    @wp.func(inline=True)
    def share_sum(x: scalar) -> scalar:
        """x summed over the ``split`` lanes of a channel (each holding its share of the N states)."""
        if wp.static(split >= 2):
            x = x + shfl_xor(x, 1)
        if wp.static(split == 4):
            x = x + shfl_xor(x, 2)
        return x

    @wp.func(inline=True)
    def piece_state_at(piece_index: int, i: int, row: int, channels: int) -> int:
        """Element of state ``i`` of channel row ``row`` (b * dim + d) at piece ``piece_index`` (k * pieces + p) in
        the piece states, laid out (pieces of all chunks, N, batch * dim): channels innermost (``_piece_states``)."""
        return (piece_index * n + i) * channels + row

    @wp.func(inline=True)
    def store_piece_state(kept: wp.array(dtype=scalar), piece_index: int, row: int, channels: int, h: vec):
        """``h``, channel row ``row``'s state at piece ``piece_index``, into the piece states element by element."""
        first = piece_state_at(piece_index, 0, row, channels)
        for i in range(wp.static(n)):
            kept[first + i * channels] = h[i]

    @wp.func(inline=True)
    def keep_piece(kept: wp.array(dtype=scalar), k: int, row: int, channels: int, step: int, h: vec, save: int):
        """The forward's state ``h`` of channel row ``row`` before step ``step`` of chunk ``k``, kept if ``save`` and
        the step starts a piece (``Plan.piece``). Element by element (``piece_state_at``): each of a warp's stores
        is one contiguous run over its adjacent channels (a vector store would be N scalar stores each its own
        row apart)."""
        if save != 0 and step % piece == 0:
            store_piece_state(kept, k * pieces + step // piece, row, channels, h)

    @wp.func(inline=True)
    def pick_row(kept: piece_states, s: int) -> pvec:
        """Row ``s`` (a runtime index) of ``kept``, by selects over the constant rows: registers."""
        h = kept[0]
        for i in range(1, piece_subs):
            h = wp.where(s == i, kept[i], h)
        return h

    @wp.func(inline=True)
    def advance_sub(h: pvec, s0: int, t1: int, delta: wp.array(dtype=scalar), pdelta: wp.vec2i,
                    u: wp.array(dtype=scalar), pu: wp.vec2i, Bt: wp.array(dtype=pvec), bc: int, a: pvec, db: scalar,
                    use_softplus: int) -> pvec:
        """``chunk_backward``'s share of the state after the ``sub`` steps from ``s0``, from ``h`` before them. A step
        past the chunk's end ``t1`` is a no-op (dt = 0): no branch around the unrolled steps."""
        for i in range(sub):
            t = wp.min(s0 + i, t1 - 1)
            dt = wp.where(s0 + i < t1, step_dt(delta, pdelta, t, db, use_softplus), zero)
            h = wp.cw_mul(pvdecay((dt * log2e) * a), h) + (dt * get(u, ix(pu, t))) * getp(Bt, bc + t * split)
        return h

    @wp.func(inline=True)
    def reverse_sub(s0: int, h: pvec, carry: pvec, dA_acc: pvec, dD_acc: scalar, dbias_acc: scalar, t1: int,
                    share: int, tid: int, base: int, bc: int, a: pvec, dd: scalar, db: scalar,
                    use_softplus: int, u: wp.array(dtype=scalar), pu: wp.vec2i, delta: wp.array(dtype=scalar),
                    pdelta: wp.vec2i, Bt: wp.array(dtype=pvec), Ct: wp.array(dtype=pvec), z: wp.array(dtype=scalar),
                    pz: wp.vec2i, dout: wp.array(dtype=scalar), pdout: wp.vec2i, dz: wp.array(dtype=scalar),
                    pdz: wp.vec2i, du: wp.array(dtype=scalar), pdu: wp.vec2i, ddelta: wp.array(dtype=scalar),
                    pddelta: wp.vec2i, dBt: wp.array(dtype=pvec), dCt: wp.array(dtype=pvec),
                    dB_flat: wp.array(dtype=scalar), dC_flat: wp.array(dtype=scalar)):
        """``chunk_backward``'s reverse walk over the sub-chunk of ``sub`` steps from ``s0`` (``h``: the state before
        it) -> (carry, dA, dD, d(delta_bias) sums) after it. The steps are staged: the recompute keeps each step's
        state, decay, dt, softplus slope and u for the reverse steps, which then need no exp of their own. A step
        past the chunk's end ``t1`` runs with dt = 0, dy = 0 and slope 0 (it changes nothing) and stores nothing,
        so the warp's shuffles never sit inside a divergent branch."""
        hs = psub_rows()
        decays = psub_rows()
        dts = sub_steps()
        slopes = sub_steps()
        us = sub_steps()
        for i in range(sub):
            t = wp.min(s0 + i, t1 - 1)
            x = get(delta, ix(pdelta, t)) + db
            dt = x
            slope = one
            if use_softplus != 0:
                sp = softplus_sigmoid(x)
                dt = sp[0]
                slope = sp[1]
            valid = s0 + i < t1
            dt = wp.where(valid, dt, zero)
            ut = get(u, ix(pu, t))
            decay = pvdecay((dt * log2e) * a)
            h = wp.cw_mul(decay, h) + (dt * ut) * getp(Bt, bc + t * split)
            hs[i] = h
            decays[i] = decay
            dts[i] = dt
            slopes[i] = wp.where(valid, slope, zero)
            us[i] = ut
        for ir in range(sub):
            i = sub - 1 - ir
            valid = s0 + i < t1
            t = wp.min(s0 + i, t1 - 1)
            h = hs[i]
            dt = dts[i]
            ut = us[i]
            bt = getp(Bt, bc + t * split)
            ct = getp(Ct, bc + t * split)
            dy = wp.where(valid, get(dout, ix(pdout, t)), zero)
            if wp.static(gated):
                zt = get(z, ix(pz, t))
                sg = sigmoid1(zt)
                yt = share_sum(wp.dot(ct, h)) + dd * ut
                if share == 0 and valid:
                    put(dz, ix(pdz, t), dy * yt * sg * (one + zt * (one - sg)))
                dy = dy * zt * sg
            g = carry + dy * ct
            dtu = dt * ut
            add_dC_dB_share(dCt, dBt, dC_flat, dB_flat, (bc - share) // split + t, dy * h, dtu * g, tid, base)
            gb = wp.dot(g, bt)
            ga = wp.cw_mul(g, h - dtu * bt)
            dA_acc = dA_acc + dt * ga
            ddx = share_sum(ut * gb + wp.dot(ga, a)) * slopes[i]
            gb = share_sum(gb)
            if share == 0 and valid:
                put(ddelta, ix(pddelta, t), ddx)
                put(du, ix(pdu, t), dy * dd + dt * gb)
            dbias_acc += ddx
            dD_acc += dy * ut
            carry = wp.cw_mul(decays[i], g)
        return carry, dA_acc, dD_acc, dbias_acc

    @wp.kernel(module="unique", module_options=options)
    def scan_forward(offset: int, batch: int, dim: int, length: int, group_size: int, groups: int,
                     batch_major: int, use_softplus: int, save: int, parallel: int,
                     u: wp.array(dtype=scalar), delta: wp.array(dtype=scalar), A: wp.array(dtype=vec),
                     Bt: wp.array(dtype=vec), Ct: wp.array(dtype=vec), D: wp.array(dtype=scalar),
                     z: wp.array(dtype=scalar), bias: wp.array(dtype=scalar),
                     out: wp.array(dtype=scalar), last: wp.array(dtype=vec), states: wp.array(dtype=vec),
                     kept: kept_array, strides: wp.array(dtype=wp.vec3i)):
        # parallel: ``states`` holds every chunk's true start state (from ``carry_states``) and is read; with
        # ``save`` and pieces (Plan.piece), ``kept`` gets the state at every piece's start
        item = work_item(wp.tid() + offset, batch, dim, length, batch_major, parallel)
        pu = place(strides[U], item)
        pdelta = place(strides[DELTA], item)
        pz = place(strides[Z], item)
        pout = place(strides[OUT], item)
        rows = offsets(item, dim, length, group_size, groups)
        row = rows[0]
        bc = rows[1]
        a2 = A[item[1]] * log2e
        dd = D[item[1]]
        db = bias[item[1]]
        nchunks = (length + CHUNK - 1) // CHUNK
        h = vec()
        if parallel != 0:
            h = states[row * nchunks + item[2]]
        gates = chunk_steps()
        for k in range(item[2], item[3]):
            if save != 0 and parallel == 0:
                states[row * nchunks + k] = h
            t0 = k * CHUNK
            t1 = wp.min(t0 + CHUNK, length)
            if wp.static(chunk_parallel and prefetch > 1):
                t = t0
                while t < t1:
                    pdts = pre_steps()
                    pus = pre_steps()
                    pgates = pre_steps()
                    for j in range(prefetch):  # unrolled: loads and pointwise factors first, then the steps
                        tj = wp.min(t + j, t1 - 1)
                        pdts[j] = step_dt(delta, pdelta, tj, db, use_softplus)
                        pus[j] = get(u, ix(pu, tj))
                        if wp.static(gated):
                            pgates[j] = silu1(get(z, ix(pz, tj)))
                    for j in range(prefetch):
                        if t + j < t1:
                            if wp.static(forward_pieces > 1):
                                keep_piece(kept, k, row, batch * dim, t + j - t0, h, save)
                            h = wp.cw_mul(vdecay(pdts[j] * a2), h) + (pdts[j] * pus[j]) * getv(Bt, bc + t + j)
                            y = wp.dot(getv(Ct, bc + t + j), h) + dd * pus[j]
                            if wp.static(gated):
                                y = y * pgates[j]
                            put(out, ix(pout, t + j), y)
                    t += prefetch
                continue
            dts = chunk_steps()
            if wp.static(not chunk_parallel):
                dts = load_chunk(delta, pdelta, t0, t1, db)
                if use_softplus != 0:
                    dts = map_softplus(dts)
                if wp.static(gated):
                    gates = map_silu(load_chunk(z, pz, t0, t1, zero))
            for t in range(t0, t1):
                dt = zero
                if wp.static(chunk_parallel and forward_pieces > 1):
                    keep_piece(kept, k, row, batch * dim, t - t0, h, save)
                if wp.static(chunk_parallel):
                    dt = step_dt(delta, pdelta, t, db, use_softplus)
                else:
                    dt = dts[t - t0]
                ut = get(u, ix(pu, t))
                h = wp.cw_mul(vdecay(dt * a2), h) + (dt * ut) * getv(Bt, bc + t)
                y = wp.dot(getv(Ct, bc + t), h) + dd * ut
                if wp.static(gated):
                    if wp.static(chunk_parallel):
                        zt = get(z, ix(pz, t))
                        y = y * silu1(zt)
                    else:
                        y = y * gates[t - t0]
                put(out, ix(pout, t), y)
        if item[3] == nchunks:
            last[row] = h

    @wp.func(inline=True)
    def chunk_pass_start(tid: int, batch: int, dim: int, length: int, group_size: int, groups: int, batch_major: int,
                         strides: wp.array(dtype=wp.vec3i)) -> tuple[wp.vec4i, wp.vec2i, wp.vec2i, wp.vec2i]:
        """-> (work item, u's place, delta's place, (row, its first row in Bt)) of a chunk pass's thread ``tid``."""
        item = work_item(tid, batch, dim, length, batch_major, 1)
        return (item, place(strides[U], item), place(strides[DELTA], item),
                offsets(item, dim, length, group_size, groups))

    @wp.func(inline=True)
    def state_step(h: vec, t: int, delta: wp.array(dtype=scalar), pdelta: wp.vec2i, db: scalar, use_softplus: int,
                   a2: vec, u: wp.array(dtype=scalar), pu: wp.vec2i, Bt: wp.array(dtype=vec), bc: int
                   ) -> tuple[vec, scalar]:
        """-> (the state after step ``t`` of the recurrence from ``h``, that step's dt); ``a2`` is A * log2(e)."""
        dt = step_dt(delta, pdelta, t, db, use_softplus)
        return wp.cw_mul(vdecay(dt * a2), h) + (dt * get(u, ix(pu, t))) * getv(Bt, bc + t), dt

    @wp.kernel(module="unique", module_options=options, cuda_max_registers=PASS_REGISTERS_CUDA)
    def chunk_ends(batch: int, dim: int, length: int, group_size: int, groups: int, batch_major: int,
                   use_softplus: int, u: wp.array(dtype=scalar), delta: wp.array(dtype=scalar),
                   A: wp.array(dtype=vec), Bt: wp.array(dtype=vec), bias: wp.array(dtype=scalar),
                   ends: wp.array(dtype=vec), dt_sums: wp.array(dtype=scalar), strides: wp.array(dtype=wp.vec3i)):
        """Parallel forward, pass 1: each (chunk, channel) runs its chunk from a zero state."""
        item, pu, pdelta, rows = chunk_pass_start(wp.tid(), batch, dim, length, group_size, groups, batch_major,
                                                  strides)
        row = rows[0]
        a2 = A[item[1]] * log2e
        nchunks = (length + CHUNK - 1) // CHUNK
        span = chunk_span(item, length)
        db = bias[item[1]]
        h = vec()
        total = zero
        for t in range(span[0], span[1]):
            h, dt = state_step(h, t, delta, pdelta, db, use_softplus, a2, u, pu, Bt, rows[1])
            total += dt
        ends[row * nchunks + item[2]] = h
        dt_sums[row * nchunks + item[2]] = total

    @wp.kernel(module="unique", module_options=options, cuda_max_registers=PASS_REGISTERS_CUDA)
    def piece_starts(batch: int, dim: int, length: int, group_size: int, groups: int, batch_major: int,
                     use_softplus: int, u: wp.array(dtype=scalar), delta: wp.array(dtype=scalar),
                     A: wp.array(dtype=vec), Bt: wp.array(dtype=vec), bias: wp.array(dtype=scalar),
                     starts: wp.array(dtype=vec), kept: wp.array(dtype=scalar), strides: wp.array(dtype=wp.vec3i)):
        """Backward under ``Plan.recompute_pieces``: each (chunk, channel) reruns its chunk from its saved start state
        as far as its last piece's start, keeping the state at every piece's start (``keep_piece``): what a piece
        plan's forward saves otherwise."""
        item, pu, pdelta, rows = chunk_pass_start(wp.tid(), batch, dim, length, group_size, groups, batch_major,
                                                  strides)
        row = rows[0]
        a2 = A[item[1]] * log2e
        nchunks = (length + CHUNK - 1) // CHUNK
        t0 = chunk_span(item, length)[0]
        npieces = (chunk_span(item, length)[1] - t0 + piece - 1) // piece  # the last may be cut short by L
        db = bias[item[1]]
        h = starts[row * nchunks + item[2]]
        for p in range(npieces):
            store_piece_state(kept, item[2] * pieces + p, row, batch * dim, h)
            if p < npieces - 1:
                for t in range(t0 + p * piece, t0 + (p + 1) * piece):  # rolled: unrolled, it spills at 64 registers
                    h, dt = state_step(h, t, delta, pdelta, db, use_softplus, a2, u, pu, Bt, rows[1])

    @wp.kernel(module="unique", module_options=options)
    def carry_states(dim: int, nchunks: int, reverse: int, A: wp.array(dtype=scalar),
                     local: wp.array(dtype=scalar), dt_sums: wp.array(dtype=scalar), initial: wp.array(dtype=scalar),
                     has_initial: int, carried: wp.array(dtype=scalar)):
        """Parallel pass 2, one thread per (channel row b * dim + d, state n): carried[k] is what enters chunk
        k, walking the chunks forwards (states) or backwards (reverse: dL/dh from the later steps). Scalar
        threads, n fastest: 16x the threads of a vector walk, and a half-warp reads a chunk's N-row at once."""
        tid = wp.tid()
        row = tid // n
        s = tid % n
        a = A[(row % dim) * n + s]
        h = zero
        if has_initial != 0:
            h = initial[tid]
        for i in range(nchunks):
            k = i
            if reverse != 0:
                k = nchunks - 1 - i
            at = (row * nchunks + k) * n + s
            carried[at] = h
            h = exp1(dt_sums[row * nchunks + k] * a) * h + local[at]

    @wp.kernel(module="unique", module_options=options, cuda_max_registers=PASS_REGISTERS_CUDA)
    def chunk_carries(batch: int, dim: int, length: int, group_size: int, groups: int, batch_major: int,
                      use_softplus: int, delta: wp.array(dtype=scalar), A: wp.array(dtype=vec),
                      Ct: wp.array(dtype=vec), z: wp.array(dtype=scalar), bias: wp.array(dtype=scalar),
                      dout: wp.array(dtype=scalar), carries: wp.array(dtype=vec), dt_sums: wp.array(dtype=scalar),
                      strides: wp.array(dtype=wp.vec3i)):
        """Parallel backward, pass 1: each (chunk, channel) runs the reverse recurrence of dL/dh over its
        chunk from a zero carry (it needs no states: dL/dh_t = exp(dt A) dL/dh_(t+1) + dy_t C_t)."""
        item = work_item(wp.tid(), batch, dim, length, batch_major, 1)
        pdelta = place(strides[DELTA], item)
        pz = place(strides[Z], item)
        pdout = place(strides[DOUT], item)
        rows = offsets(item, dim, length, group_size, groups)
        row = rows[0]
        bc = rows[1]
        a2 = A[item[1]] * log2e
        nchunks = (length + CHUNK - 1) // CHUNK
        span = chunk_span(item, length)
        t0 = span[0]
        t1 = span[1]
        db = bias[item[1]]
        carry = vec()
        total = zero
        for tr in range(t0, t1):
            t = t1 - 1 - (tr - t0)
            dy = get(dout, ix(pdout, t))
            if wp.static(gated):
                zt = get(z, ix(pz, t))
                dy = dy * silu1(zt)
            dt = step_dt(delta, pdelta, t, db, use_softplus)
            carry = wp.cw_mul(vdecay(dt * a2), carry + dy * getv(Ct, bc + t))
            total += dt
        carries[row * nchunks + item[2]] = carry
        dt_sums[row * nchunks + item[2]] = total

    @wp.kernel(module="unique", module_options=options)
    def scan_backward(offset: int, batch: int, dim: int, length: int, group_size: int, groups: int,
                      batch_major: int, use_softplus: int, has_dlast: int,
                      u: wp.array(dtype=scalar), delta: wp.array(dtype=scalar), A: wp.array(dtype=vec),
                      Bt: wp.array(dtype=vec), Ct: wp.array(dtype=vec), D: wp.array(dtype=scalar),
                      z: wp.array(dtype=scalar), bias: wp.array(dtype=scalar), states: wp.array(dtype=vec),
                      dout: wp.array(dtype=scalar), dlast: wp.array(dtype=vec),
                      du: wp.array(dtype=scalar), ddelta: wp.array(dtype=scalar), dz: wp.array(dtype=scalar),
                      dBt: wp.array(dtype=vec), dCt: wp.array(dtype=vec), dB_flat: wp.array(dtype=scalar),
                      dC_flat: wp.array(dtype=scalar), dA_rows: wp.array(dtype=vec),
                      dD_rows: wp.array(dtype=scalar), dbias_rows: wp.array(dtype=scalar),
                      strides: wp.array(dtype=wp.vec3i)):
        """Sequential backward: one thread per channel walks its chunks in reverse (``chunk_backward`` is the
        chunk-parallel one)."""
        item = work_item(wp.tid() + offset, batch, dim, length, batch_major, 0)
        pu = place(strides[U], item)
        pdelta = place(strides[DELTA], item)
        pz = place(strides[Z], item)
        pdout = place(strides[DOUT], item)
        pdu = place(strides[DU], item)
        pddelta = place(strides[DDELTA], item)
        pdz = place(strides[DZ], item)
        rows = offsets(item, dim, length, group_size, groups)
        row = rows[0]
        bc = rows[1]
        a = A[item[1]]
        dd = D[item[1]]
        db = bias[item[1]]
        nchunks = (length + CHUNK - 1) // CHUNK
        # carry = dL/dh_t arriving from step t + 1 (through exp(dt A)) or from the last state
        carry = vec()
        if has_dlast != 0:
            carry = dlast[row]
        dA_acc = vec()
        dD_acc = zero
        dbias_acc = zero
        starts = sub_states()
        hs = sub_rows()
        decays = sub_rows()
        dsps = chunk_steps()
        for i in range(CHUNK):
            dsps[i] = one
        gates = chunk_steps()
        dgates = chunk_steps()
        for kr in range(item[2], item[3]):
            k = item[3] - 1 - (kr - item[2])
            t0 = k * CHUNK
            t1 = wp.min(t0 + CHUNK, length)
            # pointwise factors of the chunk's steps
            dts = load_chunk(delta, pdelta, t0, t1, db)
            if use_softplus != 0:
                dsps = map_sigmoid(dts)
                dts = map_softplus(dts)
            if wp.static(gated):
                zs = load_chunk(z, pz, t0, t1, zero)
                gates = map_silu(zs)
                dgates = map_dsilu(zs)
            # pass 1: states at the sub-chunk starts, from the chunk's saved start state
            h = states[row * nchunks + k]
            for s in range(nsub):
                starts[s] = h
                if wp.static(nsub > 1):
                    for t in range(t0 + s * sub, wp.min(t0 + s * sub + sub, t1)):
                        dt = dts[t - t0]
                        h = wp.cw_mul(vexp(dt * a), h) + (dt * u[ix(pu, t)]) * Bt[bc + t]
            for sr in range(nsub):
                s0 = t0 + (nsub - 1 - sr) * sub
                s1 = wp.min(s0 + sub, t1)
                # pass 2: recompute this sub-chunk's states and decays
                h = starts[nsub - 1 - sr]
                for t in range(s0, s1):
                    dt = dts[t - t0]
                    decay = vexp(dt * a)
                    h = wp.cw_mul(decay, h) + (dt * u[ix(pu, t)]) * Bt[bc + t]
                    hs[t - s0] = h
                    decays[t - s0] = decay
                # pass 3: reverse recurrence
                for tr in range(s0, s1):
                    t = s1 - 1 - (tr - s0)
                    j = t - t0
                    h = hs[t - s0]
                    dt = dts[j]
                    ut = u[ix(pu, t)]
                    bt = Bt[bc + t]
                    ct = Ct[bc + t]
                    dy = dout[ix(pdout, t)]
                    if wp.static(gated):
                        dz[ix(pdz, t)] = dy * (wp.dot(ct, h) + dd * ut) * dgates[j]
                        dy = dy * gates[j]
                    g = carry + dy * ct
                    dtu = dt * ut
                    add_dC_dB(dCt, dBt, dC_flat, dB_flat, bc + t, dy * h, dtu * g, wp.tid(), 0)
                    gb = wp.dot(g, bt)
                    # exp(dt A) * h_{t-1} = h_t - dt u B_t: the decay term without h_{t-1}
                    ga = wp.cw_mul(g, h - dtu * bt)
                    dA_acc = dA_acc + dt * ga
                    ddx = (ut * gb + wp.dot(ga, a)) * dsps[j]
                    ddelta[ix(pddelta, t)] = ddx
                    dbias_acc += ddx
                    du[ix(pdu, t)] = dy * dd + dt * gb
                    dD_acc += dy * ut
                    carry = wp.cw_mul(decays[t - s0], g)
        dA_rows[row] = dA_acc
        dD_rows[row] = dD_acc
        dbias_rows[row] = dbias_acc

    @wp.kernel(module="unique", module_options=options, cuda_max_registers=backward_registers or None)
    def chunk_backward(batch: int, dim: int, length: int, group_size: int, groups: int, batch_major: int,
                       use_softplus: int, u: wp.array(dtype=scalar), delta: wp.array(dtype=scalar),
                       A: wp.array(dtype=pvec), Bt: wp.array(dtype=pvec), Ct: wp.array(dtype=pvec),
                       D: wp.array(dtype=scalar), z: wp.array(dtype=scalar), bias: wp.array(dtype=scalar),
                       states: saved_array, dout: wp.array(dtype=scalar), carries: wp.array(dtype=pvec),
                       du: wp.array(dtype=scalar), ddelta: wp.array(dtype=scalar), dz: wp.array(dtype=scalar),
                       dBt: wp.array(dtype=pvec), dCt: wp.array(dtype=pvec), dB_flat: wp.array(dtype=scalar),
                       dC_flat: wp.array(dtype=scalar), dA_rows: wp.array(dtype=pvec),
                       dD_rows: wp.array(dtype=scalar), dbias_rows: wp.array(dtype=scalar),
                       strides: wp.array(dtype=wp.vec3i)):
        """Parallel backward, pass 3: each (chunk, channel) walks its chunk in reverse from the carry entering
        it (``carries``, from ``carry_states``), one sub-chunk of ``sub`` steps at a time (``reverse_sub``: its
        ``sub`` states in registers). The sub-chunk's start state comes from one of three walks: recomputed from
        the chunk's saved start each time (quadratic in chunk / sub); kept from one forward pass over the chunk
        (``keep_starts``, thread-local memory; ``keep_every`` keeps one every that many sub-chunks and recomputes
        the rest); or, with ``piece``, from the state the forward saved at the piece's start, the piece's starts
        held in registers. With ``split`` 2, two adjacent threads share a (chunk, channel), each with half of the
        states (N-rows of A, B, C, states, carries and dA seen as two half rows): the sums over the states are
        completed with one shuffle, and the first of the two writes the per-step gradients."""
        tid = wp.tid()  # read once: on CUDA it divides the launch index by the launch bounds
        share = tid % split
        item = work_item(tid // split, batch, dim, length, batch_major, 1)
        pu = place(strides[U], item)
        pdelta = place(strides[DELTA], item)
        pz = place(strides[Z], item)
        pdout = place(strides[DOUT], item)
        pdu = place(strides[DU], item)
        pddelta = place(strides[DDELTA], item)
        pdz = place(strides[DZ], item)
        rows = offsets(item, dim, length, group_size, groups)
        row = rows[0]
        bc = rows[1] * split + share  # the thread's share of step 0's row in Bt / Ct
        a = A[item[1] * split + share]
        dd = D[item[1]]
        db = bias[item[1]]
        nchunks = (length + CHUNK - 1) // CHUNK
        at = row * nchunks + item[2]
        carry = carries[at * split + share]
        base = 0
        if wp.static(partials):  # the warp's slice: its place among the warps of the (batch, group)'s channels
            base = ((item[1] % group_size) * split // 32) * (batch * groups * length * n)
        dA_acc = pvec()
        dD_acc = zero
        dbias_acc = zero
        span = chunk_span(item, length)
        t0 = span[0]
        t1 = span[1]
        if wp.static(piece > 0):
            # piece by piece in reverse, from the state the forward saved at the piece's start: the piece's
            # sub-chunk starts are held in registers (written by the unrolled keep pass at constant rows, read by
            # the rolled reverse walk through selects), none in local memory
            npieces = (t1 - t0 + piece - 1) // piece  # a runtime trip count: this loop stays rolled
            channels = batch * dim
            for pr in range(npieces):
                p = npieces - 1 - pr
                p0 = t0 + p * piece
                h = pvec()
                if wp.static(pieces > 1):  # the thread's share of the piece's start state (``piece_state_at``)
                    first = piece_state_at(item[2] * pieces + p, share * pn, row, channels)
                    for j in range(wp.static(pn)):
                        h[j] = states[first + j * channels]
                else:  # piece = chunk: the chunk start states (batch, dim, chunks, N) as rows of shares
                    h = states[at * split + share]
                kept = piece_states()
                here = wp.min(piece_subs, (t1 - p0 + sub - 1) // sub)  # a runtime count: the reverse walk stays rolled
                for s in range(piece_subs):  # unrolled: constant rows (steps past the chunk's end are no-ops)
                    kept[s] = h
                    if s < piece_subs - 1:
                        h = advance_sub(h, p0 + s * sub, t1, delta, pdelta, u, pu, Bt, bc, a, db, use_softplus)
                for sr in range(here):
                    s = here - 1 - sr
                    carry, dA_acc, dD_acc, dbias_acc = reverse_sub(
                        p0 + s * sub, pick_row(kept, s), carry, dA_acc, dD_acc, dbias_acc, t1, share, tid, base, bc,
                        a, dd, db, use_softplus, u, pu, delta, pdelta, Bt, Ct, z, pz, dout, pdout, dz, pdz, du, pdu,
                        ddelta, pddelta, dBt, dCt, dB_flat, dC_flat)
        elif wp.static(keep_starts):
            # one pass over the chunk keeps a sub-chunk start every ``every`` sub-chunks (thread-local memory); the
            # reverse walk recomputes the ones between: (every - 1) / 2 sub-chunks of steps more a sub-chunk (none
            # at every = 1)
            spans = (t1 - t0 + every * sub - 1) // (every * sub)  # runtime trip counts: these loops stay rolled
            kept_starts = every_states()
            h = states[at * split + share]
            for g in range(spans):
                kept_starts[g] = h
                for j in range(every):
                    h = advance_sub(h, t0 + (g * every + j) * sub, t1, delta, pdelta, u, pu, Bt, bc, a, db,
                                    use_softplus)
            for gr in range(spans):
                g0 = t0 + (spans - 1 - gr) * every * sub
                for jr in range(every):
                    j = every - 1 - jr
                    h = kept_starts[spans - 1 - gr]
                    for q in range(j):
                        h = advance_sub(h, g0 + q * sub, t1, delta, pdelta, u, pu, Bt, bc, a, db, use_softplus)
                    carry, dA_acc, dD_acc, dbias_acc = reverse_sub(
                        g0 + j * sub, h, carry, dA_acc, dD_acc, dbias_acc, t1, share, tid, base, bc, a, dd, db,
                        use_softplus, u, pu, delta, pdelta, Bt, Ct, z, pz, dout, pdout, dz, pdz, du, pdu, ddelta,
                        pddelta, dBt, dCt, dB_flat, dC_flat)
        else:  # each sub-chunk's start recomputed from the chunk's saved start (quadratic in chunk / sub)
            subs = (t1 - t0 + sub - 1) // sub  # a runtime trip count: this loop stays rolled (code size, registers)
            for sr in range(subs):
                s0 = t0 + (subs - 1 - sr) * sub
                h = states[at * split + share]  # reloaded per sub-chunk (L1) rather than held in 16 registers
                for s in range(subs - 1 - sr):
                    h = advance_sub(h, t0 + s * sub, t1, delta, pdelta, u, pu, Bt, bc, a, db, use_softplus)
                carry, dA_acc, dD_acc, dbias_acc = reverse_sub(
                    s0, h, carry, dA_acc, dD_acc, dbias_acc, t1, share, tid, base, bc, a, dd, db, use_softplus, u, pu,
                    delta, pdelta, Bt, Ct, z, pz, dout, pdout, dz, pdz, du, pdu, ddelta, pddelta, dBt, dCt, dB_flat,
                    dC_flat)
        dA_rows[at * split + share] = dA_acc
        if share == 0:
            dD_rows[at] = dD_acc
            dbias_rows[at] = dbias_acc

    @wp.kernel(module="unique", module_options=options)
    def chunk_backward_states(batch: int, dim: int, length: int, group_size: int, groups: int, batch_major: int,
                              use_softplus: int, states_n: int, u: wp.array(dtype=scalar),
                              delta: wp.array(dtype=scalar), A: wp.array(dtype=scalar), Bt: wp.array(dtype=scalar),
                              Ct: wp.array(dtype=scalar), D: wp.array(dtype=scalar), z: wp.array(dtype=scalar),
                              bias: wp.array(dtype=scalar), states: wp.array(dtype=scalar),
                              dout: wp.array(dtype=scalar), carries: wp.array(dtype=scalar),
                              du: wp.array(dtype=scalar), ddelta: wp.array(dtype=scalar), dz: wp.array(dtype=scalar),
                              dB_flat: wp.array(dtype=scalar), dC_flat: wp.array(dtype=scalar),
                              dA_rows: wp.array(dtype=scalar), dD_rows: wp.array(dtype=scalar),
                              dbias_rows: wp.array(dtype=scalar), strides: wp.array(dtype=wp.vec3i)):
        """Parallel backward, pass 3, state by state: each (chunk, channel) loads its chunk's per-step factors
        once, then for every state n (a rolled loop over ``states_n``) recomputes that state's CHUNK scalar
        states from the chunk's saved start and runs its reverse recurrence, accumulating the sums over n
        that du, ddelta and dz need per step. The chunk's steps are unrolled, so every per-step row has a
        constant index and stays in registers; A, B, C, states, carries and dA are flat scalars."""
        item = work_item(wp.tid(), batch, dim, length, batch_major, 1)
        pu = place(strides[U], item)
        pdelta = place(strides[DELTA], item)
        pz = place(strides[Z], item)
        pdout = place(strides[DOUT], item)
        pdu = place(strides[DU], item)
        pddelta = place(strides[DDELTA], item)
        pdz = place(strides[DZ], item)
        rows = offsets(item, dim, length, group_size, groups)
        row = rows[0]
        bc = rows[1]
        d = item[1]
        dd = D[d]
        db = bias[d]
        nchunks = (length + CHUNK - 1) // CHUNK
        at = row * nchunks + item[2]
        span = chunk_span(item, length)
        t0 = span[0]
        t1 = span[1]
        dts = chunk_steps()
        dsps = chunk_steps()
        us = chunk_steps()
        dys = chunk_steps()
        gb = chunk_steps()
        gaa = chunk_steps()
        yc = chunk_steps()
        hs = chunk_steps()
        for i in range(CHUNK):
            dsps[i] = one
            if t0 + i < t1:
                t = t0 + i
                x = delta[ix(pdelta, t)] + db
                dts[i] = x
                if use_softplus != 0:
                    dts[i] = softplus1(x)
                    dsps[i] = sigmoid1(x)
                us[i] = u[ix(pu, t)]
                dy = dout[ix(pdout, t)]
                if wp.static(gated):
                    zt = z[ix(pz, t)]
                    dy = dy * silu1(zt)
                dys[i] = dy
        for s in range(states_n):
            a = A[d * states_n + s]
            h = states[at * states_n + s]
            for i in range(CHUNK):
                if t0 + i < t1:
                    h = exp1(dts[i] * a) * h + dts[i] * us[i] * Bt[(bc + t0 + i) * states_n + s]
                hs[i] = h
            carry = carries[at * states_n + s]
            dA_s = zero
            for ir in range(CHUNK):
                i = CHUNK - 1 - ir
                if t0 + i < t1:
                    t = t0 + i
                    b = Bt[(bc + t) * states_n + s]
                    c = Ct[(bc + t) * states_n + s]
                    h = hs[i]
                    yc[i] = yc[i] + c * h
                    g = carry + dys[i] * c
                    dtu = dts[i] * us[i]
                    if wp.static(tiled):
                        wp.tile_atomic_add(dC_flat, wp.tile_sum(wp.tile(dys[i] * h)), offset=(bc + t) * states_n + s)
                        wp.tile_atomic_add(dB_flat, wp.tile_sum(wp.tile(dtu * g)), offset=(bc + t) * states_n + s)
                    else:
                        wp.atomic_add(dC_flat, (bc + t) * states_n + s, dys[i] * h)
                        wp.atomic_add(dB_flat, (bc + t) * states_n + s, dtu * g)
                    gb[i] = gb[i] + g * b
                    ga = g * (h - dtu * b)
                    dA_s += dts[i] * ga
                    gaa[i] = gaa[i] + ga * a
                    carry = exp1(dts[i] * a) * g
            dA_rows[at * states_n + s] = dA_s
        dD_acc = zero
        dbias_acc = zero
        for i in range(CHUNK):
            if t0 + i < t1:
                t = t0 + i
                if wp.static(gated):
                    zt = z[ix(pz, t)]
                    dz[ix(pdz, t)] = dout[ix(pdout, t)] * (yc[i] + dd * us[i]) * dsilu1(zt)
                ddx = (us[i] * gb[i] + gaa[i]) * dsps[i]
                ddelta[ix(pddelta, t)] = ddx
                dbias_acc += ddx
                du[ix(pdu, t)] = dys[i] * dd + dts[i] * gb[i]
                dD_acc += dys[i] * us[i]
        dD_rows[at] = dD_acc
        dbias_rows[at] = dbias_acc

    return types.SimpleNamespace(forward=scan_forward, backward=scan_backward, chunk_backward=chunk_backward,
                                 chunk_backward_states=chunk_backward_states,
                                 chunk_ends=chunk_ends, piece_starts=piece_starts,
                                 carry_states=carry_states, chunk_carries=chunk_carries, vec=vec, pvec=pvec, split=split,
                                 partials=partials, pieces=pieces, forward_pieces=forward_pieces,
                                 block_dim=BLOCK if tiled else 0)


def _launch(kernel: Any, count: int, unit: int, inputs: list[Any], like: torch.Tensor, block_dim: int = 0) -> None:
    """Launch ``kernel`` over channels [0, count); its first input is the channel offset.

    On CPU the range is cut into shards of whole ``unit``-channel blocks run concurrently."""
    if count == 0:
        return
    shards = 1 if like.device.type == "cuda" else min(torch.get_num_threads(), count // unit)
    if shards <= 1:  # a replayed launch: ``wp.launch`` would pack all ~30 arguments anew (tens of us)
        warp_runtime.launch(kernel, count, [0, *inputs], like=like, block_dim=block_dim or None)
        return
    units = count // unit
    bounds = [unit * (units * i // shards) for i in range(shards + 1)]
    wc.launch_concurrently(kernel, [(hi - lo, [lo, *inputs]) for lo, hi in zip(bounds[:-1], bounds[1:])], like)


def _rows(t: torch.Tensor, vec: Any) -> Any:
    """A contiguous (..., N) tensor as a flat Warp array of ``vec``s (N-vectors, or N / split-vectors: a row's shares
    in turn)."""
    if t.is_contiguous():
        return warp_runtime.flat_array(t, vec)  # no torch view: host time of every launch's arrays
    flat = t.reshape(-1, t.shape[-1])
    if flat.stride(-1) != 1:  # torch calls size-1 dims contiguous whatever their stride (N = 1)
        flat = flat.as_strided(flat.shape, (flat.shape[-1], 1))
    return warp_runtime.kernel_array(flat, dtype=vec)


def _aligned(t: torch.Tensor) -> torch.Tensor:
    """``t``, copied if its data does not start on 16 bytes (CUDA ``getp`` loads rows as 16-byte vectors). A
    contiguous view can sit at any offset: at L = 1, B's transpose is B itself, which may be a slice."""
    return t.clone() if t.data_ptr() % 16 else t


def _flat(t: torch.Tensor) -> Any:
    return warp_runtime.flat_array(t) if t.is_contiguous() else warp_runtime.kernel_array(t.reshape(-1))


def _span(t: torch.Tensor) -> Any:
    """A flat Warp array over the storage ``t`` spans (any non-negative strides), indexed with ``t.stride()``."""
    return warp_runtime.span_array(t)


def _strides_table(like: torch.Tensor, tensors: dict[int, torch.Tensor | None]) -> Any:
    """The (8,) vec3i strides table of a launch: row ``slot`` = tensors[slot].stride() (u's where absent)."""
    rows = [like.stride()] * 8
    for slot, tensor in tensors.items():
        if tensor is not None:
            rows[slot] = tensor.stride()
    return _device_strides(tuple(rows), like.device)[1]


@functools.lru_cache(maxsize=64)
def _device_strides(rows: tuple[tuple[int, ...], ...], device: torch.device) -> tuple[torch.Tensor, Any]:
    """A strides table on ``device``, built once per layout (a host-to-device copy per launch would sync);
    the tensor is kept with its Warp view."""
    table = torch.tensor(rows, dtype=torch.int32).to(device)
    return table, warp_runtime.kernel_array(table, dtype=warp_runtime.warp().vec3i)


def _forward_output(u: torch.Tensor, delta: torch.Tensor, z: torch.Tensor | None) -> tuple[torch.Tensor, Any]:
    """The forward's output (laid out as u) and the strides table of its launches."""
    out = empty_like_layout(u)
    return out, _strides_table(u, {U: u, DELTA: delta, Z: z, OUT: out})


def _gradient_outputs(u: torch.Tensor, delta: torch.Tensor, z: torch.Tensor | None, grad_out: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Any]:
    """The backward's du, ddelta, dz (u where z is None; each laid out as its input) and the strides table of
    the launches that write them."""
    du, ddelta = empty_like_layout(u), empty_like_layout(delta)
    dz = empty_like_layout(z) if z is not None else u
    strides = _strides_table(u, {U: u, DELTA: delta, Z: z, DOUT: grad_out, DU: du, DDELTA: ddelta,
                                 DZ: dz if z is not None else None})
    return du, ddelta, dz, strides


def empty_like_layout(t: torch.Tensor) -> torch.Tensor:
    """An uninitialised (batch, dim, L) tensor laid out as ``t`` is: time-major (``stride(1) < stride(2)``,
    as a transposed (batch, L, dim) tensor) or contiguous."""
    if t.dim() == 3 and t.stride(1) < t.stride(2):
        return t.new_empty(t.shape[0], t.shape[2], t.shape[1]).transpose(1, 2)
    return torch.empty_like(t, memory_format=torch.contiguous_format)


class Saved(NamedTuple):
    """What ``forward`` keeps for ``backward``: the chunk start states (batch, dim, chunks, N; with ``Plan.piece`` but
    not ``recompute_pieces``, the piece start states, (batch, dim, chunks * chunk / piece, N), a view of
    element-major memory: ``_piece_states``), and B and C as the contiguous (batch, groups, L, N) rows the kernels
    read (copies made by the forward, or views of B and C given time-major), so that the backward copies neither
    again. Rows left out (None) are made from B and C anew."""

    states: torch.Tensor
    b_rows: torch.Tensor | None = None
    c_rows: torch.Tensor | None = None

    def rows(self, B: torch.Tensor, C: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B rows, C rows): the kept ones, else made from ``B`` / ``C``."""
        return (_transposed_rows(B) if self.b_rows is None else self.b_rows,
                _transposed_rows(C) if self.c_rows is None else self.c_rows)


def _piece_states(u: torch.Tensor, count: int, n: int) -> torch.Tensor:
    """Storage for the piece start states a ``Plan.piece`` forward saves: (batch, dim, count, N), a view of
    (count, N, batch, dim) memory, the kernels' layout (``piece_state_at``), in which each of a warp's stores and
    loads of them is contiguous."""
    batch, dim = u.shape[:2]
    return u.new_empty(count, n, batch, dim).permute(2, 3, 0, 1)


def _check_piece_states_fit(batch: int, dim: int, count: int, n: int) -> None:
    """The piece states are indexed element by element in int32 (``piece_state_at``): refuse what would overflow."""
    if batch * dim * count * n >= 2 ** 31:
        raise ValueError(f"plan: a piece plan would save {batch * dim * count * n:,} state elements for this call, "
                         f"more than int32 indexing reaches; use a plan with a longer piece or none")


def _piece_major(states: torch.Tensor) -> torch.Tensor:
    """(batch, dim, count, N) piece states as the (count, N, batch, dim) elements the kernels index (contiguous for
    the states ``_piece_states`` made; ``_flat`` copies any others)."""
    return states.permute(2, 3, 0, 1)


def _per_step(t: torch.Tensor | None, plan: Plan) -> torch.Tensor | None:
    """A per-step (batch, dim, L) input as the kernels take it: any strides under the chunk-parallel schedule,
    contiguous under the sequential one."""
    return t if t is None or plan.parallel else t.contiguous()


def _warp_slices(u: torch.Tensor, B: torch.Tensor, split: int) -> int:
    """Warps of 32 threads over one (batch, group)'s channels in ``chunk_backward`` (``split`` threads each)."""
    return (u.shape[1] // B.shape[1]) * split // 32


def _partials_fit(u: torch.Tensor, B: torch.Tensor, split: int) -> bool:
    """Whether the per-warp dB/dC slices of ``Plan.partials`` stay int32-indexable."""
    return _warp_slices(u, B, split) * u.shape[0] * B.shape[1] * u.shape[2] * B.shape[2] < 2 ** 31


def _schedule(u: torch.Tensor, A: torch.Tensor, B: torch.Tensor, z: torch.Tensor | None, delta_softplus: bool,
              plan: Plan) -> tuple[Any, list[int]]:
    """The kernels of a call and their size/flag arguments (what ``_common`` starts with)."""
    batch, dim, length = u.shape
    groups = B.shape[1]
    cuda = u.device.type == "cuda"
    n = A.shape[1]
    tiled = cuda and plan.block_reduce and (dim // groups) % BLOCK == 0
    shuffled = tiled and plan.shuffle and n <= 16 and n & (n - 1) == 0
    split = plan.split if plan.parallel and shuffled and n >= plan.split else 1
    partials = (plan.parallel and shuffled and plan.partials and not plan.by_state
                and _partials_fit(u, B, split))
    ks = _kernels(n, str(u.dtype).replace("torch.", ""), cuda, z is not None, tiled, plan.chunk, plan.sub,
                  cuda and plan.fast_math, plan.parallel, plan.parallel and plan.keep_starts,
                  plan.parallel and plan.by_state, plan.shuffle, split,
                  plan.prefetch if plan.parallel else 1, partials, plan.backward_registers if cuda else 0,
                  plan.piece if plan.parallel else 0, plan.keep_every if plan.parallel else 1,
                  plan.parallel and plan.recompute_pieces)
    # channels batch-major (a block is one (batch, group)) on the CPU and when tiled; else batch-fastest
    return ks, [batch, dim, length, dim // groups, groups, int(not cuda or tiled), int(delta_softplus)]


def _transposed_rows(x: torch.Tensor) -> torch.Tensor:
    """B or C (batch, groups, N, L) as contiguous, 16-byte aligned (batch, groups, L, N) rows."""
    return _aligned(x.transpose(-1, -2).contiguous())


def _common(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
            D: torch.Tensor | None, z: torch.Tensor | None, delta_bias: torch.Tensor | None,
            delta_softplus: bool, plan: Plan, rows: tuple[torch.Tensor, torch.Tensor] | None = None
            ) -> tuple[Any, list[int], list[Any], tuple[torch.Tensor, torch.Tensor]]:
    """Kernels, size/flag arguments and input arrays shared by the forward and backward launches, and B, C
    transposed to contiguous (batch, groups, L, N) rows (the tensors behind two of the arrays; ``rows`` where
    given)."""
    ks, sizes = _schedule(u, A, B, z, delta_softplus, plan)
    zeros = u.new_zeros(u.shape[1]) if D is None or delta_bias is None else None  # a launch saved when both given
    bt, ct = rows or (_transposed_rows(B), _transposed_rows(C))
    arrays = [_span(u), _span(delta), _rows(A, ks.vec), _rows(bt, ks.vec), _rows(ct, ks.vec),
              _flat(zeros if D is None else D), _span(u if z is None else z),
              _flat(zeros if delta_bias is None else delta_bias)]
    return ks, sizes, arrays, (bt, ct)


def _carry(ks: Any, u: torch.Tensor, A: torch.Tensor, local: torch.Tensor, dt_sums: torch.Tensor,
           initial: torch.Tensor | None, reverse: bool) -> torch.Tensor:
    """Parallel pass 2: (batch, dim, chunks, N) what enters every chunk, from the chunks' local results."""
    batch, dim, nchunks, _ = local.shape
    carried = torch.empty_like(local)
    local_flat = _flat(local)
    warp_runtime.launch(ks.carry_states, batch * dim * local.shape[-1],
                        [dim, nchunks, int(reverse), _flat(A), local_flat, _flat(dt_sums),
                         local_flat if initial is None else _flat(initial.contiguous()), int(initial is not None),
                         _flat(carried)], like=u)
    return carried


def forward(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
            D: torch.Tensor | None, z: torch.Tensor | None, delta_bias: torch.Tensor | None,
            delta_softplus: bool, save_for_backward: bool, plan: Plan | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, Saved | None]:
    """-> (out (batch, dim, L), last state (batch, dim, N), what ``backward`` takes back (``Saved``) or None).

    Inputs as in ``reference`` (float32 or float64, B/C 4-D). u, delta, z may have any strides: the
    chunk-parallel schedule (CUDA) reads them in place (time-major ones, i.e. transposed (batch, L, dim)
    tensors, coalesce) and lays the output out as u; the sequential one (CPU) makes them contiguous. ``plan``
    overrides the device's schedule (``Plan.for_device``); ``backward`` must be given the same."""
    batch, dim, length = u.shape
    n = A.shape[1]
    plan = plan or Plan.for_device(u.device)
    u, delta, z = (_per_step(t, plan) for t in (u, delta, z))
    nchunks = plan.chunks(length)
    channels = batch * dim
    if plan.parallel and channels * nchunks > 0:
        if save_for_backward and plan.pieces(length):  # before any launch; the backward's, too
            _check_piece_states_fit(batch, dim, plan.pieces(length), n)
        # the first launch (chunk_ends) goes out after only what it takes: the GPU idles until then
        ks, sizes = _schedule(u, A, B, z, delta_softplus, plan)
        zeros = u.new_zeros(dim) if D is None or delta_bias is None else None
        bt = _transposed_rows(B)
        head = [_span(u), _span(delta), _rows(A, ks.vec), _rows(bt, ks.vec)]
        bias_flat = _flat(zeros if delta_bias is None else delta_bias)
        ends = u.new_empty(batch, dim, nchunks, n)
        dt_sums = u.new_empty(batch, dim, nchunks)
        warp_runtime.launch(ks.chunk_ends, channels * nchunks,
                            [*sizes, *head, bias_flat, _rows(ends, ks.vec), _flat(dt_sums),
                             _strides_table(u, {U: u, DELTA: delta})], like=u)  # the rows chunk_ends reads
        out, strides = _forward_output(u, delta, z)
        ct = _transposed_rows(C)
        arrays = [*head, _rows(ct, ks.vec), _flat(zeros if D is None else D), _span(u if z is None else z),
                  bias_flat]
        last = u.new_zeros(batch, dim, n)
        states = _carry(ks, u, A, ends, dt_sums, None, reverse=False)
        keep_pieces = save_for_backward and ks.forward_pieces > 1
        kept = _piece_states(u, plan.pieces(length), n) if keep_pieces else states
        starts = _rows(states, ks.vec)
        _launch(ks.forward, channels * nchunks, dim // B.shape[1],
                [*sizes, int(keep_pieces), 1, *arrays, _span(out), _rows(last, ks.vec), starts,
                 _flat(_piece_major(kept)) if keep_pieces else starts, strides], u)
        states = kept
    else:
        ks, sizes, arrays, (bt, ct) = _common(u, delta, A, B, C, D, z, delta_bias, delta_softplus, plan)
        out, strides = _forward_output(u, delta, z)
        last = u.new_zeros(batch, dim, n)
        states = u.new_empty(batch, dim, nchunks if save_for_backward else 0, n)
        states_rows = _rows(states, ks.vec)
        _launch(ks.forward, channels, dim // B.shape[1],
                [*sizes, int(save_for_backward), 0, *arrays, _span(out), _rows(last, ks.vec), states_rows, states_rows,
                 strides], u)
    return out, last, Saved(states, bt, ct) if save_for_backward else None


def _gradient_sums(u: torch.Tensor, B: torch.Tensor, n: int, ks: Any, rows: int, parallel: bool
                   ) -> tuple[torch.Tensor, ...]:
    """The backward's summed outputs: dB, dC as (batch, groups, L, N) rows, zeroed (the kernels add into them), or
    per-warp slices of them where the chunk-parallel launch stores partials (nothing to zero); and dA (batch, dim,
    rows, N), dD, ddelta_bias (batch, dim, rows) per chunk row, uninitialised (every kernel stores each of their
    entries once: no fill launches)."""
    batch, dim, length = u.shape
    groups = B.shape[1]
    if ks.partials and parallel:
        dBt, dCt = (u.new_empty(_warp_slices(u, B, ks.split), batch, groups, length, n) for _ in range(2))
    else:
        dBt, dCt = (u.new_zeros(batch, groups, length, n) for _ in range(2))
    return dBt, dCt, u.new_empty(batch, dim, rows, n), u.new_empty(batch, dim, rows), u.new_empty(batch, dim, rows)


def _laid_out_as(rows: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A (batch, groups, N, L) gradient from its (batch, groups, L, N) ``rows``, laid out as ``like`` (B or C): the
    rows' transposed view where ``like`` is time-major (as the model's B and C are), else a contiguous copy."""
    grad = rows.transpose(-1, -2)
    return grad if like.transpose(-1, -2).is_contiguous() else grad.contiguous()


def backward(grad_out: torch.Tensor, grad_last: torch.Tensor | None, u: torch.Tensor, delta: torch.Tensor,
             A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor | None, z: torch.Tensor | None,
             delta_bias: torch.Tensor | None, delta_softplus: bool, saved: Sequence[torch.Tensor] | None,
             plan: Plan | None = None) -> tuple[torch.Tensor | None, ...]:
    """-> (du, ddelta, dA, dB, dC, dD, dz, ddelta_bias), None where the input is None.

    ``saved``: ``forward``'s ``Saved`` (or its tensors, or the states alone; same ``plan``), None to recompute it;
    ``grad_last``: gradient of the last state, or None."""
    batch, dim, length = u.shape
    groups, n = B.shape[1], A.shape[1]
    plan = plan or Plan.for_device(u.device)
    if not plan.parallel:
        u, delta, z, grad_out = (_per_step(t, plan) for t in (u, delta, z, grad_out))
    if saved is None:
        saved = forward(u, delta, A, B, C, D, z, delta_bias, delta_softplus, True, plan)[2]
    else:  # a bare states tensor (what forward returned before ``Saved``) is the states alone, not a sequence of rows
        saved = Saved(saved) if isinstance(saved, torch.Tensor) else Saved(*saved)
    states, (bt, ct) = saved.states, saved.rows(B, C)
    if states.shape[2] != plan.saved_states(length):  # a forward under another plan (``use_plan``): rows misread
        raise ValueError(f"saved: {states.shape[2]} saved states a channel, but this backward's plan reads "
                         f"{plan.saved_states(length)}: run the forward and the backward under the same plan")
    nchunks = plan.chunks(length)
    channels = batch * dim
    parallel_launch = plan.parallel and channels * nchunks > 0
    if parallel_launch:
        # the first launch (chunk_carries) goes out after only what it takes: the GPU idles until then
        ks, sizes = _schedule(u, A, B, z, delta_softplus, plan)
        zeros = u.new_zeros(dim) if D is None or delta_bias is None else None
        read_strides = _strides_table(u, {DELTA: delta, Z: z, DOUT: grad_out})  # the rows chunk_carries reads
        local = u.new_empty(batch, dim, nchunks, n)
        dt_sums = u.new_empty(batch, dim, nchunks)
        dout = _span(grad_out)
        delta_span, z_span = _span(delta), _span(u if z is None else z)
        a_rows, ct_rows = _rows(A, ks.vec), _rows(ct, ks.vec)
        bias_flat = _flat(zeros if delta_bias is None else delta_bias)
        warp_runtime.launch(ks.chunk_carries, channels * nchunks,
                            [*sizes, delta_span, a_rows, ct_rows, z_span, bias_flat, dout, _rows(local, ks.vec),
                             _flat(dt_sums), read_strides], like=u)
        # the host work below runs while chunk_carries does; only the arrays the chunk-parallel kernels take
        du, ddelta, dz, strides = _gradient_outputs(u, delta, z, grad_out)
        arrays = [_span(u), delta_span, a_rows, _rows(bt, ks.vec), ct_rows, _flat(zeros if D is None else D),
                  z_span, bias_flat]
        dBt, dCt, dA_rows, dD_rows, dbias_rows = _gradient_sums(u, B, n, ks, nchunks, True)
        spans = [_span(du), _span(ddelta), _span(dz)]
        sums = [_flat(dBt), _flat(dCt), _flat(dD_rows), _flat(dbias_rows)]
        carries = _carry(ks, u, A, local, dt_sums, grad_last, reverse=True)
        if plan.by_state:
            flat = [_flat(t) for t in (A, bt, ct)]
            warp_runtime.launch(ks.chunk_backward_states, channels * nchunks,
                                [*sizes, n, arrays[0], arrays[1], *flat, arrays[5], arrays[6], arrays[7], _flat(states),
                                 dout, _flat(carries), *spans, *sums[:2], _flat(dA_rows), *sums[2:], strides],
                                like=u, block_dim=ks.block_dim or None)
        else:
            split = ks.split

            def shares(t: torch.Tensor) -> Any:  # N-rows as ``split`` rows of N / split states
                return _rows(t if t.is_contiguous() else t.reshape(*t.shape[:-1], split, n // split), ks.pvec)

            if ks.pieces > 1 and ks.forward_pieces == 1:  # recompute_pieces: this backward's piece states
                pieces = _piece_states(u, plan.pieces(length), n)
                warp_runtime.launch(ks.piece_starts, channels * nchunks,
                                    [*sizes, arrays[0], delta_span, a_rows, arrays[3], bias_flat, _rows(states, ks.vec),
                                     _flat(_piece_major(pieces)), read_strides], like=u)
                states = pieces
            saved_states = _flat(_piece_major(states)) if ks.pieces > 1 else shares(states)
            warp_runtime.launch(ks.chunk_backward, channels * nchunks * split,
                                [*sizes, arrays[0], arrays[1], shares(A), shares(bt), shares(ct), *arrays[5:],
                                 saved_states, dout, shares(carries), *spans, shares(dBt), shares(dCt), *sums[:2],
                                 shares(dA_rows), *sums[2:], strides],
                                like=u, block_dim=ks.block_dim or None)
            if ks.partials:
                dBt, dCt = dBt.sum(0), dCt.sum(0)
    else:
        ks, sizes, arrays, _ = _common(u, delta, A, B, C, D, z, delta_bias, delta_softplus, plan, (bt, ct))
        du, ddelta, dz, strides = _gradient_outputs(u, delta, z, grad_out)
        dBt, dCt, dA_rows, dD_rows, dbias_rows = _gradient_sums(u, B, n, ks, 1, False)
        outputs = [_span(du), _span(ddelta), _span(dz), _rows(dBt, ks.vec), _rows(dCt, ks.vec), _flat(dBt),
                   _flat(dCt), _rows(dA_rows, ks.vec), _flat(dD_rows), _flat(dbias_rows)]
        dlast = grad_last.contiguous() if grad_last is not None else u.new_zeros(1, n)
        _launch(ks.backward, channels, dim // groups,
                [*sizes, int(grad_last is not None), *arrays, _rows(states, ks.vec), _span(grad_out),
                 _rows(dlast, ks.vec), *outputs, strides], u, ks.block_dim)
    return (du, ddelta, dA_rows.sum((0, 2)), _laid_out_as(dBt, B), _laid_out_as(dCt, C),
            dD_rows.sum((0, 2)) if D is not None else None, dz if z is not None else None,
            dbias_rows.sum((0, 2)) if delta_bias is not None else None)
