"""Model configuration: YAML files (data, read with ``yaml.safe_load``) -> validated, frozen nested dataclasses.

Shipped configs live in ``unilion/model/configs/*.yaml`` (``available_configs()`` lists them):
``paper_lc`` (ResNet-50, 256x704), ``paper_lc_swin`` (Swin-T, 384x1056), ``paper_lct`` (Swin-T, temporal),
``paper_lct_r50`` (ResNet-50, temporal) and ``tiny`` (small grid, dim 32, for the CPU).

A file may name ``base: <config name or path>``: the base is loaded first and this file's keys are merged
over it (nested mappings merge key by key; lists and scalars replace). Every key must be a field of the
section it is in: an unknown key raises ``ValueError`` naming its dotted path (``camera.imagesize``).
Window / down-scale triples are ``(x, y, z)`` as the paper writes them; the grid shape is ``(Z, Y, X)``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Union

import yaml

from unilion.autograd.camera_geometry import num_depth_bins
from unilion.autograd.voxelize import check_grid

__all__ = [
    "BEVConfig", "Backbone3DConfig", "CameraConfig", "ConfigError", "GridConfig", "LidarConfig", "MambaConfig", "ModelConfig",
    "TemporalConfig", "VoxelGenerationConfig", "available_configs", "config_from_dict", "config_to_dict",
    "load_config",
]

IMAGE_BACKBONES = ("resnet18", "resnet34", "resnet50", "swin_t")
NORMS = ("batch", "layer")


class ConfigError(ValueError):
    """A config value or key is invalid; the message starts with the key's dotted path."""


@dataclass(frozen=True)
class GridConfig:
    """Scene range (x0, y0, z0, x1, y1, z1) in metres (half-open) and voxel size (vx, vy, vz)."""

    point_range: tuple[float, float, float, float, float, float] = (-54.0, -54.0, -3.0, 54.0, 54.0, 5.0)
    voxel_size: tuple[float, float, float] = (0.3, 0.3, 0.25)

    def __post_init__(self) -> None:
        try:
            check_grid(self.point_range, self.voxel_size)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"grid: {error}") from None

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        """(Z, Y, X) of the voxel grid, as ``unilion.autograd.grid_shape`` rounds it."""
        return check_grid(self.point_range, self.voxel_size)[2]


@dataclass(frozen=True)
class LidarConfig:
    """Dynamic VFE (SPEC 4.1): ``in_channels`` point features (x, y, z, intensity, dt) + 6 offsets -> PFN layers
    with ``num_filters`` outputs (the last one must be the model ``dim``)."""

    in_channels: int = 5
    num_filters: tuple[int, ...] = (128, 128)
    norm: str = "batch"

    def __post_init__(self) -> None:
        _positive("lidar.in_channels", self.in_channels, minimum=3)
        if not self.num_filters:
            raise ConfigError("lidar.num_filters: expected at least one PFN layer")
        for width in self.num_filters[:-1]:
            if width % 2:
                raise ConfigError(f"lidar.num_filters: non-last PFN widths must be even (half is the per-point "
                                  f"part), got {list(self.num_filters)}")
        _choice("lidar.norm", self.norm, NORMS)


@dataclass(frozen=True)
class CameraConfig:
    """Camera encoder (SPEC 4.2). ``weights``: a local file for the image backbone (torchvision parameter
    names; ``.pt``/``.pth`` or ``.safetensors``), None = random init. ``image_size`` (H, W), multiples of 8."""

    enabled: bool = True
    backbone: str = "resnet50"
    weights: str | None = None
    image_size: tuple[int, int] = (256, 704)
    num_cameras: int = 6
    fpn_channels: int = 256
    depth_channels: int = 64  # output channels of the LiDAR-depth branch
    depth_bins: tuple[float, float, float] = (1.0, 60.0, 0.5)  # (start, stop, step): arange, 118 bins
    top_k: int = 4
    depth_loss_weight: float = 0.05
    feature_stride: int = 8

    def __post_init__(self) -> None:
        _choice("camera.backbone", self.backbone, IMAGE_BACKBONES)
        for name in ("num_cameras", "fpn_channels", "depth_channels", "top_k"):
            _positive(f"camera.{name}", getattr(self, name))
        if any(s <= 0 or s % 8 for s in self.image_size):
            raise ConfigError(f"camera.image_size: expected positive multiples of 8 (H, W), got "
                              f"{list(self.image_size)}")
        if self.feature_stride != 8:
            raise ConfigError(f"camera.feature_stride: only stride 8 is implemented, got {self.feature_stride}")
        start, stop, step = self.depth_bins
        if step <= 0 or stop <= start or start <= 0:
            raise ConfigError(f"camera.depth_bins: expected (start, stop, step) with 0 < start < stop, step > 0, "
                              f"got {list(self.depth_bins)}")
        if self.top_k > self.num_depth_bins:
            raise ConfigError(f"camera.top_k: expected at most the {self.num_depth_bins} depth bins, got {self.top_k}")
        if self.depth_loss_weight < 0:
            raise ConfigError(f"camera.depth_loss_weight: expected >= 0, got {self.depth_loss_weight}")

    @property
    def num_depth_bins(self) -> int:
        """D = len(arange(start, stop, step)) (118 for the paper's 1.0-60.0 m every 0.5 m)."""
        return num_depth_bins(self.depth_bins)


