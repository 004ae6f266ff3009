"""Two CPU processes (gloo on 127.0.0.1, launched with torchrun's environment variables) train the toy problem
through the trainer's DDP path: parameters stay identical across ranks, the ranks see disjoint samples, and
the result matches one process with the same global batch."""
import os
import socket
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from posematcher.train import TrainConfig, Trainer
from posematcher.train.logger import read_csv
from tests.train.toy import ToyDataset, ToyModel, toy_loss, toy_validate

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("_run_toy.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TestDDP:
    @staticmethod
    def _launch(tmp_path, extra):
        port = str(_free_port())
        procs = []
        for r in range(2):
            env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", RANK=str(r), LOCAL_RANK=str(r),
                       WORLD_SIZE="2", LOCAL_WORLD_SIZE="2", MASTER_ADDR="127.0.0.1", MASTER_PORT=port)
            procs.append(subprocess.Popen([sys.executable, str(SCRIPT), str(tmp_path / "cfg.json"), "--n", "32",
                                           "--dropout", "0", *extra], env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
        outs = []
        for p in procs:
            try:
                outs.append(p.communicate(timeout=120))
            except subprocess.TimeoutExpired:
                for q in procs:
                    q.kill()
                raise
        return outs, procs

    def test_two_processes_gloo(self, tmp_path):
        cfg = TrainConfig(model="toy", out=str(tmp_path / "ddp"), epochs=2, batch_size=4, progress=False, threads=1,
                          ckpt_every=3, val_every=1, seed=11, device="cpu")
        (tmp_path / "ddp").mkdir()
        cfg.to_json(tmp_path / "cfg.json")
        outs, procs = self._launch(tmp_path, [])
        assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]

        p0 = load_file(str(tmp_path / "ddp" / "params_rank0.safetensors"))
        p1 = load_file(str(tmp_path / "ddp" / "params_rank1.safetensors"))
        assert all(torch.equal(p0[k], p1[k]) for k in p0)

        # each rank: 16 samples per epoch, 4 steps of 4; ranks disjoint within an epoch and together the epoch
        idx = [[int(i) for i in (tmp_path / "ddp" / f"indices_rank{r}.txt").read_text().split()] for r in range(2)]
        assert len(idx[0]) == len(idx[1]) == 32
        for e in range(2):
            a, b = set(idx[0][16 * e:16 * (e + 1)]), set(idx[1][16 * e:16 * (e + 1)])
            assert not a & b and a | b == set(range(32))
        # rank-0 logging and checkpoints only: one log row per step, 8 steps
        assert [int(r["step"]) for r in read_csv(tmp_path / "ddp" / "log.csv")] == list(range(1, 9))
        assert len(read_csv(tmp_path / "ddp" / "val.csv")) == 2

        # one process with the same global batch (8) and lr takes the same steps (up to float summation order)
        n = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            torch.manual_seed(cfg.seed)
            single = Trainer(cfg.replace(out=str(tmp_path / "single"), batch_size=8), ToyModel(dropout=0.0),
                             ToyDataset(32), toy_loss, val_set=ToyDataset(8, seed=1), validate_fn=toy_validate,
                             summary_every_s=-1)
            single.fit()
        finally:
            torch.set_num_threads(n)
        for k, v in single.model.state_dict().items():
            assert torch.allclose(p0[k], v, atol=1e-6, rtol=1e-5), (k, (p0[k] - v).abs().max())
        torch.manual_seed(cfg.seed)
        init = ToyModel(dropout=0.0).state_dict()
        assert any(not torch.allclose(p0[k], init[k]) for k in init)  # it trained

        # rank 0's refusal (checkpoints present, no --resume) reaches rank 1: both fail, neither hangs
        outs, procs = self._launch(tmp_path, [])
        assert all(p.returncode != 0 for p in procs)
        assert all("already holds checkpoints" in o[1] for o in outs), [o[1][-500:] for o in outs]
