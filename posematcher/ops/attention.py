"""Linear attention (Katharopoulos et al. 2020, LoFTR's form) and the IO-Layer's fused four-way attention.

Layout (LoFTR): queries ``[B, L, H, D]``, keys ``[B, S, H, D]``, values ``[B, S, H, Dv]``; masks ``[B, L]`` /
``[B, S]`` bool, True = valid.  With phi(x) = elu(x) + 1::

    out[b, l, h] = phi(q_l)^T (sum_s phi(k_s) v_s^T) / (phi(q_l) . sum_s phi(k_s) + eps),   eps = 1e-6

Masked queries give zero rows; masked keys/values do not contribute.

The C++ path (``posematcher._core``, csrc/linear_attention.h) runs for CPU float32/float64 tensors: forward and
backward kernels as ``torch.library`` custom ops (:mod:`posematcher.ops.library`, so ``torch.compile`` traces
them) behind :class:`torch.autograd.Function` s in eager mode (first-order gradients only; double backward
raises).  Under ``torch.compile`` the wrappers call the custom op directly (Dynamo cannot trace an
autograd.Function given one tensor twice, as in self-attention); its registered autograd calls the same backward
helper as the Function.
Each forward saves the small per-head ``[KV | Ksum]`` matrix ``[B, H, D, Dv + 1]`` and its outputs; the
backward recomputes phi(q), phi(k) from the inputs.  It uses ``torch.get_num_threads()`` threads, and its
results do not depend on that number.  Unlike the torch path, which propagates them, NaN/Inf in the inputs (or
in the output gradients, in the backward) raise ``ValueError`` on the C++ path.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from . import library
from ._validate import check_backend, check_mask, check_tensor, use_core

__all__ = ["linear_attention", "io_attention", "linear_attention_ref", "io_attention_ref", "EPS"]

EPS = 1e-6


def _phi(x: torch.Tensor) -> torch.Tensor:
    return F.elu(x) + 1.0


def linear_attention_ref(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_mask: torch.Tensor | None = None,
                         kv_mask: torch.Tensor | None = None, eps: float = EPS) -> torch.Tensor:
    """Pure-torch reference of :func:`linear_attention` (differentiable by autograd).  Returns a contiguous
    ``[B, L, H, Dv]`` tensor, as the kernel does (the einsum's own result is ``[B, H, L, Dv]`` in memory, and
    LoFTR's layers ``.view`` the attention output)."""
    qp, kp = _phi(q), _phi(k)
    if q_mask is not None:
        qp = qp * q_mask[:, :, None, None].to(qp.dtype)
    if kv_mask is not None:
        m = kv_mask[:, :, None, None].to(kp.dtype)
        kp, v = kp * m, v * m
    kv = torch.einsum("bshd,bshv->bhdv", kp, v)
    z = torch.einsum("blhd,bhd->blh", qp, kp.sum(dim=1)) + eps
    return (torch.einsum("blhd,bhdv->blhv", qp, kv) / z[..., None]).contiguous()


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


class _LinearAttentionCore(torch.autograd.Function):
    """linear_attention through the ``posematcher::linear_attention`` custom op (inputs validated, contiguous);
    the backward is :func:`posematcher.ops.library.linear_attention_backward`, the op's registered autograd."""

    @staticmethod
    def forward(ctx, q, k, v, q_mask, kv_mask, eps):
        out, kv = library.call("linear_attention", q, k, v, q_mask, kv_mask, eps)
        ctx.save_for_backward(q, k, v, q_mask, kv_mask, out, kv)
        ctx.eps = eps
        return out

    @staticmethod
    def backward(ctx, grad_out):
        q, k, v, q_mask, kv_mask, out, kv = ctx.saved_tensors
        return (*library.linear_attention_backward(q, k, v, q_mask, kv_mask, out, kv, grad_out, ctx.eps),
                None, None, None)


class _IOAttentionCore(torch.autograd.Function):
    """io_attention through the ``posematcher::io_attention`` custom op (inputs validated, contiguous); the
    backward is :func:`posematcher.ops.library.io_attention_backward`, the op's registered autograd."""

    @staticmethod
    def forward(ctx, q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps):
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None: the kernel skips it
        *outs, kv_i, kv_o = library.call("io_attention", q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps)
        ctx.save_for_backward(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, *outs, kv_i, kv_o)
        ctx.eps = eps
        return tuple(outs)

    @staticmethod
    def backward(ctx, *grads):
        saved = ctx.saved_tensors
        d = library.io_attention_backward(saved[:12], saved[12], saved[13], grads, ctx.eps)
        return (*d, None, None, None)


def _contig(*ts: torch.Tensor | None) -> tuple:
    return tuple(None if t is None else t.contiguous() for t in ts)


def _degenerate(q: torch.Tensor, v: torch.Tensor) -> bool:
    """H, D or Dv = 0: the kernel refuses these shapes; 'auto' leaves them to the reference."""
    return min(q.shape[2], q.shape[3], v.shape[3]) == 0


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_mask: torch.Tensor | None = None,
                     kv_mask: torch.Tensor | None = None, backend: str = "auto", eps: float = EPS) -> torch.Tensor:
    """Linear attention ``[B, L, H, Dv]`` of queries ``q [B, L, H, D]`` over ``k [B, S, H, D]``, ``v [B, S, H, Dv]``.

    Args:
        q_mask: ``[B, L]`` bool, True = valid query (masked rows of the output are 0).
        kv_mask: ``[B, S]`` bool, True = valid key/value.
        backend: ``"auto"`` (C++ kernel for CPU float32/float64 when built, else torch), ``"core"``, ``"torch"``.
        eps: added to the normaliser (LoFTR: 1e-6).

    The C++ path is differentiable in q, k, v (first order) and runs on ``torch.get_num_threads()`` threads.

    Example:
        >>> q = k = v = torch.randn(1, 6, 2, 4)
        >>> linear_attention(q, k, v).shape
        torch.Size([1, 6, 2, 4])
    """
    check_backend(backend)
    _check_qkv(q, k, v, q_mask, kv_mask)
    if backend == "auto" and _degenerate(q, v):
        return linear_attention_ref(q, k, v, q_mask, kv_mask, eps)
    if use_core(backend, q, k, v, q_mask, kv_mask):
        if torch.compiler.is_compiling():  # traced: the op and its registered autograd (same backward helper)
            return torch.ops.posematcher.linear_attention(*_contig(q, k, v, q_mask, kv_mask), float(eps))[0]
        return _LinearAttentionCore.apply(*_contig(q, k, v, q_mask, kv_mask), float(eps))
    return linear_attention_ref(q, k, v, q_mask, kv_mask, eps)


