"""The whole UniLION backbone on procedural-world frames: forward and backward for L, LT, LC, LCT with one set of
weights, gradients per module, an empty sample, the temporal memory inside the assembly (use, resets), camera voxels
inside the camera frusta, output shape, seeded determinism. ``tiny`` (64x176 images) on the CPU always; the paper
configs (``paper_lc``: ResNet-50 at 256x704, ``paper_lct``: Swin-T at 384x1056) on CUDA where a GPU is present."""

from __future__ import annotations

import contextlib
import dataclasses
import gc
from typing import NamedTuple

import pytest
import torch

from unilion.data.augment import AugmentConfig
from unilion.data.augment_image import ImageAugConfig
from unilion.data.collate import Batch, collate
from unilion.data.dataset import DatasetItem, DrivingDataset
from unilion.data.world import ProceduralDataset, SceneConfig
from unilion.data.world.camera import CameraConfig
from unilion.data.world.lidar import LidarConfig
from unilion.model.config import load_config
from unilion.model.drop_path import DropPath
from unilion.model.unilion_backbone import INPUT_SETS, UniLIONBackbone, normalize_inputs

MODULES = ("lidar", "camera", "temporal", "backbone3d", "bev")


class Setting(NamedTuple):
    """A config on a device, with the image size the frames are cropped to and the world they come from."""

    config: str
    device: str
    image_size: tuple[int, int]
    world: SceneConfig

    @property
    def overrides(self) -> dict:
        return {"camera": {"image_size": list(self.image_size)}}

    @property
    def exact(self) -> bool:
        """Bitwise-reproducible runs: on the CPU. CUDA sums with atomics, whose order varies between runs."""
        return self.device == "cpu"


def paper(config: str) -> Setting:
    height, width = load_config(config).camera.image_size
    # 360 firings per revolution and no past sweeps (~1e4 voxels): the paper's network, a light frame
    world = SceneConfig(num_frames=4, num_sweeps=0, lidar=LidarConfig(azimuth_steps=360),
                        camera=CameraConfig(width, round(width * 9 / 16)))
    return Setting(config, "cuda", (height, width), world)


# A sparse LiDAR (180 firings per revolution, no past sweeps: ~2k voxels) and small renders keep tiny fast.
TINY = Setting("tiny", "cpu", (64, 176), SceneConfig(num_frames=4, num_sweeps=0, lidar=LidarConfig(azimuth_steps=180),
                                                    camera=CameraConfig(176, 96)))
SETTINGS = [TINY] + ([paper("paper_lc"), paper("paper_lct")] if torch.cuda.is_available() else [])

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def build(setting: Setting = TINY, seed: int = 0, **overrides) -> UniLIONBackbone:
    torch.manual_seed(seed)
    return UniLIONBackbone.from_config(setting.config, {**setting.overrides, **overrides}).to(setting.device)


@pytest.fixture(scope="module", params=SETTINGS, ids=lambda s: f"{s.config}-{s.device}")
def setting(request: pytest.FixtureRequest) -> Setting:
    return request.param


@pytest.fixture(scope="module")
def model(setting: Setting) -> UniLIONBackbone:
    return build(setting)


@pytest.fixture(autouse=True)
def release_cuda_memory():
    """After each test, hand the CUDA memory a paper-config test held back to the driver (Warp allocates its
    own, outside PyTorch's cache)."""
    yield
    if torch.cuda.is_available():
        gc.collect()
        torch.cuda.empty_cache()


def input_sets(model: UniLIONBackbone) -> list[str]:
    """The input sets the model's config has branches for (paper_lc: no temporal memory)."""
    return [s for s in INPUT_SETS if ("C" not in s or model.camera is not None)
            and ("T" not in s or model.temporal is not None)]


def voxel_centres(model: UniLIONBackbone, coords: torch.Tensor) -> torch.Tensor:
    """float64 [N, 3] (x, y, z) centres in metres of int coords [N, 4] (b, z, y, x) on the model's grid."""
    grid = model.config.grid
    low = torch.tensor(grid.point_range[:3], dtype=torch.float64, device=coords.device)
    size = torch.tensor(grid.voxel_size, dtype=torch.float64, device=coords.device)
    return (coords[:, [3, 2, 1]].to(torch.float64) + 0.5) * size + low


