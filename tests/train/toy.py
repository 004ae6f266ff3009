"""A tiny model, dataset and loss that exercise the trainer the way PoseMatcher does (dict in, dict out, random
augmentation from the global RNGs in ``__getitem__``, dropout in the model), for tests and their subprocesses."""
from __future__ import annotations

import random
import time

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import Dataset


class ToyDataset(Dataset):
    """``n`` samples ``{"x": [dim], "y": [1]}``; ``x`` gets noise from torch, NumPy and ``random`` on each read."""

    def __init__(self, n: int = 32, dim: int = 8, sleep: float = 0.0, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, dim, generator=g)
        self.y = self.x @ torch.randn(dim, 1, generator=g) + 0.1 * torch.randn(n, 1, generator=g)
        self.sleep = sleep

    def __len__(self) -> int:
        return self.x.shape[0]

    def __getitem__(self, i: int) -> dict:
        if self.sleep:
            time.sleep(self.sleep)
        noise = 0.05 * torch.randn(self.x.shape[1]) + 0.01 * float(np.random.randn()) + 0.01 * random.random()
        return {"x": self.x[i] + noise, "y": self.y[i], "index": i}


class ToyModel(nn.Module):
    def __init__(self, dim: int = 8, hidden: int = 16, dropout: float = 0.1) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, 1))

    def forward(self, batch: dict) -> dict:
        return {"y": self.net(batch["x"])}


def toy_loss(pred: dict, batch: dict) -> dict:
    mse = ((pred["y"] - batch["y"]) ** 2).mean()
    return {"loss": mse, "loss_abs": (pred["y"] - batch["y"]).abs().mean().detach()}


def toy_validate(model, batches, device, autocast_dtype):
    """Sums for ``val_mse`` and ``val_within_0.5`` (fraction of |error| < 0.5)."""
    se = n = within = 0.0
    model.eval()
    with torch.no_grad():
        for b in batches:
            err = model({"x": b["x"].to(device)})["y"] - b["y"].to(device)
            se += float((err ** 2).sum())
            within += float((err.abs() < 0.5).sum())
            n += err.numel()
    model.train()
    return {"val_mse": (se, n), "val_within_0.5": (within, n)}
