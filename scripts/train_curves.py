#!/usr/bin/env python
"""Learning-curve table of training runs at equal steps: window means of loss columns from committed step logs.

    python scripts/train_curves.py [--window N] RUN_LOG:LABEL:COL,COL ...

e.g. (docs/training.md):

    python scripts/train_curves.py --window 345 train_runs/smallanyroll/log_every10.csv:A:loss_c,loss_p \\
        train_runs/smallclean/log_every10.csv:B:loss_c posematcher/weights/cpu_small.log_every100.csv:shipped:loss_c

A window holds the logged rows with lo < step <= hi (every 10th or every 100th step of each run, as committed); the
table stops at the shortest log.
"""
from __future__ import annotations

import argparse
import csv


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="LOG:LABEL:COLS")
    ap.add_argument("--window", type=int, default=400)
    a = ap.parse_args(argv)
    runs = []
    for spec in a.runs:
        path, label, cols = spec.rsplit(":", 2)
        with open(path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh)]
        runs.append((label, cols.split(","), rows))
    last = min(int(rows[-1]["step"]) for _, _, rows in runs)
    head = [f"{label} {c}" for label, cols, _ in runs for c in cols]
    print("| steps | " + " | ".join(head) + " |")
    print("|---|" + "---:|" * len(head))
    for lo in range(0, last - a.window + 1, a.window):
        hi = lo + a.window
        cells = []
        for _, cols, rows in runs:
            sel = [r for r in rows if lo < int(r["step"]) <= hi]
            for c in cols:
                v = [float(r[c]) for r in sel]
                cells.append(f"{sum(v) / len(v):.3f}" if v else "")
        print(f"| {lo + 1}-{hi} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
