"""``posematcher demo``: the whole pipeline on a procedural object, offline, in a few minutes on two cores.

1. Renders a small one-shot benchmark of :func:`posematcher.eval.synthetic.textured_box` (a box with a different
   procedural "packaging" texture on each face; it needs no optional package): ``refs`` reference views on a
   sphere and ``queries`` query views with random rotation, light and background (``OUT/data``, BOP layout).
2. Builds the object's template from the references with the shipped weights (random initialisation with a
   notice when none ship), estimates each query's pose, prints its ADD error, and the ADD(-S)@0.1d rate.
3. Writes the visualisations (matches coloured by object coordinates; estimated vs ground-truth box and
   contour) to ``OUT/viz`` and the evaluation tables / plots to ``OUT/eval``.
4. Runs the SIFT baseline on the same queries for comparison (``sift=False`` skips it).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

__all__ = ["run_demo"]


def run_demo(out: str | Path = "posematcher_demo", *, weights: str | None = None, refs: int = 60, queries: int = 12,
             points: int = 4096, size: tuple[int, int] = (320, 240), seed: int = 0, use_kernels: bool = True,
             sift: bool = True, progress: bool = True, log: Callable[[str], None] = print) -> dict:
    """Runs the demo (module docstring); returns ``{"summary", "sift_summary", "viz_dir", "seconds"}``."""
    from .eval import EvalConfig, evaluate
    from .eval.synthetic import make_synthetic_benchmark, textured_box
    from .pose.weights import DEFAULT_WEIGHTS, resolve_weights

    if queries < 1 or refs < 2:
        raise ValueError(f"queries, refs: expected >= 1 query and >= 2 reference views, got {queries}, {refs}")
    t0 = time.perf_counter()
    out = Path(out)
    obj = textured_box()
    log(f"[1/3] rendering {refs} reference views + {queries} queries of {obj.name} "
        f"({obj.diameter:.0f} mm, procedural texture) at {size[0]}x{size[1]} -> {out / 'data'}")
    make_synthetic_benchmark([obj], out / "data", n_refs=refs, n_queries=queries, size=size, seed=seed,
                             progress=progress, overwrite=True)
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = resolve_weights(weights)
    if path is None and weights is None:
        log(f"note: {caught[0].message}" if caught else f"note: no weights at {DEFAULT_WEIGHTS}")
    w = "random" if path is None else str(path)
    log(f"[2/3] template ({points} points) + pose estimation of {queries} queries (weights: "
        f"{'random init' if path is None else path})")

    def show(rec: dict) -> None:
        d = rec["diameter"]
        if rec["R"] is None:
            log(f"  query {rec['im_id']:3d}: no pose ({rec['reason']})")
        else:
            ok = "ok " if rec["err_add"] < 0.1 * d else "   "
            log(f"  query {rec['im_id']:3d}: {ok} ADD {rec['err_add']:7.1f} mm = {rec['err_add'] / d:5.3f} d, "
                f"{rec['n_matches']} matches ({rec['n_inliers']} inliers), {1e3 * rec['time']:.0f} ms")

    viz = out / "viz"
    cfg = EvalConfig(method="posematcher", weights=w, use_kernels=use_kernels, template_points=points,
                     viz_dir=str(viz), viz_max=queries, seed=seed)
    summary = evaluate(out / "data", out / "eval", cfg, progress=progress, on_query=show)
    rate = summary["mean"]["add_s_01d"]
    log(f"posematcher: ADD(-S)@0.1d = {100 * rate:.1f} % of {summary['n_queries']} queries, "
        f"{1e3 * summary['seconds_per_query']:.0f} ms per query" +
        (" (random weights: ~0 is expected until trained weights ship)" if path is None else ""))
    sift_summary = None
    if sift:
        log("[3/3] SIFT baseline on the same queries")
        sift_summary = evaluate(out / "data", out / "eval_sift",
                                EvalConfig(method="sift", seed=seed, viz_dir=str(out / "viz_sift"), viz_max=3),
                                progress=False)
        log(f"sift: ADD(-S)@0.1d = {100 * sift_summary['mean']['add_s_01d']:.1f} %")
    secs = time.perf_counter() - t0
    log(f"visualisations: {viz}/ ({len(list(viz.glob('*.png')))} PNGs); tables and plots: {out / 'eval'}/ "
        f"(results.md, accuracy_curves.png); total {secs:.0f} s")
    return {"summary": summary, "sift_summary": sift_summary, "viz_dir": str(viz), "seconds": secs}
