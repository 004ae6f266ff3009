"""Small one-shot benchmarks from any objects, in the BOP layout of ``posematcher make-benchmark`` (for the demo,
the tests and quick experiments).  The demo renders its object (by default the HOPE milk scan; ``--object box`` is
:func:`posematcher.data.procedural.textured_box`, which the tests use) with :func:`make_synthetic_benchmark`.

``train`` = reference views on a Fibonacci sphere (black background, fixed light, centred), ``test`` = queries
with a uniformly random rotation, random size, position, light and background (procedural backgrounds only, so
nothing optional is needed), ``test_targets_bop19.json`` and a detections JSON of the visible boxes jittered by
``jitter`` of their size (named in ``dataset_info.json``).

Example:
    >>> obj = textured_box()                                                               # doctest: +SKIP
    >>> make_synthetic_benchmark([obj], "demo_data", n_refs=60, n_queries=10, size=(320, 240))   # doctest: +SKIP
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

import numpy as np

from ..data.bop import BopWriter, mask_bbox, write_detections, write_json
from ..data.geometry import fibonacci_sphere, look_at, random_rotation
from ..data.objects import ObjectModel
from ..data.procedural import textured_box
from ..data.generate import place_object

__all__ = ["textured_box", "make_synthetic_benchmark", "DETECTIONS_NAME"]

DETECTIONS_NAME = "detections_gt-jitter.json"


def make_synthetic_benchmark(objects: Sequence[ObjectModel], out: str | Path, *, n_refs: int = 60,
                             n_queries: int = 10, size: tuple[int, int] = (320, 240), K: np.ndarray | None = None,
                             ref_span_px: float | None = None, query_span_px: tuple[float, float] | None = None,
                             jitter: float = 0.05, seed: int = 0, backgrounds: bool = True,
                             obj_ids: Sequence[int] | None = None, progress: bool = False,
                             overwrite: bool = False) -> dict:
    """Writes a BOP one-shot benchmark of ``objects`` to ``out`` (see the module docstring); deterministic in
    ``seed``.  Spans default to 75 % of the image height for references and 40-75 % for queries.  Returns a
    summary (also in ``dataset_info.json``)."""
    from tqdm import tqdm

    from ..data.render import BackgroundSampler, Light, Renderer, random_light

    out = Path(out)
    if (out / "test").is_dir() and any((out / "test").iterdir()) and not overwrite:
        raise ValueError(f"out: {out} already holds a benchmark; pass overwrite=True to rewrite it")
    objects = list(objects)
    if not objects:
        raise ValueError("objects: expected at least one ObjectModel")
    ids = list(range(1, len(objects) + 1)) if obj_ids is None else [int(i) for i in obj_ids]
    W, H = int(size[0]), int(size[1])
    if K is None:
        f = 1.2 * W
        K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    ref_span = float(ref_span_px or 0.75 * H)
    q_span = tuple(query_span_px or (0.4 * H, 0.75 * H))
    renderer = Renderer(W, H)
    bg = BackgroundSampler(())
    t0 = time.perf_counter()
    train = BopWriter(out, "train", rgb_ext=".png", depth_scale=0.1)
    test = BopWriter(out, "test", rgb_ext=".png", depth_scale=0.1)
    targets, dets = [], []
    dirs = fibonacci_sphere(n_refs)
    bar = tqdm(total=len(objects) * (n_refs + n_queries), desc="render", unit="img", disable=not progress,
               dynamic_ncols=True)
    try:
        for obj, oid in zip(objects, ids):
            train.write_models([obj], [oid])
            for im_id, d in enumerate(dirs):
                R, _ = look_at(d, 1.0)
                t = place_object(obj.diameter, K, ref_span, (W, H), None, 0.5)
                r = renderer.render(obj, K, R, t, Light(), background=(0, 0, 0))
                train.add_frame(oid, im_id, r.rgb, r.depth, K, [(oid, R, t, r.mask)])
                bar.update(1)
            train.end_scene()
            rng = np.random.default_rng([seed, oid])
            for im_id in range(n_queries):
                R = random_rotation(rng)
                t = place_object(obj.diameter, K, rng.uniform(*q_span), (W, H), rng, 0.5)
                light = random_light(rng)
                back = bg.sample(rng, H, W) if backgrounds else (0, 0, 0)
                r = renderer.render(obj, K, R, t, light, back)
                test.add_frame(oid, im_id, r.rgb, r.depth, K, [(oid, R, t, r.mask)])
                targets.append({"im_id": im_id, "inst_count": 1, "obj_id": oid, "scene_id": oid})
                x, y, w, h = mask_bbox(r.mask)
                if w > 0:
                    x0, x1 = x + w * rng.uniform(-jitter, jitter), x + w + w * rng.uniform(-jitter, jitter)
                    y0, y1 = y + h * rng.uniform(-jitter, jitter), y + h + h * rng.uniform(-jitter, jitter)
                    x0, y0, x1, y1 = max(0.0, x0), max(0.0, y0), min(float(W), x1), min(float(H), y1)
                    dets.append({"scene_id": oid, "image_id": im_id, "category_id": oid, "score": 1.0,
                                 "bbox": [round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)],
                                 "time": 0.0})
                bar.update(1)
            test.end_scene()
    finally:
        bar.close()
        train.close()
        test.close()
        renderer.release()
    write_json(out / "test_targets_bop19.json", targets)
    write_detections(out / DETECTIONS_NAME, dets)
    summary = {"kind": "posematcher synthetic one-shot benchmark", "seed": seed,
               "objects": {str(i): o.name for o, i in zip(objects, ids)}, "refs_per_object": n_refs,
               "queries_per_object": n_queries, "size": [W, H], "detections": DETECTIONS_NAME, "bbox_jitter": jitter,
               "seconds": round(time.perf_counter() - t0, 1)}
    p = out / "dataset_info.json"
    import json

    cur = json.loads(p.read_text()) if p.is_file() else {}
    cur.update(summary)
    write_json(p, cur)
    return summary
