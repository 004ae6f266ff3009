"""The object template: a feature point cloud built from posed reference views (PoseMatcher Sec. 3, test time).

From each reference view the object is cropped (its mask box, padded, resized to ``crop_size``), keypoints are
sampled on the mask where depth is valid (``"uniform"``: at random; ``"fps"``: farthest-point in the image, for
even coverage), their coarse and fine backbone features are sampled by
:meth:`PoseMatcher.extract_template_features`, and the pixels are back-projected with the depth into the object
frame.  Up to ``max_points`` (16k, as the paper) points are spread evenly over the views.

Rotated copies (``rotations``, an extension for queries at any roll): each reference crop is also turned about
its centre by each angle -- the view of the reference camera rolled about its optical axis -- and its keypoints'
features are sampled again there.  Each copy is a template view of its own (``view_R = Rz R``, ``view_t = Rz t``,
the rolled crop's ``K``; template view ``j`` is source view ``j // n`` at ``rotations[j % n]``), with the same 3D
points, so ``M`` and ``V`` grow ``n``-fold and view retrieval picks views and rolls at once with one backbone
pass of the query.

On disk: one safetensors file with ``feat_c [M, Cc]``, ``feat_f [M, Cf]``, ``pts3d [M, 3]`` (mm, object frame),
``kpts2d [M, 2]`` (pixels in the view's crop), ``view_idx [M]`` (int64), ``view_R [V, 3, 3]``, ``view_t [V, 3]``,
``view_K [V, 3, 3]`` (crop intrinsics), and the metadata JSON under the header key ``posematcher_template``
(format version, object id / name / diameter / symmetry, the network config and :func:`weights_id`, sampling
settings, source view ids, and ``source``: the dataset, split and annotations id the views came from, see
:attr:`ReferenceViews.source`).  Metadata fields are only ever added within a format version: a reader treats a
missing one as unknown (an older file without ``source`` matches no dataset), so the version changes only when
the tensors or the meaning of a field change.

Example:
    >>> views = ReferenceViews.from_bop("data/hope_bench", obj_id=1)                       # doctest: +SKIP
    >>> tpl = Template.build(views, weights="random", max_points=4096)                      # doctest: +SKIP
    >>> tpl.save("obj1.safetensors"); Template.load("obj1.safetensors").num_points          # doctest: +SKIP
    4096
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ..data.geometry import apply_affine, backproject, check_angles, rot_z, to_object
from ..data.three_view import crop_view, dzi_box, mask_to_box, roll_crop
from .config import SAMPLINGS, TemplateConfig
from .views import ReferenceViews, View, select_views_fps

__all__ = ["Template", "build_template", "sample_keypoints", "farthest_point_sampling_2d", "TEMPLATE_VERSION",
           "SAMPLINGS"]

TEMPLATE_VERSION = 1
_META_KEY = "posematcher_template"
_TENSORS = ("feat_c", "feat_f", "pts3d", "kpts2d", "view_idx", "view_R", "view_t", "view_K")


def farthest_point_sampling_2d(uv: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``k`` of the points ``uv [N, 2]`` by farthest-point sampling (random first point)."""
    n = len(uv)
    if k >= n:
        return np.arange(n)
    pts = uv.astype(np.float64)
    sel = np.empty(k, np.int64)
    sel[0] = int(rng.integers(0, n))
    d = ((pts - pts[sel[0]]) ** 2).sum(1)
    for i in range(1, k):
        sel[i] = int(np.argmax(d))
        d = np.minimum(d, ((pts - pts[sel[i]]) ** 2).sum(1))
    return sel


