"""Viewpoint sets, the three-view sampler (query, T+, T-), its ground truth and augmentations, and the torch
``Dataset`` that produces the batch dict of ``docs/batch_format.md`` from a BOP cache.

Three-view sampling (PoseMatcher, Sec. 4.1): for a query view of an object, the positive template T+ is drawn
uniformly among the other views of that object whose rotation differs from the query's by an angle in
[5, 25] degrees (high co-visibility), the negative T- uniformly among the 5 views farthest in viewpoint (camera
direction seen from the object: the other side of the object, low co-visibility). From each template ``M = 2048`` pixels of the visible mask are sampled and back-projected with
the template depth into the object frame (``template_pts3d``; ``template_kpts`` are where features are sampled).
``extra_templates = n`` (not in the paper) adds n more templates after T+ and T-, views near the query
(:func:`sample_extra`), for an object cloud like the estimator's second pass; they are drawn and augmented with a
generator of their own, after the query, so the rest of a sample is the one without them (only the ground truth,
which searches every template's points, changes).

Ground truth (LoFTR / OnePose++ style): for each query coarse cell (stride 8, row-major; its centre in the query
crop is ``(8 j + 3.5, 8 i + 3.5)``) the surface point seen there is back-projected from the query depth, and
``gt_match`` is the index of the nearest *visible* template point within ``match_tol_px`` query-crop pixels
(converted to mm at that depth), else -1; ``gt_kpts`` are all template points projected into the query crop
(fine targets) and ``gt_visible`` says which are seen (depth test against the query depth, inside the crop).
3D-refinement targets (Sec. 3.5, CosyPose/DeepIM style) for a perturbed initial pose ``(R_init, t_init)``:
``gt_offset_2d`` = projection of the GT centroid minus that of the initial one (query-crop pixels) and
``gt_zoom = t_z / t_init_z``.

Augmentations: CDPN dynamic zoom-in of the query box (random shift and scale, square crop resized to a fixed size, K
updated), colour jitter, Gaussian noise and blur (every view, independently), random background replacement of the
query, one random rotation of the object's canonical frame applied to all three views, and (``inplane_rot_deg``)
a random roll of the query camera about its optical axis: the query crop rotated about its centre, with the pose
``R, t`` and ``K`` of the rolled camera (:func:`~posematcher.data.geometry.inplane_rotation`), so the network learns
to match across in-plane rotations its reference views do not have.

Example:
    >>> ds = ThreeViewDataset("cache/", ThreeViewConfig.cpu_small())        # doctest: +SKIP
    >>> loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2)
    >>> batch = next(iter(loader)); batch["image"].shape                     # [4, 3, 128, 128]
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from torch.utils.data import Dataset

from ..grid import coarse_cell_centres
from .bop import BopDataset, BopInstance
from .geometry import (apply_affine, axis_angle, backproject, compose_affine, crop_affine, crop_K, fibonacci_sphere,
                       inplane_rotation, look_at, pairwise_rotation_angles_deg, project, random_rotation, to_object)

__all__ = [
    "ThreeViewConfig", "ThreeViewDataset", "fibonacci_views", "distance_for_span", "sample_positive",
    "sample_negative", "sample_extra", "viewpoint_direction", "sample_template_points", "coarse_cell_centres", "query_ground_truth", "refinement_targets",
    "dzi_box", "crop_view", "roll_crop", "photometric", "apply_canonical_change", "mask_to_box",
]


# ------------------------------------------------------------------------------------------------- view sets

def distance_for_span(diameter: float, focal: float, span_px: float) -> float:
    """Camera distance (mm) at which the object's diameter spans ``span_px`` pixels."""
    if not (diameter > 0 and focal > 0 and span_px > 0):
        raise ValueError(f"diameter, focal, span_px: expected > 0, got {diameter}, {focal}, {span_px}")
    return float(focal * diameter / span_px)


