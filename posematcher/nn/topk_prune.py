"""Top-k pruning of object points by score as a module."""
from __future__ import annotations

import torch
from torch import nn

from ..ops.prune import num_kept, topk_prune

__all__ = ["TopKPrune"]


class TopKPrune(nn.Module):
    """Keeps the ``keep`` highest-scoring points and gathers tensors at them (:func:`posematcher.ops.topk_prune`:
    O(M) C++ selection ``posematcher::topk_prune`` for CPU float32/float64 scores, ``torch.compile``-traceable;
    ties to the lower index; indices sorted ascending).  Gradients of the gathered tensors flow back to the
    inputs; the score gets none.

    Args:
        keep: an int count (clamped to M) or a float fraction in (0, 1] (K = ceil(keep * M)).

    Shapes:
        ``score [B, M]``, ``*tensors [B, M, ...]`` -> ``(idx [B, K] int64, *gathered [B, K, ...])``.

    Example:
        >>> prune = TopKPrune(2)
        >>> idx, x = prune(torch.tensor([[0.1, 0.9, 0.5, 0.9]]), torch.arange(4.)[None, :, None])
        >>> idx.tolist(), x[..., 0].tolist()
        ([[1, 3]], [[1.0, 3.0]])
    """

    def __init__(self, keep: int | float) -> None:
        super().__init__()
        num_kept(keep, 1)  # validates the type and range
        self.keep = keep

    def forward(self, score: torch.Tensor, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return topk_prune(score, self.keep, *tensors)

    def extra_repr(self) -> str:
        return f"keep={self.keep}"
