import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from posematcher.cli import main
from posematcher.train import TrainConfig

ROOT = Path(__file__).resolve().parents[2]


class TestTrainCLI:
    def test_missing_data_dir_subprocess(self, tmp_path):
        out = subprocess.run([sys.executable, "-m", "posematcher", "train", "--preset", "cpu_small", "--data",
                              str(tmp_path / "nope"), "--out", str(tmp_path / "run")], capture_output=True, text=True,
                             env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "--data" in lines[0] and "no such directory" in lines[0], out.stderr
        assert not (tmp_path / "run").exists()

    @pytest.mark.parametrize("extra, match", [
        (["--set", "epochs"], "FIELD=VALUE"),
        (["--set", "bogus=1"], "unknown field"),
        (["--set", "epochs=many"], "epochs"),
        (["--batch-size", "0"], "batch_size"),
        (["--crop", "100"], "crop"),
        (["--time-limit", "0"], "time-limit"),
    ])
    def test_library_errors_are_one_line_exit_2(self, tmp_path, capsys, extra, match):
        rc = main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--print-config", *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and match in err[0] and err[0].startswith("posematcher train: error:")

    def test_bad_config_file(self, tmp_path, capsys):
        (tmp_path / "c.json").write_text('{"epochs": 0}')
        rc = main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--config", str(tmp_path / "c.json")])
        assert rc == 2 and "epochs" in capsys.readouterr().err

    def test_resolved_config(self, tmp_path, capsys):
        (tmp_path / "c.json").write_text('{"epochs": 4, "seed": 9}')
        rc = main(["train", "--preset", "cpu_small", "--config", str(tmp_path / "c.json"), "--data", str(tmp_path),
                   "--out", str(tmp_path / "run"), "--lr", "2e-4", "--precision", "bf16", "--set", "warmup=0.2",
                   "--no-progress", "--print-config"])
        assert rc == 0
        cfg = TrainConfig.from_json(capsys.readouterr().out)
        want = TrainConfig.preset("cpu_small").replace(epochs=4, seed=9, lr=2e-4, precision="bf16", warmup=0.2,
                                                       progress=False, data=str(tmp_path), out=str(tmp_path / "run"))
        assert cfg == want

    def test_resume_starts_from_the_run_config(self, tmp_path, capsys):
        run = tmp_path / "run"
        run.mkdir()
        saved = TrainConfig.preset("cpu_small").replace(epochs=3, seed=5, out=str(run), data=str(tmp_path))
        saved.to_json(run / "config.json")
        rc = main(["train", "--data", str(tmp_path), "--out", str(run), "--resume", "--workers", "2",
                   "--print-config"])
        assert rc == 0
        assert TrainConfig.from_json(capsys.readouterr().out) == saved.replace(num_workers=2)

    def test_help_lists_train(self, capsys):
        with pytest.raises(SystemExit) as e:
            main(["--help"])
        assert e.value.code == 0 and "train" in capsys.readouterr().out
