"""posematcher.eval.diagnostics.depth_calibration_sweep: evaluate runs' poses re-scored with their translations
scaled (the choice of ``EstimatorConfig.depth_calibration``)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from posematcher.eval.diagnostics import depth_calibration_sweep as mod


def _eval_dir(tmp_path, bop, factors, depth_calibration=1.0):
    """An evaluate output for the first queries of object 1 of ``bop``: each pose is the ground truth with its
    translation times ``factors[i]`` (None: no pose)."""
    ev = tmp_path / "eval"
    ev.mkdir(parents=True)
    gt = json.loads((bop / "test" / "000001" / "scene_gt.json").read_text())
    ims = sorted(int(k) for k, v in gt.items() if any(g["obj_id"] == 1 for g in v))[:len(factors)]
    q, res = [], []
    for im, f in zip(ims, factors):
        g = next(x for x in gt[str(im)] if x["obj_id"] == 1)
        q.append({"scene_id": 1, "im_id": im, "obj_id": 1})
        if f is not None:
            res.append({"scene_id": 1, "im_id": im, "obj_id": 1, "score": 1, "R": " ".join(map(str, g["cam_R_m2c"])),
                        "t": " ".join(str(f * v) for v in g["cam_t_m2c"]), "time": 0})
    for name, rows in (("queries.csv", q), ("posematcher_bench-test.csv", res)):
        with (ev / name).open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    (ev / "run.json").write_text(json.dumps({"config": {"depth_calibration": depth_calibration}}))
    return ev, [np.linalg.norm(next(x for x in gt[str(im)] if x["obj_id"] == 1)["cam_t_m2c"]) for im in ims]


def test_scaled_translations_are_rescored(tiny_bop, tmp_path):
    from posematcher.eval.metrics import metrics_dataset

    d = metrics_dataset(tiny_bop, "test").diameter(1)
    # two poses >= 0.3 d too deep (one factor, at least 0.3 d at the nearer query), one exact, one missing
    _, dist = _eval_dir(tmp_path / "probe", tiny_bop, [1.0, 1.0, 1.0])
    f = 1.0 + 0.3 * d / min(dist[:2])
    ev, _ = _eval_dir(tmp_path, tiny_bop, [f, f, 1.0, None])
    s0 = round(1.0 / f, 6)
    r = mod.sweep(ev, tiny_bop, [s0])                          # 1 is always among the factors
    assert r["queries"] == 4
    assert r["success"] == {str(s0): 2, "1.0": 1}                # the exact pose fails once scaled
    assert r["won"][str(s0)] == 2 and r["lost"][str(s0)] == 1 and r["won"]["1.0"] == r["lost"]["1.0"] == 0
    out = tmp_path / "sweep.json"
    assert mod.main([str(ev), str(tiny_bop), "--scales", f"{s0}:{s0}:0.01", "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert j["best"] == s0 and j["pooled"] == {str(s0): 2, "1.0": 1}


def test_refuses_a_corrected_run(tiny_bop, tmp_path, capsys):
    """A posematcher run already calibrated is refused (ValueError; the CLI: one line, exit 2); a SIFT run, which
    the calibration does not touch, is not."""
    ev, _ = _eval_dir(tmp_path, tiny_bop, [1.0], depth_calibration=0.99)
    with pytest.raises(ValueError, match="depth_calibration 0.99"):
        mod.sweep(ev, tiny_bop, [1.0])
    with pytest.raises(SystemExit) as e:
        mod.main([str(ev), str(tiny_bop)])
    assert e.value.code == 2 and "depth_calibration 0.99" in capsys.readouterr().err
    run = json.loads((ev / "run.json").read_text())
    (ev / "run.json").write_text(json.dumps({"config": {**run["config"], "method": "sift"}}))
    assert mod.sweep(ev, tiny_bop, [1.0])["success"] == {"1.0": 1}
