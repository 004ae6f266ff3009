"""Keypoint bias: where the estimator's inlier keypoints sit against the ground-truth projections of their matched
3D points, and what that does to the depth; a diagnostic of the coarse keypoints (cell centres) near the object's
silhouette.

    python -m posematcher.eval.diagnostics.keypoint_bias --bop data/val_bench40 --templates EVAL_DIR/templates \
        --out bias.json [--weights W] [--max-queries 10] [--threads 1]

For each query (the dataset's detection boxes, as ``posematcher evaluate``), the estimator's pose and its PnP
inliers: each inlier's keypoint ``k`` (image pixels) against ``p``, its 3D point projected with the ground-truth
pose.  Per query, ``k - c = (1 + scale) (p - c) + shift`` is fitted by least squares (``c``: the projection of the
inliers' 3D centroid), so ``scale < 0`` means the keypoints are drawn toward the object's centre, which puts the
PnP pose too far.  Over the successful queries (ADD(-S) < 0.1 d), the radial residual ``(k - p) . (p - c) /
|p - c|`` (image pixels, negative = inward) is binned by the distance of ``p`` to the edge of the query's visible
mask.  ``depth_rescaled``: the success rate if every pose's translation were scaled by ``1 - m``, ``m`` the
successes' median signed relative depth error: an upper bound on what removing this bias could give (measured on
the same queries, so optimistic).  Templates are read from ``--templates`` (an evaluate output's ``templates/``)
when their weights and rolls match, else built.  The estimator runs with ``depth_calibration`` 1 whatever the
weights record (the bias is measured on the uncorrected poses);
:mod:`posematcher.eval.diagnostics.depth_calibration_sweep` chooses the calibration itself.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PROG = "python -m posematcher.eval.diagnostics.keypoint_bias"
BOUNDARY_BINS = (0.0, 1.0, 2.0, 4.0, 8.0, 16.0, float("inf"))


def radial_fit(kp: np.ndarray, proj: np.ndarray, centre: np.ndarray) -> tuple[float, np.ndarray]:
    """``(scale, shift [2])`` of the least-squares fit ``kp - centre = (1 + scale) (proj - centre) + shift``
    (``kp``, ``proj``: ``[N, 2]`` pixels, N >= 2)."""
    kp, proj = np.asarray(kp, np.float64), np.asarray(proj, np.float64)
    if kp.shape != proj.shape or kp.ndim != 2 or kp.shape[1] != 2 or len(kp) < 2:
        raise ValueError(f"kp, proj: expected two [N, 2] arrays with N >= 2, got {kp.shape} and {proj.shape}")
    u, v = proj - centre, kp - centre
    A = np.zeros((2 * len(u), 3))
    A[0::2, 0], A[1::2, 0] = u[:, 0], u[:, 1]
    A[0::2, 1] = 1.0
    A[1::2, 2] = 1.0
    sol = np.linalg.lstsq(A, v.reshape(-1), rcond=None)[0]
    return float(sol[0] - 1.0), sol[1:].copy()


def radial_residual(kp: np.ndarray, proj: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``[N]`` the component of ``kp - proj`` along ``proj - centre`` (pixels; negative = toward the centre)."""
    u = np.asarray(proj, np.float64) - centre
    r = np.linalg.norm(u, axis=1)
    return ((np.asarray(kp, np.float64) - proj) * u).sum(1) / np.maximum(r, 1e-9)


