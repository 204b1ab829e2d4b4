"""``DrivingDataset``: a torch ``Dataset`` over any source of schema ``Sample``s (the procedural world, nuScenes)
that applies augmentation.

A source is anything with ``len(source)`` and ``source[i] -> Sample``. Optional cheap metadata the samplers
use when present (else the sample is loaded once and the answer cached):

- ``frame_info(i)`` with ``.scene_id`` / ``.frame_index`` (``NuScenesSource``) or ``locate(i) -> (scene_id,
  frame_index)`` (``ProceduralDataset``);
- ``class_labels(i) -> int64 [M]``.

Randomness is a pure function of (seed, epoch, item): a frame draws from ``default_rng([seed, epoch, 0,
index])``; a frame requested as part of a sequence (``FrameRequest``, from the sequence sampler) draws its
augmentation parameters from ``default_rng([seed, epoch, 1, sequence])``, the same for every frame of the
sequence, and its per-frame randomness (point shuffle, GT paste) from the frame's own generator. So results do
not depend on DataLoader workers; call :meth:`DrivingDataset.set_epoch` before each epoch's iterator.

Bad data (a :class:`~unilion.data.errors.SampleDataError` from the source: corrupt or missing file, NaN pose,
unknown class) raises by default. With ``on_error="skip"`` the dataset logs a warning naming the file and the
sample and returns the next loadable index instead, deterministically: item i is the first of i, i + 1, ...
(wrapping around, at most ``max_skips`` tries) whose sample loads. The returned ``DatasetItem.index`` is the
index actually loaded; its augmentation still draws from the REQUESTED index's generator (so a substitute is
not an exact copy of its neighbour's item), and a substitute from another scene than the requested frame's
starts its sequence (``sequence_start=True``: the temporal memory resets rather than fusing two scenes). For
the samplers' metadata a bad frame has no labels (class-balanced sampling never draws it).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import torch.utils.data

from .augment import AugmentConfig, AugmentedSample, Augmenter
from .errors import SampleDataError, check_on_error
from .schema import Sample

log = logging.getLogger(__name__)


class SampleSource(Protocol):
    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...


class FrameRequest(NamedTuple):
    """A frame asked for as part of a sequence: dataset index, sequence id (shared augmentation draw) and
    whether it is the sequence's first frame (the temporal memory of its batch slot resets)."""

    index: int
    sequence: int
    start: bool


@dataclass(eq=False)
class DatasetItem:
    """What the dataset returns: the augmented frame, its dataset index, its sequence id (−1 outside a
    sequence) and whether a sequence starts with it (True outside a sequence)."""

    frame: AugmentedSample
    index: int
    sequence: int = -1
    sequence_start: bool = True


class DrivingDataset(torch.utils.data.Dataset):
    """Augmented frames of ``source``.

    Args:
        source: a ``SampleSource``.
        augment: an ``Augmenter`` or an ``AugmentConfig`` (None: ``AugmentConfig(train=False)``: no random
            augmentation, test-time image resize / crop, range filters).
        seed: base seed of every draw.
        on_error: ``"raise"`` (default) or ``"skip"`` bad samples (see the module doc).
        max_skips: with ``"skip"``, how many following indices to try before giving up (raising).
    """

    def __init__(self, source: SampleSource, augment: Augmenter | AugmentConfig | None = None,
                 seed: int = 0, on_error: str = "raise", max_skips: int = 100) -> None:
        self.source = source
        self.on_error = check_on_error(on_error)
        if max_skips < 0:
            raise ValueError(f"max_skips: expected >= 0, got {max_skips}")
        self.max_skips = int(max_skips)
        self._bad: set[int] = set()  # indices found bad (per process; only saves re-reading them)
        if augment is None:
            augment = AugmentConfig(train=False)
        self.augmenter = augment if isinstance(augment, Augmenter) else Augmenter(augment)
        self.seed = int(seed)
        self.epoch = 0
        self._keys: dict[int, tuple[str, int]] = {}
        self._labels: dict[int, np.ndarray] = {}

    def set_epoch(self, epoch: int) -> None:
        """Use the draws of ``epoch`` from now on."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, item: int | FrameRequest) -> DatasetItem:
        if isinstance(item, FrameRequest):
            index, sequence, start = int(item.index), int(item.sequence), bool(item.start)
        else:
            index, sequence, start = int(item), -1, True
        loaded, sample = self._load(index)
        if loaded != index and self.frame_key(loaded)[0] != self.frame_key(index)[0]:
            start = True
        rng = np.random.default_rng([self.seed, self.epoch, 0, index])
        params = None
        if sequence >= 0:
            params = self.augmenter.draw(np.random.default_rng([self.seed, self.epoch, 1, sequence]),
                                         sample.images.shape[1:3])
        return DatasetItem(self.augmenter(sample, rng, params), loaded, sequence, start)

    def _load(self, index: int) -> tuple[int, Sample]:
        """(index loaded, its sample): ``index`` itself, or with ``on_error="skip"`` the next loadable one."""
        if self.on_error == "raise":
            return index, self.source[index]
        n = len(self.source)
        for step in range(min(n, self.max_skips + 1)):
            j = (index + step) % n
            if j in self._bad:
                continue
            try:
                return j, self.source[j]
            except SampleDataError as e:
                self._skipped(j, e)
        raise SampleDataError(f"on_error='skip': no loadable sample among {min(n, self.max_skips + 1)} indices "
                              f"from {index}")

    def _skipped(self, index: int, error: SampleDataError) -> None:
        self._bad.add(index)
        log.warning("skipping bad sample at dataset index %d (file %s, sample %s): %s", index, error.path,
                    error.sample, error)

    # ------------------------------------------------------------------------------- sampler metadata
    def frame_key(self, index: int) -> tuple[str, int]:
        """(scene id, frame index) of item ``index``, from the source's metadata when it has some."""
        if index not in self._keys:
            src = self.source
            if hasattr(src, "frame_info"):
                info = src.frame_info(index)
                key = (info.scene_id, int(info.frame_index))
            elif hasattr(src, "locate"):
                scene, frame = src.locate(index)
                key = (scene, int(frame))
            else:
                try:
                    s = src[index]
                except SampleDataError as e:
                    if self.on_error == "raise":
                        raise
                    self._skipped(index, e)
                    key = (f"unreadable-{index}", 0)  # a sequence of its own
                    self._labels.setdefault(index, np.zeros(0, np.int64))
                else:
                    key = (s.scene_id, int(s.frame_index))
                    self._labels.setdefault(index, s.labels)
            self._keys[index] = key
        return self._keys[index]

    def class_labels(self, index: int) -> np.ndarray:
        """int64 [M] detection labels of item ``index`` before augmentation."""
        if index not in self._labels:
            src = self.source
            try:
                self._labels[index] = (np.asarray(src.class_labels(index), np.int64)
                                       if hasattr(src, "class_labels") else src[index].labels)
            except SampleDataError as e:
                if self.on_error == "raise":
                    raise
                self._skipped(index, e)
                self._labels[index] = np.zeros(0, np.int64)
        return self._labels[index]
