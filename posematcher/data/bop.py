"""BOP format (https://bop.felk.cvut.cz, ``bop_toolkit/docs/bop_datasets_format.md``): writer and reader.

Layout::

    ROOT/models/obj_000001.ply (+ obj_000001.png texture)   models_info.json   (diameter, 3D box, symmetries)
    ROOT/<split>/<scene_id:06d>/scene_camera.json   {im_id: {cam_K: [9], depth_scale}}
                                scene_gt.json       {im_id: [{obj_id, cam_R_m2c: [9], cam_t_m2c: [3] (mm)}]}
                                scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib: [x, y, w, h], px_count_all,
                                                              px_count_valid, px_count_visib, visib_fract}]}
                                rgb/<im_id:06d>.png|jpg   depth/<im_id:06d>.png (uint16, x depth_scale = mm)
                                mask/ and mask_visib/<im_id:06d>_<gt_idx:06d>.png
    ROOT/test_targets_bop19.json   [{scene_id, im_id, obj_id, inst_count}]
    ROOT/camera.json               {fx, fy, cx, cy, width, height, depth_scale}

:class:`BopWriter` writes it (``posematcher render`` and ``make-benchmark`` use it; the writer also leaves
``objects.json``, obj_id -> library name, which BOP tools ignore). :class:`BopDataset` reads datasets as users have
them on disk (lm, lmo, ycbv, hope, our renders): any split / split type, PNG/JPG/TIF images, models_info
symmetries and the bop_toolkit symmetric object ids; :func:`load_detections` reads the default 2D detections JSON
(``[{scene_id, image_id, category_id, score, bbox: [x, y, w, h], time, segmentation?}]``).

Example:
    >>> ds = BopDataset("/data/bop/lmo", split="test")                     # doctest: +SKIP
    >>> frame = ds.read_frame(2, 3)          # rgb uint8 [H, W, 3], depth float32 mm, K, gts [(obj_id, R, t)]
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..fileio import atomic_write_text
from .geometry import check_K, check_pose
from .objects import ObjectModel, load_mesh

__all__ = ["BopWriter", "BopDataset", "BopInstance", "write_ply", "load_detections", "write_detections",
           "SYMMETRIC_OBJ_IDS", "mask_bbox", "write_json", "read_rgb_file"]


def read_rgb_file(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 ``[H, W, 3]``: gray repeated to 3 channels, an alpha channel dropped, 16-bit
    scaled to 8.  FileNotFoundError / ValueError naming the file when it is missing or unreadable."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"image: no such file {str(p)!r}")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"image: {str(p)!r} is not a readable image file")
    if img.dtype != np.uint8:
        img = np.clip(img / 256.0, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, 2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image: {str(p)!r} has an unsupported shape {list(img.shape)}")
    return np.ascontiguousarray(img[..., 2::-1])

# bop_toolkit dataset_params.py: objects evaluated with the symmetry-aware ADI error.
SYMMETRIC_OBJ_IDS: dict[str, list[int]] = {
    "lm": [3, 7, 10, 11], "lmo": [10, 11], "ycbv": [1, 13, 14, 16, 18, 19, 20, 21], "hope": [], "tudl": [],
    "tless": list(range(1, 31)), "icbin": [1], "hb": [6, 10, 11, 12, 13, 14, 18, 24, 29],
    "itodd": [2, 3, 4, 5, 7, 8, 9, 11, 12, 14, 17, 18, 19, 23, 24, 25, 27, 28],
}
_IMG_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def write_json(path: Path, obj) -> None:
    """Writes ``obj`` as JSON atomically (:func:`posematcher.fileio.atomic_write_text`), dicts and lists in
    bop_toolkit's layout."""
    if isinstance(obj, dict):    # bop_toolkit's layout: one top-level entry a line
        text = "{\n" + ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v)}" for k, v in obj.items()) + "\n}\n"
    elif isinstance(obj, list):
        text = "[\n" + ",\n".join(f"  {json.dumps(v)}" for v in obj) + "\n]\n"
    else:
        text = json.dumps(obj)
    atomic_write_text(path, text)


