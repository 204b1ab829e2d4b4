"""The benchmark harness for every op: specs, the timer, the runner, and results as rows, markdown and JSON.

An op benchmark is a ``Bench``: ``setup(device, size)`` builds its inputs once, on the reference backend, so
that every backend is timed on the same inputs; ``run(state)`` is the timed call, made inside
``use_backend(backend)``. A ``backward=True`` bench is also timed forward+backward: ``run`` then returns a
tensor differentiable in ``state["grad_inputs"]``. Adding an op is one ``register(Bench(...))`` call::

    register(Bench("subm_conv3d", "3x3x3 128->128", "N={N:,} C={C}", voxel_state,
                   lambda s: subm_conv3d(s["voxels"], s["weight"]).features, backward=True))

A backend that raises gives a row marked failed with the error; the run carries on.
"""

from __future__ import annotations

import dataclasses
import datetime
import gc
import importlib.metadata
import json
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import torch

from unilion.autograd import merge, scatter_reduce, voxelize, window_partition
from unilion.bench import workloads
from unilion.kernels import BACKENDS, current_backend, use_backend
from unilion.kernels.keys import merged_shape

State = dict[str, Any]
REFERENCE = "reference"
MODES = ("fwd", "fwd+bwd")
# (warm-up runs, timed runs) per workload size. Warp and Taichi compile during the first warm-up run.
DEFAULT_RUNS: dict[str, tuple[int, int]] = {"full": (3, 20), "quick": (1, 3)}


@dataclasses.dataclass(frozen=True)
class Bench:
    """One op benchmark. ``shape`` is a ``str.format`` template filled from the setup state."""

    op: str
    variant: str
    shape: str
    setup: Callable[[torch.device, str], State]
    run: Callable[[State], Any]
    backward: bool = False

    @property
    def name(self) -> str:
        return f"{self.op} {self.variant}".strip()

    @property
    def modes(self) -> tuple[str, ...]:
        return MODES if self.backward else MODES[:1]


_REGISTRY: dict[str, Bench] = {}


def register(bench: Bench) -> Bench:
    """Add a bench (op + variant must be new); returns it."""
    if bench.name in _REGISTRY:
        raise ValueError(f"bench {bench.name!r} is already registered")
    _REGISTRY[bench.name] = bench
    return bench


def op_names() -> tuple[str, ...]:
    """The registered ops, in registration order."""
    return tuple(dict.fromkeys(b.op for b in _REGISTRY.values()))


def benches(ops: Iterable[str] | None = None) -> list[Bench]:
    """The registered benches of ``ops`` (all if None), in registration order."""
    if ops is None:
        return list(_REGISTRY.values())
    wanted = set(ops)
    unknown = wanted - set(op_names())
    if unknown:
        raise ValueError(f"ops: unknown {sorted(unknown)}; expected some of {', '.join(op_names())}")
    return [b for b in _REGISTRY.values() if b.op in wanted]


# Timing ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Timing:
    median_ms: float
    min_ms: float
    iqr_ms: float
    repeats: int
    first_ms: float | None  # the first warm-up call: JIT compilation (or a cache load) + one run

    @classmethod
    def of(cls, samples_ms: Sequence[float], first_ms: float | None) -> Timing:
        quartiles = statistics.quantiles(samples_ms, n=4) if len(samples_ms) > 1 else [samples_ms[0]] * 3
        return cls(statistics.median(samples_ms), min(samples_ms), quartiles[2] - quartiles[0], len(samples_ms),
                   first_ms)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn: Callable[[], Any], device: torch.device, warmup: int, repeats: int) -> Timing:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed: CUDA events on CUDA (queued back to
    back, one synchronisation at the end), ``time.perf_counter`` on the CPU. Garbage collection is off while timing."""
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    first_ms = None
    for i in range(warmup):
        start_s = time.perf_counter()
        fn()
        if i == 0:
            synchronize(device)
            first_ms = (time.perf_counter() - start_s) * 1e3
    synchronize(device)
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        if device.type == "cuda":
            events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True))
                      for _ in range(repeats)]
            for start, end in events:
                start.record()
                fn()
                end.record()
            synchronize(device)
            samples = [start.elapsed_time(end) for start, end in events]
        else:
            samples = []
            for _ in range(repeats):
                start_s = time.perf_counter()
                fn()
                samples.append((time.perf_counter() - start_s) * 1e3)
    finally:
        if gc_was_enabled:
            gc.enable()
    return Timing.of(samples, first_ms)


def setup_state(bench: Bench, device: torch.device | str, size: str) -> State:
    """The bench's inputs on ``device`` for workload ``size`` ("full" | "quick"), built on the reference backend."""
    with use_backend(REFERENCE):
        return bench.setup(torch.device(device), workloads.check_size(size))


