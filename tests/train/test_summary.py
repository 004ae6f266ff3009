import json
import pytest
import torch

from posematcher.train import Trainer, TrainConfig, summarize, write_summary
from posematcher.train.summary import portable_path, publish_run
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


def _strings(x):
    if isinstance(x, dict):
        return [s for v in x.values() for s in _strings(v)]
    if isinstance(x, list):
        return [s for v in x for s in _strings(v)]
    return [x] if isinstance(x, str) else []


class TestPublish:
    """Files shipped next to weights carry no machine paths."""

    @pytest.fixture
    def run(self, tmp_path):
        torch.manual_seed(0)
        run = tmp_path / "work" / "runs" / "v3"
        cfg = TrainConfig(model="toy", out=str(run), data=str(tmp_path / "work" / "cache" / "train_bop"),
                          val_data="/elsewhere/machine/val_bop", epochs=1, batch_size=4, progress=False,
                          val_every=1)
        Trainer(cfg, ToyModel(), ToyDataset(8), toy_loss, val_set=ToyDataset(4, seed=1), validate_fn=toy_validate,
                summary_every_s=-1).fit()
        write_summary(run)
        assert str(tmp_path) in (run / "config.json").read_text()   # the run's own config has machine paths
        return run

    def test_portable_path(self, tmp_path):
        assert portable_path(str(tmp_path / "cache" / "x"), tmp_path) == "cache/x"
        assert portable_path("/mnt/disk7/cache/train_bop", tmp_path) == "cache/train_bop"
        assert portable_path("cache/./x", tmp_path) == "cache/x" and portable_path("", tmp_path) == ""

    def test_publish_relativises_every_path(self, run, tmp_path):
        dest = tmp_path / "weights"
        written = publish_run(run, dest, "toy", root=tmp_path / "work")
        assert sorted(p.name for p in written) == ["toy.loss_curve.png", "toy.train_config.json",
                                                   "toy.train_summary.json", "toy.val.csv"]
        cfg = json.loads((dest / "toy.train_config.json").read_text())
        assert (cfg["data"], cfg["out"], cfg["val_data"]) == ("cache/train_bop", "runs/v3", "machine/val_bop")
        summary = json.loads((dest / "toy.train_summary.json").read_text())
        assert summary["run_dir"] == "runs/v3" and summary["steps"] == summarize(run)["steps"] > 0
        for f in ("toy.train_config.json", "toy.train_summary.json"):
            strings = _strings(json.loads((dest / f).read_text()))
            assert not [s for s in strings if s.startswith("/") or str(tmp_path) in s], f
        assert TrainConfig.from_json((dest / "toy.train_config.json").read_text()).data == "cache/train_bop"

    def test_cli_publish(self, run, tmp_path, monkeypatch, capsys):
        from posematcher.cli import main

        monkeypatch.chdir(tmp_path / "work")
        assert main(["train-summary", str(run), "--publish", str(tmp_path / "w")]) == 2
        assert "--name" in capsys.readouterr().err
        assert main(["train-summary", str(run), "--publish", str(tmp_path / "w"), "--name", "cpu_small"]) == 0
        assert json.loads((tmp_path / "w" / "cpu_small.train_config.json").read_text())["out"] == "runs/v3"

    def test_shipped_files_have_no_machine_paths(self):
        from pathlib import Path

        import posematcher

        for f in sorted((Path(posematcher.__file__).parent / "weights").glob("*.json")):
            strings = _strings(json.loads(f.read_text()))
            assert not [s for s in strings if s.startswith("/")], f.name


class TestRunningMean:
    def test_centred_window_skips_non_finite(self):
        from posematcher.train.summary import _running_mean

        assert _running_mean([1.0, 2.0, 3.0], 1) == [1.0, 2.0, 3.0]
        assert _running_mean([1.0, float("nan"), 3.0, 5.0], 3) == [1.0, 2.0, 4.0, 4.0]
        out = _running_mean([float("nan")] * 3, 3)
        assert all(x != x for x in out)
