"""posematcher.eval.diagnostics.candidate_ranking: the estimator's choice among its candidates against a support
vote and an oracle, from ``evaluate``'s per-query records (``PoseResult.candidates``)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from posematcher.eval.diagnostics import candidate_ranking as mod


def _rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cand(deg: float, inl: int, z: float = 500.0) -> dict:
    return {"R": _rz(deg), "t": np.array([0.0, 0.0, z]), "n_inliers": inl, "n_matches": 2 * inl, "rotation_deg": 0.0}


class TestSupport:
    def test_two_agreeing_candidates_outvote_a_stronger_one(self):
        cands = [_cand(180.0, 40), _cand(3.0, 30), _cand(0.0, 25)]     # 30 + 25 agree (3 degrees, same t)
        assert mod.support_choice(cands, 20.0, 0.1) == 1               # the group's best member
        assert mod.support_choice(cands, 2.0, 0.1) == 0                # they no longer agree: most inliers
        far = [_cand(180.0, 40), _cand(3.0, 30), _cand(0.0, 25, z=600.0)]   # 20 % deeper: no agreement
        assert mod.support_choice(far, 20.0, 0.1) == 0
        assert mod.support_choice([_cand(0.0, 5)], 20.0, 0.1) == 0
        with pytest.raises(ValueError, match="cands"):
            mod.support_choice([], 20.0, 0.1)

    def test_rank_query(self):
        cands = [_cand(180.0, 40), _cand(3.0, 30), _cand(0.0, 25)]
        r = r1 = mod.rank_query(False, cands, [False, True, True], 20.0, 0.1)
        assert r == {"default": False, "top1": False, "support": True, "oracle": True}
        # the support choice is the default's candidate: the default's (merged, calibrated) outcome stands
        r = mod.rank_query(True, cands[:1] + cands[1:2], [False, True], 20.0, 0.1)
        assert r == {"default": True, "top1": False, "support": True, "oracle": True}
        assert mod.rank_query(False, [], [], 20.0, 0.1) == {"default": False, "top1": False, "support": False,
                                                            "oracle": False}
        with pytest.raises(ValueError, match="cand_ok"):
            mod.rank_query(False, cands, [True], 20.0, 0.1)
        t = mod.tally([r1, {"default": True, "top1": True, "support": False, "oracle": True}])
        assert t["queries"] == 2 and t["success"] == {"default": 1, "top1": 1, "support": 1, "oracle": 2}
        assert t["won"] == {"default": 0, "top1": 0, "support": 1, "oracle": 1}
        assert t["lost"] == {"default": 0, "top1": 0, "support": 1, "oracle": 0}


def test_end_to_end(tiny_bop, tiny_weights, tmp_path, capsys):
    """main runs evaluate, scores every candidate (the ground truth's own pose is correct, a 180-degree
    turn is not) and writes its two files; the default ranking reproduces evaluate's successes."""
    out = tmp_path / "run"
    assert mod.main([str(tiny_bop), str(out), "--weights", str(tiny_weights), "--max-queries", "1"]) == 0
    per_query = json.loads((out / "candidates.json").read_text())
    res = json.loads((out / "candidate_ranking.json").read_text())
    s = json.loads((out / "summary.json").read_text())
    assert res["queries"] == len(per_query) == s["n_queries"]
    assert res["cpu"] and res["weights_id"].startswith("sha256:")
    # summary rates are fractions: rate x n is the count of successes; and query for query, evaluate's own
    # successes (queries.csv: err_add under 0.1 d) are the script's "default"
    assert res["success"]["default"] == round(sum(o["add_s_01d"] * o["n"] for o in s["objects"].values()))
    import csv

    info = json.loads((tiny_bop / "models" / "models_info.json").read_text())
    ok = {(int(r["scene_id"]), int(r["im_id"])): r["err_add"] not in ("", "nan") and
          float(r["err_add"]) < 0.1 * info[r["obj_id"]]["diameter"] for r in csv.DictReader(open(out / "queries.csv"))}
    assert [q["default"] for q in per_query] == [ok[(q["scene_id"], q["im_id"])] for q in per_query]
    assert res["success"]["oracle"] >= max(res["success"][k] for k in ("top1", "support"))
    assert "oracle" in capsys.readouterr().out

    from posematcher.eval.metrics import metrics_dataset
    mds = metrics_dataset(tiny_bop, "test")
    q = per_query[0]
    _, Rg, tg = mds.gts(q["scene_id"], q["im_id"])[0]
    rec = {"scene_id": q["scene_id"], "im_id": q["im_id"], "obj_id": q["obj_id"], "gt_idx": 0, "R": Rg,
           "err_add": 0.0, "diameter": mds.diameter(q["obj_id"]), "symmetric": False,
           "candidates": [{"R": np.asarray(Rg) @ _rz(180.0), "t": tg, "n_inliers": 50, "rotation_deg": 0.0},
                          {"R": Rg, "t": tg, "n_inliers": 20, "rotation_deg": 15.0},
                          {"R": None, "t": None, "n_inliers": 0, "rotation_deg": 30.0}]}
    a = mod.analyse([rec], tiny_bop, 1.0, 20.0, 0.1)[0]
    assert [c["correct"] for c in a["candidates"]] == [False, True]
    assert a["default"] and not a["top1"] and a["oracle"]
