"""Resumable, deterministic data order and per-sample randomness.

* :class:`ResumableDistributedSampler` is a :class:`torch.utils.data.DistributedSampler` (the permutation of an
  epoch depends only on ``seed`` and the epoch; each rank takes every ``num_replicas``-th index) that can start
  an epoch part-way (the samples a rank already consumed are skipped) and yields ``(epoch, index)`` keys.
* :class:`SeededDataset` runs ``dataset[index]`` under RNGs (Python ``random``, NumPy's global RNG, torch's
  CPU generator) seeded from ``(seed, epoch, index)``, restoring the caller's RNG state afterwards.  A sample's
  augmentation is therefore the same whichever process, worker or resumption draws it, which makes a resumed
  run step-for-step identical to an uninterrupted one.
"""
from __future__ import annotations

import contextlib
import hashlib
import random
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

__all__ = ["ResumableDistributedSampler", "SeededDataset", "QueriesPerObject", "sample_seed", "seeded_rng"]


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """A 63-bit seed derived from ``(seed, epoch, index)`` (stable across processes and Python versions)."""
    h = hashlib.blake2b(f"{int(seed)}/{int(epoch)}/{int(index)}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & ((1 << 63) - 1)


@contextlib.contextmanager
def seeded_rng(seed: int):
    """Seeds ``random``, NumPy's global RNG and torch's CPU RNG with ``seed``; restores their states on exit."""
    py, npy, th = random.getstate(), np.random.get_state(), torch.get_rng_state()
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)
    try:
        yield
    finally:
        random.setstate(py)
        np.random.set_state(npy)
        torch.set_rng_state(th)


class ResumableDistributedSampler(DistributedSampler):
    """A :class:`DistributedSampler` that yields ``(epoch, index)`` and can resume part-way through an epoch.

    Args:
        dataset: the dataset (only its length is used).
        num_replicas, rank: the process group layout (explicit, so no process group is needed for one process).
        seed: the shuffling seed (the permutation of epoch ``e`` is ``randperm(n, seed + e)``, as
            DistributedSampler).
        shuffle: shuffle each epoch.
        drop_last: drop the tail that does not divide evenly among the replicas (otherwise it is padded).

    ``set_epoch(epoch, start)`` selects the epoch and skips the first ``start`` samples of this rank's share.

    Example:
        >>> s = ResumableDistributedSampler(range(10), num_replicas=2, rank=1, seed=0)
        >>> s.set_epoch(3, start=2)
        >>> keys = list(s)
        >>> len(keys), keys[0][0]
        (3, 3)
    """

    def __init__(self, dataset, num_replicas: int = 1, rank: int = 0, seed: int = 0, shuffle: bool = True,
                 drop_last: bool = True) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=drop_last)
        self.start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        if not 0 <= start <= self.num_samples:
            raise ValueError(f"start: expected 0 <= start <= {self.num_samples} (this rank's samples per epoch), "
                             f"got {start}")
        super().set_epoch(epoch)
        self.start = int(start)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        idx = list(super().__iter__())[self.start:]
        return iter([(self.epoch, i) for i in idx])

    def __len__(self) -> int:
        return self.num_samples - self.start


class SeededDataset(Dataset):
    """Wraps a map-style dataset: item ``(epoch, index)`` is ``dataset[index]`` drawn under
    :func:`seeded_rng` ``(sample_seed(seed, epoch, index))``, after ``dataset.set_epoch(epoch)`` when the dataset
    has one (datasets that draw from their own ``(seed, epoch, index)`` generator).  A plain int key means
    epoch 0."""

    def __init__(self, dataset: Dataset, seed: int = 0) -> None:
        self.dataset = dataset
        self.seed = int(seed)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, index = key if isinstance(key, tuple) else (0, key)
        if hasattr(self.dataset, "set_epoch") and getattr(self.dataset, "epoch", None) != epoch:
            self.dataset.set_epoch(epoch)
        with seeded_rng(sample_seed(self.seed, epoch, index)):
            return self.dataset[index]


class QueriesPerObject(Dataset):
    """``queries`` query samples per object and epoch (the paper: 10 viewpoints of each object per epoch).

    Item ``j`` of epoch ``e`` is ``dataset[groups[obj][perm[j % queries]]]`` with ``obj`` the ``j // queries``-th
    object and ``perm`` a permutation of that object's views drawn from ``(seed, e, obj)`` (with replacement when
    the object has fewer views than ``queries``).  Call :meth:`set_epoch` (:class:`SeededDataset` does).

    Args:
        dataset: the per-view dataset.
        groups: ``{obj_id: indices into dataset}`` of each object's views.
        queries: queries per object per epoch.
        seed: the view-selection seed.

    Example:
        >>> ds = QueriesPerObject(list(range(10)), {1: [0, 1, 2, 3], 2: [4, 5, 6, 7, 8, 9]}, queries=2)
        >>> len(ds), ds[0] < 4, ds[1] < 4, ds[2] >= 4
        (4, True, True, True)
    """

    def __init__(self, dataset: Dataset, groups: dict[int, "np.ndarray | list[int]"], queries: int = 10,
                 seed: int = 0) -> None:
        if isinstance(queries, bool) or not isinstance(queries, int) or queries < 1:
            raise ValueError(f"queries: expected an int >= 1, got {queries!r}")
        if not groups or any(len(v) == 0 for v in groups.values()):
            raise ValueError("groups: expected a non-empty {obj_id: non-empty view indices} mapping")
        self.dataset = dataset
        self.objs = sorted(int(o) for o in groups)
        self.groups = {int(o): np.asarray(v, dtype=np.int64) for o, v in groups.items()}
        self.queries = int(queries)
        self.seed = int(seed)
        self.epoch = 0
        self._table: dict[int, np.ndarray] = {}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self._table = {}
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.objs) * self.queries

    def view_index(self, j: int) -> int:
        """The index into ``dataset`` of item ``j`` in the current epoch."""
        if not 0 <= j < len(self):
            raise IndexError(f"index {j} out of range [0, {len(self)})")
        obj = self.objs[j // self.queries]
        if obj not in self._table:
            g = self.groups[obj]
            rng = np.random.default_rng([self.seed, self.epoch, obj])
            self._table[obj] = g[rng.permutation(len(g))[: self.queries]] if len(g) >= self.queries else \
                g[rng.integers(0, len(g), self.queries)]
        return int(self._table[obj][j % self.queries])

    def __getitem__(self, j: int):
        return self.dataset[self.view_index(j)]
