"""Depth calibration sweep: ADD(-S)@0.1d of evaluate runs' poses with their translations scaled by each of a grid
of factors, i.e. how the depth calibration recorded with the weights (``EstimatorConfig.depth_calibration``) is
chosen.

    python -m posematcher.eval.diagnostics.depth_calibration_sweep EVAL_DIR BOP_DIR [EVAL_DIR BOP_DIR ...] \
        [--scales 0.98:1.005:0.0025] [--json OUT]

Each EVAL_DIR is a ``posematcher evaluate`` output run with ``depth_calibration`` 1 (its ``queries.csv``, BOP
results CSV and ``run.json``), BOP_DIR the dataset it ran on.  Scaling ``t`` by ``s`` is what
``depth_calibration = s`` does to the final pose, so the counts are those ``evaluate`` gives with that setting (the
ranking of the candidates does not depend on it).  ADD(-S) is computed as ``evaluate`` does
(``ModelIndex.add_or_adds`` on the metrics' models), against the first ground-truth instance of the object in each
image (one per image in the one-shot benchmarks).
Prints, per run and pooled over the runs, the successes at each factor and the queries won and lost against 1;
``best`` is the factor with the most pooled successes (the smallest change from 1 among ties).  The successes'
signed depth error, the bias this calibrates, is in :mod:`posematcher.eval.diagnostics.failure_modes`' output.
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

PROG = "python -m posematcher.eval.diagnostics.depth_calibration_sweep"


def _grid(text: str) -> list[float]:
    try:
        lo, hi, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO:HI:STEP (three numbers), got {text!r}") from None
    if not (0 < lo <= hi and step > 0):
        raise argparse.ArgumentTypeError(f"expected LO:HI:STEP with 0 < LO <= HI and STEP > 0, got {text!r}")
    out = [round(float(v), 6) for v in np.arange(lo, hi + step / 2, step)]
    return sorted(set(out) | {1.0})


def sweep(eval_dir: Path, bop: Path, scales: list[float], split: str = "test") -> dict:
    """``{"eval", "bop", "queries", "success": {str(s): n}, "won": {...}, "lost": {...}}`` over ``scales`` and 1
    (won and lost: against 1).  ValueError when the run's poses were already calibrated."""
    from ..metrics import is_success, metrics_dataset, metrics_index
    from ..report import read_bop_results

    run = json.loads((eval_dir / "run.json").read_text())
    cal = run["config"].get("depth_calibration")
    if run["config"].get("method", "posematcher") == "posematcher" and float(cal or 1.0) != 1.0:
        raise ValueError(f"eval_dir: {eval_dir} ran with depth_calibration {cal}; expected an uncorrected run "
                         f"(--depth-calibration 1)")
    scales = sorted(set(float(x) for x in scales) | {1.0})
    files = sorted(eval_dir.glob(f"*-{split}.csv"))
    if len(files) != 1:
        raise ValueError(f"eval_dir: expected one BOP results CSV (*-{split}.csv) in {eval_dir}, found "
                         f"{[f.name for f in files]}")
    est = {(r["scene_id"], r["im_id"], r["obj_id"]): (r["R"], r["t"]) for r in read_bop_results(files[0])}
    mds = metrics_dataset(bop, split)
    sym = set(mds.symmetric_obj_ids)
    rows = list(csv.DictReader((eval_dir / "queries.csv").open()))
    ok = {s: np.zeros(len(rows), bool) for s in scales}
    index: dict = {}
    for i, r in enumerate(rows):
        sid, im, oid = int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])
        if (sid, im, oid) not in est:
            continue                                   # no pose: a failure at every factor
        if oid not in index:
            index[oid] = metrics_index(mds.load_model(oid).vertices)
        Rg, tg = next((R, t) for o, R, t in mds.gts(sid, im) if o == oid)   # one instance an image (one-shot)
        Re, te = est[(sid, im, oid)]
        k = len(scales)
        add = index[oid].add_or_adds(np.repeat(Re[None], k, 0), np.asarray(scales)[:, None] * te[None],
                                     np.repeat(np.asarray(Rg, float)[None], k, 0),
                                     np.repeat(np.asarray(tg, float).reshape(1, 3), k, 0), oid in sym)
        for s, e in zip(scales, add):
            ok[s][i] = is_success(e, mds.diameter(oid))
    base = ok[1.0]
    return {"eval": str(eval_dir), "bop": str(bop), "queries": len(rows),
            "success": {str(s): int(ok[s].sum()) for s in scales},
            "won": {str(s): int((ok[s] & ~base).sum()) for s in scales},
            "lost": {str(s): int((base & ~ok[s]).sum()) for s in scales}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", metavar="EVAL_DIR BOP_DIR")
    ap.add_argument("--scales", type=_grid, default=_grid("0.98:1.005:0.0025"), metavar="LO:HI:STEP")
    ap.add_argument("--json", default=None, metavar="OUT")
    a = ap.parse_args(argv)
    if len(a.pairs) % 2:
        ap.error("expected EVAL_DIR BOP_DIR pairs")
    try:
        runs = [sweep(Path(e), Path(b), a.scales) for e, b in zip(a.pairs[::2], a.pairs[1::2])]
    except ValueError as exc:
        ap.error(str(exc))
    pooled = {str(s): sum(r["success"][str(s)] for r in runs) for s in a.scales}
    best = max(a.scales, key=lambda s: (pooled[str(s)], -abs(s - 1.0)))
    for r in runs:
        print(f"{r['eval']} ({r['queries']} queries)")
        for s in a.scales:
            k = str(s)
            pct = 100 * r["success"][k] / max(r["queries"], 1)
            print(f"  {s:.4f}  {r['success'][k]:4d}  ({pct:.1f} %)  won {r['won'][k]:3d}  lost {r['lost'][k]:3d}")
    n = sum(r["queries"] for r in runs)
    print(f"pooled ({n} queries): " + ", ".join(f"{s:g}: {pooled[str(s)]}" for s in a.scales) + f"; best {best:g}")
    if a.json:
        Path(a.json).write_text(json.dumps({"scales": a.scales, "runs": runs, "pooled": pooled, "best": best},
                                           indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
