"""Visualisations of an estimate (OpenCV drawing; no GL needed).

:func:`draw_estimate` returns one RGB image of two panels, both zoomed on the object's box:

* left: the query with the matched keypoints coloured by the normalised object coordinates (NOCS: the matched
  3D point in the object's bounding box mapped to RGB, as the paper's match figure); PnP inliers are filled
  discs, outliers small crosses.
* right: the projected 3D bounding box and the silhouette contour of the model at the ground-truth pose (green)
  and at the estimate (red; none when there is no pose), with the ADD(-S) error in the caption.

Example:
    >>> img = draw_estimate(rgb, K, result, R_gt, t_gt, vertices, faces, bbox)          # doctest: +SKIP
    >>> cv2.imwrite("q.png", img[..., ::-1])                                               # doctest: +SKIP
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

__all__ = ["draw_estimate", "nocs_colors", "box_corners", "save_png"]

_GT = (40, 220, 40)
_EST = (235, 40, 40)
_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def nocs_colors(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """RGB uint8 ``[N, 3]`` of object points ``[N, 3]`` normalised in the box ``[lo, hi]``."""
    c = (np.asarray(pts, np.float64) - lo) / np.maximum(hi - lo, 1e-9)
    return (np.clip(c, 0, 1) * 255).astype(np.uint8)


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 8 corners ``[8, 3]`` of an axis-aligned box (index bits: x, y, z)."""
    return np.array([[(hi if i & 4 else lo)[0], (hi if i & 2 else lo)[1], (hi if i & 1 else lo)[2]]
                     for i in range(8)], np.float64)


def _project(X: np.ndarray, R, t, K) -> np.ndarray:
    x = X @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    uv = x @ np.asarray(K, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uv[:, :2] / np.maximum(uv[:, 2:3], 1e-6)


def _silhouette(vertices, faces, R, t, K, hw) -> np.ndarray:
    uv = _project(vertices, R, t, K)
    tri = uv[faces]
    ok = np.isfinite(tri).all((1, 2)) & (np.abs(tri) < 1e5).all((1, 2))
    mask = np.zeros(hw, np.uint8)
    if ok.any():
        cv2.fillPoly(mask, list(np.round(tri[ok] * 4).astype(np.int32)), 255, shift=2)
    return mask


def _draw_pose(img, vertices, faces, R, t, K, color, lo, hi, thick):
    H, W = img.shape[:2]
    if faces is not None:
        contours, _ = cv2.findContours(_silhouette(vertices, faces, R, t, K, (H, W)), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, color, thick, cv2.LINE_AA)
    c = _project(box_corners(lo, hi), R, t, K)
    if np.isfinite(c).all() and (np.abs(c) < 1e5).all():
        for a, b in _EDGES:
            cv2.line(img, tuple(np.round(c[a]).astype(int)), tuple(np.round(c[b]).astype(int)), color, thick,
                     cv2.LINE_AA)


def draw_estimate(rgb: np.ndarray, K: np.ndarray, result, R_gt: np.ndarray, t_gt: np.ndarray,
                  vertices: np.ndarray, faces: np.ndarray, bbox: Sequence[float], caption: str = "",
                  out_h: int = 360, pad: float = 1.6) -> np.ndarray:
    """The two-panel RGB uint8 image described in the module docstring (each panel ``out_h`` square: the box
    padded by ``pad``).  ``R_gt = None``: no ground truth drawn; ``faces = None``: boxes only (no contour, e.g.
    with a template's points as ``vertices``)."""
    from ..data.geometry import apply_affine, crop_affine, crop_K

    vertices = np.asarray(vertices, np.float64)
    faces = None if faces is None else np.asarray(faces, np.int64)
    lo, hi = vertices.min(0), vertices.max(0)
    x, y, w, h = (float(v) for v in bbox)
    s = max(w, h, 1.0) * pad
    A = crop_affine((x + w / 2 - s / 2, y + h / 2 - s / 2, s, s), (out_h, out_h))
    panel = cv2.warpAffine(rgb, A, (out_h, out_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    Kp = crop_K(K, A)
    left, right = panel.copy(), panel.copy()
    m = result.matches if result is not None else {}
    kp = np.asarray(m.get("kpts2d", np.zeros((0, 2))), np.float64).reshape(-1, 2)
    inl = np.asarray(m.get("inliers", np.zeros(len(kp), bool)), bool).reshape(-1)
    if len(kp):
        cols = nocs_colors(m["pts3d"], lo, hi)
        r = max(2, out_h // 90)
        for (u, v), c, good in zip(apply_affine(A, kp), cols, inl):
            p = (int(round(u)), int(round(v)))
            col = tuple(int(v_) for v_ in c)
            if good:
                cv2.circle(left, p, r, col, -1, cv2.LINE_AA)
                cv2.circle(left, p, r, (0, 0, 0), 1, cv2.LINE_AA)
            else:
                cv2.drawMarker(left, p, col, cv2.MARKER_TILTED_CROSS, 2 * r, 1)
    thick = 2
    if R_gt is not None:
        _draw_pose(right, vertices, faces, R_gt, t_gt, Kp, _GT, lo, hi, thick)
    if result is not None and result.R is not None:
        _draw_pose(right, vertices, faces, result.R, result.t, Kp, _EST, lo, hi, thick)
    img = np.concatenate([left, np.full((out_h, 4, 3), 255, np.uint8), right], 1)
    bar = np.full((40, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, f"{len(kp)} matches, {int(inl.sum())} inliers; colour = object coords", (6, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    has_pose = result is not None and result.R is not None
    legend = ("GT green, " if R_gt is not None else "") + "estimate red" + ("" if has_pose else " (no pose)")
    cv2.putText(bar, legend, (out_h + 10, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    if caption:
        cv2.putText(bar, caption[:110], (6, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([img, bar], 0)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Writes an RGB image as PNG (creating the folder)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), np.ascontiguousarray(rgb[..., ::-1])):
        raise ValueError(f"viz: could not write {p}")
    return p
