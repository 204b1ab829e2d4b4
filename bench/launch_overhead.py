"""Host time of one kernel launch: a torch op against Warp launches in each way this project makes them.

    python bench/launch_overhead.py [--device cuda] [--calls 2000] [--rounds 7]

The passes this project runs on CUDA are bound by the host (bench/RESULTS.md: e.g. the camera lift, 0.24 ms of
kernels in a 2.6 ms call). This times the launches alone, on a tiny input, so that the cost of each kind is
known on the machine that runs them: the calls are queued without a synchronisation and the time is taken on
the host (the queue is drained between rounds). Median and min microseconds a call over the rounds.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from unilion.kernels import warp_common as wc
from unilion.kernels import warp_runtime
from unilion.kernels.subm_conv.warp import gather_rows

wp = wc.wp


def cases(device: torch.device) -> dict[str, Callable[[], None]]:
    src = torch.randn(64, 16, device=device)
    index = torch.randint(0, 64, (8,), device=device)
    out = torch.empty(8, 16, device=device)
    keys = torch.arange(8, dtype=torch.int64, device=device)
    coords = torch.empty(8, 4, dtype=torch.int32, device=device)
    shape_xyz = wp.vec3l(4, 4, 4)
    generic = [wc.arr(src), wc.arr(index), 1, wc.arr(out)]
    warp_device = warp_runtime.device_of(src)
    counts = torch.randint(0, 32, (10_000,), dtype=torch.int32, device=device)
    overload = warp_runtime.concrete(gather_rows, [wc.karg(src), wc.karg(index), 1, wc.karg(out)])
    as_ctype = warp_runtime.as_ctype
    recorded = wp.launch(overload, dim=(8, 1), inputs=[as_ctype(wc.karg(t)) if isinstance(t, torch.Tensor) else t
                                                       for t in (src, index, 1, out)],
                         device=warp_device, record_cmd=True)

    def replay_with_new_arrays() -> None:  # what a cached launch of changing tensors would cost, Warp's own way
        recorded.set_param_at_index_from_ctype(0, as_ctype(wc.karg(src)))
        recorded.set_param_at_index_from_ctype(3, as_ctype(wc.karg(out)))
        recorded.launch(warp_runtime.stream_of(src))

    def torch_exclusive_scan() -> None:
        inclusive = torch.cumsum(counts, 0, dtype=torch.int32)
        inclusive - counts

    return {
        "torch index_select (out=)": lambda: torch.index_select(src, 0, index, out=out),
        "torch add_ (in place)": lambda: out.add_(1.0),
        "warp concrete kernel, descriptors built per call": lambda: wc.launch(
            wc.decode_keys, 8, [wc.karg(keys), shape_xyz, wc.karg(coords)], keys),
        "warp generic kernel, descriptors built per call (concrete overload)": lambda: wc.launch(
            gather_rows, (8, 1), [wc.karg(src), wc.karg(index), 1, wc.karg(out)], src),
        "warp generic kernel, wp.arrays built per call, Warp's overload lookup": lambda: wp.launch(
            gather_rows, dim=(8, 1), inputs=[wc.arr(src), wc.arr(index), 1, wc.arr(out)], device=warp_device,
            stream=warp_runtime.stream_of(src)),
        "warp generic kernel, prebuilt wp.arrays, Warp's overload lookup": lambda: wp.launch(
            gather_rows, dim=(8, 1), inputs=generic, device=warp_device, stream=warp_runtime.stream_of(src)),
        "warp recorded launch (record_cmd=True), replayed as is": lambda: recorded.launch(
            warp_runtime.stream_of(src)),
        "warp recorded launch, two array arguments re-set from descriptors": replay_with_new_arrays,
        "exclusive scan of 10,000 int32, Warp's array_scan (warp_common.exclusive_scan, no total)": lambda:
            wc.exclusive_scan(counts, total=False),
        "exclusive scan of 10,000 int32, torch.cumsum and a subtraction": torch_exclusive_scan,
        "warp_runtime.stream_of alone": lambda: warp_runtime.stream_of(src),
        "wc.karg alone (one packed launch array)": lambda: wc.karg(src),
        "wc.karg as a ctypes descriptor (what wp.launch takes)": lambda: as_ctype(wc.karg(src)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--calls", type=int, default=2000, help="launches a round")
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    device = torch.device(args.device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"

    def drain() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    calls = cases(device)
    for fn in calls.values():  # compile, load, resolve overloads
        fn()
    drain()
    samples: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(args.rounds):
        for name, fn in calls.items():
            drain()
            start = time.perf_counter()
            for _ in range(args.calls):
                fn()
            samples[name].append((time.perf_counter() - start) / args.calls * 1e6)
            drain()
    print(f"host time a call, {card}, torch {torch.__version__}, warp {wp.config.version}; "
          f"{args.rounds} rounds x {args.calls} calls (median / min us)")
    for name, values in samples.items():
        values.sort()
        print(f"  {values[len(values) // 2]:8.1f} / {values[0]:8.1f}  {name}")


if __name__ == "__main__":
    main()
