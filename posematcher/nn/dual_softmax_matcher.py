"""Dual-softmax coarse matcher (LoFTR) as a module."""
from __future__ import annotations

import torch
from torch import nn

from ..ops.matching import _check, dual_softmax_dense, dual_softmax_match, matches_from_dense

__all__ = ["DualSoftmaxMatcher"]


class DualSoftmaxMatcher(nn.Module):
    """Mutual-nearest-neighbour dual-softmax matches between image tokens and object points, and the per-point
    pruning score ``obj_score = sum_i P``.

    ``dense=False`` (inference): the streaming C++ kernel (``posematcher::dual_softmax_match``, never builds the
    ``N x M`` matrix; ``torch.compile``-traceable, the match count is data-dependent) for CPU float32/float64,
    the dense torch reference elsewhere; no gradients.  ``dense=True`` (training): also returns the dense,
    differentiable ``P`` and a differentiable ``obj_score`` (the matches are taken from ``P``; under
    ``torch.compile`` that selection is data-dependent and breaks the graph).

    Args:
        temperature: softmax temperature (> 0). Default: 0.1.
        threshold: a match needs ``P >= threshold`` (in [0, 1]). Default: 0.1.
        scale: ``"cosine"`` (default) or ``"sqrt_dim"`` (LoFTR).
        The defaults are the model's coarse matching (:class:`posematcher.model.config.CoarseConfig`).
        dense: also return ``P``.

    Shapes:
        ``feat_i [B, N, C]``, ``feat_o [B, M, C]``, ``mask_i [B, N]``, ``mask_o [B, M]`` (bool, True = valid) ->
        dict with ``"batch"``, ``"idx_i"``, ``"idx_o"`` (int64 ``[K]``, sorted by (batch, idx_i)), ``"conf"``
        (``[K]``, P at the match), ``"obj_score"`` (``[B, M]``) and, with ``dense=True``, ``"P"`` (``[B, N, M]``).

    Example:
        >>> f = torch.randn(1, 10, 8)
        >>> out = DualSoftmaxMatcher(threshold=0.0)(f, f)
        >>> bool((out["idx_i"] == out["idx_o"]).all()), tuple(out["obj_score"].shape)
        (True, (1, 10))
        >>> DualSoftmaxMatcher(dense=True)(f, f)["P"].shape
        torch.Size([1, 10, 10])
    """

    def __init__(self, temperature: float = 0.1, threshold: float = 0.1, scale: str = "cosine",
                 dense: bool = False) -> None:
        super().__init__()
        _check(torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), temperature, threshold, None, None, scale)
        if not isinstance(dense, bool):
            raise TypeError(f"dense: expected a bool, got {type(dense).__name__}")
        self.temperature, self.threshold, self.scale, self.dense = float(temperature), float(threshold), scale, dense

    def forward(self, feat_i: torch.Tensor, feat_o: torch.Tensor, mask_i: torch.Tensor | None = None,
                mask_o: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        if self.dense:
            P = dual_softmax_dense(feat_i, feat_o, self.temperature, mask_i, mask_o, self.scale)
            m = matches_from_dense(P, self.threshold)
            return {"batch": m.batch, "idx_i": m.idx_i, "idx_o": m.idx_o, "conf": m.conf,
                    "obj_score": P.sum(dim=1), "P": P}
        m = dual_softmax_match(feat_i, feat_o, self.temperature, self.threshold, mask_i, mask_o, self.scale)
        return {"batch": m.batch, "idx_i": m.idx_i, "idx_o": m.idx_o, "conf": m.conf, "obj_score": m.obj_score}

    def extra_repr(self) -> str:
        return f"temperature={self.temperature}, threshold={self.threshold}, scale={self.scale!r}, dense={self.dense}"

