"""The augmentation pipeline: one draw of parameters, applied consistently to a ``Sample``.

Order (mmdet3d / BEVFusion train pipeline): GT-database paste (optional) → image augmentation → global BEV
augmentation → point and object range filters → point shuffle. Parameters are drawn separately
(:meth:`Augmenter.draw`) from applying them, so every frame of a sequence in temporal training can get the
SAME draw (the temporal memory sees a consistently rotated / flipped world); the point shuffle and GT paste
use the per-call generator.

The result keeps the calibration of the real sensors and carries the augmentation as matrices, which is
what the camera geometry takes (``unilion.autograd.camera_lift``): ``bda`` (augmented LiDAR frame =
``bda`` @ LiDAR frame) and per camera ``img_aug_rot`` / ``img_aug_trans`` (augmented pixel =
``img_aug_rot @ (u, v, 1) + img_aug_trans``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .augment_bev import BevAugConfig, BevAugParams, augment_sample_bev
from .augment_filters import POINT_RANGE, filter_range, shuffle_points
from .augment_gt_sampling import GtDatabase, GtSamplingConfig, paste_objects
from .augment_image import ImageAugConfig, ImageAugParams, augment_images, identity_params
from .schema import NUM_CAMERAS, Sample


@dataclass(frozen=True)
class AugmentConfig:
    """What to augment. ``None`` switches a stage off.

    bev: global rotation / scale / translation / flips (train only).
    image: resize / crop / flip / rotation; at test time its deterministic ``test_params`` are used
        (resize and crop to ``final_size``). None keeps the images as they are.
    point_range: (x0, y0, z0, x1, y1, z1) half-open; box_range: (x0, y0, x1, y1) on box centres.
    shuffle: shuffle points (train only).
    gt_sampling: GT-database paste (train only; needs a database). Off by default.
    train: False = evaluation: no random stage runs, images get test-time resize / crop.
    """

    bev: BevAugConfig | None = field(default_factory=BevAugConfig)
    image: ImageAugConfig | None = field(default_factory=ImageAugConfig)
    point_range: tuple[float, ...] | None = POINT_RANGE
    box_range: tuple[float, ...] | None = (POINT_RANGE[0], POINT_RANGE[1], POINT_RANGE[3], POINT_RANGE[4])
    shuffle: bool = True
    gt_sampling: GtSamplingConfig | None = None
    train: bool = True


@dataclass(frozen=True)
class AugParams:
    """One draw: the BEV parameters and one ``ImageAugParams`` per camera (None: images untouched)."""

    bev: BevAugParams
    images: tuple[ImageAugParams, ...] | None


@dataclass(eq=False)
class AugmentedSample:
    """An augmented frame.

    sample: points, boxes, futures, command, map masks and occupancy in the augmented frame; images
        augmented (uint8 [6, fH, fW, 3]); calibration fields (lidar2ego, ego2global, cam_*) unchanged.
    bda: float64 [4, 4] LiDAR frame → augmented LiDAR frame (so augmented LiDAR → global is
        ``sample.lidar2global @ inv(bda)``).
    img_aug_rot: float64 [6, 3, 3]; img_aug_trans: float64 [6, 3] (original pixel → augmented pixel).
    params: the draw that produced it.
    """

    sample: Sample
    bda: np.ndarray
    img_aug_rot: np.ndarray
    img_aug_trans: np.ndarray
    params: AugParams

    @property
    def lidar2global(self) -> np.ndarray:
        """float64 [4, 4] augmented LiDAR frame → global."""
        return self.sample.lidar2global @ np.linalg.inv(self.bda)

    def cam2lidar(self) -> np.ndarray:
        """float64 [6, 4, 4] camera → (un-augmented) key-frame LiDAR frame, the ``cam2ego`` of the camera lift
        (which applies ``bda`` itself)."""
        return np.linalg.inv(self.sample.lidar2cam())

    def lidar2img(self) -> np.ndarray:
        """float64 [6, 4, 4] augmented LiDAR point → homogeneous augmented pixel (u·d, v·d, d, 1)."""
        aug = np.tile(np.eye(4), (NUM_CAMERAS, 1, 1))
        aug[:, :3, :3] = self.img_aug_rot
        # (u', v') = R (u, v) + t: on homogeneous pixels (u d, v d, d) the translation multiplies d
        aug[:, :2, 2] = self.img_aug_trans[:, :2]
        return aug @ self.sample.lidar2img() @ np.linalg.inv(self.bda)


class Augmenter:
    """Draws and applies augmentation (see :class:`AugmentConfig`)."""

    def __init__(self, config: AugmentConfig | None = None, gt_database: GtDatabase | None = None) -> None:
        self.config = config if config is not None else AugmentConfig()
        if self.config.gt_sampling is not None and gt_database is None and self.config.train:
            raise ValueError("AugmentConfig.gt_sampling needs a gt_database")
        self.gt_database = gt_database

    def draw(self, rng: np.random.Generator, image_size: Sequence[int] | None) -> AugParams:
        """Parameters for one frame (or one whole sequence) with images of (H, W); None / empty: no images.

        At train time the draws are taken in a fixed order (BEV, then camera by camera), so one generator
        state always gives the same parameters whatever the sample."""
        cfg = self.config
        bev = cfg.bev.draw(rng) if (cfg.train and cfg.bev is not None) else BevAugParams()
        images = None
        if image_size is not None and min(image_size) > 0:
            size = (int(image_size[0]), int(image_size[1]))
            if cfg.image is None:
                images = tuple(identity_params(size) for _ in range(NUM_CAMERAS))
            elif cfg.train:
                images = tuple(cfg.image.draw(rng, size) for _ in range(NUM_CAMERAS))
            else:
                images = tuple(cfg.image.test_params(size) for _ in range(NUM_CAMERAS))
        return AugParams(bev, images)

    def __call__(self, sample: Sample, rng: np.random.Generator, params: AugParams | None = None
                 ) -> AugmentedSample:
        """Augment ``sample``; ``params`` from :meth:`draw` (drawn from ``rng`` when None)."""
        cfg = self.config
        size = sample.images.shape[1:3]
        if params is None:
            params = self.draw(rng, size)
        if cfg.train and cfg.gt_sampling is not None and self.gt_database is not None:
            sample = paste_objects(sample, self.gt_database, cfg.gt_sampling, rng)
        rot = np.tile(np.eye(3), (NUM_CAMERAS, 1, 1))
        trans = np.zeros((NUM_CAMERAS, 3))
        if params.images is not None and min(size) > 0:
            images, rot, trans = augment_images(sample.images, list(params.images))
            sample = dataclasses.replace(sample, images=images)
        bda = params.bev.matrix()
        if not np.array_equal(bda, np.eye(4)):
            sample = augment_sample_bev(sample, bda)
        sample = filter_range(sample, cfg.point_range, cfg.box_range)
        if cfg.train and cfg.shuffle:
            sample = shuffle_points(sample, rng)
        return AugmentedSample(sample, bda, rot, trans, params)
