"""Benchmark of the fused IO-Layer attention (``posematcher.ops.io_attention``, csrc/linear_attention.h).

Paper sizes: image tokens N in {4800, 1024} (60x80 / 32x32 coarse grids), object points M in {16384, 8192, 4096},
C = 256 as 8 heads x 32, batch 1, float32.

* ``fwd``: the kernel's forward vs ``io_attention_ref`` (four independent linear attentions in torch).
* ``bwd``: forward + backward (``torch.autograd.grad`` of all four outputs, fixed output gradients, w.r.t. all six
  inputs) through the kernel's autograd.Function vs the same through the reference's autograd graph.  Each call
  builds a fresh graph, so the timing includes the forward.  The error column is the largest gradient error
  relative to that gradient's largest magnitude (see ``rel_err``).
* ``fwd_masked``: forward with ~10 % of image tokens and object points masked out.

Quick mode (``run_all.py --quick``): the 4800 + 16384 forward and backward.
"""
from __future__ import annotations

import torch

from _harness import Case
from tests.factories import io_inputs, random_mask

H, D = 8, 32


def rel_err(a, b) -> float:
    """Max over tensors of max|a - b| / max|b| (gradients of very different scales)."""
    return max(float((x - y).abs().max() / y.abs().max().clamp_min(1e-30)) for x, y in zip(a, b, strict=True))


def _fwd(N: int, M: int, masked: bool = False):
    def make():
        from posematcher.ops import io_attention, io_attention_ref

        ins = io_inputs(1, N, M, H, D, seed=0)
        masks = (random_mask(1, N, 0.9, seed=1, min_valid=1), random_mask(1, M, 0.9, seed=2, min_valid=1)) \
            if masked else (None, None)
        with torch.no_grad():
            return (lambda: io_attention(*ins, *masks, backend="core"),
                    lambda: io_attention_ref(*ins, *masks))
    return make


def _bwd(N: int, M: int):
    def make():
        from posematcher.ops import io_attention, io_attention_ref

        ins = io_inputs(1, N, M, H, D, seed=0, requires_grad=True)
        g = torch.Generator().manual_seed(3)
        grads = [torch.randn(1, n, H, D, generator=g) for n in (N, N, M, M)]

        def run(fn):
            return torch.autograd.grad(fn(*ins), ins, grads)
        return (lambda: run(lambda *a: io_attention(*a, backend="core")), lambda: run(io_attention_ref))
    return make


def cases(quick: bool) -> list[Case]:
    sizes = [(4800, 16384)] if quick else [(n, m) for n in (4800, 1024) for m in (16384, 8192, 4096)]
    out = []
    for n, m in sizes:
        extra = {"N": n, "M": m, "C": H * D}
        out.append(Case("io_attention", f"fwd N={n} M={m}", _fwd(n, m), tol=1e-4, extra=extra))
        out.append(Case("io_attention", f"bwd N={n} M={m}", _bwd(n, m), tol=1e-4, compare=rel_err, extra=extra))
    if not quick:
        out.append(Case("io_attention", "fwd_masked N=4800 M=16384", _fwd(4800, 16384, masked=True), tol=1e-4,
                        extra={"N": 4800, "M": 16384, "C": H * D}))
    return out
