"""Diagnostic: a pose-guided pass after the estimator's pose. The query re-cropped around the template points
projected with the estimated pose, rolled onto the nearest reference view, matched against the k reference views
nearest the estimated pose (roll-0 copies). Records the baseline's and the pass's errors per query.
python posepass.py BOP TEMPLATES_DIR OUT.json [max_per_obj]"""
import sys, json, time
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
import posematcher.pose.estimator as E
from posematcher.data.bop import BopDataset
from posematcher.data.three_view import roll_crop
from posematcher.eval.evaluate import _detection_source, EvalConfig, _box, _metrics_dataset, _queries
from posematcher.eval.metrics import model_points_for_metrics, pose_errors
from posematcher.ops import ModelIndex
from posematcher.pose import PoseEstimator, Template
from posematcher.pose.weights import load_model

bop, tdir, out = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
maxq = int(sys.argv[4]) if len(sys.argv) > 4 else None
torch.set_num_threads(1)
model, wid = load_model(None)
ds = BopDataset(bop, split="test")
mds = _metrics_dataset(bop, "test")
_, dets = _detection_source(bop, EvalConfig())
sym = set(mds.symmetric_obj_ids)


def pose_pass(est, rgb, K, R, t, k=8, roll=True, recrop=True, box0=None):
    tpl = est.template
    n = len(tpl.rotations)
    X = np.asarray(tpl.pts3d, np.float64)
    cfg = est.config
    if recrop:
        x = X @ R.T + t.reshape(3)
        uv = x @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        lo, hi = uv.min(0), uv.max(0)
        box = [lo[0], lo[1], max(hi[0] - lo[0], 1.0), max(hi[1] - lo[1], 1.0)]
    else:
        box = box0
    VR = np.asarray(tpl.view_R, np.float64)[::n]          # roll-0 copies = the source views
    Vt = np.asarray(tpl.view_t, np.float64)[::n]
    cam = -np.einsum("vji,vj->vi", VR, Vt)
    cam /= np.linalg.norm(cam, axis=1, keepdims=True)
    cq = -R.T @ t.reshape(3)
    cq /= np.linalg.norm(cq)
    near = np.argsort(-(cam @ cq))[:k]
    D = VR[near[0]] @ R.T
    deg = float(np.degrees(np.arctan2(D[1, 0] - D[0, 1], D[0, 0] + D[1, 1]))) if roll else 0.0
    crop, Kc, A = E.zoom_crop(rgb, K, box, cfg.crop_size, cfg.crop_pad)
    Rz = None
    if deg != 0.0:
        crop, Kc, A, Rz = roll_crop(rgb, Kc, A, deg, (cfg.crop_size, cfg.crop_size))
    views = torch.as_tensor(near * n, dtype=torch.long)
    sel = torch.nonzero(torch.isin(tpl.view_idx, views)).flatten()
    orig = est.retrieve_points
    est.retrieve_points = lambda pred, kk, r=None: sel
    try:
        net = est._network(crop, Kc, A, {}, None)
    finally:
        est.retrieve_points = orig
    res = est._pose(*net)
    if Rz is not None:
        res = E._roll_back(res, Rz, deg)
    return res, deg


def inl(res):
    return int(np.count_nonzero(res.matches.get("inliers", []))) if res.ok else -1


queries = _queries(ds, None)
by_obj = {}
for q in queries:
    by_obj.setdefault(q[2], []).append(q)
rows = []
t_all = time.time()
for oid in sorted(by_obj):
    qs = by_obj[oid][:maxq]
    d = mds.diameter(oid)
    mdl = mds.load_model(oid)
    index = ModelIndex(model_points_for_metrics(mdl.vertices))
    est = PoseEstimator(Template.load(tdir / f"obj_{oid:06d}.safetensors"), model=model)
    for (sid, im, _, kk) in qs:
        rgb = ds.read_rgb(sid, im)
        K, _ = ds.camera(sid, im)
        _, Rg, tg = ds.gts(sid, im)[kk]
        box = _box(ds, dets, sid, im, oid, kk)
        t0 = time.perf_counter()
        res = est.estimate(rgb, K, box)
        t1 = time.perf_counter()
        e = lambda r: pose_errors(index, oid in sym, r.R, r.t, Rg, tg, K)
        row = dict(q=[sid, im, oid], d=d, base=dict(**e(res), inl=inl(res), n=res.n_matches), t_base=t1 - t0)
        if res.ok:
            _, _, A0 = E.zoom_crop(rgb, K, box, est.config.crop_size, est.config.crop_pad)
            sc = float(np.sqrt(abs(np.linalg.det(A0[:, :2]))))
            for name, kw in (("pp", {}), ("pp_box", dict(recrop=False, box0=box)), ("pp16", dict(k=16)), ("pp4", dict(k=4))):
                t0 = time.perf_counter()
                r2, deg = pose_pass(est, rgb, K, res.R, res.t, **kw)
                row[name] = dict(**e(r2), inl=inl(r2), n=r2.n_matches, deg=deg, s=time.perf_counter() - t0)
                m = est._merge(res, r2, K, sc)
                row[name + "_m"] = dict(**e(m), inl=inl(m))
                if name == "pp" and r2.ok:
                    r3, deg3 = pose_pass(est, rgb, K, r2.R, r2.t)
                    row["pp2"] = dict(**e(r3), inl=inl(r3), n=r3.n_matches, deg=deg3)
        rows.append(row)
        ok = lambda x: x is not None and x["add"] < 0.1 * d
        print(row["q"], "base %.3f inl %d" % (row["base"]["add"] / d, row["base"]["inl"]),
              {k: ("%.3f" % (row[k]["add"] / d), row[k]["inl"]) for k in ("pp", "pp_m", "pp_box", "pp16", "pp2") if k in row},
              flush=True)
    json.dump(rows, open(out, "w"))
json.dump(rows, open(out, "w"))
print("done", time.time() - t_all)