@contextlib.contextmanager
def without_drop_path(model: UniLIONBackbone):
    """Stochastic depth off: with one sample, a dropped residual branch leaves its layer without gradients."""
    paths = [(m, m.p) for m in model.modules() if isinstance(m, DropPath)]
    for m, _ in paths:
        m.p = 0.0
    try:
        yield
    finally:
        for m, p in paths:
            m.p = p


@pytest.fixture(scope="module")
def items(setting: Setting) -> dict[str, list[DatasetItem]]:
    """Dataset items (test-time augmentation: images resized / cropped to the setting's size) of two scenes."""
    aug = AugmentConfig(train=False, image=ImageAugConfig(final_size=setting.image_size))
    world = setting.world
    first = DrivingDataset(ProceduralDataset(None, "train", num_scenes=1, first_seed=1, config=world), aug)
    other = DrivingDataset(ProceduralDataset(None, "train", num_scenes=1, first_seed=2,
                                             config=dataclasses.replace(world, num_frames=1)), aug)
    return {"a": [first[i] for i in range(world.num_frames)], "b": [other[0]]}


def batch_of(setting: Setting, *frames: DatasetItem) -> Batch:
    return collate(list(frames)).to(setting.device)


def assert_same(setting: Setting, actual: torch.Tensor, expected: torch.Tensor) -> None:
    if setting.exact:
        assert torch.equal(actual, expected)
    else:
        torch.testing.assert_close(actual, expected, rtol=1e-4, atol=1e-5)


def without_points(item: DatasetItem) -> DatasetItem:
    sample = dataclasses.replace(item.frame.sample, points=item.frame.sample.points[:0])
    return dataclasses.replace(item, frame=dataclasses.replace(item.frame, sample=sample))


def grads_by_module(model: UniLIONBackbone) -> dict[str, str]:
    """Per top-level module: "none" (no parameter got a gradient), "zero" (all got zeros), "all" (every parameter
    got a non-zero gradient), "partial", or "absent" (a branch the config does not have)."""
    out = {}
    for name in MODULES:
        module = getattr(model, name)
        if module is None:
            out[name] = "absent"
            continue
        states = {"none" if p.grad is None else "zero" if not p.grad.any() else "all" for p in module.parameters()}
        out[name] = states.pop() if len(states) == 1 else "partial"
    return out


def test_input_sets_forward_backward_with_shared_weights(setting, model, items):
    """One model runs L, LT, LC, LCT (those its config has); every module that takes part gets a gradient in every
    parameter (stochastic depth off); the camera encoder gets none without C and the temporal Linear none without
    T (zero on a frame without memory). With checkpointed 3D blocks too."""
    frames = [batch_of(setting, it) for it in items["a"][:2]]
    model.train()
    weights = {k: v.clone() for k, v in model.state_dict().items() if "running" not in k and "tracked" not in k}
    sets = input_sets(model)
    assert sets == (list(INPUT_SETS) if setting.config != "paper_lc" else ["L", "LC"])
    default = model.checkpoint_blocks
    # tiny runs with and without block checkpointing; the paper configs as they are set (paper_lct checkpoints)
    for checkpoint in ([default] if setting.device == "cuda" else [False, True]):
        model.checkpoint_blocks = checkpoint
        # drop path stays off through backward too: a checkpointed block recomputes its forward there
        with without_drop_path(model):
            for inputs in sets:
                check_input_set(model, frames, inputs)
    model.checkpoint_blocks = default
    model.zero_grad(set_to_none=True)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in weights.items())


