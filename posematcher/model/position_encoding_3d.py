"""Learned 3D position encoding of object points (a 3-layer MLP, as SurfEmb / OnePose++)."""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["PositionEncoding3D"]


class PositionEncoding3D(nn.Module):
    """Adds ``MLP(normalise(pts))`` to object point features.

    The points of each sample are normalised by the template's extent: centred on the centre of the axis-aligned
    bounding box of its valid points and divided by half the box's largest side, so they lie in [-1, 1]^3 whatever
    the object's size (mm).  MLP: ``Linear(3, h1) - ReLU - Linear(h1, h2) - ReLU - Linear(h2, C)``.

    Args:
        d_model: C, the feature width.
        hidden: (h1, h2).

    Forward: ``feat [B, M, C]``, ``pts [B, M, 3]`` (object frame, mm), ``mask [B, M]`` bool (True = valid,
    optional) -> ``[B, M, C]``.

    Example:
        >>> pe = PositionEncoding3D(16)
        >>> pe(torch.zeros(2, 5, 16), torch.randn(2, 5, 3) * 50).shape
        torch.Size([2, 5, 16])
    """

    def __init__(self, d_model: int, hidden: tuple[int, int] = (64, 128)) -> None:
        super().__init__()
        h1, h2 = hidden
        self.mlp = nn.Sequential(nn.Linear(3, h1), nn.ReLU(inplace=True), nn.Linear(h1, h2), nn.ReLU(inplace=True),
                                 nn.Linear(h2, d_model))

    @staticmethod
    def normalize(pts: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``pts [B, M, 3]`` -> ``[B, M, 3]`` in [-1, 1] (valid points) by the per-sample bounding box."""
        if mask is None:
            lo, hi = pts.amin(dim=1, keepdim=True), pts.amax(dim=1, keepdim=True)
        else:
            m = mask[..., None]
            big = torch.finfo(pts.dtype).max
            lo = torch.where(m, pts, pts.new_tensor(big)).amin(dim=1, keepdim=True)
            hi = torch.where(m, pts, pts.new_tensor(-big)).amax(dim=1, keepdim=True)
            ok = mask.any(dim=1)[:, None, None]
            lo, hi = torch.where(ok, lo, torch.zeros_like(lo)), torch.where(ok, hi, torch.ones_like(hi))
        center = (lo + hi) / 2
        half = ((hi - lo) / 2).amax(dim=-1, keepdim=True).clamp(min=1e-6)
        return (pts - center) / half

    def forward(self, feat: torch.Tensor, pts: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return feat + self.mlp(self.normalize(pts, mask).to(feat.dtype))
