"""The IO-Layer: image <-> object attention with modality-specific weights (PoseMatcher, Sec. 3.2)."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import ops
from ._utils import run_fp32

__all__ = ["IOLayer"]

_HALF = (torch.bfloat16, torch.float16)


class _Branch(nn.Module):
    """One modality's weights: fused Q/K/V projection, merge of (self, cross) messages, MLP, two LayerNorms.

    For a fixed object the update's terms that depend only on ``x`` and the self message can be computed once
    (:meth:`static_terms`, :meth:`IOLayer.prepare_object`).
    """

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.merge = nn.Linear(2 * d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(inplace=True),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def project(self, x: torch.Tensor, nhead: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x [B, L, C]`` -> Q, K, V ``[B, L, H, D]``, each contiguous: one GEMM per row block of the fused
        weight (the attention kernels take contiguous inputs; slices of one fused output would be copied)."""
        B, L, C = x.shape
        W = self.qkv.weight
        return tuple(F.linear(x, W[j * C:(j + 1) * C]).view(B, L, nhead, C // nhead) for j in range(3))

    def static_terms(self, x: torch.Tensor, self_msg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The update's terms that depend on ``x [B, L, C]`` and ``self_msg [B, L, H, D]`` only, ``[B * L, C]``
        and ``[B * L, 2C]``: the self half of ``merge`` and the ``x`` half of ``mlp[0]``."""
        B, L, C = x.shape
        s = self_msg.reshape(B * L, C).to(x.dtype)
        return F.linear(s, self.merge.weight[:, :C]), F.linear(x.reshape(B * L, C), self.mlp[0].weight[:, :C])

    def update(self, x: torch.Tensor, self_msg: torch.Tensor | None, cross_msg: torch.Tensor,
               terms: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``x + norm2(mlp([x, norm1(merge([self, cross]))]))``.  With ``terms`` = :meth:`static_terms` of
        ``(x, self_msg)`` precomputed (``self_msg`` is then not read), the concatenations become sums of GEMMs on
        the weights' column blocks (the same values to float rounding)."""
        B, L, C = x.shape
        if terms is None:  # one GEMM over each concatenation: faster than two GEMMs of half the depth
            msg = torch.cat([self_msg.reshape(B, L, C), cross_msg.reshape(B, L, C)], dim=-1).to(x.dtype)
            msg = self.norm1(self.merge(msg))
            return x + self.norm2(self.mlp(torch.cat([x, msg.to(x.dtype)], dim=-1)))
        s_term, x_term = terms
        c = cross_msg.reshape(B * L, C).to(x.dtype)
        msg = self.norm1(torch.addmm(s_term, c, self.merge.weight[:, C:].t()))
        h = torch.addmm(x_term, msg.to(x.dtype), self.mlp[0].weight[:, C:].t()).relu_()
        return x + self.norm2(self.mlp[2](h)).view(B, L, C)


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
    optional) -> ``(x_i' [B, N, C], x_o' [B, M, C])``.  For an object seen by many queries,
    :meth:`prepare_object` computes its query-independent side once and :meth:`forward_prepared` the rest.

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
        H = self.nhead
        q_i, k_i, v_i = self.image.project(x_i, H)
        q_o, k_o, v_o = self.object.project(x_o, H)
        self_i, cross_i, self_o, cross_o = run_fp32(ops.io_attention, q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o,
                                                    backend=self.backend)
        return self.image.update(x_i, self_i, cross_i), self.object.update(x_o, self_o, cross_o)

    def prepare_object(self, x_o: torch.Tensor, mask_o: torch.Tensor | None = None) -> dict:
        """The object side's query-independent work, for an object seen by many queries (inference).

        Returns ``{"x", "q", "k", "v", "terms", "mask"}``: the input ``x_o [B, M, C]``, its Q/K/V ``[B, M, H, D]``
        (float32 under autocast, as the attention runs), the :meth:`_Branch.static_terms` of ``(x_o, self_o)``
        with ``self_o`` the object self-attention, and ``mask_o``.  :meth:`forward_prepared` then gives what
        :meth:`forward` gives, to float rounding (the four attentions as separate linear attentions instead of
        the fused kernel, the concatenations as sums of GEMMs).

        Example:
            >>> layer = IOLayer(16, 2).eval()
            >>> xi, xo = torch.randn(1, 6, 16), torch.randn(1, 4, 16)
            >>> a, b = layer.forward_prepared(xi, layer.prepare_object(xo))
            >>> torch.allclose(b, layer(xi, xo)[1], atol=1e-5)
            True
        """
        # kept in float32: the attention ops run in float32 (run_fp32 would cast bf16 ones at every query)
        q_o, k_o, v_o = (t.float() if t.dtype in _HALF else t for t in self.object.project(x_o, self.nhead))
        self_o = run_fp32(ops.linear_attention, q_o, k_o, v_o, mask_o, mask_o, backend=self.backend)
        return {"x": x_o, "q": q_o, "k": k_o, "v": v_o, "terms": self.object.static_terms(x_o, self_o),
                "mask": mask_o}

    def forward_prepared(self, x_i: torch.Tensor, obj: dict, mask_i: torch.Tensor | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` with the object side from :meth:`prepare_object` (its ``mask``): per query only the
        image projections, three linear attentions (image self, image <- object, object <- image) and the
        query-dependent terms of the two updates."""
        q_i, k_i, v_i = self.image.project(x_i, self.nhead)
        q_o, k_o, v_o, mask_o = obj["q"], obj["k"], obj["v"], obj["mask"]
        att = ops.linear_attention
        self_i = run_fp32(att, q_i, k_i, v_i, mask_i, mask_i, backend=self.backend)
        cross_i = run_fp32(att, q_i, k_o, v_o, mask_i, mask_o, backend=self.backend)
        cross_o = run_fp32(att, q_o, k_i, v_i, mask_o, mask_i, backend=self.backend)
        return self.image.update(x_i, self_i, cross_i), self.object.update(obj["x"], None, cross_o, obj["terms"])