def check_input_set(model: UniLIONBackbone, frames: list[Batch], inputs: str) -> None:
    """Two frames with ``inputs`` after a memory reset: outputs, counts, and which modules get gradients."""
    model.reset_memory()
    for k, batch in enumerate(frames):
        model.zero_grad(set_to_none=True)
        out = model(batch, inputs)
        assert out.inputs == inputs
        assert out.bev.shape == (1, model.out_channels, *model.bev_shape)
        assert torch.isfinite(out.bev).all()
        assert (out.counts["camera"] > 0) == ("C" in inputs) and out.counts["lidar"] > 0
        assert (out.counts["temporal"] > 0) == ("T" in inputs and k == 1)
        assert out.temporal_used.tolist() == [("T" in inputs and k == 1)]
        assert (out.depth_loss is not None) == ("C" in inputs)
        loss = out.bev.square().mean() + (out.depth_loss if out.depth_loss is not None else 0.0)
        loss.backward()
        grads = grads_by_module(model)
        assert grads["lidar"] == grads["backbone3d"] == grads["bev"] == "all", (inputs, k, grads)
        assert grads["camera"] == ("all" if "C" in inputs else "none"), (inputs, k, grads)
        if model.temporal is not None:
            assert grads["temporal"] == ("none" if "T" not in inputs else "all" if k == 1 else "zero"), (inputs, k)


def test_output_shape_matches_config(setting, model, items):
    config = load_config(setting.config, setting.overrides)
    assert model.out_channels == config.bev.out_channels and model.bev_shape == config.bev_shape
    expected_bev, expected_xy = ((96, (64, 64)), (128, 128)) if setting.config == "tiny" else ((384, (180, 180)), (360, 360))
    assert (config.bev.out_channels, config.bev_shape) == expected_bev
    model.eval()
    with torch.no_grad():
        out = model(batch_of(setting, items["a"][0]), "L")
    assert out.bev.shape == (1, config.bev.out_channels, *config.bev_shape)
    assert out.voxels.spatial_shape == (config.output_z, *config.grid.spatial_shape[1:])
    assert config.grid.spatial_shape[1:] == expected_xy
    assert out.voxels.num_channels == config.dim


def test_batch_with_an_empty_sample(setting, model, items):
    """Slot 1 has no LiDAR points: L gives it no voxels at all, LC / LCT camera (and temporal) voxels only;
    forward and backward run, and its memory slot stores what it had."""
    a = items["a"]
    first, second = (batch_of(setting, a[k], without_points(a[k])) for k in (0, 1))
    assert int((second.points[:, 0] == 1).sum()) == 0
    full = input_sets(model)[-1]  # LCT, or LC without a temporal memory
    model.train()
    model.reset_memory()
    # a batch of 2 at the paper config trains with block checkpointing (paper_lct needs ~80 GB without it)
    model.checkpoint_blocks = setting.config != "tiny"
    with torch.no_grad():
        model(first, full)
    if model.temporal is not None:
        stored_camera_only = model.temporal.slot(1).world_xyz.shape[0]
        assert stored_camera_only > 0
    out = model(second, full)
    out.bev.square().mean().backward()
    assert out.bev.shape[0] == 2 and torch.isfinite(out.bev).all()
    assert out.temporal_used.tolist() == ([True, True] if model.temporal is not None else [False, False])
    lidar = model.encode_lidar(second).coords
    assert int((lidar[:, 0] == 1).sum()) == 0 and int((lidar[:, 0] == 0).sum()) > 0
    assert int((out.voxels.coords[:, 0] == 1).sum()) > 0  # camera (+ temporal) voxels of slot 1
    assert all(p.grad is not None for p in model.parameters())
    del out

    model.zero_grad(set_to_none=True)
    out = model(second, "L")
    out.bev.square().mean().backward()
    assert torch.isfinite(out.bev).all() and int((out.voxels.coords[:, 0] == 1).sum()) == 0
    model.zero_grad(set_to_none=True)
    model.checkpoint_blocks = False


