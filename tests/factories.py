"""Input factories shared by the tests and the benchmarks (bench/ imports them)."""
from __future__ import annotations

import math

import numpy as np
import torch


def qkv(B: int, L: int, S: int, H: int, D: int, dtype=torch.float32, seed: int = 0, scale: float = 1.0,
        requires_grad: bool = False):
    """Random linear-attention inputs q [B, L, H, D], k and v [B, S, H, D]."""
    g = torch.Generator().manual_seed(seed)
    q, k, v = (scale * torch.randn(B, n, H, D, generator=g, dtype=dtype) for n in (L, S, S))
    return tuple(t.requires_grad_(requires_grad) for t in (q, k, v))


def io_inputs(B: int, N: int, M: int, H: int, D: int, dtype=torch.float32, seed: int = 0,
              requires_grad: bool = False):
    """Random IO-Layer inputs (q_i, k_i, v_i [B, N, H, D], q_o, k_o, v_o [B, M, H, D])."""
    g = torch.Generator().manual_seed(seed)
    ts = [torch.randn(B, n, H, D, generator=g, dtype=dtype) for n in (N, N, N, M, M, M)]
    return tuple(t.requires_grad_(requires_grad) for t in ts)


def random_mask(B: int, L: int, p_valid: float = 0.8, seed: int = 0, min_valid: int = 0) -> torch.Tensor:
    """Random bool mask [B, L] (True = valid) with at least ``min_valid`` valid entries per row."""
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(B, L, generator=g) < p_valid
    if min_valid:
        m[:, :min_valid] = True
    return m


def match_features(B: int, N: int, M: int, C: int, dtype=torch.float32, seed: int = 0, n_true: int | None = None,
                   noise: float = 0.1):
    """feat_i [B, N, C], feat_o [B, M, C] where the first ``n_true`` object points are noisy copies of image
    tokens (a planted correspondence, so matches exist), the rest random."""
    g = torch.Generator().manual_seed(seed)
    fi = torch.randn(B, N, C, generator=g, dtype=dtype)
    fo = torch.randn(B, M, C, generator=g, dtype=dtype)
    n_true = min(N, M) // 2 if n_true is None else n_true
    if n_true:
        perm = torch.randperm(N, generator=g)[:n_true]
        fo[:, :n_true] = fi[:, perm] + noise * torch.randn(B, n_true, C, generator=g, dtype=dtype)
    return fi * math.sqrt(C) ** 0.5, fo * math.sqrt(C) ** 0.5


def random_rotations(K: int, seed: int = 0) -> np.ndarray:
    """K uniformly random proper rotations [K, 3, 3] (float64)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(K, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def pose_inputs(K: int, P: int, seed: int = 0, noise_deg: float = 10.0, noise_mm: float = 10.0):
    """Model points [P, 3] (mm, ~100 mm object) and K (estimate, ground-truth) pose pairs near each other."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(P, 3)) * np.array([50.0, 30.0, 20.0])
    R_gt = random_rotations(K, seed + 1)
    t_gt = rng.normal(size=(K, 3)) * 50 + np.array([0, 0, 800.0])
    axis = rng.normal(size=(K, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.deg2rad(noise_deg) * rng.uniform(size=K)
    Kx = np.zeros((K, 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    Kx = Kx - Kx.transpose(0, 2, 1)
    dR = np.eye(3) + np.sin(ang)[:, None, None] * Kx + (1 - np.cos(ang))[:, None, None] * (Kx @ Kx)
    R_est = dR @ R_gt
    t_est = t_gt + rng.normal(size=(K, 3)) * noise_mm
    return pts, R_est, t_est, R_gt, t_gt
