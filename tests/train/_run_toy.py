"""Subprocess driver of the trainer on the toy problem (tests/train/test_resume_kill.py, test_ddp.py).

    python tests/train/_run_toy.py CONFIG_JSON [--resume] [--sleep S] [--n N] [--dropout P] [--kill-at-loss K]

``--kill-at-loss K``: the process SIGKILLs itself inside its K-th loss computation (counted from its start; mid-step,
after the checkpoints of the steps before it): a kill at a known point, without timing.

Trains, then every rank writes its parameters to ``RUN_DIR/params_rank{R}.safetensors`` and the sample
indices it trained on (this process) to ``RUN_DIR/indices_rank{R}.txt``.
"""
import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import torch  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

from posematcher.train import Trainer, TrainConfig  # noqa: E402
from posematcher.train.distributed import init_distributed, shutdown_distributed  # noqa: E402
from tests.train.toy import ToyDataset, ToyModel, toy_loss, toy_validate  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("config")
ap.add_argument("--resume", action="store_true")
ap.add_argument("--sleep", type=float, default=0.0)
ap.add_argument("--n", type=int, default=32)
ap.add_argument("--dropout", type=float, default=0.1)
ap.add_argument("--kill-at-loss", type=int, default=0)
a = ap.parse_args()
cfg = TrainConfig.from_json(Path(a.config))
info = init_distributed(cfg.device)
torch.manual_seed(cfg.seed)
seen = []


def loss(pred, batch):
    seen.extend(int(i) for i in batch["index"])
    if a.kill_at_loss and len(seen) // cfg.batch_size >= a.kill_at_loss:
        import signal

        sys.stdout.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return toy_loss(pred, batch)


trainer = Trainer(cfg, ToyModel(dropout=a.dropout), ToyDataset(a.n, sleep=a.sleep), loss,
                  val_set=ToyDataset(8, seed=1), validate_fn=toy_validate, dist=info, summary_every_s=-1)
res = trainer.fit(resume=a.resume)
sd = {k: v.detach().contiguous().clone() for k, v in trainer.model.state_dict().items()}
save_file(sd, os.path.join(cfg.out, f"params_rank{info.rank}.safetensors"))
with open(os.path.join(cfg.out, f"indices_rank{info.rank}.txt"), "w") as fh:
    fh.write(" ".join(str(i) for i in seen))
shutdown_distributed(info)
print("done", res["step"], flush=True)