def fibonacci_views(n_sphere: int, inplane_deg: Sequence[float] = (0.0,), distances: Sequence[float] = (1000.0,),
                    up: Sequence[float] = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Viewpoint set: Fibonacci sphere x in-plane rotation x distance. Returns R [N, 3, 3], t [N, 3] (cameras on
    the optical axis through the object origin), N = n_sphere * len(inplane_deg) * len(distances); order:
    distance-major, then in-plane, then sphere point."""
    dirs = fibonacci_sphere(n_sphere)
    Rs, ts = [], []
    for d in distances:
        for a in inplane_deg:
            for v in dirs:
                R, t = look_at(v, float(d), up=up, inplane_deg=float(a))
                Rs.append(R)
                ts.append(t)
    return np.stack(Rs), np.stack(ts)


# ----------------------------------------------------------------------------------------------- the sampler

def sample_positive(angles_deg: np.ndarray, rng: np.random.Generator, lo: float = 5.0, hi: float = 25.0,
                    exclude: int | None = None) -> int:
    """Index drawn uniformly among ``lo <= angle <= hi``; when none lies in range, the view whose angle is the
    closest to the range (never ``exclude``, the query itself)."""
    a = np.asarray(angles_deg, np.float64).copy()
    if exclude is not None:
        a[exclude] = np.nan
    ok = np.flatnonzero((a >= lo) & (a <= hi))
    if len(ok):
        return int(ok[rng.integers(0, len(ok))])
    gap = np.where(a < lo, lo - a, a - hi)
    gap[np.isnan(gap)] = np.inf
    if not np.isfinite(gap).any():
        raise ValueError("angles_deg: no candidate view for T+ (need at least two views of the object)")
    return int(np.argmin(gap))


def sample_negative(angles_deg: np.ndarray, rng: np.random.Generator, k: int = 5, exclude: int | None = None) -> int:
    """Index drawn uniformly among the ``k`` views farthest in rotation."""
    a = np.asarray(angles_deg, np.float64).copy()
    if exclude is not None:
        a[exclude] = -np.inf
    n_valid = int(np.isfinite(a).sum())
    if n_valid == 0:
        raise ValueError("angles_deg: no candidate view for T- (need at least two views of the object)")
    far = np.argsort(-a, kind="stable")[:min(k, n_valid)]
    return int(far[rng.integers(0, len(far))])


def sample_extra(angles_deg: np.ndarray, rng: np.random.Generator, n: int, max_deg: float = 45.0,
                 exclude: Sequence[int] = ()) -> list[int]:
    """``n`` distinct indices drawn uniformly among the views within ``max_deg`` of the query (rotation angle),
    never one of ``exclude``; when fewer lie within, the nearest remaining views fill up (fewer than ``n`` only when
    the object has fewer views)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n: expected an int >= 0, got {n!r}")
    if isinstance(max_deg, bool) or not isinstance(max_deg, (int, float)) or not 0 < max_deg <= 180:
        raise ValueError(f"max_deg: expected degrees in (0, 180], got {max_deg!r}")
    a = np.asarray(angles_deg, np.float64).copy()
    a[list(exclude)] = np.nan
    cand = np.flatnonzero(a <= max_deg)
    take = [int(i) for i in rng.permutation(cand)[:n]]
    if len(take) < n:
        rest = [int(i) for i in np.argsort(a, kind="stable") if np.isfinite(a[i]) and int(i) not in take]
        take += rest[: n - len(take)]
    return take


def viewpoint_direction(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit direction [3] from the object origin to the camera centre, in the object frame (``-R^T t``)."""
    c = -np.asarray(R, np.float64).T @ np.asarray(t, np.float64)
    return c / np.linalg.norm(c)


def sample_template_points(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                           m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Samples up to ``m`` pixels of ``mask`` with valid depth (without replacement) and back-projects them:
    returns (uv [n, 2] pixel centres, pts3d [n, 3] object frame, mm), n = min(m, #valid)."""
    vs, us = np.nonzero(mask & (depth > 0))
    if len(us) > m:
        sel = rng.choice(len(us), m, replace=False)
        us, vs = us[sel], vs[sel]
    uv = np.stack([us, vs], 1).astype(np.float64)
    pts = to_object(backproject(uv, depth[vs, us], K), R, t)
    return uv, pts


def _depth_bracket(depth: np.ndarray, valid: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max depth of the valid pixels among the 2x2 neighbours of each ``uv`` (nan when none)."""
    H, W = depth.shape
    u0, v0 = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    lo = np.full(len(uv), np.inf)
    hi = np.full(len(uv), -np.inf)
    for du in (0, 1):
        for dv in (0, 1):
            u, v = u0 + du, v0 + dv
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            uc, vc = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
            ok = inside & valid[vc, uc]
            d = depth[vc, uc].astype(np.float64)
            lo = np.where(ok, np.minimum(lo, d), lo)
            hi = np.where(ok, np.maximum(hi, d), hi)
    none = ~np.isfinite(lo)
    lo[none], hi[none] = np.nan, np.nan
    return lo, hi


def query_ground_truth(pts3d: np.ndarray, pts_valid: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                       A: np.ndarray, depth: np.ndarray, mask: np.ndarray, crop_hw: tuple[int, int], stride: int = 8,
                       match_tol_px: float = 4.0, visib_tol_mm: float = 1.0) -> dict[str, np.ndarray]:
    """Ground truth of a query for template points ``pts3d`` [M, 3] (object frame, ``pts_valid`` [M] bool).

    ``K`` and ``depth`` / ``mask`` are those of the full query image, ``A`` the 2x3 affine to the crop of size
    ``crop_hw``. Returns ``gt_kpts`` [M, 2] (crop pixels), ``gt_visible`` [M] bool, ``gt_match`` [Nc] int64."""
    Hc, Wc = crop_hw
    Kc = crop_K(K, A)
    kpts, z = project(pts3d, R, t, Kc)
    uv_full, _ = project(pts3d, R, t, K)
    in_crop = (kpts[:, 0] >= -0.5) & (kpts[:, 0] < Wc - 0.5) & (kpts[:, 1] >= -0.5) & (kpts[:, 1] < Hc - 0.5)
    valid_px = mask & (depth > 0)
    lo, hi = _depth_bracket(depth, valid_px, np.nan_to_num(uv_full, nan=-10.0))
    with np.errstate(invalid="ignore"):
        seen = (z >= lo - visib_tol_mm) & (z <= hi + visib_tol_mm)
    visible = pts_valid & in_crop & (z > 0) & seen
    # coarse matches: the surface point seen at each cell centre, nearest visible template point
    cells = coarse_cell_centres(Hc, Wc, stride)
    Ai = cv2.invertAffineTransform(A)
    full = np.round(apply_affine(Ai, cells)).astype(np.int64)
    H, W = depth.shape
    ok = (full[:, 0] >= 0) & (full[:, 0] < W) & (full[:, 1] >= 0) & (full[:, 1] < H)
    fu, fv = np.clip(full[:, 0], 0, W - 1), np.clip(full[:, 1], 0, H - 1)
    ok &= valid_px[fv, fu]
    gt_match = np.full(len(cells), -1, np.int64)
    vis_idx = np.flatnonzero(visible)
    if ok.any() and len(vis_idx):
        from scipy.spatial import cKDTree

        d = depth[fv[ok], fu[ok]].astype(np.float64)
        X = to_object(backproject(np.stack([fu[ok], fv[ok]], 1).astype(np.float64), d, K), R, t)
        f = 0.5 * (np.hypot(Kc[0, 0], Kc[1, 0]) + np.hypot(Kc[0, 1], Kc[1, 1]))  # focal in crop pixels (any roll)
        tol = match_tol_px * d / f
        dist, j = cKDTree(pts3d[vis_idx]).query(X, k=1)
        gt_match[np.flatnonzero(ok)] = np.where(dist <= tol, vis_idx[np.minimum(j, len(vis_idx) - 1)], -1)
    return {"gt_kpts": np.nan_to_num(kpts, nan=0.0, posinf=0.0, neginf=0.0), "gt_visible": visible,
            "gt_match": gt_match}


def refinement_targets(R: np.ndarray, t: np.ndarray, Kc: np.ndarray, rng: np.random.Generator,
                       max_rot_deg: float = 15.0, max_offset_px: float = 16.0,
                       zoom_range: tuple[float, float] = (0.85, 1.15)) -> dict[str, np.ndarray]:
    """A perturbed initial pose and the 3D-refinement targets that undo it.

    R_init = (random axis, angle U(0, max_rot_deg)) @ R; the initial centroid projection is the GT one minus an
    offset uniform in a disc of radius ``max_offset_px`` (crop pixels), and its depth ``t_z / zoom`` with
    ``zoom ~ U(zoom_range)``. Returns R_init, t_init, gt_offset_2d = p(t) - p(t_init) (pixels) and gt_zoom."""
    axis = rng.normal(size=3)
    R_init = axis_angle(axis, math.radians(rng.uniform(0.0, max_rot_deg))) @ R
    p = Kc @ t
    p = p[:2] / p[2]
    r, a = max_offset_px * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
    offset = np.array([r * math.cos(a), r * math.sin(a)])
    zoom = rng.uniform(*zoom_range)
    z_init = t[2] / zoom
    t_init = z_init * (np.linalg.inv(Kc) @ np.array([p[0] - offset[0], p[1] - offset[1], 1.0]))
    return {"R_init": R_init, "t_init": t_init, "gt_offset_2d": offset, "gt_zoom": np.float64(zoom)}


# --------------------------------------------------------------------------------------------- augmentations

def mask_to_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """Continuous box (x, y, w, h), pixel edges, of a mask's visible pixels."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("mask: empty (no visible pixel of the object)")
    return float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)


def dzi_box(box_xywh: Sequence[float], out_hw: tuple[int, int], rng: np.random.Generator | None,
            pad: float = 1.5, shift: float = 0.25, scale: tuple[float, float] = (0.75, 1.25)) -> tuple:
    """CDPN dynamic zoom-in: the box centre moved by U(-shift, shift) x (w, h), its size max(w, h) x pad x
    U(scale), with the aspect of ``out_hw``. ``rng=None``: no randomness (centred, scale 1)."""
    x, y, w, h = box_xywh
    cx, cy = x + w / 2, y + h / 2
    s = max(w, h) * pad
    if rng is not None:
        cx += w * rng.uniform(-shift, shift)
        cy += h * rng.uniform(-shift, shift)
        s *= rng.uniform(*scale)
    Ho, Wo = out_hw
    bw, bh = s * Wo / max(Ho, Wo), s * Ho / max(Ho, Wo)
    return cx - bw / 2, cy - bh / 2, bw, bh


def crop_view(rgb: np.ndarray, K: np.ndarray, box: Sequence[float], out_hw: tuple[int, int]):
    """Crops and resizes (bilinear, black outside the image). Returns (crop uint8 [H, W, 3], K_crop, A)."""
    A = crop_affine(box, (out_hw[1], out_hw[0]))
    crop = cv2.warpAffine(rgb, A, (out_hw[1], out_hw[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return crop, crop_K(K, A), A


def roll_crop(rgb: np.ndarray, K_crop: np.ndarray, A: np.ndarray, deg: float, out_hw: tuple[int, int]):
    """The crop ``A`` of ``rgb`` (:func:`crop_view`) turned by ``deg`` about its centre: the view of the crop's
    camera rolled about its optical axis (:func:`~posematcher.data.geometry.inplane_rotation`), resampled from
    ``rgb`` in one step.  Returns ``(crop uint8 [H, W, 3], K_rolled, A_rolled (image -> turned crop), Rz)``; a
    pose ``(R, t)`` of the crop's camera is ``(Rz R, Rz t)`` in the rolled one."""
    H, W = out_hw
    Ar, Rz, Kr = inplane_rotation(K_crop, float(deg), ((W - 1) / 2.0, (H - 1) / 2.0))
    A2 = compose_affine(Ar, A)
    crop = cv2.warpAffine(rgb, A2, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return crop, Kr, A2, Rz


def photometric(img: np.ndarray, rng: np.random.Generator, brightness: float = 0.3, contrast: float = 0.3,
                saturation: float = 0.3, hue: float = 0.05, noise_std: float = 0.03, blur_p: float = 0.3,
                max_blur_sigma: float = 1.5) -> np.ndarray:
    """Colour jitter (brightness, contrast, saturation, hue), Gaussian blur and noise on float32 [H, W, 3] in
    [0, 1]; returns a new array in [0, 1]."""
    x = img.astype(np.float32)
    x = x * rng.uniform(1 - brightness, 1 + brightness)
    m = x.mean()
    x = (x - m) * rng.uniform(1 - contrast, 1 + contrast) + m
    gray = x.mean(-1, keepdims=True)
    x = (x - gray) * rng.uniform(1 - saturation, 1 + saturation) + gray
    x = np.clip(x, 0, 1)
    if hue > 0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)              # float32: H in [0, 360)
        hsv[..., 0] = (hsv[..., 0] + 360.0 * rng.uniform(-hue, hue)) % 360.0
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if rng.random() < blur_p:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=rng.uniform(0.3, max_blur_sigma))
    if noise_std > 0:
        x = x + rng.normal(0, rng.uniform(0, noise_std), size=x.shape).astype(np.float32)
    return np.clip(x, 0, 1).astype(np.float32)


def apply_canonical_change(Rc: np.ndarray, Rs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Rotating the object frame by ``Rc`` (x_obj' = Rc x_obj) changes each object-to-camera rotation to
    ``R Rc^T`` (t unchanged); points back-projected afterwards are in the new frame."""
    return [np.asarray(R) @ np.asarray(Rc).T for R in Rs]


# ------------------------------------------------------------------------------------------------ the Dataset

@dataclass(frozen=True)
class ThreeViewConfig:
    """Three-view sampling and augmentation settings; the defaults are the paper's where it gives them
    (T+ in [5, 25] degrees, T- among the 5 farthest, M = 2048 points per template, stride 8).

    ``extra_templates > 0`` (not in the paper) adds that many more views of the object after T+ and T-, drawn
    among the views within ``extra_max_deg`` of the query (:func:`sample_extra`): an object cloud like the
    estimator's second pass, which matches against the points of the few best reference views (near-duplicate
    points of neighbouring views included). The sample then has ``2 + extra_templates`` templates."""
    query_size: tuple[int, int] = (256, 256)         # (H, W) of the query crop, multiples of stride
    template_size: tuple[int, int] = (256, 256)      # (H, W) of the template crops
    points_per_template: int = 2048
    pos_range_deg: tuple[float, float] = (5.0, 25.0)
    n_farthest: int = 5
    stride: int = 8
    min_visib_fract: float = 0.3                     # instances usable as query or template
    min_px: int = 256
    match_tol_px: float = 4.0                        # gt_match tolerance, query-crop pixels (at the cell's depth)
    visib_tol_mm: float = 1.0                        # gt_visible depth test: max(this, 1 % of the diameter)
    dzi_pad: float = 1.5
    dzi_shift: float = 0.25
    dzi_scale: tuple[float, float] = (0.75, 1.25)
    template_pad: float = 1.2
    augment: bool = True                             # photometric + DZI + background + canonical change
    canonical_change: bool = True
    background_p: float = 0.5                        # probability to replace the query background
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.05
    noise_std: float = 0.03
    blur_p: float = 0.3
    init_rot_deg: float = 15.0
    init_offset_px: float = 16.0
    init_zoom: tuple[float, float] = (0.85, 1.15)
    inplane_rot_deg: float = 0.0                     # query crop rolled by U(-this, this) degrees (augment)
    extra_templates: int = 0                         # more views beside T+ and T- (an inference-like cloud)
    extra_max_deg: float = 45.0                      # ... drawn among the views this near the query

    def __post_init__(self):
        for name in ("query_size", "template_size"):
            h, w = getattr(self, name)
            if h <= 0 or w <= 0 or h % self.stride or w % self.stride:
                raise ValueError(f"{name}: expected positive multiples of stride {self.stride}, got {(h, w)}")
        if self.points_per_template < 1:
            raise ValueError(f"points_per_template: expected >= 1, got {self.points_per_template}")
        lo, hi = self.pos_range_deg
        if not 0 <= lo < hi:
            raise ValueError(f"pos_range_deg: expected 0 <= lo < hi, got {self.pos_range_deg}")
        if not 0 <= self.inplane_rot_deg <= 180:
            raise ValueError(f"inplane_rot_deg: expected degrees in [0, 180], got {self.inplane_rot_deg!r}")
        if isinstance(self.extra_templates, bool) or not isinstance(self.extra_templates, int) \
                or self.extra_templates < 0:
            raise ValueError(f"extra_templates: expected an int >= 0, got {self.extra_templates!r}")
        if isinstance(self.extra_max_deg, bool) or not isinstance(self.extra_max_deg, (int, float)) \
                or not 0 < self.extra_max_deg <= 180:
            raise ValueError(f"extra_max_deg: expected degrees in (0, 180], got {self.extra_max_deg!r}")

    @classmethod
    def paper(cls) -> "ThreeViewConfig":
        return cls()

    @classmethod
    def cpu_small(cls) -> "ThreeViewConfig":
        """Small crops and few points, for CPU smoke training and tests."""
        return cls(query_size=(128, 128), template_size=(128, 128), points_per_template=256, min_px=64)


class ThreeViewDataset(Dataset):
    """torch ``Dataset`` of three-view training samples read from a BOP dataset (our ``posematcher render``
    cache, or any BOP split with depth and ``mask_visib``). Item ``i`` uses instance ``i`` as the query; templates
    are other instances of the same object. Items are deterministic in (seed, epoch, index): call
    :meth:`set_epoch` for new augmentations. No GL context is needed (it reads rendered images).

    Returns the dict of ``docs/batch_format.md`` for one sample (``torch.utils.data.default_collate`` stacks it)."""

    def __init__(self, root: str | Path | BopDataset, config: ThreeViewConfig | None = None, split: str = "train_pbr",
                 seed: int = 0, obj_ids: Sequence[int] | None = None, materials: Sequence[np.ndarray] | None = None):
        self.cfg = config or ThreeViewConfig()
        self.bop = root if isinstance(root, BopDataset) else BopDataset(root, split=split)
        self.seed = int(seed)
        self.epoch = 0
        self.instances: list[BopInstance] = self.bop.instances(self.cfg.min_visib_fract, self.cfg.min_px, obj_ids)
        counts: dict[int, int] = {}
        for inst in self.instances:
            counts[inst.obj_id] = counts.get(inst.obj_id, 0) + 1
        self.instances = [x for x in self.instances if counts[x.obj_id] >= 2]
        groups: dict[int, list[int]] = {}
        for k, inst in enumerate(self.instances):
            groups.setdefault(inst.obj_id, []).append(k)
        self.groups = {o: np.asarray(v) for o, v in groups.items()}
        self._R = {o: np.stack([self.instances[k].R for k in v]) for o, v in self.groups.items()}
        self._dirs = {o: np.stack([viewpoint_direction(self.instances[k].R, self.instances[k].t) for k in v])
                      for o, v in self.groups.items()}
        self._pos_in_group = {k: (inst.obj_id, int(np.flatnonzero(self.groups[inst.obj_id] == k)[0]))
                              for k, inst in enumerate(self.instances)}
        if not self.instances:
            raise ValueError(f"{self.bop.split_dir}: no object with two or more usable views "
                             f"(visib_fract >= {self.cfg.min_visib_fract}, >= {self.cfg.min_px} px)")
        need = 3 + self.cfg.extra_templates
        if self.cfg.extra_templates and any(len(g) < need for g in self.groups.values()):
            few = sorted(o for o, g in self.groups.items() if len(g) < need)
            raise ValueError(f"extra_templates: {self.cfg.extra_templates} extra templates need >= {need} usable "
                             f"views of every object (query, T+, T- and the extras); objects {few[:10]} have fewer")
        self.diameters = {o: self.bop.diameter(o) for o in self.groups}
        self._materials = materials
        self._bg = None

    def __len__(self) -> int:
        return len(self.instances)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _background(self):
        if self._bg is None:
            from .render import BackgroundSampler   # numpy/cv2 only; no GL context

            self._bg = BackgroundSampler(self._materials)
        return self._bg

    def _load(self, inst: BopInstance) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rgb = self.bop.read_rgb(inst.scene_id, inst.im_id)
        depth = self.bop.read_depth(inst.scene_id, inst.im_id)
        if depth is None:
            raise ValueError(f"{self.bop.split_dir}: scene {inst.scene_id} image {inst.im_id} has no depth; the "
                             f"three-view sampler back-projects template pixels with depth")
        mask = self.bop.read_mask(inst.scene_id, inst.im_id, inst.gt_idx, visib=True)
        return rgb, depth, mask

    def sample_indices(self, index: int, rng: np.random.Generator) -> tuple[int, int, int, np.ndarray]:
        """(query, T+, T-) instance indices and the query-to-group rotation angles (degrees). T+ by the rotation
        angle; T- by the viewpoint angle (direction object -> camera), so that a view rolled by 180 degrees about
        the optical axis (rotation angle 180, same visible surface) is not taken for the far side."""
        obj, pos = self._pos_in_group[index]
        ang = pairwise_rotation_angles_deg(self.instances[index].R[None], self._R[obj])[0]
        lo, hi = self.cfg.pos_range_deg
        p = sample_positive(ang, rng, lo, hi, exclude=pos)
        d = self._dirs[obj]
        view_ang = np.degrees(np.arccos(np.clip(d @ d[pos], -1.0, 1.0)))
        n = sample_negative(view_ang, rng, self.cfg.n_farthest, exclude=pos)
        g = self.groups[obj]
        return index, int(g[p]), int(g[n]), ang

    def __getitem__(self, index: int) -> dict:
        import torch

        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range [0, {len(self)})")
        cfg = self.cfg
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        qi, pi, ni, ang = self.sample_indices(index, rng)
        views = [self.instances[k] for k in (qi, pi, ni)]
        Rc = random_rotation(rng)    # always drawn, so that switching the change off leaves the rest identical
        if not (cfg.augment and cfg.canonical_change):
            Rc = np.eye(3)
        Rs = apply_canonical_change(Rc, [v.R for v in views])
        diameter = self.diameters[views[0].obj_id]

        # templates T+ and T-
        t_imgs, t_kpts, t_pts, t_mask, t_K = [], [], [], [], []

        def add_template(v, R, gen):
            img, kp, p3, valid, Kc = self._template(v, R, gen)
            t_imgs.append(img)
            t_kpts.append(kp)
            t_pts.append(p3)
            t_mask.append(valid)
            t_K.append(Kc)

        for v, R in zip(views[1:], Rs[1:]):
            add_template(v, R, rng)

        # query
        q, Rq = views[0], Rs[0]
        rgb, depth, mask = self._load(q)
        if cfg.augment and rng.random() < cfg.background_p:
            bg = self._background().sample(rng, *rgb.shape[:2])
            rgb = np.where(mask[..., None], rgb, bg)
        H, W = cfg.query_size
        box = dzi_box(mask_to_box(mask), (H, W), rng if cfg.augment else None, pad=cfg.dzi_pad,
                      shift=cfg.dzi_shift, scale=cfg.dzi_scale)
        crop, Kq, A = crop_view(rgb, q.K, box, (H, W))
        Rq_cam, tq_cam = Rq, np.asarray(q.t, np.float64)
        if cfg.augment and cfg.inplane_rot_deg > 0:
            # roll the query camera about its optical axis: the crop rotated about its centre, the pose and K
            # of that rolled camera (the ground truth below follows the composed affine)
            roll = rng.uniform(-cfg.inplane_rot_deg, cfg.inplane_rot_deg)
            crop, Kq, A, Rz = roll_crop(rgb, Kq, A, roll, (H, W))
            Rq_cam, tq_cam = Rz @ Rq, Rz @ tq_cam
        img = crop.astype(np.float32) / 255.0
        if cfg.augment:
            img = self._photometric(img, rng)
        if cfg.extra_templates:
            # more views near the query, from a generator of their own: the draws above are those without them
            gx = np.random.default_rng([self.seed, self.epoch, int(index), 1])
            g = self.groups[q.obj_id]
            pos = [self._pos_in_group[k][1] for k in (qi, pi, ni)]
            extra = [self.instances[int(g[e])] for e in sample_extra(ang, gx, cfg.extra_templates,
                                                                       cfg.extra_max_deg, pos)]
            for v, R in zip(extra, apply_canonical_change(Rc, [v.R for v in extra])):
                add_template(v, R, gx)
                Rs.append(R)
            views += extra
        pts_all = np.concatenate(t_pts, 0)
        valid_all = np.concatenate(t_mask, 0)
        gt = query_ground_truth(pts_all, valid_all, Rq, q.t, q.K, A, depth, mask, (H, W), cfg.stride,
                                cfg.match_tol_px, max(cfg.visib_tol_mm, 0.01 * diameter))
        ref = refinement_targets(Rq_cam, tq_cam, Kq, rng, cfg.init_rot_deg, cfg.init_offset_px, cfg.init_zoom)

        def f32(x):
            return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))

        return {
            "image": f32(img.transpose(2, 0, 1)),
            "K": f32(Kq),
            "template_images": f32(np.stack(t_imgs).transpose(0, 3, 1, 2)),
            "template_kpts": f32(np.stack(t_kpts)),
            "template_pts3d": f32(np.stack(t_pts)),
            "template_mask": torch.from_numpy(np.stack(t_mask)),
            "R": f32(Rq_cam), "t": f32(tq_cam),
            "gt_match": torch.from_numpy(gt["gt_match"]),
            "gt_kpts": f32(gt["gt_kpts"]),
            "gt_visible": torch.from_numpy(gt["gt_visible"]),
            "R_init": f32(ref["R_init"]), "t_init": f32(ref["t_init"]),
            "gt_offset_2d": f32(ref["gt_offset_2d"]),
            "gt_zoom": torch.tensor(float(ref["gt_zoom"]), dtype=torch.float32),
            "diameter": torch.tensor(float(diameter), dtype=torch.float32),
            "obj_id": torch.tensor(q.obj_id, dtype=torch.int64),
            "template_R": f32(np.stack(Rs[1:])), "template_t": f32(np.stack([v.t for v in views[1:]])),
            "template_K": f32(np.stack(t_K)),
        }

    def _template(self, v: BopInstance, R: np.ndarray, rng: np.random.Generator) -> tuple:
        """One template of a sample: (crop float32 [Ht, Wt, 3], keypoints [Mt, 2], points [Mt, 3], valid [Mt],
        K of the crop) of view ``v`` with the object rotation ``R`` (after the canonical change)."""
        cfg = self.cfg
        Mt = cfg.points_per_template
        Ht, Wt = cfg.template_size
        rgb, depth, mask = self._load(v)
        uv, pts = sample_template_points(mask, depth, v.K, R, v.t, Mt, rng)
        box = dzi_box(mask_to_box(mask), (Ht, Wt), None, pad=cfg.template_pad)
        crop, Kc, A = crop_view(rgb, v.K, box, (Ht, Wt))
        img = crop.astype(np.float32) / 255.0
        if cfg.augment:
            img = self._photometric(img, rng)
        n = len(uv)
        kp = np.zeros((Mt, 2))
        p3 = np.zeros((Mt, 3))
        kp[:n], p3[:n] = apply_affine(A, uv), pts
        valid = np.zeros(Mt, bool)
        valid[:n] = True
        return img, kp, p3, valid, Kc

    def _photometric(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        c = self.cfg
        return photometric(img, rng, c.brightness, c.contrast, c.saturation, c.hue, c.noise_std, c.blur_p)
