"""Benchmark selective_scan_fn per backend: forward, forward+backward and backward medians after warm-up.

    python bench/bench_selective_scan.py                         # CPU, (8, 256, 512, 16)
    python bench/bench_selective_scan.py --device cuda --shape 37 256 4096 16
    python bench/bench_selective_scan.py --device cuda --shape 37 256 4096 16 --warp-plans 16x4 32x8 seq

Inputs as in the Mamba mixer: z, D, delta_bias, delta_softplus, one group of B/C, float32. GB/s counts the
bytes a pass must move at least (forward: read u, delta, z, B, C, write y; backward: read u, delta, z, dy,
B, C, write du, ddelta, dz, dB, dC). ``--warp-plans`` also times the Warp kernels alone under other
schedules (``CHUNKxSUB`` chunk-parallel, ``seq`` one thread per channel; suffixes ``f``: CUDA fast math, ``a``: dB/dC
by plain atomics instead of block sums, ``s``: the backward keeps the sub-chunk start states, ``b``: the
backward loops over the states outside the chunk's steps).
``--layout time-major`` hands u, delta, z and the output gradient over as transposed (batch, L, dim) tensors,
as the mixer does (the Warp CUDA kernels read them in place, coalesced); ``contiguous`` as (batch, dim, L).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from unilion.autograd.selective_scan import selective_scan_fn


def per_step(x: torch.Tensor, layout: str) -> torch.Tensor:
    """(batch, dim, L) ``x`` in ``layout``: contiguous, or time-major (a transposed (batch, L, dim) tensor)."""
    return x.transpose(1, 2).contiguous().transpose(1, 2) if layout == "time-major" else x.contiguous()


def make_inputs(batch: int, dim: int, length: int, n: int, device: str, dtype: torch.dtype,
                requires_grad: bool, layout: str = "contiguous") -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)

    def rand(*shape: int, scale: float = 1.0, shift: float = 0.0) -> torch.Tensor:
        t = (torch.randn(*shape, generator=g) * scale + shift).to(device=device, dtype=dtype)
        if len(shape) == 3 and shape[1] == dim:
            t = per_step(t, layout)
        return t.requires_grad_(requires_grad)

    u = rand(batch, dim, length)
    delta = rand(batch, dim, length, scale=0.5, shift=-1.0)
    A = (-torch.arange(1, n + 1, dtype=dtype).repeat(dim, 1)).to(device).requires_grad_(requires_grad)
    B = rand(batch, n, length)
    C = rand(batch, n, length)
    D = rand(dim)
    z = rand(batch, dim, length)
    delta_bias = rand(dim, scale=0.1)
    return [u, delta, A, B, C, D, z, delta_bias]


def time_ms(fn: Callable[[], None], device: str) -> float:
    """Wall time of one call of ``fn`` in ms (CUDA events on the GPU)."""
    if device == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        return start.elapsed_time(end)
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def cases(backend: str, shape: list[int], device: str, dtype: torch.dtype, layout: str = "contiguous",
          engine_threads: bool = True) -> dict[str, Callable[[], None]]:
    """The timed calls of one backend: forward (no grad), forward + backward, backward alone. ``engine_threads``
    False: the backward under ``set_multithreading_enabled(False)`` (the engine on the calling thread, no hand-off
    to its CUDA device thread)."""
    batch, dim, length, n = shape
    plain = make_inputs(batch, dim, length, n, device, dtype, False, layout)
    leaves = make_inputs(batch, dim, length, n, device, dtype, True, layout)
    grad = per_step(torch.randn(batch, dim, length, device=device, dtype=dtype), layout)
    kept = selective_scan_fn(*leaves, delta_softplus=True, backend=backend)

    def fwd() -> None:
        with torch.no_grad():
            selective_scan_fn(*plain, delta_softplus=True, backend=backend)

    def fwd_bwd() -> None:
        out = selective_scan_fn(*leaves, delta_softplus=True, backend=backend)
        with torch.autograd.set_multithreading_enabled(engine_threads):
            torch.autograd.grad(out, leaves, grad)

    def bwd() -> None:
        with torch.autograd.set_multithreading_enabled(engine_threads):
            torch.autograd.grad(kept, leaves, grad, retain_graph=True)

    return {"forward": fwd, "fwd+bwd": fwd_bwd, "backward": bwd}


def api_plan_calls(plans: list[str], shape: list[int], device: str, dtype: torch.dtype, layout: str,
                   caller_thread: bool) -> dict[str, dict[str, Callable[[], None]]]:
    """The Warp backend's API calls (``cases``) under other default plans (``warp.use_plan``): rows
    ``api[PLAN]``, and ``api@caller[PLAN]`` with the engine on the calling thread."""
    from unilion.kernels.selective_scan import warp as warp_scan

    calls: dict[str, dict[str, Callable[[], None]]] = {}
    for name in plans:
        plan = parse_plan(name)
        for label, engine_threads in (("api", True), ("api@caller", False))[:2 if caller_thread else 1]:
            with warp_scan.use_plan(plan):  # the kept forward of the backward row runs under it too
                by_phase = cases("warp", shape, device, dtype, layout, engine_threads)

            def under(fn: Callable[[], None], plan: Any = plan) -> Callable[[], None]:
                def call() -> None:
                    with warp_scan.use_plan(plan):
                        fn()
                return call

            calls[f"{label}[{name}]"] = {phase: under(fn) for phase, fn in by_phase.items()}
    return calls


def min_bytes(shape: list[int], itemsize: int) -> dict[str, int]:
    """Bytes each pass must move at least, per phase."""
    batch, dim, length, n = shape
    rows, bc = batch * dim * length, batch * n * length
    fwd, bwd = (4 * rows + 2 * bc) * itemsize, (7 * rows + 4 * bc) * itemsize
    return {"forward": fwd, "fwd+bwd": fwd + bwd, "backward": bwd}


def parse_plan(name: str) -> Any:
    """A Warp ``Plan`` from its bench name (``Plan.from_name``)."""
    from unilion.kernels.selective_scan import warp as warp_scan

    return warp_scan.Plan.from_name(name)


def warp_plan_calls(plans: list[str], shape: list[int], device: str, dtype: torch.dtype, layout: str = "contiguous"
                    ) -> dict[str, dict[str, Callable[[], None]]]:
    """Kernel-level calls of the Warp scan (float32/float64 only) under explicit schedules."""
    from unilion.kernels.selective_scan import warp as warp_scan

    if plans and dtype not in (torch.float32, torch.float64):
        raise ValueError(f"--warp-plans: the kernel-level calls take float32 or float64 (the API casts half types "
                         f"before its kernels), got {dtype}")
    batch, dim, length, n = shape
    u, delta, A, B, C, D, z, bias = make_inputs(batch, dim, length, n, device, dtype, False, layout)
    args = (u, delta, A, B.unsqueeze(1).contiguous(), C.unsqueeze(1).contiguous(), D, z, bias, True)
    grad = per_step(torch.randn(u.shape, device=device, dtype=dtype), layout)
    calls: dict[str, dict[str, Callable[[], None]]] = {}
    first = None
    for name in plans:
        plan = parse_plan(name)
        out, _, saved = warp_scan.forward(*args, True, plan)
        grads = warp_scan.backward(grad, None, *args, saved, plan)
        if first is None:
            first = (name, out, grads)
        else:  # agreement with the first plan: max |difference| / max |value|, output and every gradient
            errors = [float((x - y).abs().max() / y.abs().max().clamp(min=1e-30))
                      for x, y in zip((out, *grads), (first[1], *first[2])) if x is not None]
            print(f"warp[{name}] vs warp[{first[0]}]: max relative difference {max(errors):.2e}", flush=True)
        calls[f"warp[{name}]"] = {
            "forward": functools.partial(warp_scan.forward, *args, False, plan),
            "fwd+bwd": lambda plan=plan: warp_scan.backward(grad, None, *args,
                                                           warp_scan.forward(*args, True, plan)[2], plan),
            "backward": functools.partial(warp_scan.backward, grad, None, *args, saved, plan),
        }
    return calls


def kernel_breakdown(calls: dict[str, dict[str, Callable[[], None]]], device: str, repeat: int = 5) -> None:
    """Print each Warp scan kernel's median time (ms) inside one fwd+bwd of every ``warp[...]`` plan."""
    from unilion.kernels.selective_scan import warp as warp_scan

    spans: dict[str, list[float]] = {}
    real_launch, real_runtime_launch = warp_scan._launch, warp_scan.warp_runtime.launch

    def timed(real: Callable[..., None]) -> Callable[..., None]:
        def call(kernel, *args, **kwargs) -> None:
            name = getattr(getattr(kernel, "func", None), "__name__", str(kernel))
            spans.setdefault(name, []).append(time_ms(lambda: real(kernel, *args, **kwargs), device))
        return call

    for label, by_phase in calls.items():
        if not label.startswith("warp["):
            continue
        spans.clear()
        warp_scan._launch, warp_scan.warp_runtime.launch = timed(real_launch), timed(real_runtime_launch)
        try:
            for _ in range(repeat):
                by_phase["fwd+bwd"]()
        finally:
            warp_scan._launch, warp_scan.warp_runtime.launch = real_launch, real_runtime_launch
        parts = ", ".join(f"{name} {statistics.median(ms):.3f} ms x{len(ms) // repeat}" for name, ms in spans.items())
        print(f"{label} kernels (fwd+bwd): {parts}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shape", type=int, nargs=4, default=[8, 256, 512, 16], metavar=("BATCH", "DIM", "L", "N"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backends", nargs="+", default=["warp", "taichi", "reference"])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16", "float64"])
    parser.add_argument("--kernel-times", action="store_true", help="per-kernel times of the --warp-plans")
    parser.add_argument("--layout", default="contiguous", choices=["contiguous", "time-major"],
                        help="of u, delta, z and the output gradient")
    parser.add_argument("--caller-thread", action="store_true",
                        help="also time each backend's backward with the autograd engine on the calling thread "
                             "(rows 'BACKEND@caller'; set_multithreading_enabled(False))")
    parser.add_argument("--warp-plans", nargs="*", default=[], metavar="CHUNKxSUB[flags][eN][mN][kN][gN]|seq",
                        help="Warp schedules timed alone, named as Plan.from_name reads them (f fast math, a plain "
                             "atomics, s kept starts, b by state, w shuffles, p / q two / four threads per (chunk, "
                             "channel), r partials; eN prefetch, mN register cap, kN piece, gN keep_every)")
    parser.add_argument("--api-plans", nargs="*", default=[], metavar="PLAN",
                        help="also time the Warp backend's API under these default plans (rows api[PLAN], and "
                             "api@caller[PLAN] with --caller-thread)")
    args = parser.parse_args()
    dtype = getattr(torch, args.dtype)
    batch, dim, length, n = args.shape
    print(f"selective_scan {args.device} batch={batch} dim={dim} L={length} N={n} {args.dtype} "
          f"(z, D, delta_bias, softplus) {args.layout}; torch threads={torch.get_num_threads()}")
    calls = {backend: cases(backend, args.shape, args.device, dtype, args.layout) for backend in args.backends}
    if args.caller_thread:
        calls.update({f"{backend}@caller": cases(backend, args.shape, args.device, dtype, args.layout, False)
                      for backend in args.backends})
    calls.update(warp_plan_calls(args.warp_plans, args.shape, args.device, dtype, args.layout))
    calls.update(api_plan_calls(args.api_plans, args.shape, args.device, dtype, args.layout, args.caller_thread))
    sync = torch.cuda.synchronize if args.device == "cuda" else (lambda: None)
    for _ in range(args.warmup):
        for by_phase in calls.values():
            for fn in by_phase.values():
                fn()
    sync()
    # round-robin over backends and phases, so that all see the same load on a shared machine
    times: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.repeat):
        for backend, by_phase in calls.items():
            for phase, fn in by_phase.items():
                times.setdefault((backend, phase), []).append(time_ms(fn, args.device))
    phases = ["forward", "fwd+bwd", "backward"]
    moved = min_bytes(args.shape, torch.finfo(dtype).bits // 8)
    width = max(14, *(len(label) + 1 for label in calls))
    print(f"{'backend':<{width}}" + "".join(f"{p + ' ms median / min (GB/s)':>36}" for p in phases))
    for backend in calls:
        row = ""
        for p in phases:
            med = statistics.median(times[backend, p])
            row += f"{med:>19.3f} / {min(times[backend, p]):>7.3f} ({moved[p] / med / 1e6:>5.0f})"
        print(f"{backend:<{width}}{row}")
    if args.kernel_times:
        kernel_breakdown(calls, args.device)


if __name__ == "__main__":
    main()
