"""Benchmark selective_scan_fn per backend: forward, forward+backward and backward medians after warm-up.

    python bench/bench_selective_scan.py                         # CPU, (8, 256, 512, 16)
    python bench/bench_selective_scan.py --device cuda --shape 37 256 4096 16

Inputs as in the Mamba mixer: z, D, delta_bias, delta_softplus, one group of B/C, float32.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from unilion.autograd.selective_scan import selective_scan_fn


def make_inputs(batch: int, dim: int, length: int, n: int, device: str, dtype: torch.dtype,
                requires_grad: bool) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(0)

    def rand(*shape: int, scale: float = 1.0, shift: float = 0.0) -> torch.Tensor:
        t = (torch.randn(*shape, generator=g) * scale + shift).to(device=device, dtype=dtype)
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


def median_ms(fn: Callable[[], None], repeat: int, warmup: int, device: str) -> tuple[float, float]:
    """(median, min) wall time of ``fn`` in ms."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeat):
        if device == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shape", type=int, nargs=4, default=[8, 256, 512, 16], metavar=("BATCH", "DIM", "L", "N"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backends", nargs="+", default=["warp", "taichi", "reference"])
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--reference-repeat", type=int, default=3, help="repeats for the (slow) reference")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16", "float64"])
    args = parser.parse_args()
    dtype = getattr(torch, args.dtype)
    batch, dim, length, n = args.shape
    print(f"selective_scan {args.device} batch={batch} dim={dim} L={length} N={n} {args.dtype} "
          f"(z, D, delta_bias, softplus); torch threads={torch.get_num_threads()}")
    print(f"{'backend':<10} {'forward ms (median / min)':>26} {'fwd+bwd ms (median / min)':>26} "
          f"{'backward ms (median / min)':>26}")
    for backend in args.backends:
        repeat = args.reference_repeat if backend == "reference" else args.repeat
        warmup = 1 if backend == "reference" else args.warmup
        plain = make_inputs(batch, dim, length, n, args.device, dtype, False)
        leaves = make_inputs(batch, dim, length, n, args.device, dtype, True)

        def fwd() -> None:
            with torch.no_grad():
                selective_scan_fn(*plain, delta_softplus=True, backend=backend)

        grad = torch.randn(batch, dim, length, device=args.device, dtype=dtype)

        def fwd_bwd() -> None:
            out = selective_scan_fn(*leaves, delta_softplus=True, backend=backend)
            torch.autograd.grad(out, leaves, grad)

        kept = selective_scan_fn(*leaves, delta_softplus=True, backend=backend)

        def bwd() -> None:
            torch.autograd.grad(kept, leaves, grad, retain_graph=True)

        f_med, f_min = median_ms(fwd, repeat, warmup, args.device)
        fb_med, fb_min = median_ms(fwd_bwd, repeat, warmup, args.device)
        b_med, b_min = median_ms(bwd, repeat, warmup, args.device)
        print(f"{backend:<10} {f_med:>15.2f} / {f_min:>8.2f} {fb_med:>15.2f} / {fb_min:>8.2f} "
              f"{b_med:>15.2f} / {b_min:>8.2f}", flush=True)


if __name__ == "__main__":
    main()
