"""Synthetic nuScenes-scale LiDAR workloads for the benchmarks, deterministic by seed.

Each batch sample is a street scene (ground with kerbs, building blocks with gaps, trees, hedges, poles,
parked and moving cars, a truck, a bus and pedestrians; all oriented boxes, foliage penetrable) seen by a
spinning 32-beam LiDAR (HDL-32E elevations, 1.84 m above the ground) over 10 sweeps at 20 Hz while the
ego car drives; past sweeps are expressed in the keyframe's frame, as nuScenes' multi-sweep loader does.
Points are ray-cast analytically: the ground shows rings, objects their sensor-facing sides, and
moving objects smear over the sweeps.

The scene is generated on the CPU in float64 (identical points on every device) and moved to the
device at the end. Results are cached: treat returned tensors as read-only.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Iterator

import torch

from unilion.autograd import SparseVoxels, Voxelization, grid_shape, voxelize

POINT_RANGE: tuple[float, ...] = (-54.0, -54.0, -3.0, 54.0, 54.0, 5.0)  # (x0, y0, z0, x1, y1, z1) m
VOXEL_SIZE: tuple[float, float, float] = (0.3, 0.3, 0.25)
GRID_SHAPE = grid_shape(POINT_RANGE, VOXEL_SIZE)  # (Z, Y, X) = (32, 360, 360)
FEATURE_CHANNELS = 128
BATCH_SIZE = 2
SIZES: dict[str, int] = {"full": 300_000, "quick": 20_000}  # points per batch, over all samples

NUM_SWEEPS = 10
SWEEP_PERIOD_S = 0.05
NUM_BEAMS = 32
BEAM_ELEVATIONS_DEG = torch.linspace(-30.67, 10.67, NUM_BEAMS, dtype=torch.float64)
SENSOR_HEIGHT = 1.84
MIN_RANGE, MAX_RANGE = 1.0, 70.0
RANGE_NOISE_M = 0.02

# Surface classes and their mean intensity (nuScenes intensity is a float in [0, 255]).
GROUND, BUILDING, VEHICLE, PEDESTRIAN, VEGETATION, POLE = range(6)
_BASE_INTENSITY = torch.tensor([6.0, 25.0, 35.0, 12.0, 15.0, 30.0], dtype=torch.float64)
FOLIAGE_DEPTH_M = 0.6  # mean depth a ray penetrates a tree canopy or hedge before it returns


def _uniform(gen: torch.Generator, n: int, low: float, high: float) -> torch.Tensor:
    return low + (high - low) * torch.rand(n, generator=gen, dtype=torch.float64)


def _sides(gen: torch.Generator, n: int) -> torch.Tensor:
    return torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).double()


class _Scene:
    """A street along a random heading: oriented boxes with center [K, 3], half extents [K, 3], yaw [K],
    velocity [K, 3] (m/s) and surface class [K], over a flat ground at the sensor's -1.84 m."""

    def __init__(self, gen: torch.Generator) -> None:
        self.street_yaw = float(_uniform(gen, 1, -0.15, 0.15))
        self.half_width = half_width = float(_uniform(gen, 1, 7.0, 12.0))
        self.ground_z = -SENSOR_HEIGHT
        self.ground_phase = _uniform(gen, 2, 0.0, 2 * math.pi)
        boxes: list[tuple[torch.Tensor, ...]] = []

        def add(along: torch.Tensor, across: torch.Tensor, size: torch.Tensor, kind: int,
                speed: torch.Tensor | None = None, lift: torch.Tensor | float = 0.0) -> None:
            """Boxes at street coordinates (along, across), size [n, 3] (length, width, height), bottom
            ``lift`` m above the ground, moving along the street at ``speed`` m/s."""
            c, s = math.cos(self.street_yaw), math.sin(self.street_yaw)
            n = along.shape[0]
            speed = torch.zeros(n, dtype=torch.float64) if speed is None else speed
            center = torch.stack((c * along - s * across, s * along + c * across,
                                  self.ground_z + lift + size[:, 2] / 2), 1)
            yaw = self.street_yaw + _uniform(gen, n, -0.05, 0.05)
            velocity = torch.stack((c * speed, s * speed, torch.zeros(n, dtype=torch.float64)), 1)
            boxes.append((center, size / 2, yaw, velocity, torch.full((n,), kind, dtype=torch.long)))

        blocks = 12  # building blocks on each side, with gaps (side streets, driveways) and open lots
        for side in (-1.0, 1.0):
            lengths, gaps = _uniform(gen, blocks, 8.0, 30.0), _uniform(gen, blocks, 3.0, 20.0)
            starts = torch.cumsum(lengths + gaps, 0) - (lengths + gaps) - 90.0
            built = torch.rand(blocks, generator=gen) < 0.7
            depth, setback = _uniform(gen, blocks, 8.0, 20.0), _uniform(gen, blocks, 2.5, 12.0)
            size = torch.stack((lengths, depth, _uniform(gen, blocks, 4.0, 20.0)), 1)
            add((starts + lengths / 2)[built], side * (half_width + setback + depth / 2)[built], size[built],
                BUILDING)
            hedges = blocks // 2
            size = torch.stack((_uniform(gen, hedges, 3.0, 12.0), _uniform(gen, hedges, 0.6, 1.2),
                                _uniform(gen, hedges, 0.5, 1.4)), 1)
            add(_uniform(gen, hedges, -60.0, 60.0), side * (half_width + 1.6 + size[:, 1] / 2), size, VEGETATION)

        trees = 40
        side, along = _sides(gen, trees), _uniform(gen, trees, -60.0, 60.0)
        trunk = _uniform(gen, trees, 2.0, 3.5)
        add(along, side * (half_width + 0.8), torch.stack((torch.full((trees,), 0.3),) * 2 + (trunk,), 1), POLE)
        crown = _uniform(gen, trees, 2.5, 5.0)
        add(along, side * (half_width + 0.8), torch.stack((crown, crown, 1.2 * crown), 1), VEGETATION,
            lift=trunk - 0.3)
        lamps = 10
        add(_uniform(gen, lamps, -60.0, 60.0), _sides(gen, lamps) * (half_width + 0.4),
            torch.tensor([[0.2, 0.2, 7.0]], dtype=torch.float64).expand(lamps, 3), POLE)

        parked = 16
        size = torch.stack((_uniform(gen, parked, 4.0, 5.0), _uniform(gen, parked, 1.8, 2.0),
                            _uniform(gen, parked, 1.4, 1.8)), 1)
        add(_uniform(gen, parked, -50.0, 50.0), _sides(gen, parked) * (half_width - 1.2), size, VEHICLE)

        moving = 8  # two lanes, both directions; the first two are a truck and a bus
        lane = _sides(gen, moving)
        size = torch.stack((_uniform(gen, moving, 4.0, 5.0), _uniform(gen, moving, 1.8, 2.0),
                            _uniform(gen, moving, 1.4, 1.8)), 1)
        size[:2] = torch.tensor([[10.0, 2.5, 3.4], [12.0, 2.6, 3.8]], dtype=torch.float64)
        along = _uniform(gen, moving, -50.0, 50.0)
        along = torch.where(along.abs() < 8.0, along + 16.0, along)  # not on top of the ego car
        add(along, lane * 2.0, size, VEHICLE, speed=-lane * _uniform(gen, moving, 4.0, 12.0))

        walkers = 10
        size = torch.stack((_uniform(gen, walkers, 0.5, 0.8), _uniform(gen, walkers, 0.5, 0.8),
                            _uniform(gen, walkers, 1.5, 1.9)), 1)
        across = _sides(gen, walkers) * (half_width + _uniform(gen, walkers, 0.3, 1.5))
        add(_uniform(gen, walkers, -40.0, 40.0), across, size, PEDESTRIAN, speed=_uniform(gen, walkers, -1.5, 1.5))

        self.center, self.half, self.yaw, self.velocity, self.kind = (torch.cat(f) for f in zip(*boxes))

    def _candidates(self, center: torch.Tensor, origin: torch.Tensor, heading: float, azimuths: int
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(box [Q], azimuth bin [Q]) pairs whose box spans the bin's azimuths as seen from ``origin``.

        Bin j covers azimuths [heading + j w, heading + (j + 1) w), w = 2 pi / azimuths.
        """
        c, s = torch.cos(self.yaw), torch.sin(self.yaw)
        signs = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], dtype=torch.float64)
        local = signs[None] * self.half[:, None, :2]  # [K, 4, 2] footprint corners
        corner_x = center[:, None, 0] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1] - origin[0]
        corner_y = center[:, None, 1] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1] - origin[1]
        mid = torch.atan2(center[:, 1] - origin[1], center[:, 0] - origin[0])
        delta = torch.remainder(torch.atan2(corner_y, corner_x) - mid[:, None] + math.pi, 2 * math.pi) - math.pi
        width = 2 * math.pi / azimuths
        first = torch.floor((mid + delta.amin(1) - heading) / width).long()
        count = (torch.floor((mid + delta.amax(1) - heading) / width).long() - first + 1).clamp(1, azimuths)
        box = torch.repeat_interleave(torch.arange(count.shape[0]), count)
        offset = torch.arange(box.shape[0]) - (torch.cumsum(count, 0) - count)[box]
        return box, torch.remainder(first[box] + offset, azimuths)

    def cast(self, gen: torch.Generator, origin: torch.Tensor, heading: float, direction: torch.Tensor,
             time: float) -> tuple[torch.Tensor, torch.Tensor]:
        """First returns of rays from ``origin`` [3] along ``direction`` [beams, A, 3] (unit; ray j of each
        beam in azimuth bin j, see ``_candidates``) at ``time`` s (<= 0: moving boxes shifted back).

        Returns (t [beams * A] in m, inf on a miss; surface class [beams * A]).
        """
        beams, azimuths = direction.shape[:2]
        direction = direction.reshape(-1, 3)
        t_ground = torch.where(direction[:, 2] < 0, (self.ground_z - origin[2]) / direction[:, 2],
                               torch.full_like(direction[:, 2], math.inf))
        center = self.center + self.velocity * time
        box, bin_ = self._candidates(center, origin, heading, azimuths)
        ray = (torch.arange(beams)[:, None] * azimuths + bin_[None, :]).reshape(-1)
        box = box.repeat(beams)
        # Slab test of each (ray, box) pair in the box's frame.
        c, s = torch.cos(self.yaw[box]), torch.sin(self.yaw[box])
        rel, d = origin[None, :] - center[box], direction[ray]
        p = torch.stack((c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]), 1)
        q = torch.stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]), 1)
        q = torch.where(q.abs() < 1e-12, torch.full_like(q, 1e-12), q)
        half = self.half[box]
        t1, t2 = (-half - p) / q, (half - p) / q
        t_near, t_far = torch.minimum(t1, t2).amax(1), torch.maximum(t1, t2).amin(1)
        foliage = self.kind[box] == VEGETATION
        depth = -FOLIAGE_DEPTH_M * torch.log1p(-torch.rand(t_near.shape[0], generator=gen, dtype=torch.float64))
        t_hit = torch.where(foliage, torch.minimum(t_near + depth, t_far), t_near)
        t_hit = torch.where((t_near <= t_far) & (t_near > 0), t_hit, torch.full_like(t_hit, math.inf))
        t = t_ground.scatter_reduce(0, ray, t_hit, "amin")
        kind = torch.full((t.shape[0],), GROUND, dtype=torch.long)
        won = t_hit == t[ray]
        kind[ray[won]] = self.kind[box[won]]
        return t, kind

    def ground_height(self, xyz: torch.Tensor) -> torch.Tensor:
        """Ground relief [R] at xyz [R, 3]: raised sidewalks and a gentle undulation (added to flat-ground hits)."""
        across = -math.sin(self.street_yaw) * xyz[:, 0] + math.cos(self.street_yaw) * xyz[:, 1]
        kerb = torch.where(across.abs() > self.half_width, 0.15, 0.0)
        phase_x, phase_y = self.ground_phase.tolist()
        wave = 0.1 * torch.sin(xyz[:, 0] / 6.3 + phase_x) * torch.sin(xyz[:, 1] / 8.1 + phase_y)
        return kerb + wave


def _sample_points(gen: torch.Generator, num_points: int) -> torch.Tensor:
    """One batch sample: [num_points, 5] float64 (x, y, z, intensity, dt) in the keyframe's frame."""
    scene = _Scene(gen)
    speed = float(_uniform(gen, 1, 3.0, 10.0))
    yaw_rate = float(_uniform(gen, 1, -0.1, 0.1))
    per_sweep = [num_points // NUM_SWEEPS + (k < num_points % NUM_SWEEPS) for k in range(NUM_SWEEPS)]
    elevation = torch.deg2rad(BEAM_ELEVATIONS_DEG)[:, None]
    azimuths = math.ceil(per_sweep[0] / NUM_BEAMS / 0.5)  # first guess: about half the rays return
    sweeps = []
    for k, wanted in enumerate(per_sweep):
        dt = k * SWEEP_PERIOD_S + (float(_uniform(gen, 1, -0.002, 0.002)) if k else 0.0)
        heading = -yaw_rate * dt
        origin = torch.tensor([-speed * dt * math.cos(heading), -speed * dt * math.sin(heading), 0.0],
                              dtype=torch.float64)
        while True:
            az = heading + (torch.arange(azimuths) + torch.rand(azimuths, generator=gen, dtype=torch.float64)
                            ) * (2 * math.pi / azimuths)
            el = elevation + 0.001 * torch.randn(NUM_BEAMS, azimuths, generator=gen, dtype=torch.float64)
            direction = torch.stack((el.cos() * az.cos(), el.cos() * az.sin(), el.sin()), -1)  # [beams, A, 3]
            t, kind = scene.cast(gen, origin, heading, direction, -dt)
            returned = (t > MIN_RANGE) & (t < MAX_RANGE)
            got = int(returned.sum())
            if got >= wanted:
                break
            azimuths = math.ceil(azimuths * wanted / max(got, 1) * 1.05)
        # Random return drop-outs bring the count to exactly ``wanted``; the scan order is kept.
        keep = torch.nonzero(returned).squeeze(1)
        keep = keep[torch.randperm(keep.shape[0], generator=gen)[:wanted].sort().values]
        t, kind = t[keep] + RANGE_NOISE_M * torch.randn(wanted, generator=gen, dtype=torch.float64), kind[keep]
        xyz = origin + t[:, None] * direction.reshape(-1, 3)[keep]
        xyz[:, 2] += torch.where(kind == GROUND, scene.ground_height(xyz), 0.0)
        gain = torch.exp(0.5 * torch.randn(wanted, generator=gen, dtype=torch.float64))
        intensity = _BASE_INTENSITY[kind] * gain
        retro = torch.rand(wanted, generator=gen) < 0.01  # plates, signs, lane markings
        intensity = torch.where(retro, intensity + 150.0, intensity).clamp(0.0, 255.0)
        sweeps.append(torch.cat((xyz, intensity[:, None], torch.full((wanted, 1), dt, dtype=torch.float64)), 1))
    return torch.cat(sweeps)


def check_size(size: str) -> str:
    if size not in SIZES:
        raise ValueError(f"size: expected one of {', '.join(SIZES)}, got {size!r}")
    return size


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run with one torch thread: for small tensors one thread beats paying OpenMP fork/join on each op
    (and on a shared 2-core machine, contention makes that far worse)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@functools.lru_cache(maxsize=4)
def _points(device: str, size: str, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    total = SIZES[check_size(size)]
    counts = [total // BATCH_SIZE + (b < total % BATCH_SIZE) for b in range(BATCH_SIZE)]
    samples = []
    with one_thread():
        for b, count in enumerate(counts):
            gen = torch.Generator().manual_seed(seed * 1_000_003 + b)
            samples.append(_sample_points(gen, count))
    points = torch.cat(samples).to(torch.float32)
    batch_idx = torch.repeat_interleave(torch.arange(BATCH_SIZE, dtype=torch.int32), torch.tensor(counts))
    return points.to(device), batch_idx.to(device)


def lidar_points(device: torch.device | str = "cpu", size: str = "full", seed: int = 0
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (points float32 [P, 5] as (x, y, z, intensity, dt), batch_idx int32 [P] in {0, 1}, samples in order).

    P = SIZES[size] over the batch of 2; a few points (far ground, tall walls) fall outside POINT_RANGE.
    """
    return _points(str(torch.device(device)), size, seed)


@functools.lru_cache(maxsize=4)
def _voxelization(device: str, size: str, seed: int) -> Voxelization:
    points, batch_idx = _points(device, size, seed)
    # The reference backend, so that every backend's benchmark sees the same voxels.
    return voxelize(points, batch_idx, POINT_RANGE, VOXEL_SIZE, backend="reference")


def lidar_voxelization(device: torch.device | str = "cpu", size: str = "full", seed: int = 0) -> Voxelization:
    """The ``lidar_points`` voxelized with VOXEL_SIZE over POINT_RANGE (grid GRID_SHAPE)."""
    return _voxelization(str(torch.device(device)), size, seed)


@functools.lru_cache(maxsize=4)
def _voxels(device: str, size: str, seed: int, channels: int) -> SparseVoxels:
    vox = _voxelization(device, size, seed)
    gen = torch.Generator().manual_seed(seed + 7)
    features = torch.randn(vox.coords.shape[0], channels, generator=gen).to(device)
    return SparseVoxels(features, vox.coords, vox.spatial_shape, BATCH_SIZE, validate=False)


def lidar_voxels(device: torch.device | str = "cpu", size: str = "full", seed: int = 0,
                 channels: int = FEATURE_CHANNELS) -> SparseVoxels:
    """SparseVoxels of ``lidar_voxelization`` with random float32 features [N, channels].

    N = 54,756 at full size, seed 0 (12,513 quick)."""
    return _voxels(str(torch.device(device)), size, seed, channels)


if __name__ == "__main__":
    for name in SIZES:
        pts, bidx = lidar_points("cpu", name)
        vox = lidar_voxelization("cpu", name)
        print(f"{name}: {pts.shape[0]:,} points, {vox.coords.shape[0]:,} voxels, {vox.num_dropped:,} points "
              f"outside the range; per sample {torch.bincount(bidx.long()).tolist()} points, "
              f"{torch.bincount(vox.coords[:, 0].long()).tolist()} voxels")
