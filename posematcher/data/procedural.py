"""Procedural objects that need no optional package (no mesh files): the demo's textured box.

Example:
    >>> obj = textured_box()
    >>> obj.texture_mode, round(obj.diameter, 1)
    ('uv', 152.6)
"""
from __future__ import annotations

import numpy as np

from .objects import ObjectModel
from .textures import procedural_texture

__all__ = ["textured_box"]


def textured_box(size_mm: tuple[float, float, float] = (120.0, 80.0, 50.0), seed: int = 7,
                 name: str = "procedural/textured_box") -> ObjectModel:
    """A box with a different procedural texture on each face (a UV atlas of fractal noise mixed with
    patterns), so that it has no appearance symmetry: the demo's object.  Needs no optional package."""
    sx, sy, sz = (float(s) / 2 for s in size_mm)
    # 6 faces x 4 corners (own normals, flat shading); counter-clockwise seen from outside
    faces_def = [((1, 0, 0), [(sx, -sy, -sz), (sx, sy, -sz), (sx, sy, sz), (sx, -sy, sz)]),
                 ((-1, 0, 0), [(-sx, sy, -sz), (-sx, -sy, -sz), (-sx, -sy, sz), (-sx, sy, sz)]),
                 ((0, 1, 0), [(sx, sy, -sz), (-sx, sy, -sz), (-sx, sy, sz), (sx, sy, sz)]),
                 ((0, -1, 0), [(-sx, -sy, -sz), (sx, -sy, -sz), (sx, -sy, sz), (-sx, -sy, sz)]),
                 ((0, 0, 1), [(-sx, -sy, sz), (sx, -sy, sz), (sx, sy, sz), (-sx, sy, sz)]),
                 ((0, 0, -1), [(-sx, sy, -sz), (sx, sy, -sz), (sx, -sy, -sz), (-sx, -sy, -sz)])]
    rng = np.random.default_rng(seed)
    T = 256
    tiles = [_packaging_tile(rng, T) for _ in range(6)]
    atlas = np.concatenate([np.concatenate(tiles[:3], 1), np.concatenate(tiles[3:], 1)], 0)   # [2T, 3T, 3]
    verts, norms, uvs, faces = [], [], [], []
    corner_uv = np.array([(0.02, 0.02), (0.98, 0.02), (0.98, 0.98), (0.02, 0.98)])
    for k, (n, quad) in enumerate(faces_def):
        col, row = k % 3, k // 3
        base = len(verts)
        for c, p in enumerate(quad):
            verts.append(p)
            norms.append(n)
            u = (col + corner_uv[c, 0]) / 3.0
            v = 1.0 - (row + 1 - corner_uv[c, 1]) / 2.0          # OBJ convention: v up, row 0 = image top
            uvs.append((u, v))
        faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return ObjectModel.from_arrays(name, np.array(verts), np.array(faces), uv=np.array(uvs), texture=atlas,
                                   normals=np.array(norms, np.float64), source="procedural")


def _packaging_tile(rng: np.random.Generator, size: int) -> np.ndarray:
    """A face texture with sharp, non-repeating detail (like printed packaging): fractal noise under random
    filled shapes, lines and letters."""
    import cv2

    img = np.ascontiguousarray(procedural_texture(rng, size, kind="noise"))
    for _ in range(int(rng.integers(25, 40))):
        col = tuple(int(c) for c in rng.integers(0, 256, 3))
        kind = int(rng.integers(0, 4))
        x, y = (int(v) for v in rng.integers(0, size, 2))
        r = int(rng.integers(size // 40, size // 8))
        if kind == 0:
            cv2.circle(img, (x, y), r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(r // 2 + 1, 2 * r + 2))), col, -1)
        elif kind == 2:
            x2, y2 = (int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, (x, y), (x2, y2), col, int(rng.integers(1, 5)), cv2.LINE_AA)
        else:
            txt = "".join(chr(int(c)) for c in rng.integers(65, 91, int(rng.integers(2, 5))))
            cv2.putText(img, txt, (x, y), cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.5, 1.4)), col,
                        int(rng.integers(1, 4)), cv2.LINE_AA)
    return img
