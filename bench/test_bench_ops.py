"""pytest-benchmark suite over the harness's benches x backends (not run in CI, which runs tests/ only).

    pytest bench/test_bench_ops.py --benchmark-only [-k "merge and warp"] [--benchmark-json out.json]

Environment: UNILION_BENCH_DEVICE (cpu | cuda; default cuda if available), UNILION_BENCH_SIZE (full | quick;
default full), UNILION_BENCH_ROUNDS (timed rounds; default the harness's for the size). A backend whose kernel
module does not exist yet is skipped; any other error fails the test.
"""

from __future__ import annotations

import functools
import os

import pytest
import torch

from unilion.bench import harness, workloads
from unilion.kernels import BACKENDS, use_backend

DEVICE = torch.device(os.environ.get("UNILION_BENCH_DEVICE") or ("cuda" if torch.cuda.is_available() else "cpu"))
SIZE = workloads.check_size(os.environ.get("UNILION_BENCH_SIZE", "full"))
WARMUP, ROUNDS = harness.DEFAULT_RUNS[SIZE]
ROUNDS = int(os.environ.get("UNILION_BENCH_ROUNDS", ROUNDS))

CASES = [pytest.param(bench, mode, id=f"{bench.name}-{mode}".replace(" ", "_"))
         for bench in harness.benches() for mode in bench.modes]


@functools.cache
def _state(bench: harness.Bench) -> harness.State:
    return harness.setup_state(bench, DEVICE, SIZE)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("bench", "mode"), CASES)
def test_op(benchmark, bench: harness.Bench, mode: str, backend: str) -> None:
    state = _state(bench)
    step = harness.make_step(bench, state, mode)

    def synchronized_step() -> None:  # pytest-benchmark reads a wall clock: wait for the GPU
        step()
        harness.synchronize(DEVICE)

    benchmark.group = f"{bench.name} {mode}"
    benchmark.extra_info.update(shape=bench.shape.format_map(state), backend=backend,
                                device=harness.device_name(DEVICE))
    with use_backend(backend):
        try:
            benchmark.pedantic(synchronized_step, rounds=ROUNDS, warmup_rounds=WARMUP, iterations=1)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("unilion.kernels."):
                pytest.skip(f"no {exc.name} yet")
            raise
