"""Model configs: shipped YAML files, validation (unknown keys, types, values), ``base`` inheritance, overrides,
round trips, and the package data that carries the files into a regular install."""

from __future__ import annotations

import dataclasses
import fnmatch
import tomllib
from pathlib import Path

import pytest
import yaml

from unilion.model.config import (
    ModelConfig, available_configs, config_from_dict, config_to_dict, load_config,
)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = ("paper_lc", "paper_lc_swin", "paper_lct", "paper_lct_r50", "tiny")


def test_shipped_configs_are_listed_and_load():
    assert set(SHIPPED) <= set(available_configs())
    for name in SHIPPED:
        config = load_config(name)
        assert isinstance(config, ModelConfig) and config.name == name


@pytest.mark.parametrize("name, backbone, image_size, temporal", [
    ("paper_lc", "resnet50", (256, 704), False),
    ("paper_lc_swin", "swin_t", (384, 1056), False),
    ("paper_lct", "swin_t", (384, 1056), True),
    ("paper_lct_r50", "resnet50", (256, 704), True),
])
def test_paper_configs_hold_the_paper_numbers(name, backbone, image_size, temporal):
    c = load_config(name)
    assert c.dim == 128
    assert c.grid.point_range == (-54.0, -54.0, -3.0, 54.0, 54.0, 5.0) and c.grid.voxel_size == (0.3, 0.3, 0.25)
    assert c.grid.spatial_shape == (32, 360, 360)
    assert c.lidar.in_channels == 5 and c.lidar.num_filters == (128, 128)
    assert (c.camera.backbone, c.camera.image_size, c.temporal.enabled) == (backbone, image_size, temporal)
    assert c.camera.weights is None and c.camera.enabled
    assert c.camera.num_depth_bins == 118 and c.camera.top_k == 4 and c.camera.depth_loss_weight == 0.05
    assert c.camera.fpn_channels == 256 and c.camera.num_cameras == 6
    b = c.backbone3d
    assert b.num_blocks == 4 and b.windows == ((13, 13, 32), (13, 13, 16), (13, 13, 8), (13, 13, 4))
    assert b.group_sizes == (4096, 2048, 1024, 512)
    assert b.output_window == (13, 13, 2) and b.output_group_size == 256 and b.drop_path == 0.2
    assert (b.mamba.d_state, b.mamba.d_conv, b.mamba.expand) == (16, 4, 2)
    assert b.voxel_generation.ratio == 0.2 and len(b.voxel_generation.offsets) == 4
    assert c.output_z == 2 and c.bev_in_channels == 256
    assert c.bev.layer_nums == (1, 2, 2) and c.bev.layer_strides == (1, 2, 2) and c.bev.num_filters == (128, 128, 256)
    assert c.bev.upsample_strides == (0.5, 1.0, 2.0) and c.bev.out_channels == 384 and c.bev_shape == (180, 180)
    assert c.temporal.max_gap == 2.0 and c.temporal.num_frames == 4


def test_paper_variants_differ_only_where_named():
    lc, lct = config_to_dict(load_config("paper_lc")), config_to_dict(load_config("paper_lct"))
    diff = {(section, key) for section in lc if isinstance(lc[section], dict)
            for key in lc[section] if lc[section][key] != lct[section][key]}
    assert diff == {("camera", "backbone"), ("camera", "image_size"), ("temporal", "enabled"),
                    ("backbone3d", "checkpoint_blocks")}  # LCT's batch-2 training step: 24.6 instead of 44.8 GB


def test_tiny_keeps_every_component_at_small_size():
    c = load_config("tiny")
    assert c.dim == 32 and c.grid.spatial_shape == (16, 128, 128)
    assert c.camera.enabled and c.temporal.enabled and c.backbone3d.voxel_generation.enabled
    assert c.backbone3d.num_blocks == 3 and c.output_z == 2 and c.bev_in_channels == 64
    assert c.lidar.num_filters[-1] == c.dim and c.bev_shape == (64, 64) and c.bev.out_channels == 96
    assert c.camera.image_size[0] * c.camera.image_size[1] < 256 * 704


@pytest.mark.parametrize("overrides, key", [
    ({"camera": {"imagesize": [64, 176]}}, "camera.imagesize"),
    ({"backbone3d": {"mamba": {"dstate": 8}}}, "backbone3d.mamba.dstate"),
    ({"bev_backbone": {}}, "bev_backbone"),
])
def test_unknown_keys_name_the_key(overrides, key):
    with pytest.raises(ValueError, match=rf"^{key}: unknown key"):
        load_config("tiny", overrides)


