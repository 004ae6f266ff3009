"""Validation of PoseMatcher on held-out objects: coarse match precision / recall at one cell, and ADD(-S)@0.1d
of PnP poses.

* A predicted coarse match (cell ``i``, object point ``o``) is *correct* when ``o`` is visible in the query
  (``gt_visible``) and its ground-truth projection ``gt_kpts[o]`` lies less than one cell (``stride`` pixels,
  Euclidean) from the centre of cell ``i``.  Precision = correct / predicted matches; recall = ground-truth
  cells (``gt_match >= 0``) with a correct prediction / ground-truth cells.
* The pose of each sample is the estimator's PnP (:func:`posematcher.data.pnp.solve_pnp`: EPnP RANSAC with a
  ``reproj_px`` inlier threshold, LM refinement on the inliers) on its matches; fewer than its ``MIN_MATCHES`` or a
  PnP failure give no pose (counted as a failure).  ADD (ADD-S for symmetric objects) is measured on the object's
  model points, :func:`posematcher.ops.add_or_adds`, and accuracy at 0.1 of the diameter by
  :func:`posematcher.ops.accuracy_curve`.

Every function returns sums (numerator, denominator) so that shards of several processes add up.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
import torch

from ..data.pnp import solve_pnp
from ..grid import cell_centres
from ..ops import accuracy_curve, add_or_adds

__all__ = ["coarse_match_counts", "pnp_pose", "pnp_poses", "validate_posematcher", "ObjectPoints"]

# obj_id -> (model points [P, 3] in mm, symmetric); None = use the sample's template points, not symmetric.
ObjectPoints = Callable[[int], tuple[np.ndarray, bool]]


def coarse_match_counts(match_batch: torch.Tensor, match_idx_i: torch.Tensor, match_idx_o: torch.Tensor,
                        gt_kpts: torch.Tensor, gt_match: torch.Tensor, hw_c: tuple[int, int], stride: int,
                        gt_visible: torch.Tensor | None = None) -> dict[str, tuple[float, float]]:
    """Coarse precision and recall at one cell, as ``{"coarse_precision": (correct, predicted),
    "coarse_recall": (found, gt cells)}``.

    Args:
        match_batch, match_idx_i, match_idx_o: int64 ``[K]`` predicted matches (sample, cell, object point).
        gt_kpts: float ``[B, M, 2]`` ground-truth projections of the object points (pixels).
        gt_match: int64 ``[B, Nc]`` ground-truth point of each cell, -1 = none.
        hw_c: the coarse grid ``(Hc, Wc)`` with ``Hc * Wc = Nc``.
        stride: pixels per cell.
        gt_visible: optional bool ``[B, M]``.
    """
    for name, t in (("match_batch", match_batch), ("match_idx_i", match_idx_i), ("match_idx_o", match_idx_o)):
        if not isinstance(t, torch.Tensor) or t.dim() != 1 or t.dtype != torch.int64:
            raise TypeError(f"{name}: expected an int64 tensor [K], got {getattr(t, 'dtype', type(t).__name__)}")
    if not match_batch.numel() == match_idx_i.numel() == match_idx_o.numel():
        raise ValueError(f"match_batch, match_idx_i, match_idx_o: expected equal lengths, got "
                         f"{match_batch.numel()}, {match_idx_i.numel()}, {match_idx_o.numel()}")
    if gt_kpts.dim() != 3 or gt_kpts.shape[-1] != 2:
        raise ValueError(f"gt_kpts: expected shape [B, M, 2], got {list(gt_kpts.shape)}")
    B, M = gt_kpts.shape[:2]
    hc, wc = int(hw_c[0]), int(hw_c[1])
    if tuple(gt_match.shape) != (B, hc * wc):
        raise ValueError(f"gt_match: expected shape [B, Nc] = [{B}, {hc * wc}], got {list(gt_match.shape)}")
    dev = gt_kpts.device
    b, i, o = match_batch.to(dev), match_idx_i.to(dev), match_idx_o.to(dev)
    centres = cell_centres(hc, wc, stride, dev)
    err = (gt_kpts[b, o].float() - centres[i]).norm(dim=-1)
    ok = err < float(stride)
    if gt_visible is not None:
        ok = ok & gt_visible.to(dev)[b, o]
    has_gt = gt_match >= 0
    found = torch.zeros(B, hc * wc, dtype=torch.bool, device=dev)
    found[b[ok], i[ok]] = True
    return {"coarse_precision": (float(ok.sum()), float(ok.numel())),
            "coarse_recall": (float((found & has_gt.to(dev)).sum()), float(has_gt.sum()))}


def pnp_pose(pts2d: np.ndarray, pts3d: np.ndarray, K: np.ndarray, reproj_px: float = 8.0,
             iterations: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """``(R [3, 3], t [3])`` object-to-camera from 2D-3D matches, or None (no pose: fewer than
    :data:`posematcher.data.pnp.MIN_MATCHES` matches, no consensus): the estimator's
    :func:`posematcher.data.pnp.solve_pnp` (EPnP RANSAC + LM refinement on the inliers; ``seed`` seeds OpenCV's RNG
    for reproducible validation; ``iterations`` fewer than the estimator's 1,000 keep the validation fast)."""
    pts2d = np.asarray(pts2d, dtype=np.float64).reshape(-1, 2)
    pts3d = np.asarray(pts3d, dtype=np.float64).reshape(-1, 3)
    if pts2d.shape[0] != pts3d.shape[0]:
        raise ValueError(f"pts2d, pts3d: expected the same number of points, got {pts2d.shape[0]} and {pts3d.shape[0]}")
    res = solve_pnp(pts2d, pts3d, np.asarray(K, dtype=np.float64).reshape(3, 3), reproj_px=reproj_px,
                    iterations=iterations, seed=seed)
    return (res.R, res.t) if res.ok else None


def pnp_poses(pred: Mapping[str, Any], K: torch.Tensor, reproj_px: float = 8.0, iterations: int = 200,
              seed: int = 0) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """One :func:`pnp_pose` per sample from the model's ``match_batch``, ``match_kpts2d``, ``match_pts3d``."""
    b = pred["match_batch"].cpu().numpy()
    uv = pred["match_kpts2d"].detach().float().cpu().numpy()
    xyz = pred["match_pts3d"].detach().float().cpu().numpy()
    Ks = K.detach().double().cpu().numpy()
    return [pnp_pose(uv[b == s], xyz[b == s], Ks[s], reproj_px, iterations, seed) for s in range(Ks.shape[0])]


def _template_points(batch: Mapping[str, Any], s: int) -> np.ndarray:
    pts = batch["template_pts3d"][s].reshape(-1, 3)
    if "template_mask" in batch:
        pts = pts[batch["template_mask"][s].reshape(-1)]
    return pts.detach().double().cpu().numpy()


@torch.no_grad()
def validate_posematcher(model: torch.nn.Module, batches: Iterable[Mapping[str, Any]], device: torch.device,
                         object_points: ObjectPoints | None = None, reproj_px: float = 8.0,
                         iterations: int = 200, threshold: float = 0.1,
                         autocast_dtype: torch.dtype | None = None) -> dict[str, tuple[float, float]]:
    """Runs ``model`` (eval mode) over ``batches`` (docs/batch_format.md dicts with ground truth) and returns sums
    ``{"coarse_precision", "coarse_recall", "add_s_0.1d", "pnp_ok", "matches_per_sample": (num, den)}``.

    ``object_points(obj_id)`` gives the model points (mm) and the symmetry flag used by ADD(-S); without it the
    sample's template points stand in (non-symmetric).
    """
    sums: dict[str, list[float]] = {}

    def acc(name: str, num: float, den: float) -> None:
        s = sums.setdefault(name, [0.0, 0.0])
        s[0] += num
        s[1] += den

    was_training = model.training
    model.eval()
    try:
        for batch in batches:
            batch = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
            with torch.autocast(device.type, dtype=autocast_dtype or torch.bfloat16, enabled=autocast_dtype is not None):
                pred = model(batch)
            H, W = (int(x) for x in pred["image_size"])
            hc, wc = (int(x) for x in pred["hw_c"])
            for k, (n, d) in coarse_match_counts(pred["match_batch"], pred["match_idx_i"], pred["match_idx_o"],
                                                 batch["gt_kpts"], batch["gt_match"], (hc, wc), H // hc,
                                                 batch.get("gt_visible")).items():
                acc(k, n, d)
            B = batch["K"].shape[0]
            acc("matches_per_sample", float(pred["match_batch"].numel()), float(B))
            poses = pnp_poses(pred, batch["K"], reproj_px, iterations)
            R_gt, t_gt = batch["R"].double().cpu().numpy(), batch["t"].double().cpu().numpy()
            diam = batch["diameter"].double().cpu().numpy()
            for s, pose in enumerate(poses):
                acc("pnp_ok", float(pose is not None), 1.0)
                if pose is None:
                    err = np.array([np.nan])
                else:
                    if object_points is not None:
                        pts, sym = object_points(int(batch["obj_id"][s]))
                    else:
                        pts, sym = _template_points(batch, s), False
                    err = add_or_adds(np.asarray(pts, dtype=np.float64), pose[0][None], pose[1][None],
                                      R_gt[s][None], t_gt[s][None], symmetric=bool(sym))
                acc(f"add_s_{threshold:g}d", float(accuracy_curve(err, diam[s], [threshold])[0]), 1.0)
    finally:
        model.train(was_training)
    return {k: (v[0], v[1]) for k, v in sums.items()}
