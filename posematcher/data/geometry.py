"""Camera and pose geometry shared by the renderer, the view sampler and the BOP I/O (numpy, float64 inside).

Conventions (``shared/CONVENTIONS.md``): millimetres; object-to-camera ``x_cam = R @ x_obj + t``; OpenCV camera
(x right, y down, z forward); pixel ``(u, v)`` is the centre of the pixel at column ``u``, row ``v``.

Example:
    >>> K = np.array([[572.4, 0, 325.3], [0, 572.4, 242.0], [0, 0, 1]])
    >>> R, t = look_at(np.array([0.0, 0.0, 1.0]), 500.0)
    >>> uv, z = project(np.zeros((1, 3)), R, t, K)     # the origin projects to the principal point
    >>> np.allclose(uv, [[325.3, 242.0]]), float(z[0])
    (True, 500.0)
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = [
    "check_K", "check_pose", "check_points", "project", "backproject", "to_object", "fibonacci_sphere", "look_at",
    "rot_z", "rotation_angle_deg", "pairwise_rotation_angles_deg", "random_rotation", "axis_angle", "crop_K",
    "crop_affine", "apply_affine", "compose_affine", "inplane_rotation", "check_angles", "residual_roll_deg",
    "view_angle_deg",
]


def check_K(K: object, name: str = "K") -> np.ndarray:
    """Checks an intrinsics matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` and returns it as float64 [3, 3]."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a 3x3 numeric intrinsics matrix, got {type(K).__name__}") from exc
    if K.shape != (3, 3):
        raise ValueError(f"{name}: expected shape [3, 3] intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                         f"got {list(K.shape)}")
    if not np.isfinite(K).all():
        raise ValueError(f"{name}: contains non-finite values")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{name}: focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} must be > 0")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise ValueError(f"{name}: expected last row [0, 0, 1] and K[1, 0] = 0, got {K.tolist()}")
    return K


def check_pose(R: object, t: object, name: str = "pose", atol: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Checks an object-to-camera pose: ``R`` a proper rotation [3, 3] (R^T R = I, det = +1), ``t`` [3] in mm."""
    try:
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected numeric R [3, 3] and t [3]") from exc
    if R.shape != (3, 3):
        raise ValueError(f"{name}: expected R of shape [3, 3], got {list(R.shape)}")
    if t.shape != (3,):
        raise ValueError(f"{name}: expected t of shape [3] (mm), got {list(t.shape)}")
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError(f"{name}: contains non-finite values")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > atol or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: R is not a rotation matrix (max |R^T R - I| = {err:.3g}, "
                         f"det = {np.linalg.det(R):.3g}; expected orthonormal with det +1)")
    return R, t


def check_points(pts: object, name: str = "points") -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name}: expected shape [N, 3], got {list(pts.shape)}")
    return pts


def project(pts_obj: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projects object points [N, 3] (mm) to pixels [N, 2] (u, v); returns also the camera depth z [N] (mm)."""
    x = np.asarray(pts_obj, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(t, np.float64)
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = x @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def backproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points [N, 3] (mm) of pixels ``uv`` [N, 2] at depths ``depth`` [N] (z, mm)."""
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    ray = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(np.asarray(K, np.float64)).T
    return ray * d[:, None]


def to_object(x_cam: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera-frame points [N, 3] to the object frame: ``R^T (x - t)``."""
    return (np.asarray(x_cam, np.float64) - np.asarray(t, np.float64)) @ np.asarray(R, np.float64)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors [n, 3] on the sphere (Fibonacci lattice, first one near +z)."""
    if n < 1:
        raise ValueError(f"n: expected >= 1 viewpoints, got {n}")
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def look_at(direction: np.ndarray, distance: float, up: Sequence[float] = (0.0, 0.0, 1.0),
            inplane_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Object-to-camera pose of a camera at ``distance * direction`` (object frame) looking at the origin.

    The image "up" is the projection of ``up`` (object z by default; another axis near the poles), then the
    camera is rolled by ``inplane_deg`` about its optical axis. Returns ``R`` [3, 3] and ``t = [0, 0, distance]``.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = -d                                   # camera forward, in the object frame
    up_v = np.asarray(up, dtype=np.float64)
    if abs(float(up_v @ z)) > 0.999 * np.linalg.norm(up_v):
        up_v = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = -(up_v - (up_v @ z) * z)             # camera y points down
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], 0)
    if inplane_deg:
        R = rot_z(inplane_deg) @ R
    return R, np.array([0.0, 0.0, float(distance)])


def check_angles(value, name: str, distinct: bool = False) -> tuple[float, ...]:
    """A non-empty sequence of finite angles in degrees (list, tuple or 1-D array of real numbers) as a tuple of
    floats; ``distinct``: no two equal modulo 360.  ValueError naming ``name`` otherwise."""
    ok = isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.ndim == 1)
    vals = tuple(value) if ok else ()
    if not vals or not all(isinstance(a, (int, float, np.integer, np.floating)) and not isinstance(a, (bool, np.bool_))
                           and np.isfinite(a) for a in vals):
        raise ValueError(f"{name}: expected a non-empty sequence of finite angles in degrees, e.g. "
                         f"(0.0, 90.0, 180.0, 270.0), got {value!r}")
    out = tuple(float(a) for a in vals)
    if distinct and len({a % 360.0 for a in out}) != len(out):
        raise ValueError(f"{name}: expected angles distinct modulo 360 degrees, got {value!r}")
    return out


def rot_z(deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about the camera's optical axis (z)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation [3, 3] about a (unit-normalised) axis."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * Kx + (1 - math.cos(angle_rad)) * (Kx @ Kx)


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Geodesic angle (degrees) of ``R1 R2^T``."""
    c = (np.trace(np.asarray(R1) @ np.asarray(R2).T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def pairwise_rotation_angles_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angles [A, B] (degrees) between rotations ``Ra`` [A, 3, 3] and ``Rb`` [B, 3, 3]."""
    tr = np.einsum("aij,bij->ab", np.asarray(Ra, np.float64), np.asarray(Rb, np.float64))
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def residual_roll_deg(R_view, R) -> float:
    """The roll about the optical axis, degrees, that best turns the pose ``R`` towards the reference view's pose
    ``R_view`` (both object-to-camera ``[3, 3]``): the angle of the z-rotation closest to ``R_view R^T`` (exact
    when the two views differ by a roll only).  Rolling the query camera by it (:func:`~posematcher.data.three_view.roll_crop`) leaves the
    object at the reference view's in-plane orientation.

    Example:
        >>> round(residual_roll_deg(rot_z(30.0) @ rot_z(-5.0), rot_z(-5.0)), 6)
        30.0
    """
    M = np.asarray(R_view, np.float64).reshape(3, 3) @ np.asarray(R, np.float64).reshape(3, 3).T
    return float(np.degrees(np.arctan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1])))


def view_angle_deg(R_a, R_b) -> float:
    """Angle, degrees, between the optical axes of two cameras looking at an object (object-to-camera rotations
    ``[3, 3]``), in the object frame: how far apart the two viewpoints are, whatever their rolls.

    Example:
        >>> round(view_angle_deg(rot_z(40.0), np.eye(3)), 6)
        0.0
    """
    a = np.asarray(R_a, np.float64).reshape(3, 3)[2]      # the camera's z axis in object coordinates
    b = np.asarray(R_b, np.float64).reshape(3, 3)[2]
    return float(np.degrees(np.arccos(np.clip(float(a @ b), -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation [3, 3] (normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def crop_affine(box_xywh: Sequence[float], out_wh: tuple[int, int]) -> np.ndarray:
    """2x3 affine from image pixels to the pixels of ``box`` (continuous x, y, w, h; edges, not centres)
    resized to ``out_wh`` = (W, H), in the pixel-centre convention (cv2.warpAffine's)."""
    x0, y0, w, h = (float(v) for v in box_xywh)
    if not (w > 0 and h > 0):
        raise ValueError(f"box: expected positive width and height, got {list(box_xywh)}")
    sx, sy = out_wh[0] / w, out_wh[1] / h
    return np.array([[sx, 0.0, (0.5 - x0) * sx - 0.5], [0.0, sy, (0.5 - y0) * sy - 0.5]])


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Applies a 2x3 affine to pixels [N, 2]."""
    return np.asarray(uv, np.float64) @ A[:, :2].T + A[:, 2]


def crop_K(K: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Intrinsics after the crop/resize affine ``A`` (2x3, axis-aligned scale + shift): ``K' = [A; 0 0 1] K``."""
    A3 = np.vstack([A, [0.0, 0.0, 1.0]])
    return A3 @ np.asarray(K, np.float64)


def compose_affine(A2: np.ndarray, A1: np.ndarray) -> np.ndarray:
    """The 2x3 affine ``A2 o A1`` (``A1`` first)."""
    A2, A1 = np.asarray(A2, np.float64), np.asarray(A1, np.float64)
    return np.hstack([A2[:, :2] @ A1[:, :2], (A2[:, :2] @ A1[:, 2] + A2[:, 2])[:, None]])


def inplane_rotation(K: np.ndarray, deg: float, center: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An image rotated by ``deg`` about the pixel ``center`` as the view of a camera rolled about its optical axis.

    Returns ``(A [2, 3], Rz [3, 3], K_rot [3, 3])``: ``A`` maps pixels of the image to the rotated image
    (``cv2.warpAffine``'s convention; positive ``deg`` turns the content clockwise on screen, x right, y down),
    ``Rz = rot_z(deg)`` rolls the camera (a pose ``(R, t)`` becomes ``(Rz R, Rz t)``) and ``K_rot`` is ``K`` with
    its principal point moved by ``A``, so that ``K_rot Rz = [A; 0 0 1] K``.  Exact for square pixels
    (``fx == fy``, no skew); otherwise ``K_rot`` keeps ``fx, fy`` and the identity holds to ``|fx - fy| / f``.
    """
    K = np.asarray(K, np.float64)
    Rz = rot_z(deg)
    c = np.asarray(center, np.float64).reshape(2)
    R2 = Rz[:2, :2]
    A = np.hstack([R2, (c - R2 @ c)[:, None]])
    K_rot = K.copy()
    K_rot[:2, 2] = apply_affine(A, K[None, :2, 2])[0]
    return A, Rz, K_rot
