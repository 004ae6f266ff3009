import json
import pytest
import torch

from posematcher.train import Trainer, TrainConfig, summarize, write_summary
from tests.train.toy import ToyDataset, ToyModel, toy_loss, toy_validate


class TestSummary:
    def test_from_a_run(self, tmp_path):
        torch.manual_seed(0)
        cfg = TrainConfig(model="toy", out=str(tmp_path), epochs=2, batch_size=4, progress=False, val_every=1)
        Trainer(cfg, ToyModel(), ToyDataset(16), toy_loss, val_set=ToyDataset(8, seed=1), validate_fn=toy_validate,
                summary_every_s=-1).fit()
        s = write_summary(tmp_path)
        assert (s["steps"], s["total_steps"], s["samples"], s["finished"]) == (8, 8, 32, True)
        assert s["hours"] > 0 and s["samples_per_s"] > 0 and s["loss_first"] > 0 and s["loss_last"] > 0
        assert set(s["val"]) == {"step", "epoch", "val_mse", "val_within_0.5"} and s["val"]["step"] == 8
        assert json.loads((tmp_path / "summary.json").read_text()) == s
        png = (tmp_path / "loss_curve.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000

    def test_empty_and_missing(self, tmp_path):
        assert summarize(tmp_path)["steps"] == 0
        with pytest.raises(ValueError, match="run_dir"):
            summarize(tmp_path / "nope")

    def test_cli(self, tmp_path, capsys):
        from posematcher.cli import main

        assert main(["train-summary", str(tmp_path / "nope")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "run_dir" in err[0]
        assert main(["train-summary", str(tmp_path)]) == 0
        assert json.loads(capsys.readouterr().out)["steps"] == 0 and (tmp_path / "summary.json").is_file()


class TestRunningMean:
    def test_centred_window_skips_non_finite(self):
        from posematcher.train.summary import _running_mean

        assert _running_mean([1.0, 2.0, 3.0], 1) == [1.0, 2.0, 3.0]
        assert _running_mean([1.0, float("nan"), 3.0, 5.0], 3) == [1.0, 2.0, 4.0, 4.0]
        out = _running_mean([float("nan")] * 3, 3)
        assert all(x != x for x in out)
