"""Posed reference views of one object (RGB, visible mask, depth, K, pose): what a template is built from.

:class:`ReferenceViews` knows every view's pose up front (for choosing a view subset) and loads the images only
when a view is read, so a 200-view BOP ``train`` split is never held in memory at once.

Example:
    >>> views = ReferenceViews.from_bop("data/hope_bench", obj_id=1, split="train")      # doctest: +SKIP
    >>> v = views[0]; v.rgb.shape, v.depth.dtype, v.mask.dtype                           # doctest: +SKIP
    ((480, 640, 3), dtype('float32'), dtype('bool'))
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..data.geometry import check_K, check_pose, pairwise_rotation_angles_deg

__all__ = ["View", "ReferenceViews", "select_views_fps", "check_rgb"]


def check_rgb(image: object, name: str = "image") -> np.ndarray:
    """An RGB image as uint8 ``[H, W, 3]``: accepts uint8 ``[H, W, 3]``, float ``[H, W, 3]`` in [0, 1], a gray
    ``[H, W]`` (repeated), or a torch ``[3, H, W]`` float tensor in [0, 1].  ValueError/TypeError otherwise."""
    try:
        import torch

        if isinstance(image, torch.Tensor):
            t = image.detach().cpu()
            if t.dim() != 3 or t.shape[0] not in (1, 3):
                raise ValueError(f"{name}: expected a tensor of shape [3, H, W] (RGB in [0, 1]), got {list(t.shape)}")
            image = t.permute(1, 2, 0).float().numpy()
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name}: expected a NumPy array [H, W, 3] (RGB uint8, or float in [0, 1]), got "
                        f"{type(image).__name__}")
    a = image
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3) or a.shape[0] < 8 or a.shape[1] < 8:
        raise ValueError(f"{name}: expected shape [H, W, 3] (RGB, H, W >= 8), got {list(image.shape)}")
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: contains NaN or Inf")
        return np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
    raise TypeError(f"{name}: expected dtype uint8 (or float in [0, 1]), got {a.dtype}")


@dataclass(frozen=True, eq=False)
class View:
    """One posed view: ``rgb`` uint8 [H, W, 3], ``mask`` bool [H, W] (visible object), ``depth`` float32 [H, W]
    (mm, 0 = none), ``K`` [3, 3], object-to-camera ``R`` [3, 3], ``t`` [3] (mm), and a source id."""
    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    view_id: int = 0

    def __post_init__(self) -> None:
        rgb = check_rgb(self.rgb, "rgb")
        H, W = rgb.shape[:2]
        mask = np.asarray(self.mask)
        depth = np.asarray(self.depth)
        if mask.shape != (H, W):
            raise ValueError(f"mask: expected shape [{H}, {W}] (as rgb), got {list(mask.shape)}")
        if depth.shape != (H, W):
            raise ValueError(f"depth: expected shape [{H}, {W}] (as rgb, mm), got {list(depth.shape)}")
        R, t = check_pose(self.R, self.t, "pose", atol=1e-3)
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "mask", mask.astype(bool))
        object.__setattr__(self, "depth", depth.astype(np.float32))
        object.__setattr__(self, "K", check_K(self.K))
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)


class ReferenceViews:
    """A lazily loaded sequence of :class:`View` of one object, with all poses known up front.

    Args:
        R: ``[V, 3, 3]``, t: ``[V, 3]`` (mm), K: ``[V, 3, 3]`` the views' poses and intrinsics.
        loader: ``loader(i) -> View`` reads view ``i``.
        view_ids: an id per view (e.g. the BOP im_id).
        obj_id, diameter (mm), symmetric, name: the object's identity (stored in templates).
        source: where the views come from, stored in templates (:meth:`from_bop`: ``{"dataset": resolved root,
            "split", "annotations": BopDataset.annotations_id()}``; None: unknown, e.g. in-memory views).
    """

    def __init__(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, loader: Callable[[int], View],
                 view_ids: Sequence[int] | None = None, obj_id: int = 0, diameter: float | None = None,
                 symmetric: bool = False, name: str = "", source: dict | None = None):
        self.R = np.asarray(R, np.float64).reshape(-1, 3, 3)
        self.t = np.asarray(t, np.float64).reshape(-1, 3)
        self.K = np.asarray(K, np.float64).reshape(-1, 3, 3)
        if not (len(self.R) == len(self.t) == len(self.K)):
            raise ValueError(f"R, t, K: expected one per view, got {len(self.R)}, {len(self.t)}, {len(self.K)}")
        if len(self.R) == 0:
            raise ValueError("views: expected at least one reference view, got none")
        self._loader = loader
        self.view_ids = list(range(len(self.R))) if view_ids is None else [int(v) for v in view_ids]
        self.obj_id = int(obj_id)
        self.diameter = None if diameter is None else float(diameter)
        self.symmetric = bool(symmetric)
        self.name = str(name)
        if source is not None and not isinstance(source, dict):
            raise TypeError(f"source: expected a dict or None, got {type(source).__name__}")
        self.source = None if source is None else dict(source)

    def __len__(self) -> int:
        return len(self.R)

    def __getitem__(self, i: int) -> View:
        if not -len(self) <= i < len(self):
            raise IndexError(f"view index {i} out of range [0, {len(self)})")
        return self._loader(int(i) % len(self))

    def subset(self, indices: Sequence[int]) -> "ReferenceViews":
        """The views ``indices`` (in that order)."""
        idx = [int(i) for i in indices]
        return ReferenceViews(self.R[idx], self.t[idx], self.K[idx], lambda k: self._loader(idx[k]),
                              [self.view_ids[i] for i in idx], self.obj_id, self.diameter, self.symmetric, self.name,
                              self.source)

    @classmethod
    def from_list(cls, views: Sequence[View], **kw) -> "ReferenceViews":
        """From in-memory views."""
        views = list(views)
        if not views:
            raise ValueError("views: expected at least one reference view, got none")
        return cls(np.stack([v.R for v in views]), np.stack([v.t for v in views]), np.stack([v.K for v in views]),
                   lambda i: views[i], [v.view_id for v in views], **kw)

    @classmethod
    def from_bop(cls, root, obj_id: int, split: str = "train", min_visib_fract: float = 0.1,
                 min_px: int = 64) -> "ReferenceViews":
        """Every annotated instance of ``obj_id`` in a BOP split with depth and ``mask_visib`` (our
        ``make-benchmark`` ``train`` split, a BOP ``train``/``train_pbr`` split)."""
        from ..data.bop import BopDataset

        ds = root if isinstance(root, BopDataset) else BopDataset(Path(root), split=split)
        if int(obj_id) not in ds.obj_ids:
            raise ValueError(f"obj_id: {obj_id} is not an object of {ds.models_dir / 'models_info.json'} "
                             f"(objects: {ds.obj_ids})")
        inst = ds.instances(min_visib_fract, min_px, [int(obj_id)])
        if not inst:
            raise ValueError(f"obj_id: no reference view of object {obj_id} in {ds.split_dir} "
                             f"(visib_fract >= {min_visib_fract}, >= {min_px} px)")

        def load(i: int) -> View:
            x = inst[i]
            depth = ds.read_depth(x.scene_id, x.im_id)
            if depth is None:
                raise ValueError(f"{ds.split_dir}: scene {x.scene_id} image {x.im_id} has no depth; reference views "
                                 f"need depth to back-project template points")
            return View(ds.read_rgb(x.scene_id, x.im_id), ds.read_mask(x.scene_id, x.im_id, x.gt_idx), depth,
                        x.K, x.R, x.t, x.scene_id * 1_000_000 + x.im_id)

        return cls(np.stack([x.R for x in inst]), np.stack([x.t for x in inst]), np.stack([x.K for x in inst]), load,
                   [x.scene_id * 1_000_000 + x.im_id for x in inst], int(obj_id), ds.diameter(obj_id),
                   int(obj_id) in ds.symmetric_obj_ids, f"{ds.name}/obj_{int(obj_id):06d}",
                   {"dataset": str(ds.root.resolve()), "split": ds.split, "annotations": ds.annotations_id()})

    @classmethod
    def from_mesh(cls, path, views: int = 100, *, units: str = "auto", obj_id: int = 0, name: str | None = None,
                   symmetric: bool = False, size: tuple[int, int] = (320, 320), span_px: float = 240.0,
                   progress: bool = False) -> "ReferenceViews":
        """Onboarding from a CAD mesh (BOP's model-based setting): ``views`` reference views rendered from the mesh
        file ``path`` (:func:`~posematcher.data.objects.load_user_mesh`: OBJ + MTL + texture, PLY with vertex
        colours or a texture, GLB, ...; ``units`` ``"auto"`` / ``"mm"`` / ``"cm"`` / ``"m"``) by the project's
        renderer, as the benchmarks' reference split is: directions on a Fibonacci sphere, the object centred
        spanning ``span_px`` of a ``size`` image (the benchmark camera's focal), the default light, a black background
        (:func:`~posematcher.data.generate.render_reference_views`).  The views are rendered here, once; the render
        time is ``views.render_seconds``.  ``source`` records the mesh's path and sha256 and the rendering."""
        import time

        from ..data.generate import render_reference_views
        from ..data.objects import load_user_mesh
        from ..data.textures import file_sha256

        p = Path(path)
        t0 = time.perf_counter()
        obj = load_user_mesh(p, units=units, name=name)
        frames = render_reference_views(obj, views, size=size, span_px=span_px, progress=progress)
        vs = [View(f["rgb"], f["mask"], f["depth"], f["K"], f["R"], f["t"], i) for i, f in enumerate(frames)]
        unit = next((n.split(": ")[1] for n in obj.notes if n.startswith("units: ")), units)
        source = {"mesh": str(p.resolve()), "mesh_sha256": file_sha256(p)[:16], "views": int(views),
                  "size": [int(size[0]), int(size[1])], "span_px": float(span_px), "units": unit}
        out = cls.from_list(vs, obj_id=int(obj_id), diameter=obj.diameter, symmetric=symmetric,
                            name=name or obj.name, source=source)
        out.render_seconds = time.perf_counter() - t0
        return out


def select_views_fps(R: np.ndarray, percent: float, start: int = 0) -> np.ndarray:
    """Indices (ascending) of ``round(V * percent / 100)`` (at least 1) of the ``V`` rotations ``R [V, 3, 3]``
    chosen by farthest-point sampling on the geodesic rotation angle, from view ``start`` (the paper's
    template-count ablation: the widest range of orientations for a given number of views).

    Example:
        >>> from posematcher.data.geometry import rot_z
        >>> select_views_fps(np.stack([rot_z(a) for a in (0, 10, 180, 170)]), 50).tolist()
        [0, 2]
    """
    R = np.asarray(R, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0:
        raise ValueError(f"R: expected rotations [V, 3, 3] with V >= 1, got {list(R.shape)}")
    if isinstance(percent, bool) or not isinstance(percent, (int, float)) or not 0 < percent <= 100:
        raise ValueError(f"percent: expected a percentage in (0, 100], got {percent!r}")
    V = len(R)
    k = min(V, max(1, int(round(V * percent / 100.0))))
    if k == V:
        return np.arange(V)
    ang = pairwise_rotation_angles_deg(R, R)
    sel = [int(start) % V]
    d = ang[sel[0]].copy()
    for _ in range(k - 1):
        j = int(np.argmax(d))
        sel.append(j)
        d = np.minimum(d, ang[j])
    return np.sort(np.asarray(sel, np.int64))
