"""Pose error metrics (BOP toolkit definitions) and accuracy curves.

``add``: mean over model points p of ||(R_e p + t_e) - (R_g p + t_g)|| (BOP ``pose_error.add``).
``adds``: mean over p of min over q of ||(R_g p + t_g) - (R_e q + t_e)|| (BOP ``pose_error.adi``).
Points ``[P, 3]`` in the model frame (mm); poses ``R [K, 3, 3]``, ``t [K, 3]`` object-to-camera.

Inputs are NumPy arrays or torch tensors (any device; float16/32/64), results float64 NumPy ``[K]``.  The C++
core (``backend="core"``, the default ``"auto"`` when it is built) computes in float64; ADD-S is exact, through
one KD-tree over the model points shared by all poses (``ModelIndex`` keeps it for reuse across calls).
``backend="torch"`` runs the NumPy/SciPy references ``add_ref`` / ``adds_ref`` (the BOP loops).
NaN or Inf in any input raises ValueError (give a missing pose NaN *error* yourself: ``accuracy_curve`` counts
NaN errors as failures).
"""
from __future__ import annotations

import numpy as np
import torch

from ._validate import check_backend

__all__ = ["add", "adds", "add_or_adds", "accuracy_curve", "add_ref", "adds_ref", "ModelIndex"]


def _arr(x, name: str, shape: str, ndim: int) -> np.ndarray:
    """``x`` as a floating NumPy array (no copy where possible, dtype kept); TypeError/ValueError otherwise."""
    if isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor of shape {shape}, got dtype {x.dtype}")
        x = x.detach().cpu()
        if x.dtype not in (torch.float32, torch.float64):
            x = x.double()
        x = x.numpy()
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name}: expected a NumPy array or torch.Tensor of shape {shape}, got {type(x).__name__}")
    if x.ndim != ndim:
        raise ValueError(f"{name}: expected shape {shape} ({ndim} dims), got {list(x.shape)}")
    if not np.issubdtype(x.dtype, np.floating):
        raise TypeError(f"{name}: expected a float array of shape {shape}, got dtype {x.dtype}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: contains NaN or Inf (expected finite values, shape {shape})")
    return x


def _points(points) -> np.ndarray:
    pts = _arr(points, "points", "[P, 3]", 2)
    if pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points: expected shape [P, 3] with P >= 1, got {list(pts.shape)}")
    return pts


def _pose_arrays(R_est, t_est, R_gt, t_gt) -> list[np.ndarray]:
    Re, te = _arr(R_est, "R_est", "[K, 3, 3]", 3), _arr(t_est, "t_est", "[K, 3]", 2)
    Rg, tg = _arr(R_gt, "R_gt", "[K, 3, 3]", 3), _arr(t_gt, "t_gt", "[K, 3]", 2)
    K = Re.shape[0]
    for name, a, s in (("R_est", Re, (K, 3, 3)), ("t_est", te, (K, 3)), ("R_gt", Rg, (K, 3, 3)), ("t_gt", tg, (K, 3))):
        if a.shape != s:
            raise ValueError(f"{name}: expected shape {list(s)} (K = {K} from R_est), got {list(a.shape)}")
    return [Re, te, Rg, tg]


def _poses(points, R_est, t_est, R_gt, t_gt) -> list[np.ndarray]:
    """Validated float64 (points, R_est, t_est, R_gt, t_gt) for the references."""
    arrs = [_points(points), *_pose_arrays(R_est, t_est, R_gt, t_gt)]
    return [np.asarray(a, dtype=np.float64) for a in arrs]


def _for_core(arrs: list[np.ndarray]) -> list[np.ndarray]:
    """One dtype (float32 if all are, else float64), C-contiguous: what the binding takes."""
    dt = np.float32 if all(a.dtype == np.float32 for a in arrs) else np.float64
    return [np.ascontiguousarray(a, dtype=dt) for a in arrs]


def _use_core(backend: str) -> bool:
    """'core' forces the C++ kernel (RuntimeError if it is not built), 'torch' the references, 'auto' the kernel
    when built.  Inputs are always brought to CPU NumPy first, so any device/float dtype can use the core."""
    from ._core import HAS_CORE, require_core

    check_backend(backend)
    if backend == "torch":
        return False
    if backend == "core":
        require_core()
    return HAS_CORE


def _threads() -> int:
    return torch.get_num_threads()


