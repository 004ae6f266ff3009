"""Fixed sinusoidal 2D position encoding of the coarse image grid (DETR / LoFTR, with LoFTR's corrected
``div_term``)."""
from __future__ import annotations

import math

import torch
import torch.nn as nn

__all__ = ["PositionEncodingSine2D"]


class PositionEncodingSine2D(nn.Module):
    """Adds ``pe [1, C, H, W]`` to a feature map ``x [B, C, H, W]``.

    With positions x = 1..W, y = 1..H (LoFTR) and ``div_term = exp(arange(0, C/2, 2) * -ln(10000) / (C/2))``
    (LoFTR's ``temp_bug_fix=True``), channels ``4k, 4k+1, 4k+2, 4k+3`` hold ``sin(x d_k), cos(x d_k),
    sin(y d_k), cos(y d_k)``.  Any map size (no ``max_shape``); ``C`` must be a multiple of 4.

    Example:
        >>> pe = PositionEncodingSine2D(8)
        >>> pe(torch.zeros(1, 8, 2, 3)).shape
        torch.Size([1, 8, 2, 3])
    """

    def __init__(self, d_model: int) -> None:
        super().__init__()
        if d_model % 4:
            raise ValueError(f"d_model: expected a multiple of 4, got {d_model}")
        self.d_model = d_model

    def encoding(self, h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
        """The encoding ``[1, C, h, w]``."""
        c = self.d_model
        k = torch.arange(0, c // 2, 2, device=device, dtype=torch.float32)
        div = torch.exp(k * (-math.log(10000.0) / (c // 2)))
        y = torch.arange(1, h + 1, device=device, dtype=torch.float32)[None, :, None] * div[:, None, None]
        x = torch.arange(1, w + 1, device=device, dtype=torch.float32)[None, None, :] * div[:, None, None]
        pe = torch.empty(c, h, w, device=device, dtype=torch.float32)
        pe[0::4] = torch.sin(x).expand(-1, h, w)
        pe[1::4] = torch.cos(x).expand(-1, h, w)
        pe[2::4] = torch.sin(y).expand(-1, h, w)
        pe[3::4] = torch.cos(y).expand(-1, h, w)
        return pe[None].to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.d_model:
            raise ValueError(f"x: expected shape [B, {self.d_model}, H, W], got {list(x.shape)}")
        return x + self.encoding(x.shape[2], x.shape[3], x.device, x.dtype)
