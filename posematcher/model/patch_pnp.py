"""The light Patch-PnP style CNN of the 3D refinement (after GDR-Net's learned Patch-PnP)."""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["PatchPnPNet"]


class PatchPnPNet(nn.Module):
    """Three 3x3 conv + GroupNorm + ReLU (strides 1, 2, 2), adaptive average pooling to 4x4, then three fully
    connected layers (GDR-Net's Patch-PnP: convs, flatten, FC, heads), so any coarse map size works.

    Args:
        in_channels: channels of the pixel-wise map.  channels: conv width.  hidden: FC width.
        out_features: outputs (here ``2 + K``: dT and the zoom logits).

    Forward: ``x [B, in_channels, h, w]`` -> ``[B, out_features]``.

    Example:
        >>> PatchPnPNet(6, 16, 32, 12)(torch.randn(2, 6, 8, 8)).shape
        torch.Size([2, 12])
    """

    def __init__(self, in_channels: int, channels: int = 128, hidden: int = 256, out_features: int = 102) -> None:
        super().__init__()
        groups = max(1, min(32, channels // 4))
        while channels % groups:
            groups -= 1
        layers: list[nn.Module] = []
        c_in = in_channels
        for stride in (1, 2, 2):
            layers += [nn.Conv2d(c_in, channels, 3, stride=stride, padding=1, bias=False),
                       nn.GroupNorm(groups, channels), nn.ReLU(inplace=True)]
            c_in = channels
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(4)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(16 * channels, hidden), nn.ReLU(inplace=True),
                                nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.pool(self.convs(x)))
