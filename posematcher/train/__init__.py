"""Training: the losses (:mod:`posematcher.train.losses`), the trainer (:class:`Trainer`, ``posematcher
train``), its configuration, schedule, checkpoints, resumable sampling, DDP helpers, validation metrics and run
summaries."""
from .checkpoint import Checkpoint, latest_checkpoint, list_checkpoints, load_checkpoint, save_checkpoint
from .config import PRESETS as TRAIN_PRESETS
from .config import TrainConfig
from .distributed import DistInfo, init_distributed
from .losses import LossConfig, PoseMatcherLoss, coarse_targets, fine_l2_std_loss, focal_loss, refinement_l1_losses
from .sampler import QueriesPerObject, ResumableDistributedSampler, SeededDataset
from .schedule import WarmupCosine, lr_at, lr_factor
from .summary import summarize, write_summary
from .trainer import RunLockedError, Trainer
from .validate import coarse_match_counts, pnp_pose, validate_posematcher

__all__ = [
    "LossConfig", "PoseMatcherLoss", "coarse_targets", "focal_loss", "fine_l2_std_loss", "refinement_l1_losses",
    "TrainConfig", "TRAIN_PRESETS", "Trainer", "RunLockedError",
    "WarmupCosine", "lr_at", "lr_factor",
    "Checkpoint", "save_checkpoint", "load_checkpoint", "latest_checkpoint", "list_checkpoints",
    "ResumableDistributedSampler", "SeededDataset", "QueriesPerObject", "DistInfo", "init_distributed",
    "coarse_match_counts", "pnp_pose", "validate_posematcher", "summarize", "write_summary",
]
