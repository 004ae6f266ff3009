#!/usr/bin/env python
"""Runs every ``bench/bm_*.py`` at 1 and 2 threads; prints a table and optionally writes JSON records
``{op, case, threads, kernel_ms, reference_ms, speedup, kernel_peak_mb, reference_peak_mb, max_abs_err}``.

    python bench/run_all.py [--quick] [--json FILE] [--only bm_linear_attention,bm_topk_prune] [--threads 1,2]
                            [--case P5000_]
"""
from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH_DIR))
sys.path.insert(0, str(BENCH_DIR.parent))

from _harness import run_case  # noqa: E402

COLUMNS = ("op", "case", "threads", "kernel_ms", "reference_ms", "speedup", "bound_ms", "gflops", "kernel_peak_mb",
           "reference_peak_mb", "max_abs_err")


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.2f}"
    return str(v)


def table(records: list[dict]) -> str:
    rows = [list(COLUMNS)] + [[fmt(r.get(c)) for c in COLUMNS] + ([r["error"]] if "error" in r else [])
                              for r in records]
    lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(lines)


def machine() -> str:
    """The CPU (lscpu model name), its SIMD level, the platform, and the load average when the run started (a
    quiet machine reads ~0)."""
    import os

    import torch

    from pathlib import Path

    import posematcher
    from posematcher.ops import CORE_ISA
    from posematcher.ops.cpu import cpu_model_name, simd_level

    load = os.getloadavg()[0]
    return (f"{cpu_model_name()} ({simd_level()}), {os.cpu_count()} cores; {platform.system()} {platform.machine()}; Python "
            f"{platform.python_version()}; torch {torch.__version__}; kernels {CORE_ISA} from "
            f"{Path(posematcher.__file__).parent}; load average {load:.2f} at start")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the quick subset (under 2 minutes)")
    ap.add_argument("--json", help="write the records to this file")
    ap.add_argument("--only", help="comma-separated bench modules (bm_<op>)")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--case", default=None, metavar="TEXT", help="only the cases whose name contains TEXT")
    args = ap.parse_args(argv)
    modules = sorted(p.stem for p in BENCH_DIR.glob("bm_*.py"))
    if args.only:
        want = set(args.only.split(","))
        modules = [m for m in modules if m in want]
    threads = [int(t) for t in args.threads.split(",")]
    records, t0 = [], time.time()
    print(f"# {machine()}", flush=True)
    for mod in modules:
        for case in importlib.import_module(mod).cases(args.quick):
            if args.case and args.case not in case.name:
                continue
            for t in threads:
                rec = run_case(mod, case, t, args.quick)
                records.append(rec)
                print(" | ".join(fmt(rec.get(c)) for c in COLUMNS) + (f"  ERROR {rec['error']}" if "error" in rec else ""),
                      flush=True)
    print()
    print(table(records))
    print(f"\n{len(records)} records in {time.time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(), "records": records}, f, indent=1)
    return 1 if any("error" in r for r in records) else 0


if __name__ == "__main__":
    sys.exit(main())
