"""Bytes the autograd graph keeps for the backward (saved tensors, each storage counted once) in one forward of a
config's 3D backbone, per top-level block / merging step: device-independent, so the CPU tells what a CUDA
training step will hold.

    python bench/saved_activations.py --config paper_lc --voxels 8000
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import time
from collections.abc import Callable, Iterator

import torch

from unilion.autograd.sparse_voxels import SparseVoxels
from unilion.model.unilion_backbone import UniLIONBackbone


def random_voxels(count: int, spatial_shape: tuple[int, int, int], dim: int, seed: int, z_levels: int = 6
                  ) -> SparseVoxels:
    """``count`` distinct sites (fewer after deduplication) scattered over the grid's lowest ``z_levels`` levels."""
    g = torch.Generator().manual_seed(seed)
    _, ny, nx = spatial_shape
    cell = torch.randperm(ny * nx, generator=g)[:count]
    z = torch.randint(0, z_levels, (cell.shape[0],), generator=g)
    coords = torch.unique(torch.stack([torch.zeros_like(z), z, cell // nx, cell % nx], 1).int(), dim=0)
    features = torch.randn(coords.shape[0], dim, generator=g).requires_grad_()
    return SparseVoxels(features, coords, spatial_shape, 1)


@contextlib.contextmanager
def saved_bytes(part: Callable[[], str] = lambda: "all") -> Iterator[collections.Counter[str]]:
    """{part: bytes} of the tensors autograd saves inside the block (each storage counted once), filed under
    ``part()`` as it reads when a storage is first saved."""
    seen: set[int] = set()
    by_part: collections.Counter[str] = collections.Counter()

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in seen:
            seen.add(storage.data_ptr())
            by_part[part()] += storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        yield by_part


def saved_bytes_by_part(module: torch.nn.Module, voxels: SparseVoxels) -> tuple[dict[str, int], SparseVoxels]:
    """{part: bytes} of one forward (part: the outermost ``blocks.i`` / ``downs.i`` child running, else the
    class name of the innermost module), and the output."""
    stack: list[str] = []
    names = {mod: name for name, mod in module.named_modules()}

    def enter(mod: torch.nn.Module, _inputs: object) -> None:
        stack.append(names[mod])

    def leave(mod: torch.nn.Module, _inputs: object, _output: object) -> None:  # (a hook's return would
        stack.pop()                                                             # replace the output)

    for mod in names:
        mod.register_forward_pre_hook(enter)
        mod.register_forward_hook(leave)
    def part() -> str:
        top = next((n for n in stack if n.count(".") == 1 and n.split(".")[0] in ("blocks", "downs")), None)
        return top or (stack[-1] if stack else "input") or "backbone3d"

    with saved_bytes(part) as by_part:
        out = module(voxels)
    return dict(by_part), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="paper_lc")
    parser.add_argument("--voxels", type=int, default=8000)
    parser.add_argument("--backend", default="warp")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    backbone = UniLIONBackbone.from_config(args.config).backbone3d
    voxels = random_voxels(args.voxels, backbone.sparse_shape, backbone.dim, args.seed)
    from unilion.kernels import use_backend

    with use_backend(args.backend):
        start = time.perf_counter()
        parts, out = saved_bytes_by_part(backbone, voxels)
        seconds = time.perf_counter() - start
    total = sum(parts.values())
    print(f"{args.config} backbone3d, {voxels.num_voxels} input voxels -> {out.num_voxels} out, backend "
          f"{args.backend}, forward {seconds:.1f} s: saved {total / 1e6:.1f} MB "
          f"({total / voxels.num_voxels / 1e3:.1f} KB per input voxel)")
    for name, size in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<28}{size / 1e6:10.1f} MB")


if __name__ == "__main__":
    main()
