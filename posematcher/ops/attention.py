"""Linear attention (Katharopoulos et al. 2020, LoFTR's form) and the IO-Layer's fused four-way attention.

Layout (LoFTR): queries ``[B, L, H, D]``, keys ``[B, S, H, D]``, values ``[B, S, H, Dv]``; masks ``[B, L]`` /
``[B, S]`` bool, True = valid.  With phi(x) = elu(x) + 1::

    out[b, l, h] = phi(q_l)^T (sum_s phi(k_s) v_s^T) / (phi(q_l) . sum_s phi(k_s) + eps),   eps = 1e-6

Masked queries give zero rows; masked keys/values do not contribute.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ._validate import check_backend, check_mask, check_tensor

__all__ = ["linear_attention", "io_attention", "linear_attention_ref", "io_attention_ref", "EPS"]

EPS = 1e-6


def _phi(x: torch.Tensor) -> torch.Tensor:
    return F.elu(x) + 1.0


def linear_attention_ref(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_mask: torch.Tensor | None = None,
                         kv_mask: torch.Tensor | None = None, eps: float = EPS) -> torch.Tensor:
    """Pure-torch reference of :func:`linear_attention` (differentiable by autograd)."""
    qp, kp = _phi(q), _phi(k)
    if q_mask is not None:
        qp = qp * q_mask[:, :, None, None].to(qp.dtype)
    if kv_mask is not None:
        m = kv_mask[:, :, None, None].to(kp.dtype)
        kp, v = kp * m, v * m
    kv = torch.einsum("bshd,bshv->bhdv", kp, v)
    z = torch.einsum("blhd,bhd->blh", qp, kp.sum(dim=1)) + eps
    return torch.einsum("blhd,bhdv->blhv", qp, kv) / z[..., None]


def io_attention_ref(q_i, k_i, v_i, q_o, k_o, v_o, mask_i=None, mask_o=None, eps: float = EPS):
    """Pure-torch reference of :func:`io_attention`: four independent linear attentions."""
    return (linear_attention_ref(q_i, k_i, v_i, mask_i, mask_i, eps),
            linear_attention_ref(q_i, k_o, v_o, mask_i, mask_o, eps),
            linear_attention_ref(q_o, k_o, v_o, mask_o, mask_o, eps),
            linear_attention_ref(q_o, k_i, v_i, mask_o, mask_i, eps))


def _check_qkv(q, k, v, q_mask, kv_mask, names=("q", "k", "v", "q_mask", "kv_mask")):
    nq, nk, nv, nqm, nkm = names
    check_tensor(q, nq, "[B, L, H, D]", 4)
    check_tensor(k, nk, "[B, S, H, D]", 4)
    check_tensor(v, nv, "[B, S, H, Dv]", 4)
    B, L, H, D = q.shape
    if k.shape[0] != B or k.shape[2] != H or k.shape[3] != D:
        raise ValueError(f"{nk}: expected shape [B, S, H, D] = [{B}, S, {H}, {D}], got {list(k.shape)}")
    if tuple(v.shape[:3]) != tuple(k.shape[:3]):
        raise ValueError(f"{nv}: expected shape [B, S, H, Dv] with [B, S, H] = {list(k.shape[:3])}, got {list(v.shape)}")
    if not (q.dtype == k.dtype == v.dtype):
        raise TypeError(f"{nq}, {nk}, {nv}: expected one dtype, got {q.dtype}, {k.dtype}, {v.dtype}")
    check_mask(q_mask, nqm, (B, L), "[B, L]")
    check_mask(kv_mask, nkm, (B, k.shape[1]), "[B, S]")


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_mask: torch.Tensor | None = None,
                     kv_mask: torch.Tensor | None = None, backend: str = "auto") -> torch.Tensor:
    """Linear attention ``[B, L, H, Dv]`` of queries ``q [B, L, H, D]`` over ``k [B, S, H, D]``, ``v [B, S, H, Dv]``.

    Args:
        q_mask: ``[B, L]`` bool, True = valid query (masked rows of the output are 0).
        kv_mask: ``[B, S]`` bool, True = valid key/value.
        backend: ``"auto"`` (C++ kernel for CPU float32/float64 when built, else torch), ``"core"``, ``"torch"``.

    Example:
        >>> q = k = v = torch.randn(1, 6, 2, 4)
        >>> linear_attention(q, k, v).shape
        torch.Size([1, 6, 2, 4])
    """
    check_backend(backend)
    _check_qkv(q, k, v, q_mask, kv_mask)
    return linear_attention_ref(q, k, v, q_mask, kv_mask)


def io_attention(q_i: torch.Tensor, k_i: torch.Tensor, v_i: torch.Tensor, q_o: torch.Tensor, k_o: torch.Tensor,
                 v_o: torch.Tensor, mask_i: torch.Tensor | None = None, mask_o: torch.Tensor | None = None,
                 backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The four attentions of one IO-Layer from each modality's Q/K/V computed once.

    Image tokens ``q_i, k_i, v_i [B, N, H, D]``, object points ``q_o, k_o, v_o [B, M, H, D]``, masks
    ``mask_i [B, N]``, ``mask_o [B, M]`` (True = valid).  Returns ``(self_i, cross_i, self_o, cross_o)``:
    image self ``[B, N, H, D]``, image <- object ``[B, N, H, D]``, object self ``[B, M, H, D]``,
    object <- image ``[B, M, H, D]``.
    """
    check_backend(backend)
    _check_qkv(q_i, k_i, v_i, mask_i, mask_i, ("q_i", "k_i", "v_i", "mask_i", "mask_i"))
    _check_qkv(q_o, k_o, v_o, mask_o, mask_o, ("q_o", "k_o", "v_o", "mask_o", "mask_o"))
    if q_i.shape[0] != q_o.shape[0] or q_i.shape[2:] != q_o.shape[2:] or v_i.shape[3] != v_o.shape[3]:
        raise ValueError(f"q_o: expected [B, M, H, D] matching q_i's B, H, D = {[q_i.shape[0], *q_i.shape[2:]]}, "
                         f"got {list(q_o.shape)}")
    return io_attention_ref(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o)
