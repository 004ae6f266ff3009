"""Dual-softmax matching (LoFTR) between image tokens ``feat_i [B, N, C]`` and object points ``feat_o [B, M, C]``.

S = <f_i, f_o> / C / temperature (``scale="sqrt_dim"``: both features divided by sqrt(C), LoFTR), or with
L2-normalised features / temperature (``scale="cosine"``).  P = softmax_o(S) * softmax_i(S).  A match (i, o) is
a mutual argmax of P (ties: lowest index) with P >= threshold and both ends valid.  ``obj_score[b, o] =
sum_i P[b, i, o]`` is the pruning score.  Masked entries have P = 0.

Defaults (every op here, :class:`posematcher.nn.DualSoftmaxMatcher`, the ``_core`` binding): the model's coarse
matching, :class:`posematcher.model.config.CoarseConfig` (the paper: temperature 0.1 on cosine similarity,
threshold 0.1); ``tests/ops/test_dual_softmax.py`` checks that they agree.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from ._validate import check_backend, check_mask, check_tensor, use_core

__all__ = ["Matches", "dual_softmax_dense", "dual_softmax_match", "dual_softmax_match_ref", "matches_from_dense",
           "SCALES"]

SCALES = ("sqrt_dim", "cosine")


class Matches(NamedTuple):
    """Matches as 1-D tensors of equal length, sorted by (batch, idx_i); ``obj_score`` is ``[B, M]``."""
    batch: torch.Tensor   # int64 [K]
    idx_i: torch.Tensor   # int64 [K] image token index
    idx_o: torch.Tensor   # int64 [K] object point index
    conf: torch.Tensor    # float [K] P at the match
    obj_score: torch.Tensor  # float [B, M]


def _similarity(feat_i, feat_o, temperature, scale):
    if scale == "cosine":
        fi, fo = F.normalize(feat_i, dim=-1), F.normalize(feat_o, dim=-1)
    else:
        c = feat_i.shape[-1] ** 0.5
        fi, fo = feat_i / c, feat_o / c
    return torch.einsum("bnc,bmc->bnm", fi, fo) / temperature


def _check(feat_i, feat_o, temperature, threshold, mask_i, mask_o, scale):
    check_tensor(feat_i, "feat_i", "[B, N, C]", 3)
    check_tensor(feat_o, "feat_o", "[B, M, C]", 3)
    B, N, C = feat_i.shape
    if feat_o.shape[0] != B or feat_o.shape[2] != C:
        raise ValueError(f"feat_o: expected shape [B, M, C] = [{B}, M, {C}], got {list(feat_o.shape)}")
    if feat_i.dtype != feat_o.dtype:
        raise TypeError(f"feat_o: expected dtype {feat_i.dtype} (as feat_i), got {feat_o.dtype}")
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)):
        raise TypeError(f"temperature: expected a finite float > 0, got {type(temperature).__name__}")
    try:
        t = float(temperature)
    except OverflowError:  # an int beyond float range
        t = math.inf
    if not (t > 0 and math.isfinite(t)):
        raise ValueError(f"temperature: expected a finite float > 0, got {temperature!r}")
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)):
        raise TypeError(f"threshold: expected a float in [0, 1], got {type(threshold).__name__}")
    if not 0 <= threshold <= 1:
        raise ValueError(f"threshold: expected a float in [0, 1], got {threshold!r}")
    if scale not in SCALES:
        raise ValueError(f"scale: expected one of {SCALES}, got {scale!r}")
    check_mask(mask_i, "mask_i", (B, N), "[B, N]")
    check_mask(mask_o, "mask_o", (B, feat_o.shape[1]), "[B, M]")


def dual_softmax_dense(feat_i: torch.Tensor, feat_o: torch.Tensor, temperature: float = 0.1,
                       mask_i: torch.Tensor | None = None, mask_o: torch.Tensor | None = None,
                       scale: str = "cosine") -> torch.Tensor:
    """Dense confidence matrix ``P [B, N, M]`` (differentiable; for training losses). Masked entries are 0."""
    _check(feat_i, feat_o, temperature, 0.0, mask_i, mask_o, scale)
    sim = _similarity(feat_i, feat_o, temperature, scale)
    valid = None
    if mask_i is not None or mask_o is not None:
        B, N, M = sim.shape
        mi = mask_i if mask_i is not None else sim.new_ones(B, N, dtype=torch.bool)
        mo = mask_o if mask_o is not None else sim.new_ones(B, M, dtype=torch.bool)
        valid = mi[:, :, None] & mo[:, None, :]
        sim = sim.masked_fill(~valid, torch.finfo(sim.dtype).min)
    P = F.softmax(sim, dim=1) * F.softmax(sim, dim=2)
    if valid is not None:
        P = P * valid.to(P.dtype)
    return P


def matches_from_dense(P: torch.Tensor, threshold: float = 0.1) -> Matches:
    """Mutual-argmax (ties: lowest index) matches with P >= threshold from a dense ``P [B, N, M]``."""
    B, N, M = P.shape
    P = P.detach()
    if N == 0 or M == 0:
        e = torch.zeros(0, dtype=torch.long)
        return Matches(e, e, e, P.new_zeros(0), P.sum(dim=1))
    best_o = P.argmax(dim=2)  # [B, N]  torch.argmax returns the first maximal index
    best_i = P.argmax(dim=1)  # [B, M]
    conf = P.gather(2, best_o[..., None])[..., 0]
    mutual = best_i.gather(1, best_o) == torch.arange(N, device=P.device)[None]
    keep = mutual & (conf >= threshold) & (conf > 0)
    b, i = keep.nonzero(as_tuple=True)
    return Matches(b, i, best_o[b, i], conf[b, i], P.sum(dim=1))


def dual_softmax_match_ref(feat_i, feat_o, temperature=0.1, threshold=0.1, mask_i=None, mask_o=None,
                           scale="cosine") -> Matches:
    """Pure-torch reference of :func:`dual_softmax_match` (materialises the dense P)."""
    with torch.no_grad():
        return matches_from_dense(dual_softmax_dense(feat_i, feat_o, temperature, mask_i, mask_o, scale), threshold)


def dual_softmax_match(feat_i: torch.Tensor, feat_o: torch.Tensor, temperature: float = 0.1, threshold: float = 0.1,
                       mask_i: torch.Tensor | None = None, mask_o: torch.Tensor | None = None,
                       scale: str = "cosine", backend: str = "auto") -> Matches:
    """Mutual-nearest-neighbour dual-softmax matches and the per-point pruning score, without gradients.

    The C++ kernel (csrc/dual_softmax.h) streams the similarity through a tiled GEMM and never materialises the
    ``N x M`` matrix (extra memory ``M * C + M * (80 + 64 * threads) + N / threshold`` values, ~25-30 MB for
    float32 4800 x 16384, C = 256); it uses
    ``torch.get_num_threads()`` threads and its result does not depend on the thread count.  It raises
    ``ValueError`` when ``|S|`` could overflow the dtype (``scale="sqrt_dim"``, float32: ``max|f_i| * max|f_o| *
    max(1, 1/(C*temperature)) > 4e37``, i.e. features of ~1e18; the torch reference returns NaN there).  Differentiable training losses use
    :func:`dual_softmax_dense`.

    Args:
        feat_i: ``[B, N, C]`` image token features.  feat_o: ``[B, M, C]`` object point features.
        temperature: > 0 (default 0.1).  threshold: in [0, 1], a match needs ``P >= threshold`` (and ``P > 0``;
            default 0.1).
        mask_i: ``[B, N]`` bool, True = valid.  mask_o: ``[B, M]`` bool.
        scale: ``"cosine"`` (default: ``S = <f_i / |f_i|, f_o / |f_o|> / temperature``) or ``"sqrt_dim"``
            (LoFTR: ``S = <f_i, f_o> / C / temperature``).
        backend: ``"auto"`` (streaming C++ kernel for CPU float32/float64 when built, else torch), ``"core"`` or
            ``"torch"`` (the dense reference, :func:`dual_softmax_match_ref`).

    Returns:
        :class:`Matches` ``(batch, idx_i, idx_o, conf, obj_score)``.

    Example:
        >>> f = torch.randn(1, 10, 8)
        >>> m = dual_softmax_match(f, f, threshold=0.0)
        >>> bool((m.idx_i == m.idx_o).all())
        True
    """
    check_backend(backend)
    _check(feat_i, feat_o, temperature, threshold, mask_i, mask_o, scale)
    if use_core(backend, feat_i, feat_o, mask_i, mask_o):
        from . import library

        def arg(t):
            return None if t is None else t.detach().contiguous()

        out = library.call("dual_softmax_match", arg(feat_i), arg(feat_o), float(temperature), float(threshold),
                           arg(mask_i), arg(mask_o), scale)
        return Matches(*out)
    return dual_softmax_match_ref(feat_i, feat_o, temperature, threshold, mask_i, mask_o, scale)
