#!/usr/bin/env python
"""Recall of the estimator's retrieval stage (posematcher.eval.retrieval) on a BOP benchmark, for one or more
retrieval designs (EstimatorConfig changes as JSON, on top of the weights' settings), with the templates
``posematcher evaluate`` builds (and caches in ``--templates``).

From the repository root, with the package installed or ``PYTHONPATH=.`` (the checkout's package):

    PYTHONPATH=. python scripts/retrieval_recall.py data/val_bench40 --templates TPL_DIR --json OUT.json \
        --design grid='{"rotations": [0, 15, 30]}' --design one='{"rotations": [0]}' [--max-queries 40]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    import torch

    from posematcher.data.bop import BopDataset
    from posematcher.eval.evaluate import EvalConfig, template_for
    from posematcher.eval.retrieval import retrieval_recall
    from posematcher.ops.cpu import cpu_model_name
    from posematcher.pose import PoseEstimator, ReferenceViews
    from posematcher.pose.weights import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bop")
    ap.add_argument("--templates", required=True)
    ap.add_argument("--design", action="append", required=True, metavar="NAME=JSON")
    ap.add_argument("--max-queries", type=int, default=None, help="per object (the first ones)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    designs = {}
    for d in a.design:
        name, _, text = d.partition("=")
        designs[name] = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(text).items()}
    model, wid = load_model(None)
    tcfg = EvalConfig().template_config(model)
    test = BopDataset(a.bop, split="test")
    out = {"benchmark": Path(a.bop).name, "cpu": cpu_model_name(), "threads": a.threads, "weights_id": wid,
           "max_queries": a.max_queries, "designs": {}}
    per = {name: [] for name in designs}
    for oid in sorted({i.obj_id for i in test.instances()}):
        tpl = template_for(ReferenceViews.from_bop(a.bop, oid, "train"),
                           Path(a.templates) / f"obj_{oid:06d}.safetensors", tcfg, model, wid)
        insts = [i for i in test.instances() if i.obj_id == oid][:a.max_queries]
        qs = [(test.read_rgb(i.scene_id, i.im_id), i.K, list(i.bbox_visib), i.R) for i in insts]
        for name, ch in designs.items():
            r = retrieval_recall(PoseEstimator(tpl, model=model, **ch), qs)
            per[name].append(r)
            print(name, oid, {k: round(v, 3) for k, v in r.items() if isinstance(v, float)}, flush=True)
    for name, rs in per.items():
        n = sum(r["n"] for r in rs)
        agg = {k: sum(r[k] * r["n"] for r in rs) / n for k in ("top1_view", "top1_view_roll", "any_view",
                                                                "any_view_roll")}
        out["designs"][name] = {"settings": {k: list(v) if isinstance(v, tuple) else v for k, v in designs[name].items()},
                                **agg, "n": n, "median_seconds_per_object": [r["median_seconds"] for r in rs]}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    for name, d in out["designs"].items():
        print(f"{name}: " + ", ".join(f"{k} {d[k]:.3f}" for k in ("top1_view", "top1_view_roll", "any_view",
                                                                  "any_view_roll")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
