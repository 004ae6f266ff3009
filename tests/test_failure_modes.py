"""posematcher.eval.diagnostics.failure_modes: failures split into rotation-right (depth / lateral) and
rotation-wrong (roll or not)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from posematcher.eval.diagnostics import failure_modes


def _rot(axis, deg):
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float) * np.deg2rad(deg))[0]


def _write(tmp: Path, cases):
    """A BOP dir (one object of diameter 100 mm, one image a case) and an evaluate dir (queries.csv + results)."""
    bop, ev = tmp / "bop", tmp / "eval"
    (bop / "models").mkdir(parents=True)
    (bop / "test" / "000001").mkdir(parents=True)
    ev.mkdir()
    (bop / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 100.0}}))
    gt, q, res = {}, [], []
    Rg, tg = np.eye(3), np.array([0.0, 0.0, 700.0])
    for im, (R, t, err_add) in enumerate(cases):
        gt[str(im)] = [{"obj_id": 1, "cam_R_m2c": Rg.ravel().tolist(), "cam_t_m2c": tg.tolist()}]
        q.append({"scene_id": 1, "im_id": im, "obj_id": 1, "err_add": err_add})
        if R is not None:
            res.append({"scene_id": 1, "im_id": im, "obj_id": 1, "score": 1, "R": " ".join(map(str, R.ravel())),
                        "t": " ".join(map(str, t)), "time": 0})
    (bop / "test" / "000001" / "scene_gt.json").write_text(json.dumps(gt))
    for name, rows in (("queries.csv", q), ("x_bench-test.csv", res)):
        with (ev / name).open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return ev, bop


def test_splits_the_failures(tmp_path):
    tg = np.array([0.0, 0.0, 700.0])
    cases = [(np.eye(3), tg + [1, 0, 2], 2.0),                        # success
             (_rot([0, 1, 0], 2.0), tg * 1.04, 30.0),                  # rotation right, 4 % deeper
             (_rot([0, 0, 1], 90.0), tg, 60.0),                        # a roll about the viewing axis
             (_rot([1, 0, 0], 150.0), tg, 80.0),                       # out of plane, > 135 degrees
             (None, None, "inf")]                                       # no pose
    ev, bop = _write(tmp_path, cases)
    r = failure_modes.analyse(ev, bop)
    assert r["queries"] == 5 and r["failures"] == 4 and r["no_pose"] == 1
    assert r["rotation_right"]["n"] == 1 and abs(r["rotation_right"]["depth_error_rel_median"] - 0.04) < 1e-9
    assert r["rotation_right"]["across_mm_median"] < 1e-6
    w = r["rotation_wrong"]
    assert w["n"] == 2 and w["roll_about_view_axis"] == 1 and w["by_angle"] == {"10-45": 0, "45-135": 1, "135-181": 1}
    assert abs(r["successes_depth_error_rel_mean_signed"] - 2 / 700) < 1e-9
