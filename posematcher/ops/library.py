"""The C++ kernels as ``torch.library`` custom ops (``posematcher::*``), so ``torch.compile`` traces them.

Each op has a real CPU implementation (``posematcher._core``), a fake (meta) implementation giving output shapes
and dtypes without running the kernel, and, for the differentiable ones, a registered autograd formula.  The
eager wrappers in :mod:`posematcher.ops.attention`, :mod:`~posematcher.ops.matching` and
:mod:`~posematcher.ops.prune` call these ops while ``torch.compile`` traces and the ops' implementation
functions directly in eager mode (:func:`call`: a Python custom op's first call imports ``torch._dynamo``, ~3 s and
~70 MB), and the attention autograd (the ``autograd.Function`` s and
``register_autograd``) share one backward helper each (:func:`linear_attention_backward`,
:func:`io_attention_backward`) over the backward ops, so eager and compiled code run the same functions.

Ops (tensors contiguous CPU float32/float64; masks bool, True = valid):

* ``posematcher::linear_attention(q [B,L,H,D], k [B,S,H,D], v [B,S,H,Dv], q_mask [B,L]?, kv_mask [B,S]?, eps)
  -> (out [B,L,H,Dv], kv [B,H,D,Dv+1])`` (``kv`` = the saved ``[KV | Ksum]``, needed by the backward),
  ``posematcher::linear_attention_backward(q, k, v, q_mask?, kv_mask?, out, kv, grad_out, eps) -> (dq, dk, dv)``;
* ``posematcher::io_attention(q_i, k_i, v_i, q_o, k_o, v_o, mask_i?, mask_o?, eps)
  -> (self_i, cross_i, self_o, cross_o, kv_i, kv_o)`` and ``posematcher::io_attention_backward``;
* ``posematcher::dual_softmax_match(feat_i, feat_o, temperature, threshold, mask_i?, mask_o?, scale)
  -> (batch [K], idx_i [K], idx_o [K], conf [K], obj_score [B, M])`` (K data-dependent; no gradient);
* ``posematcher::topk_prune(score [B, M], k) -> idx [B, k]`` int64 sorted ascending (the selection only; raises
  ValueError on NaN scores; no gradient).

Nothing is registered when the extension is not built (``HAS_CORE`` False); the wrappers then use the torch
references.  Importing this module registers the ops; it sets no global flags.
"""
from __future__ import annotations

import torch

from ._core import HAS_CORE, require_core

__all__ = ["HAS_CORE", "call", "linear_attention_backward", "io_attention_backward", "OPS"]

OPS = ("posematcher::linear_attention", "posematcher::linear_attention_backward", "posematcher::io_attention",
       "posematcher::io_attention_backward", "posematcher::dual_softmax_match", "posematcher::topk_prune")

Tensor = torch.Tensor


def _np(t: Tensor | None):
    """Zero-copy NumPy view of a CPU tensor (made contiguous; None stays None)."""
    return None if t is None else t.detach().contiguous().numpy()


def _t(a) -> Tensor:
    return torch.from_numpy(a)


# The kernels' plain implementations: the custom ops' bodies, also called directly by the eager wrappers (a Python
# custom op's first call imports torch._dynamo, ~3 s and ~70 MB, which eager users should not pay).

def linear_attention_fwd_impl(q, k, v, q_mask, kv_mask, eps):
    out, kv = require_core().linear_attention_fwd(_np(q), _np(k), _np(v), _np(q_mask), _np(kv_mask), eps,
                                                  torch.get_num_threads())
    return _t(out), _t(kv)


def linear_attention_bwd_impl(q, k, v, q_mask, kv_mask, out, kv, grad_out, eps):
    dq, dk, dv = require_core().linear_attention_bwd(_np(q), _np(k), _np(v), _np(q_mask), _np(kv_mask), _np(out),
                                                     _np(kv), _np(grad_out), eps, torch.get_num_threads())
    return _t(dq), _t(dk), _t(dv)


def io_attention_fwd_impl(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps):
    outs = require_core().io_attention_fwd(_np(q_i), _np(k_i), _np(v_i), _np(q_o), _np(k_o), _np(v_o), _np(mask_i),
                                           _np(mask_o), eps, torch.get_num_threads())
    return tuple(_t(o) for o in outs)


