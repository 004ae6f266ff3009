"""PnP RANSAC on 2D-3D correspondences (OpenCV: EPnP hypotheses, Levenberg-Marquardt refinement on the inliers).

A pose that cannot be estimated is a result with a ``reason``, never an exception; malformed *inputs* (wrong
shapes) are ValueErrors.

Example:
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-50, 50, (30, 3)); K = np.array([[500.0, 0, 128], [0, 500, 128], [0, 0, 1]])
    >>> R, t = np.eye(3), np.array([0.0, 0.0, 600.0])
    >>> uv = (X @ R.T + t) @ K.T; uv = uv[:, :2] / uv[:, 2:]
    >>> r = solve_pnp(uv, X, K)
    >>> r.reason is None, bool(np.allclose(r.t, t, atol=1e-3))
    (True, True)
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

__all__ = ["PnPResult", "solve_pnp", "MIN_MATCHES"]

MIN_MATCHES = 4


@dataclass(frozen=True, eq=False)
class PnPResult:
    """``R [3, 3]``, ``t [3]`` (mm, object to camera) or None with ``reason``; ``inliers`` bool ``[N]``."""
    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.R is not None


def solve_pnp(kpts2d, pts3d, K, reproj_px: float = 8.0, iterations: int = 1000, confidence: float = 0.999,
              refine_lm: bool = True, seed: int = 0, min_inliers: int = MIN_MATCHES, robust_px: float = 0.0,
              robust_span: float = 2.0) -> PnPResult:
    """Pose from correspondences ``kpts2d [N, 2]`` (pixels of the image ``K`` belongs to) and ``pts3d [N, 3]``.

    Args:
        reproj_px: RANSAC inlier threshold (reprojection error, pixels).
        iterations, confidence: RANSAC settings.  refine_lm: Levenberg-Marquardt on the inliers.
        seed: OpenCV's RNG seed (reproducible RANSAC).  min_inliers: fewer is a failure.
        robust_px: > 0: the chosen pose is refined once more by a Huber-loss least squares of the reprojection
            errors (scale ``robust_px`` pixels) over the matches within ``robust_span * reproj_px`` of it, so
            that matches just past the inlier threshold still count, down-weighted (0: off).  The refined pose
            is kept when it is finite, in front of the camera and has ``min_inliers`` inliers, even if fewer than
            the unrefined one (the choice validated on the validation benchmark, docs/training.md).

    Returns:
        :class:`PnPResult`; failures (fewer than 4 finite matches, RANSAC finding no consensus, a pose behind
        the camera, a non-finite solution) have ``R = t = None`` and a ``reason``.

    The RANSAC pose, its LM refinement, SQPnP on the RANSAC inliers and -- when the inliers are near-planar (one
    box face), where EPnP + LM can land on the mirrored solution of the planar ambiguity -- both IPPE solutions
    (LM-refined) compete: the most inliers, then the lowest mean inlier reprojection error, wins.
    """
    import cv2

    uv = np.asarray(kpts2d, dtype=np.float64)
    X = np.asarray(pts3d, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"kpts2d: expected shape [N, 2], got {list(uv.shape)}")
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"pts3d: expected shape [N, 3], got {list(X.shape)}")
    if len(uv) != len(X):
        raise ValueError(f"kpts2d, pts3d: expected the same N, got {len(uv)} and {len(X)}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape [3, 3], got {list(K.shape)}")
    if not reproj_px > 0:
        raise ValueError(f"reproj_px: expected > 0, got {reproj_px!r}")
    for name, v, lo in (("robust_px", robust_px, 0.0), ("robust_span", robust_span, 1.0)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise TypeError(f"{name}: expected a number, got {type(v).__name__}")
        if not (math.isfinite(v) and v >= lo):
            raise ValueError(f"{name}: expected a finite number >= {lo:g} "
                             f"({'pixels, 0: off' if name == 'robust_px' else 'times reproj_px'}), got {v!r}")
    N = len(uv)
    inliers = np.zeros(N, bool)
    finite = np.isfinite(uv).all(1) & np.isfinite(X).all(1)
    idx = np.flatnonzero(finite)
    if len(idx) < MIN_MATCHES:
        return PnPResult(None, None, inliers, f"only {len(idx)} matches (PnP needs >= {MIN_MATCHES})")
    u, x = np.ascontiguousarray(uv[idx]), np.ascontiguousarray(X[idx])
    if np.linalg.matrix_rank(x - x.mean(0), tol=1e-6) < 2:
        return PnPResult(None, None, inliers, f"degenerate 3D points ({len(idx)} matches on a line or a point)")
    cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(x, u, K, None, iterationsCount=int(iterations),
                                                 reprojectionError=float(reproj_px), confidence=float(confidence),
                                                 flags=cv2.SOLVEPNP_EPNP)
    except cv2.error as exc:
        return PnPResult(None, None, inliers, f"PnP RANSAC failed ({' '.join(str(exc).split())[:120]})")
    if not ok or inl is None or len(inl) < min_inliers:
        n = 0 if inl is None else len(inl)
        return PnPResult(None, None, inliers, f"PnP RANSAC found no pose with >= {min_inliers} inliers "
                                              f"({n} of {len(idx)} matches within {reproj_px:g} px)")
    inl = inl.reshape(-1)
    cands = [(rvec, tvec)]
    if refine_lm:
        try:
            cands.append(cv2.solvePnPRefineLM(x[inl], u[inl], K, None, rvec.copy(), tvec.copy()))
        except cv2.error:
            pass
    try:   # SQPnP on the inliers: OpenCV re-fits the RANSAC pose on them with EPnP, which can degrade it
        _, rs, ts, _ = cv2.solvePnPGeneric(x[inl], u[inl], K, None, flags=cv2.SOLVEPNP_SQPNP)
        cands += [(r_, t_) for r_, t_ in zip(rs, ts)]
    except cv2.error:
        pass
    if len(inl) >= 4 and _planarity(x[inl]) < 0.05:
        # near-planar inliers: EPnP + LM can settle in the mirrored solution of the planar ambiguity; IPPE
        # gives both solutions, LM-refined, and the best reprojection wins
        try:
            _, rs, ts, _ = cv2.solvePnPGeneric(x[inl], u[inl], K, None, flags=cv2.SOLVEPNP_IPPE)
            for r_, t_ in zip(rs, ts):
                cands.append(cv2.solvePnPRefineLM(x[inl], u[inl], K, None, r_, t_) if refine_lm else (r_, t_))
        except cv2.error:
            pass
    best = None
    for rv, tv in cands:
        R, _ = cv2.Rodrigues(rv)
        t = np.asarray(tv, np.float64).reshape(3)
        if not (np.isfinite(R).all() and np.isfinite(t).all()) or t[2] <= 0:
            continue
        err = _reproj(x, u, R, t, K)
        ok_ = err <= reproj_px
        key = (int(ok_.sum()), -float(np.mean(np.minimum(err[inl], 1e6))))
        if best is None or key > best[0]:
            best = (key, R, t, ok_)
    if best is None:
        return PnPResult(None, None, inliers, "PnP gave no finite pose in front of the camera")
    _, R, t, ok_ = best
    if robust_px > 0:
        R, t, ok_ = _robust_refine(x, u, K, R, t, ok_, reproj_px, robust_px, robust_span, min_inliers)
    if ok_.sum() < min_inliers:
        return PnPResult(None, None, inliers, f"PnP pose has only {int(ok_.sum())} inliers (< {min_inliers})")
    inliers[idx] = ok_
    return PnPResult(R, t, inliers, None)


def _robust_refine(x, u, K, R, t, ok_, reproj_px, robust_px, robust_span, min_inliers):
    """``(R, t, inliers)`` after the Huber refinement of :func:`solve_pnp` (the input pose where it fails: too few
    matches in the span, a non-finite pose or one behind the camera, fewer than ``min_inliers`` inliers)."""
    import cv2
    from scipy.optimize import least_squares

    m = _reproj(x, u, R, t, K) <= robust_span * reproj_px
    if m.sum() < max(MIN_MATCHES, min_inliers):
        return R, t, ok_
    xm, um = x[m], u[m]

    def resid(v):
        Rv, _ = cv2.Rodrigues(v[:3])
        p = (xm @ Rv.T + v[3:]) @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            r = (p[:, :2] / p[:, 2:3] - um).ravel()
        return np.where(np.isfinite(r), r, 1e6)

    rv, _ = cv2.Rodrigues(R)
    sol = least_squares(resid, np.r_[rv.ravel(), t], loss="huber", f_scale=float(robust_px), method="trf")
    R2, _ = cv2.Rodrigues(sol.x[:3])
    t2 = sol.x[3:].copy()
    if not (np.isfinite(R2).all() and np.isfinite(t2).all()) or t2[2] <= 0:
        return R, t, ok_
    ok2 = _reproj(x, u, R2, t2, K) <= reproj_px
    if ok2.sum() < min_inliers:
        return R, t, ok_
    return R2, t2, ok2


def _planarity(x: np.ndarray) -> float:
    """Smallest / largest singular value of the centred points (0 = coplanar)."""
    s = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return float(s[-1] / max(s[0], 1e-12))


def _reproj(x: np.ndarray, u: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Reprojection errors [N] (pixels; inf behind the camera)."""
    c = x @ R.T + t
    p = c @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(p[:, :2] / p[:, 2:3] - u, axis=1)
    return np.where((c[:, 2] > 0) & np.isfinite(e), e, np.inf)
