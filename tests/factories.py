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


# ---- model (tests/model, bench/bm_model.py) ---------------------------------------------------------------------

def tiny_model_config(**parts):
    """A tiny PoseMatcherConfig for fast tests (backbone 8/8/16/32, 2 heads, 3 layers, fine matcher and refiner
    on, refiner set of 16; coarse threshold 0 so that a random network has mutual-NN matches).  ``parts`` replace whole sub-configs or fields of them, e.g.
    ``tiny_model_config(transformer={"layer_type": "onepose"})``."""
    import dataclasses

    from posematcher.model.config import (BackboneConfig, CoarseConfig, FineConfig, PoseMatcherConfig,
                                          RefinerConfig, TransformerConfig)

    cfg = PoseMatcherConfig(
        name="tiny",
        backbone=BackboneConfig(initial_dim=8, block_dims=(8, 16, 32)),
        transformer=TransformerConfig(nhead=2, pe3d_hidden=(8, 16)),
        coarse=CoarseConfig(threshold=0.0),
        fine=FineConfig(enabled=True, nhead=2),
        refiner=RefinerConfig(num_matches=16, nhead=2, cnn_channels=8, hidden=16, zoom_bins=10),
    )
    for k, v in parts.items():
        sub = getattr(cfg, k)
        cfg = dataclasses.replace(cfg, **{k: dataclasses.replace(sub, **v) if isinstance(v, dict) else v})
    return cfg


def model_batch(B: int = 2, H: int = 64, W: int = 64, T: int = 2, Mt: int = 32, seed: int = 0,
                p_valid: float = 0.8, gt: bool = True) -> dict:
    """A synthetic training batch (docs/batch_format.md): random template crops/keypoints, object points in a
    100 mm box, a random pose ~600 mm away, and ground truth consistent with it: ``gt_kpts`` = projections,
    ``gt_visible`` = inside the crop (and a random 70%), ``gt_match[cell]`` = the valid visible point projecting
    nearest to the cell centre within 8 px (else -1), ``R_init, t_init`` = the pose with a few-mm/few-% shift."""
    g = torch.Generator().manual_seed(seed)
    M = T * Mt
    f = 1.2 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    R = torch.from_numpy(random_rotations(B, seed)).float()
    t = torch.cat([torch.randn(B, 2, generator=g) * 10, 600 + torch.randn(B, 1, generator=g) * 20], dim=1)
    pts = (torch.rand(B, T, Mt, 3, generator=g) - 0.5) * 100
    mask = torch.rand(B, T, Mt, generator=g) < p_valid
    mask[:, :, 0] = True
    batch = {
        "image": torch.rand(B, 3, H, W, generator=g),
        "K": K,
        "template_images": torch.rand(B, T, 3, H, W, generator=g),
        "template_kpts": torch.rand(B, T, Mt, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0]),
        "template_pts3d": pts,
        "template_mask": mask,
    }
    if not gt:
        return batch
    flat = pts.reshape(B, M, 3)
    cam = torch.einsum("bij,bmj->bmi", R, flat) + t[:, None]
    uvw = torch.einsum("bij,bmj->bmi", K, cam)
    uv = uvw[..., :2] / uvw[..., 2:]
    inside = (uv[..., 0] > -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < H - 0.5)
    vis = inside & (torch.rand(B, M, generator=g) < 0.7) & mask.reshape(B, M)
    hc, wc = H // 8, W // 8
    yy, xx = torch.meshgrid(torch.arange(hc) * 8 + 3.5, torch.arange(wc) * 8 + 3.5, indexing="ij")
    cells = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)  # [Nc, 2]
    d = torch.cdist(cells[None].expand(B, -1, -1), uv)  # [B, Nc, M]
    d = d.masked_fill(~vis[:, None, :], float("inf"))
    dmin, arg = d.min(dim=2)
    gt_match = torch.where(dmin < 8.0, arg, torch.full_like(arg, -1))
    t_init = t + torch.cat([torch.randn(B, 2, generator=g) * 3, torch.zeros(B, 1)], 1)
    t_init = t_init * torch.cat([torch.ones(B, 2), 1 + 0.03 * torch.randn(B, 1, generator=g)], 1)
    batch.update(R=R, t=t, gt_match=gt_match, gt_kpts=uv, gt_visible=vis, R_init=R.clone(), t_init=t_init,
                 diameter=torch.full((B,), 100.0 * 3 ** 0.5), obj_id=torch.arange(B))
    return batch