def test_temporal_memory_is_used_and_resets(setting, model, items):
    if model.temporal is None:
        pytest.skip(f"{setting.config} has no temporal memory (paper_lct runs this test)")
    a, b = items["a"], items["b"]
    model.eval()
    model.reset_memory()
    with torch.no_grad():
        out0 = model(batch_of(setting, a[0]), "LT")
        assert out0.temporal_used.tolist() == [False] and out0.counts["temporal"] == 0
        stored = model.temporal.slot(0)
        assert stored.world_xyz.shape[0] == out0.counts["merged"]  # the merged input is stored
        assert not stored.features.requires_grad

        out1 = model(batch_of(setting, a[1]), "LT")
        assert out1.temporal_used.tolist() == [True]
        assert 0.5 * out0.counts["merged"] < out1.counts["temporal"] <= out0.counts["merged"]
        assert out1.counts["merged"] < out1.counts["lidar"] + out1.counts["temporal"]  # aligned sites coincide
        plain = model(batch_of(setting, a[1]), "L")  # L neither reads nor writes the memory
        assert model.temporal.slot(0).timestamp == int(a[1].frame.sample.timestamp)
        assert not torch.allclose(plain.bev, out1.bev)

        assert model(batch_of(setting, b[0]), "LT").temporal_used.tolist() == [False]  # a new scene in the slot
        assert model(batch_of(setting, a[2]), "LT").temporal_used.tolist() == [False]  # and back: reset again
        late = batch_of(setting, a[3])
        late.timestamp = late.timestamp + 2_500_000  # 3 s after frame 2
        out = model(late, "LT")
        assert out.temporal_used.tolist() == [False] and out.counts["temporal"] == 0
        model.reset_memory()
        assert model.temporal.slot(0) is None


def camera_hits(batch: Batch, centres: torch.Tensor, depth_range: tuple[float, float], radius: float) -> torch.Tensor:
    """bool (N, 6): voxel centre (augmented LiDAR frame, float64 [N, 3], sample 0) inside camera k's frustum of
    ``batch``, give or take a voxel of ``radius`` m and one feature cell (8 px)."""
    h, w = batch.images.shape[-2:]
    lidar = centres @ torch.linalg.inv(batch.bda[0])[:3, :3].T + torch.linalg.inv(batch.bda[0])[:3, 3]
    hits = []
    for k in range(batch.cam2lidar.shape[1]):
        lidar2cam = torch.linalg.inv(batch.cam2lidar[0, k])
        cam = lidar @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
        depth = cam[:, 2]
        pix = cam @ batch.cam_intrinsics[0, k].T
        uv1 = torch.cat([pix[:, :2] / depth.clamp(min=1e-3)[:, None], torch.ones_like(depth)[:, None]], 1)
        uv = uv1 @ batch.img_aug_rot[0, k].T + batch.img_aug_trans[0, k]
        scale = float(torch.linalg.matrix_norm(batch.img_aug_rot[0, k, :2, :2], 2))
        focal = float(batch.cam_intrinsics[0, k, 0, 0])
        margin = scale * focal * radius / (depth - radius).clamp(min=0.1) + 8.0
        inside = ((depth > depth_range[0] - radius) & (depth < depth_range[1] + radius)
                  & (uv[:, 0] > -margin) & (uv[:, 0] < w + margin) & (uv[:, 1] > -margin) & (uv[:, 1] < h + margin))
        hits.append(inside)
    return torch.stack(hits, 1)


@pytest.fixture(scope="module")
def augmented_item(setting: Setting) -> DatasetItem:
    """Frame 1 of scene "a" with train-time augmentation: BEV rotation / scale / flip (bda) and per-camera image
    resize / crop / flip / rotation."""
    aug = AugmentConfig(train=True, image=ImageAugConfig(final_size=setting.image_size))
    dataset = ProceduralDataset(None, "train", num_scenes=1, first_seed=1, config=setting.world)
    return DrivingDataset(dataset, aug, seed=5)[1]


@pytest.mark.parametrize("augmented", [False, True])
def test_camera_branch_contributes_voxels_where_the_cameras_see(setting, model, items, augmented_item, augmented):
    batch = batch_of(setting, augmented_item if augmented else items["a"][1])
    if augmented:
        assert not torch.allclose(batch.bda[0].cpu(), torch.eye(4, dtype=torch.float64))
    model.eval()
    with torch.no_grad():
        out = model(batch, "LC")
        lidar_only = model(batch, "L")
    cam = out.camera.voxels
    assert cam.num_voxels > 0 and out.counts["merged"] > out.counts["lidar"]
    assert not torch.allclose(out.bev, lidar_only.bev)
    centres = voxel_centres(model, cam.coords)
    size = torch.tensor(model.config.grid.voxel_size, dtype=torch.float64)
    radius = float(size.norm()) / 2
    start, stop, _ = model.config.camera.depth_bins
    hits = camera_hits(batch, centres, (start, stop), radius)
    assert hits.any(1).all(), f"{int((~hits.any(1)).sum())} camera voxels outside every camera"
    assert hits.sum(0).min() > 0  # every camera lifts something
    # the LiDAR voxels are not confined so: the check can fail (e.g. points above every camera's view)
    lidar_hits = camera_hits(batch, voxel_centres(model, model.encode_lidar(batch).coords), (start, stop), radius)
    assert not lidar_hits.any(1).all()


