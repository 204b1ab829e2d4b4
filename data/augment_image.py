"""Image augmentation (resize, crop, horizontal flip, rotation) as the 2-D affine pixel map the camera
geometry receives: augmented pixel = ``img_aug_rot @ (u, v, 1) + img_aug_trans`` (BEVDet / BEVFusion's
``post_rot`` / ``post_tran``; see :mod:`unilion.autograd.camera_geometry`).

Pixel coordinates are those of the intrinsics K: u right, v down, integer values at pixel centres (pixel
(row i, column j) is at (u, v) = (j, i)). The recipe is BEVFusion's ``ImageAug3D``: resize by r, crop a
``final_size`` window (bottom-aligned up to ``bottom_crop_range``, random horizontal offset), flip left ↔
right, rotate by α degrees counter-clockwise (as seen in the image) about the window centre. The warp is
computed from the same affine (antialiased resize, then bilinear sampling with zero fill), so a point that
projects to pixel p in the original image is found at ``img_aug_rot @ p + img_aug_trans`` in the augmented
one — exactly, not up to the half-pixel conventions of PIL's resize / rotate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class ImageAugParams:
    """One camera's augmentation: resized size (H, W), crop origin (x0, y0) in the resized image, final
    size (H, W), flip, rotation (degrees, counter-clockwise in the image)."""

    resized_size: tuple[int, int]
    crop: tuple[int, int]
    final_size: tuple[int, int]
    flip: bool = False
    rotation_deg: float = 0.0

    def affine(self, image_size: tuple[int, int]) -> np.ndarray:
        """float64 [3, 3] original pixel (u, v, 1) → augmented pixel, for an original image (H, W)."""
        h, w = image_size
        rh, rw = self.resized_size
        sx, sy = rw / w, rh / h
        # resize with align_corners=False: continuous x_c = u + 0.5 scales by s
        m = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        return self._window_affine() @ m

    def _window_affine(self) -> np.ndarray:
        """Resized-image pixel → final pixel: crop, flip, rotate."""
        fh, fw = self.final_size
        m = np.array([[1.0, 0.0, -self.crop[0]], [0.0, 1.0, -self.crop[1]], [0.0, 0.0, 1.0]])
        if self.flip:
            m = np.array([[-1.0, 0.0, fw - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ m
        if self.rotation_deg:
            a = math.radians(self.rotation_deg)
            c, s = math.cos(a), math.sin(a)
            cx, cy = (fw - 1) / 2.0, (fh - 1) / 2.0
            rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # CCW on screen (v points down)
            to_c = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
            m = np.linalg.inv(to_c) @ rot @ to_c @ m
        return m

    def rot_trans(self, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(img_aug_rot float64 [3, 3] with last row (0, 0, 1), img_aug_trans float64 [3] with last entry 0)."""
        m = self.affine(image_size)
        rot = np.eye(3)
        rot[:2, :2] = m[:2, :2]
        return rot, np.array([m[0, 2], m[1, 2], 0.0])


