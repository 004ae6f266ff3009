"""LoFTR's transformer encoder layer (linear attention), the building block of :class:`OnePoseLayer`."""
from __future__ import annotations

import torch
import torch.nn as nn

from .. import ops
from ._utils import run_fp32

__all__ = ["EncoderLayer"]


class EncoderLayer(nn.Module):
    """``x + norm2(mlp([x, norm1(merge(attn(q(x), k(src), v(src))))]))`` (LoFTR ``LoFTREncoderLayer``).

    Args:
        d_model: C.  nhead: H (C divisible by H).  backend: the ops backend (``"auto"`` or ``"torch"``).

    Forward: ``x [B, L, C]``, ``source [B, S, C]``, ``x_mask [B, L]``, ``source_mask [B, S]`` (bool, True =
    valid, optional) -> ``[B, L, C]``.  Self-attention when ``source is x``.

    Example:
        >>> layer = EncoderLayer(16, 2)
        >>> layer(torch.randn(1, 5, 16), torch.randn(1, 7, 16)).shape
        torch.Size([1, 5, 16])
    """

    def __init__(self, d_model: int, nhead: int, backend: str = "auto") -> None:
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"nhead: d_model {d_model} is not divisible by nhead {nhead}")
        self.nhead, self.dim, self.backend = nhead, d_model // nhead, backend
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(inplace=True),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor, x_mask: torch.Tensor | None = None,
                source_mask: torch.Tensor | None = None) -> torch.Tensor:
        B, L, _ = x.shape
        S = source.shape[1]
        q = self.q_proj(x).view(B, L, self.nhead, self.dim)
        k = self.k_proj(source).view(B, S, self.nhead, self.dim)
        v = self.v_proj(source).view(B, S, self.nhead, self.dim)
        msg = run_fp32(ops.linear_attention, q, k, v, x_mask, source_mask, backend=self.backend)
        msg = self.norm1(self.merge(msg.reshape(B, L, -1).to(x.dtype)))
        msg = self.norm2(self.mlp(torch.cat([x, msg.to(x.dtype)], dim=-1)))
        return x + msg
