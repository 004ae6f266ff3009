import dataclasses

import pytest

from posematcher.model import build_model, config as config_mod
from posematcher.model.config import (BackboneConfig, PoseMatcherConfig, RefinerConfig, TransformerConfig)


def n_params(model) -> int:
    return sum(p.numel() for p in model.parameters())


class TestPresets:
    def test_paper_numbers(self):
        c = PoseMatcherConfig.preset("paper")
        assert c.backbone.initial_dim == 128 and c.backbone.block_dims == (128, 196, 256)
        assert c.backbone.coarse_dim == 256 and c.backbone.fine_dim == 128 and not c.backbone.grayscale
        assert c.transformer.layer_type == "io" and c.transformer.n_layers == 3 and c.transformer.nhead == 8
        assert c.transformer.prune_keep == (0.5, 0.5)
        assert c.coarse.temperature == 0.1 and c.coarse.threshold == 0.1
        assert c.refiner.enabled and c.refiner.num_matches == 512 and c.refiner.zoom_bins == 100
        assert c.refiner.window == 5 and c.fine.window == 5

    @pytest.mark.parametrize("preset", ["paper", "cpu_small", "cpu_xfeat", "cpu_xfeat_ft"])
    def test_documented_param_count(self, preset):
        # the config docstring states each preset's parameter count; keep it true
        n = n_params(build_model(preset, pretrained=False))
        assert f"{n:,}" in config_mod.__doc__, f"{preset}: {n:,} parameters, not what config.py documents"

    def test_cpu_small_size(self):
        assert 1_000_000 <= n_params(build_model("cpu_small")) <= 2_000_000

    def test_unknown_preset(self):
        with pytest.raises(ValueError, match="preset"):
            PoseMatcherConfig.preset("huge")


class TestJson:
    @pytest.mark.parametrize("preset", ["paper", "cpu_small", "cpu_xfeat", "cpu_xfeat_ft"])
    def test_round_trip(self, preset, tmp_path):
        c = PoseMatcherConfig.preset(preset)
        assert PoseMatcherConfig.from_json(c.to_json()) == c
        p = tmp_path / "c.json"
        c.to_json(p)
        assert PoseMatcherConfig.from_json(p) == c

    def test_unknown_key(self):
        d = PoseMatcherConfig().to_dict()
        d["refiner"]["zoom"] = 3
        with pytest.raises(ValueError, match="config.refiner: unknown keys"):
            PoseMatcherConfig.from_dict(d)

    def test_bad_json(self):
        with pytest.raises(ValueError, match="JSON"):
            PoseMatcherConfig.from_json("{not json")


class TestValidation:
    def test_frozen(self):
        c = PoseMatcherConfig()
        with pytest.raises(dataclasses.FrozenInstanceError):
            c.name = "x"

    def test_prune_keep_length(self):
        with pytest.raises(ValueError, match="prune_keep"):
            TransformerConfig(n_layers=3, prune_keep=(0.5,))

    def test_prune_keep_value(self):
        with pytest.raises(ValueError, match="keep"):
            TransformerConfig(n_layers=2, prune_keep=(1.5,))

    def test_heads_divide(self):
        with pytest.raises(ValueError, match="nhead"):
            PoseMatcherConfig(backbone=BackboneConfig(8, (8, 16, 36)), transformer=TransformerConfig(nhead=8))

    def test_window_odd(self):
        with pytest.raises(ValueError, match="refiner.window"):
            RefinerConfig(window=4)

    def test_layer_type(self):
        with pytest.raises(ValueError, match="layer_type"):
            TransformerConfig(layer_type="vanilla")
