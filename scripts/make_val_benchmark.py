#!/usr/bin/env python
"""A one-shot benchmark of a training run's *validation* objects (held out of its training set), with the HOPE
benchmark's camera, image size, spans and view counts: for choosing inference settings (template size, view
retrieval, match threshold) without looking at the HOPE test objects.

From the repository root, with the package installed or ``PYTHONPATH=.`` (the checkout's package):

    PYTHONPATH=. python scripts/make_val_benchmark.py --objects "ycb,pybullet,random_urdfs/0*" --train-data CACHE \
        --out data/val_bench [--queries 10] [--refs 200] [--seed 0] [--val-fraction 0.05] [--plain]

``--objects`` must be the spec the training cache was rendered from (obj_id k = the k-th object of the spec) and
``--seed`` / ``--val-fraction`` the run's (``posematcher.train.build.split_objects``).  Without ``--train-data`` the
obj_ids are the ones ``posematcher render --objects SPEC`` gives (the k-th object of the spec, those that load), so
the validation objects are found without the training cache.  Untextured meshes get the
library's procedural texture, so their look may differ from the training renders: these objects are unseen either
way.  ``--plain`` gives every procedurally textured object a texture-poor plain colour with a few marks
(:func:`posematcher.data.textures.plain_texture`) instead: the texture-poor validation benchmark, reported apart.
"""
from __future__ import annotations

import argparse


def main(argv=None) -> int:
    from posematcher.data.bop import BopDataset
    from posematcher.data.generate import BENCH_K, BENCH_SIZE, make_benchmark
    from posematcher.data.objects import load_object, select
    from posematcher.train.build import split_objects

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", required=True)
    ap.add_argument("--train-data", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--refs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-fraction", type=float, default=0.05)
    ap.add_argument("--plain", action="store_true", help="texture-poor objects: plain colours with a few marks")
    a = ap.parse_args(argv)
    refs = select(a.objects)
    if a.train_data is not None:
        ids = BopDataset(a.train_data, split="train_pbr").obj_ids
    else:
        ids = []
        for k, ref in enumerate(refs):              # as data.generate.render_training_set numbers (and skips) them
            try:
                load_object(ref)
            except (ValueError, FileNotFoundError):
                continue
            ids.append(k + 1)
    _, val_ids = split_objects(ids, a.val_fraction, a.seed)
    objs = [load_object(refs[i - 1]) for i in val_ids]
    if a.plain:
        import dataclasses

        import numpy as np

        from posematcher.data.textures import plain_texture

        objs = [dataclasses.replace(o, texture=plain_texture(np.random.default_rng([a.seed, i, 3]), 256))
                if o.texture_mode == "triplanar" else o for i, o in zip(val_ids, objs)]
        print("plain textures on", sum(o.texture_mode == "triplanar" for o in objs), "of", len(objs), "objects")
    print("validation objects:", ", ".join(f"{i}={o.name}" for i, o in zip(val_ids, objs)))
    s = make_benchmark(objs, a.out, n_refs=a.refs, n_queries=a.queries, size=BENCH_SIZE, K=BENCH_K,
                       ref_span_px=240.0, query_span_px=(80.0, 240.0), jitter=0.1, seed=2024, obj_ids=val_ids,
                       overwrite=True)
    print(s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
