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

Geometry is evaluated in float64 on the host: the camera tensors come over in one device-to-host copy (CPU
float64 tensors are read in place), the value checks and the per-camera matrices are numpy (a few dozen tiny
matrices: on a GPU each torch op would be a kernel launch; each numpy call costs microseconds, so the matrices
go through the checks and inverses as one stack), and the parameter rows go back as one float64 [B*N, 18]
tensor, so every backend gets the same numbers; the layouts of the rows are documented in
``unilion.kernels.camera_lift.reference``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from unilion.autograd import checks
from unilion.kernels.camera_lift.reference import PARAMS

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


def num_depth_bins(depth_bins: Sequence[float]) -> int:
    """D of ``arange(start, stop, step)`` (BEVDet's ``grid_config['depth']``)."""
    start, stop, step = depth_bins
    return _arange_length(float(start), float(stop), float(step))


@functools.lru_cache(maxsize=64)
def _arange_length(start: float, stop: float, step: float) -> int:
    """Cached: a tensor a call otherwise, on every lift."""
    return len(torch.arange(start, stop, step, dtype=torch.float64))


def check_depth_bins(value: object) -> tuple[float, float, float]:
    start, stop, step = checks.float_tuple("depth_bins", value, 3)
    if step <= 0 or stop <= start:
        raise ValueError(f"depth_bins: expected (start, stop, step) with stop > start and step > 0, got {value!r}")
    return start, stop, step


class Cameras(NamedTuple):
    """Checked cameras on the host, float64 numpy arrays (those of CPU float64 tensors may be views of them:
    read only); augmentation not given is identity. The inverses come out of the invertibility checks."""

    cam2ego: np.ndarray  # (B, N, 4, 4)
    intrinsics: np.ndarray  # (B, N, 3, 3)
    img_aug_rot: np.ndarray  # (B, N, 3, 3)
    img_aug_trans: np.ndarray  # (B, N, 3)
    bev_aug: np.ndarray  # (B, 4, 4)
    image_affine: np.ndarray  # (B, N, 3, 3): the image augmentation as one homogeneous matrix
    inverse_intrinsics: np.ndarray  # (B, N, 3, 3)
    inverse_image_affine: np.ndarray  # (B, N, 3, 3)
    inverse_rotation: np.ndarray | None  # (B, N, 3, 3): of cam2ego[..., :3, :3] if need_cam2ego_inverse


