import dataclasses
import json

import pytest

from posematcher.train import TrainConfig
from posematcher.train.config import PRESETS


class TestTrainConfig:
    def test_paper_defaults(self):
        c = TrainConfig.preset("paper")
        assert (c.epochs, c.batch_size, c.lr, c.warmup, c.queries_per_object, c.points_per_template) == (
            50, 8, 1e-4, 0.1, 10, 2048)
        assert c.model == "paper"
        assert TrainConfig.preset("cpu_small").model == "cpu_small"

    @pytest.mark.parametrize("name", sorted(PRESETS))
    def test_json_round_trip(self, name, tmp_path):
        c = PRESETS[name].replace(seed=3, betas=(0.8, 0.95), out=str(tmp_path))
        assert TrainConfig.from_json(c.to_json()) == c
        c.to_json(tmp_path / "c.json")
        back = TrainConfig.from_json(tmp_path / "c.json")
        assert back == c and isinstance(back.betas, tuple)
        assert json.loads((tmp_path / "c.json").read_text())["betas"] == [0.8, 0.95]

    def test_partial_json_uses_base(self):
        base = TrainConfig.preset("cpu_small")
        c = TrainConfig.from_json('{"epochs": 3, "lr": 1}', base=base)
        assert c == base.replace(epochs=3, lr=1.0) and isinstance(c.lr, float)

    def test_frozen(self):
        with pytest.raises(dataclasses.FrozenInstanceError):
            TrainConfig().epochs = 3

    @pytest.mark.parametrize("kw", [{"batch_size": 0}, {"crop": 100}, {"precision": "fp16"}, {"warmup": 2.0},
                                    {"lr": 0.0}, {"betas": (0.9,)}, {"device": "tpu"}, {"epochs": 1.5},
                                    {"grad_clip": float("nan")}, {"refine_weight": -1.0}])
    def test_invalid_values(self, kw):
        with pytest.raises(ValueError):
            TrainConfig(**kw)

    def test_invalid_types_and_fields(self):
        with pytest.raises(TypeError, match="progress"):
            TrainConfig(progress="yes")
        with pytest.raises(ValueError, match="unknown field"):
            TrainConfig().replace(bogus=1)
        with pytest.raises(ValueError, match="unknown field 'bogus'"):
            TrainConfig.from_json('{"bogus": 1}')
        with pytest.raises(ValueError, match="invalid JSON"):
            TrainConfig.from_json("{nope")
        with pytest.raises(ValueError, match="no such file"):
            TrainConfig.from_json("/nonexistent/c.json")
        with pytest.raises(ValueError, match="preset"):
            TrainConfig.preset("huge")

    def test_parse_value(self):
        assert TrainConfig.parse_value("epochs", "4") == 4
        assert TrainConfig.parse_value("lr", "2e-4") == 2e-4
        assert TrainConfig.parse_value("progress", "false") is False
        assert TrainConfig.parse_value("betas", "0.8,0.9") == (0.8, 0.9)
        with pytest.raises(ValueError, match="epochs"):
            TrainConfig.parse_value("epochs", "many")
