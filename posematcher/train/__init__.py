"""Training: losses (:mod:`posematcher.train.losses`); the trainer comes later."""
from .losses import LossConfig, PoseMatcherLoss, coarse_targets, fine_l2_std_loss, focal_loss, refinement_l1_losses

__all__ = ["LossConfig", "PoseMatcherLoss", "coarse_targets", "focal_loss", "fine_l2_std_loss",
           "refinement_l1_losses"]