def io_attention(q_i: torch.Tensor, k_i: torch.Tensor, v_i: torch.Tensor, q_o: torch.Tensor, k_o: torch.Tensor,
                 v_o: torch.Tensor, mask_i: torch.Tensor | None = None, mask_o: torch.Tensor | None = None,
                 backend: str = "auto", eps: float = EPS
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The four attentions of one IO-Layer from each modality's Q/K/V computed once.

    Image tokens ``q_i, k_i, v_i [B, N, H, D]``, object points ``q_o, k_o, v_o [B, M, H, D]``, masks
    ``mask_i [B, N]``, ``mask_o [B, M]`` (True = valid).  Returns ``(self_i, cross_i, self_o, cross_o)``:
    image self ``[B, N, H, D]``, image <- object ``[B, N, H, D]``, object self ``[B, M, H, D]``,
    object <- image ``[B, M, H, D]``.  (Values may have their own width Dv, equal for both modalities.)

    The C++ path computes each modality's phi(Q), phi(K), KV and Ksum once (the reference does four separate
    attentions); it is differentiable in the six inputs (first order), and an output whose gradient is unused
    costs nothing in the backward.  ``backend`` as in :func:`linear_attention`.

    Example:
        >>> qi, ki, vi = (torch.randn(1, 6, 2, 4) for _ in range(3))
        >>> qo, ko, vo = (torch.randn(1, 9, 2, 4) for _ in range(3))
        >>> [tuple(t.shape) for t in io_attention(qi, ki, vi, qo, ko, vo)]
        [(1, 6, 2, 4), (1, 6, 2, 4), (1, 9, 2, 4), (1, 9, 2, 4)]
    """
    check_backend(backend)
    _check_qkv(q_i, k_i, v_i, mask_i, mask_i, ("q_i", "k_i", "v_i", "mask_i", "mask_i"))
    _check_qkv(q_o, k_o, v_o, mask_o, mask_o, ("q_o", "k_o", "v_o", "mask_o", "mask_o"))
    if q_i.shape[0] != q_o.shape[0] or q_i.shape[2:] != q_o.shape[2:] or v_i.shape[3] != v_o.shape[3]:
        raise ValueError(f"q_o: expected [B, M, H, D] matching q_i's B, H, D = {[q_i.shape[0], *q_i.shape[2:]]}, "
                         f"got {list(q_o.shape)}")
    for name, kt, qt, n in (("k_i", k_i, q_i, "N"), ("k_o", k_o, q_o, "M")):
        if kt.shape[1] != qt.shape[1]:
            raise ValueError(f"{name}: expected shape [B, {n}, H, D] with {n} = {qt.shape[1]} (as the queries), "
                             f"got {list(kt.shape)}")
    if q_i.dtype != q_o.dtype:
        raise TypeError(f"q_o: expected the image inputs' dtype {q_i.dtype}, got {q_o.dtype}")
    if backend == "auto" and _degenerate(q_i, v_i):
        return io_attention_ref(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps)
    if use_core(backend, q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o):
        if torch.compiler.is_compiling():  # traced: the op and its registered autograd (same backward helper)
            return tuple(torch.ops.posematcher.io_attention(*_contig(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o),
                                                            float(eps))[:4])
        return _IOAttentionCore.apply(*_contig(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o), float(eps))
    return io_attention_ref(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps)
