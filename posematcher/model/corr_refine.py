"""Correlation refinement of coarse matches: sub-cell query keypoints without a trained fine matcher.

A coarse match pairs a query cell (its centre, 8 px grid) with a template point whose fine backbone feature
(1/2 resolution, sampled at the point's exact pixel when the template was built) is known.  The refined keypoint
is the soft-argmax of the cosine similarity between that feature and the query's fine map over a ``window x
window`` grid of pixels around the cell centre -- LoFTR's fine step (its spatial expectation) on the backbone's
fine features directly, with no fine transformer, so any weights can use it.

Example:
    >>> feat_f = torch.randn(1, 32, 128, 128)                        # query fine map of a 256 x 256 crop
    >>> centers = torch.tensor([[99.5, 59.5]]); obj = torch.randn(1, 32)
    >>> kp, std = correlation_refine(feat_f, (256, 256), centers, obj, window=9)
    >>> kp.shape, std.shape
    (torch.Size([1, 2]), torch.Size([1]))
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ._utils import sample_windows, spatial_expectation

__all__ = ["correlation_refine"]


def correlation_refine(feat_f: torch.Tensor, size: tuple[int, int], centers: torch.Tensor, obj_feat: torch.Tensor,
                       window: int = 9, step_px: float = 1.0, temperature: float = 0.1
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Moves each coarse keypoint to the correlation peak (soft-argmax) of its matched point's fine feature.

    Args:
        feat_f: the query's fine map ``[1, Cf, h, w]`` (any stride of an ``H x W`` crop).
        size: the crop's ``(H, W)`` in pixels.
        centers: ``[K, 2]`` float query keypoints (crop pixels, CONVENTIONS.md), e.g. the coarse cell centres.
        obj_feat: ``[K, Cf]`` the matched template points' fine features.
        window: odd number of samples per side (>= 3); the window spans ``+-(window // 2) * step_px`` pixels.
        step_px: spacing of the samples in crop pixels (> 0).
        temperature: softmax temperature on the cosine similarity (> 0; lower = closer to the arg-max).

    Returns:
        ``(kpts [K, 2], std [K])``: the refined keypoints (crop pixels, inside the window) and the heatmap's
        summed standard deviation along x and y, in pixels (a spread: lower = more certain).
    """
    if not isinstance(feat_f, torch.Tensor) or feat_f.dim() != 4 or feat_f.shape[0] != 1:
        raise ValueError(f"feat_f: expected a float tensor [1, Cf, h, w], got "
                         f"{list(feat_f.shape) if isinstance(feat_f, torch.Tensor) else type(feat_f).__name__}")
    cf = feat_f.shape[1]
    if not isinstance(centers, torch.Tensor) or centers.dim() != 2 or centers.shape[1] != 2:
        raise ValueError(f"centers: expected a float tensor [K, 2], got "
                         f"{list(centers.shape) if isinstance(centers, torch.Tensor) else type(centers).__name__}")
    if not isinstance(obj_feat, torch.Tensor) or tuple(obj_feat.shape) != (centers.shape[0], cf):
        raise ValueError(f"obj_feat: expected a float tensor [K, Cf] = [{centers.shape[0]}, {cf}], got "
                         f"{list(obj_feat.shape) if isinstance(obj_feat, torch.Tensor) else type(obj_feat).__name__}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise ValueError(f"window: expected an odd int >= 3, got {window!r}")
    if not step_px > 0:
        raise ValueError(f"step_px: expected > 0 pixels, got {step_px!r}")
    if not temperature > 0:
        raise ValueError(f"temperature: expected > 0, got {temperature!r}")
    K = centers.shape[0]
    if K == 0:
        return centers.clone(), centers.new_zeros(0)
    c = centers.float()
    win = sample_windows(feat_f.float(), c[None], window, float(step_px), size)[0]     # [K, WW, Cf]
    sim = torch.einsum("kwc,kc->kw", F.normalize(win, dim=-1), F.normalize(obj_feat.float(), dim=-1))
    e = spatial_expectation(sim / float(temperature), window)                          # [K, 3] normalised window
    half = (window // 2) * float(step_px)
    return c + e[:, :2] * half, e[:, 2] * half