@dataclass(frozen=True)
class MambaConfig:
    """Bidirectional Mamba operator (SPEC 4.3); dt_rank = ceil(dim / 16)."""

    d_state: int = 16
    d_conv: int = 4
    expand: int = 2

    def __post_init__(self) -> None:
        for name in ("d_state", "d_conv", "expand"):
            _positive(f"backbone3d.mamba.{name}", getattr(self, name))


@dataclass(frozen=True)
class VoxelGenerationConfig:
    """Voxel generation after each block (SPEC 4.6): top ``ratio`` voxels per sample by mean feature, one copy
    with zero features at each (x, y, z) offset, clamped to the grid."""

    enabled: bool = True
    ratio: float = 0.2
    offsets: tuple[tuple[int, int, int], ...] = ((-1, -1, 0), (1, 1, 0), (1, -1, 0), (-1, 1, 0))

    def __post_init__(self) -> None:
        if not 0.0 <= self.ratio <= 1.0:
            raise ConfigError(f"backbone3d.voxel_generation.ratio: expected a fraction in [0, 1], got {self.ratio}")


@dataclass(frozen=True)
class Backbone3DConfig:
    """UniLION 3D backbone (SPEC 4.4-4.6). Per block i: ``windows[i]`` (x, y, z) and ``group_sizes[i]``; inside a
    block the 2 encoder stages merge by ``block_down_scale``; after a block, SFD + merge by ``z_down_scale``
    and voxel generation; then the output layer (``output_window``, ``output_group_size``)."""

    operator: str = "mamba"
    num_blocks: int = 4
    windows: tuple[tuple[int, int, int], ...] = ((13, 13, 32), (13, 13, 16), (13, 13, 8), (13, 13, 4))
    group_sizes: tuple[int, ...] = (4096, 2048, 1024, 512)
    block_down_scale: tuple[int, int, int] = (2, 2, 2)
    z_down_scale: tuple[int, int, int] = (1, 1, 2)
    output_window: tuple[int, int, int] = (13, 13, 2)
    output_group_size: int = 256
    drop_path: float = 0.2
    # recompute each block in the backward instead of keeping its activations (training memory; the model's
    # ``checkpoint_blocks`` switch starts from this)
    checkpoint_blocks: bool = False
    mamba: MambaConfig = field(default_factory=MambaConfig)
    voxel_generation: VoxelGenerationConfig = field(default_factory=VoxelGenerationConfig)

    def __post_init__(self) -> None:
        if not self.operator:  # a name in the 3D backbone's operator registry ("mamba"; RWKV later)
            raise ConfigError("backbone3d.operator: expected an operator name, got ''")
        _positive("backbone3d.num_blocks", self.num_blocks)
        for name in ("windows", "group_sizes"):
            if len(getattr(self, name)) != self.num_blocks:
                raise ConfigError(f"backbone3d.{name}: expected one entry per block ({self.num_blocks}), got "
                                  f"{len(getattr(self, name))}")
        for name, triples in (("windows", self.windows), ("block_down_scale", (self.block_down_scale,)),
                              ("z_down_scale", (self.z_down_scale,)), ("output_window", (self.output_window,))):
            if any(v <= 0 for t in triples for v in t):
                raise ConfigError(f"backbone3d.{name}: expected positive sizes, got {list(triples)}")
        for size in (*self.group_sizes, self.output_group_size):
            _positive("backbone3d.group_sizes", size)
        if not 0.0 <= self.drop_path < 1.0:
            raise ConfigError(f"backbone3d.drop_path: expected a probability in [0, 1), got {self.drop_path}")


