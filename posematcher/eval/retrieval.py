"""How well the estimator's retrieval stage finds the reference view and the roll of a query, before any pose:
the recall figures of the retrieval designs' ablation (``docs/pipeline.md``, "Retrieval designs").

A candidate of :meth:`PoseEstimator.retrieve <posematcher.pose.PoseEstimator.retrieve>` (a query rotation and a
template roll, with the views its second pass gets) *finds the view* when one of those views has its optical axis
within ``view_deg`` of the query camera's (in the object frame; the roll does not enter), and *finds the view and
the roll* when the residual roll between the ground-truth pose (in the candidate's rolled query camera) and such a
view is also within ``roll_deg``: the roll left to the matches (``roll_refine`` takes it out).

Example:
    >>> import numpy as np
    >>> from posematcher.data.geometry import rot_z
    >>> R = np.eye(3)
    >>> hit = candidate_hit(rot_z(10.0) @ R, 0.0, R)
    >>> hit["view_deg"] < 1e-6, round(hit["roll_deg"], 6), hit["view"], hit["view_roll"]
    (True, 10.0, True, True)
"""
from __future__ import annotations

import statistics
from typing import Iterable, Sequence

import numpy as np

from ..data.geometry import residual_roll_deg, rot_z, view_angle_deg

__all__ = ["candidate_hit", "retrieval_recall"]


def candidate_hit(R_view, rotation_deg: float, R_gt, view_deg: float = 15.0, roll_deg: float = 22.5) -> dict:
    """One candidate against the ground truth: ``{"view_deg", "roll_deg", "view", "view_roll"}`` -- the angle
    between the optical axes of its best view (pose ``R_view [3, 3]``) and the query camera, the residual roll of
    the ground-truth pose ``R_gt`` in the query camera rolled by ``rotation_deg`` against that view, and whether
    each is within its threshold."""
    Rv = np.asarray(R_view, np.float64).reshape(3, 3)
    Rg = rot_z(float(rotation_deg)) @ np.asarray(R_gt, np.float64).reshape(3, 3)
    va = view_angle_deg(Rv, Rg)
    ra = abs(residual_roll_deg(Rv, Rg))
    return {"view_deg": va, "roll_deg": ra, "view": va < view_deg, "view_roll": va < view_deg and ra < roll_deg}


def _best_hit(hits: list[dict]) -> dict:
    """The hit of a candidate's views: one that finds the view and the roll, else one that finds the view, else the
    nearest view."""
    return min(hits, key=lambda h: (not h["view_roll"], not h["view"], h["view_deg"]))


def retrieval_recall(estimator, queries: Iterable[Sequence], view_deg: float = 15.0, roll_deg: float = 22.5) -> dict:
    """The retrieval stage of ``estimator`` (a :class:`~posematcher.pose.PoseEstimator`) over ``queries``
    (``(image, K, bbox, R_gt)`` tuples): the fraction of queries whose first candidate finds the view
    (``top1_view``) and the view and the roll (``top1_view_roll``), the same for any candidate sent on to the
    second pass (``any_view``, ``any_view_roll``), the median residual roll of the first candidate's matching view,
    its median seconds, and ``n``."""
    import time

    n = 0
    hits = {"top1_view": 0, "top1_view_roll": 0, "any_view": 0, "any_view_roll": 0}
    rolls, secs = [], []
    view_R = estimator.template.view_R.double().numpy()
    for image, K, bbox, R_gt in queries:
        t0 = time.perf_counter()
        cands = estimator.retrieve(image, K, bbox)
        secs.append(time.perf_counter() - t0)
        if not cands:
            raise ValueError("estimator: it ranks no candidates (no view retrieval); nothing to score")
        hs = [_best_hit([candidate_hit(view_R[int(v)], c["rotation_deg"], R_gt, view_deg, roll_deg)
                         for v in c["views"]]) for c in cands]
        n += 1
        hits["top1_view"] += hs[0]["view"]
        hits["top1_view_roll"] += hs[0]["view_roll"]
        hits["any_view"] += any(h["view"] for h in hs)
        hits["any_view_roll"] += any(h["view_roll"] for h in hs)
        rolls.append(hs[0]["roll_deg"])
    if n == 0:
        raise ValueError("queries: expected at least one query")
    return {**{k: v / n for k, v in hits.items()}, "median_residual_roll_deg": statistics.median(rolls),
            "median_seconds": statistics.median(secs), "n": n, "view_deg": view_deg, "roll_deg": roll_deg}
