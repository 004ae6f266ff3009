import pytest

from posematcher.train.build import split_objects


class TestSplitObjects:
    def test_fraction_and_determinism(self):
        ids = list(range(1, 41))
        tr, va = split_objects(ids, 0.1, seed=0)
        assert len(va) == 4 and sorted(tr + va) == ids and not set(tr) & set(va)
        assert split_objects(ids, 0.1, seed=0) == (tr, va)
        assert split_objects(ids, 0.1, seed=1)[1] != va

    @pytest.mark.parametrize("ids, frac, n_val", [([1, 2], 0.05, 1), ([5], 0.5, 0), ([1, 2, 3], 0.0, 0),
                                                   ([1, 2, 3], 0.9, 2)])
    def test_edge_cases(self, ids, frac, n_val):
        tr, va = split_objects(ids, frac)
        assert len(va) == n_val and len(tr) == len(ids) - n_val and tr  # always something to train on


class TestBuildLoss:
    def test_refine_weight_reaches_the_loss(self):
        from posematcher.train import TrainConfig
        from posematcher.train.build import build_loss

        assert build_loss(TrainConfig()).config.refine_weight == 100.0
        assert build_loss(TrainConfig(refine_weight=10.0)).config.refine_weight == 10.0
