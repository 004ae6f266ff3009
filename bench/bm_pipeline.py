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

``--shipped BOP_DIR`` times what a user runs instead: the shipped weights, the template ``posematcher evaluate``
builds with no flags, real rendered queries of one object of a benchmark with their visible boxes, and for each
pipeline (``default``: the settings recorded with the weights, what ``evaluate`` runs with no flags;
``rotation-grid``: the 3-query-rotation search it replaced; ``--set KEY=VALUE``: a ``custom`` one) the kernel and
pure-torch paths side by side, with the estimator's stages (``crop``, ``retrieval_pass1``, ``roll_refine``,
``model``, ``pnp``, ``refine``, ``total`` = what ``evaluate`` records as a query's ``time``) and the network's
(``backbone``, ``io_layers``, ``matcher``: wall time of those modules over every pass).  It prints the CPU, the
kernels' instruction-set level, where ``posematcher`` was imported from and the load average at the start and the
end (a quiet machine: about 0 at the start)::

    python bench/bm_pipeline.py --shipped data/hope_oneshot --obj-id 1 --threads 2 --queries 10 [--json FILE]
        [--templates DIR] [--pipelines default,rotation-grid] [--paths kernel,torch] [--set KEY=VALUE]
        [--pipeline NAME=JSON ...]

