"""Top-k pruning (csrc/topk_prune.h, O(M) selection) vs the stable-sort torch reference (topk_prune_ref).

B = 4 batches, keep 0.5, one [B, M, 256] float32 feature tensor gathered (the gather is the same torch
index_select in both, and dominates at these sizes: it writes B * M / 2 * 256 floats).  Quick mode: M = 16384 only.
"""
from __future__ import annotations

import torch
from _harness import Case

from posematcher.ops.prune import topk_prune, topk_prune_ref

B, D = 4, 256


def _case(M: int) -> Case:
    def make():
        g = torch.Generator().manual_seed(0)
        score = torch.randn(B, M, generator=g)
        feat = torch.randn(B, M, D, generator=g)
        return (lambda: topk_prune(score, 0.5, feat, backend="core"),
                lambda: topk_prune_ref(score, 0.5, feat))

    return Case(op="topk_prune", name=f"B{B}xM{M}xD{D}_keep0.5", make=make, tol=0.0, repeats=10,
                extra={"B": B, "M": M, "D": D})


def cases(quick: bool) -> list[Case]:
    return [_case(16384)] if quick else [_case(16384), _case(8192)]
