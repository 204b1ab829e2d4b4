"""Image backbones for the camera encoder: torchvision ResNet-18/34/50 or Swin-T, built with ``weights=None``
(nothing is ever downloaded); pretrained weights come from a local file when one is named."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

# (channels at strides 8, 16, 32) of each backbone
STAGE_CHANNELS: dict[str, tuple[int, int, int]] = {
    "resnet18": (128, 256, 512),
    "resnet34": (128, 256, 512),
    "resnet50": (512, 1024, 2048),
    "swin_t": (192, 384, 768),
}
# wrappers a checkpoint's backbone keys may sit under (torchvision, DDP, mmdet / BEVFusion checkpoints)
_PREFIXES = ("", "module.", "backbone.", "img_backbone.", "module.backbone.", "encoders.camera.backbone.",
             "module.encoders.camera.backbone.")


def _torchvision() -> Any:
    try:
        import torchvision
    except ImportError as error:  # pragma: no cover - torchvision is a dependency
        raise ImportError("the camera encoder needs torchvision (pip install torchvision)") from error
    return torchvision


class _SwinBody(nn.Module):
    """torchvision Swin-T's ``features`` and final ``norm`` (the names of its state dict)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.features = model.features
        self.norm = model.norm


class ImageBackbone(nn.Module):
    """Multi-scale image features: (B, 3, H, W) normalised images -> [C3 (stride 8), C4 (16), C5 (32)], NCHW.

    ``name``: resnet18 | resnet34 | resnet50 | swin_t. ResNets give layer2..layer4; Swin-T gives its stages 2-4,
    each through a LayerNorm as mmdet's Swin does for its outputs (stage 4 uses torchvision's final ``norm``, so
    an ImageNet checkpoint fills it; stages 2 and 3 get their own). ``self.body`` holds the torchvision modules
    under torchvision's parameter names; ``weights`` (a path) is loaded into it.
    """

    def __init__(self, name: str = "resnet50", weights: str | Path | None = None) -> None:
        super().__init__()
        if name not in STAGE_CHANNELS:
            raise ValueError(f"name: expected one of {', '.join(STAGE_CHANNELS)}, got {name!r}")
        self.name = name
        self.out_channels = STAGE_CHANNELS[name]
        models = _torchvision().models
        if name == "swin_t":
            self.body: nn.Module = _SwinBody(models.swin_t(weights=None))
            self.out_norms = nn.ModuleList(nn.LayerNorm(c) for c in self.out_channels[:2])
        else:
            body = getattr(models, name)(weights=None)
            del body.fc, body.avgpool  # the classifier is not used (a checkpoint's fc.* is ignored on load)
            self.body = body
        if weights is not None:
            self.load_weights(weights)

    def load_weights(self, path: str | Path) -> list[str]:
        """Load a local checkpoint; returns its unused keys. torchvision names (optionally under a prefix such as
        ``backbone.``) fill ``self.body``; for Swin-T an mmdet / BEVFusion ``SwinTransformer`` checkpoint
        (``patch_embed.projection``, ``stages.*``, ``norm1..3``) is converted and fills the output norms too."""
        if self.name == "swin_t":
            state = read_state_dict(path)
            prefix = next((p for p in _PREFIXES if f"{p}patch_embed.projection.weight" in state), None)
            if prefix is not None:
                converted, unused = swin_from_mmdet(state, prefix)
                _load_exact(self, converted, Path(path).name, optional=("relative_position_index",))
                return unused
        return load_backbone_weights(self.body, path)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected (B, 3, H, W), got {tuple(images.shape)}")
        if self.name == "swin_t":
            feats = self.body.features
            x = feats[1](feats[0](images))  # patch embedding (stride 4) + stage 1
            outs = []
            for i, norm in zip((3, 5, 7), (*self.out_norms, self.body.norm)):
                x = feats[i](feats[i - 1](x))  # patch merging + stage: NHWC
                outs.append(norm(x).permute(0, 3, 1, 2).contiguous())
            return outs
        b = self.body
        x = b.layer1(b.maxpool(b.relu(b.bn1(b.conv1(images)))))
        c3 = b.layer2(x)
        c4 = b.layer3(c3)
        return [c3, c4, b.layer4(c4)]


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a local checkpoint: ``.safetensors`` (needs the safetensors package) or a torch file read with
    ``torch.load(weights_only=True)``; a ``state_dict`` / ``model`` / ``module`` wrapper is unwrapped."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights: no such file {str(path)!r}")
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError as error:
            raise ImportError(f"weights: {path.name} is a safetensors file; pip install safetensors") from error
        data: Any = load_file(str(path), device="cpu")
    else:
        data = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model", "module"):
        if isinstance(data, Mapping) and isinstance(data.get(key), Mapping):
            data = data[key]
    if not isinstance(data, Mapping) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        raise ValueError(f"weights: {path.name} holds no state dict (a mapping of names to tensors)")
    return dict(data)


