"""``posematcher train``: trains PoseMatcher on a BOP directory (one process, or every process of torchrun).

Examples::

    python -m posematcher train --preset cpu_small --data data/train_bop --out runs/small
    python -m posematcher train --out runs/small --data data/train_bop --resume       # continue it
    torchrun --nproc-per-node 2 -m posematcher train --preset cpu_small --data ... --out ...
    python -m posematcher train --preset cpu_small --set model=cpu_xfeat --data ... --out ...  # XFeat backbone

The run's configuration is ``--preset``'s :class:`TrainConfig`, then ``--config FILE`` (JSON, may be partial),
then the explicit flags and ``--set FIELD=VALUE``.  With ``--resume`` the base is the run's own
``RUN_DIR/config.json``, and only fields that do not change the optimisation may differ.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

__all__ = ["register", "register_summary", "config_from_args", "cmd_train", "cmd_summary"]

# flag -> TrainConfig field
_FLAGS = {
    "epochs": "epochs", "max_steps": "max_steps", "batch_size": "batch_size", "lr": "lr", "seed": "seed",
    "workers": "num_workers", "precision": "precision", "threads": "threads", "device": "device",
    "ckpt_every": "ckpt_every", "keep_last": "keep_last", "crop": "crop", "val_every": "val_every",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train PoseMatcher (AdamW, warm-up + cosine, checkpoints, DDP under torchrun)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("cpu_small", "paper"), default=None,
                   help="training + model preset (default: cpu_small, or the run's own config with --resume)")
    p.add_argument("--config", metavar="FILE", default=None, help="TrainConfig JSON (fields override the preset)")
    p.add_argument("--data", metavar="BOP_DIR", required=True, help="training data: a BOP directory")
    p.add_argument("--out", metavar="RUN_DIR", required=True, help="run directory (checkpoints, logs, summary)")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR's newest checkpoint (if any)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--max-steps", type=int, help="stop (and end the schedule) at this step")
    p.add_argument("--batch-size", type=int, help="samples per process and step (lr scales with the global batch)")
    p.add_argument("--lr", type=float, help="learning rate at batch 8 (scaled linearly with the global batch)")
    p.add_argument("--seed", type=int)
    p.add_argument("--workers", type=int, help="DataLoader worker processes")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"),
                   help="auto: bf16 where the CPU has native bf16 (AMX / AVX512-BF16), else fp32")
    p.add_argument("--threads", type=int, help="torch threads per process (0 = default)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"))
    p.add_argument("--ckpt-every", type=int, help="checkpoint every N steps (also at epoch ends)")
    p.add_argument("--keep-last", type=int, help="checkpoints kept")
    p.add_argument("--crop", type=int, help="crop size in pixels (multiple of 8)")
    p.add_argument("--val-every", type=int, help="validate every N epochs (0 = never)")
    p.add_argument("--channels-last", action="store_true", default=None, help="channels-last model and images")
    p.add_argument("--no-kernels", action="store_true", help="torch reference ops instead of the C++ kernels")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="set any TrainConfig field (repeatable)")
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                   help="checkpoint and stop after this many minutes (resume later with --resume)")
    p.add_argument("--stop-at-step", type=int, default=None, metavar="N",
                   help="checkpoint and stop once step N is done (resume later with --resume)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    p.set_defaults(func=cmd_train)


def config_from_args(args: argparse.Namespace):
    """The :class:`TrainConfig` that the arguments describe (see the module docstring)."""
    from .config import TrainConfig

    run_cfg = Path(args.out) / "config.json"
    if args.resume and run_cfg.is_file() and args.preset is None and args.config is None:
        cfg = TrainConfig.from_json(run_cfg)
    else:
        cfg = TrainConfig.preset(args.preset or "cpu_small")
    if args.config is not None:
        cfg = TrainConfig.from_json(Path(args.config), base=cfg)
    changes = {field: getattr(args, flag) for flag, field in _FLAGS.items() if getattr(args, flag) is not None}
    if args.channels_last:
        changes["channels_last"] = True
    if args.no_kernels:
        changes["use_kernels"] = False
    if args.no_progress:
        changes["progress"] = False
    for item in args.set:
        if "=" not in item:
            raise ValueError(f"--set: expected FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        changes[k.strip()] = TrainConfig.parse_value(k.strip(), v)
    changes["data"] = str(args.data)
    changes["out"] = str(args.out)
    return cfg.replace(**changes)


def _finite(x):
    """NaN/inf -> None, so that the printed result is strict JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    return x


def cmd_train(args: argparse.Namespace) -> int:
    data = Path(args.data)
    if not data.is_dir():
        raise ValueError(f"--data: no such directory {str(data)!r} (expected a BOP dataset directory)")
    if args.time_limit is not None and not args.time_limit > 0:
        raise ValueError(f"--time-limit: expected minutes > 0, got {args.time_limit}")
    if args.stop_at_step is not None and args.stop_at_step < 1:
        raise ValueError(f"--stop-at-step: expected a step >= 1, got {args.stop_at_step}")
    cfg = config_from_args(args)
    if args.print_config:
        print(cfg.to_json(), end="")
        return 0
    from .build import train_from_config

    result = train_from_config(cfg, resume=args.resume,
                               time_limit_s=None if args.time_limit is None else 60.0 * args.time_limit,
                               stop_at_step=args.stop_at_step)
    if result.get("rank", 0) == 0:
        print(json.dumps(_finite({k: v for k, v in result.items() if k != "rank"})), file=sys.stdout)
    return 0


def register_summary(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-summary", help="write RUN_DIR/summary.json and loss_curve.png from a run's logs",
                       description="Writes RUN_DIR/summary.json (steps, samples, hours, losses, validation) and "
                                   "RUN_DIR/loss_curve.png from RUN_DIR/log.csv and val.csv, and prints the summary.")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--publish", metavar="DIR", default=None,
                   help="also write NAME.train_config.json, NAME.train_summary.json, NAME.loss_curve.png and "
                        "NAME.val.csv to DIR, with relative paths only (for shipping next to weights)")
    p.add_argument("--name", default=None, help="file name stem for --publish (e.g. cpu_small)")
    p.set_defaults(func=cmd_summary)


def cmd_summary(args: argparse.Namespace) -> int:
    from .summary import publish_run, write_summary

    if args.publish is not None and not args.name:
        raise ValueError("--name: expected a file name stem with --publish (e.g. --name cpu_small)")
    print(json.dumps(write_summary(args.run_dir), indent=2))
    if args.publish is not None:
        for path in publish_run(args.run_dir, args.publish, args.name):
            print(f"wrote {path}", file=sys.stderr)
    return 0
