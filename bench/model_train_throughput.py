#!/usr/bin/env python
"""Training throughput of a PoseMatcher preset: forward + loss + backward samples/s, fp32 vs CPU autocast
bfloat16 with a channels_last model, on synthetic batches (tests/factories.model_batch: two templates of
``--points`` points each, all losses active).  The two modes are interleaved (``--rounds``) and the median
and the minimum step time per mode reported, so load from other processes hits both alike.

    PYTHONPATH=. python bench/model_train_throughput.py [--preset cpu_small] [--batch 4] [--size 192]
        [--points 2048] [--threads 2] [--steps 3] [--rounds 3]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import torch

    from posematcher.model import build_model
    from posematcher.train import PoseMatcherLoss
    from tests.factories import model_batch

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu_small")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--points", type=int, default=2048, help="points per template (two templates)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per round and mode")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = build_model(args.preset).train()
    crit = PoseMatcherLoss()
    batch = model_batch(B=args.batch, H=args.size, W=args.size, T=2, Mt=args.points, seed=0)
    batch_cl = dict(batch, image=batch["image"].contiguous(memory_format=torch.channels_last))

    def step(bf16: bool) -> float:
        t0 = time.perf_counter()
        model.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            d = batch_cl if bf16 else batch
            loss = crit(model(d), d)["loss"]
        loss.backward()
        return time.perf_counter() - t0

    times: dict[str, list[float]] = {"fp32": [], "bf16+channels_last": []}
    for r in range(args.rounds):
        for name in times:
            bf16 = name != "fp32"
            model.to(memory_format=torch.channels_last if bf16 else torch.contiguous_format)
            step(bf16)  # warm-up (layout change, autocast caches)
            times[name] += [step(bf16) for _ in range(args.steps)]
    print(f"# {args.preset}, batch {args.batch}, {args.size}x{args.size}, 2 x {args.points} template points, "
          f"{args.threads} threads, torch {torch.__version__}")
    base = best = None
    for name, ts in times.items():
        med, lo = statistics.median(ts), min(ts)
        base, best = base or med, best or lo
        print(f"{name:20s} step median {med * 1e3:8.1f} ms ({args.batch / med:5.2f} samples/s, x{base / med:.2f})"
              f"  min {lo * 1e3:8.1f} ms ({args.batch / lo:5.2f} samples/s, x{best / lo:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