def mask_bbox(mask: np.ndarray) -> list[int]:
    """BOP box [x, y, w, h] of a bool mask (pixels, inclusive extent); [-1, -1, 0, 0] when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


# ---------------------------------------------------------------------------------------------------- models

def _triplanar_colors(obj: ObjectModel) -> np.ndarray:
    """Vertex colours [V, 3] uint8 of a procedurally textured object (the renderer's triplanar lookup, on CPU)."""
    tex = obj.texture
    h, w = tex.shape[:2]
    p = obj.vertices.astype(np.float64) / obj.triplanar_scale
    wts = np.abs(obj.normals.astype(np.float64)) ** 4
    wts /= wts.sum(1, keepdims=True) + 1e-6

    def look(a, b):   # GL texture coordinates (s, t), repeat; t = 0 is the bottom row of the image
        x = ((a % 1.0) * w).astype(np.int64) % w
        y = (h - 1 - ((b % 1.0) * h).astype(np.int64)) % h
        return tex[y, x].astype(np.float64)

    c = wts[:, :1] * look(p[:, 1], p[:, 2]) + wts[:, 1:2] * look(p[:, 0], p[:, 2]) + wts[:, 2:] * look(p[:, 0], p[:, 1])
    return np.clip(c, 0, 255).astype(np.uint8)


def write_ply(path: str | Path, obj: ObjectModel) -> list[Path]:
    """Writes ``obj`` as a binary PLY in mm with normals and vertex colours, or texture coordinates plus the
    texture PNG beside it (``comment TextureFile``, as the BOP ycbv/hope models). Returns the files written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    V = len(obj.vertices)
    cols = [obj.vertices.astype("<f4"), obj.normals.astype("<f4")]
    props = ["x", "y", "z", "nx", "ny", "nz"]
    header = ["ply", "format binary_little_endian 1.0", "comment generated by posematcher (units: mm)"]
    written = [path]
    dtype = [(p, "<f4") for p in props]
    if obj.texture_mode == "uv":
        tex_path = path.with_suffix(".png")
        cv2.imwrite(str(tex_path), np.ascontiguousarray(obj.texture[..., ::-1]))
        written.append(tex_path)
        header.append(f"comment TextureFile {tex_path.name}")
        dtype += [("texture_u", "<f4"), ("texture_v", "<f4")]
        cols.append(obj.uv.astype("<f4"))
    else:
        vc = obj.vertex_colors if obj.texture_mode == "vertex" else _triplanar_colors(obj)
        dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols.append(vc.astype("u1"))
    header.append(f"element vertex {V}")
    header += [f"property {'float' if t == '<f4' else 'uchar'} {n}" for n, t in dtype]
    header += [f"element face {len(obj.faces)}", "property list uchar int vertex_indices", "end_header"]
    rec = np.empty(V, dtype=dtype)
    k = 0
    for c in cols:
        for j in range(c.shape[1]):
            rec[dtype[k][0]] = c[:, j]
            k += 1
    faces = np.empty(len(obj.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = obj.faces
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(rec.tobytes())
        fh.write(faces.tobytes())
    return written


def _model_info(obj: ObjectModel) -> dict:
    lo, hi = obj.vertices.min(0).astype(float), obj.vertices.max(0).astype(float)
    info = {"diameter": float(obj.diameter), "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
            "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}
    if obj.symmetries_discrete:
        info["symmetries_discrete"] = [list(map(float, np.asarray(s).reshape(16))) for s in obj.symmetries_discrete]
    if obj.symmetries_continuous:
        info["symmetries_continuous"] = [dict(s) for s in obj.symmetries_continuous]
    return info


# ---------------------------------------------------------------------------------------------------- writer

class BopWriter:
    """Writes frames of one split of a BOP dataset; scene JSONs are written when a scene is finished
    (:meth:`end_scene`, or :meth:`close` / the context manager)."""

    def __init__(self, root: str | Path, split: str = "train_pbr", rgb_ext: str = ".jpg",
                 depth_scale: float = 0.1, jpeg_quality: int = 95):
        if rgb_ext not in (".png", ".jpg"):
            raise ValueError(f"rgb_ext: expected '.png' or '.jpg', got {rgb_ext!r}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale: expected > 0 (mm per depth unit), got {depth_scale}")
        self.root = Path(root)
        self.split = split
        self.rgb_ext = rgb_ext
        self.depth_scale = float(depth_scale)
        self.jpeg_quality = int(jpeg_quality)
        self._scene: int | None = None
        self._cam: dict = {}
        self._gt: dict = {}
        self._info: dict = {}

    def write_models(self, objects: Sequence[ObjectModel], obj_ids: Sequence[int] | None = None,
                     models_dir: str = "models") -> dict[int, dict]:
        """Writes ``models/obj_XXXXXX.ply`` and ``models_info.json`` (+ ``objects.json``: obj_id -> name)."""
        obj_ids = list(range(1, len(objects) + 1)) if obj_ids is None else list(obj_ids)
        if len(obj_ids) != len(objects):
            raise ValueError(f"obj_ids: expected {len(objects)} ids, got {len(obj_ids)}")
        d = self.root / models_dir
        info, names = {}, {}
        for oid, obj in zip(obj_ids, objects):
            write_ply(d / f"obj_{int(oid):06d}.ply", obj)
            info[str(int(oid))] = _model_info(obj)
            names[str(int(oid))] = {"name": obj.name, "source": obj.source, "texture_mode": obj.texture_mode}
        self.update_models_info(info, names, models_dir)
        return {int(k): v for k, v in info.items()}

    def update_models_info(self, info: dict, names: dict, models_dir: str = "models") -> None:
        d = self.root / models_dir
        for fname, new in (("models_info.json", info), ("objects.json", names)):
            p = d / fname
            cur = json.loads(p.read_text()) if p.is_file() else {}
            cur.update(new)
            write_json(p, dict(sorted(cur.items(), key=lambda kv: int(kv[0]))))

    def add_frame(self, scene_id: int, im_id: int, rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray,
                  gts: Sequence[tuple[int, np.ndarray, np.ndarray, np.ndarray]],
                  full_masks: Sequence[np.ndarray] | None = None) -> None:
        """One frame: ``rgb`` uint8 [H, W, 3], ``depth_mm`` float [H, W], ``gts`` = [(obj_id, R, t, mask_visib)];
        ``full_masks`` (unoccluded silhouettes) default to the visible masks (one object per frame)."""
        if self._scene is not None and scene_id != self._scene:
            self.end_scene()
        self._scene = int(scene_id)
        K = check_K(K)
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb: expected uint8 [H, W, 3], got {rgb.dtype} {list(rgb.shape)}")
        depth_mm = np.asarray(depth_mm, dtype=np.float64)
        if depth_mm.shape != rgb.shape[:2]:
            raise ValueError(f"depth_mm: expected shape {list(rgb.shape[:2])}, got {list(depth_mm.shape)}")
        if depth_mm.max(initial=0) / self.depth_scale > 65535:
            raise ValueError(f"depth_mm: {depth_mm.max():.0f} mm does not fit uint16 at depth_scale "
                             f"{self.depth_scale} (max {65535 * self.depth_scale:.0f} mm)")
        sd = self.root / self.split / f"{self._scene:06d}"
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (sd / sub).mkdir(parents=True, exist_ok=True)
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.rgb_ext == ".jpg" else \
            [cv2.IMWRITE_PNG_COMPRESSION, 3]
        cv2.imwrite(str(sd / "rgb" / f"{im_id:06d}{self.rgb_ext}"), bgr, params)
        cv2.imwrite(str(sd / "depth" / f"{im_id:06d}.png"),
                    np.round(depth_mm / self.depth_scale).astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        self._cam[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": self.depth_scale}
        gt_list, info_list = [], []
        for k, (obj_id, R, t, mvis) in enumerate(gts):
            R, t = check_pose(R, t, name=f"gts[{k}]")
            mvis = np.asarray(mvis, bool)
            mfull = mvis if full_masks is None else np.asarray(full_masks[k], bool)
            cv2.imwrite(str(sd / "mask_visib" / f"{im_id:06d}_{k:06d}.png"), mvis.astype(np.uint8) * 255)
            cv2.imwrite(str(sd / "mask" / f"{im_id:06d}_{k:06d}.png"), mfull.astype(np.uint8) * 255)
            gt_list.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": int(obj_id)})
            n_all, n_vis = int(mfull.sum()), int(mvis.sum())
            info_list.append({"bbox_obj": mask_bbox(mfull), "bbox_visib": mask_bbox(mvis), "px_count_all": n_all,
                              "px_count_valid": int((mfull & (depth_mm > 0)).sum()), "px_count_visib": n_vis,
                              "visib_fract": float(n_vis / n_all) if n_all else 0.0})
        self._gt[str(im_id)] = gt_list
        self._info[str(im_id)] = info_list

    def end_scene(self) -> None:
        if self._scene is None:
            return
        sd = self.root / self.split / f"{self._scene:06d}"
        for name, data in (("scene_camera.json", self._cam), ("scene_gt.json", self._gt),
                           ("scene_gt_info.json", self._info)):
            p = sd / name
            cur = json.loads(p.read_text()) if p.is_file() else {}
            cur.update(data)
            write_json(p, dict(sorted(cur.items(), key=lambda kv: int(kv[0]))))
        self._scene, self._cam, self._gt, self._info = None, {}, {}, {}

    def close(self) -> None:
        self.end_scene()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------------- reader

@dataclass(frozen=True)
class BopInstance:
    """One annotated object instance of a split."""
    scene_id: int
    im_id: int
    gt_idx: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    bbox_visib: tuple[int, int, int, int]
    visib_fract: float
    px_count_visib: int


def _load_json(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (not a BOP dataset folder?)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON ({exc})") from exc


class BopDataset:
    """A split of a BOP dataset on disk.

    ``split``: ``test``, ``val``, ``train``, ... and ``split_type`` (``pbr``, ``real``, ``primesense``) makes the
    folder ``<split>_<split_type>`` (or pass ``split="train_pbr"``). ``models`` is the models folder
    (``models``, ``models_eval``, ``models_cad``)."""

    def __init__(self, root: str | Path, split: str = "test", split_type: str | None = None,
                 models: str = "models", name: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: no such BOP dataset folder")
        self.split = f"{split}_{split_type}" if split_type else split
        self.split_dir = self.root / self.split
        if not self.split_dir.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir())
            raise FileNotFoundError(f"{self.split_dir}: no split {self.split!r} (found {have})")
        self.models_dir = self.root / models
        self.name = name or self.root.name
        self.scene_ids = sorted(int(p.name) for p in self.split_dir.iterdir()
                                if p.is_dir() and re.fullmatch(r"\d+", p.name))
        self._cache: dict[tuple[int, str], dict] = {}
        self._models_info: dict[int, dict] | None = None
        self._annotations_id: str | None = None

    # ------------------------------------------------------------------ annotations
    def _scene_json(self, scene_id: int, name: str) -> dict:
        key = (scene_id, name)
        if key not in self._cache:
            raw = _load_json(self.split_dir / f"{scene_id:06d}" / f"{name}.json")
            self._cache[key] = {int(k): v for k, v in raw.items()}
        return self._cache[key]

    def scene_camera(self, scene_id: int) -> dict[int, dict]:
        return self._scene_json(scene_id, "scene_camera")

    def scene_gt(self, scene_id: int) -> dict[int, list]:
        return self._scene_json(scene_id, "scene_gt")

    def scene_gt_info(self, scene_id: int) -> dict[int, list]:
        return self._scene_json(scene_id, "scene_gt_info")

    def annotations_id(self) -> str:
        """A content id of the split's annotations: ``sha256:<16 hex>`` over every scene's ``scene_camera.json``,
        ``scene_gt.json`` and ``scene_gt_info.json`` (names relative to the split and bytes; computed once).
        Two splits with different poses, cameras or visible masks get different ids."""
        if self._annotations_id is None:
            h = hashlib.sha256()
            for sid in self.scene_ids:
                for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
                    p = self.split_dir / f"{sid:06d}" / name
                    if p.is_file():
                        h.update(f"{sid:06d}/{name}\0".encode())
                        h.update(p.read_bytes())
            self._annotations_id = f"sha256:{h.hexdigest()[:16]}"
        return self._annotations_id

    def image_ids(self, scene_id: int) -> list[int]:
        return sorted(self.scene_camera(scene_id))

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float]:
        """(K [3, 3], depth_scale) of an image."""
        cam = self.scene_camera(scene_id)[im_id]
        return check_K(np.asarray(cam["cam_K"], np.float64).reshape(3, 3), f"scene {scene_id} im {im_id} cam_K"), \
            float(cam.get("depth_scale", 1.0))

    def gts(self, scene_id: int, im_id: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """[(obj_id, R [3, 3], t [3] mm)] of an image (poses checked to be rotations)."""
        out = []
        for g in self.scene_gt(scene_id).get(im_id, []):
            R, t = check_pose(np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                              np.asarray(g["cam_t_m2c"], np.float64), name=f"scene {scene_id} im {im_id} pose",
                              atol=1e-3)
            out.append((int(g["obj_id"]), R, t))
        return out

    def instances(self, min_visib_fract: float = 0.0, min_px: int = 0,
                  obj_ids: Iterable[int] | None = None) -> list[BopInstance]:
        """Every annotated instance with ``visib_fract >= min_visib_fract`` and ``px_count_visib >= min_px``."""
        keep = None if obj_ids is None else set(int(o) for o in obj_ids)
        out = []
        for sid in self.scene_ids:
            infos = self.scene_gt_info(sid) if (self.split_dir / f"{sid:06d}" / "scene_gt_info.json").is_file() \
                else {}
            for im_id in self.image_ids(sid):
                K, _ = self.camera(sid, im_id)
                inf = infos.get(im_id, [])
                for k, (oid, R, t) in enumerate(self.gts(sid, im_id)):
                    if keep is not None and oid not in keep:
                        continue
                    i = inf[k] if k < len(inf) else {}
                    vf = float(i.get("visib_fract", 1.0))
                    px = int(i.get("px_count_visib", 1 << 30))
                    if vf < min_visib_fract or px < min_px:
                        continue
                    out.append(BopInstance(sid, im_id, k, oid, R, t, K, tuple(i.get("bbox_visib", (-1, -1, 0, 0))),
                                           vf, px))
        return out

    # ------------------------------------------------------------------ images
    def _find(self, scene_id: int, sub: Sequence[str], stem: str) -> Path | None:
        d = self.split_dir / f"{scene_id:06d}"
        for s in sub:
            for ext in _IMG_EXTS:
                p = d / s / f"{stem}{ext}"
                if p.is_file():
                    return p
        return None

    def read_rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """RGB uint8 [H, W, 3] (gray images are repeated to 3 channels)."""
        p = self._find(scene_id, ("rgb", "gray"), f"{im_id:06d}")
        if p is None:
            raise FileNotFoundError(f"{self.split_dir / f'{scene_id:06d}'}: no rgb/ or gray/ image {im_id:06d}")
        return read_rgb_file(p)

    def read_depth(self, scene_id: int, im_id: int) -> np.ndarray | None:
        """Depth float32 [H, W] in mm (depth_scale applied), or None when the split has no depth."""
        p = self._find(scene_id, ("depth",), f"{im_id:06d}")
        if p is None:
            return None
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise ValueError(f"{p}: unreadable depth image")
        return d.astype(np.float32) * np.float32(self.camera(scene_id, im_id)[1])

    def read_mask(self, scene_id: int, im_id: int, gt_idx: int, visib: bool = True) -> np.ndarray:
        p = self._find(scene_id, ("mask_visib",) if visib else ("mask",), f"{im_id:06d}_{gt_idx:06d}")
        if p is None:
            raise FileNotFoundError(f"{self.split_dir / f'{scene_id:06d}'}: no {'mask_visib' if visib else 'mask'} "
                                    f"{im_id:06d}_{gt_idx:06d}")
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise ValueError(f"{p}: unreadable mask")
        return m > 127

    def read_frame(self, scene_id: int, im_id: int) -> dict:
        """{rgb, depth (mm or None), K, depth_scale, gts: [(obj_id, R, t)]}."""
        K, ds = self.camera(scene_id, im_id)
        return {"rgb": self.read_rgb(scene_id, im_id), "depth": self.read_depth(scene_id, im_id), "K": K,
                "depth_scale": ds, "gts": self.gts(scene_id, im_id)}

    # ------------------------------------------------------------------ models and targets
    @property
    def models_info(self) -> dict[int, dict]:
        if self._models_info is None:
            self._models_info = {int(k): v for k, v in _load_json(self.models_dir / "models_info.json").items()}
        return self._models_info

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def diameter(self, obj_id: int) -> float:
        try:
            return float(self.models_info[int(obj_id)]["diameter"])
        except KeyError:
            raise ValueError(f"obj_id: {obj_id} is not in {self.models_dir / 'models_info.json'}") from None

    @property
    def symmetric_obj_ids(self) -> list[int]:
        """Objects with symmetries in models_info, plus bop_toolkit's list for known datasets (lm, lmo, ycbv...)."""
        ids = {o for o, i in self.models_info.items() if i.get("symmetries_discrete") or i.get("symmetries_continuous")}
        ids |= set(SYMMETRIC_OBJ_IDS.get(self.name, []))
        return sorted(ids)

    def symmetries(self, obj_id: int) -> tuple[list[np.ndarray], list[dict]]:
        """(discrete symmetry transforms [4, 4] with t in mm, continuous [{axis, offset}]) of an object."""
        i = self.models_info[int(obj_id)]
        disc = [np.asarray(s, np.float64).reshape(4, 4) for s in i.get("symmetries_discrete", [])]
        return disc, list(i.get("symmetries_continuous", []))

    def model_path(self, obj_id: int) -> Path:
        p = self.models_dir / f"obj_{int(obj_id):06d}.ply"
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no model for obj_id {obj_id}")
        return p

    def load_model(self, obj_id: int) -> ObjectModel:
        """The model as an :class:`ObjectModel` (PLY in mm; texture from ``comment TextureFile``, vertex colours)."""
        p = self.model_path(obj_id)
        tex = None
        with open(p, "rb") as fh:
            for line in fh:
                s = line.decode("ascii", "replace").strip()
                if s.startswith("comment TextureFile"):
                    tex = p.parent / s.split(None, 2)[2]
                if s == "end_header":
                    break
        return load_mesh(p, name=f"{self.name}/obj_{int(obj_id):06d}", unit_scale=1.0, source=self.name,
                         texture_path=tex if tex is not None and tex.is_file() else None)

    def test_targets(self, filename: str = "test_targets_bop19.json") -> list[dict]:
        """BOP'19 targets [{scene_id, im_id, obj_id, inst_count}] (BOP'24 files have no obj_id/inst_count)."""
        return [{k: int(v) for k, v in r.items()} for r in _load_json(self.root / filename)]


# ------------------------------------------------------------------------------------------------ detections

def load_detections(path: str | Path) -> dict[tuple[int, int], list[dict]]:
    """BOP 2D detections JSON -> {(scene_id, im_id): [{obj_id, bbox [x, y, w, h], score, time, segmentation}]},
    each list sorted by decreasing score."""
    raw = _load_json(Path(path))
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a JSON list of detections")
    out: dict[tuple[int, int], list[dict]] = {}
    for k, d in enumerate(raw):
        try:
            key = (int(d["scene_id"]), int(d["image_id"]))
            det = {"obj_id": int(d["category_id"]), "bbox": [float(x) for x in d["bbox"]],
                   "score": float(d.get("score", 1.0)), "time": float(d.get("time", 0.0))}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: detection {k} lacks scene_id/image_id/category_id/bbox ({exc})") from exc
        if len(det["bbox"]) != 4:
            raise ValueError(f"{path}: detection {k}: bbox must be [x, y, w, h]")
        if "segmentation" in d:
            det["segmentation"] = d["segmentation"]
        out.setdefault(key, []).append(det)
    for v in out.values():
        v.sort(key=lambda d: -d["score"])
    return out


def write_detections(path: str | Path, dets: Iterable[dict]) -> None:
    """Writes detections ``[{scene_id, image_id, category_id, score, bbox, time}]`` (the BOP layout)."""
    write_json(Path(path), [{"scene_id": int(d["scene_id"]), "image_id": int(d["image_id"]),
                             "category_id": int(d["category_id"]), "score": float(d.get("score", 1.0)),
                             "bbox": [float(x) for x in d["bbox"]], "time": float(d.get("time", 0.0))}
                            for d in dets])

