"""Samplers: class-balanced (CBGS) frame sampling and streaming sequences for temporal training.

Both take a ``DrivingDataset`` (or anything with ``len``, ``class_labels(i)`` / ``frame_key(i)``), are
deterministic in (seed, epoch) — call ``set_epoch`` each epoch — and can split their output over
``num_replicas`` distributed ranks.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch.utils.data

from .classes import DETECTION_CLASSES
from .dataset import FrameRequest


class ClassBalancedSampler(torch.utils.data.Sampler[int]):
    """CBGS (mmdet3d ``CBGSDataset``): every class gets about the same share of sampled frames.

    A frame is listed under each class it contains; class c's list (n_c entries out of N = Σ n_c) is
    resampled with replacement to ``int(n_c · (1/K) / (n_c / N))`` = about N / K entries (K = classes
    present), and the union is shuffled. Frames with no object of any class are never drawn (as in mmdet3d).
    Drawn anew each epoch from (seed, epoch).
    """

    def __init__(self, dataset, num_classes: int = len(DETECTION_CLASSES), seed: int = 0,
                 num_replicas: int = 1, rank: int = 0) -> None:
        self.dataset, self.seed, self.epoch = dataset, int(seed), 0
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        if not 0 <= self.rank < self.num_replicas:
            raise ValueError(f"rank: expected 0..{self.num_replicas - 1}, got {rank}")
        self.class_indices: list[np.ndarray] = [np.zeros(0, np.int64) for _ in range(num_classes)]
        per_class: list[list[int]] = [[] for _ in range(num_classes)]
        for i in range(len(dataset)):
            for c in np.unique(np.asarray(dataset.class_labels(i), np.int64)):
                per_class[int(c)].append(i)
        self.class_indices = [np.asarray(v, np.int64) for v in per_class]
        total = sum(len(v) for v in per_class)
        present = [len(v) for v in per_class if len(v)]
        # int(n_c * (1 / K) / (n_c / N)): mmdet3d's rounding, over the classes that occur
        self.counts = [int(len(v) * (1.0 / len(present)) / (len(v) / total)) if len(v) else 0 for v in per_class]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _indices(self) -> np.ndarray:
        rng = np.random.default_rng([self.seed, self.epoch])
        picks = [rng.choice(idx, n, replace=True) for idx, n in zip(self.class_indices, self.counts) if n]
        out = np.concatenate(picks) if picks else np.zeros(0, np.int64)
        out = out[rng.permutation(len(out))]
        per_rank = len(out) // self.num_replicas
        return out[self.rank * per_rank:(self.rank + 1) * per_rank]

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices().tolist())

    def __len__(self) -> int:
        return sum(self.counts) // self.num_replicas


def build_sequences(dataset, sequence_length: int | None = None) -> list[list[int]]:
    """Dataset indices grouped into sequences of consecutive frames of one scene, in time order.

    Frames are grouped by scene id and sorted by frame index; a gap in the frame indices starts a new
    sequence; with ``sequence_length`` each scene is cut into chunks of that many frames (the last chunk of a
    scene may be shorter).
    """
    scenes: dict[str, list[tuple[int, int]]] = {}
    for i in range(len(dataset)):
        scene, frame = dataset.frame_key(i)
        scenes.setdefault(scene, []).append((frame, i))
    out: list[list[int]] = []
    for frames in scenes.values():
        frames.sort()
        run: list[int] = []
        previous = None
        for frame, i in frames:
            broken = previous is not None and frame != previous + 1
            if run and (broken or (sequence_length is not None and len(run) == sequence_length)):
                out.append(run)
                run = []
            run.append(i)
            previous = frame
        if run:
            out.append(run)
    return out


class SequenceBatchSampler(torch.utils.data.Sampler[list[FrameRequest]]):
    """Streaming batches for temporal training: slot b of every batch walks the consecutive frames of one
    sequence; when it ends, the slot takes the next sequence of a shuffled queue (its first frame is marked
    ``start``, so the model resets that slot's memory). The epoch ends when a slot needs a sequence and the
    queue is empty (the other slots' unfinished sequences are dropped, so every batch is full).

    Items are ``FrameRequest(index, sequence, start)``: the dataset draws one augmentation per sequence id.
    Use as ``DataLoader(dataset, batch_sampler=sampler, collate_fn=collate)``. Distributed: rank r streams
    the shuffled sequences r, r + R, ...
    """

    def __init__(self, dataset, batch_size: int, sequence_length: int | None = None, shuffle: bool = True,
                 seed: int = 0, num_replicas: int = 1, rank: int = 0) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank: expected 0..{num_replicas - 1}, got {rank}")
        self.sequences = build_sequences(dataset, sequence_length)
        self.batch_size, self.shuffle, self.seed, self.epoch = int(batch_size), shuffle, int(seed), 0
        self.num_replicas, self.rank = int(num_replicas), int(rank)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _order(self) -> list[int]:
        order = np.arange(len(self.sequences))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.sequences))
        return order[self.rank::self.num_replicas].tolist()

    def __iter__(self) -> Iterator[list[FrameRequest]]:
        queue = self._order()
        queue.reverse()  # pop() from the end = take in order
        slots: list[tuple[int, int]] = []  # (sequence id, position within it)
        for _ in range(self.batch_size):
            if not queue:
                return
            slots.append((queue.pop(), 0))
        while True:
            batch = []
            for seq, pos in slots:
                batch.append(FrameRequest(self.sequences[seq][pos], seq, pos == 0))
            yield batch
            for b, (seq, pos) in enumerate(slots):
                if pos + 1 < len(self.sequences[seq]):
                    slots[b] = (seq, pos + 1)
                elif queue:
                    slots[b] = (queue.pop(), 0)
                else:
                    return

    def __len__(self) -> int:
        return sum(1 for _ in self.__iter__())
