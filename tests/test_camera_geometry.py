"""Camera geometry on the host: the parameter rows against torch's float64 inverses, the same rows whichever way
the cameras reach the host (CPU float64 tensors read in place, or the one concatenated copy), and the checks'
errors on either way."""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Callable

import pytest
import torch

from unilion.autograd import camera_geometry as geometry

CPU = torch.device("cpu")


def cameras(batch: int, cams: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """float64 cam2ego, intrinsics, img_aug_rot, img_aug_trans, bev_aug, every value a float32 one (so float32
    copies hold the same numbers): random poses, intrinsics with skew, affine image and BEV augmentation."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    cam2ego = torch.zeros(batch, cams, 4, 4, dtype=torch.float64)
    cam2ego[..., :3, :3] = torch.linalg.qr(rand(batch, cams, 3, 3))[0]
    cam2ego[..., :3, 3] = 2 * rand(batch, cams, 3)
    cam2ego[..., 3, 3] = 1.0
    intrinsics = torch.zeros(batch, cams, 3, 3, dtype=torch.float64)
    intrinsics[..., 0, 0] = 800 + 100 * rand(batch, cams)
    intrinsics[..., 1, 1] = intrinsics[..., 0, 0] * (1 + 0.01 * rand(batch, cams))
    intrinsics[..., 0, 1] = 0.1 * rand(batch, cams)
    intrinsics[..., :2, 2] = torch.tensor((800.0, 450.0)) + 10 * rand(batch, cams, 2)
    intrinsics[..., 2, 2] = 1.0
    rot = torch.zeros(batch, cams, 3, 3, dtype=torch.float64)
    rot[..., :2, :] = rand(batch, cams, 2, 3)
    rot[..., 2, 2] = 1.0
    trans = torch.zeros(batch, cams, 3, dtype=torch.float64)
    trans[..., :2] = 30 * rand(batch, cams, 2)
    bev = torch.zeros(batch, 4, 4, dtype=torch.float64)
    bev[:, :3, :3] = 1.05 * torch.linalg.qr(rand(batch, 3, 3))[0]
    bev[:, :3, 3] = rand(batch, 3)
    bev[:, 3, 3] = 1.0
    tensors = dict(cam2ego=cam2ego, intrinsics=intrinsics, img_aug_rot=rot, img_aug_trans=trans, bev_aug=bev)
    return {key: value.float().double() for key, value in tensors.items()}


def params(cams: dict[str, torch.Tensor | None], projection: bool = False) -> torch.Tensor:
    """The lift's (or, ``projection``, the depth projection's) float64 [B*N, 18] parameter rows on the CPU."""
    cam2ego = cams["cam2ego"]
    if projection:
        checked = geometry.check_cameras(cam2ego, cams["intrinsics"], cams.get("img_aug_rot"),
                                         cams.get("img_aug_trans"), CPU, need_cam2ego_inverse=True)
        return geometry.projection_params(checked, CPU)
    bev = geometry.check_bev_aug(cams.get("bev_aug"), cam2ego.shape[0], CPU)
    checked = geometry.check_cameras(cam2ego, cams["intrinsics"], cams.get("img_aug_rot"), cams.get("img_aug_trans"),
                                     CPU, *cam2ego.shape[:2], bev_aug=bev)
    return geometry.lift_params(checked, CPU)


def expected(cams: dict[str, torch.Tensor], projection: bool = False) -> torch.Tensor:
    """The rows by torch.linalg.inv: (M, o, inverse image affine[:2]) or (K @ ego2cam[:3], image affine[:2])."""
    pose, k = cams["cam2ego"], cams["intrinsics"]
    affine = cams["img_aug_rot"].clone()
    affine[..., :, 2] += cams["img_aug_trans"]

    def flat(*blocks: torch.Tensor) -> torch.Tensor:  # (B, N, ...) blocks side by side, row-major per camera
        return torch.cat([b.flatten(2) for b in blocks], dim=-1).reshape(-1, 18)

    if projection:
        rotation_inv = torch.linalg.inv(pose[..., :3, :3])
        ego2cam = torch.cat([rotation_inv, -rotation_inv @ pose[..., :3, 3:]], dim=-1)
        return flat(k @ ego2cam, affine[..., :2, :])
    bev_rot = cams["bev_aug"][:, None, :3, :3]
    m = bev_rot @ pose[..., :3, :3] @ torch.linalg.inv(k)
    o = bev_rot @ pose[..., :3, 3:] + cams["bev_aug"][:, None, :3, 3:]
    return flat(m, o, torch.linalg.inv(affine)[..., :2, :])


@pytest.mark.parametrize("projection", [False, True])
@pytest.mark.parametrize("batch, cams", [(1, 6), (2, 6), (1, 1), (3, 2)])
def test_params_match_torch_inverses(batch, cams, projection):
    tensors = cameras(batch, cams, seed=batch * 10 + cams)
    got = params(tensors, projection)
    assert got.dtype == torch.float64 and got.shape == (batch * cams, 18)
    want = expected(tensors, projection)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12 * float(want.abs().max()))


def variants(cams: dict[str, torch.Tensor]) -> dict[str, dict[str, torch.Tensor]]:
    """The values of ``cams`` as other tensors: all float32 or the intrinsics float32 (the concatenated copy);
    float64 with permuted memory, broadcast (expanded) or requiring grad (read in place)."""
    def permuted(t: torch.Tensor) -> torch.Tensor:
        dims = (-1, -2) if t.shape[-1] == t.shape[-2] else (0, 1)
        return t.transpose(*dims).contiguous().transpose(*dims)

    return {
        "float32": {key: t.float() for key, t in cams.items()},
        "intrinsics float32": {**cams, "intrinsics": cams["intrinsics"].float()},
        "permuted": {key: permuted(t) for key, t in cams.items()},
        "expanded": cams,
        "requires grad": {key: t.clone().requires_grad_() for key, t in cams.items()},
    }


@pytest.mark.parametrize("projection", [False, True])
@pytest.mark.parametrize("given", ["all", "no rotation", "no translation", "no image augmentation", "none"])
def test_in_place_and_copied_cameras_give_the_same_bits(given, projection):
    dropped = {"all": (), "no rotation": ("img_aug_rot",), "no translation": ("img_aug_trans",),
               "no image augmentation": ("img_aug_rot", "img_aug_trans"),
               "none": ("img_aug_rot", "img_aug_trans", "bev_aug")}[given]
    one = cameras(1, 3, seed=1)  # one sample's cameras, expanded to two samples
    expanded = {key: t.expand(2, *t.shape[1:]) for key, t in one.items() if key not in dropped}
    want = params({key: t.clone() for key, t in expanded.items()}, projection)  # contiguous float64, in place
    for name, tensors in variants(expanded).items():
        before = {key: t.detach().clone() for key, t in tensors.items()}
        assert torch.equal(params(tensors, projection), want), name
        assert all(torch.equal(tensors[key].detach(), before[key]) for key in tensors), f"{name}: inputs changed"


def test_identity_augmentation_is_the_default():
    cams = cameras(2, 3, seed=2)
    eye = {"img_aug_rot": torch.eye(3, dtype=torch.float64).expand(2, 3, 3, 3),
           "img_aug_trans": torch.zeros(2, 3, 3, dtype=torch.float64),
           "bev_aug": torch.eye(4, dtype=torch.float64).expand(2, 4, 4)}
    plain = {"cam2ego": cams["cam2ego"], "intrinsics": cams["intrinsics"]}
    for projection in (False, True):
        assert torch.equal(params(plain, projection), params({**plain, **eye}, projection))


Change = Callable[[dict[str, torch.Tensor]], None]


def _set(key: str, index: tuple, value: float) -> Change:
    def change(cams: dict[str, torch.Tensor]) -> None:
        cams[key][index] = value
    return change


def _scale_row(key: str, row: int, scale: float, source: int) -> Change:
    def change(cams: dict[str, torch.Tensor]) -> None:  # row := scale * another row: (nearly) dependent rows
        cams[key][1, 2, row] = scale * cams[key][1, 2, source]
    return change


SINGULAR_K = "intrinsics: every camera matrix must be invertible"
SINGULAR_AUG = "img_aug_rot: every image-augmentation matrix must be invertible"
NOT_AFFINE = ("img_aug_rot: image augmentation must be a 2-D affine map: last row of img_aug_rot (0, 0, 1) and "
              "img_aug_trans[..., 2] == 0")
SINGULAR_POSE = "cam2ego: the rotation part of every camera pose must be invertible"

BAD = {
    "intrinsics zero": (_set("intrinsics", (0, 1), 0.0), SINGULAR_K),
    "intrinsics dependent rows": (_scale_row("intrinsics", 1, 2.0, 0), SINGULAR_K),
    "intrinsics NaN": (_set("intrinsics", (1, 0, 0, 2), math.nan), SINGULAR_K),
    "intrinsics Inf": (_set("intrinsics", (0, 2, 1, 1), math.inf), SINGULAR_K),
    "intrinsics volume 1e-13": (_set("intrinsics", (1, 1, 1, 1), 1e-13 * 800), SINGULAR_K),
    "img_aug_rot zero": (_set("img_aug_rot", (1, 2), 0.0), SINGULAR_AUG),
    "img_aug_rot dependent rows": (_scale_row("img_aug_rot", 1, -1.0, 0), SINGULAR_AUG),
    "img_aug_rot NaN": (_set("img_aug_rot", (0, 0, 0, 1), math.nan), SINGULAR_AUG),
    "img_aug_rot last row": (_set("img_aug_rot", (0, 1, 2, 0), 0.5), NOT_AFFINE),
    "img_aug_rot last entry": (_set("img_aug_rot", (1, 2, 2, 2), 2.0), NOT_AFFINE),
    "img_aug_trans z": (_set("img_aug_trans", (1, 0, 2), 0.25), NOT_AFFINE),
    "img_aug_trans z NaN": (_set("img_aug_trans", (0, 0, 2), math.nan), NOT_AFFINE),
    "both singular: intrinsics first": (lambda c: (_set("intrinsics", (0,), 0.0)(c), _set("img_aug_rot", (0,), 0.0)(c)),
                                        SINGULAR_K),
    "pose rotation zero": (_set("cam2ego", (1, 1, slice(0, 3), slice(0, 3)), 0.0), SINGULAR_POSE),
    "pose rotation dependent rows": (_scale_row("cam2ego", 2, 1.0, 1), SINGULAR_POSE),
    "pose rotation Inf": (_set("cam2ego", (0, 0, 0, 0), -math.inf), SINGULAR_POSE),
    "not affine before the pose": (lambda c: (_set("img_aug_trans", (0, 0, 2), 1.0)(c),
                                              _set("cam2ego", (0,), 0.0)(c)), NOT_AFFINE),
}


@pytest.mark.parametrize("way", ["in place", "copied"])
@pytest.mark.parametrize("case", BAD)
def test_bad_cameras_raise(case, way):
    change, message = BAD[case]
    cams = cameras(2, 3, seed=3)
    change(cams)
    if way == "copied":  # float32 tensors take the concatenated copy
        cams = {key: t.float() for key, t in cams.items()}
    for projection in (False, True):
        if message == SINGULAR_POSE and not projection:
            continue  # the lift does not invert the pose: only the projection checks it
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy's floating-point warnings stay silenced, as before
            with pytest.raises(ValueError, match=re.escape(message)):
                params(cams, projection)


def test_volume_just_above_the_bound_passes():
    cams = cameras(2, 3, seed=3)
    cams["intrinsics"][1, 1, 1, 1] = 1e-11 * 800  # volume ~1e-11 > 1e-12: invertible, if badly conditioned
    pose = cams["cam2ego"][0, 0, :3, :3]
    pose[2] = pose[1] + 1e-9 * pose[2]  # volume ~1e-9
    assert torch.isfinite(params(cams)).all() and torch.isfinite(params(cams, projection=True)).all()


def test_projection_params_need_the_pose_inverse():
    cams = cameras(1, 2)
    checked = geometry.check_cameras(cams["cam2ego"], cams["intrinsics"], None, None, CPU)
    with pytest.raises(ValueError, match="need_cam2ego_inverse"):
        geometry.projection_params(checked, CPU)
