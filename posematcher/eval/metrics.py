"""Per-query pose errors and their aggregation into the evaluation summary.

Errors of an estimate against the ground truth (model points in mm, the query's full-image ``K``):

* ``add``: ADD, or ADD-S for a symmetric object (:class:`posematcher.ops.ModelIndex`, the C++ kernels), mm.
* ``proj``: mean 2D distance between the model points projected with the estimate and with the ground truth, px.
* ``rot``: geodesic rotation error, degrees.  ``trans``: ``||t_est - t_gt||``, mm.

A query without a pose has NaN errors and counts as a failure in every rate (``accuracy_curve``).

Rates (in [0, 1]): ``add_s_01d`` = ADD(-S) < 0.1 x diameter, ``proj_5px`` = proj < 5 px, ``cm5deg5`` = rot < 5 deg
and trans < 50 mm; per object and their mean over objects (each object weighs the same, as Linemod tables).

``summary.json`` (:func:`summary_dict`, checked by :func:`validate_summary`) is read by other tools; its schema is
fixed: ``{"method": str, "n_queries": int, "mean": {RATES}, "objects": {"<obj_id>": {RATES, "n": int}},
"seconds_per_query": float}``.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["RATES", "pose_errors", "rates", "summary_dict", "validate_summary", "TRANS_THRESHOLDS_MM",
           "ADD_THRESHOLDS", "model_points_for_metrics", "metrics_dataset", "metrics_index", "is_success", "box_iou"]

RATES = ("add_s_01d", "proj_5px", "cm5deg5")
TRANS_THRESHOLDS_MM = np.linspace(0.0, 100.0, 51)     # the translation-accuracy curve (refinement figure)
ADD_THRESHOLDS = np.linspace(0.0, 0.5, 51)            # ADD(-S) accuracy vs fraction of the diameter


def model_points_for_metrics(vertices: np.ndarray, max_points: int = 20000, seed: int = 0) -> np.ndarray:
    """The model's vertices (float64 [P, 3], mm), deterministically subsampled to at most ``max_points``."""
    v = np.asarray(vertices, np.float64)
    if len(v) > max_points:
        v = v[np.sort(np.random.default_rng(seed).choice(len(v), max_points, replace=False))]
    return v


def metrics_dataset(root, split: str):
    """A BOP split read with the models the metrics use: ``models_eval/`` when the dataset has one (as the BOP
    toolkit does: the evaluation meshes, their ``models_info.json`` diameters and symmetries), else ``models/``.
    What ``posematcher evaluate`` scores with, for any script that scores poses the same way."""
    from pathlib import Path

    from ..data.bop import BopDataset

    root = Path(root)
    models = "models_eval" if (root / "models_eval" / "models_info.json").is_file() else "models"
    return BopDataset(root, split=split, models=models)


def metrics_index(vertices: np.ndarray, backend: str = "auto"):
    """The :class:`posematcher.ops.ModelIndex` ``posematcher evaluate`` scores ADD / ADD-S with: over
    :func:`model_points_for_metrics` of the model's ``vertices`` (``backend``: ``"auto"`` the kernels, ``"torch"``)."""
    from ..ops import ModelIndex

    return ModelIndex(model_points_for_metrics(vertices), backend=backend)


def is_success(err_add: float, diameter: float) -> bool:
    """The ADD(-S)@0.1d test of one query: an error (mm) under a tenth of the object's diameter (NaN: no pose, a
    failure), as :func:`rates`' ``add_s_01d``.

    Example:
        >>> is_success(9.9, 100.0), is_success(10.0, 100.0), is_success(float("nan"), 100.0)
        (True, False, False)
    """
    return bool(err_add < 0.1 * diameter)


def pose_errors(index, symmetric: bool, R_est: np.ndarray | None, t_est: np.ndarray | None, R_gt: np.ndarray,
                t_gt: np.ndarray, K: np.ndarray, proj_points: np.ndarray | None = None) -> dict[str, float]:
    """``{"add", "proj", "rot", "trans"}`` of one estimate (NaN for all when ``R_est`` is None).

    ``index``: the object's :class:`posematcher.ops.ModelIndex`; ``proj_points``: points for the 2D error
    (default: the index's points)."""
    if R_est is None or t_est is None:
        return {"add": math.nan, "proj": math.nan, "rot": math.nan, "trans": math.nan}
    Re, te = np.asarray(R_est, np.float64)[None], np.asarray(t_est, np.float64).reshape(1, 3)
    Rg, tg = np.asarray(R_gt, np.float64)[None], np.asarray(t_gt, np.float64).reshape(1, 3)
    add = float(index.add_or_adds(Re, te, Rg, tg, bool(symmetric))[0])
    pts = index.points if proj_points is None else np.asarray(proj_points, np.float64)
    K = np.asarray(K, np.float64)

    def proj(R, t):
        x = pts @ R.T + t
        uv = x @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return uv[:, :2] / uv[:, 2:3]

    with np.errstate(invalid="ignore"):
        d = np.linalg.norm(proj(Re[0], te[0]) - proj(Rg[0], tg[0]), axis=1)
    p = float(np.mean(d)) if np.isfinite(d).all() else math.inf
    c = (np.trace(Re[0] @ Rg[0].T) - 1.0) / 2.0
    rot = math.degrees(math.acos(min(1.0, max(-1.0, float(c)))))
    trans = float(np.linalg.norm(te[0] - tg[0]))
    return {"add": add, "proj": p, "rot": rot, "trans": trans}