def add_ref(points, R_est, t_est, R_gt, t_gt) -> np.ndarray:
    """Reference ADD ``[K]`` (float64): BOP ``pose_error.add`` in a loop over poses."""
    pts, Re, te, Rg, tg = _poses(points, R_est, t_est, R_gt, t_gt)
    out = np.empty(Re.shape[0])
    for k in range(Re.shape[0]):
        e = pts @ Re[k].T + te[k]
        g = pts @ Rg[k].T + tg[k]
        out[k] = np.linalg.norm(e - g, axis=1).mean()
    return out


def adds_ref(points, R_est, t_est, R_gt, t_gt) -> np.ndarray:
    """Reference ADD-S ``[K]`` (float64): BOP ``pose_error.adi`` in a loop, one scipy cKDTree per pose (built on
    the estimate-posed points, queried with the ground-truth-posed ones)."""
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
    """ADD error ``[K]`` float64, in the points' unit (BOP ``pose_error.add``).

    Args:
        points: model points ``[P, 3]`` (P >= 1), model frame.
        R_est, t_est: estimated poses ``[K, 3, 3]``, ``[K, 3]``.
        R_gt, t_gt: ground-truth poses ``[K, 3, 3]``, ``[K, 3]``.
        backend: ``"auto"`` | ``"core"`` | ``"torch"`` (the NumPy reference).

    Example:
        >>> I = np.eye(3)[None]
        >>> add(np.array([[0.0, 0, 0], [1, 0, 0]]), I, np.array([[0.0, 0, 3]]), I, np.zeros((1, 3))).tolist()
        [3.0]
    """
    if not _use_core(backend):
        return add_ref(points, R_est, t_est, R_gt, t_gt)
    from ._core import core

    args = _for_core([_points(points), *_pose_arrays(R_est, t_est, R_gt, t_gt)])
    return core.pose_add(*args, num_threads=_threads())


def adds(points, R_est, t_est, R_gt, t_gt, backend: str = "auto") -> np.ndarray:
    """ADD-S (BOP ``adi``) error ``[K]`` float64: mean over p of the distance from the ground-truth-posed p to
    the nearest estimate-posed model point.  Exact.  Builds the model's index for this call; use
    :class:`ModelIndex` to reuse it across calls.  Arguments as :func:`add`.

    Example:
        >>> pts = np.array([[1.0, 0, 0], [-1, 0, 0]])
        >>> flip = np.diag([-1.0, -1, 1])[None]   # a symmetry of the two points
        >>> adds(pts, flip, np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3))).tolist()
        [0.0]
    """
    if not _use_core(backend):
        return adds_ref(points, R_est, t_est, R_gt, t_gt)
    from ._core import core

    args = _for_core([_points(points), *_pose_arrays(R_est, t_est, R_gt, t_gt)])
    return core.pose_adds(*args, num_threads=_threads())


def add_or_adds(points, R_est, t_est, R_gt, t_gt, symmetric: bool, backend: str = "auto") -> np.ndarray:
    """ADD-S for a symmetric object, ADD otherwise (the ADD(-S) metric)."""
    if not isinstance(symmetric, (bool, np.bool_)):
        raise TypeError(f"symmetric: expected a bool, got {type(symmetric).__name__}")
    return (adds if symmetric else add)(points, R_est, t_est, R_gt, t_gt, backend=backend)


