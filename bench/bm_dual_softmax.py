"""Streaming dual-softmax matcher (csrc/dual_softmax.h) vs the dense torch reference (dual_softmax_match_ref).

Inputs: tests.factories.match_features (half of the points planted as noisy copies of tokens), temperature 0.1:
the paper's C = 256 with threshold 0.2 and scale "sqrt_dim", and the pipeline's shapes (C = 96, "cosine", threshold
0.05).  The check: matches identical as sets (else the error is inf) but for pairs whose exact P lies within 1e-5
of the threshold, then the max abs error of obj_score and conf.
``bound_ms``: one torch GEMM of the same N x M x C (the kernel computes S once, in one streaming pass); ``gflops``:
2 N M C over the kernel's time.  Quick mode runs the two 1024 x 16384 cases (the reference at 4800 x 16384 takes
~3 s and +1.2 GB a call).
"""
from __future__ import annotations

import math

import torch
from _harness import Case

from posematcher.ops.matching import Matches, dual_softmax_match, dual_softmax_match_ref
from tests.factories import match_features

C = 256


def _p64(fi: torch.Tensor, fo: torch.Tensor, i: int, o: int, scale: str) -> float:
    """The exact (float64) dual-softmax P[i, o] of batch 0: its row and its column only."""
    a, b = fi[0].double(), fo[0].double()
    if scale == "cosine":
        a, b = torch.nn.functional.normalize(a, dim=1), torch.nn.functional.normalize(b, dim=1)
        row, col = (a[i] @ b.t()) / 0.1, (a @ b[o]) / 0.1
    else:
        row, col = (a[i] @ b.t()) / a.shape[1] / 0.1, (a @ b[o]) / a.shape[1] / 0.1
    return float(torch.softmax(row, 0)[o] * torch.softmax(col, 0)[i])


def compare_with(fi: torch.Tensor, fo: torch.Tensor, threshold: float, scale: str):
    """``compare(kernel, reference)``: inf unless the matches are equal as sets, except pairs whose exact P is
    within 1e-5 (relative) of the threshold -- float32 cannot decide those, the reference is float32 too; then the
    max |obj_score - ref| and |conf - ref| over the shared pairs."""
    def compare(k: Matches, r: Matches) -> float:
        kt = list(zip(k.batch.tolist(), k.idx_i.tolist(), k.idx_o.tolist()))
        rt = list(zip(r.batch.tolist(), r.idx_i.tolist(), r.idx_o.tolist()))
        if k.obj_score.shape != r.obj_score.shape:
            return math.inf
        for _, i, o in set(kt) ^ set(rt):
            if abs(_p64(fi, fo, i, o, scale) - threshold) > 1e-5 * max(threshold, 1e-3):
                return math.inf
        rc = dict(zip(rt, r.conf.double().tolist()))
        conf_err = max((abs(c - rc[t]) for t, c in zip(kt, k.conf.double().tolist()) if t in rc), default=0.0)
        obj_err = float((k.obj_score.double() - r.obj_score.double()).abs().max()) if k.obj_score.numel() else 0.0
        return max(conf_err, obj_err)

    return compare


def _case(N: int, M: int, C: int = C, scale: str = "sqrt_dim", threshold: float = 0.2) -> Case:
    def make():
        fi, fo = match_features(1, N, M, C, seed=0)
        return (lambda: dual_softmax_match(fi, fo, 0.1, threshold, scale=scale, backend="core"),
                lambda: dual_softmax_match_ref(fi, fo, 0.1, threshold, scale=scale))

    def compare(k: Matches, r: Matches) -> float:
        fi, fo = match_features(1, N, M, C, seed=0)
        return compare_with(fi, fo, threshold, scale)(k, r)

    def bound():
        # the GEMM the kernel cannot avoid: S = f_i f_o^T once, through torch's BLAS, into a preallocated block
        fi, fo = match_features(1, N, M, C, seed=0)
        a, b, out = fi[0].contiguous(), fo[0].contiguous(), torch.empty(N, M)
        return lambda: torch.mm(a, b.t(), out=out)

    tag = "" if scale == "sqrt_dim" and threshold == 0.2 else f"_{scale}_t{threshold:g}"
    return Case(op="dual_softmax_match", name=f"{N}x{M}xC{C}{tag}", make=make, tol=1e-4, compare=compare, repeats=5,
                extra={"N": N, "M": M, "C": C, "scale": scale, "threshold": threshold}, bound=bound,
                flops=2.0 * N * M * C)


# the pipeline's shapes: 1024 query cells (256 px crop / 8) against the 16384 -> 8192 -> 4096 pruned template, the
# cpu_small features (C = 96, cosine similarity, the shipped weights' threshold 0.05)
PIPELINE = [_case(1024, m, 96, "cosine", 0.05) for m in (16384, 8192, 4096)]


def cases(quick: bool) -> list[Case]:
    if quick:
        return [PIPELINE[0], _case(1024, 16384)]
    return [*PIPELINE, _case(4800, 16384), _case(1024, 16384)]
