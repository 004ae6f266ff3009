"""Query-to-pose latency of :class:`posematcher.PoseEstimator.estimate`: box zoom-in crop to 256x256, the network
against a 16384-point template (cpu_small; pruned 16k -> 8k -> 4k), coarse matches, EPnP RANSAC + LM, 3D
refinement.  kernel = ``use_kernels=True`` (the C++ kernels where built), reference = ``use_kernels=False``
(pure torch), same seeded random weights; the outputs compared are the match count and the pose.

The bench uses seeded random weights (independent of the shipped file), so the coarse threshold is 0 (every
mutual nearest neighbour is a match, as bm_model) and the template is random features on a 100 mm box: PnP
sees random matches, finds no consensus and runs all its RANSAC iterations (the worst case for the PnP stage); a
fixed pose then stands in for the PnP result so that the 3D refinement runs, as it would after a successful PnP
with trained weights.

The template's query-independent network work (EstimatorConfig.cache_object, on by default) is computed once,
at the first (warm-up) estimate, as a deployed estimator would.

Quick: 4096 points (to keep the quick table short); full: 16384 points.  Per-stage medians (crop, model, pnp,
refine, total) are printed by running this file directly (``--precision fp32,bf16`` adds the opt-in bf16 rows)::

    python bench/bm_pipeline.py [--points 16384] [--threads 1,2] [--repeats 5] [--precision fp32]

``--shipped BOP_DIR`` times the shipped weights instead, with the estimator's default settings (those recorded
with the weights, rotation hypotheses included; ``--set KEY=VALUE`` changes one for a comparison row) on real
rendered queries of one object of a benchmark, kernel and pure-torch paths, with the network's stages
(``backbone``, ``io_layers``, ``matcher``: wall time of those modules, summed over the hypotheses and passes) beside
the estimator's own (``crop``, ``retrieval_pass1``, ``model``, ``pnp``, ``refine``, ``total``)::

    python bench/bm_pipeline.py --shipped data/hope_oneshot --obj-id 1 --threads 2 --queries 10 [--json FILE]
        [--weights posematcher/weights/cpu_small.safetensors]        # another weights file, for comparison
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _harness import Case  # noqa: E402

CROP = 256


def _setup(points: int, use_kernels: bool, **config):
    import numpy as np
    import torch

    from posematcher.model.config import PoseMatcherConfig
    from posematcher.pose import PoseEstimator, Template

    cfg = PoseMatcherConfig.preset("cpu_small")
    g = torch.Generator().manual_seed(1)
    cc, cf = cfg.backbone.coarse_dim, cfg.backbone.fine_dim
    tpl = Template(torch.randn(points, cc, generator=g), torch.randn(points, cf, generator=g),
                   (torch.rand(points, 3, generator=g) - 0.5) * 100, torch.rand(points, 2, generator=g) * CROP,
                   torch.zeros(points, dtype=torch.int64), torch.eye(3)[None], torch.tensor([[0.0, 0.0, 600.0]]),
                   torch.eye(3)[None], {"obj_id": 1, "weights_id": "random:cpu_small:0",
                                        "model_config": cfg.to_dict()})
    from posematcher.pose import estimator as E
    from posematcher.pose.pnp import PnPResult, solve_pnp

    def pnp_or_fixed(kp, *a, **k):          # the real PnP (timed), then a stand-in pose if it finds none
        r = solve_pnp(kp, *a, **k)
        return r if r.ok else PnPResult(np.eye(3), np.array([0.0, 0.0, 600.0]), np.ones(len(kp), bool))

    E.solve_pnp = pnp_or_fixed
    est = PoseEstimator(tpl, weights="random", use_kernels=use_kernels, overrides={"coarse": {"threshold": 0.0}},
                        crop_size=CROP, **config)
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    K = np.array([[572.4, 0.0, 325.3], [0.0, 572.4, 242.0], [0.0, 0.0, 1.0]])
    bbox = [220.0, 140.0, 200.0, 200.0]
    return est, image, K, bbox


def _make(points: int):
    def make():
        import numpy as np

        kern, image, K, bbox = _setup(points, True)
        ref, _, _, _ = _setup(points, False)

        def run(est):
            def fn():
                r = est.estimate(image, K, bbox)
                pose = np.zeros(12) if r.R is None else np.concatenate([np.ravel(r.R), np.asarray(r.t) / 100.0])
                return np.concatenate([[float(r.n_matches)], pose])
            return fn

        return run(kern), run(ref)
    return make


def cases(quick: bool) -> list[Case]:
    pts = [4096] if quick else [16384]
    return [Case(op="pipeline", name=f"estimate_cpu_small_{CROP}_m{p // 1024}k", make=_make(p), tol=1e-3,
                 repeats=5, extra={"points": p, "crop": CROP}) for p in pts]


def _stages(points: int, threads: int, repeats: int, precisions: list[str]) -> None:
    import statistics

    import torch

    torch.set_num_threads(threads)
    for prec in precisions:
        for use in (True, False):
            est, image, K, bbox = _setup(points, use, precision=prec)
            est.estimate(image, K, bbox)                  # warm-up (also builds the template's object cache)
            rows = [est.estimate(image, K, bbox).timings for _ in range(repeats)]
            med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
            print(f"| {'kernel' if use else 'torch'} | {prec} | {threads} | {points} | "
                  + " | ".join(f"{med[k]:.1f}" for k in ("crop", "model", "pnp", "refine", "total")) + " |",
                  flush=True)


class _StageClock:
    """Wall time of the network's parts during the estimates (ms, summed): ``backbone``, ``io_layers`` (the IO-Layers,
    the first one's cached object side included), ``matcher`` (dual-softmax matching and the pruning scores), by
    wrapping those modules' calls on this model instance; the rest of ``model`` (position encodings, top-k pruning,
    gathers) is ``model - backbone - io_layers - matcher``."""

    def __init__(self, model):
        import time

        self.ms = {"backbone": 0.0, "io_layers": 0.0, "matcher": 0.0}

        def wrap(obj, name, key):
            f = getattr(obj, name)

            def timed(*a, **k):
                t0 = time.perf_counter()
                try:
                    return f(*a, **k)
                finally:
                    self.ms[key] += (time.perf_counter() - t0) * 1e3

            setattr(obj, name, timed)

        wrap(model.backbone, "forward", "backbone")
        for layer in model.layers:
            wrap(layer, "forward", "io_layers")
            if hasattr(layer, "forward_prepared"):
                wrap(layer, "forward_prepared", "io_layers")
        wrap(model.coarse_matcher, "forward", "matcher")
        wrap(model.coarse_matcher, "obj_score", "matcher")

    def take(self) -> dict:
        out, self.ms = self.ms, dict.fromkeys(self.ms, 0.0)
        return out


STAGES = ("crop", "backbone", "io_layers", "matcher", "retrieval_pass1", "model", "pnp", "refine", "total")


def _shipped(bop: str, obj_id: int, threads: int, queries: int, templates: str | None, settings: dict,
             template_rotations: tuple[float, ...] | None = None, weights: str | None = None) -> list[dict]:
    """The shipped weights with the estimator's defaults (the settings recorded with the weights, rotation
    hypotheses included; ``settings`` changes some) on the first ``queries`` test queries of object ``obj_id`` of
    a BOP benchmark (e.g. the HOPE one-shot set); the template (rotated copies: ``template_rotations``, None =
    the weights' setting) is built once (or loaded from ``templates``) outside the timing.  ``weights``: another
    weights file than the shipped default (its own recorded settings apply)."""
    import statistics

    import torch

    from posematcher.data.bop import BopDataset
    from posematcher.pose import PoseEstimator, ReferenceViews, Template, build_template
    from posematcher.pose.weights import inference_settings, load_model

    torch.set_num_threads(threads)
    model, wid = load_model(weights)
    rots = [float(a) for a in (template_rotations or inference_settings(model)["template_rotations"])]
    tp = Path(templates) / f"obj_{obj_id:06d}.safetensors" if templates else None
    tpl = Template.load(tp) if tp is not None and tp.is_file() else None
    if tpl is None or tpl.weights_id != wid or list(tpl.rotations) != rots:
        tpl = build_template(ReferenceViews.from_bop(bop, obj_id, "train"), model=model, weights_id=wid,
                             rotations=rots)
        if tp is not None:
            tp.parent.mkdir(parents=True, exist_ok=True)
            tpl.save(tp)
    test = BopDataset(bop, split="test")
    insts = [i for i in test.instances() if i.obj_id == obj_id][:queries]
    clock = _StageClock(model)
    out = []
    for use in (True, False):
        model.use_kernels = use
        est = PoseEstimator(tpl, model=model, use_kernels=use, **settings)
        data = [(test.read_rgb(i.scene_id, i.im_id), i.K, list(i.bbox_visib)) for i in insts]
        est.estimate(*data[0])                            # warm-up (also builds the template's object cache)
        clock.take()
        rows = []
        for q in data:
            r = est.estimate(*q)
            rows.append({**r.timings, **clock.take()})
        med = {k: statistics.median(r.get(k, 0.0) for r in rows) for k in STAGES}
        c = est.config
        print(f"| {'kernel' if use else 'torch'} | {threads} | {tpl.num_points} | {c.first_pass_points or tpl.num_points} | "
              f"{len(c.rotations)}/{c.rotation_candidates or len(c.rotations)} | {c.retrieval_views} | "
              + " | ".join(f"{med[k]:.1f}" for k in STAGES) + " |", flush=True)
        out.append({"path": "kernel" if use else "torch", "weights_id": wid, "threads": threads,
                    "points": tpl.num_points, "template_rotations": rots, "first_pass_points": c.first_pass_points, "crop_size": c.crop_size,
                    "rotations": list(c.rotations), "rotation_candidates": c.rotation_candidates,
                    "retrieval_views": c.retrieval_views, "depth_calibration": c.depth_calibration,
                    "settings_changed": settings, "queries": len(rows),
                    "median_ms": med})
    return out


def _setting(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of an EstimatorConfig field, typed like the field's default (a tuple: comma-separated floats)."""
    import dataclasses

    from posematcher.pose import EstimatorConfig

    k, v = text.split("=", 1)
    default = {f.name: f.default for f in dataclasses.fields(EstimatorConfig)}
    if k not in default:
        raise SystemExit(f"--set {k}: not an EstimatorConfig field (expected one of {sorted(default)})")
    d = default[k]
    if isinstance(d, tuple):
        return k, tuple(float(x) for x in v.split(","))
    if isinstance(d, bool):
        return k, v.lower() in ("1", "true", "yes")
    return k, type(d)(v)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="per-stage latency of PoseEstimator.estimate (milliseconds, median)")
    ap.add_argument("--points", type=int, default=16384)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--precision", default="fp32", help="EstimatorConfig.precision values, e.g. fp32,bf16")
    ap.add_argument("--shipped", metavar="BOP_DIR", default=None,
                    help="time the shipped weights with the default settings on real queries of this benchmark "
                         "(e.g. posematcher make-benchmark hope) instead of random weights")
    ap.add_argument("--obj-id", type=int, default=1)
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--templates", default=None, help="template cache folder (--shipped)")
    ap.add_argument("--json", default=None, metavar="FILE", help="--shipped: also write the rows and the CPU here")
    ap.add_argument("--template-rotations", default=None, metavar="DEG,DEG,...",
                    help="--shipped: rotated copies of the reference crops in the template (default: the weights')")
    ap.add_argument("--weights", default=None, metavar="FILE",
                    help="--shipped: time this weights file instead of the default one (e.g. an earlier default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="--shipped: an estimator setting other than the weights' (e.g. first_pass_points=8192)")
    a = ap.parse_args()
    if a.shipped:
        import os

        settings = dict(_setting(t) for t in a.set)
        load = os.getloadavg()[0]
        print("| path | threads | points | pass-1 points | rotations/candidates | retrieval | "
              + " | ".join(STAGES) + " |\n|---|---:|---:|---:|---|---:|" + "---:|" * len(STAGES))
        rows = [r for t in (int(x) for x in a.threads.split(","))
                for r in _shipped(a.shipped, a.obj_id, t, a.queries, a.templates, settings,
                                  tuple(float(x) for x in a.template_rotations.split(","))
                                  if a.template_rotations else None, a.weights)]
        if a.json:
            import json

            from posematcher.ops.cpu import cpu_model_name, simd_level

            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps({"bench": "bm_pipeline --shipped", "cpu": cpu_model_name(),
                                                "simd": simd_level(), "load_average_at_start": round(load, 2),
                                                "benchmark": Path(a.shipped).name, "obj_id": a.obj_id,
                                                "weights": a.weights or "default",
                                                "rows": rows}, indent=1) + "\n")
        raise SystemExit(0)
    print("| path | precision | threads | points | crop | model | pnp | refine | total |\n"
          "|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for t in (int(x) for x in a.threads.split(",")):
        _stages(a.points, t, a.repeats, a.precision.split(","))
