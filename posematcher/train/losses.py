"""PoseMatcher's training losses: ``L = Lc + Lf + alpha (Lz + L2d)`` (paper Sec. 3.4, alpha = 100).

* ``Lc``: focal loss on the dense dual-softmax confidences (LoFTR, alpha 0.25, gamma 2), positives from
  ``gt_match`` mapped through the model's kept indices (a cell whose ground-truth point was pruned has no
  positive; ``transformer.prune_keep_gt`` keeps those points in training).
* ``Lf``: LoFTR's l2-with-std fine loss on the 2D fine matcher's expectations (if it ran) plus the same loss on
  the 3D refiner's expectations (if it ran): target = ``(gt_kpts[o] - window centre) / radius_px``, used where the
  point is visible (``gt_visible``, when given) and the target lies in the window (``|.|_inf < 1``).
* ``Lp`` (``prune_weight > 0``; not in the paper): the same focal loss on the dense confidences of each pruned
  layer (``layer_conf``), whose column sums rank the pruning: it supervises the score that decides which points
  survive, averaged over the pruned layers.
* ``Lz = |dz - dz_gt|``, ``L2d = ||dT - dT_gt||_1`` (batch means), the targets from
  :func:`posematcher.model.refinement_targets` of ``(R_init, t_init)`` to ``(R, t)``.

Ground-truth keys read (docs/batch_format.md): ``gt_match``, ``gt_kpts``, ``gt_visible`` (optional), ``R``,
``t``, ``K``, ``R_init``, ``t_init``.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn

from ..model.pose_refinement import refinement_targets

__all__ = ["LossConfig", "PoseMatcherLoss", "coarse_targets", "focal_loss", "fine_l2_std_loss",
           "refinement_l1_losses"]


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (LoFTR / paper defaults).

    Attributes:
        focal_alpha, focal_gamma: focal loss parameters (LoFTR: 0.25, 2.0).
        pos_weight, neg_weight: weights of the positive / negative focal terms (LoFTR: 1, 1).
        coarse_weight, fine_weight: weights of Lc and Lf (paper: 1, 1).
        refine_weight: alpha of ``alpha (Lz + L2d)`` (paper: 100).
        prune_weight: weight of ``Lp``, the focal loss on each pruned layer's confidences (paper: none, 0).
        fine_correct_thr: fine targets with ``|target|_inf >= thr`` (outside the window) are ignored (LoFTR: 1).
    """
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    pos_weight: float = 1.0
    neg_weight: float = 1.0
    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    refine_weight: float = 100.0
    fine_correct_thr: float = 1.0
    prune_weight: float = 0.0


def _get(data: Mapping, key: str, what: str) -> torch.Tensor:
    if key not in data or data[key] is None:
        raise ValueError(f"{key}: missing ground-truth key ({what}, docs/batch_format.md)")
    x = data[key]
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{key}: expected a torch.Tensor ({what}), got {type(x).__name__}")
    return x


def coarse_targets(gt_match: torch.Tensor, kept_idx: torch.Tensor, kept_mask: torch.Tensor,
                   num_points: int) -> torch.Tensor:
    """Positive mask ``[B, Nc, M_L]`` bool of the confidence matrix.

    ``gt_match [B, Nc]`` indexes the un-pruned ``num_points`` object points (-1 = unmatched); ``kept_idx
    [B, M_L]`` are the original indices of the matched set, ``kept_mask [B, M_L]`` its validity.
    """
    B, Nc = gt_match.shape
    ML = kept_idx.shape[1]
    inv = torch.full((B, num_points), -1, dtype=torch.long, device=kept_idx.device)
    inv.scatter_(1, kept_idx, torch.where(kept_mask, torch.arange(ML, device=kept_idx.device).expand(B, ML), -1))
    j = inv.gather(1, gt_match.clamp(min=0))
    j = torch.where(gt_match >= 0, j, -1)
    target = torch.zeros(B, Nc, ML + 1, dtype=torch.bool, device=kept_idx.device)
    target.scatter_(2, torch.where(j >= 0, j, ML)[..., None], True)
    return target[..., :ML]


def focal_loss(conf: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None, alpha: float = 0.25,
               gamma: float = 2.0, pos_weight: float = 1.0, neg_weight: float = 1.0) -> torch.Tensor:
    """LoFTR's focal loss on confidences ``conf`` (any shape) with bool ``target`` and optional ``valid``:
    ``pos_w * mean(-a (1-p)^g log p) + neg_w * mean(-a p^g log(1-p))``; a term without entries is 0."""
    conf = conf.float().clamp(1e-6, 1 - 1e-6)
    pos = target if valid is None else target & valid
    neg = ~target if valid is None else ~target & valid
    # masked sums rather than boolean indexing: no nonzero() over the N x M matrix
    pos_f, neg_f = pos.to(conf.dtype), neg.to(conf.dtype)
    lp = (-alpha * (1 - conf).pow(gamma) * conf.log() * pos_f).sum() / pos_f.sum().clamp(min=1.0)
    ln = (-alpha * conf.pow(gamma) * torch.log1p(-conf) * neg_f).sum() / neg_f.sum().clamp(min=1.0)
    return pos_weight * lp + neg_weight * ln


def fine_l2_std_loss(expec: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None,
                     correct_thr: float = 1.0) -> torch.Tensor:
    """LoFTR's ``l2_with_std`` fine loss: ``expec [K, 3]`` (x, y, std), ``target [K, 2]`` in window units.

    Entries with ``|target|_inf < correct_thr`` (and ``valid``) count, each weighted by its inverse std over the
    mean inverse std (detached); 0 when none counts."""
    expec, target = expec.reshape(-1, 3).float(), target.reshape(-1, 2).float()
    ok = torch.linalg.vector_norm(target, ord=float("inf"), dim=1) < correct_thr
    if valid is not None:
        ok = ok & valid.reshape(-1)
    if not ok.any():
        return expec.sum() * 0.0
    inv_std = 1.0 / expec[:, 2].clamp(min=1e-10)
    w = (inv_std / inv_std[ok].mean()).detach()
    l2 = ((target[ok] - expec[ok, :2]) ** 2).sum(-1)
    return (l2 * w[ok]).mean()


