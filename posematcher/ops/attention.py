"""Linear attention (Katharopoulos et al. 2020, LoFTR's form) and the IO-Layer's fused four-way attention.

Layout (LoFTR): queries ``[B, L, H, D]``, keys ``[B, S, H, D]``, values ``[B, S, H, Dv]``; masks ``[B, L]`` /
``[B, S]`` bool, True = valid.  With phi(x) = elu(x) + 1::

    out[b, l, h] = phi(q_l)^T (sum_s phi(k_s) v_s^T) / (phi(q_l) . sum_s phi(k_s) + eps),   eps = 1e-6

Masked queries give zero rows; masked keys/values do not contribute.

The C++ path (``posematcher._core``, csrc/linear_attention.h) runs for CPU float32/float64 tensors: forward and
backward kernels behind :class:`torch.autograd.Function` s (first-order gradients only; double backward raises).
Each forward saves the small per-head ``[KV | Ksum]`` matrix ``[B, H, D, Dv + 1]`` and its outputs; the
backward recomputes phi(q), phi(k) from the inputs.  It uses ``torch.get_num_threads()`` threads, and its
results do not depend on that number.  Unlike the torch path, which propagates them, NaN/Inf in the inputs (or
in the output gradients, in the backward) raise ``ValueError`` on the C++ path.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ._validate import check_backend, check_mask, check_tensor, use_core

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


def _np(t: torch.Tensor | None):
    """Zero-copy NumPy view of a contiguous CPU tensor (None stays None)."""
    return None if t is None else t.detach().numpy()


class _LinearAttentionCore(torch.autograd.Function):
    """linear_attention through posematcher._core (inputs already validated and contiguous)."""

    @staticmethod
    def forward(ctx, q, k, v, q_mask, kv_mask):
        from ._core import require_core

        out, kv = require_core().linear_attention_fwd(_np(q), _np(k), _np(v), _np(q_mask), _np(kv_mask), EPS,
                                                      torch.get_num_threads())
        out = torch.from_numpy(out)
        ctx.save_for_backward(q, k, v, q_mask, kv_mask, out)
        ctx.kv = torch.from_numpy(kv)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        from ._core import require_core

        q, k, v, q_mask, kv_mask, out = ctx.saved_tensors
        dq, dk, dv = require_core().linear_attention_bwd(
            _np(q), _np(k), _np(v), _np(q_mask), _np(kv_mask), _np(out), _np(ctx.kv), _np(grad_out.contiguous()),
            EPS, torch.get_num_threads())
        return torch.from_numpy(dq), torch.from_numpy(dk), torch.from_numpy(dv), None, None


class _IOAttentionCore(torch.autograd.Function):
    """io_attention through posematcher._core (inputs already validated and contiguous)."""

    @staticmethod
    def forward(ctx, q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o):
        from ._core import require_core

        ctx.set_materialize_grads(False)  # an unused output's gradient stays None: the kernel skips it
        *outs, kv_i, kv_o = require_core().io_attention_fwd(
            _np(q_i), _np(k_i), _np(v_i), _np(q_o), _np(k_o), _np(v_o), _np(mask_i), _np(mask_o), EPS,
            torch.get_num_threads())
        outs = tuple(torch.from_numpy(o) for o in outs)
        ctx.save_for_backward(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, *outs)
        ctx.kv = (torch.from_numpy(kv_i), torch.from_numpy(kv_o))
        return outs

    @staticmethod
    @once_differentiable
    def backward(ctx, *grads):
        from ._core import require_core

        saved = ctx.saved_tensors
        if all(g is None for g in grads):
            return (None,) * 8
        gs = [None if g is None else _np(g.contiguous()) for g in grads]
        d = require_core().io_attention_bwd(*(_np(t) for t in saved), _np(ctx.kv[0]), _np(ctx.kv[1]), *gs, EPS,
                                            torch.get_num_threads())
        return (*(torch.from_numpy(x) for x in d), None, None)


def _contig(*ts: torch.Tensor | None) -> tuple:
    return tuple(None if t is None else t.contiguous() for t in ts)


def _degenerate(q: torch.Tensor, v: torch.Tensor) -> bool:
    """H, D or Dv = 0: the kernel refuses these shapes; 'auto' leaves them to the reference."""
    return min(q.shape[2], q.shape[3], v.shape[3]) == 0


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_mask: torch.Tensor | None = None,
                     kv_mask: torch.Tensor | None = None, backend: str = "auto") -> torch.Tensor:
    """Linear attention ``[B, L, H, Dv]`` of queries ``q [B, L, H, D]`` over ``k [B, S, H, D]``, ``v [B, S, H, Dv]``.

    Args:
        q_mask: ``[B, L]`` bool, True = valid query (masked rows of the output are 0).
        kv_mask: ``[B, S]`` bool, True = valid key/value.
        backend: ``"auto"`` (C++ kernel for CPU float32/float64 when built, else torch), ``"core"``, ``"torch"``.

    The C++ path is differentiable in q, k, v (first order) and runs on ``torch.get_num_threads()`` threads.

    Example:
        >>> q = k = v = torch.randn(1, 6, 2, 4)
        >>> linear_attention(q, k, v).shape
        torch.Size([1, 6, 2, 4])
    """
    check_backend(backend)
    _check_qkv(q, k, v, q_mask, kv_mask)
    if backend == "auto" and _degenerate(q, v):
        return linear_attention_ref(q, k, v, q_mask, kv_mask)
    if use_core(backend, q, k, v, q_mask, kv_mask):
        return _LinearAttentionCore.apply(*_contig(q, k, v, q_mask, kv_mask))
    return linear_attention_ref(q, k, v, q_mask, kv_mask)


def io_attention(q_i: torch.Tensor, k_i: torch.Tensor, v_i: torch.Tensor, q_o: torch.Tensor, k_o: torch.Tensor,
                 v_o: torch.Tensor, mask_i: torch.Tensor | None = None, mask_o: torch.Tensor | None = None,
                 backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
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
        return io_attention_ref(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o)
    if use_core(backend, q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o):
        return _IOAttentionCore.apply(*_contig(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o))
    return io_attention_ref(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o)
