#!/usr/bin/env python
"""How many ground-truth matches survive each pruning step at inference settings (the estimator's template,
crop and network; no ground-truth protection), on the queries of a BOP benchmark with depth.

For each query (ground-truth visible box, query rotation 0), the ground truth of the query crop against the
template points (`posematcher.data.three_view.query_ground_truth`: the nearest visible template point of each
coarse cell, 4 px) gives the matchable template points.  With rotated copies in the template every 3D point is
there once per roll, and the features match only near the query's own roll, so the matchable set is taken among
the *aligned* copies: the points of template views whose roll about the optical axis is within half a roll step
of the query camera's (``R_q R_v^T``'s angle about z).  Three protocols, each giving the fraction of the matchable
points still kept after each pruning and the fraction of matchable cells whose match the network returns:

- ``whole``: one pass over the whole template (every point of every copy), as the paper's single pass;
- ``first_pass``: the estimator's first pass (its strided ``first_pass_points`` subset), plus where the view
  retrieval of that pass lands: ``roll_right`` (the roll the retrieval ranks first is an aligned one),
  ``retrieved_deg`` (median over queries of the rotation between the query camera and the nearest of the
  ``retrieval_views`` views it picks for that roll) beside ``nearest_deg`` (the same for the nearest view of the
  whole template: the best the retrieval could do);
- ``second_pass``: the pass over the points of those retrieved views.

From the repository root, with the package installed or ``PYTHONPATH=.`` (the checkout's package):

    PYTHONPATH=. python scripts/pruning_recall.py --bop data/val_bench --out docs/results/pruning_recall_xfpd.json \
        [--weights W] [--max-queries 5] [--templates DIR]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _roll_residual_deg(Rq, view_R):
    """[V] degrees: the roll about the optical axis of ``Rq view_R[v]^T`` (in (-180, 180])."""
    import numpy as np

    Rrel = np.einsum("ij,vkj->vik", Rq, view_R)
    return np.degrees(np.arctan2(Rrel[:, 1, 0], Rrel[:, 0, 0]))


def _recall(pred, gm, pos, point_idx=None):
    """(kept fraction of ``pos`` after each pruning, fraction of matchable cells matched right) of one forward;
    ``point_idx``: the template indices of the points the forward ran on (None: the whole template)."""
    import numpy as np

    def tpl(i):
        return i if point_idx is None else point_idx[i]

    steps = [tpl(p[0].numpy()) for p in pred["prune_idx"]]
    kept = [float(np.isin(pos, s).mean()) for s in steps]
    mi, mo = pred["match_idx_i"].numpy(), tpl(pred["match_idx_o"].numpy())
    found = float((gm[mi] == mo).sum()) / float(max((gm >= 0).sum(), 1))
    return kept, found


def main(argv=None) -> int:
    import numpy as np
    import torch

    from posematcher.data.bop import BopDataset
    from posematcher.data.geometry import pairwise_rotation_angles_deg
    from posematcher.data.three_view import query_ground_truth
    from posematcher.eval.evaluate import cached_template
    from posematcher.pose import PoseEstimator, zoom_crop
    from posematcher.pose.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bop", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--max-queries", type=int, default=5)
    ap.add_argument("--templates", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-whole", action="store_true", help="skip the whole-template pass (the slowest)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, wid = load_model(a.weights)
    test, ref = BopDataset(a.bop, split="test"), BopDataset(a.bop, split="train")
    names = ("whole", "first_pass", "second_pass")
    acc: dict[str, dict[str, list]] = {n: {"kept": [], "found": []} for n in names}
    acc["first_pass"].update(roll_right=[], retrieved_deg=[], nearest_deg=[])
    per_obj = {}
    tpl = est = None
    for oid in ref.obj_ids:
        tpl = cached_template(a.templates, ref, oid, model, wid)
        est = PoseEstimator(tpl, model=model)
        cfg = est.config
        S, pad, n_roll = cfg.crop_size, cfg.crop_pad, len(tpl.rotations)
        step = 360.0 / n_roll
        P = tpl.pts3d.double().numpy()
        vidx = tpl.view_idx.numpy()
        view_R = tpl.view_R.double().numpy()
        obj = tpl.to_batch()                     # the template as the network's input (the estimator's own)
        cache = {}
        if not a.no_whole:                       # the whole-template pass: its object side encoded once
            with torch.inference_mode():
                cache = {"obj_cache": model.encode_object(obj)}
        insts = [i for i in test.instances() if i.obj_id == oid][: a.max_queries]
        obj_acc = {n: {"kept": [], "found": []} for n in names}
        for inst in insts:
            rgb = test.read_rgb(inst.scene_id, inst.im_id)
            depth = test.read_depth(inst.scene_id, inst.im_id)
            mask = test.read_mask(inst.scene_id, inst.im_id, inst.gt_idx)
            crop, Kc, A = zoom_crop(rgb, inst.K, inst.bbox_visib, S, pad)
            aligned_view = np.abs(_roll_residual_deg(inst.R, view_R)) <= step / 2 + 1e-6
            aligned = aligned_view[vidx]

            def gt(valid):
                return query_ground_truth(P, valid, inst.R, inst.t, inst.K, A, depth, mask, (S, S), 8, 4.0,
                                          max(1.0, 0.01 * test.diameter(oid)))["gt_match"]

            gm = gt(aligned)
            pos = np.unique(gm[gm >= 0])
            if len(pos) == 0:
                continue
            x = torch.from_numpy(crop).permute(2, 0, 1)[None].float().div_(255.0)
            rows = {}
            if not a.no_whole:
                with torch.inference_mode():
                    pred = model({"image": x, **obj, **cache})
                rows["whole"] = _recall(pred, gm, pos)
            pred1 = est._first_pass(crop)          # the one private call: PoseEstimator has no public first pass
            sub = pred1.get("point_idx")
            sub = np.arange(len(P)) if sub is None else sub.numpy()
            in_sub = np.zeros(len(P), bool)
            in_sub[sub] = True
            gm1 = gt(aligned & in_sub)
            pos1 = np.unique(gm1[gm1 >= 0])
            if len(pos1):
                rows["first_pass"] = _recall(pred1, gm1, pos1, sub)
            scores = est.view_scores(pred1)
            best = max(est.roll_scores(scores, cfg.retrieval_views), key=lambda c: c[0])[1]
            sel = est.retrieve_points(pred1, cfg.retrieval_views, best).numpy()   # the second pass's points
            top = np.unique(vidx[sel])                                           # and their views
            acc["first_pass"]["roll_right"].append(float(aligned_view[top].any()))
            ang = pairwise_rotation_angles_deg(inst.R[None], view_R)[0]
            acc["first_pass"]["retrieved_deg"].append(float(ang[top].min()))
            acc["first_pass"]["nearest_deg"].append(float(ang.min()))
            in_sel = np.zeros(len(P), bool)
            in_sel[sel] = True
            gm2 = gt(aligned & in_sel)
            pos2 = np.unique(gm2[gm2 >= 0])
            if len(pos2):
                data = {"image": x, **{k: v[:, torch.from_numpy(sel)] for k, v in obj.items()}}
                with torch.inference_mode():
                    pred2 = model(data)
                rows["second_pass"] = _recall(pred2, gm2, pos2, sel)
            for n, (kept, found) in rows.items():
                for d in (acc[n], obj_acc[n]):
                    d["kept"].append(kept)
                    d["found"].append(found)
        per_obj[str(oid)] = {n: {"queries": len(d["kept"]),
                                 "kept_after_pruning": np.mean(d["kept"], 0).round(4).tolist() if d["kept"] else [],
                                 "gt_cells_matched": round(float(np.mean(d["found"])), 4) if d["found"] else None}
                             for n, d in obj_acc.items()}
        print(oid, json.dumps(per_obj[str(oid)]), flush=True)

    def summary(d):
        out = {"queries": len(d["kept"]),
               "kept_after_pruning": np.mean(d["kept"], 0).round(4).tolist() if d["kept"] else [],
               "gt_cells_matched": round(float(np.mean(d["found"])), 4) if d["found"] else None}
        for k, f in (("roll_right", np.mean), ("retrieved_deg", np.median), ("nearest_deg", np.median)):
            if k in d:
                out[k] = round(float(f(d[k])), 4) if d[k] else None
        return out

    cfg = est.config
    out = {"bop": str(Path(a.bop).name), "weights_id": wid, "crop_size": cfg.crop_size,
           "template_points": int(tpl.num_points), "template_rotations": [float(r) for r in tpl.rotations],
           "first_pass_points": cfg.first_pass_points, "retrieval_views": cfg.retrieval_views,
           "prune_keep": list(model.config.transformer.prune_keep), "threshold": model.config.coarse.threshold,
           "matchable": "aligned copies (roll within half a step of the query's)",
           **{n: summary(acc[n]) for n in names if acc[n]["kept"] or n != "whole"}, "per_object": per_obj}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "per_object"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