def refinement_l1_losses(dT: torch.Tensor, dz: torch.Tensor, dT_gt: torch.Tensor,
                         dz_gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Lz, L2d) = (mean |dz - dz_gt|, mean ||dT - dT_gt||_1)``."""
    return (dz.float() - dz_gt.float()).abs().mean(), (dT.float() - dT_gt.float()).abs().sum(-1).mean()


class PoseMatcherLoss(nn.Module):
    """The total loss from the model's output ``pred`` and the batch ``data`` (ground-truth keys).

    Returns a dict of scalars: ``loss`` (to backpropagate), ``loss_c``, ``loss_p``, ``loss_f`` (= ``loss_f2d`` +
    ``loss_f3d``), ``loss_z``, ``loss_2d``, all detached except ``loss``.  Parts whose outputs are missing from
    ``pred`` (dense confidences, fine matcher, refiner) are 0.

    Example:
        >>> crit = PoseMatcherLoss()
        >>> crit.config.refine_weight
        100.0
    """

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = LossConfig() if config is None else config

    def forward(self, pred: Mapping[str, Any], data: Mapping[str, Any]) -> dict:
        cfg = self.config
        dev = pred["kept_idx"].device
        zero = torch.zeros((), device=dev)
        M = pred["obj_mask"].shape[1]
        gt_vis = data.get("gt_visible")
        loss_c = zero
        if "conf_matrix" in pred:
            gt_match = _get(data, "gt_match", "int64 [B, Nc]")
            P = pred["conf_matrix"]
            if tuple(gt_match.shape) != tuple(P.shape[:2]):
                raise ValueError(f"gt_match: expected shape [B, Nc] = {list(P.shape[:2])}, got {list(gt_match.shape)}")
            target = coarse_targets(gt_match.to(dev), pred["kept_idx"], pred["kept_mask"], M)
            valid = pred["kept_mask"][:, None, :].expand_as(P)
            loss_c = focal_loss(P, target, valid, cfg.focal_alpha, cfg.focal_gamma, cfg.pos_weight, cfg.neg_weight)
        loss_p = zero
        if cfg.prune_weight > 0 and pred.get("layer_conf"):
            gt_match = _get(data, "gt_match", "int64 [B, Nc]").to(dev)
            terms = []
            for lc in pred["layer_conf"]:
                Pl = lc["conf_matrix"]
                tl = coarse_targets(gt_match, lc["kept_idx"], lc["kept_mask"], M)
                vl = lc["kept_mask"][:, None, :].expand_as(Pl)
                terms.append(focal_loss(Pl, tl, vl, cfg.focal_alpha, cfg.focal_gamma, cfg.pos_weight,
                                        cfg.neg_weight))
            loss_p = torch.stack(terms).mean()
        loss_f2d = loss_f3d = zero
        if "fine_expec" in pred or "ref_expec" in pred:
            gt_kpts = _get(data, "gt_kpts", "float [B, M, 2]")
            if tuple(gt_kpts.shape) != (pred["obj_mask"].shape[0], M, 2):
                raise ValueError(f"gt_kpts: expected shape [B, M, 2] = [{pred['obj_mask'].shape[0]}, {M}, 2], got "
                                 f"{list(gt_kpts.shape)}")
            if "fine_expec" in pred:
                b, o = pred["fine_batch"], pred["fine_idx_o"]
                tgt = (gt_kpts[b, o] - pred["fine_center"]) / pred["fine_radius_px"]
                loss_f2d = fine_l2_std_loss(pred["fine_expec"], tgt, None if gt_vis is None else gt_vis[b, o],
                                            cfg.fine_correct_thr)
            if "ref_expec" in pred:
                sel = pred["ref_idx_o"]
                tgt = (gt_kpts.gather(1, sel[..., None].expand(-1, -1, 2)) - pred["ref_center"]) / pred["ref_radius_px"]
                valid = pred["ref_valid"]
                if gt_vis is not None:
                    valid = valid & gt_vis.gather(1, sel)
                loss_f3d = fine_l2_std_loss(pred["ref_expec"], tgt, valid, cfg.fine_correct_thr)
        loss_z = loss_2d = zero
        if "dT" in pred:
            args = [_get(data, k, w) for k, w in (("R_init", "[B, 3, 3]"), ("t_init", "[B, 3]"), ("R", "[B, 3, 3]"),
                                                  ("t", "[B, 3]"), ("K", "[B, 3, 3]"))]
            dT_gt, dz_gt = refinement_targets(*[a.float() for a in args], image_size=pred["image_size"])
            loss_z, loss_2d = refinement_l1_losses(pred["dT"], pred["dz"], dT_gt, dz_gt)
        loss_f = loss_f2d + loss_f3d
        loss = cfg.coarse_weight * loss_c + cfg.fine_weight * loss_f + cfg.refine_weight * (loss_z + loss_2d) \
            + cfg.prune_weight * loss_p
        return {"loss": loss, "loss_c": loss_c.detach(), "loss_p": loss_p.detach(), "loss_f": loss_f.detach(), "loss_f2d": loss_f2d.detach(),
                "loss_f3d": loss_f3d.detach(), "loss_z": loss_z.detach(), "loss_2d": loss_2d.detach()}
