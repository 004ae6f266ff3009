"""Top-k pruning (csrc/topk_prune.h, O(M) selection) vs the stable-sort torch reference (topk_prune_ref).

B = 4 batches, keep 0.5, one [B, M, 256] float32 feature tensor gathered (the gather is the same torch
index_select in both, and dominates at these sizes: it writes B * M / 2 * 256 floats); a selection-only case
(full mode).  Quick mode: M = 16384 with the gather only.
"""
from __future__ import annotations

import torch
from _harness import Case

from posematcher.ops.prune import topk_prune, topk_prune_ref

B, D = 4, 256


def _case(M: int, gather: bool = True) -> Case:
    def make():
        g = torch.Generator().manual_seed(0)
        score = torch.randn(B, M, generator=g)
        feat = (torch.randn(B, M, D, generator=g),) if gather else ()
        return (lambda: topk_prune(score, 0.5, *feat, backend="core"),
                lambda: topk_prune_ref(score, 0.5, *feat))

    name = f"B{B}xM{M}xD{D}_keep0.5" if gather else f"B{B}xM{M}_keep0.5_select_only"
    return Case(op="topk_prune", name=name, make=make, tol=0.0, repeats=10,
                extra={"B": B, "M": M, "D": D if gather else 0})


def cases(quick: bool) -> list[Case]:
    if quick:
        return [_case(16384)]
    # the last case times the selection alone (no gathered tensor): the part the kernel replaces
    return [_case(16384), _case(8192), _case(16384, gather=False)]
