"""Auto-regressive voxel generation (paper §3.4 "Auto-regressive Voxel Generation", SPEC 4.6).

Per batch sample, the top ``ratio`` (floor(ratio * n)) voxels by the mean over channels of their features are
diffused to four diagonal neighbours (x, y, z offsets (-1,-1,0), (1,1,0), (1,-1,0), (-1,1,0)), clamped to the
grid, with zero features; original and diffused voxels are concatenated and merged (duplicates summed, so a
copy landing on an existing voxel adds nothing). The following blocks then "generate" the new voxels'
features. As in the authors' code the merge can also down-scale in the same pass (``downscale``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from unilion.autograd.merge import Merged, merge
from unilion.autograd.sparse_voxels import SparseVoxels

DIFFUSION_OFFSETS: tuple[tuple[int, int, int], ...] = ((-1, -1, 0), (1, 1, 0), (1, -1, 0), (-1, 1, 0))


def select_top_voxels(voxels: SparseVoxels, ratio: float) -> torch.Tensor:
    """Rows (int64 [K]) of the top floor(ratio * n_b) voxels of each sample b by mean feature.

    Ties are broken by the linear voxel key (smaller first); the result is ordered by (batch, rank).
    Not differentiable (a selection).
    """
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"ratio: expected a fraction in [0, 1], got {ratio}")
    n = voxels.num_voxels
    device = voxels.device
    if n == 0 or ratio == 0.0:
        return torch.empty(0, dtype=torch.long, device=device)
    features = voxels.features.detach()
    score = (features.float() if features.element_size() < 4 else features).mean(1)  # half types: in float32
    batch = voxels.coords[:, 0].long()
    # Three stable sorts give the order (batch asc, score desc, key asc).
    order = torch.argsort(voxels.keys(), stable=True)
    order = order[torch.argsort(-score[order], stable=True)]
    order = order[torch.argsort(batch[order], stable=True)]
    counts = torch.bincount(batch, minlength=voxels.batch_size)
    # floor in float64 with a small epsilon so that e.g. 0.2 * 15 gives 3, not 2.999...
    quota = torch.floor(counts.double() * ratio + 1e-9).long()
    start = torch.cumsum(counts, 0) - counts
    sorted_batch = batch[order]
    rank = torch.arange(n, device=device) - start[sorted_batch]
    return order[rank < quota[sorted_batch]]


def diffuse_coords(coords: torch.Tensor, spatial_shape: Sequence[int],
                   offsets: Sequence[Sequence[int]] = DIFFUSION_OFFSETS) -> torch.Tensor:
    """coords int32 [K, 4] (b, z, y, x) -> int32 [len(offsets) * K, 4], offset-major, clamped to the grid."""
    z_size, y_size, x_size = (int(s) for s in spatial_shape)
    off = torch.tensor([[0, dz, dy, dx] for dx, dy, dz in offsets], dtype=torch.int32, device=coords.device)
    out = (coords.unsqueeze(0) + off.unsqueeze(1)).reshape(-1, 4)
    upper = torch.tensor((1 << 30, z_size - 1, y_size - 1, x_size - 1), dtype=torch.int32, device=coords.device)
    return torch.minimum(out.clamp(min=0), upper)


def generate_voxels(voxels: SparseVoxels, ratio: float = 0.2,
                    offsets: Sequence[Sequence[int]] = DIFFUSION_OFFSETS, downscale: Sequence[int] = (1, 1, 1),
                    *, backend: str | None = None) -> Merged:
    """Voxels plus zero-feature diffused copies of each sample's top voxels, merged (sum) with ``downscale``.

    Returns ``merge``'s result: voxels sorted by key on ceil(grid / downscale); ``inverse`` [N + 4K] maps the
    concatenated (original, then diffused) voxels to merged rows. Differentiable in the features.
    """
    rows = select_top_voxels(voxels, ratio)
    new_coords = diffuse_coords(voxels.coords[rows], voxels.spatial_shape, offsets)
    features = voxels.features
    coords = torch.cat((voxels.coords, new_coords))
    feats = torch.cat((features, features.new_zeros(new_coords.shape[0], features.shape[1])))
    both = SparseVoxels(feats, coords, voxels.spatial_shape, voxels.batch_size, validate=False)
    return merge(both, downscale, "sum", backend=backend)


class VoxelGeneration(nn.Module):
    """``generate_voxels`` as a module (no parameters): SparseVoxels -> ``Merged``."""

    def __init__(self, ratio: float = 0.2, offsets: Sequence[Sequence[int]] = DIFFUSION_OFFSETS) -> None:
        super().__init__()
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"ratio: expected a fraction in [0, 1], got {ratio}")
        offs = tuple(tuple(int(v) for v in o) for o in offsets)
        if any(len(o) != 3 for o in offs):
            raise ValueError(f"offsets: expected (x, y, z) triples, got {offsets!r}")
        self.ratio, self.offsets = float(ratio), offs

    def forward(self, voxels: SparseVoxels, downscale: Sequence[int] = (1, 1, 1)) -> Merged:
        return generate_voxels(voxels, self.ratio, self.offsets, downscale)

    def extra_repr(self) -> str:
        return f"ratio={self.ratio}, offsets={self.offsets}"