def make_step(bench: Bench, state: State, mode: str) -> Callable[[], None]:
    """The call to time: the forward under ``torch.no_grad()``, or forward+backward (gradient of ones)."""
    if mode == "fwd":
        def forward() -> None:
            with torch.no_grad():
                bench.run(state)
        return forward
    if mode != "fwd+bwd" or not bench.backward:
        raise ValueError(f"mode: {bench.name!r} has modes {', '.join(bench.modes)}, got {mode!r}")
    inputs = state["grad_inputs"]

    def forward_backward() -> None:
        out = bench.run(state)
        torch.autograd.grad(out, inputs, torch.ones_like(out))
    return forward_backward


# Rows ------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Row:
    """One (bench, mode, backend, device) result. ``ratio`` = reference median / this median (> 1 = faster)."""

    op: str
    variant: str
    mode: str
    shape: str
    backend: str
    device: str
    median_ms: float | None
    min_ms: float | None
    iqr_ms: float | None
    repeats: int
    first_ms: float | None
    ratio: float | None
    date: str
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def device_name(device: torch.device) -> str:
    """"cpu", or the CUDA card's name."""
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def _error_text(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    text = f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")
    return text if len(text) <= 300 else text[:297] + "..."


def run_benchmarks(ops: Iterable[str] | None = None, backends: Sequence[str] = BACKENDS,
                   device: torch.device | str = "cpu", size: str = "full", warmup: int | None = None,
                   repeats: int | None = None, on_row: Callable[[Row], None] | None = None) -> list[Row]:
    """Time every selected bench x mode x backend; ``on_row`` sees each row as it is made.

    warmup/repeats default to DEFAULT_RUNS[size]. Ratios need the reference among ``backends``.
    """
    backends = list(dict.fromkeys(backends))
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown:
        raise ValueError(f"backends: unknown {unknown}; expected some of {', '.join(BACKENDS)}")
    device = torch.device(device)
    default_warmup, default_repeats = DEFAULT_RUNS[workloads.check_size(size)]
    warmup = default_warmup if warmup is None else warmup
    repeats = default_repeats if repeats is None else repeats
    where = device_name(device)
    date = datetime.datetime.now(datetime.timezone.utc).date().isoformat()
    rows: list[Row] = []
    for bench in benches(ops):
        try:
            state, setup_error = setup_state(bench, device, size), None
            shape = bench.shape.format_map(state)
        except Exception as exc:  # every row of this bench fails with the setup's error
            state, setup_error, shape = None, f"setup failed: {_error_text(exc)}", bench.shape
        for mode in bench.modes:
            group = []
            for backend in backends:
                timing, error = None, setup_error
                if state is not None:
                    try:
                        with use_backend(backend):
                            timing = time_call(make_step(bench, state, mode), device, warmup, repeats)
                    except Exception as exc:
                        error = _error_text(exc)
                stats = ((timing.median_ms, timing.min_ms, timing.iqr_ms, timing.repeats, timing.first_ms) if timing
                         else (None, None, None, 0, None))
                group.append(Row(bench.op, bench.variant, mode, shape, backend, where, *stats, None, date, error))
            reference = next((r for r in group if r.backend == REFERENCE and r.ok), None)
            for row in group:
                if reference is not None and row.ok:
                    row.ratio = reference.median_ms / row.median_ms
                rows.append(row)
                if on_row is not None:
                    on_row(row)
        del state
    return rows


# Output ----------------------------------------------------------------------------------------------------


def environment() -> dict[str, str]:
    """Versions of unilion, Python and the kernel libraries (from package metadata: nothing is imported), the
    CUDA version torch was built with and torch's CPU threads."""
    out = {}
    for name, dist in (("unilion", "unilion"), ("python", None), ("torch", "torch"), ("numpy", "numpy"),
                       ("warp", "warp-lang"), ("taichi", "taichi")):
        try:
            out[name] = importlib.metadata.version(dist) if dist else platform.python_version()
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["torch_cuda"] = torch.version.cuda or "none"
    out["torch_cpu_threads"] = str(torch.get_num_threads())
    return out


def summary(row: Row) -> str:
    """One line per row, for progress output."""
    name = " ".join(p for p in (row.op, row.variant, row.mode) if p)
    if not row.ok:
        return f"{name} [{row.backend}] FAILED: {row.error}"
    ratio = "" if row.ratio is None else f", {row.ratio:.2f}x reference"
    first = "" if row.first_ms is None else f", first call {_ms(row.first_ms)} ms"
    return f"{name} [{row.backend}] {_ms(row.median_ms)} ms (IQR {_ms(row.iqr_ms)}{ratio}{first})"


def _ms(value: float | None) -> str:
    return "" if value is None else f"{value:.3f}" if value < 10 else f"{value:.1f}"


def markdown(rows: Sequence[Row]) -> str:
    """The rows as a markdown table, ready to paste into bench/RESULTS.md."""
    header = ("op", "variant", "pass", "shape", "backend", "device", "median ms", "min ms", "IQR ms",
              "vs reference", "date", "note")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = (r.op, r.variant, r.mode, r.shape, r.backend, r.device,
                 _ms(r.median_ms) if r.ok else "failed", _ms(r.min_ms), _ms(r.iqr_ms),
                 "" if r.ratio is None else f"{r.ratio:.2f}x", r.date, r.error or "")
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def to_json(rows: Sequence[Row]) -> str:
    """The rows and the environment as JSON: ``{"environment": {...}, "rows": [{...}, ...]}``."""
    return json.dumps({"environment": environment(), "rows": [dataclasses.asdict(r) for r in rows]}, indent=2)


def write(rows: Sequence[Row], json_path: str | Path | None = None, markdown_path: str | Path | None = None) -> None:
    """Write the JSON and/or markdown of ``rows`` (parent folders are created)."""
    for path, text in ((json_path, to_json), (markdown_path, markdown)):
        if path is not None:
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text(rows))


