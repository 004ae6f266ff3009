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


class TestStartsFresh:
    """Whether a run reads a pretrained backbone's file: only when no weights will overwrite it."""

    def test_fresh_init_weights_and_resume(self, tmp_path):
        import torch
        from safetensors.torch import save_file

        from posematcher.train import TrainConfig
        from posematcher.train.build import starts_fresh
        from posematcher.train.checkpoint import FORMAT

        cfg = TrainConfig.preset("cpu_small").replace(model="cpu_xfeat_ft", out=str(tmp_path / "run"))
        assert starts_fresh(cfg) and starts_fresh(cfg, resume=True)  # --resume with nothing to resume yet
        assert not starts_fresh(cfg.replace(init_weights=str(tmp_path / "w.safetensors")))
        ck = tmp_path / "run" / "checkpoints"
        ck.mkdir(parents=True)
        save_file({"x": torch.zeros(1)}, str(ck / "step_000000010.safetensors"),
                  metadata={"format": FORMAT})
        assert not starts_fresh(cfg, resume=True) and starts_fresh(cfg, resume=False)
