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

__all__ = ["correlation_refine", "coarse_expectation"]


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


def coarse_expectation(feat_i: torch.Tensor, hw_c: tuple[int, int], stride: int, idx_i: torch.Tensor,
                       feat_o: torch.Tensor, temperature: float = 0.1, scale: str = "cosine") -> torch.Tensor:
    """Sub-cell keypoints of coarse matches from the coarse features themselves: for each match, the softmax of
    its template point's similarity to the 3 x 3 query cells around the matched one (the matcher's similarity
    over ``temperature``; cells off the grid left out), and the keypoint is the weighted mean of their centres.

    Args:
        feat_i: ``[Nc, C]`` the query cells' features after the last IO-Layer (row-major ``hc x wc`` grid).
        hw_c: ``(hc, wc)``.  stride: cell size in crop pixels.
        idx_i: ``[K]`` int64 matched query cells.  feat_o: ``[K, C]`` the matched points' features.
        temperature: > 0 (the coarse matcher's, 0.1, by default).  scale: ``"cosine"`` | ``"sqrt_dim"``.

    Returns:
        ``[K, 2]`` float32 keypoints (crop pixels, within a cell of the matched cell's centre).

    Example:
        >>> f = torch.randn(16, 8); k = coarse_expectation(f, (4, 4), 8, torch.tensor([5]), f[5:6])
        >>> k.shape
        torch.Size([1, 2])
    """
    from ..grid import cell_centres

    hc, wc = int(hw_c[0]), int(hw_c[1])
    if not isinstance(feat_i, torch.Tensor) or feat_i.dim() != 2 or feat_i.shape[0] != hc * wc:
        raise ValueError(f"feat_i: expected a float tensor [hc * wc, C] = [{hc * wc}, C], got "
                         f"{list(feat_i.shape) if isinstance(feat_i, torch.Tensor) else type(feat_i).__name__}")
    C = feat_i.shape[1]
    if not isinstance(idx_i, torch.Tensor) or idx_i.dim() != 1 or idx_i.dtype != torch.int64:
        raise ValueError(f"idx_i: expected an int64 tensor [K], got "
                         f"{(list(idx_i.shape), idx_i.dtype) if isinstance(idx_i, torch.Tensor) else type(idx_i).__name__}")
    K = idx_i.shape[0]
    if not isinstance(feat_o, torch.Tensor) or tuple(feat_o.shape) != (K, C):
        raise ValueError(f"feat_o: expected a float tensor [K, C] = [{K}, {C}], got "
                         f"{list(feat_o.shape) if isinstance(feat_o, torch.Tensor) else type(feat_o).__name__}")
    if K and (int(idx_i.min()) < 0 or int(idx_i.max()) >= hc * wc):
        raise ValueError(f"idx_i: expected cells in [0, {hc * wc}), got {int(idx_i.min())}..{int(idx_i.max())}")
    if not temperature > 0:
        raise ValueError(f"temperature: expected > 0, got {temperature!r}")
    if scale not in ("cosine", "sqrt_dim"):
        raise ValueError(f"scale: expected 'cosine' or 'sqrt_dim', got {scale!r}")
    centers = cell_centres(hc, wc, stride, feat_i.device, torch.float32)
    if K == 0:
        return centers[:0].clone()
    r, c = idx_i // wc, idx_i % wc
    d = torch.tensor([-1, 0, 1], device=idx_i.device)
    rr = (r[:, None, None] + d[None, :, None]).expand(K, 3, 3).reshape(K, 9)
    cc = (c[:, None, None] + d[None, None, :]).expand(K, 3, 3).reshape(K, 9)
    valid = (rr >= 0) & (rr < hc) & (cc >= 0) & (cc < wc)
    nb = (rr.clamp(0, hc - 1) * wc + cc.clamp(0, wc - 1))                              # [K, 9]
    fi, fo = feat_i.float(), feat_o.float()
    if scale == "cosine":
        fi, fo = F.normalize(fi, dim=-1), F.normalize(fo, dim=-1)
    else:
        fi, fo = fi / C ** 0.25, fo / C ** 0.25
    s = torch.einsum("knc,kc->kn", fi[nb], fo) / float(temperature)
    w = torch.softmax(s.masked_fill(~valid, float("-inf")), dim=1)                     # the matched cell is valid
    return torch.einsum("kn,knd->kd", w, centers[nb])
