"""``posematcher train``'s components from a :class:`TrainConfig`: the PoseMatcher model
(:func:`posematcher.model.build_model`), its loss (:class:`posematcher.train.losses.PoseMatcherLoss`), the
three-view training set over the BOP directory (:class:`posematcher.data.ThreeViewDataset`, ``queries_per_object``
queries of each object per epoch) and the validation set of held-out objects with their model points for
ADD(-S).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import TrainConfig
from .losses import LossConfig, PoseMatcherLoss
from .distributed import init_distributed, shutdown_distributed
from .sampler import QueriesPerObject
from .checkpoint import latest_checkpoint
from .trainer import Trainer

__all__ = ["split_objects", "three_view_config", "model_config", "build_datasets", "ModelPoints", "build_loss",
           "starts_fresh", "train_from_config"]


def split_objects(obj_ids: list[int], val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """(train ids, held-out validation ids): ``round(val_fraction * n)`` objects, at least one when
    ``val_fraction > 0`` and there are two or more objects, chosen by ``seed``."""
    ids = sorted(int(o) for o in obj_ids)
    if val_fraction <= 0 or len(ids) < 2:
        return ids, []
    n_val = min(len(ids) - 1, max(1, int(round(val_fraction * len(ids)))))
    rng = np.random.default_rng([int(seed), 0x7A1])
    val = sorted(int(x) for x in rng.choice(ids, n_val, replace=False))
    return [o for o in ids if o not in val], val


def three_view_config(cfg: TrainConfig, augment: bool = True):
    """The :class:`posematcher.data.ThreeViewConfig` of the run (crop and points from ``cfg``)."""
    from ..data.three_view import ThreeViewConfig

    base = ThreeViewConfig.paper() if cfg.model == "paper" else ThreeViewConfig.cpu_small()
    return dataclasses.replace(base, query_size=(cfg.crop, cfg.crop), template_size=(cfg.crop, cfg.crop),
                               points_per_template=cfg.points_per_template, augment=augment,
                               inplane_rot_deg=cfg.inplane_rot_deg, extra_templates=cfg.extra_templates,
                               extra_max_deg=cfg.extra_max_deg)


class ModelPoints:
    """``obj_id -> (model vertices [<= max_points, 3] mm, symmetric)`` from a BOP directory's models, for ADD(-S)."""

    def __init__(self, bop, max_points: int = 4096, seed: int = 0) -> None:
        self.bop = bop
        self.max_points = int(max_points)
        self.seed = int(seed)
        self._sym = set(bop.symmetric_obj_ids)
        self._cache: dict[int, tuple[np.ndarray, bool]] = {}

    def __call__(self, obj_id: int) -> tuple[np.ndarray, bool]:
        if obj_id not in self._cache:
            v = np.asarray(self.bop.load_model(obj_id).vertices, dtype=np.float64)
            if len(v) > self.max_points:
                v = v[np.random.default_rng([self.seed, obj_id]).choice(len(v), self.max_points, replace=False)]
            self._cache[obj_id] = (v, obj_id in self._sym)
        return self._cache[obj_id]


def build_datasets(cfg: TrainConfig) -> tuple[Any, Any, ModelPoints | None]:
    """(training set, validation set or None, validation model points or None) for ``cfg``."""
    from ..data.bop import BopDataset
    from ..data.three_view import ThreeViewDataset

    def open_bop(path: str, what: str) -> BopDataset:
        if not Path(path).is_dir():
            raise ValueError(f"{what}: no such directory {path!r} (expected a BOP dataset directory)")
        try:
            return BopDataset(path, split=cfg.split)
        except FileNotFoundError as e:
            raise ValueError(f"{what}: {e}") from None

    bop = open_bop(cfg.data, "data")
    ids = bop.obj_ids
    if cfg.val_data:
        train_ids, val_ids, vbop = ids, None, open_bop(cfg.val_data, "val_data")
    else:
        train_ids, val_ids = split_objects(ids, cfg.val_fraction, cfg.seed)
        vbop = bop
    views = ThreeViewDataset(bop, three_view_config(cfg), seed=cfg.seed, obj_ids=train_ids)
    train_set = QueriesPerObject(views, views.groups, cfg.queries_per_object, cfg.seed)
    val_set = points = None
    if cfg.val_every and (val_ids is None or val_ids):
        val_set = ThreeViewDataset(vbop, three_view_config(cfg, augment=False), seed=cfg.seed + 1, obj_ids=val_ids)
        points = ModelPoints(vbop, seed=cfg.seed)
    return train_set, val_set, points


def model_config(cfg: TrainConfig):
    """The run's :class:`posematcher.model.PoseMatcherConfig`: the ``cfg.model`` preset with the training-only
    options of the run (``prune_keep_gt``)."""
    from ..model.config import PRESETS, PoseMatcherConfig

    if cfg.model not in PRESETS:
        raise ValueError(f"model: expected one of {tuple(PRESETS)}, got {cfg.model!r}")
    base = PoseMatcherConfig.preset(cfg.model)
    return dataclasses.replace(base, transformer=dataclasses.replace(base.transformer,
                                                                     prune_keep_gt=cfg.prune_keep_gt))


def build_loss(cfg: TrainConfig) -> PoseMatcherLoss:
    """The run's loss: :class:`PoseMatcherLoss` with ``alpha = cfg.refine_weight`` and ``cfg.prune_weight``
    (other weights: LoFTR's)."""
    return PoseMatcherLoss(LossConfig(refine_weight=cfg.refine_weight, prune_weight=cfg.prune_weight))


def starts_fresh(cfg: TrainConfig, resume: bool = False) -> bool:
    """Whether a run of ``cfg`` starts from its initialisation: no ``init_weights`` and, with ``resume``, no
    checkpoint in ``cfg.out`` to continue.  Only then does a pretrained backbone (``cpu_xfeat*``) read its file."""
    if cfg.init_weights:
        return False
    return not (resume and latest_checkpoint(Path(cfg.out) / "checkpoints") is not None)


def train_from_config(cfg: TrainConfig, resume: bool = False, time_limit_s: float | None = None,
                      stop_at_step: int | None = None) -> dict[str, Any]:
    """Builds the model, loss and data of ``cfg`` and trains (this process's part under torchrun); see
    :meth:`Trainer.fit` for ``resume``, ``time_limit_s`` and ``stop_at_step``."""
    from ..model import build_model
    from .validate import validate_posematcher

    info = init_distributed(cfg.device)
    try:
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        train_set, val_set, points = build_datasets(cfg)
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank (DDP also broadcasts rank 0's)
        model = build_model(model_config(cfg), use_kernels=cfg.use_kernels,
                            pretrained=None if starts_fresh(cfg, resume) else False)
        if cfg.init_weights:
            model.load_weights(cfg.init_weights)

        def validate_fn(m, batches, device, autocast_dtype):
            return validate_posematcher(m, batches, device, points, cfg.pnp_reproj_px, cfg.pnp_iterations,
                                        autocast_dtype=autocast_dtype)

        trainer = Trainer(cfg, model, train_set, build_loss(cfg), val_set=val_set, validate_fn=validate_fn,
                          dist=info)
        result = trainer.fit(resume=resume, time_limit_s=time_limit_s, stop_at_step=stop_at_step)
        result["rank"] = info.rank
        return result
    finally:
        shutdown_distributed(info)
