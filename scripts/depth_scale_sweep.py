#!/usr/bin/env python
"""ADD(-S)@0.1d of evaluate runs' poses with their translations scaled by each of a grid of factors: how the
``depth_scale`` calibration recorded with the weights (``EstimatorConfig.depth_scale``) is chosen.

    python scripts/depth_scale_sweep.py EVAL_DIR BOP_DIR [EVAL_DIR BOP_DIR ...] [--scales 0.98:1.005:0.0025] \
        [--json OUT]

Each EVAL_DIR is a ``posematcher evaluate`` output run with ``depth_scale`` 1 (its ``queries.csv``, BOP results CSV
and ``run.json``), BOP_DIR the dataset it ran on.  Scaling ``t`` by ``s`` is what ``depth_scale = s`` does to the
final pose, so the counts are those ``evaluate`` gives with that setting (the ranking of the candidates does not
depend on it).  ADD(-S) is computed as ``evaluate`` does (``ModelIndex.add_or_adds`` on the metrics' models), against
the first ground-truth instance of the object in each image (one per image in the one-shot benchmarks).
Prints, per run and pooled over the runs, the successes at each factor, the queries won and lost against 1, and the
signed depth error of the successes at 1 (mean and median, in % of the distance); ``best`` is the factor with the
most pooled successes (the smallest change from 1 among ties).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _grid(text: str) -> list[float]:
    lo, hi, step = (float(x) for x in text.split(":"))
    if not (0 < lo <= hi and step > 0):
        raise argparse.ArgumentTypeError(f"expected LO:HI:STEP with 0 < LO <= HI and STEP > 0, got {text!r}")
    out = [round(float(v), 6) for v in np.arange(lo, hi + step / 2, step)]
    return sorted(set(out) | {1.0})


def sweep(eval_dir: Path, bop: Path, scales: list[float], split: str = "test") -> dict:
    """``{"queries", "success": {scale: n}, "won", "lost", "depth_rel_successes": {"mean", "median"}}``."""
    from failure_modes import _est

    from posematcher.eval.evaluate import _metrics_dataset
    from posematcher.eval.metrics import model_points_for_metrics
    from posematcher.ops import ModelIndex

    run = json.loads((eval_dir / "run.json").read_text())
    if float(run["config"].get("depth_scale") or 1.0) != 1.0:
        raise SystemExit(f"{eval_dir}: ran with depth_scale {run['config']['depth_scale']}, expected 1 (uncorrected)")
    est = _est(eval_dir)
    mds = _metrics_dataset(bop, split)
    sym = set(mds.symmetric_obj_ids)
    rows = list(csv.DictReader((eval_dir / "queries.csv").open()))
    ok = {s: np.zeros(len(rows), bool) for s in scales}
    depth = []
    gts: dict = {}
    index: dict = {}
    for i, r in enumerate(rows):
        sid, im, oid = int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])
        if (sid, im, oid) not in est:
            continue
        if oid not in index:
            index[oid] = ModelIndex(model_points_for_metrics(mds.load_model(oid).vertices))
        if sid not in gts:
            gts[sid] = json.loads((bop / split / f"{sid:06d}" / "scene_gt.json").read_text())
        g = next(x for x in gts[sid][str(im)] if x["obj_id"] == oid)
        Rg, tg = np.array(g["cam_R_m2c"], float).reshape(3, 3), np.array(g["cam_t_m2c"], float)
        Re, te = est[(sid, im, oid)]
        thr = 0.1 * mds.diameter(oid)
        add = index[oid].add_or_adds(np.repeat(Re[None], len(scales), 0), np.asarray(scales)[:, None] * te[None],
                                     np.repeat(Rg[None], len(scales), 0), np.repeat(tg[None], len(scales), 0),
                                     oid in sym)
        for s, e in zip(scales, add):
            ok[s][i] = e < thr
        if ok[1.0][i]:
            depth.append(float((te - tg) @ tg) / float(tg @ tg))
    base = ok[1.0]
    return {"eval": str(eval_dir), "bop": str(bop), "queries": len(rows),
            "success": {str(s): int(ok[s].sum()) for s in scales},
            "won": {str(s): int((ok[s] & ~base).sum()) for s in scales},
            "lost": {str(s): int((base & ~ok[s]).sum()) for s in scales},
            "depth_rel_successes_pct": {"mean": 100 * float(np.mean(depth)) if depth else None,
                                        "median": 100 * float(np.median(depth)) if depth else None}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", metavar="EVAL_DIR BOP_DIR")
    ap.add_argument("--scales", type=_grid, default=_grid("0.98:1.005:0.0025"), metavar="LO:HI:STEP")
    ap.add_argument("--json", default=None, metavar="OUT")
    a = ap.parse_args(argv)
    if len(a.pairs) % 2:
        ap.error("expected EVAL_DIR BOP_DIR pairs")
    runs = [sweep(Path(e), Path(b), a.scales) for e, b in zip(a.pairs[::2], a.pairs[1::2])]
    pooled = {str(s): sum(r["success"][str(s)] for r in runs) for s in a.scales}
    best = max(a.scales, key=lambda s: (pooled[str(s)], -abs(s - 1.0)))
    for r in runs:
        d = r["depth_rel_successes_pct"]
        print(f"{r['eval']} ({r['queries']} queries; successes' depth error at 1: mean {d['mean']:+.2f} %, "
              f"median {d['median']:+.2f} %)")
        for s in a.scales:
            k = str(s)
            print(f"  {s:.4f}  {r['success'][k]:4d}  ({100 * r['success'][k] / r['queries']:.1f} %)  "
                  f"won {r['won'][k]:3d}  lost {r['lost'][k]:3d}")
    n = sum(r["queries"] for r in runs)
    print(f"pooled ({n} queries): " + ", ".join(f"{s:g}: {pooled[str(s)]}" for s in a.scales) + f"; best {best:g}")
    if a.json:
        Path(a.json).write_text(json.dumps({"scales": a.scales, "runs": runs, "pooled": pooled, "best": best},
                                           indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
