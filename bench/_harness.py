"""Benchmark harness shared by every ``bench/bm_<op>.py``.

A bench module defines ``cases(quick: bool) -> list[Case]``.  Each case is run at each thread count in two fresh
subprocesses: first the reference (timed, its output saved), then the kernel, whose output is compared with the
reference's *before* it is timed (a mismatch above ``tol`` fails the case).  Peak memory is the RSS high-water mark
of the subprocess during the first (cold) call, above the RSS just before it (Linux ``/proc/self/clear_refs``); the kernel's
first call is also the one compared with the reference.  Timings: that warm-up call, then the median of ``repeats``
(>= 5) calls.
"""
from __future__ import annotations

import argparse
import gc
import importlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent


@dataclass(frozen=True)
class Case:
    """One benchmark case.

    ``make()`` builds the inputs (outside the measurement) and returns ``(kernel_fn, reference_fn)``, two
    zero-argument callables over the same inputs.  ``compare(kernel_out, reference_out) -> float`` gives the
    max abs error checked against ``tol``.  ``bound()`` (optional) returns a zero-argument callable timed in the
    kernel's subprocess as ``bound_ms``: the work the kernel cannot avoid (e.g. its GEMM through torch's BLAS).
    ``flops`` (optional): the kernel's floating-point operations, reported as ``gflops`` (per second).
    """
    op: str
    name: str
    make: Callable[[], tuple[Callable[[], Any], Callable[[], Any]]]
    tol: float = 1e-4
    compare: Callable[[Any, Any], float] | None = None
    repeats: int = 5
    extra: dict = field(default_factory=dict)
    bound: Callable[[], Callable[[], Any]] | None = None
    flops: float | None = None


def max_abs_diff(a: Any, b: Any) -> float:
    """Max abs difference between (nested tuples/lists/dicts of) tensors or arrays."""
    import numpy as np
    import torch

    if isinstance(a, dict):
        return max((max_abs_diff(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, (tuple, list)):
        return max((max_abs_diff(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, torch.Tensor):
        a = a.detach().double().cpu().numpy()
    if isinstance(b, torch.Tensor):
        b = b.detach().double().cpu().numpy()
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).max()) if a.size else 0.0


def _rss_kb(field_name: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    return 0


def _peak_call(fn: Callable[[], Any]) -> tuple[Any, float]:
    """Calls ``fn`` once; returns its output and the RSS high-water mark above the RSS before the call (MB)."""
    gc.collect()
    base = _rss_kb("VmRSS")
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    out = fn()
    return out, max(0, _rss_kb("VmHWM") - base) / 1024.0


def _median_ms(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(max(5, repeats)):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _find_case(module: str, name: str, quick: bool) -> Case:
    sys.path.insert(0, str(BENCH_DIR))
    sys.path.insert(0, str(ROOT))
    mod = importlib.import_module(module)
    for c in mod.cases(quick):
        if c.name == name:
            return c
    raise SystemExit(f"no case {name!r} in {module}")


def worker(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(args.threads)
    case = _find_case(args.module, args.case, args.quick)
    kernel_fn, reference_fn = case.make()
    rec: dict[str, Any] = {}
    if args.mode == "reference":
        out, peak = _peak_call(reference_fn)  # also the warm-up call
        torch.save(out, args.ref_out)
        del out
        rec.update(reference_ms=_median_ms(reference_fn, case.repeats), reference_peak_mb=peak)
    else:
        ref = torch.load(args.ref_out, weights_only=False)
        first, peak = _peak_call(kernel_fn)  # the peak of a cold first call, also the warm-up call
        err = (case.compare or max_abs_diff)(first, ref)
        rec["max_abs_err"] = err
        del first, ref
        if not err <= case.tol:
            rec["error"] = f"kernel output differs from the reference: max_abs_err {err:.3g} > tol {case.tol:.3g}"
        else:  # timed only once its output matched the reference
            rec.update(kernel_ms=_median_ms(kernel_fn, case.repeats), kernel_peak_mb=peak)
            if case.bound is not None:
                rec["bound_ms"] = _median_ms(case.bound(), case.repeats)
    with open(args.result, "w") as f:
        json.dump(rec, f)


def run_case(module: str, case: Case, threads: int, quick: bool) -> dict:
    """Runs one case at one thread count in two subprocesses; returns the JSON record."""
    rec: dict[str, Any] = {"op": case.op, "case": case.name, "threads": threads, **case.extra}
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    with tempfile.TemporaryDirectory() as tmp:
        ref_out = os.path.join(tmp, "ref.pt")
        for mode in ("reference", "kernel"):
            result = os.path.join(tmp, f"{mode}.json")
            cmd = [sys.executable, str(BENCH_DIR / "_harness.py"), "--module", module, "--case", case.name,
                   "--threads", str(threads), "--mode", mode, "--ref-out", ref_out, "--result", result]
            if quick:
                cmd.append("--quick")
            p = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if p.returncode != 0:
                rec["error"] = f"{mode} subprocess failed: " + (p.stderr.strip().splitlines() or ["?"])[-1]
                return rec
            with open(result) as f:
                rec.update(json.load(f))
            if "error" in rec:
                return rec
    if rec.get("kernel_ms"):
        rec["speedup"] = rec["reference_ms"] / rec["kernel_ms"]
        if case.flops:
            rec["gflops"] = case.flops / rec["kernel_ms"] / 1e6
    return rec


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="internal: run one bench case in this process")
    ap.add_argument("--module", required=True)
    ap.add_argument("--case", required=True)
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--mode", choices=("reference", "kernel"), required=True)
    ap.add_argument("--ref-out", required=True)
    ap.add_argument("--result", required=True)
    ap.add_argument("--quick", action="store_true")
    worker(ap.parse_args())
