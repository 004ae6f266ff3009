"""The IO-Layer: image <-> object attention with modality-specific weights (PoseMatcher, Sec. 3.2)."""
from __future__ import annotations

import torch
import torch.nn as nn

from .. import ops
from ._utils import run_fp32

__all__ = ["IOLayer"]


class _Branch(nn.Module):
    """One modality's weights: fused Q/K/V projection, merge of (self, cross) messages, MLP, two LayerNorms."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.merge = nn.Linear(2 * d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(inplace=True),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def update(self, x: torch.Tensor, self_msg: torch.Tensor, cross_msg: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        msg = torch.cat([self_msg.reshape(B, L, C), cross_msg.reshape(B, L, C)], dim=-1).to(x.dtype)
        msg = self.norm1(self.merge(msg))
        return x + self.norm2(self.mlp(torch.cat([x, msg.to(x.dtype)], dim=-1)))


class IOLayer(nn.Module):
    """Image-Object layer.

    Image tokens ``x_i [B, N, C]`` and object points ``x_o [B, M, C]`` each get their own Q/K/V projection,
    computed once and used for both the self- and the cross-attention (the paper's cross attention
    ``softmax(Q_i K_o^T) V_o`` and ``softmax(Q_o K_i^T) V_i``; its "``... K_o``" is a typo for ``V_o``), in
    linear-attention form (:func:`posematcher.ops.io_attention`, one fused kernel for the four attentions).
    Each modality then merges its two messages (``merge: Linear(2C, C)`` over ``[self, cross]``), and updates
    LoFTR-style: ``x + norm2(mlp([x, norm1(merge([self, cross]))]))`` with its own merge/MLP/LayerNorm
    weights.  Both modalities are updated from the same input state (no sequential dependency).  Parameters:
    ``2 * 11 C^2`` (+ LayerNorms), about the same as LoFTR's self + cross pair (``2 * 10 C^2``).

    Args:
        d_model: C.  nhead: H (C divisible by H).  backend: ops backend (``"auto"`` | ``"torch"``).

    Forward: ``x_i [B, N, C]``, ``x_o [B, M, C]``, ``mask_i [B, N]``, ``mask_o [B, M]`` (bool, True = valid,
    optional) -> ``(x_i' [B, N, C], x_o' [B, M, C])``.

    Example:
        >>> layer = IOLayer(16, 2)
        >>> xi, xo = layer(torch.randn(1, 6, 16), torch.randn(1, 4, 16))
        >>> tuple(xi.shape), tuple(xo.shape)
        ((1, 6, 16), (1, 4, 16))
    """

    def __init__(self, d_model: int, nhead: int, backend: str = "auto") -> None:
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"nhead: d_model {d_model} is not divisible by nhead {nhead}")
        self.d_model, self.nhead, self.dim, self.backend = d_model, nhead, d_model // nhead, backend
        self.image = _Branch(d_model)
        self.object = _Branch(d_model)

    def forward(self, x_i: torch.Tensor, x_o: torch.Tensor, mask_i: torch.Tensor | None = None,
                mask_o: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        B, N, C = x_i.shape
        M = x_o.shape[1]
        H, D = self.nhead, self.dim
        q_i, k_i, v_i = self.image.qkv(x_i).view(B, N, 3, H, D).unbind(2)
        q_o, k_o, v_o = self.object.qkv(x_o).view(B, M, 3, H, D).unbind(2)
        self_i, cross_i, self_o, cross_o = run_fp32(ops.io_attention, q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o,
                                                    backend=self.backend)
        return self.image.update(x_i, self_i, cross_i), self.object.update(x_o, self_o, cross_o)