To time an installed wheel rather than the source tree, run a copy of ``bench/`` and ``tests/`` from outside the
tree with the wheel's interpreter (``posematcher`` is then imported from its site-packages; the output names it).
"""
from __future__ import annotations

import dataclasses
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


STAGES = ("crop", "backbone", "retrieval_pass1", "io_layers", "matcher", "roll_refine", "model", "pnp", "refine",
          "total")

# The pipelines compared side by side (EstimatorConfig changes on top of the weights' recorded settings):
# "default" is what `evaluate` runs with no flags; "rotation-grid" the search by 3 query rotations x the template's 8
# rolls (the default's settings, spelled out); "one-pass" one query rotation, a one-layer first pass and the roll
# taken from the pose (docs/pipeline.md, "Retrieval designs").
PIPELINES = {"default": {}, "rotation-grid": {"rotations": (0.0, 15.0, 30.0), "roll_refine": (), "first_pass_layers": 0},
             "one-pass": {"rotations": (0.0,), "roll_refine": (0.0,), "first_pass_layers": 1}}


def _shipped(bop: str, obj_id: int, threads: int, queries: int, templates: str | None, pipelines: dict,
             weights: str | None = None, paths: tuple[str, ...] = ("kernel", "torch")) -> list[dict]:
    """The shipped weights (or ``weights``) on the first ``queries`` test queries of object ``obj_id`` of a BOP
    benchmark, for each of ``pipelines`` (name -> EstimatorConfig changes) and each path (``kernel``: the C++
    kernels, ``torch``: the pure-torch references).  The template is the one ``posematcher evaluate`` uses with no
    flags (:func:`posematcher.eval.evaluate.template_for`: the weights' template settings), built once outside the
    timing (or loaded from ``templates``, the folder ``evaluate --templates`` writes); the boxes are the queries'
    visible boxes.  The estimator's own stage timings (what ``evaluate`` records per query: ``total`` is its
    ``time``) are reported beside the network's (``backbone``, ``io_layers``, ``matcher``: wall time of those
    modules over every pass)."""
    import statistics

    import numpy as np
    import torch

    from posematcher.data.bop import BopDataset
    from posematcher.eval.evaluate import EvalConfig, template_for
    from posematcher.pose import PoseEstimator, ReferenceViews
    from posematcher.pose.weights import load_model

    torch.set_num_threads(threads)
    model, wid = load_model(weights)
    tcfg = EvalConfig().template_config(model)
    tp = Path(templates) / f"obj_{obj_id:06d}.safetensors" if templates else None
    if tp is not None:
        tp.parent.mkdir(parents=True, exist_ok=True)
    tpl = template_for(ReferenceViews.from_bop(bop, obj_id, "train"), tp, tcfg, model, wid)
    test = BopDataset(bop, split="test")
    insts = [i for i in test.instances() if i.obj_id == obj_id][:queries]
    data = [(test.read_rgb(i.scene_id, i.im_id), i.K, list(i.bbox_visib)) for i in insts]
    clock = _StageClock(model)
    out = []
    for name, settings in pipelines.items():
        poses = {}
        for path in paths:
            use = path == "kernel"
            model.use_kernels = use
            est = PoseEstimator(tpl, model=model, use_kernels=use, **settings)
            est.estimate(*data[0])                        # warm-up (also builds the template's object cache)
            clock.take()
            rows, res = [], []
            for q in data:
                r = est.estimate(*q)
                res.append(r)
                rows.append({**r.timings, **clock.take()})
            med = {k: statistics.median(r.get(k, 0.0) for r in rows) for k in STAGES}
            poses[path] = res
            c = est.config
            print(f"| {name} | {path} | {threads} | {len(c.rotations)} | {','.join(f'{x:g}' for x in c.roll_refine) or 'off'} | "
                  + " | ".join(f"{med[k]:.1f}" for k in STAGES) + " |", flush=True)
            out.append({"pipeline": name, "path": path, "weights_id": wid, "threads": threads,
                        "points": tpl.num_points, "template_rotations": list(tpl.rotations),
                        "settings": {k: (list(v) if isinstance(v, tuple) else v)
                                     for k, v in dataclasses.asdict(c).items()},
                        "settings_changed": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
                        "queries": len(rows), "median_ms": med})
        if len(poses) == 2:                               # the two paths' poses, query for query
            a, b = poses["kernel"], poses["torch"]
            same = sum(int(x.ok == y.ok and (not x.ok or (np.abs(x.R - y.R).max() < 1e-3 and
                                                           np.abs(x.t - y.t).max() < 0.1)))
                       for x, y in zip(a, b))
            out[-1]["same_poses_as_kernel"] = out[-2]["same_poses_as_kernel"] = f"{same}/{len(a)}"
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
    ap.add_argument("--weights", default=None, metavar="FILE",
                    help="--shipped: time this weights file instead of the default one (e.g. an earlier default)")
    ap.add_argument("--pipelines", default="default,one-pass",
                    help=f"--shipped: the pipelines side by side, of {sorted(PIPELINES)} (comma-separated)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="--shipped: one more pipeline, 'custom': the default with these estimator settings changed")
    ap.add_argument("--pipeline", action="append", default=[], metavar="NAME=JSON",
                    help="--shipped: one more pipeline NAME, the default with the EstimatorConfig changes of JSON "
                         "(e.g. 'one-pass={\"rotations\": [0], \"roll_refine\": [0]}')")
    ap.add_argument("--paths", default="kernel,torch", help="--shipped: kernel, torch or both")
    a = ap.parse_args()
    if a.shipped:
        import os

        import posematcher
        from posematcher.ops import CORE_ISA
        from posematcher.ops.cpu import cpu_model_name, simd_level

        bad = [n for n in a.pipelines.split(",") if n and n not in PIPELINES]
        if bad:
            raise SystemExit(f"--pipelines: unknown {bad} (expected some of {sorted(PIPELINES)})")
        pipes = {n: PIPELINES[n] for n in a.pipelines.split(",") if n}
        if a.set:
            pipes["custom"] = dict(_setting(t) for t in a.set)
        for text in a.pipeline:
            import json

            name, _, js = text.partition("=")
            pipes[name] = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(js).items()}
        load = os.getloadavg()[0]
        print(f"CPU {cpu_model_name()} ({simd_level()}), kernels {CORE_ISA} from {Path(posematcher.__file__).parent}, "
              f"load average at the start {load:.2f}")
        print("| pipeline | path | threads | query rotations | roll refine | " + " | ".join(STAGES) + " |\n"
              "|---|---|---:|---:|---|" + "---:|" * len(STAGES))
        rows = [r for t in (int(x) for x in a.threads.split(","))
                for r in _shipped(a.shipped, a.obj_id, t, a.queries, a.templates, pipes, a.weights,
                                  tuple(a.paths.split(",")))]
        load_end = os.getloadavg()[0]
        if a.json:
            import json

            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps({
                "bench": "bm_pipeline --shipped", "cpu": cpu_model_name(), "simd": simd_level(),
                "kernels_isa": CORE_ISA, "posematcher": str(Path(posematcher.__file__).parent),
                "load_average_at_start": round(load, 2), "load_average_at_end": round(load_end, 2),
                "benchmark": Path(a.shipped).name, "obj_id": a.obj_id, "weights": a.weights or "default",
                "rows": rows}, indent=1) + "\n")
        raise SystemExit(0)
    print("| path | precision | threads | points | crop | model | pnp | refine | total |\n"
          "|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for t in (int(x) for x in a.threads.split(",")):
        _stages(a.points, t, a.repeats, a.precision.split(","))
