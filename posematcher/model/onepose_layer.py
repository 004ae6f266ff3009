"""The OnePose++ / LoFTR shared-weight self + cross attention layer (the IO-Layer's ablation baseline)."""
from __future__ import annotations

import torch
import torch.nn as nn

from .encoder_layer import EncoderLayer

__all__ = ["OnePoseLayer"]


class OnePoseLayer(nn.Module):
    """A ``self`` then a ``cross`` :class:`EncoderLayer`, each shared by both modalities (LoFTR order: the
    object's cross-attention reads the image tokens already updated by theirs).

    Forward: ``x_i [B, N, C]``, ``x_o [B, M, C]``, ``mask_i [B, N]``, ``mask_o [B, M]`` (optional) ->
    ``(x_i' [B, N, C], x_o' [B, M, C])``.

    Example:
        >>> layer = OnePoseLayer(16, 2)
        >>> xi, xo = layer(torch.randn(1, 6, 16), torch.randn(1, 4, 16))
        >>> tuple(xi.shape), tuple(xo.shape)
        ((1, 6, 16), (1, 4, 16))
    """

    def __init__(self, d_model: int, nhead: int, backend: str = "auto") -> None:
        super().__init__()
        self.self_layer = EncoderLayer(d_model, nhead, backend)
        self.cross_layer = EncoderLayer(d_model, nhead, backend)

    def forward(self, x_i: torch.Tensor, x_o: torch.Tensor, mask_i: torch.Tensor | None = None,
                mask_o: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        x_i = self.self_layer(x_i, x_i, mask_i, mask_i)
        x_o = self.self_layer(x_o, x_o, mask_o, mask_o)
        x_i = self.cross_layer(x_i, x_o, mask_i, mask_o)
        x_o = self.cross_layer(x_o, x_i, mask_o, mask_i)
        return x_i, x_o
