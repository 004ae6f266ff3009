"""Diagnostic: feature-metric verification of the estimator's candidates. For each candidate pose, the query crop
rolled onto the nearest reference view, the template points of the k nearest views projected with the candidate
pose, the query's backbone features sampled there and compared (cosine) with the points' template features.
python verify.py BOP TEMPLATES_DIR OUT.json [max_per_obj]"""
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


def score(est, rgb, K, box, R, t, k=4, scales=(1.0,)):
    tpl = est.template
    n = len(tpl.rotations)
    cfg = est.config
    VR = np.asarray(tpl.view_R, np.float64)[::n]
    Vt = np.asarray(tpl.view_t, np.float64)[::n]
    cam = -np.einsum("vji,vj->vi", VR, Vt)
    cam /= np.linalg.norm(cam, axis=1, keepdims=True)
    cq = -R.T @ t.reshape(3)
    cq /= np.linalg.norm(cq)
    near = np.argsort(-(cam @ cq))[:k]
    D = VR[near[0]] @ R.T
    deg = float(np.degrees(np.arctan2(D[1, 0] - D[0, 1], D[0, 0] + D[1, 1])))
    S = cfg.crop_size
    crop, Kc, A = E.zoom_crop(rgb, K, box, S, cfg.crop_pad)
    crop, Kr, Ar, Rz = roll_crop(rgb, Kc, A, deg, (S, S))
    views = torch.as_tensor(near * n, dtype=torch.long)
    sel = torch.nonzero(torch.isin(tpl.view_idx, views)).flatten()
    X = np.asarray(tpl.pts3d, np.float64)[sel.numpy()]
    fc_t = torch.nn.functional.normalize(tpl.feat_c[sel].float(), dim=-1)
    ff_t = torch.nn.functional.normalize(tpl.feat_f[sel].float(), dim=-1)
    x = torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 255
    with torch.inference_mode():
        fc, ff = model.backbone(x)
    outs = {}
    for s in scales:
        tt = (Rz @ t.reshape(3)) * s
        y = (X @ (Rz @ R).T + tt) @ Kr.T
        uv = y[:, :2] / y[:, 2:3]
        inb = (uv[:, 0] >= 0) & (uv[:, 0] < S) & (uv[:, 1] >= 0) & (uv[:, 1] < S) & (y[:, 2] > 0)
        with torch.inference_mode():
            f = model._sample(fc, ff, torch.from_numpy(uv).float()[None], (S, S))
        cc = (torch.nn.functional.normalize(f["feat_c"][0], dim=-1) * fc_t).sum(-1).numpy()
        cf = (torch.nn.functional.normalize(f["feat_f"][0], dim=-1) * ff_t).sum(-1).numpy()
        outs[s] = dict(cc=float(np.where(inb, cc, 0).mean()), cf=float(np.where(inb, cf, 0).mean()),
                       inb=float(inb.mean()))
    return outs


def inl(res):
    return int(np.count_nonzero(res.matches.get("inliers", []))) if res.ok else -1


cap = []
orig = E._rank
E._rank = lambda res: (cap.append(res), orig(res))[1]
queries = _queries(ds, None)
by_obj = {}
for q in queries:
    by_obj.setdefault(q[2], []).append(q)
rows = []
t_all = time.time()
SC = (0.97, 0.98, 0.99, 1.0, 1.01, 1.02, 1.03)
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
        cap.clear()
        res = est.estimate(rgb, K, box)
        cands = list({id(c): c for c in cap}.values())
        e = lambda r: pose_errors(index, oid in sym, r.R, r.t, Rg, tg, K)
        row = dict(q=[sid, im, oid], d=d, base=dict(**e(res), inl=inl(res)), cands=[])
        t0 = time.perf_counter()
        for c in cands:
            cd = dict(**e(c), inl=inl(c), n=c.n_matches)
            if c.ok:
                cd["v"] = {str(s): v for s, v in score(est, rgb, K, box, c.R, c.t, scales=SC).items()}
            row["cands"].append(cd)
        if res.ok:
            row["base"]["v"] = {str(s): v for s, v in score(est, rgb, K, box, res.R, res.t, scales=SC).items()}
        row["s_verify"] = time.perf_counter() - t0
        rows.append(row)
        print(row["q"], "base %.3f" % (row["base"]["add"] / d),
              [("%.2f" % (c["add"] / d), c["inl"], "%.3f" % c["v"]["1.0"]["cc"] if "v" in c else "") for c in row["cands"]],
              "%.2fs" % row["s_verify"], flush=True)
    json.dump(rows, open(out, "w"))
json.dump(rows, open(out, "w"))
print("done", time.time() - t_all)