def test_same_seed_same_output(setting, items):
    batch = batch_of(setting, items["a"][1])
    first, second = build(setting, seed=3), build(setting, seed=3)
    assert all(torch.equal(v, second.state_dict()[k]) for k, v in first.state_dict().items())
    outs = []
    for m in (first, second):
        m.train()
        torch.manual_seed(11)  # drop path
        outs.append(m(batch, "LC").bev)
    assert_same(setting, outs[1], outs[0])
    del second
    other = build(setting, seed=4)
    assert not torch.equal(other.state_dict()["lidar.pfn_layers.0.linear.weight"],
                           first.state_dict()["lidar.pfn_layers.0.linear.weight"])


def test_block_checkpointing_gives_the_same_output_and_gradients(setting, model, items, monkeypatch):
    batch = batch_of(setting, items["a"][1])
    model.train()
    calls = []
    real = torch.utils.checkpoint.checkpoint
    # checkpoint replays the RNG (drop path) only of its tensor arguments' devices: it must be given one
    has_tensor = lambda args: any(isinstance(v, torch.Tensor) and v.device.type == setting.device for v in args)
    monkeypatch.setattr(torch.utils.checkpoint, "checkpoint",
                        lambda *a, **k: calls.append(has_tensor(a)) or real(*a, **k))
    results = []
    for checkpoint in (False, True):
        model.checkpoint_blocks = checkpoint
        model.zero_grad(set_to_none=True)
        torch.manual_seed(7)  # drop path; the recompute replays it
        out = model(batch, "L")
        out.bev.square().mean().backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((out.bev.detach(), grads))
    model.checkpoint_blocks = False
    model.zero_grad(set_to_none=True)
    (bev0, grads0), (bev1, grads1) = results
    assert len(calls) == model.backbone3d.num_blocks and all(calls)  # only the checkpointed run, once per block
    assert_same(setting, bev1, bev0)
    assert grads0.keys() == grads1.keys() and any(n.startswith("backbone3d.blocks.") for n in grads1)
    for name in grads0:
        tol = {} if setting.exact else {"rtol": 1e-3, "atol": 1e-5}
        torch.testing.assert_close(grads1[name], grads0[name], **({"rtol": 1e-4, "atol": 1e-6} | tol), msg=name)


def test_input_set_names_and_missing_branches():
    assert normalize_inputs("cl") == "LC" and normalize_inputs("TCL") == "LCT"
    for bad in ("", "C", "LX", "LL", "T"):
        with pytest.raises(ValueError):
            normalize_inputs(bad)
    lidar_only = build(camera={"enabled": False}, temporal={"enabled": False})
    assert lidar_only.camera is None and lidar_only.temporal is None and lidar_only.default_inputs == "L"
    for inputs in ("LC", "LT"):
        with pytest.raises(ValueError, match="enabled = false"):
            lidar_only.check_inputs(inputs)
    assert lidar_only.out_channels == 96


def test_cuda_sum_order_gives_the_cpu_output(setting, items, monkeypatch):
    """The CUDA ways of summing voxel rows (scatter_reduce's stable-sort segments, the lift's stable-sort grouping),
    forced on the CPU, give the CPU path's backbone output bit for bit: both add each voxel's rows in row order."""
    from unilion.kernels import warp_common as wc

    if setting.device != "cpu":
        pytest.skip("a CPU comparison: the tiny setting runs it")
    batch = batch_of(setting, items["a"][1])
    model = build(setting)
    model.eval()
    with torch.no_grad():
        plain = model(batch, "LC").bev
        monkeypatch.setattr(wc, "SORTED_GROUPING", {"cpu", "cuda"})
        sorted_sums = model(batch, "LC").bev
    assert torch.equal(sorted_sums, plain)
