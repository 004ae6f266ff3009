"""Candidate ranking: how the estimator's choice among its (query rotation, template roll) candidates compares with
other rankings and with an oracle, i.e. whether a failure is a ranking error (a correct candidate lost) or has no
correct candidate.

    python -m posematcher.eval.diagnostics.candidate_ranking BOP_DIR OUT [--weights FILE] [--max-queries N] \
        [--agree-deg 20] [--agree-trans 0.1]

Runs ``posematcher evaluate --bop BOP_DIR --out OUT`` with its defaults (the weights' settings) and keeps every
query's candidates (``PoseResult.candidates``: the PnP poses before the merge and the depth calibration), then
scores, per query, ADD(-S)@0.1d of

- ``default``: the pose ``evaluate`` gave (most PnP inliers, merged with the runner-up when they agree, calibrated);
- ``top1``: the candidate with the most inliers, unmerged;
- ``support``: the candidate whose *group* (the candidates whose pose agrees with it: rotations within
  ``--agree-deg`` degrees, translations within ``--agree-trans`` of its distance; ``poses_agree``, the merge's
  test) has the most inliers in all, ties to the most inliers of its own; where that is the default's candidate,
  the default's pose;
- ``oracle``: any candidate within 0.1 d.

Candidate poses are scaled by the run's depth calibration, as the final pose is.  ADD(-S) as in ``evaluate``
(``ModelIndex.add_or_adds`` on the metrics' models) against the record's ground-truth instance.  Writes
``OUT/candidates.json`` (per query: obj_id, whether each candidate and each ranking is correct, the candidates'
inliers and rotations) and ``OUT/candidate_ranking.json`` (counts, won and lost against ``default``), and prints
the counts.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PROG = "python -m posematcher.eval.diagnostics.candidate_ranking"
RANKINGS = ("default", "top1", "support", "oracle")


def support_choice(cands: list[dict], deg: float, trans: float) -> int:
    """Index of the ``support`` ranking's candidate among ``cands`` (each with ``R``, ``t``, ``n_inliers``; all
    with a pose); the first among equals."""
    if not cands:
        raise ValueError("cands: expected at least one candidate with a pose")
    from ...pose.estimator import poses_agree

    inl = [int(c["n_inliers"]) for c in cands]
    sup = [sum(inl[j] for j in range(len(cands))
               if j == i or poses_agree(cands[i]["R"], cands[i]["t"], cands[j]["R"], cands[j]["t"], deg, trans))
           for i in range(len(cands))]
    return max(range(len(cands)), key=lambda i: (sup[i], inl[i], -i))


def rank_query(default_ok: bool, cands: list[dict], cand_ok: list[bool], deg: float, trans: float) -> dict:
    """Correctness of each ranking for one query: ``cands`` in the estimator's order (best first, those with a
    pose), ``cand_ok`` whether each is within 0.1 d, ``default_ok`` whether the final pose is."""
    if len(cands) != len(cand_ok):
        raise ValueError(f"cand_ok: expected {len(cands)} entries (one per candidate), got {len(cand_ok)}")
    if not cands:
        return {"default": bool(default_ok), "top1": False, "support": False, "oracle": False}
    top = 0                                       # the estimator's order: its first candidate has the most inliers
    s = support_choice(cands, deg, trans)
    return {"default": bool(default_ok), "top1": bool(cand_ok[top]),
            "support": bool(default_ok) if s == top else bool(cand_ok[s]), "oracle": bool(any(cand_ok))}


def tally(per_query: list[dict]) -> dict:
    """``{"queries", "success": {ranking: n}, "won": {...}, "lost": {...}}`` (won and lost: against default)."""
    base = np.array([q["default"] for q in per_query], bool)
    out: dict = {"queries": len(per_query), "success": {}, "won": {}, "lost": {}}
    for k in RANKINGS:
        a = np.array([q[k] for q in per_query], bool)
        out["success"][k], out["won"][k], out["lost"][k] = int(a.sum()), int((a & ~base).sum()), int((base & ~a).sum())
    return out


def analyse(records: list[dict], bop: Path, calibration: float, deg: float, trans: float,
            split: str = "test") -> list[dict]:
    """Per query (``evaluate`` records with ``candidates``): obj_id, candidates' inliers, rotations and
    correctness, and each ranking's correctness."""
    from ..metrics import is_success, metrics_dataset, metrics_index

    mds = metrics_dataset(bop, split)
    index: dict = {}
    out = []
    for r in records:
        sid, im, oid, k = int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), int(r["gt_idx"])
        if oid not in index:
            index[oid] = metrics_index(mds.load_model(oid).vertices)
        _, Rg, tg = mds.gts(sid, im)[k]
        diameter = float(r["diameter"])
        cands = [c for c in r.get("candidates", []) if c["R"] is not None]
        ok = []
        for c in cands:
            e = index[oid].add_or_adds(np.asarray(c["R"], float)[None], calibration * np.asarray(c["t"], float)[None],
                                       np.asarray(Rg, float)[None], np.asarray(tg, float).reshape(1, 3),
                                       bool(r["symmetric"]))[0]
            ok.append(is_success(e, diameter))
        default_ok = r["R"] is not None and is_success(float(r["err_add"]), diameter)
        out.append({"scene_id": sid, "im_id": im, "obj_id": oid,
                    "candidates": [{"n_inliers": int(c["n_inliers"]), "rotation_deg": float(c["rotation_deg"]),
                                    "correct": g} for c, g in zip(cands, ok)],
                    **rank_query(default_ok, cands, ok, deg, trans)})
    return out


def main(argv=None) -> int:
    from ..evaluate import EvalConfig, evaluate

    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bop")
    ap.add_argument("out")
    ap.add_argument("--weights", default=None, help="a weights file (default: the shipped network)")
    ap.add_argument("--max-queries", type=int, default=None, help="first N queries per object")
    ap.add_argument("--agree-deg", type=float, default=20.0)
    ap.add_argument("--agree-trans", type=float, default=0.1)
    a = ap.parse_args(argv)
    if a.agree_deg <= 0 or a.agree_trans <= 0:
        ap.error("--agree-deg and --agree-trans: expected > 0")
    out = Path(a.out)
    records: list[dict] = []
    try:
        evaluate(a.bop, out, EvalConfig(weights=a.weights, max_queries=a.max_queries), progress=False,
                 on_query=records.append)
    except ValueError as exc:
        ap.error(str(exc))
    run = json.loads((out / "run.json").read_text())
    if run["config"].get("method") != "posematcher":
        ap.error("expected a posematcher run")
    cal = float(run["config"].get("depth_calibration") or 1.0)
    per_query = analyse(records, Path(a.bop), cal, a.agree_deg, a.agree_trans, run["config"].get("split", "test"))
    from ...ops.cpu import cpu_model_name

    res = {"bop": str(a.bop), "weights_id": run.get("weights_id"), "cpu": cpu_model_name(),
           "depth_calibration": cal, "agree_deg": a.agree_deg, "agree_trans": a.agree_trans,
           "max_queries": a.max_queries, **tally(per_query)}
    (out / "candidates.json").write_text(json.dumps(per_query, indent=0) + "\n")
    (out / "candidate_ranking.json").write_text(json.dumps(res, indent=1) + "\n")
    n = max(res["queries"], 1)
    print(f"{a.bop}: {res['queries']} queries (ADD(-S)@0.1d)")
    for k in RANKINGS:
        print(f"  {k:8s} {res['success'][k]:4d} ({100 * res['success'][k] / n:.1f} %)  won {res['won'][k]:3d}  "
              f"lost {res['lost'][k]:3d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
