"""Coarse matching: dual softmax, mutual nearest neighbour and threshold (LoFTR's CoarseMatching)."""
from __future__ import annotations

import torch
import torch.nn as nn

from .. import ops
from ._utils import run_fp32

__all__ = ["CoarseMatcher"]


class CoarseMatcher(nn.Module):
    """Matches image tokens to object points.

    ``P = softmax_o(S) * softmax_i(S)`` with ``S`` the (cosine or sqrt-dim scaled) similarity over
    ``temperature``; a match is a mutual argmax of ``P`` with ``P >= threshold``.  With ``dense=True``
    (training) the differentiable ``P [B, N, M]`` is materialised (:func:`posematcher.ops.dual_softmax_dense`,
    for the focal loss) and the matches are read from it; otherwise the streaming kernel
    (:func:`posematcher.ops.dual_softmax_match`) gives them without materialising ``N x M``.
    Runs in float32 under autocast.

    Args:
        temperature: softmax temperature (paper: 0.1).  threshold: min confidence (paper: 0.1).
        scale: ``"cosine"`` | ``"sqrt_dim"``.  backend: ops backend.

    Forward: ``feat_i [B, N, C]``, ``feat_o [B, M, C]``, ``mask_i [B, N]``, ``mask_o [B, M]`` (optional),
    ``dense`` (default: ``self.training``) -> dict:

    * ``matches``: :class:`posematcher.ops.Matches` ``(batch, idx_i, idx_o, conf [K], obj_score [B, M])``,
      ``idx_o`` indexing ``feat_o``'s points; no gradient.
    * ``conf_matrix``: ``P [B, N, M]`` float32 with gradient (only when dense).

    Example:
        >>> f = torch.nn.functional.normalize(torch.randn(1, 10, 16), dim=-1)
        >>> out = CoarseMatcher().eval()(f, f)
        >>> bool((out["matches"].idx_i == out["matches"].idx_o).all())
        True
    """

    def __init__(self, temperature: float = 0.1, threshold: float = 0.1, scale: str = "cosine",
                 backend: str = "auto") -> None:
        super().__init__()
        self.temperature, self.threshold, self.scale, self.backend = temperature, threshold, scale, backend

    def obj_score(self, feat_i: torch.Tensor, feat_o: torch.Tensor, mask_i: torch.Tensor | None = None,
                  mask_o: torch.Tensor | None = None, dense: bool | None = None) -> torch.Tensor:
        """Pruning score ``[B, M]`` = confidence summed over the image tokens (no gradient): the column sums
        of the dense P when ``dense`` (default: training) or when the C++ core is not in use (the pure-torch
        path: same values, without the reference matcher's argmaxes), the streaming kernel's ``obj_score``
        otherwise."""
        dense = self.training if dense is None else dense
        with torch.no_grad():
            if dense or self.backend == "torch" or not ops.HAS_CORE:
                P = run_fp32(ops.dual_softmax_dense, feat_i.detach(), feat_o.detach(), self.temperature, mask_i,
                             mask_o, scale=self.scale)
                return P.sum(dim=1)
            return run_fp32(ops.dual_softmax_match, feat_i.detach(), feat_o.detach(), self.temperature, 1.0, mask_i,
                            mask_o, scale=self.scale, backend=self.backend).obj_score

    def forward(self, feat_i: torch.Tensor, feat_o: torch.Tensor, mask_i: torch.Tensor | None = None,
                mask_o: torch.Tensor | None = None, dense: bool | None = None) -> dict:
        dense = self.training if dense is None else dense
        if dense:
            P = run_fp32(ops.dual_softmax_dense, feat_i, feat_o, self.temperature, mask_i, mask_o, scale=self.scale)
            return {"conf_matrix": P, "matches": ops.matches_from_dense(P.detach(), self.threshold)}
        with torch.no_grad():
            m = run_fp32(ops.dual_softmax_match, feat_i.detach(), feat_o.detach(), self.temperature, self.threshold,
                         mask_i, mask_o, scale=self.scale, backend=self.backend)
        return {"matches": m}
