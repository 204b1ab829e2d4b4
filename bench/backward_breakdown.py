"""Where an op's backward time goes: autograd engine, autograd Function, backend, GPU.

    python bench/backward_breakdown.py --device cuda [--ops scan lift] [--repeat 9]

The same gradients are computed four ways:
- through ``torch.autograd.grad`` (on CUDA the engine runs the Function's backward on its device thread);
- the same under ``torch.autograd.set_multithreading_enabled(False)``: the engine runs every node on the calling
  thread, so the difference to the row above is the device thread's hand-off and hand-back;
- through the Function node's own ``apply`` on this thread (no engine);
- through the Warp backend's backward alone (no Function, no engine).

Each way is timed as:
- GPU time with CUDA events around one call;
- host time until the call returns, with no sync;
- "hidden" time: the events around a ``torch.cuda._sleep`` of about 5 ms followed by the call, minus the sleep
  alone. The sleep keeps the GPU busy while the host issues the call, so the result is the GPU time of the call's
  work with its host latency hidden.

If the GPU time is well above the hidden time, the call is waiting on the host. If the hidden time is high too,
the GPU work itself is the cost.

``--stamps`` also splits the host time of the ``autograd.grad`` call at the Function's backward: from the call to
the backward's entry (the engine's start: graph task, device-thread hand-off), the backward itself, and from its
return to the call's return (the engine's finish: the other nodes, hand-back), by timestamps taken in the backward.

Workloads:
- scan: the paper's first block, (37, 256, 4096, 16) float32 time-major, with z, D, delta_bias and softplus;
- lift: 6 cameras, 48x132 features, D 118, C 128, k 4, batch 1.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

import bench_camera_lift as lift_bench
import bench_selective_scan as scan_bench
import host_stamps
from unilion.autograd.selective_scan import selective_scan_fn

SLEEP_CYCLES = 10_000_000  # about 5 ms at the H100's 1.98 GHz


def function_node(output: torch.Tensor, name: str) -> object:
    """The autograd node of the Function ``name`` behind ``output``, past any view or dtype nodes above it."""
    node = output.grad_fn
    while node is not None and name not in type(node).__name__:
        node = node.next_functions[0][0]
    if node is None:
        raise ValueError(f"output: no {name} node in its graph")
    return node


def scan_calls(device: str, shape: list[int]) -> dict[str, Callable[[], object]]:
    from unilion.kernels.selective_scan import warp as warp_scan

    batch, dim, length, n = shape
    leaves = scan_bench.make_inputs(batch, dim, length, n, device, torch.float32, True, "time-major")
    grad = scan_bench.per_step(torch.randn(batch, dim, length, device=device), "time-major")
    kept = selective_scan_fn(*leaves, delta_softplus=True, backend="warp")
    node = function_node(kept, "SelectiveScanFn")
    plain = [t.detach() for t in leaves]
    args = (*plain[:3], plain[3].unsqueeze(1).contiguous(), plain[4].unsqueeze(1).contiguous(), *plain[5:], True)
    saved = warp_scan.forward(*args, True)[2]
    return {
        "scan autograd.grad": lambda: torch.autograd.grad(kept, leaves, grad, retain_graph=True),
        "scan grad, caller thr": host_stamps.on_calling_thread(
            lambda: torch.autograd.grad(kept, leaves, grad, retain_graph=True)),
        "scan node.apply": lambda: node.apply(grad, None),
        "scan warp backward": lambda: warp_scan.backward(grad, None, *args, saved),
    }


def lift_calls(device: str, batch: int = 1) -> dict[str, Callable[[], object]]:
    from unilion.kernels.camera_lift import warp as warp_lift

    cams = lift_bench.cameras(batch, device)
    probs, features, g = lift_bench.lift_inputs(batch, device)
    leaves = (probs.requires_grad_(), features.requires_grad_())
    kept = lift_bench.lifter(cams, 118, 4, "warp")(*leaves).features
    grad = torch.randn(kept.shape, generator=g).to(device)
    node = function_node(kept, "CameraLiftFn")
    rows, inverse, bins_kept, weights = (t.detach() for t in node.saved_tensors)
    return {
        "lift autograd.grad": lambda: torch.autograd.grad(kept, leaves, grad, retain_graph=True),
        "lift grad, caller thr": host_stamps.on_calling_thread(
            lambda: torch.autograd.grad(kept, leaves, grad, retain_graph=True)),
        "lift node.apply": lambda: node.apply(grad, None),
        "lift warp backward": lambda: warp_lift.lift_backward(grad, rows, inverse, bins_kept, weights,
                                                              node.probs_shape, node.grid, True, True),
    }


def stamps(call: Callable[[], object], fn_cls: type, repeat: int, label: str, device: str) -> None:
    """Median ms of the engine's start, the backward and the engine's finish of ``call`` (an autograd.grad)."""
    parts: list[tuple[float, float, float]] = []
    with host_stamps.timed({"backward": (fn_cls, "backward")}) as times:
        seen = times["backward"]
        for _ in range(repeat + 2):
            if device == "cuda":
                torch.cuda.synchronize()
            seen.clear()
            t0 = time.perf_counter()
            call()
            t1 = time.perf_counter()
            entry, exit_ = seen[0]
            parts.append(((entry - t0) * 1e3, (exit_ - entry) * 1e3, (t1 - exit_) * 1e3))
    start, body, finish = (statistics.median(p[i] for p in parts[2:]) for i in range(3))
    print(f"{label:<22} engine start {start:.3f} ms, backward {body:.3f} ms, engine finish {finish:.3f} ms "
          f"(host, median of {repeat})", flush=True)


def measure(calls: dict[str, Callable[[], object]], device: str, repeat: int) -> None:
    cuda = device == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    def events(fn: Callable[[], object], sleep: bool) -> float:
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        if sleep:
            torch.cuda._sleep(SLEEP_CYCLES)
        fn()
        end.record()
        end.synchronize()
        return start.elapsed_time(end)

    for fn in list(calls.values()) * 2:
        fn()
    sync()
    rows: dict[str, dict[str, list[float]]] = {name: {"gpu": [], "host": [], "hidden": []} for name in calls}
    sleeps: list[float] = []
    for _ in range(repeat):
        if cuda:
            sleeps.append(events(lambda: None, True))
        for name, fn in calls.items():
            sync()
            t0 = time.perf_counter()
            fn()
            rows[name]["host"].append((time.perf_counter() - t0) * 1e3)
            sync()
            if cuda:
                rows[name]["gpu"].append(events(fn, False))
                rows[name]["hidden"].append(events(fn, True))
    sleep = statistics.median(sleeps) if sleeps else 0.0
    print(f"{'call':<22}{'GPU ms':>10}{'host ms':>10}{'hidden ms':>11}   (median of {repeat}; sleep {sleep:.3f} ms)")
    for name, times in rows.items():
        gpu = f"{statistics.median(times['gpu']):10.3f}" if cuda else f"{'-':>10}"
        hidden = f"{statistics.median(times['hidden']) - sleep:11.3f}" if cuda else f"{'-':>11}"
        print(f"{name:<22}{gpu}{statistics.median(times['host']):10.3f}{hidden}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--ops", nargs="+", default=["scan", "lift"], choices=["scan", "lift"])
    parser.add_argument("--scan-shape", type=int, nargs=4, default=[37, 256, 4096, 16])
    parser.add_argument("--repeat", type=int, default=9)
    parser.add_argument("--stamps", action="store_true", help="split autograd.grad's host time at the backward")
    args = parser.parse_args()
    print(f"backward breakdown on {torch.cuda.get_device_name() if args.device == 'cuda' else args.device}")
    from unilion.autograd.camera_lift import CameraLiftFn
    from unilion.autograd.selective_scan import SelectiveScanFn

    for op, make, fn_cls in (("scan", lambda: scan_calls(args.device, args.scan_shape), SelectiveScanFn),
                             ("lift", lambda: lift_calls(args.device), CameraLiftFn)):
        if op in args.ops:
            calls = make()
            measure(calls, args.device, args.repeat)
            if args.stamps:
                for name in (f"{op} autograd.grad", f"{op} grad, caller thr"):
                    stamps(calls[name], fn_cls, args.repeat, name, args.device)


if __name__ == "__main__":
    main()
