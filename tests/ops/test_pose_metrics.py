"""ADD / ADD-S / accuracy curves: the C++ core against the BOP-toolkit references (add_ref / adds_ref)."""
from __future__ import annotations

import doctest
import math
import threading

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posematcher.ops import _core
from posematcher.ops import metrics as M
from posematcher.ops.metrics import ModelIndex, accuracy_curve, add, add_or_adds, add_ref, adds, adds_ref
from tests.conftest import requires_core
from tests.factories import pose_inputs, random_rotations

RTOL = 1e-5


def assert_close(out, ref, scale: float = 1.0):
    """1e-5 relative; the absolute floor covers errors that are ~0 (the references round at ~1e-16 * scale)."""
    out, ref = np.asarray(out), np.asarray(ref)
    assert out.dtype == np.float64 and out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=RTOL, atol=1e-10 * max(1.0, scale))


def brute_adds(pts, Re, te, Rg, tg):
    """ADD-S straight from the definition (all pairs), independent of any KD-tree."""
    pts = np.asarray(pts, np.float64)
    out = []
    for k in range(len(Re)):
        e = pts @ np.asarray(Re[k], np.float64).T + np.asarray(te[k], np.float64)
        g = pts @ np.asarray(Rg[k], np.float64).T + np.asarray(tg[k], np.float64)
        out.append(np.sqrt(((g[:, None, :] - e[None, :, :]) ** 2).sum(-1)).min(1).mean())
    return np.array(out)


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def cylinder(n_ang: int = 36, n_z: int = 5, radius: float = 30.0, height: float = 80.0) -> np.ndarray:
    """Points on n_z rings of n_ang points: symmetric under rotations about z by multiples of 360 / n_ang."""
    ang = np.arange(n_ang) * (2 * np.pi / n_ang)
    z = np.linspace(-height / 2, height / 2, n_z)
    A, Z = np.meshgrid(ang, z)
    return np.stack([radius * np.cos(A).ravel(), radius * np.sin(A).ravel(), Z.ravel()], 1)


class TestSmoke:
    @pytest.mark.parametrize("backend", ["auto", "torch", pytest.param("core", marks=requires_core)])
    def test_shapes_and_dtype(self, backend):
        pts, Re, te, Rg, tg = pose_inputs(4, 50)
        for fn in (add, adds):
            out = fn(pts, Re, te, Rg, tg, backend=backend)
            assert isinstance(out, np.ndarray) and out.shape == (4,) and out.dtype == np.float64
            assert (out > 0).all()
        out = add_or_adds(pts, Re, te, Rg, tg, symmetric=True, backend=backend)
        assert out.shape == (4,)

    def test_zero_poses(self):
        pts = pose_inputs(1, 10)[0]
        e3, e = np.zeros((0, 3, 3)), np.zeros((0, 3))
        for backend in ("auto", "torch"):
            assert add(pts, e3, e, e3, e, backend=backend).shape == (0,)
            assert adds(pts, e3, e, e3, e, backend=backend).shape == (0,)

    def test_identical_poses_give_zero(self):
        pts, _, _, Rg, tg = pose_inputs(3, 40)
        assert_close(add(pts, Rg, tg, Rg, tg), np.zeros(3), 1000)
        assert_close(adds(pts, Rg, tg, Rg, tg), np.zeros(3), 1000)

    def test_pure_translation(self):
        # ADD of a pure translation offset is its length, whatever the points.
        pts = pose_inputs(1, 30)[0]
        I = np.eye(3)[None].repeat(2, 0)
        out = add(pts, I, np.array([[3.0, 4.0, 0.0], [0.0, 0.0, -2.0]]), I, np.zeros((2, 3)))
        assert_close(out, np.array([5.0, 2.0]))

    def test_model_index(self):
        pts, Re, te, Rg, tg = pose_inputs(5, 60)
        index = ModelIndex(pts)
        assert index.num_points == 60
        np.testing.assert_array_equal(index.points, pts)
        assert_close(index.adds(Re, te, Rg, tg), adds_ref(pts, Re, te, Rg, tg), 1000)
        assert_close(index.add(Re, te, Rg, tg), add_ref(pts, Re, te, Rg, tg), 1000)
        np.testing.assert_array_equal(index.add_or_adds(Re, te, Rg, tg, symmetric=True), index.adds(Re, te, Rg, tg))
        assert "ModelIndex(num_points=60" in repr(index)

    def test_model_index_torch_backend(self):
        pts, Re, te, Rg, tg = pose_inputs(3, 40)
        index = ModelIndex(pts, backend="torch")
        assert index.num_points == 40
        assert_close(index.adds(Re, te, Rg, tg), adds_ref(pts, Re, te, Rg, tg), 1000)
        d, i = index.nearest(pts[:5] + 0.25)
        assert d.shape == (5,) and i.dtype == np.int64

    def test_torch_inputs_any_float(self):
        pts, Re, te, Rg, tg = pose_inputs(3, 40)
        ref = adds_ref(pts, Re, te, Rg, tg)
        ts = [torch.from_numpy(a) for a in (pts, Re, te, Rg, tg)]
        assert_close(adds(*ts), ref, 1000)
        # float16 / mixed dtypes are computed in float64 from the given values
        half = [t.half() for t in ts]
        assert_close(adds(*half), adds_ref(*[t.double() for t in half]), 1000)
        mixed = [ts[0].float(), *ts[1:]]
        assert_close(adds(*mixed), adds_ref(*mixed), 1000)

    def test_docstring_examples(self):
        res = doctest.testmod(M, extraglobs={"np": np}, optionflags=doctest.ELLIPSIS)
        assert res.attempted >= 5 and res.failed == 0


