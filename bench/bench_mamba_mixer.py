"""Benchmark the bidirectional Mamba mixer (in_proj ... out_proj) forward+backward per backend.

    python bench/bench_mamba_mixer.py                                   # CPU, (37, 4096, 128)
    python bench/bench_mamba_mixer.py --device cuda --dtype bfloat16
"""

from __future__ import annotations

import argparse
import statistics

import torch

from unilion.bench.bench_selective_scan import time_ms
from unilion.kernels import use_backend
from unilion.model.mamba import BidirectionalMamba


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shape", type=int, nargs=3, default=[37, 4096, 128], metavar=("GROUPS", "G", "C"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backends", nargs="+", default=["warp", "taichi", "reference"])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    args = parser.parse_args()
    torch.manual_seed(0)
    mixer = BidirectionalMamba(args.shape[2]).to(args.device)
    x = torch.randn(*args.shape, device=args.device).requires_grad_()
    autocast = torch.autocast(args.device, dtype=torch.bfloat16, enabled=args.dtype == "bfloat16")
    print(f"BidirectionalMamba d_model={args.shape[2]} on (groups, G, C) = {tuple(args.shape)} {args.dtype} "
          f"{args.device}; torch threads={torch.get_num_threads()}")
    for backend in args.backends:
        def fwd_bwd() -> None:
            with use_backend(backend), autocast:
                out = mixer(x)
            out.float().sum().backward()

        for _ in range(args.warmup):
            fwd_bwd()
        times = [time_ms(fwd_bwd, args.device) for _ in range(args.repeat)]
        print(f"{backend:<10} fwd+bwd {statistics.median(times):9.2f} ms median, {min(times):9.2f} min")


if __name__ == "__main__":
    main()