def check_cameras(cam2ego: object, intrinsics: object, img_aug_rot: object, img_aug_trans: object,
                  device: torch.device, batch: int | None = None, cams: int | None = None,
                  need_cam2ego_inverse: bool = False, bev_aug: torch.Tensor | None = None) -> Cameras:
    """Validate the camera matrices (shapes, dtypes, device, invertibility, affine image augmentation).

    ``batch`` / ``cams`` are the counts the other inputs imply (taken from cam2ego when None). None image
    augmentation means identity. ``bev_aug``: a ``check_bev_aug`` result (None: identity), copied along.
    The given tensors reach the host in one device-to-host copy (the only sync; CPU float64 tensors are read
    in place); the value checks run there, and give the inverses the parameters need.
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
    if img_aug_rot is not None:
        checks.tensor("img_aug_rot", img_aug_rot, ndim=4, dtypes=checks.FLOAT_DTYPES, shape=(batch, cams, 3, 3))
        named.append(("img_aug_rot", img_aug_rot))
    if img_aug_trans is not None:
        checks.tensor("img_aug_trans", img_aug_trans, ndim=3, dtypes=checks.FLOAT_DTYPES, shape=(batch, cams, 3))
        named.append(("img_aug_trans", img_aug_trans))
    if cam2ego.device != device:
        raise ValueError(f"cam2ego: expected device {device}, got {cam2ego.device}")
    checks.same_device(named)

    rot_given, trans_given = img_aug_rot is not None, img_aug_trans is not None
    cam2ego, intrinsics, img_aug_rot, img_aug_trans, bev_aug = _to_host(
        [cam2ego, intrinsics, img_aug_rot, img_aug_trans, bev_aug])
    if not rot_given:
        img_aug_rot = _identities((batch, cams), _EYE3)
    if not trans_given:
        img_aug_trans = np.zeros((batch, cams, 3))
    if bev_aug is None:
        bev_aug = _identities((batch,), _EYE4)
    image_affine = _image_affine(img_aug_rot, img_aug_trans) if rot_given or trans_given else img_aug_rot

    # one stack: the matrices under test (intrinsics, img_aug_rot if given, the cam2ego rotation if asked), then
    # the image affine (inverted, not tested; always there, so k >= 2: see _adjugates); augmentation not given
    # is identity and needs no check
    tested = [intrinsics] + ([img_aug_rot] if rot_given else []) + (
        [cam2ego[..., :3, :3]] if need_cam2ego_inverse else [])
    with np.errstate(all="ignore"):
        stacked, adjugates, dets = _adjugates(tested + [image_affine])
        invertible = np.logical_and.reduce(_invertible(stacked[:len(tested)], dets[:len(tested)]), axis=(1, 2))
        if not invertible[0]:
            raise ValueError("intrinsics: every camera matrix must be invertible")
        if rot_given and not invertible[1]:
            raise ValueError("img_aug_rot: every image-augmentation matrix must be invertible")
        if (rot_given and np.count_nonzero(img_aug_rot[..., 2, :] != _AFFINE_ROW)) or (
                trans_given and np.count_nonzero(img_aug_trans[..., 2])):
            raise ValueError("img_aug_rot: image augmentation must be a 2-D affine map: last row of img_aug_rot "
                             "(0, 0, 1) and img_aug_trans[..., 2] == 0")
        if need_cam2ego_inverse and not invertible[-1]:
            raise ValueError("cam2ego: the rotation part of every camera pose must be invertible")
        inverses = adjugates / dets[..., None, None]
    return Cameras(cam2ego, intrinsics, img_aug_rot, img_aug_trans, bev_aug, image_affine,
                   inverse_intrinsics=inverses[0], inverse_image_affine=inverses[-1],
                   inverse_rotation=inverses[len(tested) - 1] if need_cam2ego_inverse else None)


def check_bev_aug(bev_aug: object, batch: int, device: torch.device) -> torch.Tensor | None:
    """bev_aug (B, 4, 4) float on ``device``, or None (identity); for ``check_cameras`` to copy to the host."""
    if bev_aug is None:
        return None
    checks.tensor("bev_aug", bev_aug, ndim=3, dtypes=checks.FLOAT_DTYPES, shape=(batch, 4, 4))
    if bev_aug.device != device:
        raise ValueError(f"bev_aug: expected device {device}, got {bev_aug.device}")
    return bev_aug


def _to_host(tensors: Sequence[torch.Tensor | None]) -> list[np.ndarray | None]:
    """C-contiguous float64 numpy arrays of small float tensors of one device (None stays None): CPU float64
    tensors read in place (copied only where not contiguous), any others in one device-to-host copy."""
    given = [t for t in tensors if t is not None]
    if given[0].is_cpu and all(t.dtype == torch.float64 for t in given):
        return [None if t is None else np.ascontiguousarray((t.detach() if t.requires_grad else t).numpy())
                for t in tensors]
    with torch.no_grad():
        flat = torch.cat([t.reshape(-1) for t in given]).to("cpu", torch.float64).numpy()
    out, start = [], 0
    for t in tensors:
        if t is not None:
            out.append(flat[start:start + t.numel()].reshape(t.shape))
            start += t.numel()
        else:
            out.append(None)
    return out


_EYE3, _EYE4 = np.eye(3), np.eye(4)
_AFFINE_ROW = np.array([0.0, 0.0, 1.0])  # the last row of an affine img_aug_rot


def _identities(shape: tuple[int, ...], eye: np.ndarray) -> np.ndarray:
    """float64 (*shape, n, n): copies of the n x n identity ``eye`` (np.broadcast_to costs 4-6 us)."""
    out = np.empty((*shape, *eye.shape))
    out[...] = eye
    return out


def _adjugates(matrices: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stack (k, ..., 3, 3), adjugates (k, ..., 3, 3), determinants (k, ...)) of k float64 (..., 3, 3) arrays
    of one shape, by cofactors.

    The stack is written with its rows and columns wrapped around (5 x 5: index 3, 4 = 0, 1), so that every
    cofactor m[i+1, j+1] m[i+2, j+2] - m[i+1, j+2] m[i+2, j+1] (row i: the cross product of rows i + 1 and
    i + 2) is a product of plain slices; the determinant is row 0 dotted with its cofactor row. The stack is
    in Fortran order (entry-major) like the fancy-indexed cofactors before it: for k >= 2, np.matmul with an
    inverse (adjugate / det) takes numpy's own loop, not BLAS, and the parameters keep their bits.
    """
    wrapped = np.empty((len(matrices), *matrices[0].shape[:-2], 5, 5), order="F")
    for k, m in enumerate(matrices):
        wrapped[k, ..., :3, :3] = m
    wrapped[..., 3:, :3] = wrapped[..., :2, :3]
    wrapped[..., 3:] = wrapped[..., :2]
    cofactors = wrapped[..., 1:4, 1:4] * wrapped[..., 2:5, 2:5] - wrapped[..., 1:4, 2:5] * wrapped[..., 2:5, 1:4]
    stacked = wrapped[..., :3, :3]
    return stacked, cofactors.swapaxes(-1, -2), np.add.reduce(stacked[..., 0, :] * cofactors[..., 0, :], -1)


