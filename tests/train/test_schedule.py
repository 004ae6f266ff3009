import json
import math

import pytest
import torch

from posematcher.train import TrainConfig, WarmupCosine, lr_at, lr_factor


class TestLrFactor:
    def test_warmup_is_linear_and_reaches_peak(self):
        # 100 steps, 10 % warm-up: W = 10; step s < W uses (s + 1) / (W + 1)
        f = [lr_factor(s, 100, 0.1) for s in range(12)]
        assert f[0] == pytest.approx(1 / 11)
        assert f[9] == pytest.approx(10 / 11)
        assert f[10] == 1.0
        assert all(b > a for a, b in zip(f[:10], f[1:11]))

    def test_cosine_values_and_end(self):
        # after warm-up: min + (1 - min) * (1 + cos(pi * p)) / 2, p = (s - W) / (T - W)
        assert lr_factor(55, 100, 0.1) == pytest.approx(0.5)  # p = 1/2
        assert lr_factor(100, 100, 0.1) == pytest.approx(0.0, abs=1e-12)
        assert lr_factor(100, 100, 0.1, min_lr_ratio=0.05) == pytest.approx(0.05)
        assert lr_factor(70, 100, 0.1, min_lr_ratio=0.2) == pytest.approx(0.2 + 0.8 * 0.5 * (1 + math.cos(math.pi * 60 / 90)))
        f = [lr_factor(s, 100, 0.1) for s in range(10, 101)]
        assert all(b <= a for a, b in zip(f, f[1:]))

    def test_paper_shape_scales_to_short_runs(self):
        # the paper's 5 of 50 epochs is 10 % of the steps, whatever the run length
        for total in (50, 1000, 123457):
            W = round(0.1 * total)
            assert lr_factor(W, total, 0.1) == 1.0
            assert lr_factor(W - 1, total, 0.1) < 1.0

    def test_no_warmup_and_clamping(self):
        assert lr_factor(0, 10, 0.0) == 1.0
        assert lr_factor(-5, 10, 0.0) == 1.0
        assert lr_factor(50, 10, 0.0) == pytest.approx(0.0, abs=1e-12)
        assert lr_factor(0, 1, 1.0) == 1.0  # warm-up capped below the total

    @pytest.mark.parametrize("kw", [{"total_steps": 0}, {"warmup": 1.5}, {"min_lr_ratio": -0.1}])
    def test_exceptions(self, kw):
        args = {"step": 0, "total_steps": 10, "warmup": 0.1, "min_lr_ratio": 0.0, **kw}
        with pytest.raises(ValueError):
            lr_factor(**args)


class TestWarmupCosine:
    def test_follows_lr_at_and_state_is_json(self):
        p = torch.nn.Parameter(torch.zeros(2))
        opt = torch.optim.AdamW([p], lr=3e-4)
        sch = WarmupCosine(opt, 20, warmup=0.2, min_lr_ratio=0.1)
        seen = []
        for _ in range(20):
            seen.append(opt.param_groups[0]["lr"])
            opt.step()
            sch.step()
        assert seen == pytest.approx([lr_at(s, 20, 3e-4, 0.2, 0.1) for s in range(20)])
        assert opt.param_groups[0]["lr"] == pytest.approx(3e-5)
        state = json.loads(json.dumps(sch.state_dict()))
        opt2 = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))], lr=3e-4)
        sch2 = WarmupCosine(opt2, 20, warmup=0.2, min_lr_ratio=0.1)
        sch2.load_state_dict(state)
        assert sch2.get_last_lr() == sch.get_last_lr()

    def test_lr_scales_with_global_batch(self):
        cfg = TrainConfig(batch_size=4)
        assert cfg.peak_lr() == pytest.approx(0.5e-4)
        assert cfg.peak_lr(world_size=4) == pytest.approx(2e-4)
        assert TrainConfig().peak_lr() == pytest.approx(1e-4)  # the paper: 1e-4 at batch 8