def io_attention_bwd_impl(*args):
    *ts, eps = args
    d = require_core().io_attention_bwd(*(_np(t) for t in ts), eps, torch.get_num_threads())
    return tuple(_t(x) for x in d)


def dual_softmax_match_impl(feat_i, feat_o, temperature, threshold, mask_i, mask_o, scale):
    out = require_core().dual_softmax_match(_np(feat_i), _np(feat_o), temperature, threshold, _np(mask_i),
                                            _np(mask_o), scale, torch.get_num_threads())
    return tuple(_t(x) for x in out)


def topk_prune_impl(score, k):
    return _t(require_core().topk_prune(_np(score), k, torch.get_num_threads()))


def call(name: str, *args, op: bool = False):
    """``torch.ops.posematcher.<name>(*args)`` while ``torch.compile`` traces (or with ``op=True``: inside the ops'
    registered autograd, which AOT autograd may trace with fake tensors), else its implementation directly (the
    same function the op runs)."""
    if op or torch.compiler.is_compiling():
        return getattr(torch.ops.posematcher, name)(*args)
    return _IMPLS[name](*args)


_IMPLS = {"linear_attention": linear_attention_fwd_impl, "linear_attention_backward": linear_attention_bwd_impl,
          "io_attention": io_attention_fwd_impl, "io_attention_backward": io_attention_bwd_impl,
          "dual_softmax_match": dual_softmax_match_impl, "topk_prune": topk_prune_impl}


