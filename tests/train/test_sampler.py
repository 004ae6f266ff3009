import random

import numpy as np
import pytest
import torch

from posematcher.train import ResumableDistributedSampler, SeededDataset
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