class TestExceptions:
    def test_types(self):
        pts, Re, te, Rg, tg = pose_inputs(2, 10)
        with pytest.raises(TypeError, match="points"):
            adds(pts.tolist(), Re, te, Rg, tg)
        with pytest.raises(TypeError, match="R_gt"):
            add(pts, Re, te, Rg.astype(np.int64), tg)
        with pytest.raises(TypeError, match="t_est"):
            adds(pts, Re, torch.ones(2, 3, dtype=torch.int32), Rg, tg)
        with pytest.raises(TypeError, match="symmetric"):
            add_or_adds(pts, Re, te, Rg, tg, symmetric="yes")

    @pytest.mark.parametrize("backend", ["auto", "torch"])
    def test_shapes(self, backend):
        pts, Re, te, Rg, tg = pose_inputs(2, 10)
        with pytest.raises(ValueError, match=r"points: expected shape \[P, 3\]"):
            adds(pts[:, :2], Re, te, Rg, tg, backend=backend)
        with pytest.raises(ValueError, match="P >= 1"):
            adds(pts[:0], Re, te, Rg, tg, backend=backend)
        with pytest.raises(ValueError, match=r"t_gt: expected shape \[2, 3\]"):
            add(pts, Re, te, Rg, tg[:1], backend=backend)
        with pytest.raises(ValueError, match=r"R_est: expected shape \[K, 3, 3\]"):
            adds(pts, Re[0], te, Rg, tg, backend=backend)
        with pytest.raises(ValueError, match=r"R_gt: expected shape \[2, 3, 3\]"):
            adds(pts, Re, te, Rg[:, :2], tg, backend=backend)

    @pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
    @pytest.mark.parametrize("backend", ["auto", "torch"])
    def test_non_finite(self, bad, backend):
        args = list(pose_inputs(2, 10))
        for i, name in enumerate(("points", "R_est", "t_est", "R_gt", "t_gt")):
            a = [x.copy() for x in args]
            a[i].flat[1] = bad
            with pytest.raises(ValueError, match=f"{name}: contains NaN or Inf"):
                adds(*a, backend=backend)
            with pytest.raises(ValueError, match=f"{name}: contains NaN or Inf"):
                add(*a, backend=backend)

    def test_backend(self):
        pts, Re, te, Rg, tg = pose_inputs(1, 5)
        with pytest.raises(ValueError, match="backend"):
            adds(pts, Re, te, Rg, tg, backend="gpu")
        with pytest.raises(ValueError, match="backend"):
            ModelIndex(pts, backend="cuda")

    @requires_core
    def test_model_index_args(self):
        pts, Re, te, Rg, tg = pose_inputs(2, 10)
        index = ModelIndex(pts)
        with pytest.raises(ValueError, match=r"t_est: expected shape \[2, 3\]"):
            index.adds(Re, te[:, :2], Rg, tg)
        with pytest.raises(ValueError, match=r"queries: expected shape \[Q, 3\]"):
            index.nearest(np.zeros((4, 2)))
        with pytest.raises(ValueError, match="leaf_size"):
            _core.core.PointIndex(pts, leaf_size=0)

    def test_accuracy_curve_args(self):
        with pytest.raises(ValueError, match=r"errors: expected shape \[K\]"):
            accuracy_curve(np.zeros((2, 2)), 1.0, [0.1])
        with pytest.raises(ValueError, match="non-negative"):
            accuracy_curve([1.0, -1.0], 1.0, [0.1])
        with pytest.raises(ValueError, match="diameter"):
            accuracy_curve([1.0, 2.0], [1.0, 2.0, 3.0], [0.1])
        with pytest.raises(ValueError, match="diameter"):
            accuracy_curve([1.0], 0.0, [0.1])
        with pytest.raises(ValueError, match="diameter"):
            accuracy_curve([1.0], np.nan, [0.1])
        with pytest.raises(ValueError, match="thresholds"):
            accuracy_curve([1.0], 1.0, [0.1, np.nan])
        with pytest.raises(ValueError, match="thresholds"):
            accuracy_curve([1.0], 1.0, [[0.1]])
        with pytest.raises(TypeError, match="errors"):
            accuracy_curve(["a"], 1.0, [0.1])


