"""The IO-Layer's fused four-way linear attention as a module."""
from __future__ import annotations

import torch
from torch import nn

from ..ops.attention import EPS, io_attention

__all__ = ["IOAttention"]


class IOAttention(nn.Module):
    """The four linear attentions of one IO-Layer (image self, image <- object, object self, object <- image)
    from each modality's Q/K/V computed once (:func:`posematcher.ops.io_attention`; the C++ kernel for CPU
    float32/float64, the torch reference elsewhere; differentiable; ``torch.compile``-traceable).

    Args:
        eps: added to each normaliser. Default: 1e-6.

    Shapes:
        image ``q_i, k_i, v_i [B, N, H, D]``, object ``q_o, k_o, v_o [B, M, H, D]``, ``mask_i [B, N]``,
        ``mask_o [B, M]`` (bool, True = valid) -> ``(self_i [B, N, H, D], cross_i [B, N, H, D],
        self_o [B, M, H, D], cross_o [B, M, H, D])``.

    Example:
        >>> qi, ki, vi = (torch.randn(1, 6, 2, 4) for _ in range(3))
        >>> qo, ko, vo = (torch.randn(1, 9, 2, 4) for _ in range(3))
        >>> [tuple(t.shape) for t in IOAttention()(qi, ki, vi, qo, ko, vo)]
        [(1, 6, 2, 4), (1, 6, 2, 4), (1, 9, 2, 4), (1, 9, 2, 4)]
    """

    def __init__(self, eps: float = EPS) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, q_i: torch.Tensor, k_i: torch.Tensor, v_i: torch.Tensor, q_o: torch.Tensor,
                k_o: torch.Tensor, v_o: torch.Tensor, mask_i: torch.Tensor | None = None,
                mask_o: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return io_attention(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps=self.eps)

    def extra_repr(self) -> str:
        return f"eps={self.eps}"