def main(argv=None) -> int:
    import cv2
    import torch

    from ...data.bop import BopDataset
    from ...data.geometry import project
    from ...ops.cpu import cpu_model_name
    from ...pose import PoseEstimator
    from ...pose.weights import load_model
    from ..evaluate import EvalConfig, cached_template, detection_source, query_box
    from ..metrics import metrics_dataset, metrics_index

    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bop", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--templates", default=None)
    ap.add_argument("--max-queries", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    bop = Path(a.bop)
    model, wid = load_model(a.weights)
    test, ref, mds = BopDataset(bop, split="test"), BopDataset(bop, split="train"), metrics_dataset(bop, "test")
    _, dets = detection_source(bop, EvalConfig())
    sym = set(mds.symmetric_obj_ids)
    queries = []
    for oid in ref.obj_ids:
        tpl = cached_template(a.templates, ref, oid, model, wid)
        est = PoseEstimator(tpl, model=model, depth_calibration=1.0)   # the raw PnP poses: the bias measured here
        d = mds.diameter(oid)
        index = metrics_index(mds.load_model(oid).vertices)
        for inst in [i for i in test.instances() if i.obj_id == oid][: a.max_queries]:
            rgb = test.read_rgb(inst.scene_id, inst.im_id)
            res = est.estimate(rgb, inst.K, bbox=query_box(test, dets, inst.scene_id, inst.im_id, oid, inst.gt_idx))
            if res.R is None:
                queries.append({"query": [inst.scene_id, inst.im_id, oid], "pose": False})
                continue
            R, t = inst.R, inst.t.reshape(3)
            inl = np.asarray(res.matches["inliers"], bool)
            X, kp = np.asarray(res.matches["pts3d"], float)[inl], np.asarray(res.matches["kpts2d"], float)[inl]
            p = project(X, R, t, inst.K)[0]
            c = project(X.mean(0, keepdims=True), R, t, inst.K)[0][0]
            mask = test.read_mask(inst.scene_id, inst.im_id, inst.gt_idx).astype(np.uint8)
            edge = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
            pi = np.clip(np.round(p).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
            scale, shift = radial_fit(kp, p, c) if len(kp) >= 2 else (float("nan"), np.full(2, np.nan))

            def add(tt, Re=res.R, R=R, t=t, s=oid in sym, d=d, index=index):     # bound now, called later
                return float(index.add_or_adds(Re[None], tt.reshape(1, 3), R[None], t.reshape(1, 3), s)[0]) / d
            queries.append({"query": [inst.scene_id, inst.im_id, oid], "pose": True, "inliers": int(inl.sum()),
                            "add_d": add(res.t.reshape(3)), "depth_rel": float((res.t.reshape(3)[2] - t[2]) / t[2]),
                            "scale": scale, "shift_px": shift.round(4).tolist(),
                            "edge_px": edge[pi[:, 1], pi[:, 0]].round(3).tolist(),
                            "radial_px": radial_residual(kp, p, c).round(4).tolist(),
                            "_t": res.t.reshape(3), "_add": add})
        print(oid, sum(q.get("add_d", 9) < 0.1 for q in queries if q["query"][2] == oid), flush=True)
    ok = [q for q in queries if q.get("add_d", 9) < 0.1]
    m = float(np.median([q["depth_rel"] for q in ok])) if ok else 0.0
    rescaled = sum(q["_add"](q["_t"] * (1.0 - m)) < 0.1 for q in queries if q["pose"])
    edge = np.concatenate([q["edge_px"] for q in ok]) if ok else np.zeros(0)
    rad = np.concatenate([q["radial_px"] for q in ok]) if ok else np.zeros(0)
    bins = []
    for lo, hi in zip(BOUNDARY_BINS[:-1], BOUNDARY_BINS[1:]):
        s = (edge >= lo) & (edge < hi)
        bins.append({"edge_px": [lo, hi if np.isfinite(hi) else None], "matches": int(s.sum()),
                     "radial_px_median": round(float(np.median(rad[s])), 4) if s.any() else None,
                     "radial_px_mean": round(float(rad[s].mean()), 4) if s.any() else None})
    cfg = est.config
    out = {"bop": bop.name, "cpu": cpu_model_name(), "threads": a.threads, "weights_id": wid,
           "rotations": list(cfg.rotations), "template_rotations": [float(r) for r in tpl.rotations],
           "crop_size": cfg.crop_size, "depth_calibration": cfg.depth_calibration, "queries": len(queries),
           "successes": len(ok),
           "scale_median": round(float(np.median([q["scale"] for q in ok])), 5) if ok else None,
           "depth_rel_median": round(m, 5), "depth_rel_mean": round(float(np.mean([q["depth_rel"] for q in ok])), 5)
           if ok else None, "inlier_matches": int(len(edge)), "radial_by_edge_distance": bins,
           "depth_rescaled": {"factor": round(1.0 - m, 5), "successes": int(rescaled)},
           "per_query": [{k: v for k, v in q.items() if not k.startswith("_") and k not in ("edge_px", "radial_px")}
                         for q in queries]}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "per_query"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