def _inputs(data, P, K, kind):
    """Points and poses for the parity tests: random rotations near each other (kind 'near'), unrelated
    ('far'), or general / singular 3x3 estimates (the kernel's non-orthogonal paths)."""
    seed = data.draw(st.integers(0, 2**31 - 1), label="seed")
    rng = np.random.default_rng(seed)
    scale = data.draw(st.sampled_from([1e-3, 1.0, 100.0, 1e4]), label="scale")
    layout = data.draw(st.sampled_from(["gauss", "plane", "line", "cluster", "grid"]), label="layout")
    if layout == "gauss":
        pts = rng.normal(size=(P, 3)) * scale
    elif layout == "plane":
        pts = np.c_[rng.normal(size=(P, 2)) * scale, np.zeros(P)]
    elif layout == "line":
        pts = np.outer(rng.normal(size=P), [1.0, 2.0, -0.5]) * scale
    elif layout == "cluster":  # duplicates and tight clusters
        centres = rng.normal(size=(3, 3)) * scale
        pts = centres[rng.integers(0, 3, P)] + rng.normal(size=(P, 3)) * scale * 1e-3 * rng.integers(0, 2, (P, 1))
    else:  # exact ties of distances
        pts = np.round(rng.uniform(-3, 3, size=(P, 3))) * scale
    Rg = random_rotations(K, seed + 1)
    tg = rng.normal(size=(K, 3)) * scale
    if kind == "near":
        dR = random_rotations(K, seed + 2)
        # small rotations: interpolate towards the identity via the matrix log would be overkill; mix and
        # re-orthonormalise instead
        mix = np.eye(3) + 0.05 * (dR - np.eye(3))
        u, _, vt = np.linalg.svd(mix)
        Re = (u @ vt) @ Rg
        te = tg + rng.normal(size=(K, 3)) * 0.05 * scale
    elif kind == "far":
        Re = random_rotations(K, seed + 3)
        te = rng.normal(size=(K, 3)) * scale
    else:  # general: arbitrary matrices, some singular, some nearly orthogonal
        Re = rng.normal(size=(K, 3, 3))
        Re[::3] = random_rotations(len(Re[::3]), seed + 4) * (1 + 1e-7 * rng.normal(size=(len(Re[::3]), 3, 3)))
        Re[1::3, :, 2] = Re[1::3, :, 0]  # rank 2
        te = rng.normal(size=(K, 3)) * scale
    return pts * 1.0, Re, te, Rg, tg, scale


