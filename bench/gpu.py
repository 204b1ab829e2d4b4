"""Benchmark every backend on the GPU and write JSON plus markdown.

    python3 bench/gpu.py --out results/h100.json [--ops voxelize merge] [--backends ...] [--quick] [--repeats N]

Writes PATH.json and PATH.md (same stem); any other option is ``unilion bench``'s. Needs unilion installed
(``pip install --no-deps --no-build-isolation -e .`` from the repo root).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from unilion.main import main as unilion_main


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     epilog="Other options are passed to `unilion bench` (see unilion bench -h).")
    parser.add_argument("--out", required=True, type=Path, help="the JSON to write; the markdown goes beside it")
    args, bench_args = parser.parse_known_args(argv)
    out = args.out if args.out.suffix == ".json" else args.out.with_name(args.out.name + ".json")
    return unilion_main(["bench", "--device", "cuda", "--json", str(out), "--markdown", str(out.with_suffix(".md")),
                         *bench_args])


if __name__ == "__main__":
    sys.exit(main())