@pytest.mark.parametrize("overrides, message", [
    ({"camera": {"top_k": 2.5}}, r"camera\.top_k: expected an integer"),
    ({"camera": {"enabled": "yes"}}, r"camera\.enabled: expected true or false"),
    ({"camera": {"image_size": [64]}}, r"camera\.image_size: expected a list of 2"),
    ({"camera": {"image_size": [60, 176]}}, r"camera\.image_size: expected positive multiples of 8"),
    ({"camera": {"backbone": "vgg16"}}, r"camera\.backbone: expected one of"),
    ({"camera": {"top_k": 400}}, r"camera\.top_k: expected at most"),
    ({"grid": {"voxel_size": [0.4, 0.4, -0.5]}}, r"grid: "),
    ({"lidar": {"num_filters": [32, 64]}}, r"lidar\.num_filters: the last PFN width must be dim"),
    ({"lidar": {"norm": "group"}}, r"lidar\.norm"),
    ({"backbone3d": {"group_sizes": [256, 128]}}, r"backbone3d\.group_sizes: expected one entry per block"),
    ({"backbone3d": {"windows": [[8, 8], [8, 8, 8], [8, 8, 4]]}}, r"backbone3d\.windows\[0\]"),
    ({"backbone3d": {"num_blocks": 5, "windows": [[8, 8, 8]] * 5, "group_sizes": [64] * 5}},
     r"backbone3d\.z_down_scale: grid Z = 16"),
    ({"bev": {"upsample_strides": [1, 1, 2]}}, r"bev\.upsample_strides: levels end at different strides"),
    ({"temporal": {"max_gap": 0}}, r"temporal\.max_gap"),
    ({"camera": {"weights": 3}}, r"camera\.weights: expected a string"),
    ({"backbone3d": {"checkpoint_blocks": 1}}, r"backbone3d\.checkpoint_blocks: expected true or false"),
])
def test_bad_values_raise_naming_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        load_config("tiny", overrides)


def test_overrides_merge_key_by_key():
    c = load_config("tiny", {"camera": {"image_size": [64, 176], "num_cameras": 2}})
    assert c.camera.image_size == (64, 176) and c.camera.num_cameras == 2
    assert c.camera.backbone == "resnet18"  # untouched keys keep the file's values


def test_dict_round_trip_and_yaml_file(tmp_path):
    for name in SHIPPED:
        config = load_config(name)
        assert config_from_dict(config_to_dict(config)) == config
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(config_to_dict(load_config("tiny"))))
    assert load_config(path) == load_config("tiny")
    assert load_config(str(path)) == load_config("tiny")


def test_user_file_with_base(tmp_path):
    (tmp_path / "parent.yaml").write_text("base: tiny\nname: parent\ndim: 32\ncamera: {num_cameras: 3}\n")
    (tmp_path / "child.yaml").write_text("base: parent.yaml\nname: child\ncamera: {top_k: 2}\n")
    c = load_config(tmp_path / "child.yaml")
    assert (c.name, c.camera.num_cameras, c.camera.top_k, c.grid.spatial_shape) == ("child", 3, 2, (16, 128, 128))
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ValueError, match="base chain loops"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(FileNotFoundError, match="not a shipped config"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(FileNotFoundError):
        load_config("no_such_config")


def test_yaml_is_data_not_code(tmp_path):
    path = tmp_path / "evil.yaml"
    path.write_text("name: !!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(yaml.YAMLError):
        load_config(path)
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="expected a mapping"):
        load_config(path)


def test_configs_are_frozen():
    c = load_config("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.dim = 64  # type: ignore[misc]
    assert dataclasses.replace(c, name="x").name == "x"


def test_package_data_ships_every_yaml():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    patterns = project["tool"]["setuptools"]["package-data"]["unilion.model"]
    folder = REPO / project["tool"]["setuptools"]["package-dir"]["unilion.model"]
    files = [p.relative_to(folder).as_posix() for p in (folder / "configs").glob("*.yaml")]
    assert {f"{n}.yaml" for n in SHIPPED} <= {Path(f).name for f in files}
    assert all(any(fnmatch.fnmatch(f, pat) for pat in patterns) for f in files)
    assert "pyyaml" in " ".join(project["project"]["dependencies"]).lower()


def test_block_checkpointing_follows_the_config_unless_overridden():
    """paper_lct checkpoints its 3D blocks by default (its batch-2 training step fits 40 GB that way); the model's
    switch starts from the config and an explicit argument wins."""
    from unilion.model.unilion_backbone import UniLIONBackbone

    assert load_config("paper_lct").backbone3d.checkpoint_blocks
    assert not any(load_config(name).backbone3d.checkpoint_blocks for name in ("paper_lc", "tiny"))
    on = {"backbone3d": {"checkpoint_blocks": True}}
    assert UniLIONBackbone.from_config("tiny", overrides=on).checkpoint_blocks
    assert not UniLIONBackbone.from_config("tiny", overrides=on, checkpoint_blocks=False).checkpoint_blocks
    assert UniLIONBackbone.from_config("tiny", checkpoint_blocks=True).checkpoint_blocks
    assert not UniLIONBackbone.from_config("tiny").checkpoint_blocks
