"""The coarse grid's cell centres, the package's one home for them (the network's coarse matches, the three-view
sampler's ground truth, validation).  Imports nothing of posematcher, so ``model`` and ``data`` may both use it.

Cell ``(i, j)`` of a stride-``s`` grid covers pixels ``s j .. s j + s - 1`` (columns) and ``s i .. s i + s - 1``
(rows); with pixel (u, v) the centre of column u, row v (docs: CONVENTIONS), its centre is
``(s j + (s - 1) / 2, s i + (s - 1) / 2)``.  Cells are row-major.

Example:
    >>> cell_centres(1, 2, 8).tolist()
    [[3.5, 3.5], [11.5, 3.5]]
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["COARSE_STRIDE", "check_crop_size", "cell_centres", "coarse_cell_centres"]

COARSE_STRIDE = 8       # pixels per coarse cell: the backbone's 1/8 map


def check_crop_size(value, name: str = "crop_size") -> int:
    """``value`` if it is a crop side the network takes (an int, a positive multiple of :data:`COARSE_STRIDE`),
    else a ValueError naming ``name``: the one check of every crop size (query crop, template crop, training crop).

    Example:
        >>> check_crop_size(320)
        320
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < COARSE_STRIDE \
            or value % COARSE_STRIDE:
        raise ValueError(f"{name}: expected a positive multiple of {COARSE_STRIDE} (the coarse stride), got {value!r}")
    return int(value)


def cell_centres(hc: int, wc: int, stride: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel centres ``[hc * wc, 2]`` (u, v) of the cells of an ``hc x wc`` grid of stride ``stride``, row-major."""
    y, x = torch.meshgrid(torch.arange(int(hc), device=device, dtype=dtype),
                          torch.arange(int(wc), device=device, dtype=dtype), indexing="ij")
    off = (stride - 1) / 2.0
    return torch.stack([x.reshape(-1) * stride + off, y.reshape(-1) * stride + off], dim=-1)


def coarse_cell_centres(height: int, width: int, stride: int = 8) -> np.ndarray:
    """Centres [Hc * Wc, 2] (u, v) of the coarse cells of an image, row-major: ``(s j + (s - 1) / 2, ...)``."""
    if height % stride or width % stride:
        raise ValueError(f"height, width: expected multiples of stride {stride}, got {height}x{width}")
    return cell_centres(height // stride, width // stride, stride, dtype=torch.float64).numpy()
