"""Top-k pruning of object points by score (PoseMatcher's pruning after each IO-Layer).

``keep`` is an int (number of points, clamped to M) or a float in (0, 1] (fraction: K = ceil(keep * M)).
Selection: the K highest scores, ties broken by the lower index; the returned indices are sorted ascending.
"""
from __future__ import annotations

import math

import torch

from ._validate import check_backend, check_tensor, use_core

__all__ = ["topk_prune", "topk_prune_ref", "num_kept"]


def num_kept(keep: int | float, m: int) -> int:
    """Number of points kept out of ``m`` for ``keep`` (int count or float fraction in (0, 1])."""
    if isinstance(keep, bool) or not isinstance(keep, (int, float)):
        raise TypeError(f"keep: expected an int count or a float fraction in (0, 1], got {type(keep).__name__}")
    if isinstance(keep, int):
        if keep < 1:
            raise ValueError(f"keep: expected an int >= 1, got {keep}")
        return min(keep, m)
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep: expected a float fraction in (0, 1], got {keep}")
    return min(m, max(1, math.ceil(keep * m - 1e-9)))


def _check(score, keep, tensors):
    check_tensor(score, "score", "[B, M]", 2)
    B, M = score.shape
    if M == 0:
        raise ValueError("score: expected shape [B, M] with M >= 1, got M = 0")
    if not torch.compiler.is_compiling() and torch.isnan(score).any():  # compiled: the op raises at run time
        raise ValueError("score: contains NaN (use -inf for points that must be pruned)")
    for j, t in enumerate(tensors):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"tensors[{j}]: expected a torch.Tensor of shape [B, M, ...], got {type(t).__name__}")
        if t.dim() < 2 or t.shape[0] != B or t.shape[1] != M:
            raise ValueError(f"tensors[{j}]: expected shape [B, M, ...] = [{B}, {M}, ...], got {list(t.shape)}")
    return num_kept(keep, M)


def _gather(idx: torch.Tensor, tensors) -> list[torch.Tensor]:
    """``t[b, idx[b]]`` for each ``t [B, M, ...]`` as one ``index_select`` of whole rows over the flattened
    ``[B * M, ...]`` view (row copies; ~1.5x faster than ``torch.gather`` with an expanded index); differentiable,
    the backward scatters (``index_add``)."""
    out = []
    B, K = idx.shape
    for t in tensors:
        M = t.shape[1]
        flat = (idx.to(t.device) + torch.arange(B, device=t.device)[:, None] * M).reshape(-1)
        out.append(t.reshape(B * M, *t.shape[2:]).index_select(0, flat).view(B, K, *t.shape[2:]))
    return out


def topk_prune_ref(score: torch.Tensor, keep: int | float, *tensors: torch.Tensor):
    """Pure-torch reference of :func:`topk_prune` (stable sort: O(M log M))."""
    k = _check(score, keep, tensors)
    order = torch.sort(score.detach(), dim=1, descending=True, stable=True).indices[:, :k]
    idx = torch.sort(order, dim=1).values
    return (idx, *_gather(idx, tensors))


def topk_prune(score: torch.Tensor, keep: int | float, *tensors: torch.Tensor, backend: str = "auto"):
    """Keeps the top-``keep`` points of ``score [B, M]`` and gathers ``tensors [B, M, ...]`` at them.

    Returns ``(idx [B, K] int64 sorted ascending, *gathered [B, K, ...])``.  Gradients of the gathered tensors
    flow back (scattered) to the inputs; ``score`` gets none.  NaN scores raise ValueError; ``-inf`` marks points
    to drop first.  The C++ selection (csrc/topk_prune.h, ``backend="auto"``/``"core"`` for a CPU float32/float64
    ``score``) is O(M) per batch, the reference sorts (O(M log M)); the gather is ``torch.gather`` in both.

    Example:
        >>> idx, x = topk_prune(torch.tensor([[0.1, 0.9, 0.5, 0.9]]), 2, torch.arange(4.)[None, :, None])
        >>> idx.tolist(), x[..., 0].tolist()
        ([[1, 3]], [[1.0, 3.0]])
    """
    check_backend(backend)
    k = _check(score, keep, tensors)
    if use_core(backend, score):
        from . import library

        idx = library.call("topk_prune", score.detach().contiguous(), k)
        return (idx, *_gather(idx, tensors))
    return topk_prune_ref(score, keep, *tensors)
