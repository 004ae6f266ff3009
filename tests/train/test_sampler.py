import random

import numpy as np
import pytest
import torch

from posematcher.train import QueriesPerObject, ResumableDistributedSampler, SeededDataset
from tests.train.toy import ToyDataset


class TestResumableDistributedSampler:
    def test_resume_yields_the_rest_of_the_epoch(self):
        full = ResumableDistributedSampler(range(20), seed=4)
        full.set_epoch(3)
        keys = list(full)
        assert sorted(i for _, i in keys) == list(range(20)) and all(e == 3 for e, _ in keys)
        part = ResumableDistributedSampler(range(20), seed=4)
        part.set_epoch(3, start=7)
        assert list(part) == keys[7:] and len(part) == 13

    def test_epochs_and_seeds_differ(self):
        s = ResumableDistributedSampler(range(50), seed=0)
        s.set_epoch(0)
        a = [i for _, i in s]
        s.set_epoch(1)
        b = [i for _, i in s]
        t = ResumableDistributedSampler(range(50), seed=1)
        t.set_epoch(0)
        assert a != b and a != [i for _, i in t]

    @pytest.mark.parametrize("n", [20, 23])
    def test_ranks_are_disjoint(self, n):
        shares = []
        for r in range(3):
            s = ResumableDistributedSampler(range(n), num_replicas=3, rank=r, seed=0)
            s.set_epoch(2)
            shares.append([i for _, i in s])
        flat = [i for sh in shares for i in sh]
        assert len(flat) == len(set(flat)) == 3 * (n // 3)
        assert all(len(sh) == n // 3 for sh in shares)

    def test_exceptions(self):
        s = ResumableDistributedSampler(range(10))
        with pytest.raises(ValueError, match="start"):
            s.set_epoch(0, start=11)


class TestSeededDataset:
    def test_same_key_same_sample_and_caller_rng_untouched(self):
        ds = SeededDataset(ToyDataset(8), seed=5)
        torch.manual_seed(0), np.random.seed(0), random.seed(0)
        a = ds[(2, 3)]
        after = (float(torch.rand(())), float(np.random.rand()), random.random())
        torch.manual_seed(0), np.random.seed(0), random.seed(0)
        _ = ds[(7, 1)]
        b = ds[(2, 3)]
        assert torch.equal(a["x"], b["x"])
        assert (float(torch.rand(())), float(np.random.rand()), random.random()) == after

    def test_epoch_index_and_seed_change_the_augmentation(self):
        ds = SeededDataset(ToyDataset(8), seed=5)
        x = ds[(0, 3)]["x"]
        assert not torch.equal(x, ds[(1, 3)]["x"])
        assert not torch.equal(x, SeededDataset(ToyDataset(8), seed=6)[(0, 3)]["x"])
        assert torch.equal(ds[3]["x"], x)  # a plain index is epoch 0


class _EpochAware:
    def __init__(self, n):
        self.n, self.epoch = n, 0

    def __len__(self):
        return self.n

    def set_epoch(self, e):
        self.epoch = e

    def __getitem__(self, i):
        return (self.epoch, i)


class TestQueriesPerObject:
    def test_queries_per_object_and_epochs(self):
        groups = {3: list(range(0, 20)), 7: list(range(20, 25)), 9: [25, 26]}
        ds = QueriesPerObject(_EpochAware(27), groups, queries=4, seed=1)
        assert len(ds) == 12
        seen = {}
        for e in range(3):
            ds.set_epoch(e)
            items = [ds[j] for j in range(12)]
            assert all(ep == e for ep, _ in items)  # forwarded to the view dataset
            idx = [i for _, i in items]
            assert all(i in groups[3] for i in idx[:4]) and len(set(idx[:4])) == 4
            assert all(i in groups[7] for i in idx[4:8]) and len(set(idx[4:8])) == 4
            assert all(i in groups[9] for i in idx[8:])  # 2 views, 4 queries: with replacement
            seen[e] = idx
        assert seen[0] != seen[1]
        ds.set_epoch(0)
        assert [ds[j][1] for j in range(12)] == seen[0]

    def test_through_seeded_dataset(self):
        base = _EpochAware(10)
        ds = SeededDataset(QueriesPerObject(base, {1: range(5), 2: range(5, 10)}, queries=3), seed=0)
        assert ds[(4, 0)][0] == 4 and base.epoch == 4

    def test_exceptions(self):
        with pytest.raises(ValueError, match="queries"):
            QueriesPerObject([0], {1: [0]}, queries=0)
        with pytest.raises(ValueError, match="groups"):
            QueriesPerObject([0], {1: []}, queries=1)
        with pytest.raises(IndexError):
            QueriesPerObject([0], {1: [0]}, queries=1)[1]
