"""Failure modes: why the failures of an evaluate run fail, i.e. the rotation right and the translation off (along
the viewing ray or across it), or the rotation wrong (about the viewing axis = a roll, or out of the image plane).

    python -m posematcher.eval.diagnostics.failure_modes EVAL_DIR BOP_DIR [--split test] [--rot-deg 10] [--json OUT]

EVAL_DIR is a ``posematcher evaluate`` output (its ``queries.csv`` and BOP results CSV ``*-<split>.csv``), BOP_DIR the
dataset it ran on (ground truth, ``models_info.json`` diameters).  A failure is ADD(-S) >= 0.1 d, as in the
evaluation; "rotation right" is a rotation error below ``--rot-deg`` (10).  The first ground-truth instance of the
object in an image is the one compared (the one-shot benchmarks have one per image).  Also the successes' relative
depth error (median of its size, signed mean: the bias the depth calibration corrects).  Prints the counts as JSON
(written to ``--json OUT`` too).
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

PROG = "python -m posematcher.eval.diagnostics.failure_modes"


def _est(eval_dir: Path, split: str = "test") -> dict:
    files = sorted(eval_dir.glob(f"*-{split}.csv"))
    if len(files) != 1:
        raise ValueError(f"eval_dir: expected one BOP results CSV (*-{split}.csv) in {eval_dir}, found "
                         f"{[f.name for f in files]}")
    out = {}
    for r in csv.DictReader(files[0].open()):
        out[(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]))] = (
            np.array(r["R"].split(), float).reshape(3, 3), np.array(r["t"].split(), float))
    return out


def analyse(eval_dir: Path, bop: Path, split: str = "test", rot_deg: float = 10.0) -> dict:
    """The failure modes of the evaluate output ``eval_dir`` on the BOP dataset ``bop`` (module docstring):
    ``{"queries", "failures", "no_pose", "rotation_right": {...}, "rotation_wrong": {...}, ...}``.  ValueError
    when ``eval_dir`` has not exactly one BOP results CSV of ``split``."""
    from ..metrics import is_success

    est = _est(eval_dir, split)
    info = json.loads((bop / "models" / "models_info.json").read_text())
    gts: dict = {}
    rows = list(csv.DictReader((eval_dir / "queries.csv").open()))
    ok_depth, depth_fail, other = [], [], []
    n_fail = n_nopose = 0
    for r in rows:
        sid, im, oid = int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])
        d = float(info[str(oid)]["diameter"])
        if (sid, im, oid) not in est:
            n_fail += 1
            n_nopose += 1
            continue
        if sid not in gts:
            gts[sid] = json.loads((bop / split / f"{sid:06d}" / "scene_gt.json").read_text())
        g = next(x for x in gts[sid][str(im)] if x["obj_id"] == oid)     # one instance per object and image
        Rg, tg = np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"], float)
        Re, te = est[(sid, im, oid)]
        ray = tg / np.linalg.norm(tg)
        dt = te - tg
        along, across = float(dt @ ray), float(np.linalg.norm(dt - (dt @ ray) * ray))
        D = Re @ Rg.T
        ang = float(np.degrees(np.arccos(np.clip((np.trace(D) - 1) / 2, -1, 1))))
        w, v = np.linalg.eig(D)
        axis = np.real(v[:, np.argmin(np.abs(w - 1))])
        rec = {"query": [sid, im, oid], "rot_deg": ang, "depth_rel": along / float(np.linalg.norm(tg)),
               "across_mm": across, "axis_dot_ray": abs(float(axis @ ray))}
        if is_success(float(r["err_add"]), d):
            ok_depth.append(rec["depth_rel"])
            continue
        n_fail += 1
        (depth_fail if ang < rot_deg else other).append(rec)
    med = lambda xs: float(np.median(xs)) if len(xs) else float("nan")   # noqa: E731
    return {
        "queries": len(rows), "failures": n_fail, "no_pose": n_nopose,
        "rotation_right": {"n": len(depth_fail),
                           "depth_error_rel_median": med([abs(x["depth_rel"]) for x in depth_fail]),
                           "across_mm_median": med([x["across_mm"] for x in depth_fail])},
        "rotation_wrong": {"n": len(other),
                           "roll_about_view_axis": sum(x["axis_dot_ray"] > 0.9 for x in other),
                           "by_angle": {f"{lo}-{hi}": sum(lo <= x["rot_deg"] < hi for x in other)
                                        for lo, hi in ((10, 45), (45, 135), (135, 181))}},
        "successes_depth_error_rel_median": med([abs(x) for x in ok_depth]),
        "successes_depth_error_rel_mean_signed": float(np.mean(ok_depth)) if ok_depth else float("nan"),
        "rot_deg": rot_deg,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("eval_dir")
    ap.add_argument("bop")
    ap.add_argument("--split", default="test")
    ap.add_argument("--rot-deg", type=float, default=10.0)
    ap.add_argument("--json", default=None, metavar="OUT")
    a = ap.parse_args(argv)
    try:
        res = analyse(Path(a.eval_dir), Path(a.bop), a.split, a.rot_deg)
    except ValueError as exc:
        ap.error(str(exc))
    text = json.dumps(res, indent=1)
    print(text)
    if a.json:
        Path(a.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
