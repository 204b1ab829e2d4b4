"""Camera geometry shared by the camera lift and the LiDAR-to-image depth projection.

Conventions (BEVDet / BEVFusion):

- ``cam2ego`` (B, N, 4, 4) maps camera coordinates (x right, y down, z forward) to the ego frame (an affine
  pose [R | t]; the last row is taken as (0, 0, 0, 1)).
- ``intrinsics`` K (B, N, 3, 3): pixel (u, v) of a camera point p is (K p)[:2] / (K p)[2], and its depth
  is d = (K p)[2] (= p.z for the usual K with last row (0, 0, 1)).
- Image augmentation (resize, crop, flip, rotation) is a 2-D affine map of the image plane given as
  ``img_aug_rot`` (B, N, 3, 3) with last row (0, 0, 1) and ``img_aug_trans`` (B, N, 3) with a zero third
  entry: augmented pixel = img_aug_rot @ (u, v, 1) + img_aug_trans (mmdet3d's post_rots / post_trans).
- ``bev_aug`` (B, 4, 4) maps ego points to the augmented ego (BEV) frame: rotation, flips, scaling.
- Feature pixel (row i, column j) at stride s sits at image pixel (v, u) = (i * step_v, j * step_u) with
  step = (s * size - 1) / (size - 1): BEVDet's frustum ``linspace(0, W_img - 1, W_feat)``.

Geometry is evaluated in float64. The per-camera matrices are composed here once, so every backend gets the
same numbers; the layouts of the per-camera parameter rows are documented in
``unilion.kernels.camera_lift.reference``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from unilion.autograd import checks

MISALIGNMENT_LEVELS: dict[str, tuple[float, float]] = {
    "low": (1.5, 0.15),  # (yaw in degrees, translation in metres), from the paper's robustness study
    "middle": (3.0, 0.30),
    "high": (5.0, 0.50),
}

_MIN_VOLUME = 1e-12  # |det| / (product of the row norms) at or below this counts as singular


def pixel_steps(height: int, width: int, stride: int) -> tuple[float, float]:
    """(step_v, step_u): image-pixel spacing of feature rows / columns (linspace(0, s * size - 1, size))."""

    def step(size: int) -> float:
        return (stride * size - 1) / (size - 1) if size > 1 else 0.0

    return step(height), step(width)


def num_depth_bins(depth_bins: tuple[float, float, float]) -> int:
    """D of ``arange(start, stop, step)`` (BEVDet's ``grid_config['depth']``)."""
    start, stop, step = depth_bins
    return len(torch.arange(start, stop, step, dtype=torch.float64))


def check_depth_bins(value: object) -> tuple[float, float, float]:
    start, stop, step = checks.float_tuple("depth_bins", value, 3)
    if step <= 0 or stop <= start:
        raise ValueError(f"depth_bins: expected (start, stop, step) with stop > start and step > 0, got {value!r}")
    return start, stop, step


def check_cameras(cam2ego: object, intrinsics: object, img_aug_rot: object, img_aug_trans: object,
                  device: torch.device, batch: int | None = None, cams: int | None = None,
                  need_cam2ego_inverse: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate the camera matrices (shapes, dtypes, device, invertibility, affine image augmentation).

    ``batch`` / ``cams`` are the counts the other inputs imply (taken from cam2ego when None). None image
    augmentation means identity. Returns float64 (cam2ego, intrinsics, img_aug_rot, img_aug_trans).
    One host sync for the value checks.
    """
    checks.tensor("cam2ego", cam2ego, ndim=4, dtypes=checks.FLOAT_DTYPES)
    if batch is not None and cam2ego.shape[0] != batch:
        raise ValueError(f"cam2ego: expected batch size {batch}, got shape {tuple(cam2ego.shape)}")
    if cams is not None and cam2ego.shape[1] != cams:
        raise ValueError(f"cam2ego: expected {cams} cameras, got shape {tuple(cam2ego.shape)}")
    batch, cams = cam2ego.shape[:2]
    checks.tensor("cam2ego", cam2ego, shape=(batch, cams, 4, 4))
    checks.tensor("intrinsics", intrinsics, ndim=4, dtypes=checks.FLOAT_DTYPES, shape=(batch, cams, 3, 3))
    named = [("cam2ego", cam2ego), ("intrinsics", intrinsics)]
    if img_aug_rot is None:
        img_aug_rot = torch.eye(3, dtype=torch.float64, device=device).expand(batch, cams, 3, 3)
    else:
        checks.tensor("img_aug_rot", img_aug_rot, ndim=4, dtypes=checks.FLOAT_DTYPES, shape=(batch, cams, 3, 3))
        named.append(("img_aug_rot", img_aug_rot))
    if img_aug_trans is None:
        img_aug_trans = torch.zeros((batch, cams, 3), dtype=torch.float64, device=device)
    else:
        checks.tensor("img_aug_trans", img_aug_trans, ndim=3, dtypes=checks.FLOAT_DTYPES, shape=(batch, cams, 3))
        named.append(("img_aug_trans", img_aug_trans))
    if named[0][1].device != device:
        raise ValueError(f"cam2ego: expected device {device}, got {named[0][1].device}")
    checks.same_device(named)
    cam2ego, intrinsics, img_aug_rot, img_aug_trans = (
        t.detach().double() for t in (cam2ego, intrinsics, img_aug_rot, img_aug_trans))

    def singular(m: torch.Tensor) -> torch.Tensor:
        # scale-free volume of the rows (1 for orthogonal rows, 0 for dependent ones): elementwise, so it
        # costs no batched SVD on the GPU; NaN / Inf entries count as singular
        r0, r1, r2 = m.unbind(-2)
        volume = (r0 * torch.linalg.cross(r1, r2)).sum(-1).abs() / (r0.norm(dim=-1) * r1.norm(dim=-1) * r2.norm(dim=-1))
        return ~(volume > _MIN_VOLUME).all()

    bottom = torch.tensor((0.0, 0.0, 1.0), dtype=torch.float64, device=device)
    flags = torch.stack([
        singular(intrinsics),
        singular(img_aug_rot),
        (img_aug_rot[..., 2, :] != bottom).any() | (img_aug_trans[..., 2] != 0).any(),
        singular(cam2ego[..., :3, :3]) if need_cam2ego_inverse else torch.zeros((), dtype=torch.bool, device=device),
    ]).tolist()
    if flags[0]:
        raise ValueError("intrinsics: every camera matrix must be invertible")
    if flags[1]:
        raise ValueError("img_aug_rot: every image-augmentation matrix must be invertible")
    if flags[2]:
        raise ValueError("img_aug_rot: image augmentation must be a 2-D affine map: last row of img_aug_rot "
                         "(0, 0, 1) and img_aug_trans[..., 2] == 0")
    if flags[3]:
        raise ValueError("cam2ego: the rotation part of every camera pose must be invertible")
    return cam2ego, intrinsics, img_aug_rot, img_aug_trans


def check_bev_aug(bev_aug: object, batch: int, device: torch.device) -> torch.Tensor:
    """(B, 4, 4) float64; None = identity."""
    if bev_aug is None:
        return torch.eye(4, dtype=torch.float64, device=device).expand(batch, 4, 4)
    checks.tensor("bev_aug", bev_aug, ndim=3, dtypes=checks.FLOAT_DTYPES, shape=(batch, 4, 4))
    if bev_aug.device != device:
        raise ValueError(f"bev_aug: expected device {device}, got {bev_aug.device}")
    return bev_aug.detach().double()


def inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) invertible matrices by cofactors (torch.linalg.inv costs milliseconds on the CPU
    for a handful of small matrices): the columns of the inverse are cross products of the rows over the
    determinant."""
    r0, r1, r2 = m.unbind(-2)
    cofactors = torch.stack([torch.linalg.cross(r1, r2), torch.linalg.cross(r2, r0), torch.linalg.cross(r0, r1)],
                            dim=-1)
    det = (r0 * cofactors[..., :, 0]).sum(-1)
    return cofactors / det[..., None, None]


def _image_affine(img_aug_rot: torch.Tensor, img_aug_trans: torch.Tensor) -> torch.Tensor:
    """The image augmentation as one homogeneous 3x3 matrix (translation folded into the last column)."""
    affine = img_aug_rot.clone()
    affine[..., :, 2] += img_aug_trans
    return affine


def lift_params(cam2ego: torch.Tensor, intrinsics: torch.Tensor, img_aug_rot: torch.Tensor,
                img_aug_trans: torch.Tensor, bev_aug: torch.Tensor) -> torch.Tensor:
    """float64 [B*N, 18] rows (M (3x3), o (3), inverse image affine (2x3)), for checked float64 inputs.

    A feature pixel at image pixel (u, v) and depth d lifts to o + d * M @ (A @ (u, v, 1), 1).
    """
    batch, cams = cam2ego.shape[:2]
    bev_rot = bev_aug[:, None, :3, :3]
    m = bev_rot @ cam2ego[..., :3, :3] @ inverse_3x3(intrinsics)
    o = (bev_rot @ cam2ego[..., :3, 3:]).squeeze(-1) + bev_aug[:, None, :3, 3]
    inverse_aug = inverse_3x3(_image_affine(img_aug_rot, img_aug_trans))[..., :2, :]
    return torch.cat([m.reshape(batch, cams, 9), o, inverse_aug.reshape(batch, cams, 6)], dim=-1).reshape(-1, 18)


def projection_params(cam2ego: torch.Tensor, intrinsics: torch.Tensor, img_aug_rot: torch.Tensor,
                      img_aug_trans: torch.Tensor) -> torch.Tensor:
    """float64 [B*N, 18] rows (P = K @ ego2cam[:3] (3x4), image affine (2x3)), for checked float64 inputs."""
    batch, cams = cam2ego.shape[:2]
    rotation_inv = inverse_3x3(cam2ego[..., :3, :3])
    ego2cam = torch.cat([rotation_inv, -(rotation_inv @ cam2ego[..., :3, 3:])], dim=-1)
    p = intrinsics @ ego2cam
    aug = _image_affine(img_aug_rot, img_aug_trans)[..., :2, :]
    return torch.cat([p.reshape(batch, cams, 12), aug.reshape(batch, cams, 6)], dim=-1).reshape(-1, 18)


def perturb_extrinsics(cam2ego: torch.Tensor, level: str | Sequence[float],
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """Simulated camera-LiDAR misalignment (paper: robustness to sensor misalignment, after FBMNet).

    Every camera (every (..., 4, 4) pose of ``cam2ego``) is rotated about the ego vertical axis through its
    own centre by ``yaw`` degrees with a random sign, and moved by ``translation`` metres in a random
    horizontal direction. ``level``: "low" (1.5 deg, 0.15 m), "middle" (3.0, 0.30), "high" (5.0, 0.50), or a
    ``(yaw_deg, translation_m)`` pair. The draws come from ``generator`` (a CPU generator; seeded, the result
    is deterministic). Returns a new tensor of cam2ego's shape, dtype and device.
    """
    checks.tensor("cam2ego", cam2ego, dtypes=checks.FLOAT_DTYPES)
    if cam2ego.dim() < 2 or tuple(cam2ego.shape[-2:]) != (4, 4):
        raise ValueError(f"cam2ego: expected shape (..., 4, 4), got {tuple(cam2ego.shape)}")
    if isinstance(level, str):
        if level not in MISALIGNMENT_LEVELS:
            raise ValueError(f"level: expected one of {', '.join(MISALIGNMENT_LEVELS)} or (yaw_deg, "
                             f"translation_m), got {level!r}")
        yaw_deg, shift = MISALIGNMENT_LEVELS[level]
    else:
        yaw_deg, shift = checks.float_tuple("level", level, 2)
        if yaw_deg < 0 or shift < 0:
            raise ValueError(f"level: expected magnitudes >= 0, got {level!r}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator or None, got {type(generator).__name__}")
    poses = cam2ego.detach().double().reshape(-1, 4, 4).cpu()
    count = poses.shape[0]
    sign = torch.randint(0, 2, (count,), generator=generator).double() * 2 - 1
    heading = torch.rand(count, generator=generator, dtype=torch.float64) * (2 * math.pi)
    yaw = sign * math.radians(yaw_deg)
    rz = torch.zeros(count, 3, 3, dtype=torch.float64)
    rz[:, 0, 0] = rz[:, 1, 1] = yaw.cos()
    rz[:, 1, 0] = yaw.sin()
    rz[:, 0, 1] = -rz[:, 1, 0]
    rz[:, 2, 2] = 1.0
    out = poses.clone()
    out[:, :3, :3] = rz @ poses[:, :3, :3]
    out[:, 0, 3] += shift * heading.cos()
    out[:, 1, 3] += shift * heading.sin()
    return out.reshape(cam2ego.shape).to(device=cam2ego.device, dtype=cam2ego.dtype)
