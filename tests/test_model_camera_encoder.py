"""Camera encoder: image backbones and FPN shapes, LiDAR depth input, camera voxels where the cameras look,
depth loss, gradients, empty samples, local weights (no download), determinism."""

from __future__ import annotations

import math
import socket
import urllib.request

import pytest
import torch

from unilion.model.camera_encoder import CameraEncoder
from unilion.model.config import load_config
from unilion.model.depth_net import depth_loss, depth_targets
from unilion.model.fpn import GeneralizedLSSFPN
from unilion.model.image_backbone import STAGE_CHANNELS, ImageBackbone, load_backbone_weights, swin_from_mmdet

H, W = 64, 176  # test images (the tiny config's are 128 x 352)
TINY = load_config("tiny", {"camera": {"image_size": [H, W], "num_cameras": 2}})
HFOV = 70.0


def rig(batch: int, yaws_deg: list[float], height: int = H, width: int = W, pitch_deg: float = 0.0
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """(cam2ego (B, N, 4, 4), intrinsics (B, N, 3, 3)): cameras 1.5 m up looking along yaw (pitch up > 0), HFOV 70."""
    cams = len(yaws_deg)
    cam2ego = torch.zeros(batch, cams, 4, 4)
    intrinsics = torch.zeros(batch, cams, 3, 3)
    focal = width / 2 / math.tan(math.radians(HFOV / 2))
    pitch = math.radians(pitch_deg)
    for n, yaw_deg in enumerate(yaws_deg):
        yaw = math.radians(yaw_deg)
        forward = torch.tensor([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
        down = torch.linalg.cross(forward, right)
        cam2ego[:, n, :3, :3] = torch.stack([right, down, forward], 1)
        cam2ego[:, n, :3, 3] = torch.tensor([0.0, 0.0, 1.5])
        cam2ego[:, n, 3, 3] = 1.0
        intrinsics[:, n] = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    return cam2ego, intrinsics


def lidar_scene(num_points: int, batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(num_points, 2, generator=g) * 50 - 25
    z = torch.rand(num_points, 1, generator=g) * 3 - 2
    return torch.cat([xy, z, torch.rand(num_points, 2, generator=g)], 1), torch.randint(0, batch, (num_points,),
                                                                                          generator=g)


def make_encoder(seed: int = 0, config=TINY) -> CameraEncoder:
    torch.manual_seed(seed)
    return CameraEncoder.from_config(config)


def voxel_centres(enc: CameraEncoder, coords: torch.Tensor) -> torch.Tensor:
    """(x, y, z) centres of voxel coords (b, z, y, x)."""
    low = torch.tensor(enc.point_range[:3])
    return (coords[:, [3, 2, 1]].float() + 0.5) * torch.tensor(enc.voxel_size) + low


@pytest.mark.parametrize("name", ["resnet18", "resnet50", "swin_t"])
def test_backbone_and_fpn_shapes(name):
    torch.manual_seed(0)
    backbone = ImageBackbone(name)
    with torch.no_grad():
        feats = backbone(torch.randn(2, 3, H, W))
        out = GeneralizedLSSFPN(backbone.out_channels, 256)(feats)
    assert [tuple(f.shape) for f in feats] == [(2, c, math.ceil(H / s), math.ceil(W / s))
                                              for c, s in zip(STAGE_CHANNELS[name], (8, 16, 32))]
    assert out.shape == (2, 256, H // 8, W // 8)


def test_fpn_structure_is_bevfusions():
    fpn = GeneralizedLSSFPN((512, 1024, 2048), 256)
    assert [conv[0].in_channels for conv in fpn.lateral_convs] == [512 + 256, 1024 + 2048]
    assert [conv[0].kernel_size for conv in fpn.lateral_convs] == [(1, 1), (1, 1)]
    assert [conv[0].kernel_size for conv in fpn.fpn_convs] == [(3, 3), (3, 3)]


def test_encoder_shapes_and_backward():
    enc = make_encoder()
    cam2ego, intrinsics = rig(2, [0.0, 180.0])
    points, batch_idx = lidar_scene(4000, 2, seed=0)
    images = torch.randn(2, 2, 3, H, W)
    out = enc(images, cam2ego, intrinsics, points=points, batch_idx=batch_idx)
    D = TINY.camera.num_depth_bins
    assert out.depth_probs.shape == (2, 2, D, H // 8, W // 8)
    torch.testing.assert_close(out.depth_probs.sum(2), torch.ones(2, 2, H // 8, W // 8))
    assert out.lidar_depth.shape == (2, 2, H, W) and (out.lidar_depth > 0).sum() > 50
    v = out.voxels
    assert v.spatial_shape == TINY.grid.spatial_shape and v.num_channels == TINY.dim and v.batch_size == 2
    assert v.num_voxels > 0 and set(v.coords[:, 0].tolist()) == {0, 1}
    assert bool((v.keys()[1:] > v.keys()[:-1]).all())
    # LayerNorm'd features (weight 1, bias 0 at init): zero mean, unit variance per voxel
    torch.testing.assert_close(v.features.mean(1), torch.zeros(v.num_voxels), atol=1e-5, rtol=0)
    loss = (v.features * torch.randn_like(v.features)).sum() + enc.depth_loss(out)
    loss.backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_paper_encoder_structure():
    with torch.device("meta"):  # structure only: skip the CPU init of ResNet-50
        enc = CameraEncoder.from_config(load_config("paper_lc"))
    assert enc.num_bins == 118 and enc.top_k == 4 and enc.out_channels == 128
    assert enc.backbone.name == "resnet50" and enc.neck.out_channels == 256
    convs = [m for m in enc.depth_net.net if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 3 and convs[0].in_channels == 256 + 64 and convs[-1].out_channels == 118 + 128
    strides = [m.stride[0] for m in enc.depth_net.depth_branch if isinstance(m, torch.nn.Conv2d)]
    assert math.prod(strides) == 8 and enc.depth_loss_weight == 0.05


@pytest.mark.parametrize("name", ["paper_lc", "paper_lct"])
def test_paper_image_features_at_stride_8(name):
    """Shape inference on the meta device for the paper's 6 images: ResNet-50 256x704 -> 32x88, Swin-T
    384x1056 -> 48x132, 256 FPN channels, 118 depth logits + 128 features."""
    config = load_config(name)
    h, w = config.camera.image_size
    with torch.device("meta"):
        enc = CameraEncoder.from_config(config)
        feats = enc.neck(enc.backbone(torch.empty(6, 3, h, w)))
        logits, context = enc.depth_net(feats, torch.empty(6, 1, h, w))
    assert feats.shape == (6, 256, h // 8, w // 8)
    assert logits.shape == (6, 118, h // 8, w // 8) and context.shape == (6, 128, h // 8, w // 8)


def test_camera_voxels_lie_where_the_camera_looks():
    enc = make_encoder().eval()
    cam2ego, intrinsics = rig(1, [0.0])  # one camera looking along +x
    with torch.no_grad():
        v = enc(torch.randn(1, 1, 3, H, W), cam2ego, intrinsics).voxels
    centres = voxel_centres(enc, v.coords)
    assert v.num_voxels > 20
    slack = math.hypot(*enc.voxel_size)  # a centre is at most a voxel diagonal from the candidate it holds
    assert bool((centres[:, 0] > -slack).all())
    bearing = torch.rad2deg(torch.atan2(centres[:, 1], centres[:, 0].clamp(min=1e-6)))
    far = centres[:, 0] > 4.0
    assert bool((bearing[far].abs() <= HFOV / 2 + 3.0).all())  # inside the horizontal field of view
    assert bool(((centres[:, 0] > 0) & (centres[:, 1].abs() < 1)).any())  # and along its axis
    # the BEV augmentation moves them: a 90 degree yaw turns the +x frustum into +y
    rot = torch.eye(4)[None].clone()
    rot[0, :2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    with torch.no_grad():
        turned = enc(torch.randn(1, 1, 3, H, W), cam2ego, intrinsics, bev_aug=rot).voxels
    turned_centres = voxel_centres(enc, turned.coords)
    assert bool((turned_centres[:, 1] > -slack).all()) and turned_centres[:, 1].max() > 10


def test_lidar_depth_input_projects_points():
    enc = make_encoder()
    cam2ego, intrinsics = rig(1, [0.0])
    # a point 10 m ahead, on the camera's axis: pixel (W / 2, H / 2), depth 10
    points = torch.tensor([[10.0, 0.0, 1.5, 0.3, 0.0]])
    batch_idx = torch.zeros(1, dtype=torch.long)
    depth = enc.lidar_depth(points, batch_idx, cam2ego, intrinsics, None, None, None, (H, W))
    assert depth.shape == (1, 1, H, W) and (depth > 0).sum() == 1
    assert depth[0, 0, H // 2, W // 2].item() == pytest.approx(10.0)
    # points given in an augmented frame with its bev_aug give the same map
    bev = torch.eye(4)[None].clone()
    bev[0, :2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    bev[0, :3, 3] = torch.tensor([1.0, 2.0, 0.0])
    bev[0, :3, :3] *= 1.05
    augmented = points.clone()
    augmented[:, :3] = points[:, :3] @ bev[0, :3, :3].T + bev[0, :3, 3]
    depth_aug = enc.lidar_depth(augmented, batch_idx, cam2ego, intrinsics, None, None, bev, (H, W))
    torch.testing.assert_close(depth_aug, depth)
    assert torch.equal(enc.lidar_depth(None, None, cam2ego, intrinsics, None, None, None, (H, W)),
                       torch.zeros(1, 1, H, W))


def test_depth_targets_and_loss():
    lidar = torch.zeros(1, 1, 16, 16)
    lidar[0, 0, 1, 2] = 12.7  # patch (0, 0): nearest of 12.7 and 20.0
    lidar[0, 0, 5, 5] = 20.0
    lidar[0, 0, 9, 3] = 0.5  # patch (1, 0): below the first bin -> unlabelled
    lidar[0, 0, 12, 12] = 80.0  # patch (1, 1): beyond the last bin -> unlabelled
    labels = depth_targets(lidar, 8, (1.0, 60.0, 0.5))
    assert labels.tolist() == [[[[23, -1], [-1, -1]]]]  # floor((12.7 - 1) / 0.5)
    probs = torch.full((1, 1, 118, 2, 2), 1 / 118)
    loss = depth_loss(probs, labels)
    expected = -(math.log(1 / 118) + 117 * math.log(1 - 1 / 118))
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert depth_loss(probs, torch.full_like(labels, -1)).item() == 0.0
    sharp = torch.zeros_like(probs)
    sharp[:, :, 23] = 1.0
    assert depth_loss(sharp, labels).item() == pytest.approx(0.0, abs=1e-6)


def test_depth_loss_is_weighted_finite_and_trains_the_depth_net():
    enc = make_encoder()
    cam2ego, intrinsics = rig(1, [0.0, 90.0])
    points, batch_idx = lidar_scene(6000, 1, seed=2)
    out = enc(torch.randn(1, 2, 3, H, W), cam2ego, intrinsics, points=points, batch_idx=batch_idx)
    loss = enc.depth_loss(out)
    labels = depth_targets(out.lidar_depth, 8, enc.depth_bins)
    assert (labels >= 0).sum() > 10
    assert torch.isfinite(loss) and loss.item() > 0
    assert loss.item() == pytest.approx(0.05 * depth_loss(out.depth_probs, labels).item(), rel=1e-6)
    loss.backward()
    assert enc.depth_net.net[-1].weight.grad.abs().sum() > 0
    assert enc.depth_net.depth_branch[0].weight.grad.abs().sum() > 0
    # without LiDAR points there is nothing to supervise
    none = enc(torch.randn(1, 2, 3, H, W), cam2ego, intrinsics)
    assert enc.depth_loss(none).item() == 0.0


def test_sample_without_points_or_voxels():
    enc = make_encoder()
    cam2ego, intrinsics = rig(2, [0.0])
    cam2ego[1], _ = rig(1, [0.0], pitch_deg=60.0)  # sample 1: 6 m up, looking at the sky, above the range
    cam2ego[1, :, 2, 3] = 6.0
    points, _ = lidar_scene(2000, 1, seed=3)
    batch_idx = torch.zeros(points.shape[0], dtype=torch.long)  # all points in sample 0
    out = enc(torch.randn(2, 1, 3, H, W), cam2ego, intrinsics, points=points, batch_idx=batch_idx)
    assert out.lidar_depth[1].abs().sum() == 0 and out.lidar_depth[0].abs().sum() > 0
    assert out.voxels.num_voxels > 0 and set(out.voxels.coords[:, 0].tolist()) == {0}
    (out.voxels.features.sum() + enc.depth_loss(out)).backward()


def test_image_augmentation_is_undone():
    """A 2x down-scaled image with img_aug (scale 0.5) sees the same scene: LiDAR depth lands on the scaled pixels."""
    enc = make_encoder()
    cam2ego, intrinsics = rig(1, [0.0], height=2 * H, width=2 * W)
    points, batch_idx = lidar_scene(3000, 1, seed=4)
    aug_rot = torch.diag(torch.tensor([0.5, 0.5, 1.0])).expand(1, 1, 3, 3)
    depth = enc.lidar_depth(points, batch_idx, cam2ego, intrinsics, aug_rot, torch.zeros(1, 1, 3), None, (H, W))
    direct_k = intrinsics.clone()
    direct_k[..., :2, :] *= 0.5
    direct = enc.lidar_depth(points, batch_idx, cam2ego, direct_k, None, None, None, (H, W))
    assert (depth > 0).sum() > 20
    torch.testing.assert_close(depth, direct)


def test_weights_from_a_local_file(tmp_path):
    torch.manual_seed(1)
    source = ImageBackbone("resnet18")
    state = {f"backbone.{k}": v for k, v in source.body.state_dict().items()}
    state["backbone.fc.weight"] = torch.zeros(10, 512)  # a classifier the backbone does not use
    path = tmp_path / "r18.pth"
    torch.save({"state_dict": state, "meta": {"epoch": 3}}, path)
    config = load_config("tiny", {"camera": {"image_size": [H, W], "weights": str(path)}})
    enc = make_encoder(seed=2, config=config)
    for (name, a), b in zip(source.body.state_dict().items(), enc.backbone.body.state_dict().values()):
        assert torch.equal(a, b), name
    assert not torch.equal(make_encoder(seed=2).backbone.body.conv1.weight, source.body.conv1.weight)
    # unused keys are reported; missing or mis-shaped tensors are errors
    assert load_backbone_weights(ImageBackbone("resnet18").body, path) == ["backbone.fc.weight"]
    partial = tmp_path / "partial.pt"
    torch.save({k: v for k, v in state.items() if "layer4" not in k}, partial)
    with pytest.raises(ValueError, match="lacks"):
        ImageBackbone("resnet18", partial)
    wrong = tmp_path / "wrong.pt"
    torch.save({**state, "backbone.conv1.weight": torch.zeros(64, 3, 5, 5)}, wrong)
    with pytest.raises(ValueError, match="shape mismatch"):
        ImageBackbone("resnet18", wrong)
    with pytest.raises(ValueError, match="lacks"):  # another architecture's file
        ImageBackbone("resnet34", path)
    with pytest.raises(FileNotFoundError):
        ImageBackbone("resnet18", tmp_path / "nope.pth")


def test_weights_file_is_not_unpickled(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"state_dict": {"x": torch.zeros(1)}, "hook": socket.AddressFamily}, path)  # a non-tensor global
    with pytest.raises(Exception, match="(?i)weights_only|unpickl|global"):
        ImageBackbone("resnet18", path)


def test_weights_from_safetensors(tmp_path):
    safetensors = pytest.importorskip("safetensors.torch")
    source = ImageBackbone("resnet18")
    path = tmp_path / "r18.safetensors"
    safetensors.save_file({k: v.contiguous() for k, v in source.body.state_dict().items()}, str(path))
    loaded = ImageBackbone("resnet18", path)
    assert torch.equal(loaded.body.layer4[1].conv2.weight, source.body.layer4[1].conv2.weight)


def _to_unfold_order(x: torch.Tensor) -> torch.Tensor:
    """torchvision's (offset-major) patch-merging input axis -> mmdet's nn.Unfold (channel-major) one."""
    lead, width = x.shape[:-1], x.shape[-1]
    return x.reshape(*lead, 4, width // 4)[..., [0, 2, 1, 3], :].transpose(-1, -2).reshape(*lead, width)


def test_swin_patch_merging_from_mmdet_layout():
    """mmdet merges patches with nn.Unfold (channel-major); the converted weights must give torchvision's
    PatchMerging the same output."""
    import torchvision

    g = torch.Generator().manual_seed(0)
    channels = 8
    weight = torch.randn(2 * channels, 4 * channels, generator=g)
    gamma, beta = torch.randn(4 * channels, generator=g), torch.randn(4 * channels, generator=g)
    x = torch.randn(2, 6, 10, channels, generator=g)  # NHWC
    unfolded = torch.nn.functional.unfold(x.permute(0, 3, 1, 2), kernel_size=2, stride=2).transpose(1, 2)
    ref = torch.nn.functional.layer_norm(unfolded, (4 * channels,), gamma, beta) @ weight.T
    state = {"stages.0.downsample.reduction.weight": weight, "stages.0.downsample.norm.weight": gamma,
             "stages.0.downsample.norm.bias": beta}
    converted, unused = swin_from_mmdet(state)
    assert not unused
    merging = torchvision.models.swin_transformer.PatchMerging(channels)
    merging.load_state_dict({k.removeprefix("body.features.2."): v for k, v in converted.items()})
    with torch.no_grad():
        torch.testing.assert_close(merging(x).reshape(2, -1, 2 * channels), ref)


def test_swin_weights_from_an_mmdet_checkpoint(tmp_path):
    torch.manual_seed(3)
    source = ImageBackbone("swin_t")
    with torch.no_grad():
        for p in source.parameters():
            p.normal_()
    mm: dict[str, torch.Tensor] = {}
    for key, value in source.state_dict().items():
        parts = key.split(".")
        if key.startswith("out_norms."):
            mm[f"norm{int(parts[1]) + 1}.{parts[2]}"] = value
        elif key.startswith("body.norm."):
            mm[f"norm3.{parts[2]}"] = value
        elif key.startswith("body.features.0."):
            mm[f"patch_embed.{'projection' if parts[3] == '0' else 'norm'}.{parts[4]}"] = value
        elif int(parts[2]) % 2 == 0:  # patch merging
            mm[f"stages.{int(parts[2]) // 2 - 1}.downsample.{parts[3]}.{parts[4]}"] = _to_unfold_order(value)
        else:
            inner = ".".join(parts[4:-1])
            inner = {"attn.qkv": "attn.w_msa.qkv", "attn.proj": "attn.w_msa.proj", "mlp.0": "ffn.layers.0.0",
                     "mlp.3": "ffn.layers.1", "attn": "attn.w_msa"}.get(inner, inner)
            mm[f"stages.{(int(parts[2]) - 1) // 2}.blocks.{parts[3]}.{inner}.{parts[-1]}"] = value
    mm["backbone_extra.head.weight"] = torch.zeros(1)
    path = tmp_path / "swint-mmdet.pth"
    torch.save({"state_dict": {f"backbone.{k}": v for k, v in mm.items()}}, path)
    loaded = ImageBackbone("swin_t")
    assert loaded.load_weights(path) == ["backbone.backbone_extra.head.weight"]
    for (name, a), b in zip(source.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    # a torchvision-named Swin checkpoint fills the body (its out norms for stages 2, 3 stay as they were)
    tv = tmp_path / "swint-tv.pth"
    torch.save(source.body.state_dict(), tv)
    fresh = ImageBackbone("swin_t", tv)
    assert torch.equal(fresh.body.features[5][3].attn.qkv.weight, source.body.features[5][3].attn.qkv.weight)


def test_no_network_access(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(urllib.request, "urlopen", refuse)
    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)
    for name in ("resnet50", "swin_t"):
        enc = make_encoder(config=load_config("tiny", {"camera": {"backbone": name, "image_size": [H, W]}}))
        cam2ego, intrinsics = rig(1, [0.0])
        with torch.no_grad():
            assert enc.eval()(torch.randn(1, 1, 3, H, W), cam2ego, intrinsics).voxels.num_voxels > 0


def test_deterministic_by_seed():
    cam2ego, intrinsics = rig(1, [0.0, 120.0])
    points, batch_idx = lidar_scene(3000, 1, seed=5)
    images = torch.randn(1, 2, 3, H, W, generator=torch.Generator().manual_seed(0))
    outs, grads = [], []
    for _ in range(2):
        enc = make_encoder(seed=7)
        out = enc(images, cam2ego, intrinsics, points=points, batch_idx=batch_idx)
        (out.voxels.features.square().mean() + enc.depth_loss(out)).backward()
        outs.append(out)
        grads.append([p.grad for p in enc.parameters()])
    assert torch.equal(outs[0].voxels.coords, outs[1].voxels.coords)
    assert torch.equal(outs[0].voxels.features, outs[1].voxels.features)
    assert torch.equal(outs[0].depth_probs, outs[1].depth_probs)
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_bad_images_raise():
    enc = make_encoder()
    cam2ego, intrinsics = rig(1, [0.0])
    with pytest.raises(ValueError, match="multiples of 8"):
        enc(torch.randn(1, 1, 3, H + 4, W), cam2ego, intrinsics)
    with pytest.raises(ValueError, match="batch_idx"):
        enc(torch.randn(1, 1, 3, H, W), cam2ego, intrinsics, points=torch.zeros(3, 5))
