"""Pose metrics: the core's exact ADD-S (one KD-tree per call over the model, all poses against it) vs the BOP
loop (``adds_ref``: a scipy cKDTree per pose), and ADD vs its NumPy loop (``add_ref``).

Inputs: ``tests.factories.pose_inputs`` (a ~100 mm Gaussian blob of model points, estimates within 10 deg /
10 mm of the ground truth).  The kernel call includes building the index (the functional ``adds``).
Full: 1000 poses x 1k / 5k / 20k points for ADD-S, the speed issue's two pose distributions at 1000 x 5k (near:
~6 degrees / 5 mm off; random: any rotation, 50 mm per axis), 1000 x 5k for ADD.  Quick (``run_all --quick``): ADD-S at
1k and 5k points on 100 poses -- the same inputs for the kernel and the reference; the 1000-pose reference
alone would take ~4 s a call at 5k points, x 6 calls x 2 thread counts.
"""
from __future__ import annotations

from _harness import Case


def _adds(K: int, P: int):
    def make():
        from posematcher.ops.metrics import adds, adds_ref
        from tests.factories import pose_inputs

        args = pose_inputs(K, P, seed=0)
        return (lambda: adds(*args, backend="core")), (lambda: adds_ref(*args))

    return make


def _adds_dist(K: int, P: int, dist: str):
    """The speed issue's two pose distributions: ``near`` (estimates ~6 degrees / 5 mm from the truth, as in an
    evaluation of a working estimator) and ``random`` (any rotation, translations 50 mm apart per axis)."""
    def make():
        import numpy as np

        from posematcher.ops.metrics import adds, adds_ref
        from tests.factories import pose_inputs, random_rotations

        pts, Re, te, Rg, tg = pose_inputs(K, P, seed=0, noise_deg=6.0, noise_mm=5.0)
        if dist == "random":
            Re = random_rotations(K, 7)
            te = tg + np.random.default_rng(3).normal(size=(K, 3)) * 50
        args = (pts, Re, te, Rg, tg)
        return (lambda: adds(*args, backend="core")), (lambda: adds_ref(*args))

    return make


def _add(K: int, P: int):
    def make():
        from posematcher.ops.metrics import add, add_ref
        from tests.factories import pose_inputs

        args = pose_inputs(K, P, seed=0)
        return (lambda: add(*args, backend="core")), (lambda: add_ref(*args))

    return make


def cases(quick: bool) -> list[Case]:
    if quick:
        K = 100
        return [Case("pose_metrics", f"adds_K{K}_P{P}", _adds(K, P), tol=1e-6, extra={"poses": K, "points": P})
                for P in (1000, 5000)]
    K = 1000
    out = [Case("pose_metrics", f"adds_K{K}_P{P}", _adds(K, P), tol=1e-6, extra={"poses": K, "points": P})
           for P in (1000, 5000, 20000)]
    out += [Case("pose_metrics", f"adds_K{K}_P5000_{d}", _adds_dist(K, 5000, d), tol=1e-6,
                 extra={"poses": K, "points": 5000, "poses_from": d}) for d in ("near", "random")]
    out.append(Case("pose_metrics", f"add_K{K}_P5000", _add(K, 5000), tol=1e-6, extra={"poses": K, "points": 5000}))
    return out
