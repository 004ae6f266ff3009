"""The classical one-shot baseline: OpenCV SIFT matched against the reference views, depth back-projection, PnP.

Index (once per object): SIFT keypoints and descriptors of every reference view inside its visible mask, each
back-projected with the view's depth into the object frame.  All views' descriptors are pooled in one FLANN
kd-tree index.

Query: the same box zoom-in as :class:`PoseEstimator` (``crop_size``, ``crop_pad``), SIFT on the crop, ``k``
nearest pooled descriptors per query descriptor, and a geometry-aware ratio test: the nearest neighbour is kept
when its distance is below ``ratio`` x that of the nearest neighbour lying elsewhere on the object (more than
``distinct_frac`` x diameter away in 3D), so the same surface point seen in neighbouring views does not defeat
Lowe's test.  Then the estimator's solve stage (:func:`~posematcher.pose.estimator.solve_matches`: EPnP RANSAC +
LM), with this baseline's RANSAC settings.  Returns the same :class:`PoseResult`.

Example:
    >>> views = ReferenceViews.from_bop("data/hope_bench", obj_id=1)                    # doctest: +SKIP
    >>> res = SiftEstimator(views).estimate(rgb, K, bbox)                                # doctest: +SKIP
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..data.geometry import backproject, check_K, to_object
from ..grid import check_crop_size
from .estimator import PoseResult, solve_matches, zoom_crop
from .views import ReferenceViews, check_rgb

__all__ = ["SiftConfig", "SiftEstimator"]


@dataclass(frozen=True)
class SiftConfig:
    """Settings of the SIFT baseline (see the module docstring)."""
    crop_size: int = 256
    crop_pad: float = 1.2
    n_features: int = 1000          # per reference view and per query (0 = unlimited)
    ratio: float = 0.8
    k: int = 8
    distinct_frac: float = 0.05
    reproj_px: float = 4.0
    ransac_iters: int = 2000
    ransac_confidence: float = 0.999
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio: expected a value in (0, 1], got {self.ratio!r}")
        if self.k < 2:
            raise ValueError(f"k: expected >= 2 neighbours, got {self.k!r}")
        if not self.reproj_px > 0:
            raise ValueError(f"reproj_px: expected > 0, got {self.reproj_px!r}")
        check_crop_size(self.crop_size, "crop_size")


class SiftEstimator:
    """SIFT + depth + PnP baseline over an object's :class:`ReferenceViews` (``estimate`` as
    :meth:`PoseEstimator.estimate`)."""

    def __init__(self, views: ReferenceViews, config: SiftConfig | None = None, progress: bool = False, **kw):
        import cv2
        from tqdm import tqdm

        if not isinstance(views, ReferenceViews):
            raise TypeError(f"views: expected ReferenceViews, got {type(views).__name__}")
        self.config = config if config is not None else SiftConfig(**kw)
        self.views = views
        self._sift = cv2.SIFT_create(nfeatures=self.config.n_features)
        desc, pts, vid = [], [], []
        for i in tqdm(range(len(views)), desc="sift index", unit="view", disable=not progress, dynamic_ncols=True):
            v = views[i]
            gray = cv2.cvtColor(v.rgb, cv2.COLOR_RGB2GRAY)
            valid = v.mask & (v.depth > 0)
            kps, d = self._sift.detectAndCompute(gray, valid.astype(np.uint8) * 255)
            if d is None or not kps:
                continue
            uv = np.array([k.pt for k in kps], np.float64)
            ui = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, v.depth.shape[1] - 1)
            vi = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, v.depth.shape[0] - 1)
            ok = valid[vi, ui]
            if not ok.any():
                continue
            X = to_object(backproject(uv[ok], v.depth[vi[ok], ui[ok]], v.K), v.R, v.t)
            desc.append(d[ok].astype(np.float32))
            pts.append(X)
            vid.append(np.full(int(ok.sum()), i, np.int64))
        if not desc:
            raise ValueError(f"views: no SIFT keypoint with depth in the {len(views)} reference views of object "
                             f"{views.obj_id} (untextured object or empty masks?)")
        self.desc = np.concatenate(desc)
        self.pts3d = np.concatenate(pts)
        self.view_idx = np.concatenate(vid)
        ext = self.pts3d.max(0) - self.pts3d.min(0)
        self.diameter = float(views.diameter) if views.diameter else float(np.linalg.norm(ext))
        self._flann = cv2.flann_Index(self.desc, {"algorithm": 1, "trees": 4})   # FLANN_INDEX_KDTREE

    @property
    def num_points(self) -> int:
        return len(self.desc)

    def estimate(self, image, K, bbox=None) -> PoseResult:
        import cv2

        t_all = time.perf_counter()
        cfg = self.config
        rgb = check_rgb(image)
        K = check_K(K)
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        crop, Kc, A = zoom_crop(rgb, K, bbox, cfg.crop_size, cfg.crop_pad)
        tm["crop"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        kps, d = self._sift.detectAndCompute(cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY), None)
        kp, X, conf = np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0)
        tidx = np.zeros(0, np.int64)
        if d is not None and len(kps) > 0:
            k = min(cfg.k, len(self.desc))
            cv2.setRNGSeed(int(cfg.seed))
            idx, dist = self._flann.knnSearch(d.astype(np.float32), k, params={"checks": 64})
            dist = np.sqrt(np.maximum(dist.astype(np.float64), 0.0))      # FLANN L2 gives squared distances
            idx = idx.astype(np.int64)
            first = self.pts3d[idx[:, :1]]                                   # [Q, 1, 3]
            far = np.linalg.norm(self.pts3d[idx] - first, axis=2) > cfg.distinct_frac * self.diameter
            far[:, 0] = False
            has = far.any(1)
            j = np.argmax(far, axis=1)
            d2 = np.where(has, dist[np.arange(len(idx)), j], np.inf)
            keep = dist[:, 0] < cfg.ratio * d2
            uv = np.array([p.pt for p in kps], np.float64)
            kp, X = uv[keep], self.pts3d[idx[keep, 0]]
            conf = np.where(np.isfinite(d2[keep]), 1.0 - dist[keep, 0] / np.maximum(d2[keep], 1e-9), 1.0)
            tidx = idx[keep, 0]
        tm["model"] = (time.perf_counter() - t0) * 1e3
        res = solve_matches(kp, X, conf, Kc, A, tidx, cfg, tm)
        tm["refine"] = 0.0
        tm["total"] = (time.perf_counter() - t_all) * 1e3
        return res