@dataclass(frozen=True)
class TemporalConfig:
    """Temporal memory bank (SPEC 4.7): ``enabled`` builds it; resets after ``max_gap`` seconds or a new scene."""

    enabled: bool = False
    num_frames: int = 4  # streaming clip length at train time
    max_gap: float = 2.0

    def __post_init__(self) -> None:
        _positive("temporal.num_frames", self.num_frames)
        if self.max_gap <= 0:
            raise ConfigError(f"temporal.max_gap: expected seconds > 0, got {self.max_gap}")


@dataclass(frozen=True)
class BEVConfig:
    """BEV backbone (SPEC 4.8): ResSECOND (``layer_nums`` extra blocks, ``layer_strides``, ``num_filters`` per
    level) + SECONDFPN (``upsample_strides``, < 1 = strided conv, ``num_upsample_filters``)."""

    layer_nums: tuple[int, ...] = (1, 2, 2)
    layer_strides: tuple[int, ...] = (1, 2, 2)
    num_filters: tuple[int, ...] = (128, 128, 256)
    upsample_strides: tuple[float, ...] = (0.5, 1.0, 2.0)
    num_upsample_filters: tuple[int, ...] = (128, 128, 128)

    def __post_init__(self) -> None:
        levels = len(self.layer_nums)
        for name in ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"):
            if len(getattr(self, name)) != levels:
                raise ConfigError(f"bev.{name}: expected one entry per level ({levels}), got "
                                  f"{len(getattr(self, name))}")
        if any(n < 0 for n in self.layer_nums):
            raise ConfigError(f"bev.layer_nums: expected counts >= 0, got {list(self.layer_nums)}")
        for name in ("layer_strides", "num_filters", "num_upsample_filters"):
            if any(v <= 0 for v in getattr(self, name)):
                raise ConfigError(f"bev.{name}: expected positive values, got {list(getattr(self, name))}")
        for s in self.upsample_strides:
            if s <= 0 or (s >= 1 and s != int(s)) or (s < 1 and abs(1 / s - round(1 / s)) > 1e-6):
                raise ConfigError(f"bev.upsample_strides: expected integers or 1/integers, got "
                                  f"{list(self.upsample_strides)}")
        # all levels must land on one resolution to be concatenated
        scales = {math.prod(self.layer_strides[: i + 1]) / self.upsample_strides[i] for i in range(levels)}
        if len(scales) != 1:
            raise ConfigError(f"bev.upsample_strides: levels end at different strides {sorted(scales)}")

    @property
    def out_stride(self) -> float:
        """BEV output stride relative to the height-compressed map (2 for the paper: 360 -> 180)."""
        return self.layer_strides[0] / self.upsample_strides[0]

    @property
    def out_channels(self) -> int:
        return sum(self.num_upsample_filters)


@dataclass(frozen=True)
class ModelConfig:
    """The whole UniLION backbone: grid, LiDAR / camera encoders, 3D backbone, temporal memory, BEV."""

    name: str = "unnamed"
    dim: int = 128
    grid: GridConfig = field(default_factory=GridConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    backbone3d: Backbone3DConfig = field(default_factory=Backbone3DConfig)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    bev: BEVConfig = field(default_factory=BEVConfig)

    def __post_init__(self) -> None:
        _positive("dim", self.dim)
        if self.lidar.num_filters[-1] != self.dim:
            raise ConfigError(f"lidar.num_filters: the last PFN width must be dim = {self.dim}, got "
                              f"{list(self.lidar.num_filters)}")
        z_size, y_size, x_size = self.grid.spatial_shape
        z_scale = self.backbone3d.z_down_scale[2] ** self.backbone3d.num_blocks
        if z_size % z_scale:
            raise ConfigError(f"backbone3d.z_down_scale: grid Z = {z_size} is not divisible by {z_scale} "
                              f"(z down-scale ** num_blocks)")
        if y_size % 2 or x_size % 2:
            raise ConfigError(f"grid: expected even X and Y for the BEV output at stride 2, got (Z, Y, X) = "
                              f"{self.grid.spatial_shape}")

    @property
    def output_z(self) -> int:
        """Z of the 3D backbone's output (2 for the paper: 32 / 2**4)."""
        return self.grid.spatial_shape[0] // self.backbone3d.z_down_scale[2] ** self.backbone3d.num_blocks

    @property
    def bev_in_channels(self) -> int:
        """Channels after height compression: dim * output Z (256 for the paper)."""
        return self.dim * self.output_z

    @property
    def bev_shape(self) -> tuple[int, int]:
        """(H, W) = (Y, X) / out stride of the BEV feature (180 x 180 for the paper)."""
        _, y_size, x_size = self.grid.spatial_shape
        stride = self.bev.out_stride
        return round(y_size / stride), round(x_size / stride)


# --------------------------------------------------------------------------------------------------------
# dict <-> dataclass

def _positive(name: str, value: int, minimum: int = 1) -> None:
    if value < minimum:
        raise ConfigError(f"{name}: expected an int >= {minimum}, got {value}")


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name}: expected one of {', '.join(choices)}, got {value!r}")