def _invertible(m: np.ndarray, det: np.ndarray) -> np.ndarray:
    """bool (...): whether each (..., 3, 3) matrix (determinant ``det``) passes the scale-free volume test:
    |det| / (product of the row norms) (1 for orthogonal rows, 0 for dependent ones) above _MIN_VOLUME; False
    for NaN (NaN / Inf entries). Run under ``np.errstate(all="ignore")``."""
    volume = np.abs(det) / np.multiply.reduce(np.sqrt(np.add.reduce(m * m, -1)), -1)
    return volume > _MIN_VOLUME


def _image_affine(img_aug_rot: np.ndarray, img_aug_trans: np.ndarray) -> np.ndarray:
    """The image augmentation as one homogeneous (..., 3, 3) matrix (translation folded into the last column)."""
    affine = img_aug_rot.copy()
    affine[..., :, 2] += img_aug_trans
    return affine


def _upload(blocks: Sequence[np.ndarray], device: torch.device) -> torch.Tensor:
    """float64 (B, N, ...) blocks, each flattened row-major per camera and laid side by side: the float64
    [B*N, PARAMS] parameter rows, copied to ``device``."""
    params = np.concatenate([b.reshape(*b.shape[:2], -1) for b in blocks], axis=-1).reshape(-1, PARAMS)
    return torch.from_numpy(params).to(device, non_blocking=True)


def lift_params(cameras: Cameras, device: torch.device) -> torch.Tensor:
    """float64 [B*N, 18] rows (M (3x3), o (3), inverse image affine (2x3)) on ``device``.

    A feature pixel at image pixel (u, v) and depth d lifts to o + d * M @ (A @ (u, v, 1), 1).
    """
    bev_rot = cameras.bev_aug[:, None, :3, :3]
    m = bev_rot @ cameras.cam2ego[..., :3, :3] @ cameras.inverse_intrinsics
    o = (bev_rot @ cameras.cam2ego[..., :3, 3:])[..., 0] + cameras.bev_aug[:, None, :3, 3]
    return _upload([m, o, cameras.inverse_image_affine[..., :2, :]], device)


def projection_params(cameras: Cameras, device: torch.device) -> torch.Tensor:
    """float64 [B*N, 18] rows (P = K @ ego2cam[:3] (3x4), image affine (2x3)) on ``device``; the cameras
    checked with ``need_cam2ego_inverse``."""
    rotation_inv = cameras.inverse_rotation
    if rotation_inv is None:
        raise ValueError("cameras: projection_params needs cameras checked with need_cam2ego_inverse=True")
    ego2cam = np.concatenate([rotation_inv, -(rotation_inv @ cameras.cam2ego[..., :3, 3:])], axis=-1)
    p = cameras.intrinsics @ ego2cam
    return _upload([p, cameras.image_affine[..., :2, :]], device)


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