def load_backbone_weights(body: nn.Module, path: str | Path) -> list[str]:
    """Copy a local checkpoint into ``body`` (torchvision parameter names, optionally under a wrapper prefix such
    as ``backbone.``). Every tensor of ``body`` must be found, with its shape (else ``ValueError``). Returns the
    checkpoint keys left unused (e.g. the classifier's)."""
    state = read_state_dict(path)
    expected = body.state_dict()
    best: tuple[int, str] = (-1, "")
    for prefix in _PREFIXES:
        found = sum(prefix + key in state for key in expected)
        if found > best[0]:
            best = (found, prefix)
    found, prefix = best
    missing = [key for key in expected if prefix + key not in state]
    if missing:
        raise ValueError(f"weights: {Path(path).name} lacks {len(missing)} of the backbone's {len(expected)} tensors "
                         f"(e.g. {', '.join(missing[:3])}); expected torchvision parameter names")
    _load_exact(body, {key: state[prefix + key] for key in expected}, Path(path).name)
    used = {prefix + key for key in expected}
    return sorted(key for key in state if key not in used)


def _load_exact(module: nn.Module, state: Mapping[str, torch.Tensor], source: str,
                optional: tuple[str, ...] = ()) -> None:
    """Copy ``state`` into ``module``: every tensor of the module (but those whose name ends with one of
    ``optional``) must be there with its shape; extra keys are an error too."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state and not k.endswith(optional)]
    extra = [k for k in state if k not in expected]
    if missing or extra:
        raise ValueError(f"weights: {source} does not match the backbone: missing {missing[:3]}, unexpected "
                         f"{extra[:3]}")
    wrong = [f"{k} {tuple(v.shape)} != {tuple(expected[k].shape)}" for k, v in state.items()
             if v.shape != expected[k].shape]
    if wrong:
        raise ValueError(f"weights: shape mismatch in {source}: {'; '.join(wrong[:3])}")
    module.load_state_dict(state, strict=False)


def _unfold_to_slices(x: torch.Tensor) -> torch.Tensor:
    """Reorder the 4C input axis (last) of a patch-merging tensor from mmdet's ``nn.Unfold`` layout (channel
    major: c * 4 + 2 * dy + dx) to the original / torchvision one (offset major: k * C + c with k = 0: (0, 0),
    1: (dy 1, dx 0), 2: (0, 1), 3: (1, 1))."""
    lead, width = x.shape[:-1], x.shape[-1]
    x = x.reshape(*lead, width // 4, 4)[..., [0, 2, 1, 3]]  # (dy, dx) order -> torchvision's k order
    return x.transpose(-1, -2).reshape(*lead, width)


def swin_from_mmdet(state: Mapping[str, torch.Tensor], prefix: str = "") -> tuple[dict[str, torch.Tensor], list[str]]:
    """mmdet ``SwinTransformer`` (BEVFusion's Swin-T) keys under ``prefix`` -> ``ImageBackbone('swin_t')`` keys.

    patch_embed.projection / .norm -> body.features.0.0 / .0.2; stages.i.blocks.j.{norm1, attn.w_msa.{qkv, proj,
    relative_position_bias_table}, norm2, ffn.layers.0.0, ffn.layers.1} -> body.features.(2i+1).j.{norm1, attn.*,
    norm2, mlp.0, mlp.3}; stages.i.downsample.{reduction, norm} -> body.features.(2i+2).* (unfold order undone);
    norm1, norm2, norm3 -> out_norms.0, out_norms.1, body.norm. Returns (converted, unused checkpoint keys);
    relative_position_index buffers are skipped (the module computes its own)."""
    converted: dict[str, torch.Tensor] = {}
    unused: list[str] = []
    block_names = {"norm1": "norm1", "norm2": "norm2", "attn.w_msa.qkv": "attn.qkv", "attn.w_msa.proj": "attn.proj",
                   "ffn.layers.0.0": "mlp.0", "ffn.layers.1": "mlp.3"}
    out_norms = {"norm1": "out_norms.0", "norm2": "out_norms.1", "norm3": "body.norm"}
    for full_key, value in state.items():
        if not full_key.startswith(prefix):
            unused.append(full_key)
            continue
        key = full_key[len(prefix):]
        parts = key.split(".")
        new: str | None = None
        if key.startswith("patch_embed.projection."):
            new = "body.features.0.0." + parts[-1]
        elif key.startswith("patch_embed.norm."):
            new = "body.features.0.2." + parts[-1]
        elif parts[0] == "stages" and len(parts) > 3 and parts[2] == "blocks":
            name, block = ".".join(parts[4:-1]), f"body.features.{2 * int(parts[1]) + 1}.{parts[3]}"
            if name in block_names:
                new = f"{block}.{block_names[name]}.{parts[-1]}"
            elif key.endswith("attn.w_msa.relative_position_bias_table"):
                new = f"{block}.attn.relative_position_bias_table"
            elif key.endswith("relative_position_index"):
                continue
        elif parts[0] == "stages" and len(parts) == 5 and parts[2] == "downsample" and parts[3] in ("reduction", "norm"):
            new = f"body.features.{2 * int(parts[1]) + 2}.{parts[3]}.{parts[4]}"
            value = _unfold_to_slices(value)
        elif len(parts) == 2 and parts[0] in out_norms:
            new = f"{out_norms[parts[0]]}.{parts[1]}"
        if new is None:
            unused.append(full_key)
        else:
            converted[new] = value
    return converted, unused