@dataclass(frozen=True)
class ImageAugConfig:
    """Ranges of the image augmentation.

    final_size: (H, W) of the network input (ResNet-50 config 256 × 704; Swin-T 384 × 1056).
    resize_range: r = (final W / image W) × uniform(resize_range); the default spans BEVFusion's
        [0.38, 0.55] for 1600 → 704. Test time uses the mean.
    bottom_crop_range: fraction of the resized height cut off at the bottom (uniform; mean at test time).
    rotation_range_deg: uniform α; flip_prob: probability of a horizontal flip.
    """

    final_size: tuple[int, int] = (256, 704)
    resize_range: tuple[float, float] = (0.864, 1.25)
    bottom_crop_range: tuple[float, float] = (0.0, 0.0)
    rotation_range_deg: tuple[float, float] = (-5.4, 5.4)
    flip_prob: float = 0.5

    def _fit(self, image_size: tuple[int, int], relative: float) -> tuple[tuple[int, int], float]:
        h, w = image_size
        r = self.final_size[1] / w * relative
        rh, rw = int(h * r), int(w * r)
        if rh < self.final_size[0] or rw < self.final_size[1]:
            # never crop outside the image: grow to cover the window (matters for small renders)
            r = max(self.final_size[0] / h, self.final_size[1] / w)
            rh, rw = max(int(math.ceil(h * r)), self.final_size[0]), max(int(math.ceil(w * r)), self.final_size[1])
        return (rh, rw), r

    def draw(self, rng: np.random.Generator, image_size: tuple[int, int]) -> ImageAugParams:
        """Random train-time parameters for one camera of original size (H, W) (always four draws)."""
        relative, bottom, rot, flip = (rng.uniform(*self.resize_range), rng.uniform(*self.bottom_crop_range),
                                       rng.uniform(*self.rotation_range_deg), rng.uniform())
        (rh, rw), _ = self._fit(image_size, float(relative))
        fh, fw = self.final_size
        y0 = max(0, int((1 - bottom) * rh) - fh)
        x0 = int(rng.uniform(0, max(0, rw - fw)))
        return ImageAugParams((rh, rw), (x0, y0), self.final_size, bool(flip < self.flip_prob), float(rot))

    def test_params(self, image_size: tuple[int, int]) -> ImageAugParams:
        """Deterministic test-time parameters: mean resize, mean bottom crop, centred horizontally."""
        (rh, rw), _ = self._fit(image_size, float(np.mean(self.resize_range)))
        fh, fw = self.final_size
        y0 = max(0, int((1 - float(np.mean(self.bottom_crop_range))) * rh) - fh)
        return ImageAugParams((rh, rw), (max(0, rw - fw) // 2, y0), self.final_size)


def identity_params(image_size: tuple[int, int]) -> ImageAugParams:
    """Parameters that leave an image of size (H, W) unchanged."""
    return ImageAugParams(tuple(image_size), (0, 0), tuple(image_size))


def warp_image(image: np.ndarray, params: ImageAugParams) -> np.ndarray:
    """Augment one image uint8 [H, W, 3] → uint8 [final H, final W, 3] (zero outside the source)."""
    h, w = image.shape[:2]
    if params == identity_params((h, w)):
        return image.copy()
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
    rh, rw = params.resized_size
    if (rh, rw) != (h, w):
        x = F.interpolate(x, size=(rh, rw), mode="bilinear", align_corners=False, antialias=True)
    fh, fw = params.final_size
    inv = np.linalg.inv(params._window_affine())  # final pixel -> resized pixel
    v, u = np.meshgrid(np.arange(fh, dtype=np.float64), np.arange(fw, dtype=np.float64), indexing="ij")
    src_u = inv[0, 0] * u + inv[0, 1] * v + inv[0, 2]
    src_v = inv[1, 0] * u + inv[1, 1] * v + inv[1, 2]
    exact = np.array_equal(inv[:2, :2], np.eye(2)) or np.array_equal(inv[:2, :2], np.diag([-1.0, 1.0]))
    if exact and float(inv[0, 2]).is_integer() and float(inv[1, 2]).is_integer():
        # crop / flip only: integer pixel moves, copy without interpolation
        out = torch.zeros((1, 3, fh, fw))
        ui, vi = src_u.astype(np.int64), src_v.astype(np.int64)
        ok = (ui >= 0) & (ui < rw) & (vi >= 0) & (vi < rh)
        out[0, :, torch.from_numpy(v[ok].astype(np.int64)), torch.from_numpy(u[ok].astype(np.int64))] = \
            x[0, :, torch.from_numpy(vi[ok]), torch.from_numpy(ui[ok])]
    else:
        grid = np.stack([2.0 * src_u / max(rw - 1, 1) - 1.0, 2.0 * src_v / max(rh - 1, 1) - 1.0], axis=-1)
        out = F.grid_sample(x, torch.from_numpy(grid)[None].float(), mode="bilinear", padding_mode="zeros",
                            align_corners=True)
    return out[0].round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()


def augment_images(images: np.ndarray, params: list[ImageAugParams]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Augment uint8 [N, H, W, 3] camera images: (images uint8 [N, fH, fW, 3], img_aug_rot float64
    [N, 3, 3], img_aug_trans float64 [N, 3]). Every camera must share one final size."""
    if len(params) != images.shape[0]:
        raise ValueError(f"augment_images: {len(params)} parameter sets for {images.shape[0]} images")
    if len({p.final_size for p in params}) > 1:
        raise ValueError("augment_images: every camera needs the same final size")
    size = tuple(images.shape[1:3])
    out = np.stack([warp_image(im, p) for im, p in zip(images, params)])
    rt = [p.rot_trans(size) for p in params]
    return out, np.stack([r for r, _ in rt]), np.stack([t for _, t in rt])