def _nan(x: Sequence[float]) -> np.ndarray:
    a = np.asarray(x, np.float64)
    return np.where(np.isfinite(a), a, np.nan)


def rates(add: Sequence[float], proj: Sequence[float], rot: Sequence[float], trans: Sequence[float],
          diameter: float) -> dict[str, float]:
    """The three rates of one object's queries (NaN errors = failures), via :func:`posematcher.ops.accuracy_curve`."""
    from ..ops import accuracy_curve

    add, proj, rot, trans = _nan(add), _nan(proj), _nan(rot), _nan(trans)
    with np.errstate(invalid="ignore"):
        cm = np.maximum(rot / 5.0, trans / 50.0)
    return {"add_s_01d": float(accuracy_curve(add, float(diameter), 0.1)[0]),
            "proj_5px": float(accuracy_curve(proj, 1.0, 5.0)[0]),
            "cm5deg5": float(accuracy_curve(cm, 1.0, 1.0)[0])}


def summary_dict(method: str, per_object: Mapping[int, Mapping[str, Any]], seconds_per_query: float) -> dict:
    """The ``summary.json`` dict: ``per_object[obj_id] = {RATES..., "n": int}``; ``mean`` over objects."""
    objs = {str(int(k)): {**{r: float(v[r]) for r in RATES}, "n": int(v["n"])}
            for k, v in sorted(per_object.items(), key=lambda kv: int(kv[0]))}
    mean = {r: (float(np.mean([o[r] for o in objs.values()])) if objs else 0.0) for r in RATES}
    out = {"method": str(method), "n_queries": int(sum(o["n"] for o in objs.values())), "mean": mean,
           "objects": objs, "seconds_per_query": float(seconds_per_query)}
    validate_summary(out)
    return out


def validate_summary(s: Any) -> None:
    """Raises ValueError unless ``s`` has exactly the ``summary.json`` schema (module docstring)."""
    def need(cond: bool, what: str) -> None:
        if not cond:
            raise ValueError(f"summary: {what}")

    need(isinstance(s, dict), "expected a JSON object")
    need(set(s) == {"method", "n_queries", "mean", "objects", "seconds_per_query"},
         f"expected keys method, n_queries, mean, objects, seconds_per_query, got {sorted(s)}")
    need(isinstance(s["method"], str), "method must be a string")
    need(isinstance(s["n_queries"], int) and not isinstance(s["n_queries"], bool) and s["n_queries"] >= 0,
         "n_queries must be an int >= 0")
    need(isinstance(s["seconds_per_query"], float) and s["seconds_per_query"] >= 0,
         "seconds_per_query must be a float >= 0")

    def check_rates(d: Any, where: str, with_n: bool) -> None:
        keys = set(RATES) | ({"n"} if with_n else set())
        need(isinstance(d, dict) and set(d) == keys, f"{where}: expected keys {sorted(keys)}")
        for r in RATES:
            need(isinstance(d[r], float) and 0.0 <= d[r] <= 1.0, f"{where}.{r} must be a float in [0, 1]")
        if with_n:
            need(isinstance(d["n"], int) and not isinstance(d["n"], bool) and d["n"] >= 0, f"{where}.n must be an int")

    check_rates(s["mean"], "mean", False)
    need(isinstance(s["objects"], dict), "objects must be an object")
    for k, v in s["objects"].items():
        need(isinstance(k, str) and k.isdigit(), f"objects: key {k!r} must be an obj_id string")
        check_rates(v, f"objects.{k}", True)
    need(sum(v["n"] for v in s["objects"].values()) == s["n_queries"], "n_queries must equal the sum of objects' n")


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two boxes ``[x, y, w, h]`` (pixels; 0 when the union is empty).

    Example:
        >>> box_iou([0, 0, 2, 2], [1, 0, 2, 2])
        0.3333333333333333
    """
    ax0, ay0, aw, ah = (float(v) for v in a)
    bx0, by0, bw, bh = (float(v) for v in b)
    ix = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    iy = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = ix * iy
    u = aw * ah + bw * bh - inter
    return inter / u if u > 0 else 0.0
