"""Helpers shared by the model's modules: the float32 guard around the ops, pixel <-> grid_sample coordinates,
bilinear point sampling, fine-window sampling and the spatial expectation (LoFTR's FineMatching).

Pixel convention (CONVENTIONS.md): pixel (u, v) is the centre of column u, row v of the full-resolution crop.
A feature map of stride s has its cell (j, i) centred at pixel (s * j + (s - 1) / 2, s * i + (s - 1) / 2),
which is what ``grid_sample(align_corners=False)`` assumes with ``x = (u + 0.5) / W * 2 - 1``.
"""
from __future__ import annotations

from typing import Callable, TypeVar

import torch
import torch.nn.functional as F

__all__ = ["run_fp32", "backend_of", "pixel_to_grid", "sample_points", "window_offsets",
           "sample_windows", "spatial_expectation"]

T = TypeVar("T")
_HALF = (torch.bfloat16, torch.float16)


def backend_of(use_kernels: bool) -> str:
    return "auto" if use_kernels else "torch"


def run_fp32(fn: Callable[..., T], *tensors, **kwargs) -> T:
    """Calls ``fn(*args, **kwargs)`` in float32 (bf16/fp16 tensor args cast) with autocast disabled when
    autocast is on or an argument is bf16/fp16: the C++ kernels take float32/float64 only, and dual softmax and
    linear attention are numerically fragile in bf16.  Otherwise calls it unchanged."""
    ts = [t for t in tensors if isinstance(t, torch.Tensor)]
    dev = ts[0].device.type if ts else "cpu"
    if not (torch.is_autocast_enabled(dev) or any(t.dtype in _HALF for t in ts)):
        return fn(*tensors, **kwargs)
    cast = [t.float() if isinstance(t, torch.Tensor) and t.dtype in _HALF else t for t in tensors]
    with torch.autocast(device_type=dev, enabled=False):
        return fn(*cast, **kwargs)


def _f32(x: torch.Tensor) -> tuple[torch.Tensor, torch.dtype]:
    """Sampling runs in float32 at least: bf16 grid coordinates would be off by up to ~0.5 px at 256 px."""
    return (x.float(), x.dtype) if x.dtype in _HALF else (x, x.dtype)


def pixel_to_grid(uv: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Full-resolution pixel coordinates ``uv [..., 2]`` -> grid_sample coordinates (align_corners=False)
    for an image of ``size = (H, W)``: the same for every stride's feature map of that image."""
    H, W = size
    scale = uv.new_tensor([2.0 / W, 2.0 / H])
    return (uv + 0.5) * scale - 1.0


def sample_points(fmap: torch.Tensor, uv: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear features ``[B, P, C]`` of ``fmap [B, C, h, w]`` (any stride of an ``H x W`` image) at pixels
    ``uv [B, P, 2]``; zeros outside the image.  Sampled in float32 (returned in ``fmap``'s dtype)."""
    with torch.autocast(fmap.device.type, enabled=False):
        fmap, dt = _f32(fmap)
        grid = pixel_to_grid(uv.to(fmap.dtype), size)[:, :, None, :]  # [B, P, 1, 2]
        out = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out[..., 0].transpose(1, 2).to(dt)


def window_offsets(window: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Normalised window grid ``[window**2, 2]`` (x, y) in [-1, 1], row-major (y outer), as kornia's
    ``create_meshgrid(normalized_coordinates=True)``."""
    lin = torch.linspace(-1.0, 1.0, window, device=device, dtype=dtype)
    y, x = torch.meshgrid(lin, lin, indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)], dim=-1)


def sample_windows(fmap: torch.Tensor, centers: torch.Tensor, window: int, step_px: float,
                   size: tuple[int, int]) -> torch.Tensor:
    """``window x window`` bilinear windows ``[B, P, window**2, C]`` of ``fmap [B, C, h, w]`` centred at the
    pixels ``centers [B, P, 2]``, with samples ``step_px`` full-resolution pixels apart (row-major)."""
    r = window // 2
    offs = window_offsets(window, centers.device, centers.dtype) * (r * step_px)  # [WW, 2] pixels
    uv = centers[:, :, None, :] + offs[None, None]  # [B, P, WW, 2]
    with torch.autocast(fmap.device.type, enabled=False):
        fmap, dt = _f32(fmap)
        grid = pixel_to_grid(uv.to(fmap.dtype), size)
        out = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B, C, P, WW]
        return out.permute(0, 2, 3, 1).to(dt)


def spatial_expectation(sim: torch.Tensor, window: int) -> torch.Tensor:
    """LoFTR's FineMatching head: ``sim [..., window**2]`` -> softmax heatmap -> ``[..., 3]`` = (x, y)
    expectation in the normalised window [-1, 1] and the summed standard deviation of the two axes."""
    heat = torch.softmax(sim, dim=-1)
    grid = window_offsets(window, sim.device, sim.dtype)  # [WW, 2]
    coords = heat @ grid  # [..., 2]
    var = heat @ grid.square() - coords.square()
    std = torch.sqrt(torch.clamp(var, min=1e-10)).sum(-1, keepdim=True)
    return torch.cat([coords, std], dim=-1)
