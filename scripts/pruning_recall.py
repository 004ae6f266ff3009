#!/usr/bin/env python
"""How many ground-truth matches survive each pruning step at inference settings (the estimator's template,
crop and network; no ground-truth protection), on the queries of a BOP benchmark with depth.

For each query (ground-truth visible box, rotation 0: the network's own view), the ground truth of the query
crop against the template points (`posematcher.data.three_view.query_ground_truth`: the nearest visible template
point of each coarse cell, 4 px) gives the set of matchable template points; we count the fraction still kept
after each pruning and the fraction of matchable cells whose match the network returns.

    python scripts/pruning_recall.py --bop data/val_bench --out docs/results/pruning_recall.json \
        [--weights W] [--max-queries 5] [--templates DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    import numpy as np
    import torch

    from posematcher.data.bop import BopDataset
    from posematcher.data.three_view import query_ground_truth
    from posematcher.pose import PoseEstimator, ReferenceViews, Template, build_template, zoom_crop
    from posematcher.pose.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bop", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--max-queries", type=int, default=5)
    ap.add_argument("--templates", default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, wid = load_model(a.weights)
    test, ref = BopDataset(a.bop, split="test"), BopDataset(a.bop, split="train")
    per_obj = {}
    kept_all: list[list[float]] = []
    found_all: list[float] = []
    for oid in ref.obj_ids:
        tp = Path(a.templates) / f"obj_{oid:06d}.safetensors" if a.templates else None
        tpl = Template.load(tp) if tp is not None and tp.is_file() else None
        if tpl is None or tpl.weights_id != wid:
            tpl = build_template(ReferenceViews.from_bop(ref, oid, "train"), model=model, weights_id=wid)
        est = PoseEstimator(tpl, model=model)
        S, pad = est.config.crop_size, est.config.crop_pad
        P = tpl.pts3d.double().numpy()
        insts = [i for i in test.instances() if i.obj_id == oid][: a.max_queries]
        kept_o, found_o = [], []
        for inst in insts:
            rgb = test.read_rgb(inst.scene_id, inst.im_id)
            depth = test.read_depth(inst.scene_id, inst.im_id)
            mask = test.read_mask(inst.scene_id, inst.im_id, inst.gt_idx)
            K = inst.K
            crop, Kc, A = zoom_crop(rgb, K, inst.bbox_visib, S, pad)
            gt = query_ground_truth(P, np.ones(len(P), bool), inst.R, inst.t, K, A, depth, mask, (S, S), 8, 4.0,
                                    max(1.0, 0.01 * test.diameter(oid)))
            gm = gt["gt_match"]
            pos = np.unique(gm[gm >= 0])
            if len(pos) == 0:
                continue
            x = torch.from_numpy(crop).permute(2, 0, 1)[None].float().div_(255.0)
            with torch.inference_mode():
                pred = model({"image": x, **est._obj, **est._object_cache()})
            steps = [p[0].numpy() for p in pred["prune_idx"]] + [pred["kept_idx"][0].numpy()]
            kept_o.append([float(np.isin(pos, s).mean()) for s in steps[:-1]])
            mi, mo = pred["match_idx_i"].numpy(), pred["match_idx_o"].numpy()
            ok = gm[mi] == mo
            found_o.append(float(ok.sum()) / float((gm >= 0).sum()))
        if kept_o:
            per_obj[str(oid)] = {"queries": len(kept_o), "kept_after_pruning": np.mean(kept_o, 0).round(4).tolist(),
                                 "gt_cells_matched": round(float(np.mean(found_o)), 4)}
            kept_all += kept_o
            found_all += found_o
        print(oid, per_obj.get(str(oid)), flush=True)
    out = {"bop": str(Path(a.bop).name), "weights_id": wid, "crop_size": S, "template_points": int(tpl.num_points),
           "prune_keep": list(model.config.transformer.prune_keep), "queries": len(kept_all),
           "kept_after_pruning": np.mean(kept_all, 0).round(4).tolist() if kept_all else [],
           "gt_cells_matched": round(float(np.mean(found_all)), 4) if found_all else None, "per_object": per_obj}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k != "per_object"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