def sample_keypoints(view: View, k: int, sampling: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``k`` pixels of the view's mask with valid depth: ``(uv [n, 2] full-image pixel centres, pts3d [n, 3]
    object frame mm)``."""
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling: expected one of {SAMPLINGS}, got {sampling!r}")
    vs, us = np.nonzero(view.mask & (view.depth > 0))
    uv = np.stack([us, vs], 1).astype(np.float64)
    if len(uv) > k:
        sel = farthest_point_sampling_2d(uv, k, rng) if sampling == "fps" else rng.choice(len(uv), k, replace=False)
        uv = uv[np.sort(sel)]
    ui, vi = uv[:, 0].astype(np.int64), uv[:, 1].astype(np.int64)
    pts = to_object(backproject(uv, view.depth[vi, ui], view.K), view.R, view.t)
    return uv, pts


@dataclass(frozen=True, eq=False)
class Template:
    """An object's feature point cloud (see the module docstring for the fields and the file layout).

    ``M`` points, ``V`` views; ``meta`` holds ``obj_id``, ``name``, ``diameter`` (mm or None), ``symmetric``,
    ``weights_id``, ``model_config`` (dict), ``crop_size``, ``crop_pad``, ``sampling``, ``max_points``,
    ``view_percent``, ``view_ids`` (the source views), ``seed``, ``source`` (dict or None), ``rotations`` (the rolls
    of the rotated copies, :attr:`rotations`) and ``version``.
    """
    feat_c: torch.Tensor
    feat_f: torch.Tensor
    pts3d: torch.Tensor
    kpts2d: torch.Tensor
    view_idx: torch.Tensor
    view_R: torch.Tensor
    view_t: torch.Tensor
    view_K: torch.Tensor
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        M = self.pts3d.shape[0] if isinstance(self.pts3d, torch.Tensor) else -1
        want = {"feat_c": (M, None), "feat_f": (M, None), "pts3d": (M, 3), "kpts2d": (M, 2), "view_idx": (M,)}
        for name, shape in want.items():
            x = getattr(self, name)
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
            if x.dim() != len(shape) or any(s is not None and a != s for a, s in zip(x.shape, shape)):
                raise ValueError(f"{name}: expected shape {[('*' if s is None else s) for s in shape]}, got "
                                 f"{list(x.shape)}")
        V = self.view_R.shape[0]
        for name, shape in (("view_R", (V, 3, 3)), ("view_t", (V, 3)), ("view_K", (V, 3, 3))):
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"{name}: expected shape {list(shape)}, got {list(getattr(self, name).shape)}")
        if M == 0:
            raise ValueError("pts3d: the template has no point (empty masks or no valid depth in the views?)")
        if self.view_idx.dtype != torch.int64 or int(self.view_idx.min()) < 0 or int(self.view_idx.max()) >= V:
            raise ValueError(f"view_idx: expected int64 indices in [0, {V})")
        if "rotations" in self.meta:
            n = len(check_angles(self.meta["rotations"], "meta['rotations']", distinct=True))
            src = self.meta.get("view_ids")
            if V % n or (isinstance(src, list) and len(src) * n != V):
                raise ValueError(f"meta['rotations']: {n} rotated copies do not fit the template's {V} views"
                                 + (f" of {len(src)} source views" if isinstance(src, list) else ""))

    # ---- properties --------------------------------------------------------------------------------------
    @property
    def num_points(self) -> int:
        return int(self.pts3d.shape[0])

    @property
    def num_views(self) -> int:
        return int(self.view_R.shape[0])

    @property
    def obj_id(self) -> int:
        return int(self.meta.get("obj_id", 0))

    @property
    def rotations(self) -> tuple[float, ...]:
        """The rolls of the template's rotated copies, degrees (``(0.0,)``: none, also for files without the
        field); template view ``j`` is source view ``j // n`` at ``rotations[j % n]``."""
        return tuple(float(a) for a in self.meta.get("rotations", [0.0]))

    @property
    def weights_id(self) -> str:
        return str(self.meta.get("weights_id", ""))

    @property
    def model_config(self):
        """The :class:`PoseMatcherConfig` the features were extracted with."""
        from ..model.config import PoseMatcherConfig

        return PoseMatcherConfig.from_dict(self.meta["model_config"])

    def to_batch(self, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """The precomputed-template keys of the model's input dict (docs/batch_format.md), batch of 1."""
        return {"obj_feat_c": self.feat_c[None].to(device), "obj_feat_f": self.feat_f[None].to(device),
                "obj_pts3d": self.pts3d[None].to(device),
                "obj_mask": torch.ones(1, self.num_points, dtype=torch.bool, device=device)}

    def __repr__(self) -> str:
        return (f"Template(obj_id={self.obj_id}, points={self.num_points}, views={self.num_views}, "
                f"feat_c={self.feat_c.shape[1]}, feat_f={self.feat_f.shape[1]}, weights={self.weights_id!r})")

    # ---- subsets -----------------------------------------------------------------------------------------
    def subset_views(self, percent: float) -> "Template":
        """The points of ``percent`` % of the views, chosen by farthest-point sampling over orientations (views
        renumbered; fewer points: to keep the point budget, build with ``view_percent`` instead).  Not for a
        template with rotated copies (build it with ``view_percent``)."""
        if len(self.rotations) > 1:
            raise ValueError(f"template: subset_views of a template with rotated copies ({list(self.rotations)}) "
                             f"is not supported; build it with view_percent instead")
        keep = select_views_fps(self.view_R.double().numpy(), percent)
        remap = torch.full((self.num_views,), -1, dtype=torch.int64)
        remap[torch.from_numpy(keep)] = torch.arange(len(keep))
        sel = remap[self.view_idx] >= 0
        meta = dict(self.meta)
        meta["view_ids"] = [self.meta.get("view_ids", list(range(self.num_views)))[i] for i in keep]
        meta["view_percent"] = float(meta.get("view_percent", 100.0)) * percent / 100.0
        k = torch.from_numpy(keep)
        return Template(self.feat_c[sel], self.feat_f[sel], self.pts3d[sel], self.kpts2d[sel],
                        remap[self.view_idx[sel]], self.view_R[k], self.view_t[k], self.view_K[k], meta)

    # ---- I/O ---------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Writes the safetensors file (metadata JSON in its header); returns the path."""
        from safetensors.torch import save_file

        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tensors = {k: getattr(self, k).detach().contiguous().cpu() for k in _TENSORS}
        meta = dict(self.meta, version=TEMPLATE_VERSION)
        save_file(tensors, str(p), metadata={_META_KEY: json.dumps(meta)})
        return p

    @classmethod
    def load(cls, path: str | Path) -> "Template":
        """Reads a file written by :meth:`save` (ValueError for a missing, foreign or corrupt file)."""
        from safetensors import safe_open

        p = Path(path)
        if not p.is_file():
            raise ValueError(f"template: no such file {str(p)!r}")
        try:
            with safe_open(str(p), framework="pt") as fh:
                meta_s = (fh.metadata() or {}).get(_META_KEY)
                keys = set(fh.keys())
                tensors = {k: fh.get_tensor(k) for k in _TENSORS if k in keys}
        except Exception as exc:  # safetensors raises its own error types on a corrupt header
            raise ValueError(f"template: {str(p)!r} is not a readable safetensors file ({exc})") from None
        if meta_s is None:
            raise ValueError(f"template: {str(p)!r} has no {_META_KEY!r} metadata (not a posematcher template)")
        missing = [k for k in _TENSORS if k not in tensors]
        if missing:
            raise ValueError(f"template: {str(p)!r} lacks tensors {missing}")
        try:
            meta = json.loads(meta_s)
        except json.JSONDecodeError as exc:
            raise ValueError(f"template: {str(p)!r} has malformed metadata JSON ({exc})") from None
        if int(meta.get("version", -1)) > TEMPLATE_VERSION:
            raise ValueError(f"template: {str(p)!r} has format version {meta.get('version')}, newer than this "
                             f"posematcher's {TEMPLATE_VERSION}")
        return cls(**tensors, meta=meta)

    # ---- building ----------------------------------------------------------------------------------------
    @classmethod
    def build(cls, views: ReferenceViews, **kw) -> "Template":
        """:func:`build_template`."""
        return build_template(views, **kw)

    @classmethod
    def from_bop(cls, root, obj_id: int, split: str = "train", **kw) -> "Template":
        """:func:`build_template` over :meth:`ReferenceViews.from_bop`."""
        return build_template(ReferenceViews.from_bop(root, obj_id, split), **kw)


def _split_budget(total: int, n: int) -> list[int]:
    q, r = divmod(int(total), int(n))
    return [q + (1 if i < r else 0) for i in range(n)]


def build_template(views: ReferenceViews, model=None, weights: str | Path | None = None, *,
                   config: TemplateConfig | None = None, use_kernels: bool = True,
                   overrides: Mapping[str, Mapping[str, Any]] | None = None, progress: bool = False,
                   weights_id: str | None = None, **settings) -> Template:
    """Builds a :class:`Template` from posed reference views.

    Args:
        views: the reference views (:class:`ReferenceViews`; ``views.obj_id``, ``diameter``, ``symmetric`` and
            ``name`` go into the metadata).
        model: a :class:`PoseMatcher` to use (then pass ``weights_id`` to name its weights), or None to load one
            with ``weights`` (:mod:`posematcher.pose.weights`), ``use_kernels`` and ``overrides``.
        config: a :class:`~posematcher.pose.config.TemplateConfig`; by default the settings recorded with the
            weights (:meth:`TemplateConfig.for_model`).  ``settings``: fields of it to change, e.g.
            ``max_points=4096``, ``crop_size=192``, ``rotations=(0, 90, 180, 270)``, ``view_percent=25``,
            ``sampling="fps"``, ``seed=1`` (the fields and what they do: :class:`TemplateConfig`).
        progress: a progress bar.
    """
    from ..model import PoseMatcher
    from .weights import load_model

    if not isinstance(views, ReferenceViews):
        raise TypeError(f"views: expected ReferenceViews, got {type(views).__name__}")
    if model is None:
        model, weights_id = load_model(weights, use_kernels=use_kernels, overrides=overrides)
    elif not isinstance(model, PoseMatcher):
        raise TypeError(f"model: expected a PoseMatcher, got {type(model).__name__}")
    elif weights_id is None:
        weights_id = "unnamed"
    if config is not None and not isinstance(config, TemplateConfig):
        raise TypeError(f"config: expected a TemplateConfig, got {type(config).__name__}")
    settings = {k: v for k, v in settings.items() if v is not None}      # None: the weights' setting
    cfg = TemplateConfig.for_model(model, **settings) if config is None else dataclasses.replace(config, **settings)
    max_points, sampling, view_percent, crop_size, crop_pad, batch_size, seed, rots = (
        cfg.max_points, cfg.sampling, cfg.view_percent, cfg.crop_size, cfg.crop_pad, cfg.batch_size, cfg.seed,
        cfg.rotations)
    n_rot = len(rots)
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    keep = select_views_fps(views.R, view_percent)
    sub = views.subset(keep)
    budget = _split_budget(max_points, len(sub))
    rng = np.random.default_rng(int(seed))
    S = crop_size
    fc, ff, p3, k2, vi, Ks, Rs, ts = [], [], [], [], [], [], [], []
    from tqdm import tqdm

    step = max(1, batch_size // n_rot)
    bar = tqdm(total=len(sub), desc="template", unit="view", disable=not progress, dynamic_ncols=True)
    try:
        for b0 in range(0, len(sub), step):
            imgs, kps, pts, idx = [], [], [], []
            for i in range(b0, min(len(sub), b0 + step)):
                v = sub[i]
                if budget[i] == 0 or not v.mask.any():
                    for deg in rots:
                        Rz = rot_z(deg)
                        Ks.append(np.eye(3)), Rs.append(Rz @ v.R), ts.append(Rz @ v.t)
                    continue
                uv, xyz = sample_keypoints(v, budget[i], sampling, rng)
                box = dzi_box(mask_to_box(v.mask), (S, S), None, pad=crop_pad)
                crop, Kc, A = crop_view(v.rgb, v.K, box, (S, S))
                for r, deg in enumerate(rots):
                    crop_r, Kr, Ar, Rz = (crop, Kc, A, np.eye(3)) if deg % 360.0 == 0.0 else \
                        roll_crop(v.rgb, Kc, A, deg, (S, S))
                    Ks.append(Kr), Rs.append(Rz @ v.R), ts.append(Rz @ v.t)
                    kp = apply_affine(Ar, uv) if len(uv) else np.zeros((0, 2))
                    # the plain crop holds its mask box; a turned one may cut keypoints off at its corners
                    inside = ((kp >= -0.5) & (kp <= S - 0.5)).all(1) if deg % 360.0 else np.ones(len(kp), bool)
                    if not inside.any():
                        continue
                    imgs.append(crop_r)
                    kps.append(kp[inside])
                    pts.append(xyz[inside])
                    idx.append(i * n_rot + r)
            if imgs:
                P = max(len(k) for k in kps)
                kp = np.zeros((len(kps), P, 2), np.float32)
                for j, k in enumerate(kps):
                    kp[j, :len(k)] = k
                x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(255.0)
                with torch.inference_mode():
                    f = model.extract_template_features(x, torch.from_numpy(kp))
                for j in range(len(kps)):
                    n = len(kps[j])
                    fc.append(f["feat_c"][j, :n].float().clone())
                    ff.append(f["feat_f"][j, :n].float().clone())
                    k2.append(torch.from_numpy(kps[j]).float())
                    p3.append(torch.from_numpy(pts[j]).float())
                    vi.append(torch.full((n,), idx[j], dtype=torch.int64))
            bar.update(min(len(sub), b0 + step) - b0)
    finally:
        bar.close()
        model.train(was_training)
    if not fc:
        raise ValueError(f"views: no valid pixel (mask with depth > 0) in the {len(sub)} reference views of object "
                         f"{views.obj_id}")
    meta = {
        "version": TEMPLATE_VERSION, "obj_id": views.obj_id, "name": views.name, "diameter": views.diameter,
        "symmetric": views.symmetric, "weights_id": weights_id, "model_config": model.config.to_dict(),
        "crop_size": S, "crop_pad": float(crop_pad), "sampling": sampling, "max_points": int(max_points),
        "view_percent": float(view_percent), "view_ids": [int(x) for x in sub.view_ids],
        "n_views_available": len(views), "seed": int(seed), "source": views.source, "rotations": list(rots),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    return Template(torch.cat(fc), torch.cat(ff), torch.cat(p3), torch.cat(k2), torch.cat(vi),
                    torch.from_numpy(np.stack(Rs)).float(), torch.from_numpy(np.stack(ts)).float(),
                    torch.from_numpy(np.stack(Ks)).float(), meta)
