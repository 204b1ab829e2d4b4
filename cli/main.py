"""The ``unilion`` console script.

``unilion info``: versions, backends (does each initialise, which ops it implements) and devices.
``unilion bench``: time the registered op benchmarks per backend and print a markdown table.
``unilion data preview``: write a PNG of one data frame (BEV + cameras); see ``unilion.data.preview``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import platform
import sys
from collections.abc import Callable, Sequence
from typing import Any

import torch

from unilion.kernels import BACKENDS


def _runtime_checks() -> dict[str, Callable[[], str]]:
    """Per backend, a callable that initialises its runtime and describes it (raises if it cannot)."""
    from unilion.kernels import taichi_runtime, warp_runtime

    def warp() -> str:
        wp = warp_runtime.warp()
        return f"Warp {wp.config.version}"

    def taichi() -> str:
        archs = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
        for arch in archs:
            taichi_runtime.ensure(torch.device(arch))
        version = ".".join(map(str, taichi_runtime.taichi().__version__))
        return f"Taichi {version} on {', '.join(archs)}"

    return {"warp": warp, "taichi": taichi, "reference": lambda: f"PyTorch {torch.__version__}"}


def kernel_ops() -> list[str]:
    """The op folders of ``unilion.kernels``."""
    import unilion.kernels

    return sorted(m.name for m in pkgutil.iter_modules(unilion.kernels.__path__) if m.ispkg)


def _op_status(op: str, backend: str) -> str:
    module = f"unilion.kernels.{op}.{backend}"
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        return "missing" if exc.name == module else f"error ({exc})"
    except Exception as exc:
        return f"error ({type(exc).__name__}: {exc})"
    return "ok"


def _devices() -> list[str]:
    lines = [f"cpu: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"torch uses {torch.get_num_threads()} threads"]
    if torch.cuda.is_available():
        for i in range(torch.cuda.device_count()):
            p = torch.cuda.get_device_properties(i)
            lines.append(f"cuda:{i}: {p.name}, {p.total_memory / 2**30:.0f} GiB, sm_{p.major}{p.minor}, "
                         f"{p.multi_processor_count} SMs")
    else:
        lines.append(f"cuda: not available (torch built with CUDA {torch.version.cuda or 'none'})")
    try:
        from unilion.kernels import warp_runtime

        wp = warp_runtime.warp()
        lines.append("warp devices: " + ", ".join(f"{d.alias} ({d.name})" for d in wp.get_devices()))
    except Exception as exc:
        lines.append(f"warp devices: unavailable ({type(exc).__name__}: {exc})")
    return lines


def info() -> int:
    """Print versions, backends and devices."""
    from unilion.bench.harness import environment

    print("versions:")
    for name, version in environment().items():
        print(f"  {name}: {version}")
    print("backends:")
    ops, checks = kernel_ops(), _runtime_checks()
    for backend in BACKENDS:
        try:
            status = f"ok ({checks[backend]()})" if backend in checks else "no runtime check"
        except Exception as exc:
            status = f"FAILED ({type(exc).__name__}: {exc})"
        print(f"  {backend}: {status}")
        by_status: dict[str, list[str]] = {}
        for op in ops:
            by_status.setdefault(_op_status(op, backend), []).append(op)
        for op_status, names in by_status.items():
            print(f"    ops {op_status}: {', '.join(names)}")
    print("devices:")
    for line in _devices():
        print(f"  {line}")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``unilion bench`` options."""
    from unilion.bench import harness, workloads

    parser.add_argument("--device", choices=("cpu", "cuda"), default=None,
                        help="where to run (default: cuda if available, else cpu)")
    parser.add_argument("--ops", nargs="+", choices=harness.op_names(), metavar="OP",
                        help=f"ops to time (default: all): {', '.join(harness.op_names())}")
    parser.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS), metavar="BACKEND",
                        help=f"backends to time (default: all): {', '.join(BACKENDS)}; ratios need reference")
    (full_warmup, full_repeats), (quick_warmup, quick_repeats) = (harness.DEFAULT_RUNS[s] for s in ("full", "quick"))
    parser.add_argument("--quick", action="store_true",
                        help=f"the quick workload ({workloads.SIZES['quick']:,} points instead of "
                             f"{workloads.SIZES['full']:,}) and fewer runs")
    parser.add_argument("--repeats", type=_positive_int,
                        help=f"timed runs per row (default: {full_repeats}, or {quick_repeats} with --quick)")
    parser.add_argument("--warmup", type=_non_negative_int,
                        help=f"untimed runs before timing (default: {full_warmup}, or {quick_warmup} with --quick)")
    parser.add_argument("--threads", type=_positive_int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--json", metavar="PATH", help="also write the rows and environment as JSON")
    parser.add_argument("--markdown", metavar="PATH", help="also write the markdown table")


def bench(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """Run the harness and print the table; rows that failed are in it, marked failed."""
    from unilion.bench import harness

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch.cuda.is_available() is False on this machine")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    rows = harness.run_benchmarks(
        ops=args.ops, backends=args.backends, device=device, size="quick" if args.quick else "full",
        warmup=args.warmup, repeats=args.repeats, on_row=lambda row: print(harness.summary(row), file=sys.stderr))
    harness.write(rows, json_path=args.json, markdown_path=args.markdown)
    print(harness.markdown(rows), end="")
    failed = sum(not r.ok for r in rows)
    if failed:
        print(f"{failed} of {len(rows)} rows failed", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The parser; each command's ``args.run(args)`` runs it and returns the exit status."""
    parser = argparse.ArgumentParser(prog="unilion", description="UniLION on portable Warp/Taichi kernels.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    info_parser = commands.add_parser("info", help="versions, backends and devices",
                                      description="Versions, backends (and the ops each implements) and devices.")
    info_parser.set_defaults(run=lambda args: info())
    bench_parser = commands.add_parser("bench", help="time the op kernels per backend",
                                       description="Time the registered op benchmarks per backend and print a "
                                                   "markdown table (progress goes to stderr).")
    add_bench_arguments(bench_parser)
    bench_parser.set_defaults(run=lambda args: bench(args, bench_parser))
    from unilion.data.preview_cli import add_preview_command

    data_parser = commands.add_parser("data", help="look at the data", description="Data tools.")
    add_preview_command(data_parser.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args: Any = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
