"""``ProceduralDataset``: the procedural world as an indexable source of Samples, split into train / val scenes,
optionally backed by the on-disk cache."""

from __future__ import annotations

import os
from collections import OrderedDict

import numpy as np

from ..schema import Sample
from . import cache
from .scene import RenderedScene, SceneConfig, render_scene, scene_id_of

SPLIT_SEED_BASE = {"train": 0, "val": 1_000_000}
"""Scene seeds of a split start here, so train and val never share a scene."""


class ProceduralDataset:
    """``num_scenes`` scenes of ``split`` ('train' or 'val'), each ``config.num_frames`` key frames; item i is
    frame ``i % num_frames`` of scene ``i // num_frames`` (scene order, then time order).

    With ``root`` the scenes are read from the cache there, rendered and written on first use; without it they
    are rendered in memory and the ``scene_cache_size`` most recently used rendered scenes are kept (an LRU), so
    a sequence sampler interleaving up to that many scenes renders each scene once (memory: a default 40-frame
    scene holds about 280 MiB of arrays, and every DataLoader worker keeps its own LRU; for many workers or slots
    use the disk cache, ``root``). Bad cache files raise
    :class:`~unilion.data.world.cache.CacheDataError` naming the file and the sample."""

    def __init__(self, root: str | os.PathLike | None = None, split: str = "train", num_scenes: int = 10,
                 config: SceneConfig = SceneConfig(), first_seed: int = 0, scene_cache_size: int = 4) -> None:
        if split not in SPLIT_SEED_BASE:
            raise ValueError(f"split: expected one of {sorted(SPLIT_SEED_BASE)}, got {split!r}")
        if scene_cache_size < 1:
            raise ValueError(f"scene_cache_size: expected >= 1, got {scene_cache_size}")
        self.root, self.split, self.config = root, split, config
        self.scene_cache_size = int(scene_cache_size)
        self.seeds = [SPLIT_SEED_BASE[split] + first_seed + i for i in range(num_scenes)]
        self.scene_ids = [scene_id_of(s) for s in self.seeds]
        self._config_doc = _jsonable(config.cache_key_fields())
        self._scenes: OrderedDict[int, RenderedScene] = OrderedDict()
        self._meta: dict[str, dict] = {}

    def __len__(self) -> int:
        return len(self.seeds) * self.config.num_frames

    def locate(self, i: int) -> tuple[str, int]:
        """(scene id, frame index) of item ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} samples")
        return self.scene_ids[i // self.config.num_frames], i % self.config.num_frames

    def __getitem__(self, i: int) -> Sample:
        scene_id, k = self.locate(i)
        scene_index = i // self.config.num_frames
        if self.root is None:
            return self._rendered(scene_index).sample(k)
        return cache.read_sample(self.root, scene_id, k, self._cached_meta(scene_index))

    def class_labels(self, i: int) -> np.ndarray:
        """int64 [M] detection labels of item ``i`` without assembling its points or reading its images."""
        scene_id, k = self.locate(i)
        scene_index = i // self.config.num_frames
        if self.root is None:
            return self._rendered(scene_index).frames[k].labels
        return cache.read_labels(self.root, scene_id, k, self._cached_meta(scene_index))

    def prepare(self) -> None:
        """Render and cache every scene not cached yet (needs ``root``)."""
        if self.root is None:
            raise ValueError("prepare: the dataset has no cache root")
        for j in range(len(self.seeds)):
            self._cached_meta(j)

    def _rendered(self, scene_index: int) -> RenderedScene:
        if scene_index in self._scenes:
            self._scenes.move_to_end(scene_index)
        else:
            self._scenes[scene_index] = render_scene(self.seeds[scene_index], self.config)
            while len(self._scenes) > self.scene_cache_size:
                self._scenes.popitem(last=False)
        return self._scenes[scene_index]

    def _cached_meta(self, scene_index: int) -> dict:
        scene_id = self.scene_ids[scene_index]
        if scene_id not in self._meta:
            meta = cache.scene_meta(self.root, scene_id)
            if meta is None:
                # not through the LRU: once on disk the scene is read from there
                cache.write_scene(self.root, render_scene(self.seeds[scene_index], self.config), self._config_doc,
                                  self.split)
                meta = cache.scene_meta(self.root, scene_id)
            if meta["config"] != self._config_doc:
                raise ValueError(f"{os.path.join(self.root, scene_id)}: cached with a different SceneConfig; "
                                 "use another cache root or delete the scene")
            self._meta[scene_id] = meta
        return self._meta[scene_id]


def _jsonable(value: object) -> object:
    """``value`` with tuples turned into lists, as it reads back from JSON."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value