if HAS_CORE:
    # ---------------------------------------------------------------- linear attention
    @torch.library.custom_op("posematcher::linear_attention", mutates_args=(), device_types="cpu")
    def _linear_attention(q: Tensor, k: Tensor, v: Tensor, q_mask: Tensor | None, kv_mask: Tensor | None,
                          eps: float) -> tuple[Tensor, Tensor]:
        return linear_attention_fwd_impl(q, k, v, q_mask, kv_mask, eps)

    @_linear_attention.register_fake
    def _(q, k, v, q_mask, kv_mask, eps):
        B, L, H, D = q.shape
        dv = v.shape[3]
        return q.new_empty(B, L, H, dv), q.new_empty(B, H, D, dv + 1)

    @torch.library.custom_op("posematcher::linear_attention_backward", mutates_args=(), device_types="cpu")
    def _linear_attention_backward(q: Tensor, k: Tensor, v: Tensor, q_mask: Tensor | None, kv_mask: Tensor | None,
                                   out: Tensor, kv: Tensor, grad_out: Tensor,
                                   eps: float) -> tuple[Tensor, Tensor, Tensor]:
        return linear_attention_bwd_impl(q, k, v, q_mask, kv_mask, out, kv, grad_out, eps)

    @_linear_attention_backward.register_fake
    def _(q, k, v, q_mask, kv_mask, out, kv, grad_out, eps):
        return torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)

    # ---------------------------------------------------------------- IO attention
    @torch.library.custom_op("posematcher::io_attention", mutates_args=(), device_types="cpu")
    def _io_attention(q_i: Tensor, k_i: Tensor, v_i: Tensor, q_o: Tensor, k_o: Tensor, v_o: Tensor,
                      mask_i: Tensor | None, mask_o: Tensor | None,
                      eps: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        return io_attention_fwd_impl(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps)

    @_io_attention.register_fake
    def _(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, eps):
        B, N, H, D = q_i.shape
        M, dv = q_o.shape[1], v_i.shape[3]
        return (q_i.new_empty(B, N, H, dv), q_i.new_empty(B, N, H, dv), q_i.new_empty(B, M, H, dv),
                q_i.new_empty(B, M, H, dv), q_i.new_empty(B, H, D, dv + 1), q_i.new_empty(B, H, D, dv + 1))

    @torch.library.custom_op("posematcher::io_attention_backward", mutates_args=(), device_types="cpu")
    def _io_attention_backward(q_i: Tensor, k_i: Tensor, v_i: Tensor, q_o: Tensor, k_o: Tensor, v_o: Tensor,
                               mask_i: Tensor | None, mask_o: Tensor | None, self_i: Tensor, cross_i: Tensor,
                               self_o: Tensor, cross_o: Tensor, kv_i: Tensor, kv_o: Tensor,
                               g_self_i: Tensor | None, g_cross_i: Tensor | None, g_self_o: Tensor | None,
                               g_cross_o: Tensor | None,
                               eps: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        return io_attention_bwd_impl(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, self_i, cross_i, self_o, cross_o,
                                     kv_i, kv_o, g_self_i, g_cross_i, g_self_o, g_cross_o, eps)

    @_io_attention_backward.register_fake
    def _(q_i, k_i, v_i, q_o, k_o, v_o, *rest):
        return tuple(torch.empty_like(t) for t in (q_i, k_i, v_i, q_o, k_o, v_o))

    # ---------------------------------------------------------------- dual-softmax matching
    @torch.library.custom_op("posematcher::dual_softmax_match", mutates_args=(), device_types="cpu")
    def _dual_softmax_match(feat_i: Tensor, feat_o: Tensor, temperature: float, threshold: float,
                            mask_i: Tensor | None, mask_o: Tensor | None,
                            scale: str) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return dual_softmax_match_impl(feat_i, feat_o, temperature, threshold, mask_i, mask_o, scale)

    @_dual_softmax_match.register_fake
    def _(feat_i, feat_o, temperature, threshold, mask_i, mask_o, scale):
        k = torch.library.get_ctx().new_dynamic_size()
        idx = feat_i.new_empty(k, dtype=torch.int64)
        return (idx, torch.empty_like(idx), torch.empty_like(idx), feat_i.new_empty(k),
                feat_i.new_empty(feat_o.shape[0], feat_o.shape[1]))

    # ---------------------------------------------------------------- top-k selection
    @torch.library.custom_op("posematcher::topk_prune", mutates_args=(), device_types="cpu")
    def _topk_prune(score: Tensor, k: int) -> Tensor:
        if torch.isnan(score).any():  # eager callers check before (prune._check); traced code cannot
            raise ValueError("score: contains NaN (use -inf for points that must be pruned)")
        return topk_prune_impl(score, k)

    @_topk_prune.register_fake
    def _(score, k):
        return score.new_empty(score.shape[0], k, dtype=torch.int64)


def linear_attention_backward(q, k, v, q_mask, kv_mask, out, kv, grad_out, eps, op: bool = False):
    """``(dq, dk, dv)`` through ``posematcher::linear_attention_backward`` (shared by the autograd.Function and
    the op's registered autograd)."""
    return call("linear_attention_backward", q, k, v, q_mask, kv_mask, out, kv, grad_out.contiguous(), eps, op=op)


def io_attention_backward(saved, kv_i, kv_o, grads, eps, op: bool = False):
    """The six input gradients through ``posematcher::io_attention_backward`` (None when no output is used);
    ``saved`` = the 8 inputs and the 4 outputs."""
    if all(g is None for g in grads):
        return (None,) * 6
    gs = [None if g is None else g.contiguous() for g in grads]
    return call("io_attention_backward", *saved, kv_i, kv_o, *gs, eps, op=op)


if HAS_CORE:
    def _la_setup(ctx, inputs, output):
        q, k, v, q_mask, kv_mask, eps = inputs
        ctx.save_for_backward(q, k, v, q_mask, kv_mask, *output)
        ctx.eps = eps

    def _la_backward(ctx, grad_out, grad_kv):
        q, k, v, q_mask, kv_mask, out, kv = ctx.saved_tensors
        d = linear_attention_backward(q, k, v, q_mask, kv_mask, out, kv, grad_out, ctx.eps, op=True)
        return (*d, None, None, None)

    _linear_attention.register_autograd(_la_backward, setup_context=_la_setup)

    def _io_setup(ctx, inputs, output):
        *ins, eps = inputs
        ctx.save_for_backward(*ins, *output)
        ctx.eps = eps

    def _io_backward(ctx, *grads):
        saved = ctx.saved_tensors
        d = io_attention_backward(saved[:12], saved[12], saved[13], grads[:4], ctx.eps, op=True)
        return (*d, None, None, None)

    _io_attention.register_autograd(_io_backward, setup_context=_io_setup)
