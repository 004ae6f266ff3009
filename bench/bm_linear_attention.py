"""Benchmark of one linear attention (``posematcher.ops.linear_attention``, csrc/linear_attention.h).

The IO-Layer's cross attention at paper sizes: queries = image tokens L in {4800, 1024}, keys/values = object
points S in {16384, 8192, 4096}, C = 256 as 8 heads x 32, batch 1, float32.

* ``fwd``: the kernel's forward vs ``linear_attention_ref``.
* ``bwd``: forward + backward (``torch.autograd.grad`` w.r.t. q, k, v with a fixed output gradient) through the
  kernel's autograd.Function vs the reference's autograd graph; each call builds a fresh graph, so the timing
  includes the forward.  The error column is the largest gradient error relative to that gradient's largest
  magnitude.

Quick mode: the 1024 x 4096 forward only (bm_io_attention's quick cases cover the paper-size forward and
backward of the same kernels; this keeps the quick run short).
"""
from __future__ import annotations

import torch

from _harness import Case
from bm_io_attention import rel_err
from tests.factories import qkv

H, D = 8, 32


def _fwd(L: int, S: int):
    def make():
        from posematcher.ops import linear_attention, linear_attention_ref

        q, k, v = qkv(1, L, S, H, D, seed=0)
        return lambda: linear_attention(q, k, v, backend="core"), lambda: linear_attention_ref(q, k, v)
    return make


def _bwd(L: int, S: int):
    def make():
        from posematcher.ops import linear_attention, linear_attention_ref

        ins = qkv(1, L, S, H, D, seed=0, requires_grad=True)
        grad = torch.randn(1, L, H, D, generator=torch.Generator().manual_seed(3))

        def run(fn):
            return torch.autograd.grad(fn(*ins), ins, grad)
        return (lambda: run(lambda *a: linear_attention(*a, backend="core")), lambda: run(linear_attention_ref))
    return make


def cases(quick: bool) -> list[Case]:
    sizes = [(1024, 4096)] if quick else [(n, m) for n in (4800, 1024) for m in (16384, 8192, 4096)]
    out = []
    for L, S in sizes:
        extra = {"L": L, "S": S, "C": H * D}
        out.append(Case("linear_attention", f"fwd L={L} S={S}", _fwd(L, S), tol=1e-4, extra=extra))
        if not quick:
            out.append(Case("linear_attention", f"bwd L={L} S={S}", _bwd(L, S), tol=1e-4, compare=rel_err,
                            extra=extra))
    return out