# The benches of the current ops ----------------------------------------------------------------------------

_GRID = "x".join(map(str, reversed(workloads.GRID_SHAPE)))  # X x Y x Z
_HALF_GRID = "x".join(map(str, reversed(merged_shape(workloads.GRID_SHAPE, (2, 2, 2)))))
_VOXEL = "x".join(f"{v:g}" for v in workloads.VOXEL_SIZE)
WINDOW, GROUP_SIZE = (13, 13, 32), 4096


def point_state(device: torch.device, size: str) -> State:
    """Points [P, 5] and batch_idx [P] of the LiDAR workload."""
    points, batch_idx = workloads.lidar_points(device, size)
    return {"points": points, "batch_idx": batch_idx, "P": points.shape[0]}


def point_feature_state(device: torch.device, size: str) -> State:
    """The 5 point channels as features [P, 5] (requiring grad), point2voxel [P] and the voxel count M."""
    points, _ = workloads.lidar_points(device, size)
    vox = workloads.lidar_voxelization(device, size)
    features = points.detach().requires_grad_()
    return {"features": features, "index": vox.point2voxel, "M": vox.coords.shape[0], "P": points.shape[0],
            "grad_inputs": (features,)}


def voxel_state(device: torch.device, size: str) -> State:
    """SparseVoxels (N voxels, C = 128 channels, features requiring grad) of the LiDAR workload."""
    base = workloads.lidar_voxels(device, size)
    features = base.features.detach().requires_grad_()
    return {"voxels": base.replace(features=features), "N": base.num_voxels, "C": base.num_channels,
            "grad_inputs": (features,)}


def partition_state(device: torch.device, size: str) -> State:
    """``voxel_state`` plus its unshifted window partition."""
    state = voxel_state(device, size)
    state["partition"] = window_partition(state["voxels"], WINDOW, GROUP_SIZE, backend=REFERENCE)
    return state


def _group_ungroup(state: State) -> torch.Tensor:
    # The partition's maps came from the reference; its gathers must run on the backend being timed.
    part = dataclasses.replace(state["partition"], backend=current_backend())
    return part.ungroup(part.group(state["voxels"].features, "x"), "x")


register(Bench("voxelize", "", f"P={{P:,}} B=2 voxel {_VOXEL} grid {_GRID}", point_state,
               lambda s: voxelize(s["points"], s["batch_idx"], workloads.POINT_RANGE, workloads.VOXEL_SIZE)))
for _reduce in ("mean", "max"):
    register(Bench("scatter_reduce", _reduce, "P={P:,}x5 -> M={M:,}", point_feature_state,
                   lambda s, r=_reduce: scatter_reduce(s["features"], s["index"], s["M"], r), backward=True))
register(Bench("merge", "2x2x2 sum", f"N={{N:,}}x{{C}} grid {_GRID} -> {_HALF_GRID}", voxel_state,
               lambda s: merge(s["voxels"], (2, 2, 2), "sum").voxels.features, backward=True))
for _shifted in (False, True):
    register(Bench("window_partition", "shifted" if _shifted else "unshifted",
                   f"N={{N:,}} window {'x'.join(map(str, WINDOW))} G={GROUP_SIZE}", voxel_state,
                   lambda s, sh=_shifted: window_partition(s["voxels"], WINDOW, GROUP_SIZE, sh)))
register(Bench("window_partition", "group+ungroup", f"N={{N:,}}x{{C}} G={GROUP_SIZE} X order", partition_state,
               _group_ungroup, backward=True))