def _convert(path: str, hint: Any, value: Any) -> Any:
    """``value`` checked and converted to the annotated type ``hint`` (YAML lists become tuples)."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return _build(path, hint, value)
    if origin in (Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        (inner,) = [o for o in options if o is not type(None)]
        return _convert(path, inner, value)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{path}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected a list of {len(args)} entries, got {list(value)!r}")
        return tuple(_convert(f"{path}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{path}: unsupported config type {hint!r}")  # a bug in this module, not in the file


def _build(path: str, cls: type, data: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    prefix = f"{path}." if path else ""
    for key in data:
        if key not in names:
            raise ConfigError(f"{prefix}{key}: unknown key; expected one of {', '.join(sorted(names))}")
    kwargs = {key: _convert(prefix + key, hints[key], value) for key, value in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as error:  # check_grid type errors and the like
        raise ConfigError(f"{path or 'config'}: {error}") from None


def config_from_dict(data: Mapping[str, Any]) -> ModelConfig:
    """A validated ``ModelConfig`` from a plain mapping (missing keys take the paper defaults)."""
    data = dict(data)
    data.pop("base", None)
    return _build("", ModelConfig, data)


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict (lists for tuples) that ``config_from_dict`` turns back into an equal config."""

    def plain(value: Any) -> Any:
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value

    return {f.name: (config_to_dict(getattr(config, f.name)) if dataclasses.is_dataclass(getattr(config, f.name))
                     else plain(getattr(config, f.name))) for f in dataclasses.fields(config)}


# --------------------------------------------------------------------------------------------------------
# files

def _configs_dir() -> Any:
    return resources.files("unilion.model") / "configs"


def available_configs() -> list[str]:
    """Names of the configs shipped with the package."""
    return sorted(p.name[: -len(".yaml")] for p in _configs_dir().iterdir() if p.name.endswith(".yaml"))


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _read(name_or_path: str | Path, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    """Raw mapping of a config, its ``base`` chain merged in."""
    text_name = str(name_or_path)
    shipped = _configs_dir() / f"{text_name}.yaml"
    if "/" not in text_name and not text_name.endswith((".yaml", ".yml")) and shipped.is_file():
        text, where, folder = shipped.read_text(encoding="utf-8"), f"config {text_name!r}", None
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise FileNotFoundError(f"config {text_name!r}: no such file, and not a shipped config "
                                    f"({', '.join(available_configs())})")
        text, where, folder = path.read_text(encoding="utf-8"), str(path), path.parent
    if where in seen:
        raise ConfigError(f"{where}: base chain loops ({' -> '.join(seen + (where,))})")
    data = yaml.safe_load(text)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"base: expected a config name or path, got {base!r}")
    if folder is not None and not (_configs_dir() / f"{base}.yaml").is_file() and not Path(base).is_absolute():
        base = str(folder / base)  # a path relative to the file that names it
    return _merge(_read(base, seen + (where,)), data)


def load_config(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None) -> ModelConfig:
    """Load a shipped config by name (``"tiny"``, ``"paper_lc"``, ...) or a YAML file by path.

    ``overrides``: a nested mapping merged over the file before validation, e.g.
    ``{"camera": {"image_size": [64, 176]}}``. Raises ``ValueError`` (``ConfigError``) for unknown keys or bad
    values, naming the dotted key; ``FileNotFoundError`` for a missing file.
    """
    data = _read(name_or_path)
    if overrides:
        data = _merge(data, overrides)
    return config_from_dict(data)
