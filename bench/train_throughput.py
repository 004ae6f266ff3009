#!/usr/bin/env python
"""Training throughput (samples/s) of the whole ``posematcher train`` pipeline on this machine (three-view samples
read from a BOP cache, DataLoader, forward, losses, backward, clipping, AdamW), and the bf16 accuracy check.
(``bench/model_train_throughput.py`` times the model step alone on synthetic batches.)

    python bench/train_throughput.py --data BOP_DIR [--preset cpu_small] [--model cpu_xfeat] [--batch-size 4] [--crop 192]
        [--steps 6] [--rounds 2] [--variants fp32,bf16,fp32-cl,bf16-cl,fp32-w1,bf16-w1,fp32-torch]
        [--threads 2] [--accuracy 4] [--json FILE]

Each variant runs the real training step (:meth:`posematcher.train.Trainer.train_step` inside
:meth:`Trainer.fit`: DataLoader, forward, losses, backward, clipping, AdamW) for ``--steps`` steps; the first
step of each run is dropped (start-up) and the figure is the median of the remaining steps' samples/s over all
rounds.  Variants are interleaved round by round so that machine load affects them alike.  On a shared machine
the wall-clock figure follows the load; ``samples_per_cpu_s`` (samples per CPU-second of the training process,
data loading included for 0 workers, excluded for worker variants) is the load-robust figure at 1 thread.

Variant names: ``fp32`` / ``bf16`` (autocast precision), ``-cl`` channels-last, ``-wN`` N DataLoader workers,
``-torch`` the torch reference ops instead of the C++ kernels.

``--accuracy N``: on N batches from one initialisation, the bf16 forward's loss relative to fp32 and the cosine
similarity of the bf16 and fp32 gradients (whole parameter vector).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).absolute().parents[1]
sys.path.insert(0, str(ROOT))


def parse_variant(name: str) -> dict:
    parts = name.split("-")
    if parts[0] not in ("fp32", "bf16"):
        raise ValueError(f"variant {name!r}: expected fp32 or bf16 first")
    v = {"precision": parts[0], "channels_last": False, "num_workers": 0, "use_kernels": True}
    for p in parts[1:]:
        if p == "cl":
            v["channels_last"] = True
        elif p == "torch":
            v["use_kernels"] = False
        elif p.startswith("w") and p[1:].isdigit():
            v["num_workers"] = int(p[1:])
        else:
            raise ValueError(f"variant {name!r}: unknown part {p!r}")
    return v


def run_variant(base, variant: dict, steps: int, datasets, loss) -> tuple[list[float], list[float]]:
    """(wall-clock samples/s, samples per CPU-second of this process) of each step but the first."""
    import torch

    from posematcher.model import build_model
    from posematcher.train import Trainer
    from posematcher.train.logger import read_csv

    with tempfile.TemporaryDirectory() as d:
        cfg = base.replace(out=d, max_steps=steps, val_every=0, ckpt_every=0, progress=False, **variant)
        torch.manual_seed(cfg.seed)
        model = build_model(cfg.model, use_kernels=cfg.use_kernels)
        tr = Trainer(cfg, model, datasets[0], loss, summary_every_s=-1)
        tr.save = lambda: None  # no checkpoint I/O in the measurement
        ends: list[float] = []
        step = tr.train_step

        def timed(batch):
            row = step(batch)
            ends.append(time.process_time())
            return row

        tr.train_step = timed
        tr.fit()
        rows = read_csv(Path(d) / "log.csv")
    cpu = [cfg.batch_size / (b - a) for a, b in zip(ends, ends[1:]) if b > a]
    return [float(r["samples_per_s"]) for r in rows[1:]], cpu


def accuracy(base, datasets, loss, n: int) -> dict:
    import torch
    from torch.utils.data import default_collate

    from posematcher.model import build_model
    from posematcher.train.trainer import _to_float32

    torch.manual_seed(base.seed)
    model = build_model(base.model, use_kernels=base.use_kernels)
    ds = datasets[0]
    rel, cos = [], []
    for k in range(n):
        batch = default_collate([ds[(k * base.batch_size + i) % len(ds)] for i in range(base.batch_size)])
        grads, losses = {}, {}
        for prec in ("fp32", "bf16"):
            model.zero_grad(set_to_none=True)
            torch.manual_seed(k)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
                pred = model(batch)
            L = loss(_to_float32(pred), batch)["loss"]
            L.backward()
            losses[prec] = float(L)
            grads[prec] = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        rel.append(abs(losses["bf16"] - losses["fp32"]) / abs(losses["fp32"]))
        cos.append(float(torch.nn.functional.cosine_similarity(grads["bf16"], grads["fp32"], dim=0)))
    return {"loss_rel_diff_median": statistics.median(rel), "loss_rel_diff_max": max(rel),
            "grad_cos_median": statistics.median(cos), "grad_cos_min": min(cos)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="cpu_small")
    ap.add_argument("--model", default=None, help="model preset instead of the training preset's (e.g. cpu_xfeat)")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--crop", type=int, default=None)
    ap.add_argument("--points", type=int, default=None, help="points per template")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--variants", default="fp32,bf16,fp32-cl,bf16-cl,fp32-w1,bf16-w1")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--accuracy", type=int, default=0, metavar="N")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import torch

    from posematcher.ops import HAS_CORE
    from posematcher.train import TrainConfig
    from posematcher.train.build import build_datasets
    from posematcher.train.losses import PoseMatcherLoss

    if args.threads:
        torch.set_num_threads(args.threads)
    base = TrainConfig.preset(args.preset).replace(data=args.data, batch_size=args.batch_size, val_fraction=0.0,
                                                   val_every=0, threads=args.threads)
    if args.model:
        base = base.replace(model=args.model)
    if args.crop:
        base = base.replace(crop=args.crop)
    if args.points:
        base = base.replace(points_per_template=args.points)
    datasets = build_datasets(base)
    loss = PoseMatcherLoss()
    names = [v for v in args.variants.split(",") if v]
    variants = {n: parse_variant(n) for n in names}
    samples: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    t0 = time.perf_counter()
    for r in range(args.rounds):
        for n in names:
            wall, per_cpu = run_variant(base, variants[n], args.steps, datasets, loss)
            samples[n] += wall
            cpu[n] += per_cpu
            print(f"round {r} {n}: {statistics.median(samples[n]):.3f} samples/s, "
                  f"{statistics.median(cpu[n]) if cpu[n] else float('nan'):.3f} samples/CPU-s so far", file=sys.stderr)
    res = {"preset": args.preset, "model": base.model, "batch_size": base.batch_size, "crop": base.crop,
           "points_per_template": base.points_per_template, "threads": torch.get_num_threads(), "core": HAS_CORE,
           "seconds": round(time.perf_counter() - t0, 1),
           "samples_per_s": {n: round(statistics.median(s), 3) for n, s in samples.items() if s},
           "samples_per_s_max": {n: round(max(s), 3) for n, s in samples.items() if s},
           "samples_per_cpu_s": {n: round(statistics.median(s), 3) for n, s in cpu.items() if s},
           "load_average": [round(x, 2) for x in os.getloadavg()]}
    if args.accuracy:
        res["bf16_accuracy"] = accuracy(base, datasets, loss, args.accuracy)
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
