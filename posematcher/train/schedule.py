"""Linear warm-up then cosine decay of the learning rate (the paper: 5 warm-up epochs of 50, cosine decay).

``lr(step)`` for ``step = 0 .. total_steps`` (the rate used by the optimiser step number ``step + 1``):

* warm-up, ``step < W`` with ``W = round(warmup * total_steps)``: ``peak * (step + 1) / (W + 1)`` (never 0,
  reaching ``peak`` at ``step = W``);
* then ``min + (peak - min) * (1 + cos(pi * (step - W) / (total_steps - W))) / 2``, which is ``peak`` at
  ``step = W`` and ``min = min_lr_ratio * peak`` at ``step = total_steps``.

Example:
    >>> lrs = [lr_at(s, 100, 1e-4, warmup=0.1) for s in (0, 10, 100)]
    >>> [round(x / 1e-4, 4) for x in lrs]
    [0.0909, 1.0, 0.0]
"""
from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LRScheduler

__all__ = ["lr_factor", "lr_at", "WarmupCosine"]


def lr_factor(step: int, total_steps: int, warmup: float = 0.1, min_lr_ratio: float = 0.0) -> float:
    """The learning rate of step ``step`` as a fraction of the peak (see the module docstring)."""
    if isinstance(total_steps, bool) or not isinstance(total_steps, int) or total_steps < 1:
        raise ValueError(f"total_steps: expected an int >= 1, got {total_steps!r}")
    if not 0.0 <= warmup <= 1.0:
        raise ValueError(f"warmup: expected a fraction in [0, 1], got {warmup!r}")
    if not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"min_lr_ratio: expected a float in [0, 1], got {min_lr_ratio!r}")
    step = min(max(int(step), 0), total_steps)
    W = min(int(round(warmup * total_steps)), total_steps - 1)
    if step < W:
        return (step + 1) / (W + 1)
    progress = (step - W) / (total_steps - W)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def lr_at(step: int, total_steps: int, peak_lr: float, warmup: float = 0.1, min_lr_ratio: float = 0.0) -> float:
    """The learning rate of step ``step``: ``peak_lr * lr_factor(...)``."""
    return peak_lr * lr_factor(step, total_steps, warmup, min_lr_ratio)


class WarmupCosine(LRScheduler):
    """:class:`torch.optim.lr_scheduler.LRScheduler` for :func:`lr_factor`; call ``step()`` after each optimiser
    step.  Its ``state_dict()`` is plain JSON (ints and floats).

    Args:
        optimizer: the optimiser; each group's ``initial_lr`` (set from ``lr`` on construction) is its peak.
        total_steps: optimiser steps of the whole run.
        warmup: warm-up fraction of ``total_steps``.
        min_lr_ratio: final learning rate as a fraction of the peak.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, total_steps: int, warmup: float = 0.1,
                 min_lr_ratio: float = 0.0, last_epoch: int = -1) -> None:
        lr_factor(0, total_steps, warmup, min_lr_ratio)  # validates the arguments
        self.total_steps = int(total_steps)
        self.warmup = float(warmup)
        self.min_lr_ratio = float(min_lr_ratio)
        super().__init__(optimizer, last_epoch)

    def get_lr(self) -> list[float]:
        f = lr_factor(self.last_epoch, self.total_steps, self.warmup, self.min_lr_ratio)
        return [base * f for base in self.base_lrs]
