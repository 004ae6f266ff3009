"""A training process SIGKILLed mid-epoch resumes from its last checkpoint and ends bit-identical to an
uninterrupted run (subprocesses on the toy problem, fp32, 1 thread)."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from posematcher.train import TrainConfig, Trainer, list_checkpoints
from posematcher.train.logger import read_csv
from tests.train.toy import ToyDataset, ToyModel, toy_loss, toy_validate

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("_run_toy.py")


def _env():
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    return env


class TestSigkillResume:
    def test_sigkill_mid_epoch_then_resume(self, tmp_path):
        # 2 epochs x 16 steps, a checkpoint every 4 steps
        cfg = TrainConfig(model="toy", out=str(tmp_path / "run"), epochs=2, batch_size=4, progress=False, threads=1,
                          ckpt_every=4, keep_last=2, val_every=1, seed=3)
        (tmp_path / "run").mkdir()
        cfg_file = tmp_path / "cfg.json"
        cfg.to_json(cfg_file)
        cmd = [sys.executable, str(SCRIPT), str(cfg_file), "--n", "64"]
        log = tmp_path / "run" / "log.csv"
        # the child kills itself inside its 8th training step of epoch 0, after the checkpoint of step 4: no timing
        proc = subprocess.run(cmd + ["--resume", "--kill-at-loss", "8"], env=_env(), capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == -signal.SIGKILL, proc.stderr[-800:]
        killed_at = int(read_csv(log)[-1]["step"])
        ckpts = [s for s, _ in list_checkpoints(tmp_path / "run" / "checkpoints")]
        assert 6 <= killed_at < 16 and ckpts and max(ckpts) % 4 == 0 and max(ckpts) <= killed_at  # mid-epoch 0

        out = subprocess.run(cmd + ["--resume"], env=_env(), capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        assert "done 32" in out.stdout

        # the uninterrupted run, in this process
        n = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            ref_cfg = cfg.replace(out=str(tmp_path / "ref"))
            torch.manual_seed(ref_cfg.seed)
            ref = Trainer(ref_cfg, ToyModel(), ToyDataset(64), toy_loss, val_set=ToyDataset(8, seed=1),
                          validate_fn=toy_validate, summary_every_s=-1)
            ref.fit()
        finally:
            torch.set_num_threads(n)
        resumed = load_file(str(tmp_path / "run" / "params_rank0.safetensors"))
        for k, v in ref.model.state_dict().items():
            assert torch.equal(resumed[k], v), k
        a, b = read_csv(tmp_path / "ref" / "log.csv"), read_csv(log)
        assert [r["step"] for r in b] == [str(s) for s in range(1, 33)]  # rows after the checkpoint were redone
        assert [r["loss"] for r in a] == [r["loss"] for r in b]
        assert json.loads((tmp_path / "run" / "config.json").read_text())["seed"] == 3