# ---- pipeline (tests/pipeline, tests/eval, bench/bm_pipeline.py) ---------------------------------------------

def tiny_pose_model(seed: int = 0, **parts):
    """A seeded tiny PoseMatcher in eval mode (``tiny_model_config(**parts)``; refiner on, fine matcher on)."""
    from posematcher.model import build_model

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_model(tiny_model_config(**parts)).eval()


def plane_views(n: int = 6, H: int = 96, W: int = 128, seed: int = 0, depth_mm: float = 500.0):
    """``n`` posed views of a textured plane patch without rendering: random RGB, an elliptic mask, a constant
    depth ``depth_mm`` (so back-projection is exact), poses rotating about the optical axis and tilting; a
    :class:`posematcher.pose.ReferenceViews` with obj_id 1, diameter 100 mm."""
    from posematcher.data.geometry import axis_angle
    from posematcher.pose import ReferenceViews, View

    rng = np.random.default_rng(seed)
    K = np.array([[150.0, 0.0, (W - 1) / 2], [0.0, 150.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    yy, xx = np.mgrid[0:H, 0:W]
    views = []
    for i in range(n):
        R = axis_angle(np.array([0.0, 0.0, 1.0]), 2 * math.pi * i / n) @ axis_angle(np.array([1.0, 0.0, 0.0]),
                                                                                      0.3 * (i % 3))
        t = np.array([0.0, 0.0, depth_mm])
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cx, cy = W / 2 + rng.uniform(-8, 8), H / 2 + rng.uniform(-8, 8)
        mask = ((xx - cx) / (0.3 * W)) ** 2 + ((yy - cy) / (0.3 * H)) ** 2 < 1.0
        depth = np.where(mask, depth_mm, 0.0).astype(np.float32)
        views.append(View(rgb, mask, depth, K, R, t, i))
    return ReferenceViews.from_list(views, obj_id=1, diameter=100.0, name="test/plane")


def textured_benchmark(out, n_refs: int = 30, n_queries: int = 6, size=(320, 240), seed: int = 1):
    """The tiny two-object BOP benchmark of the pipeline tests (needs EGL): two procedurally textured boxes,
    queries spanning 150-200 px (easy for SIFT).  Returns the summary of ``make_benchmark``."""
    from posematcher.data.generate import make_benchmark
    from posematcher.data.procedural import textured_box

    objs = [textured_box(), textured_box((90.0, 70.0, 60.0), seed=3, name="procedural/box2")]
    return make_benchmark(objs, out, n_refs=n_refs, n_queries=n_queries, size=size,
                                    query_span_px=(150.0, 200.0), seed=seed)


def count_core_calls(monkeypatch):
    """Counts the calls into the compiled kernels from now on (``{function name: calls}``), by wrapping every
    function of the loaded ``posematcher`` core module: a kernel-vs-torch comparison checks with it that the kernel
    path really ran the kernels (a silent fallback would compare torch with torch)."""
    import collections

    from posematcher.ops._core import require_core

    core = require_core()
    counts: collections.Counter = collections.Counter()
    for name in dir(core):
        f = getattr(core, name)
        if name.startswith("_") or isinstance(f, type) or not callable(f):
            continue

        def wrap(*a, _f=f, _n=name, **k):
            counts[_n] += 1
            return _f(*a, **k)

        monkeypatch.setattr(core, name, wrap)
    return counts
