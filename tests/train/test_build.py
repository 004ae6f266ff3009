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


class TestModelConfig:
    """The run's network config: the preset, with the run's training-only options."""

    def test_preset_and_prune_keep_gt(self, tmp_path):
        from posematcher.model import build_model
        from posematcher.model.config import PoseMatcherConfig
        from posematcher.train import TrainConfig
        from posematcher.train.build import model_config

        cfg = TrainConfig.preset("cpu_small").replace(model="cpu_xfeat_ft")
        assert model_config(cfg) == PoseMatcherConfig.preset("cpu_xfeat_ft")
        off = model_config(cfg.replace(prune_keep_gt=False))
        assert off.transformer.prune_keep_gt is False and off.name == "cpu_xfeat_ft"
        # a training-only field: the run's weights load into the preset's network
        build_model(off, pretrained=False).save_weights(tmp_path / "w.safetensors")
        build_model("cpu_xfeat_ft", pretrained=False).load_weights(tmp_path / "w.safetensors")

    def test_parse_and_bad_values(self):
        from posematcher.train import TrainConfig
        from posematcher.train.build import model_config

        assert TrainConfig.parse_value("prune_keep_gt", "false") is False
        with pytest.raises(TypeError, match="prune_keep_gt"):
            TrainConfig(prune_keep_gt=0)
        with pytest.raises(ValueError, match="model"):
            model_config(TrainConfig(model="nope"))
