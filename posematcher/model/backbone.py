"""ResNet-FPN feature extractor (LoFTR's ``ResNetFPN_8_2``): a coarse map at 1/8 and a fine map at 1/2."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["ResNetFPN", "BasicBlock"]

_LUMA = (0.299, 0.587, 0.114)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=1, stride=stride, padding=0, bias=False)


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs + BN, projection shortcut when strided), as LoFTR's."""

    def __init__(self, in_planes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(in_planes, planes, stride)
        self.conv2 = _conv3x3(planes, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None if stride == 1 and in_planes == planes else nn.Sequential(
            _conv1x1(in_planes, planes, stride), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class ResNetFPN(nn.Module):
    """ResNet-18-like encoder with a 3-level FPN (LoFTR ``ResNetFPN_8_2``).

    Args:
        initial_dim: channels of the 7x7 stride-2 stem (paper/LoFTR: 128).
        block_dims: widths of the stages at 1/2, 1/4, 1/8 (paper/LoFTR: 128, 196, 256).
        grayscale: the network takes 1 channel; a 3-channel RGB input is converted to luma first.

    Input ``x [B, 3, H, W]`` (or ``[B, 1, H, W]`` when ``grayscale``), H and W divisible by 8.
    Returns ``(feat_c [B, block_dims[2], H/8, W/8], feat_f [B, block_dims[0], H/2, W/2])``.

    Example:
        >>> net = ResNetFPN(16, (16, 24, 32))
        >>> fc, ff = net(torch.rand(1, 3, 64, 64))
        >>> tuple(fc.shape), tuple(ff.shape)
        ((1, 32, 8, 8), (1, 16, 32, 32))
    """

    def __init__(self, initial_dim: int = 128, block_dims: tuple[int, int, int] = (128, 196, 256),
                 grayscale: bool = False) -> None:
        super().__init__()
        self.grayscale = grayscale
        self.in_channels = 1 if grayscale else 3
        d1, d2, d3 = block_dims
        self.coarse_dim, self.fine_dim = d3, d1
        self.conv1 = nn.Conv2d(self.in_channels, initial_dim, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(initial_dim)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(BasicBlock(initial_dim, d1, 1), BasicBlock(d1, d1, 1))  # 1/2
        self.layer2 = nn.Sequential(BasicBlock(d1, d2, 2), BasicBlock(d2, d2, 1))  # 1/4
        self.layer3 = nn.Sequential(BasicBlock(d2, d3, 2), BasicBlock(d3, d3, 1))  # 1/8
        self.layer3_outconv = _conv1x1(d3, d3)
        self.layer2_outconv = _conv1x1(d2, d3)
        self.layer2_outconv2 = nn.Sequential(_conv3x3(d3, d3), nn.BatchNorm2d(d3), nn.LeakyReLU(), _conv3x3(d3, d2))
        self.layer1_outconv = _conv1x1(d1, d2)
        self.layer1_outconv2 = nn.Sequential(_conv3x3(d2, d2), nn.BatchNorm2d(d2), nn.LeakyReLU(), _conv3x3(d2, d1))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0.0)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.grayscale and x.shape[1] == 3:
            w = x.new_tensor(_LUMA).view(1, 3, 1, 1)
            x = (x * w).sum(dim=1, keepdim=True)
        x0 = self.relu(self.bn1(self.conv1(x)))
        x1 = self.layer1(x0)
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x3_out = self.layer3_outconv(x3)
        x3_up = F.interpolate(x3_out, scale_factor=2.0, mode="bilinear", align_corners=True)
        x2_out = self.layer2_outconv2(self.layer2_outconv(x2) + x3_up)
        x2_up = F.interpolate(x2_out, scale_factor=2.0, mode="bilinear", align_corners=True)
        x1_out = self.layer1_outconv2(self.layer1_outconv(x1) + x2_up)
        return x3_out, x1_out
