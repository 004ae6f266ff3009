"""The 3D-refinement parametrisation: a 2D centroid offset ``dT`` and a zoom ``dz`` (PoseMatcher Sec. 3.4).

With ``p(t) = pi(K t)`` the projection of the object's centroid (the object-frame origin, the bounding-box centre
by the BOP convention) into the query crop of size ``(H, W)`` (pixels), and ``z = t[2]`` its depth (mm)::

    dT = ((u_gt - u_init) / W, (v_gt - v_init) / H)     # centroid shift in crop pixels / crop size
    dz = z_gt / z_init                                   # zoom; z' = z * dz

and the refined pose keeps the rotation (``R' = R``, object to camera) and moves the centroid to depth
``z' = z * dz`` on the ray of pixel ``p(t) + dT * (W, H)``: ``t' = z' K^-1 [u', v', 1]^T``.
:func:`apply_refinement` of :func:`refinement_targets` gives back ``t_gt`` exactly (and ``R_init``).
"""
from __future__ import annotations

import torch

from ..ops._validate import check_tensor

__all__ = ["apply_refinement", "refinement_targets", "project_centroid"]


def _check_size(image_size) -> tuple[int, int]:
    if (not isinstance(image_size, (tuple, list)) or len(image_size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in image_size)):
        raise ValueError(f"image_size: expected (H, W), two positive ints, got {image_size!r}")
    return int(image_size[0]), int(image_size[1])


def _check_pose(R, t, K, rn="R", tn="t"):
    check_tensor(R, rn, "[B, 3, 3]", 3)
    check_tensor(t, tn, "[B, 3]", 2)
    check_tensor(K, "K", "[B, 3, 3]", 3)
    B = R.shape[0]
    if tuple(R.shape) != (B, 3, 3):
        raise ValueError(f"{rn}: expected shape [B, 3, 3], got {list(R.shape)}")
    if tuple(t.shape) != (B, 3):
        raise ValueError(f"{tn}: expected shape [B, 3] = [{B}, 3], got {list(t.shape)}")
    if tuple(K.shape) != (B, 3, 3):
        raise ValueError(f"K: expected shape [B, 3, 3] = [{B}, 3, 3], got {list(K.shape)}")
    return B


def project_centroid(t: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixel ``[B, 2]`` of the object centroid ``t [B, 3]`` (camera frame, mm) through ``K [B, 3, 3]``."""
    p = torch.einsum("bij,bj->bi", K, t)
    return p[:, :2] / p[:, 2:3]


def apply_refinement(R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, dT: torch.Tensor, dz: torch.Tensor,
                     image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Applies a predicted refinement to a pose (differentiable).

    Args:
        R: ``[B, 3, 3]``, t: ``[B, 3]`` (mm) the initial object-to-camera pose.  K: ``[B, 3, 3]`` crop intrinsics.
        dT: ``[B, 2]`` centroid shift in crop pixels divided by (W, H).  dz: ``[B]`` zoom (``z' = z * dz``).
        image_size: ``(H, W)`` of the query crop.

    Returns:
        ``(R [B, 3, 3], t' [B, 3])``: the rotation is unchanged.

    Example:
        >>> K = torch.tensor([[[500., 0, 32], [0, 500, 32], [0, 0, 1]]])
        >>> R, t = torch.eye(3)[None], torch.tensor([[0., 0, 1000]])
        >>> apply_refinement(R, t, K, torch.tensor([[0.5, 0.0]]), torch.tensor([1.1]), (64, 64))[1]
        tensor([[  70.4000,    0.0000, 1100.0000]])
    """
    H, W = _check_size(image_size)
    B = _check_pose(R, t, K)
    check_tensor(dT, "dT", "[B, 2]", 2)
    check_tensor(dz, "dz", "[B]", 1)
    if tuple(dT.shape) != (B, 2):
        raise ValueError(f"dT: expected shape [B, 2] = [{B}, 2], got {list(dT.shape)}")
    if tuple(dz.shape) != (B,):
        raise ValueError(f"dz: expected shape [B] = [{B}], got {list(dz.shape)}")
    dtype = torch.promote_types(t.dtype, dT.dtype)
    t, K, dT, dz = t.to(dtype), K.to(dtype), dT.to(dtype), dz.to(dtype)
    uv = project_centroid(t, K) + dT * dT.new_tensor([W, H])
    z = t[:, 2] * dz
    ray = torch.linalg.solve(K, torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1)[..., None])[..., 0]
    return R, ray / ray[:, 2:3] * z[:, None]


def refinement_targets(R_init: torch.Tensor, t_init: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
                       K: torch.Tensor, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Training targets ``(dT [B, 2], dz [B])`` that move ``t_init`` to ``t_gt`` (the inverse of
    :func:`apply_refinement`).  Only translations enter; ``R_init``/``R_gt`` are checked, not used (3D refinement
    does not change the rotation)."""
    H, W = _check_size(image_size)
    B = _check_pose(R_init, t_init, K, "R_init", "t_init")
    _check_pose(R_gt, t_gt, K, "R_gt", "t_gt")
    if R_gt.shape[0] != B:
        raise ValueError(f"R_gt: expected batch {B} (as R_init), got {list(R_gt.shape)}")
    dT = (project_centroid(t_gt, K) - project_centroid(t_init, K)) / t_init.new_tensor([W, H])
    return dT, t_gt[:, 2] / t_init[:, 2]