class ModelIndex:
    """One object's model points ``[P, 3]`` with an exact nearest-neighbour index, built once.

    ``adds`` / ``add`` / ``add_or_adds`` then take only poses, so evaluating many batches of one object does not
    rebuild the index.  With the core (``backend`` ``"auto"``/``"core"``) it wraps ``posematcher._core.PointIndex``
    (a KD-tree, immutable, safe to share between threads); with ``"torch"`` it keeps the points and runs the
    references.

    Example:
        >>> index = ModelIndex(np.array([[1.0, 0, 0], [-1, 0, 0]]))
        >>> index.adds(np.diag([-1.0, -1, 1])[None], np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3))).tolist()
        [0.0]
        >>> index.nearest(np.array([[0.9, 0.0, 0.0]]))[1].tolist()
        [0]
    """

    def __init__(self, points, backend: str = "auto") -> None:
        pts = _points(points)
        self.backend = backend
        self._core = _use_core(backend)
        if self._core:
            from ._core import core

            (pts_c,) = _for_core([pts])
            self._index = core.PointIndex(pts_c)
            self._points = None
        else:
            self._index = None
            self._points = np.array(pts, dtype=np.float64)

    @property
    def num_points(self) -> int:
        """P."""
        return int(self._index.num_points) if self._core else int(self._points.shape[0])

    @property
    def points(self) -> np.ndarray:
        """The model points ``[P, 3]`` float64 (a copy)."""
        return self._index.points if self._core else self._points.copy()

    def adds(self, R_est, t_est, R_gt, t_gt) -> np.ndarray:
        """ADD-S ``[K]`` float64 of K poses of the model (see :func:`adds`)."""
        if not self._core:
            return adds_ref(self._points, R_est, t_est, R_gt, t_gt)
        return self._index.adds(*_for_core(_pose_arrays(R_est, t_est, R_gt, t_gt)), num_threads=_threads())

    def add(self, R_est, t_est, R_gt, t_gt) -> np.ndarray:
        """ADD ``[K]`` float64 of K poses of the model (see :func:`add`)."""
        if not self._core:
            return add_ref(self._points, R_est, t_est, R_gt, t_gt)
        return self._index.add(*_for_core(_pose_arrays(R_est, t_est, R_gt, t_gt)), num_threads=_threads())

    def add_or_adds(self, R_est, t_est, R_gt, t_gt, symmetric: bool) -> np.ndarray:
        """ADD-S if ``symmetric`` else ADD, ``[K]``."""
        if not isinstance(symmetric, (bool, np.bool_)):
            raise TypeError(f"symmetric: expected a bool, got {type(symmetric).__name__}")
        return (self.adds if symmetric else self.add)(R_est, t_est, R_gt, t_gt)

    def nearest(self, queries) -> tuple[np.ndarray, np.ndarray]:
        """Exact nearest model point of each query ``[Q, 3]`` (model frame): ``(dist [Q] float64, idx [Q] int64)``."""
        q = _arr(queries, "queries", "[Q, 3]", 2)
        if q.shape[1] != 3:
            raise ValueError(f"queries: expected shape [Q, 3], got {list(q.shape)}")
        if self._core:
            return self._index.nearest(*_for_core([q]), num_threads=_threads())
        from scipy.spatial import cKDTree

        d, i = cKDTree(self._points).query(np.asarray(q, dtype=np.float64), k=1)
        return np.asarray(d, dtype=np.float64).reshape(-1), np.asarray(i, dtype=np.int64).reshape(-1)

    def __repr__(self) -> str:
        return f"ModelIndex(num_points={self.num_points}, backend={self.backend!r})"


def accuracy_curve(errors, diameter, thresholds) -> np.ndarray:
    """Fraction of poses counted correct at each threshold: ``[T]`` float64 rates.

    A pose k is correct at threshold th when ``errors[k] < th * diameter[k]`` -- strictly below, as the BOP
    toolkit's ``pose_matching.match_poses`` (``error < error_th``).  NaN (or +Inf) errors -- no pose -- count as
    failures; they stay in the denominator.

    Args:
        errors: ``[K]`` pose errors (e.g. ADD(-S) in mm), NumPy / torch / sequence; K = 0 gives zeros.
        diameter: object diameter, a scalar or ``[K]`` (one per pose), finite and > 0.
        thresholds: fractions of the diameter, a scalar or ``[T]``, finite and >= 0 (e.g. 0.1 for ADD-0.1d).

    Example:
        >>> accuracy_curve([1.0, 5.0, float("nan"), 20.0], 100.0, [0.05, 0.1]).tolist()
        [0.25, 0.5]
    """
    def as_np(x, name):
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().double().numpy()
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name}: expected numbers, got {type(x).__name__}") from exc
        return a

    e = as_np(errors, "errors")
    d = as_np(diameter, "diameter")
    th = as_np(thresholds, "thresholds")
    if e.ndim != 1:
        raise ValueError(f"errors: expected shape [K], got {list(e.shape)}")
    if (e < 0).any():
        raise ValueError("errors: expected non-negative errors (NaN for a missing pose)")
    if d.ndim > 1 or (d.ndim == 1 and d.shape[0] != e.shape[0]):
        raise ValueError(f"diameter: expected a scalar or shape [K] = [{e.shape[0]}], got {list(d.shape)}")
    if not (np.isfinite(d).all() and (d > 0).all()):
        raise ValueError("diameter: expected finite values > 0")
    if th.ndim > 1:
        raise ValueError(f"thresholds: expected a scalar or shape [T], got {list(th.shape)}")
    th = np.atleast_1d(th)
    if not (np.isfinite(th).all() and (th >= 0).all()):
        raise ValueError("thresholds: expected finite values >= 0")
    if e.size == 0:
        return np.zeros(th.shape)
    with np.errstate(invalid="ignore"):
        ok = e[None, :] < th[:, None] * d  # NaN < x is False: a failure
    return ok.mean(axis=1)
