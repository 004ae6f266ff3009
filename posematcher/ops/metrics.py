"""Pose error metrics (BOP toolkit definitions) and accuracy curves.

``add``: mean over model points p of ||(R_e p + t_e) - (R_g p + t_g)|| (BOP ``pose_error.add``).
``adds``: mean over p of min over q of ||(R_g p + t_g) - (R_e q + t_e)|| (BOP ``pose_error.adi``).
Points ``[P, 3]`` in the model frame (mm); poses ``R [K, 3, 3]``, ``t [K, 3]`` object-to-camera.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["add", "adds", "add_or_adds", "accuracy_curve", "add_ref", "adds_ref"]


def _np(x, name: str, shape: str, ndim: int) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name}: expected a NumPy array or torch.Tensor of shape {shape}, got {type(x).__name__}")
    if x.ndim != ndim:
        raise ValueError(f"{name}: expected shape {shape}, got {list(x.shape)}")
    if not np.issubdtype(x.dtype, np.floating):
        raise TypeError(f"{name}: expected a float array of shape {shape}, got dtype {x.dtype}")
    return np.asarray(x, dtype=np.float64)


def _poses(points, R_est, t_est, R_gt, t_gt):
    pts = _np(points, "points", "[P, 3]", 2)
    Re, te = _np(R_est, "R_est", "[K, 3, 3]", 3), _np(t_est, "t_est", "[K, 3]", 2)
    Rg, tg = _np(R_gt, "R_gt", "[K, 3, 3]", 3), _np(t_gt, "t_gt", "[K, 3]", 2)
    if pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points: expected shape [P, 3] with P >= 1, got {list(pts.shape)}")
    K = Re.shape[0]
    for name, a, s in (("R_est", Re, (K, 3, 3)), ("t_est", te, (K, 3)), ("R_gt", Rg, (K, 3, 3)), ("t_gt", tg, (K, 3))):
        if a.shape != s:
            raise ValueError(f"{name}: expected shape {list(s)} (K = {K} from R_est), got {list(a.shape)}")
    return pts, Re, te, Rg, tg


def add_ref(points, R_est, t_est, R_gt, t_gt) -> np.ndarray:
    """Reference ADD ``[K]`` (float64), a NumPy loop over poses."""
    pts, Re, te, Rg, tg = _poses(points, R_est, t_est, R_gt, t_gt)
    out = np.empty(Re.shape[0])
    for k in range(Re.shape[0]):
        e = pts @ Re[k].T + te[k]
        g = pts @ Rg[k].T + tg[k]
        out[k] = np.linalg.norm(e - g, axis=1).mean()
    return out


def adds_ref(points, R_est, t_est, R_gt, t_gt) -> np.ndarray:
    """Reference ADD-S ``[K]`` (float64): the BOP toolkit's loop, one scipy cKDTree per pose."""
    from scipy.spatial import cKDTree

    pts, Re, te, Rg, tg = _poses(points, R_est, t_est, R_gt, t_gt)
    out = np.empty(Re.shape[0])
    for k in range(Re.shape[0]):
        e = pts @ Re[k].T + te[k]
        g = pts @ Rg[k].T + tg[k]
        d, _ = cKDTree(e).query(g, k=1)
        out[k] = d.mean()
    return out


def add(points, R_est, t_est, R_gt, t_gt, backend: str = "auto") -> np.ndarray:
    """ADD error ``[K]`` in the points' unit. NumPy or torch inputs; returns float64 NumPy."""
    return add_ref(points, R_est, t_est, R_gt, t_gt)


def adds(points, R_est, t_est, R_gt, t_gt, backend: str = "auto") -> np.ndarray:
    """ADD-S (BOP ``adi``) error ``[K]``. NumPy or torch inputs; returns float64 NumPy."""
    return adds_ref(points, R_est, t_est, R_gt, t_gt)


def add_or_adds(points, R_est, t_est, R_gt, t_gt, symmetric: bool, backend: str = "auto") -> np.ndarray:
    """ADD-S for a symmetric object, ADD otherwise (the ADD(-S) metric)."""
    return (adds if symmetric else add)(points, R_est, t_est, R_gt, t_gt, backend=backend)


def accuracy_curve(errors, diameter, thresholds) -> np.ndarray:
    """Fraction of ``errors [K]`` below ``thresholds [T] * diameter`` (scalar or ``[K]``): ``[T]`` rates.

    NaN errors (no pose) count as failures.
    """
    e = np.asarray(errors.detach().cpu() if isinstance(errors, torch.Tensor) else errors, dtype=np.float64)
    th = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    d = np.asarray(diameter, dtype=np.float64)
    if e.ndim != 1:
        raise ValueError(f"errors: expected shape [K], got {list(e.shape)}")
    if e.size == 0:
        return np.zeros(th.shape)
    ok = np.where(np.isnan(e)[None], False, e[None, :] < th[:, None] * d)
    return ok.mean(axis=1)
