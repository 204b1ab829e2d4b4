"""Quick agreement check of the selective scan's default Warp schedule against the reference backend on one
device: output, last state and every gradient, over a few shapes (a short sequence, a tail past the last full
chunk, time-major and contiguous layouts, grouped B/C, with and without z). Seconds on a GPU; the test suite
(tests/test_selective_scan.py) is the full check. ``--plans`` also checks kernel-level schedules (names as
``bench_selective_scan.parse_plan`` reads them), to tell which code path a failure is in. Exits 1 when a
relative difference exceeds the tolerance.

    python bench/scan_check.py --device cuda
    python bench/scan_check.py --device cuda --plans 64x2 64x2fs 64x2fsw 64x2fswp 64x2fswpe8m128
"""

from __future__ import annotations

import argparse
import sys

import torch

from bench_selective_scan import parse_plan, per_step
from unilion.autograd.selective_scan import selective_scan_fn
from unilion.kernels.selective_scan import warp as warp_scan

# (batch, dim, L, N, groups, gated, layout)
CASES = [(2, 64, 7, 16, 1, True, "contiguous"), (2, 64, 130, 16, 1, True, "time-major"),
         (3, 128, 300, 16, 2, False, "time-major"), (2, 96, 70, 8, 2, True, "time-major"), (1, 32, 200, 4, 1, True, "contiguous")]


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (float64)."""
    return float((a.detach().double() - b.detach().double()).abs().max() / b.detach().double().abs().max().clamp_min(1e-30))


def check(case: tuple, device: str, plans: list[str]) -> dict[str, float]:
    """Largest relative difference of one case against the reference backend, per warp call: "API" (the default
    schedule through ``selective_scan_fn``) and each kernel-level plan. The reference runs once."""
    batch, dim, length, n, groups, gated, layout = case
    g = torch.Generator().manual_seed(length)

    def rand(*shape: int, scale: float = 1.0, shift: float = 0.0) -> torch.Tensor:
        return (torch.randn(*shape, generator=g) * scale + shift).to(device)

    inputs = {"u": per_step(rand(batch, dim, length), layout),
              "delta": per_step(rand(batch, dim, length, scale=0.5, shift=-1.0), layout),
              "A": -torch.rand(dim, n, generator=g).to(device) * n - 0.5,
              "B": rand(batch, groups, n, length), "C": rand(batch, groups, n, length), "D": rand(dim),
              "z": per_step(rand(batch, dim, length), layout) if gated else None, "delta_bias": rand(dim, scale=0.1)}
    dy = rand(batch, dim, length)
    dlast = rand(batch, dim, n)

    def through_api(backend: str) -> list[torch.Tensor]:
        leaves = {k: v.detach().clone().requires_grad_(True) if v is not None else None for k, v in inputs.items()}
        out, last = selective_scan_fn(*leaves.values(), delta_softplus=True, return_last_state=True, backend=backend)
        grads = torch.autograd.grad((out * dy).sum() + (last * dlast).sum(),
                                    [v for v in leaves.values() if v is not None])
        return [out, last, *grads]

    def at_kernel_level(plan: str) -> list[torch.Tensor]:  # B, C 4-D contiguous, no autograd; the API's order
        schedule = parse_plan(plan)
        args = [inputs[k] for k in ("u", "delta", "A")] + [inputs["B"].contiguous(), inputs["C"].contiguous()]
        args += [inputs["D"], inputs["z"], inputs["delta_bias"], True]
        out, last, saved = warp_scan.forward(*args, True, schedule)
        grads = warp_scan.backward(dy, dlast, *args, saved, schedule)
        return [out, last, *(g for g in grads if g is not None)]

    want = through_api("reference")
    got = {"API": through_api("warp"), **{plan: at_kernel_level(plan) for plan in plans}}
    return {name: max(relative(a, b) for a, b in zip(results, want)) for name, results in got.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--tolerance", type=float, default=1e-5)
    parser.add_argument("--plans", nargs="*", default=[], metavar="CHUNKxSUB[flags][eN][mN]",
                        help="kernel-level Warp schedules to check besides the API's default")
    args = parser.parse_args()
    worst = 0.0
    for case in CASES:
        for name, error in check(case, args.device, args.plans).items():
            worst = max(worst, error)
            print(f"{name} {case}: max relative difference {error:.2e}", flush=True)
    print(f"{'ok' if worst <= args.tolerance else 'FAILED'}: worst {worst:.2e} (tolerance {args.tolerance:.0e})")
    sys.exit(0 if worst <= args.tolerance else 1)


if __name__ == "__main__":
    main()
