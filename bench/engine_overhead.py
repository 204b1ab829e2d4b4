"""What the autograd engine costs on its own, on this machine's host: a trivial Function (its backward returns
``empty_like`` of each input), called three ways per row, median / min us of ``--calls`` calls over ``--rounds``
rounds, each call synchronised:

- ``autograd.grad``: the engine (on CUDA it runs the node on its device thread);
- ``grad, caller thread``: the same under ``set_multithreading_enabled(False)`` (no hand-off);
- ``node.apply``: the Function's backward without the engine.

Also split, for ``autograd.grad``: from the call to the backward's entry ("to node"), and from the backward's
return to the call's return ("after node"). Rows: 1 and 8 inputs, with ``sys.setswitchinterval`` at Python's
default (5 ms) and at 1 us (if a lower interval changes the hand-off, another Python thread holds the GIL).

    python bench/engine_overhead.py [--device cuda] [--calls 400] [--rounds 5]

The scan's and the lift's backward pay this on top of their own host time (bench/RESULTS.md).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable

import torch

_marks: dict[str, float] = {}


class Trivial(torch.autograd.Function):
    """Saves its inputs; the backward stamps its entry and exit and returns an empty gradient per input."""

    @staticmethod
    def forward(ctx, *xs: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(*xs)
        ctx.set_materialize_grads(False)
        return xs[0] * 1.0

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, ...]:
        _marks["entry"] = time.perf_counter()
        grads = tuple(torch.empty_like(x) for x in ctx.saved_tensors)
        _marks["exit"] = time.perf_counter()
        return grads


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _time(call: Callable[[], object], device: str, calls: int, rounds: int) -> dict[str, tuple[float, float]]:
    """Median / min us of the whole call, and of the parts before and after the node (where it stamps them)."""
    whole, before, after = [], [], []
    for _ in range(rounds):
        for _ in range(calls):
            _sync(device)
            _marks.clear()
            t0 = time.perf_counter()
            call()
            t1 = time.perf_counter()
            whole.append(t1 - t0)
            if "entry" in _marks:
                before.append(_marks["entry"] - t0)
                after.append(t1 - _marks["exit"])
    out = {"whole": whole, "to node": before, "after node": after}
    return {k: (statistics.median(v) * 1e6, min(v) * 1e6) for k, v in out.items() if v}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--calls", type=int, default=400)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    name = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    print(f"engine overhead on {args.device} ({name}), torch {torch.__version__}, Python {sys.version.split()[0]}")
    default_interval = sys.getswitchinterval()
    for interval in (default_interval, 1e-6):
        sys.setswitchinterval(interval)
        for inputs in (1, 8):
            leaves = [torch.randn(4, 64, device=args.device, requires_grad=True) for _ in range(inputs)]
            out = Trivial.apply(*leaves)
            grad = torch.randn_like(out)
            node = out.grad_fn

            def by_engine() -> object:
                return torch.autograd.grad(out, leaves, grad, retain_graph=True)

            def on_caller() -> object:
                with torch.autograd.set_multithreading_enabled(False):
                    return by_engine()

            ways = {"autograd.grad": by_engine, "grad, caller thread": on_caller, "node.apply": lambda: node.apply(grad)}
            for call in ways.values():  # warm-up
                for _ in range(20):
                    call()
            for label, call in ways.items():
                parts = _time(call, args.device, args.calls, args.rounds)
                text = "  ".join(f"{part} {med:7.1f} / {low:7.1f}" for part, (med, low) in parts.items())
                print(f"switch interval {interval:.0e} s, {inputs} input(s), {label:<20} {text}  us", flush=True)
    sys.setswitchinterval(default_interval)


if __name__ == "__main__":
    main()
