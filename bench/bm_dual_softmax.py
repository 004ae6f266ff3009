"""Streaming dual-softmax matcher (csrc/dual_softmax.h) vs the dense torch reference (dual_softmax_match_ref).

Inputs: tests.factories.match_features (half of the points planted as noisy copies of tokens), C = 256,
temperature 0.1, threshold 0.2, scale "sqrt_dim".  The check: matches identical as sets (else the error is inf),
then the max abs error of obj_score and conf.  Quick mode runs the 1024 x 16384 case only (the reference at
4800 x 16384 takes ~3 s and +1.2 GB a call).
"""
from __future__ import annotations

import math

from _harness import Case

from posematcher.ops.matching import Matches, dual_softmax_match, dual_softmax_match_ref
from tests.factories import match_features

C = 256


def compare(k: Matches, r: Matches) -> float:
    """inf unless the matches are equal as sets; else max |obj_score - ref| and max |conf - ref| (same pairs)."""
    kt = list(zip(k.batch.tolist(), k.idx_i.tolist(), k.idx_o.tolist()))
    rt = list(zip(r.batch.tolist(), r.idx_i.tolist(), r.idx_o.tolist()))
    if set(kt) != set(rt) or k.obj_score.shape != r.obj_score.shape:
        return math.inf
    rc = dict(zip(rt, r.conf.double().tolist()))
    conf_err = max((abs(c - rc[t]) for t, c in zip(kt, k.conf.double().tolist())), default=0.0)
    obj_err = float((k.obj_score.double() - r.obj_score.double()).abs().max()) if k.obj_score.numel() else 0.0
    return max(conf_err, obj_err)


def _case(N: int, M: int) -> Case:
    def make():
        fi, fo = match_features(1, N, M, C, seed=0)
        # explicit settings (LoFTR scale, threshold 0.2): the ones bench/README.md's figures were measured with
        return (lambda: dual_softmax_match(fi, fo, 0.1, 0.2, scale="sqrt_dim", backend="core"),
                lambda: dual_softmax_match_ref(fi, fo, 0.1, 0.2, scale="sqrt_dim"))

    return Case(op="dual_softmax_match", name=f"{N}x{M}xC{C}", make=make, tol=1e-4, compare=compare, repeats=5,
                extra={"N": N, "M": M, "C": C})


def cases(quick: bool) -> list[Case]:
    if quick:
        return [_case(1024, 16384)]
    return [_case(4800, 16384), _case(1024, 16384)]
