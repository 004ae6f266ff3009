"""PnP RANSAC: exact recovery, outliers, planar scenes, and failures as reasons."""
from __future__ import annotations

import numpy as np
import pytest

from posematcher.data.geometry import rotation_angle_deg
from posematcher.pose import solve_pnp
from tests.factories import random_rotations

K = np.array([[500.0, 0.0, 128.0], [0.0, 500.0, 128.0], [0.0, 0.0, 1.0]])


def _scene(n=40, seed=0, planar=False):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-50, 50, (n, 3))
    if planar:
        X[:, 2] = 0.0
    R = random_rotations(1, seed)[0]
    t = np.array([10.0, -5.0, 600.0])
    uv = (X @ R.T + t) @ K.T
    return X, uv[:, :2] / uv[:, 2:], R, t


class TestRecovery:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_exact_correspondences(self, seed):
        X, uv, R, t = _scene(seed=seed)
        r = solve_pnp(uv, X, K)
        assert r.ok and r.reason is None and r.inliers.all()
        assert rotation_angle_deg(r.R, R) < 1e-4 and np.abs(r.t - t).max() < 1e-3

    def test_outliers_are_rejected(self):
        X, uv, R, t = _scene(n=60, seed=3)
        rng = np.random.default_rng(0)
        bad = rng.choice(60, 18, replace=False)              # 30 % gross outliers
        uv = uv.copy()
        uv[bad] += rng.uniform(30, 80, (18, 2)) * rng.choice([-1, 1], (18, 2))
        r = solve_pnp(uv, X, K, reproj_px=2.0)
        assert r.ok and rotation_angle_deg(r.R, R) < 1e-3 and np.abs(r.t - t).max() < 1e-2
        assert not r.inliers[bad].any() and r.inliers.sum() == 42

    def test_planar_points(self):
        X, uv, R, t = _scene(seed=4, planar=True)
        r = solve_pnp(uv + np.random.default_rng(1).normal(0, 0.3, uv.shape), X, K, reproj_px=2.0)
        # 0.3 px noise at 600 mm: measured 0.14 degrees and 0.29 mm here (0.09-0.59 degrees, 0.3-1.9 mm over seeds 4-8)
        assert r.ok and rotation_angle_deg(r.R, R) < 0.5 and np.abs(r.t - t).max() < 1.5

    def test_non_finite_matches_are_ignored(self):
        X, uv, R, t = _scene(seed=5)
        uv = uv.copy()
        uv[:3] = np.nan
        r = solve_pnp(uv, X, K)
        assert r.ok and not r.inliers[:3].any() and r.inliers[3:].all()


class TestFailures:
    def test_too_few_matches(self):
        X, uv, _, _ = _scene(n=3)
        r = solve_pnp(uv, X, K)
        assert not r.ok and r.R is None and r.t is None and "only 3 matches" in r.reason
        assert r.inliers.shape == (3,) and not r.inliers.any()

    def test_degenerate_points(self):
        X = np.stack([np.linspace(-50, 50, 10), np.zeros(10), np.zeros(10)], 1)   # collinear
        uv = (X + [0, 0, 500.0]) @ K.T
        r = solve_pnp(uv[:, :2] / uv[:, 2:], X, K)
        assert not r.ok and "degenerate" in r.reason

    def test_random_matches_give_no_consensus(self):
        rng = np.random.default_rng(0)
        r = solve_pnp(rng.uniform(0, 256, (30, 2)), rng.uniform(-50, 50, (30, 3)), K, reproj_px=0.5,
                      iterations=100)
        assert not r.ok and r.reason

    @pytest.mark.parametrize("uv,X,Kbad", [((5, 3), (5, 3), None), ((5, 2), (5, 2), None), ((5, 2), (4, 3), None),
                                           ((5, 2), (5, 3), (2, 2))])
    def test_bad_shapes(self, uv, X, Kbad):
        with pytest.raises(ValueError):
            solve_pnp(np.zeros(uv), np.zeros(X), K if Kbad is None else np.eye(2))

    def test_bad_threshold(self):
        X, uv, _, _ = _scene()
        with pytest.raises(ValueError, match="reproj_px"):
            solve_pnp(uv, X, K, reproj_px=0)


class TestRobustRefinement:
    """``robust_px``: the chosen pose refined by a Huber least squares over the matches within 2x the threshold."""

    def test_exact_correspondences_stay_exact(self):
        X, uv, R, t = _scene(seed=3)
        r = solve_pnp(uv, X, K, robust_px=4.0)
        assert r.ok and r.inliers.all()
        assert rotation_angle_deg(r.R, R) < 1e-5 and np.abs(r.t - t).max() < 1e-4

    def test_cell_centre_keypoints_depth(self):
        """Keypoints at 8-px cell centres (the network's coarse matches) and a quarter of matches 9-15 px off:
        the Huber refinement cuts the median depth error of the 8-px LM by a fifth at least."""
        K2 = np.array([[600.0, 0, 160], [0, 600, 160], [0, 0, 1]])
        plain, robust = [], []
        for s in range(40):
            rng = np.random.default_rng(s)
            X = rng.uniform(-60, 60, (60, 3))
            t = np.array([0.0, 0.0, 700.0])
            uv = (X + t) @ K2.T
            uv = uv[:, :2] / uv[:, 2:]
            q = (np.floor(uv / 8) + 0.5) * 8
            bad = rng.uniform(size=60) < 0.25
            d = rng.normal(size=(60, 2))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            q[bad] = uv[bad] + d[bad] * rng.uniform(9, 15, (int(bad.sum()), 1))
            a, b = solve_pnp(q, X, K2), solve_pnp(q, X, K2, robust_px=4.0)
            assert a.ok and b.ok
            plain.append(abs(a.t[2] - 700.0))
            robust.append(abs(b.t[2] - 700.0))
        assert np.median(robust) < 0.8 * np.median(plain)

    def test_off_is_the_plain_solver(self):
        X, uv, _, _ = _scene(seed=4)
        noisy = uv + np.random.default_rng(5).normal(0, 2.0, uv.shape)
        a, b = solve_pnp(noisy, X, K), solve_pnp(noisy, X, K, robust_px=0.0)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)

    @pytest.mark.parametrize("kw", [{"robust_px": -1.0}, {"robust_px": float("nan")}, {"robust_px": float("inf")},
                                    {"robust_span": 0.5}])
    def test_bad_settings(self, kw):
        X, uv, _, _ = _scene(seed=0)
        with pytest.raises(ValueError, match=next(iter(kw))):
            solve_pnp(uv, X, K, **kw)
        with pytest.raises(TypeError, match=next(iter(kw))):
            solve_pnp(uv, X, K, **{next(iter(kw)): "4"})

    def test_estimator_setting(self):
        from posematcher.eval import EvalConfig
        from posematcher.pose import ROBUST_PX
        from posematcher.pose.estimator import EstimatorConfig

        assert EstimatorConfig().robust_px == ROBUST_PX > 0
        for bad in (-1.0, True, "4"):
            with pytest.raises(ValueError, match="robust_px"):
                EstimatorConfig(robust_px=bad)
        with pytest.raises(ValueError, match="robust_px"):
            EvalConfig(estimator={"robust_px": -2.0})