@requires_core
class TestParity:
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(data=st.data(), P=st.integers(1, 300), K=st.integers(1, 6),
           kind=st.sampled_from(["near", "far", "general"]), dtype=st.sampled_from([np.float32, np.float64]),
           as_torch=st.booleans())
    def test_against_references(self, data, P, K, kind, dtype, as_torch):
        pts, Re, te, Rg, tg, scale = _inputs(data, P, K, kind)
        args = [a.astype(dtype) for a in (pts, Re, te, Rg, tg)]
        if as_torch:
            args = [torch.from_numpy(a) for a in args]
        ref_args = [np.asarray(a, np.float64) for a in args]  # the exact values the kernel sees
        s = scale * 10
        assert_close(add(*args, backend="core"), add_ref(*ref_args), s)
        r = adds_ref(*ref_args)
        assert_close(adds(*args, backend="core"), r, s)
        assert_close(ModelIndex(args[0], backend="core").adds(*args[1:]), r, s)
        assert_close(ModelIndex(args[0], backend="core").add(*args[1:]), add_ref(*ref_args), s)

    @settings(max_examples=30, deadline=None)
    @given(data=st.data(), P=st.integers(1, 120), K=st.integers(1, 4), kind=st.sampled_from(["near", "general"]))
    def test_reference_is_the_definition(self, data, P, K, kind):
        # adds_ref (BOP's cKDTree loop) and the kernel both equal the all-pairs definition
        pts, Re, te, Rg, tg, scale = _inputs(data, P, K, kind)
        d = brute_adds(pts, Re, te, Rg, tg)
        assert_close(adds_ref(pts, Re, te, Rg, tg), d, scale * 10)
        assert_close(adds(pts, Re, te, Rg, tg, backend="core"), d, scale * 10)

    def test_bench_sizes_subset(self):
        pts, Re, te, Rg, tg = pose_inputs(20, 3000, seed=5)
        assert_close(adds(pts, Re, te, Rg, tg), adds_ref(pts, Re, te, Rg, tg), 1000)
        assert_close(add(pts, Re, te, Rg, tg), add_ref(pts, Re, te, Rg, tg), 1000)

    @settings(max_examples=40, deadline=None)
    @given(data=st.data(), P=st.integers(1, 400), Q=st.integers(0, 300))
    def test_nearest_is_exact(self, data, P, Q):
        from scipy.spatial import cKDTree

        pts, *_ , scale = _inputs(data, P, 1, "near")
        rng = np.random.default_rng(P * 1000 + Q)
        q = np.r_[pts[rng.integers(0, P, Q // 2)] + rng.normal(size=(Q // 2, 3)) * scale * 0.1,
                  rng.normal(size=(Q - Q // 2, 3)) * scale * 3]
        d, i = ModelIndex(pts, backend="core").nearest(q)
        dr, _ = cKDTree(pts).query(q, k=1)
        assert d.shape == (Q,) and i.shape == (Q,) and i.dtype == np.int64
        np.testing.assert_allclose(d, np.asarray(dr).reshape(-1), rtol=1e-12, atol=1e-12 * scale)
        if Q:
            np.testing.assert_allclose(np.linalg.norm(pts[i] - q, axis=1), d, rtol=1e-12, atol=1e-12 * scale)

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(data=st.data(), P=st.integers(1, 600), K=st.integers(1, 5), kind=st.sampled_from(["near", "far", "general"]))
    def test_cell_grid_is_exact(self, data, P, K, kind):
        """The cell grid (grid=1; the default from kGridMinPoses poses on) against the tree and BOP's loop."""
        pts, Re, te, Rg, tg, scale = _inputs(data, P, K, kind)
        index = _core.core.PointIndex(pts)
        g, t = index.adds(Re, te, Rg, tg, grid=1), index.adds(Re, te, Rg, tg, grid=0)
        assert_close(g, adds_ref(pts, Re, te, Rg, tg), scale * 10)
        np.testing.assert_allclose(g, t, rtol=1e-12, atol=1e-13 * max(1.0, scale))   # the same nearest points

    def test_cell_grid_is_kept_by_the_index(self):
        """The index builds its grid once (first call that wants it) and answers later calls, other poses and
        thread counts, from it: the same values as the tree."""
        index = _core.core.PointIndex(pose_inputs(1, 3000, seed=21)[0])
        pts = index.points
        for seed, threads in ((22, 2), (23, 1), (24, 2)):
            _, Re, te, Rg, tg = pose_inputs(20, 3000, seed=seed)
            g = index.adds(Re, te, Rg, tg, num_threads=threads, grid=1)
            np.testing.assert_allclose(g, index.adds(Re, te, Rg, tg, grid=0), rtol=1e-12)
            assert_close(g, adds_ref(pts, Re, te, Rg, tg), 1000)

    @pytest.mark.parametrize("case", ["blob", "surface", "flat", "duplicates", "far"])
    def test_cell_grid_many_poses(self, case):
        """Enough poses for the grid by default, on shapes that stress its cells: a volume, a thin shell, a planar
        model, repeated points, estimates far off (most queries outside the grid)."""
        rng = np.random.default_rng(11)
        pts, Re, te, Rg, tg = pose_inputs(40, 2000, seed=12)
        if case == "surface":
            pts = rng.normal(size=(2000, 3))
            pts = 60 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
        elif case == "flat":
            pts[:, 2] = 0.0
        elif case == "duplicates":
            pts = np.repeat(pts[:500], 4, axis=0)
        elif case == "far":
            Re = random_rotations(40, 13)
            te = tg + rng.normal(size=(40, 3)) * 200
        ref = adds_ref(pts, Re, te, Rg, tg)
        assert_close(adds(pts, Re, te, Rg, tg, backend="core"), ref, 1000)
        index = _core.core.PointIndex(pts)
        np.testing.assert_allclose(index.adds(Re, te, Rg, tg), index.adds(Re, te, Rg, tg, grid=0), rtol=1e-12)

    @pytest.mark.parametrize("case", ["near", "random"])
    def test_outer_grid_large_call(self, case):
        """A call of more than kOuterMinQueries (2^21) queries builds the cell grid with its full rings and the outer
        grid: the speed issue's two pose distributions give the tree's values (the same nearest points)."""
        assert 440 * 5000 >= _core.core.PointIndex.kOuterMinQueries
        pts, Re, te, Rg, tg = pose_inputs(440, 5000, seed=31, noise_deg=6.0, noise_mm=5.0)
        if case == "random":
            Re = random_rotations(440, 32)
            te = tg + np.random.default_rng(33).normal(size=(440, 3)) * 50
        index = _core.core.PointIndex(pts)
        np.testing.assert_allclose(index.adds(Re, te, Rg, tg), index.adds(Re, te, Rg, tg, grid=0), rtol=1e-12)
        assert_close(index.adds(Re[:8], te[:8], Rg[:8], tg[:8]), adds_ref(pts, Re[:8], te[:8], Rg[:8], tg[:8]), 1000)

    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    def test_leaf_sizes_agree(self, dtype):
        pts, Re, te, Rg, tg = (a.astype(dtype) for a in pose_inputs(10, 500, seed=2))
        ref = adds_ref(pts, Re, te, Rg, tg)
        for leaf in (1, 2, 7, 32, 1000):
            index = _core.core.PointIndex(pts, leaf_size=leaf)
            assert_close(index.adds(Re, te, Rg, tg), ref, 1000)


@requires_core
class TestDegenerate:
    def test_all_points_identical(self):
        pts = np.tile([[1.0, -2.0, 3.0]], (257, 1))
        _, Re, te, Rg, tg = pose_inputs(4, 1, seed=3)
        # every estimate-posed point is the same, so ADD-S = ADD = the distance of the two posed points
        ref = np.linalg.norm((Rg @ pts[0] + tg) - (Re @ pts[0] + te), axis=1)
        assert_close(adds(pts, Re, te, Rg, tg), ref, 1000)
        assert_close(add(pts, Re, te, Rg, tg), ref, 1000)
        assert_close(adds(pts, Re, te, Rg, tg), adds_ref(pts, Re, te, Rg, tg), 1000)

    def test_single_point_single_pose(self):
        pts, Re, te, Rg, tg = pose_inputs(1, 1, seed=4)
        assert_close(adds(pts, Re, te, Rg, tg), add_ref(pts, Re, te, Rg, tg), 1000)
        assert_close(adds(pts, Re, te, Rg, tg), adds_ref(pts, Re, te, Rg, tg), 1000)

    @pytest.mark.parametrize("P", [1, 2, 3, 31, 32, 33, 2047, 2049])
    def test_chunk_and_lane_boundaries(self, P):
        pts, Re, te, Rg, tg = pose_inputs(3, P, seed=P)
        assert_close(adds(pts, Re, te, Rg, tg), adds_ref(pts, Re, te, Rg, tg), 1000)
        assert_close(add(pts, Re, te, Rg, tg), add_ref(pts, Re, te, Rg, tg), 1000)

    def test_singular_and_zero_estimates(self):
        pts, _, te, Rg, tg = pose_inputs(3, 50, seed=6)
        Re = np.zeros((3, 3, 3))
        Re[1] = np.diag([1.0, 1.0, 0.0])  # projection
        Re[2] = np.ones((3, 3))  # rank 1
        assert_close(adds(pts, Re, te, Rg, tg), brute_adds(pts, Re, te, Rg, tg), 1000)

    def test_huge_coordinates_do_not_crash(self):
        pts = np.array([[1e200, 0.0, 0.0], [-1e200, 0.0, 0.0], [0.0, 1e-200, 0.0]])
        _, Re, te, Rg, tg = pose_inputs(2, 1)
        out = adds(pts, Re, te, Rg, tg)
        assert out.shape == (2,) and not np.isnan(out).any()
        d, i = ModelIndex(pts).nearest(np.array([[1e250, 1e250, 0.0], [0.0, 0.0, 0.0]]))
        assert i.shape == (2,) and ((i >= 0) & (i < 3)).all() and i[1] == 2


class TestSymmetric:
    @pytest.mark.parametrize("backend", ["auto", "torch"])
    def test_cylinder_rotated_about_its_axis(self, backend):
        pts = cylinder()
        Rg = random_rotations(3, seed=7)
        tg = np.array([[0.0, 0.0, 700.0], [10.0, -20.0, 900.0], [-5.0, 5.0, 500.0]])
        steps = np.array([1, 5, 17])  # multiples of the 10-degree symmetry step
        Re = np.stack([Rg[k] @ rot_z(10.0 * steps[k]) for k in range(3)])
        e_adds = adds(pts, Re, tg, Rg, tg, backend=backend)
        e_add = add(pts, Re, tg, Rg, tg, backend=backend)
        # ADD-S sees the same point set: ~0.  ADD is the mean chord 2 r sin(angle / 2), per ring point.
        np.testing.assert_allclose(e_adds, 0.0, atol=1e-9)
        np.testing.assert_allclose(e_add, 2 * 30.0 * np.abs(np.sin(np.radians(10.0 * steps) / 2)), rtol=1e-9)
        assert (e_add > 5.0).all()

    def test_cylinder_off_step_rotation(self):
        # half a step off the symmetry: every point is 2 r sin(2.5 deg) from its nearest neighbour ring point
        pts = cylinder()
        I = np.eye(3)[None]
        Re = rot_z(5.0)[None]
        z = np.zeros((1, 3))
        assert_close(adds(pts, Re, z, I, z), [2 * 30.0 * math.sin(math.radians(2.5))], 100)
        assert_close(add(pts, Re, z, I, z), [2 * 30.0 * math.sin(math.radians(2.5))], 100)
        Re = rot_z(95.0)[None]
        assert adds(pts, Re, z, I, z)[0] < 0.1 * add(pts, Re, z, I, z)[0]

    def test_add_or_adds_dispatch(self):
        pts = cylinder()
        I, z = np.eye(3)[None], np.zeros((1, 3))
        Re = rot_z(40.0)[None]
        np.testing.assert_array_equal(add_or_adds(pts, Re, z, I, z, symmetric=True), adds(pts, Re, z, I, z))
        np.testing.assert_array_equal(add_or_adds(pts, Re, z, I, z, symmetric=False), add(pts, Re, z, I, z))


class TestAccuracyCurve:
    def test_hand_computed(self):
        errors = [1.0, 4.0, 5.0, 9.0, float("nan")]
        rates = accuracy_curve(errors, 10.0, [0.0, 0.2, 0.5, 1.0])
        # thresholds in mm: 0, 2, 5, 10; correct when error < threshold; NaN never correct; denominator 5
        np.testing.assert_array_equal(rates, [0.0, 1 / 5, 2 / 5, 4 / 5])
        assert rates.dtype == np.float64 and rates.shape == (4,)

    def test_strictly_below_threshold_as_bop(self):
        # BOP pose_matching.match_poses: a pose matches when error < threshold; equal is a failure
        np.testing.assert_array_equal(accuracy_curve([5.0], 10.0, [0.5]), [0.0])
        np.testing.assert_array_equal(accuracy_curve([np.nextafter(5.0, 0)], 10.0, [0.5]), [1.0])

    def test_nan_and_inf_errors_are_failures(self):
        np.testing.assert_array_equal(accuracy_curve([np.nan, np.nan], 1.0, [0.5, 1e9]), [0.0, 0.0])
        np.testing.assert_array_equal(accuracy_curve([np.inf, 0.0], 1.0, [1e9]), [0.5])

    def test_per_pose_diameter_and_scalar_threshold(self):
        rates = accuracy_curve(np.array([1.0, 1.0, 3.0]), np.array([5.0, 20.0, 40.0]), 0.1)
        # thresholds 0.5, 2, 4 -> pose 0 fails, poses 1 and 2 pass
        np.testing.assert_allclose(rates, [2 / 3])

    def test_empty_and_torch(self):
        np.testing.assert_array_equal(accuracy_curve(np.zeros(0), 1.0, [0.1, 0.2]), [0.0, 0.0])
        rates = accuracy_curve(torch.tensor([0.5, 2.0, float("nan"), 0.0]), torch.tensor(10.0), torch.tensor([0.1]))
        np.testing.assert_array_equal(rates, [0.5])

    def test_monotone_in_threshold(self):
        rng = np.random.default_rng(0)
        e = np.where(rng.uniform(size=200) < 0.1, np.nan, rng.exponential(10.0, 200))
        rates = accuracy_curve(e, 1e4, np.linspace(0, 1, 21))
        assert (np.diff(rates) >= 0).all() and rates[0] == 0.0 and rates[-1] == np.mean(~np.isnan(e))


@requires_core
class TestThreads:
    def test_two_python_threads_equal_one(self):
        pts, Re, te, Rg, tg = pose_inputs(200, 2000, seed=9)
        index = ModelIndex(pts)
        want_idx, want_fn = index.adds(Re, te, Rg, tg), adds(pts, Re, te, Rg, tg)
        want_add = add(pts, Re, te, Rg, tg)
        got: dict[str, list] = {"idx": [], "fn": [], "add": []}
        errors = []

        def work():
            try:
                for _ in range(3):
                    got["idx"].append(index.adds(Re, te, Rg, tg))
                    got["fn"].append(adds(pts, Re, te, Rg, tg))
                    got["add"].append(add(pts, Re, te, Rg, tg))
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)

        threads = [threading.Thread(target=work) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert len(got["idx"]) == 6
        for a in got["idx"]:
            np.testing.assert_array_equal(a, want_idx)
        for a in got["fn"]:
            np.testing.assert_array_equal(a, want_fn)
        for a in got["add"]:
            np.testing.assert_array_equal(a, want_add)

    def test_result_independent_of_thread_count(self):
        pts, Re, te, Rg, tg = pose_inputs(7, 5000, seed=10)  # several chunks per pose
        c = _core.core
        one = c.pose_adds(pts, Re, te, Rg, tg, num_threads=1)
        for n in (2, 3, 0):
            np.testing.assert_array_equal(c.pose_adds(pts, Re, te, Rg, tg, num_threads=n), one)
            np.testing.assert_array_equal(c.pose_add(pts, Re, te, Rg, tg, num_threads=n),
                                          c.pose_add(pts, Re, te, Rg, tg, num_threads=1))


# ---- fuzz: malformed calls straight to the bindings -------------------------------------------------------

def _noncontig(a):
    b = np.zeros(a.shape[:-1] + (2 * a.shape[-1],), a.dtype)
    b[..., ::2] = a
    return b[..., ::2]


def _inject(v):
    def f(a):
        a = a.copy()
        a.flat[len(a.flat) // 2] = v
        return a
    return f


# Each malformation makes the argument invalid on its own (whatever the other arguments).
_ALWAYS_BAD = [
    lambda a: None, lambda a: a.tolist(), lambda a: torch.from_numpy(a.copy()), lambda a: a.astype(np.int32),
    lambda a: a.astype(np.float16), lambda a: a.astype(bool), lambda a: a.astype(np.complex128),
    lambda a: a.astype(object), lambda a: a[..., None], lambda a: a.reshape(-1), lambda a: a[None],
    _noncontig, _inject(np.nan), _inject(np.inf), _inject(-np.inf), lambda a: np.float64(1.0),
    lambda a: np.array(1.0, a.dtype), lambda a: "points", lambda a: 3, lambda a: {"a": a},
    lambda a: np.concatenate([a, a[..., :1]], -1), lambda a: a[..., :2], lambda a: np.zeros((0,) * a.ndim, a.dtype),
]
# Bad for a pose argument (K must agree with R_est) and for `points` of a pose call when the dtype is fixed first.
_BAD_POSE = [lambda a: a[:-1], lambda a: np.concatenate([a, a[:1]], 0), lambda a: a[:0]]
_OTHER_DTYPE = lambda a: a.astype(np.float32 if a.dtype == np.float64 else np.float64)  # noqa: E731


def _fuzz(call, args, kinds, rng, n=1000):
    """n calls of `call(*args')` with 1-2 arguments broken; each must raise TypeError or ValueError."""
    for _ in range(n):
        a = list(args)
        dt = rng.choice([np.float32, np.float64])
        a = [x.astype(dt) for x in a]
        which = rng.choice(len(a), size=rng.integers(1, min(2, len(a)) + 1), replace=False)
        for w in which:
            pool = list(_ALWAYS_BAD)
            if kinds[w] == "pose":
                pool += _BAD_POSE
            if len(a) > 1 and w > 0:  # a later argument of another dtype than the first
                pool.append(_OTHER_DTYPE)
            a[w] = pool[rng.integers(len(pool))](a[w])
        kw = {}
        if rng.uniform() < 0.05:
            kw["num_threads"] = int(rng.choice([1, 2, 0, -3]))
        with pytest.raises((TypeError, ValueError)):
            call(*a, **kw)


@requires_core
class TestFuzzBindings:
    def setup_method(self):
        pts, Re, te, Rg, tg = pose_inputs(3, 7, seed=11)
        self.pose_args = [pts, Re, te, Rg, tg]
        self.kinds = ["points", "pose", "pose", "pose", "pose"]

    def test_pose_add(self):
        _fuzz(_core.core.pose_add, self.pose_args, self.kinds, np.random.default_rng(1))

    def test_pose_adds(self):
        _fuzz(_core.core.pose_adds, self.pose_args, self.kinds, np.random.default_rng(2))

    def test_point_index_init(self):
        _fuzz(_core.core.PointIndex, self.pose_args[:1], ["points"], np.random.default_rng(3))

    def test_point_index_adds_add(self):
        index = _core.core.PointIndex(self.pose_args[0])
        _fuzz(index.adds, self.pose_args[1:], self.kinds[1:], np.random.default_rng(4))
        _fuzz(index.add, self.pose_args[1:], self.kinds[1:], np.random.default_rng(5))

    def test_point_index_nearest(self):
        index = _core.core.PointIndex(self.pose_args[0])
        bad = _ALWAYS_BAD  # (Q = 0 queries [0, 3] are valid: a[:0] is not among these)
        rng = np.random.default_rng(6)
        q = self.pose_args[0]
        for _ in range(1000):
            x = q.astype(rng.choice([np.float32, np.float64]))
            with pytest.raises((TypeError, ValueError)):
                index.nearest(bad[rng.integers(len(bad))](x))

    def test_other_arguments(self):
        c = _core.core
        pts, Re, te, Rg, tg = self.pose_args
        for bad in ("2", 1.5, None, 2**40):
            with pytest.raises(TypeError):
                c.pose_adds(pts, Re, te, Rg, tg, num_threads=bad)
        for leaf in (0, -1, 5000):
            with pytest.raises(ValueError, match="leaf_size"):
                c.PointIndex(pts, leaf_size=leaf)
        with pytest.raises(TypeError):
            c.pose_add(pts, Re, te, Rg)
        with pytest.raises(TypeError):
            c.PointIndex(pts).adds(Re, te, Rg, tg, 1, 0, 2)
        for bad in (2, -2):
            with pytest.raises(ValueError, match="grid"):
                c.PointIndex(pts).adds(Re, te, Rg, tg, grid=bad)
            with pytest.raises(ValueError, match="grid"):
                c.pose_adds(pts, Re, te, Rg, tg, grid=bad)
