"""PoseEstimator: the PnP + result path on injected matches, reasons instead of exceptions, weights handling."""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from posematcher.data.geometry import rotation_angle_deg
from posematcher.pose import EstimatorConfig, PoseEstimator, PoseResult, Template, build_template, zoom_crop
from posematcher.pose import weights as W
from tests.factories import count_core_calls, plane_views, random_rotations, tiny_pose_model, tiny_model_config

K = np.array([[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def model():
    return tiny_pose_model()


@pytest.fixture(scope="module")
def template(model):
    return build_template(plane_views(4), model=model, weights_id="test:tiny", max_points=200, crop_size=64)


class _Planted(torch.nn.Module):
    """Stands in for the network: returns fixed 2D-3D matches (crop pixels)."""

    def __init__(self, kp, X):
        super().__init__()
        self.kp, self.X = torch.as_tensor(kp, dtype=torch.float32), torch.as_tensor(X, dtype=torch.float32)

    def forward(self, data):
        n = len(self.kp)
        return {"match_kpts2d": self.kp, "match_kpts2d_c": self.kp, "match_pts3d": self.X,
                "match_conf": torch.ones(n), "match_idx_o": torch.arange(n)}


def _object_and_pose(seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-40, 40, (50, 3))
    R = random_rotations(1, seed)[0]
    t = np.array([15.0, -10.0, 700.0])
    return X, R, t


def _posed_scene(model, template, seed=0, **config):
    """The object of ``_object_and_pose(seed)`` in a black 320x240 image: ``(X, R, t, uv, bbox, est, image, Kc, A)``
    with its projections ``uv``, their box, an estimator (64 px crop, no refinement, ``config``) and the crop's
    intrinsics and affine."""
    X, R, t = _object_and_pose(seed)
    uv = (X @ R.T + t) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    x0, y0 = uv.min(0)
    bbox = [x0, y0, *(uv.max(0) - uv.min(0))]
    est = PoseEstimator(template, model=model, crop_size=64, refine="none", **config)
    image = np.zeros((240, 320, 3), np.uint8)
    _, Kc, A = zoom_crop(image, K, bbox, 64, est.config.crop_pad)
    return X, R, t, uv, bbox, est, image, Kc, A


class TestInjectedMatches:
    def test_estimate_recovers_the_pose_through_the_crop(self, model, template):
        """Exact matches in the zoomed crop: the crop's K is consistent, PnP recovers the image pose."""
        X, R, t, uv, bbox, est, image, Kc, A = _posed_scene(model, template)
        kc = (X @ R.T + t) @ Kc.T
        est.model = _Planted(kc[:, :2] / kc[:, 2:], X)
        res = est.estimate(image, K, bbox)
        assert isinstance(res, PoseResult) and res.ok and res.reason is None
        assert rotation_angle_deg(res.R, R) < 0.05 and np.abs(res.t - t).max() < 1.0
        assert res.n_matches == 50 and res.score == pytest.approx(1.0) and res.matches["inliers"].all()
        assert np.abs(res.matches["kpts2d"] - uv).max() < 0.05        # matches are reported in image pixels
        assert set(res.timings) >= {"crop", "model", "pnp", "refine", "total"}

    def test_estimate_is_its_named_stages_in_order(self, model, template, monkeypatch):
        """estimate runs STAGES in order; each stage sees what the earlier ones added, and the result is the last
        stage's ``best``."""
        from posematcher.pose.estimator import STAGES

        X, R, t, uv, bbox, est, image, Kc, A = _posed_scene(model, template)
        kc = (X @ R.T + t) @ Kc.T
        est.model = _Planted(kc[:, :2] / kc[:, 2:], X)
        seen = []
        for name in STAGES:
            real = getattr(PoseEstimator, f"_stage_{name}")

            def spy(self, state, real=real, name=name):
                out = real(self, state)
                seen.append((name, set(state), out))
                return out
            monkeypatch.setattr(PoseEstimator, f"_stage_{name}", spy)
        res = est.estimate(image, K, bbox)
        assert [n for n, _, _ in seen] == list(STAGES) == ["hypotheses", "match", "solve", "select", "calibrate"]
        keys = {n: k for n, k, _ in seen}
        assert {"Kc", "A", "hyps"} <= keys["match"] and {"jobs", "nets", "scores"} <= keys["solve"]
        assert "results" in keys["select"] and "best" in keys["calibrate"]
        last = seen[-1][2]["best"]                         # the result, with the box it was estimated in
        assert res.ok and res.R is last.R and res.t is last.t and res.bbox == pytest.approx(bbox)

    def test_timed_adds_the_block_s_milliseconds(self, monkeypatch):
        from posematcher.pose import estimator as E

        clock = iter([10.0, 10.25, 20.0, 20.5])
        monkeypatch.setattr(E.time, "perf_counter", lambda: next(clock))
        tm = {"pnp": 1.0}
        with E.timed(tm, "pnp"):
            pass
        with E.timed(tm, "crop"):
            pass
        assert tm == {"pnp": 251.0, "crop": 500.0}

    def test_depth_calibration_scales_the_final_translation(self, model, template):
        """depth_calibration: the final t times the factor (R unchanged); R_init, t_init keep PnP's pose."""
        X, R, t, uv, bbox, est, image, Kc, A = _posed_scene(model, template)
        kc = (X @ R.T + t) @ Kc.T
        planted = _Planted(kc[:, :2] / kc[:, 2:], X)
        est.model = planted
        ref = est.estimate(image, K, bbox)
        scaled = PoseEstimator(template, model=model, crop_size=64, refine="none", depth_calibration=0.99)
        scaled.model = planted
        res = scaled.estimate(image, K, bbox)
        assert res.ok and np.array_equal(res.R, ref.R)
        np.testing.assert_allclose(res.t, 0.99 * ref.t, rtol=1e-12)
        assert np.array_equal(res.t_init, ref.t) and np.array_equal(res.R_init, ref.R_init)
        assert ref.t_init is not None and np.array_equal(ref.t, ref.t_init)       # the default: 1, off
        # pose_from_matches, the same stage on given matches, applies it too
        kp = kc[:, :2] / kc[:, 2:]
        np.testing.assert_allclose(scaled.pose_from_matches(kp, X, np.ones(len(X)), Kc).t,
                                   0.99 * est.pose_from_matches(kp, X, np.ones(len(X)), Kc).t, rtol=1e-12)

    def test_depth_calibration_is_applied_once(self, model, template):
        """Several query rotations (each a candidate, the two best merged when they agree): the chosen pose is
        scaled once, at the end."""
        poses = []
        for cal in (1.0, 0.9):
            X, R, t, uv, bbox, est, image, Kc, A = _posed_scene(model, template, rotations=(0.0, 5.0, 180.0),
                                                                 depth_calibration=cal)
            kc = (X @ R.T + t) @ Kc.T
            est.model = _Planted(kc[:, :2] / kc[:, 2:], X)
            poses.append(est.estimate(image, K, bbox))
        ref, res = poses
        assert ref.ok and res.ok and res.rotation_deg == ref.rotation_deg and np.array_equal(res.R, ref.R)
        np.testing.assert_allclose(res.t, 0.9 * ref.t, rtol=1e-12)
        # the candidates, best first, are the poses before the merge and the calibration
        assert len(res.candidates) == 3 and res.candidates[0]["rotation_deg"] == res.rotation_deg
        inl = [c["n_inliers"] for c in res.candidates]
        assert inl == sorted(inl, reverse=True) and inl[0] > 0
        for a, b in zip(ref.candidates, res.candidates):
            assert np.array_equal(a["R"], b["R"]) and np.array_equal(a["t"], b["t"])
        assert {c["rotation_deg"] for c in res.candidates} == {0.0, 5.0, 180.0}

    def test_candidates_pnp_in_parallel_gives_the_sequential_result(self, model, template, monkeypatch):
        """Several candidates: their PnPs run side by side on the torch threads, each in its own thread, and the
        pose, inliers and scores are exactly those of a one-thread run."""
        import threading

        import posematcher.pose.estimator as E

        X, R, t, uv, bbox, est, image, Kc, _ = _posed_scene(model, template, 5, rotations=(0.0, 90.0, 180.0, 270.0))
        rng = np.random.default_rng(5)
        kc = (X @ R.T + t) @ Kc.T
        kc = kc[:, :2] / kc[:, 2:] + rng.normal(0, 0.5, (len(X), 2))
        kc[:12] = rng.uniform(0, 64, (12, 2))                            # outliers: RANSAC has work to do
        est.model = _Planted(kc, X)
        threads = []
        real = E.solve_pnp
        main = threading.get_ident()
        # in the two-thread run, the first two candidate PnPs wait for each other: they pass only if they run at
        # the same time (sequential calls would time the barrier out and fail the run)
        meet = {"barrier": None, "n": 0}

        def spy(*a, **k):
            threads.append(threading.get_ident())
            b = meet["barrier"]
            if b is not None and threading.get_ident() != main and meet["n"] < 2:
                meet["n"] += 1
                b.wait()
            return real(*a, **k)

        monkeypatch.setattr(E, "solve_pnp", spy)
        n0 = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            one = est.estimate(image, K, bbox)
            assert set(threads) == {main}                                 # one thread: all in the caller's
            threads.clear()
            torch.set_num_threads(2)
            meet["barrier"] = threading.Barrier(2, timeout=30)
            two = est.estimate(image, K, bbox)
        finally:
            torch.set_num_threads(n0)
        cand = [x for x in threads if x != main]                          # the merge's PnP runs in the caller's
        assert len(cand) == 4 and len(set(cand)) == 2 and meet["n"] == 2  # four candidates on two worker threads
        assert one.ok and two.ok and one.rotation_deg == two.rotation_deg
        assert np.array_equal(one.R, two.R) and np.array_equal(one.t, two.t) and one.score == two.score
        assert np.array_equal(one.matches["inliers"], two.matches["inliers"])
        assert two.timings["pnp"] > 0

    def test_rotation_hypotheses_pick_the_roll_and_roll_the_pose_back(self, model, template):
        """Four roll hypotheses; the stand-in network matches only in the crop turned by 90 degrees (where a
        marker lands in its top-left corner): that hypothesis wins, and its pose comes back in the query camera."""
        import cv2

        from posematcher.data.geometry import apply_affine, compose_affine, inplane_rotation

        X, R, t, uv, bbox, est, image, Kc, A = _posed_scene(model, template, 3, rotations=(0.0, 90.0, 180.0, 270.0))
        Ar, Rz, Kr = inplane_rotation(Kc, 90.0, (31.5, 31.5))
        Arot = compose_affine(Ar, A)
        corner = apply_affine(cv2.invertAffineTransform(Arot), [[8.0, 8.0]])[0]
        cv2.circle(image, (int(round(corner[0])), int(round(corner[1]))), 12, (255, 255, 255), -1)
        kr = (X @ (Rz @ R).T + Rz @ t) @ Kr.T
        kr = kr[:, :2] / kr[:, 2:]

        class Marked(_Planted):
            def forward(self, data):
                out = super().forward(data)
                if float(data["image"][0, :, 4:12, 4:12].mean()) > 0.5:
                    return out
                return {k: v[:0] for k, v in out.items()}

        est.model = Marked(kr, X)
        res = est.estimate(image, K, bbox)
        assert res.ok and res.rotation_deg == 90.0 and res.timings["hypotheses"] == 4
        assert rotation_angle_deg(res.R, R) < 0.05 and np.abs(res.t - t).max() < 1.0
        assert np.abs(res.matches["kpts2d"] - uv).max() < 0.05        # image pixels of the query, not the turned crop
        assert res.matches["inliers"].all() and res.n_matches == 50
        # one candidate per hypothesis, the one with a pose first; the others have none
        assert [c["rotation_deg"] for c in res.candidates][0] == 90.0 and len(res.candidates) == 4
        assert res.candidates[0]["n_inliers"] == 50 == res.n_inliers and np.array_equal(res.candidates[0]["R"], res.R)
        assert all(c["R"] is None and c["n_inliers"] == 0 for c in res.candidates[1:])

    def test_rotation_candidates_take_the_best_first_passes(self, model, template, monkeypatch):
        """With view retrieval, only the hypotheses whose first pass scores best get the second pass and PnP."""
        est = PoseEstimator(template, model=model, crop_size=64, refine="none", retrieval_views=2,
                            rotations=(0.0, 90.0, 180.0, 270.0), rotation_candidates=2)
        scores = iter([1.0, 5.0, 3.0, 2.0])                               # hypotheses 90 and 180 are the best
        monkeypatch.setattr(est, "view_scores", lambda pred: torch.tensor([next(scores), 0.0, 0.0, 0.0]))
        monkeypatch.setattr(est, "retrieve_points", lambda pred, k, roll=None: torch.arange(template.num_points))
        seen = []
        real = est._network

        def spy(crop, Kc, A, pred1=None, roll=None):
            assert pred1 is not None and roll is None                    # the first pass is not run twice
            seen.append(crop.copy())
            return real(crop, Kc, A, pred1, roll)

        monkeypatch.setattr(est, "_network", spy)
        img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        res = est.estimate(img, K, "image")
        assert len(seen) == 2 and res.timings["hypotheses"] == 4
        assert res.rotation_deg in (90.0, 180.0) and "retrieval_pass1" in res.timings
        # the two crops are the 90 and 180 degree turns of the plain one
        plain = zoom_crop(img, K, None, 64, est.config.crop_pad)[0].astype(int)
        assert np.abs(seen[0].astype(int) - np.rot90(plain, k=-1)).mean() < 3
        assert np.abs(seen[1].astype(int) - np.rot90(plain, k=2)).mean() < 3

    def test_rolled_copies_are_candidates(self, model, monkeypatch):
        """A template with rotated copies: one query pass scores every (view, roll); the candidates are rolls,
        ranked by their k best views' summed score, and each one's second pass gets the points of its own
        roll's best views only."""
        tpl = build_template(plane_views(4), model=model, weights_id="test:tiny", max_points=200, crop_size=64,
                             rotations=(0.0, 120.0, 240.0))
        assert tpl.num_views == 12
        loose = tiny_pose_model(coarse={"threshold": 0.0})
        img = np.random.default_rng(4).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        # view j = source view j // 3 at roll j % 3; roll 2 has the best two views (j = 2, 5), roll 1 the next
        fixed = torch.tensor([0.1, 0.3, 0.9, 0.05, 0.2, 0.8, 0.01, 0.4, 0.03, 0.02, 0.04, 0.7])
        for n_cand, want_rolls in ((1, [2]), (2, [1, 2]), (0, [0, 1, 2])):
            est = PoseEstimator(tpl, model=loose, crop_size=64, refine="none", retrieval_views=2,
                                rotation_candidates=n_cand)
            monkeypatch.setattr(est, "view_scores", lambda pred: fixed.clone())
            calls, sels = [], []
            real, real_ret = est._network, est.retrieve_points

            def spy(crop, Kc, A, pred1=None, roll=None, real=real):
                calls.append(roll)
                return real(crop, Kc, A, pred1, roll)

            def ret(pred, k, roll=None, real_ret=real_ret):
                sels.append(real_ret(pred, k, roll))
                return sels[-1]

            monkeypatch.setattr(est, "_network", spy)
            monkeypatch.setattr(est, "retrieve_points", ret)
            est.estimate(img, K, "image")
            assert calls == want_rolls
            # each roll's candidate score: its two best views' summed score (roll 2: views 2 and 5)
            assert est.roll_scores(fixed, 2) == [(pytest.approx(0.15), 0), (pytest.approx(0.7), 1),
                                                  (pytest.approx(1.7), 2)]
            for roll, sel in zip(calls, sels):
                views = set(tpl.view_idx[sel].tolist())
                top2 = sorted(range(roll, 12, 3), key=lambda j: -float(fixed[j]))[:2]
                assert views == set(top2), (roll, views)
        for roll in (3, -1, True, 1.0):
            with pytest.raises(ValueError, match="roll"):
                est.retrieve_points({}, 2, roll)

    def test_pose_from_matches(self, model, template):
        X, R, t = _object_and_pose(1)
        uv = (X @ R.T + t) @ K.T
        est = PoseEstimator(template, model=model, refine="none")
        res = est.pose_from_matches(uv[:, :2] / uv[:, 2:], X, np.ones(len(X)), K)
        assert res.ok and rotation_angle_deg(res.R, R) < 1e-3 and np.abs(res.t - t).max() < 1e-2
        assert res.R_init is not None and np.allclose(res.R_init, res.R)

    def test_fewer_than_four_matches_is_a_reason(self, model, template):
        X, R, t = _object_and_pose()
        uv = (X[:3] @ R.T + t) @ K.T
        res = PoseEstimator(template, model=model).pose_from_matches(uv[:, :2] / uv[:, 2:], X[:3], np.ones(3), K)
        assert not res.ok and res.R is None and res.t is None and "only 3 matches" in res.reason
        assert res.score == 0.0 and res.n_matches == 3


class TestRealNetwork:
    def test_blank_image_never_raises(self, model, template):
        est = PoseEstimator(template, model=model, crop_size=64)
        for img in (np.zeros((120, 160, 3), np.uint8), np.full((120, 160, 3), 255, np.uint8)):
            res = est.estimate(img, K, None)
            assert isinstance(res, PoseResult)
            assert (res.R is None) == (res.reason is not None) and (res.R is None) == (res.t is None)
            if res.R is not None:
                assert res.R.shape == (3, 3) and res.t.shape == (3,) and np.isfinite(res.t).all()

    def test_batch(self, template):
        """Each query of a batch (dict or tuple, with or without a box) gives what estimate gives it alone."""
        loose = tiny_pose_model(coarse={"threshold": 0.0})   # every mutual nearest neighbour is a match
        est = PoseEstimator(template, model=loose, crop_size=64, refine="none")
        img = np.random.default_rng(2).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        box = [0, 0, 32, 32]
        out = est.estimate_batch([{"image": img, "K": K, "bbox": "image"}, (img, K, box), (img, K, "image")],
                                 progress=False)
        assert len(out) == 3 and all(isinstance(r, PoseResult) for r in out)
        whole, boxed = est.estimate(img, K, "image"), est.estimate(img, K, box)
        assert whole.n_matches > 0 and boxed.n_matches > 0
        for got, want in zip(out, (whole, boxed, whole)):
            assert got.n_matches == want.n_matches
            assert np.array_equal(got.matches["conf"], want.matches["conf"])
            assert np.array_equal(got.matches["kpts2d"], want.matches["kpts2d"])
        assert not np.array_equal(out[1].matches["kpts2d"], out[0].matches["kpts2d"])   # the box was used

    def test_no_match_gives_a_reason(self, template):
        # threshold 1: no dual-softmax confidence reaches it, so there is no match
        strict = tiny_pose_model(coarse={"threshold": 1.0})
        res = PoseEstimator(template, model=strict, crop_size=64).estimate(np.zeros((64, 64, 3), np.uint8), K, "image")
        assert not res.ok and res.n_matches == 0 and "only 0 matches (PnP needs >= 4)" == res.reason

    def test_3d_refinement_runs_after_pnp(self, model, template, monkeypatch):
        """Real network forward + refine, with planted matches and PnP pose: the refiner moves t (not R) and
        R_init / t_init keep the PnP pose."""
        est = PoseEstimator(template, model=model, crop_size=64, refine="3d")
        X, R, t = _object_and_pose()
        from posematcher.pose import estimator as E

        class Wrapped(torch.nn.Module):
            def __init__(self, net):
                super().__init__()
                self.net = net

            def forward(self, data):
                pred = dict(self.net(data))
                n = 20
                pred.update(match_batch=torch.zeros(n, dtype=torch.long), match_idx_o=torch.arange(n),
                            match_conf=torch.linspace(1, 0.5, n), match_kpts2d_c=torch.rand(n, 2) * 64,
                            match_pts3d=torch.from_numpy(X[:n]).float())
                return pred

            def refine(self, *a):
                return self.net.refine(*a)

        est.model = Wrapped(model)
        monkeypatch.setattr(E, "solve_pnp", lambda kp, *a, **k: _fixed(R, t, len(kp)))
        res = est.estimate(np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8), K, "image")
        assert res.ok and res.n_matches == 20
        assert np.allclose(res.R, R) and np.allclose(res.t_init, t) and np.allclose(res.R_init, R)
        assert not np.allclose(res.t, t) and np.isfinite(res.t).all() and res.timings["refine"] > 0
        # a PnP pose whose points all re-project outside the crop: no valid match, the PnP pose is kept
        far = t + np.array([5000.0, 0.0, 0.0])
        monkeypatch.setattr(E, "solve_pnp", lambda kp, *a, **k: _fixed(R, far, len(kp)))
        res = est.estimate(np.zeros((120, 160, 3), np.uint8), K, "image")
        assert res.ok and np.array_equal(res.t, far)


def _fixed(R, t, n):
    from posematcher.pose.pnp import PnPResult

    return PnPResult(R, t, np.ones(n, bool), None)


class TestObjectCache:
    def test_cached_and_uncached_give_the_same_pose(self, model, template, monkeypatch):
        """The template's object side computed once (default) or per query: identical matches and poses,
        through the 3D refinement (a random network has few mutual matches: a fixed pose stands in for PnP)."""
        from posematcher.pose import estimator as E

        R, t = random_rotations(1, 3)[0], np.array([5.0, -3.0, 500.0])
        monkeypatch.setattr(E, "solve_pnp", lambda kp, *a, **k: _fixed(R, t, len(kp)))
        monkeypatch.setattr(E, "MIN_MATCHES", 1)
        rng = np.random.default_rng(0)
        cached = PoseEstimator(template, model=model, crop_size=128)
        plain = PoseEstimator(template, model=model, crop_size=128, cache_object=False)
        assert cached.config.cache_object and not plain.config.cache_object
        for _ in range(2):
            img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
            a, b = cached.estimate(img, K, "image"), plain.estimate(img, K, "image")
            assert a.ok and b.ok and a.n_matches == b.n_matches > 0
            for k in ("kpts2d", "pts3d", "conf", "inliers", "template_idx"):
                assert np.array_equal(a.matches[k], b.matches[k]), k
            assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and not np.array_equal(a.t, t)
        assert cached._cache is not None and plain._cache is None

    def test_cache_follows_the_weights(self, template):
        """Weights changed after the first query: the cache is rebuilt (same result as a fresh estimator)."""
        net = tiny_pose_model()
        est = PoseEstimator(template, model=net, crop_size=64, refine="none")
        img = np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        est.estimate(img, K, "image")
        first = est._cache
        with torch.no_grad():
            net.pe3d.mlp[0].weight.mul_(2.0)
        a = est.estimate(img, K, "image")
        assert est._cache is not first
        b = PoseEstimator(template, model=net, crop_size=64, refine="none", cache_object=False).estimate(img, K, "image")
        assert a.n_matches == b.n_matches and np.array_equal(a.matches["conf"], b.matches["conf"])


class TestPrecision:
    def test_bf16_runs_the_network_under_autocast(self, model, template, monkeypatch):
        """precision="bf16": backbone / linear layers in bf16, the attention and matching kernels get float32,
        the object cache is encoded in bf16; PnP and the 3D refinement still give a finite pose."""
        from posematcher import ops
        from posematcher.pose import estimator as E

        seen = {"backbone": set(), "ops": set()}
        real_bb = model.backbone.forward

        def bb(x):
            out = real_bb(x)
            seen["backbone"] |= {o.dtype for o in out}
            return out

        def spy(fn):
            def f(*args, **kw):
                seen["ops"] |= {a.dtype for a in args if isinstance(a, torch.Tensor) and a.is_floating_point()}
                return fn(*args, **kw)
            return f

        monkeypatch.setattr(model.backbone, "forward", bb)
        for name in ("linear_attention", "io_attention", "dual_softmax_match"):
            monkeypatch.setattr(ops, name, spy(getattr(ops, name)))
        R, t = random_rotations(1, 3)[0], np.array([5.0, -3.0, 500.0])
        monkeypatch.setattr(E, "solve_pnp", lambda kp, *a, **k: _fixed(R, t, len(kp)))
        monkeypatch.setattr(E, "MIN_MATCHES", 1)
        img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
        calls = count_core_calls(monkeypatch) if ops.HAS_CORE else None
        res = PoseEstimator(template, model=model, crop_size=128, precision="bf16").estimate(img, K, "image")
        assert seen["backbone"] == {torch.bfloat16} and seen["ops"] == {torch.float32}
        if calls is not None:       # the float32 inputs reached the C++ kernels, not a torch fallback
            assert calls["dual_softmax_match"] == len(model.layers) and calls["io_attention_fwd"] > 0, dict(calls)
        assert res.ok and res.n_matches > 0 and np.isfinite(res.t).all() and not np.array_equal(res.t, t)
        assert np.isfinite(res.matches["conf"]).all()
        seen["backbone"].clear()
        est = PoseEstimator(template, model=model, crop_size=128)
        est.estimate(img, K, "image")
        assert seen["backbone"] == {torch.float32} and est._cache["x_o"].dtype == torch.float32

    def test_bf16_cache_dtype(self, model, template):
        est = PoseEstimator(template, model=model, crop_size=64, precision="bf16")
        est.estimate(np.zeros((64, 64, 3), np.uint8), K, "image")
        assert est._cache["x_o"].dtype == torch.bfloat16 and est._cache["layer0"]["q"].dtype == torch.float32


class TestRetrieval:
    """retrieval_views = k: the second pass matches against the points of the k best-scoring views only."""

    def test_view_scores_sum_the_kept_points(self, model, template):
        est = PoseEstimator(template, model=model, crop_size=64)
        x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
        with torch.inference_mode():
            pred = model({"image": x, **template.to_batch()})
        s = est.view_scores(pred)
        assert s.shape == (template.num_views,) and (s >= 0).all()
        assert torch.allclose(s.sum(), (pred["obj_score"][0] * pred["kept_mask"][0]).sum().float(), rtol=1e-5)
        v = template.view_idx[pred["kept_idx"][0]]
        assert torch.allclose(s[2], pred["obj_score"][0][v == 2].sum().float(), rtol=1e-5)
        sel = est.retrieve_points(pred, 2)
        top = set(torch.topk(s, 2).indices.tolist())
        assert set(template.view_idx[sel].tolist()) == top
        assert len(sel) == int(torch.isin(template.view_idx, torch.tensor(sorted(top))).sum())
        assert (sel[1:] > sel[:-1]).all()

    def test_second_pass_on_the_retrieved_views(self, template, monkeypatch):
        loose = tiny_pose_model(coarse={"threshold": 0.0})   # every mutual nearest neighbour is a match
        est = PoseEstimator(template, model=loose, crop_size=64, retrieval_views=2, refine="none")
        picked = {}
        orig = est.retrieve_points

        def spy(pred, k, roll=None):
            picked["sel"] = orig(pred, k, roll)
            picked["M"] = pred["obj_pts3d"].shape[1]
            return picked["sel"]

        monkeypatch.setattr(est, "retrieve_points", spy)
        img = (np.random.default_rng(1).random((64, 64, 3)) * 255).astype(np.uint8)
        res = est.estimate(img, K, "image")
        assert picked["M"] == template.num_points and "retrieval_pass1" in res.timings
        views = set(template.view_idx[picked["sel"]].tolist())
        assert len(views) == 2 and res.n_matches > 0
        tidx = res.matches["template_idx"]
        assert set(template.view_idx[torch.from_numpy(tidx)].tolist()) <= views
        # matched 3D points are the template's points at those (original) indices
        assert np.allclose(res.matches["pts3d"], template.pts3d[torch.from_numpy(tidx)].double().numpy(), atol=1e-4)
        # k >= the number of views: one pass over the whole template, as retrieval_views = 0
        full = PoseEstimator(template, model=loose, crop_size=64, retrieval_views=template.num_views, refine="none")
        r0 = PoseEstimator(template, model=loose, crop_size=64, refine="none").estimate(img, K, "image")
        r1 = full.estimate(img, K, "image")
        assert "retrieval_pass1" not in r1.timings and r1.n_matches == r0.n_matches

    def test_first_pass_on_a_strided_subset(self, template, monkeypatch):
        """first_pass_points = n: pass 1 runs on n template points strided over every view (with its own
        object cache), its view scores map back to the template's views, and pass 2 gets the full points of
        the retrieved views."""
        loose = tiny_pose_model(coarse={"threshold": 0.0})
        M = template.num_points
        est = PoseEstimator(template, model=loose, crop_size=64, retrieval_views=2, refine="none",
                            first_pass_points=M // 2)
        sizes, feats, picked = [], [], {}
        real_fwd = loose.forward

        def fwd(data):
            sizes.append(data["obj_pts3d"].shape[1])
            feats.append(data.get("image_feats"))
            return real_fwd(data)

        monkeypatch.setattr(loose, "forward", fwd)
        orig = est.retrieve_points

        def spy(pred, k, roll=None):
            picked["pred"], picked["sel"] = pred, orig(pred, k, roll)
            return picked["sel"]

        monkeypatch.setattr(est, "retrieve_points", spy)
        img = (np.random.default_rng(1).random((64, 64, 3)) * 255).astype(np.uint8)
        res = est.estimate(img, K, "image")
        idx = picked["pred"]["point_idx"]
        assert sizes[0] == len(idx) == M // 2 and (idx[1:] > idx[:-1]).all()
        # every view keeps its share of the subset
        per_view = torch.bincount(template.view_idx[idx], minlength=template.num_views)
        full = torch.bincount(template.view_idx, minlength=template.num_views)
        assert (per_view - full / 2).abs().max() <= 1
        # the scores of the subset's kept points land on their own views
        pred = picked["pred"]
        s = est.view_scores(pred)
        v = template.view_idx[idx[pred["kept_idx"][0]]]
        w = pred["obj_score"][0].float() * pred["kept_mask"][0].float()
        for j in range(template.num_views):
            assert torch.allclose(s[j], w[v == j].sum(), rtol=1e-5, atol=1e-6)
        # pass 2: every point of the two retrieved views
        views = set(template.view_idx[picked["sel"]].tolist())
        assert len(views) == 2 and sizes[1] == int(torch.isin(template.view_idx, torch.tensor(sorted(views))).sum())
        assert res.n_matches > 0 and set(template.view_idx[torch.from_numpy(res.matches["template_idx"])].tolist()) <= views
        # pass 2 reused pass 1's backbone features (the same tensors): one backbone run for the crop
        assert feats[0] is None and feats[1] is not None
        assert all(a is b for a, b in zip(feats[1], picked["pred"]["backbone_feats"]))
        # the subset's cache gives what the uncached forward gives
        nocache = PoseEstimator(template, model=loose, crop_size=64, retrieval_views=2, refine="none",
                                first_pass_points=M // 2, cache_object=False)
        assert est._sub[2] and not nocache._first_pass_subset()[2]
        a, b = est._first_pass(img), nocache._first_pass(img)
        assert torch.equal(a["kept_idx"], b["kept_idx"]) and torch.allclose(a["obj_score"], b["obj_score"], atol=1e-5)

    def test_subcell_keypoints(self, template, monkeypatch):
        """subcell_temperature = T: PnP gets coarse_expectation's keypoints over the forward's last-layer features
        (the same as calling it directly), within a cell of the cell centres."""
        from posematcher.model import coarse_expectation

        loose = tiny_pose_model(coarse={"threshold": 0.0})
        img = (np.random.default_rng(3).random((64, 64, 3)) * 255).astype(np.uint8)
        est = PoseEstimator(template, model=loose, crop_size=64, refine="none", subcell_temperature=0.1)
        seen, got = {}, {}
        real_fwd, real_pose = loose.forward, est._pose

        def fwd(data):
            seen["pred"] = real_fwd(data)
            return seen["pred"]

        def spy(kp, *a, **k):
            got["kp"] = kp
            return real_pose(kp, *a, **k)

        monkeypatch.setattr(loose, "forward", fwd)
        monkeypatch.setattr(est, "_pose", spy)
        est.estimate(img, K, "image")
        p = seen["pred"]
        want = coarse_expectation(p["feat_c_i"][0], p["hw_c"], 8, p["match_idx_i"],
                                  p["feat_c_o"][p["match_batch"], p["match_idx_kept"]], 0.1)
        c = p["match_kpts2d_c"].double().numpy()
        assert len(c) > 0 and np.allclose(got["kp"], want.double().numpy(), atol=1e-6)
        assert np.abs(got["kp"] - c).max() <= 8.0 + 1e-6 and np.abs(got["kp"] - c).max() > 0

    def test_correlation_refinement_moves_the_keypoints(self, template, monkeypatch):
        """corr_window = w: PnP gets the coarse keypoints moved by correlation_refine on the forward's fine map
        and the matched points' fine features (the same keypoints as calling it directly), inside the window."""
        from posematcher.model import correlation_refine

        loose = tiny_pose_model(coarse={"threshold": 0.0})
        img = (np.random.default_rng(2).random((64, 64, 3)) * 255).astype(np.uint8)
        base = PoseEstimator(template, model=loose, crop_size=64, refine="none")
        est = PoseEstimator(template, model=loose, crop_size=64, refine="none", corr_window=5,
                            corr_temperature=0.05)
        seen = {}
        real_fwd = loose.forward

        def fwd(data):
            seen["pred"] = real_fwd(data)
            return seen["pred"]

        monkeypatch.setattr(loose, "forward", fwd)
        got = {}
        real_pose = est._pose

        def spy(kp, *a, **k):
            got["kp"] = kp
            return real_pose(kp, *a, **k)

        monkeypatch.setattr(est, "_pose", spy)
        est.estimate(img, K, "image")
        p = seen["pred"]
        want, _ = correlation_refine(p["feat_f"], p["image_size"], p["match_kpts2d_c"],
                                     p["obj_feat_f"][p["match_batch"], p["match_idx_o"]], 5, 1.0, 0.05)
        c = p["match_kpts2d_c"].double().numpy()
        assert len(c) > 0 and np.allclose(got["kp"], want.double().numpy(), atol=1e-6)
        assert np.abs(got["kp"] - c).max() <= 2.0 + 1e-6 and np.abs(got["kp"] - c).max() > 0
        # off (the default): PnP on the cell centres
        monkeypatch.setattr(base, "_pose", spy)
        base.estimate(img, K, "image")
        assert np.array_equal(got["kp"], seen["pred"]["match_kpts2d_c"].double().numpy())

    def test_first_pass_stops_early(self, template, monkeypatch):
        """first_pass_layers = k: pass 1 stops after k IO-Layers (the views ranked by that layer's pruning score over
        the whole template), pass 2 runs the whole network; without retrieval it does nothing."""
        loose = tiny_pose_model(coarse={"threshold": 0.0})
        est = PoseEstimator(template, model=loose, crop_size=64, retrieval_views=2, refine="none",
                            first_pass_layers=1)
        calls = []
        real_fwd = loose.forward

        def fwd(data, **kw):
            calls.append((data["obj_pts3d"].shape[1], kw.get("layers")))
            out = real_fwd(data, **kw)
            feats.append((data.get("image_feats"), out.get("backbone_feats")))
            return out

        feats = []

        monkeypatch.setattr(loose, "forward", fwd)
        img = (np.random.default_rng(1).random((64, 64, 3)) * 255).astype(np.uint8)
        est.estimate(img, K, "image")
        M = template.num_points
        assert calls[0] == (M, 1) and calls[1][1] is None and calls[1][0] < M
        assert all(a is b for a, b in zip(feats[1][0], feats[0][1]))       # pass 2 reuses pass 1's backbone output
        pred = est._first_pass(img)
        assert pred["obj_score"].shape == (1, M) and "match_idx_o" not in pred
        v = est.view_scores(pred)
        assert torch.allclose(v, torch.zeros(template.num_views).index_add_(0, template.view_idx, pred["obj_score"][0]))
        calls.clear()
        PoseEstimator(template, model=loose, crop_size=64, refine="none", first_pass_layers=1).estimate(img, K, "image")
        assert calls == [(M, None)]
        with pytest.raises(ValueError, match="first_pass_layers"):
            PoseEstimator(template, model=loose, crop_size=64, first_pass_layers=-1)
        with pytest.raises(ValueError, match="first_pass_layers: expected 0 .* fewer than the network's 3"):
            PoseEstimator(template, model=loose, crop_size=64, first_pass_layers=3)

    @pytest.mark.parametrize("kw", [{"retrieval_views": 0}, {"first_pass_points": 10 ** 6}, {"first_pass_points": 0}])
    def test_first_pass_points_off(self, template, kw):
        """Without retrieval, with 0 or with more points than the template: the first pass is the whole template."""
        est = PoseEstimator(template, model=tiny_pose_model(), crop_size=64, refine="none",
                            **{"retrieval_views": 2, "first_pass_points": 50, **kw})
        assert est._first_pass_subset() is None
        img = np.zeros((64, 64, 3), np.uint8)
        assert "point_idx" not in est._first_pass(img)


class TestInputs:
    @pytest.mark.parametrize("image", [np.zeros((120, 160, 4), np.uint8), np.zeros((4, 4, 3), np.uint8),
                                       np.zeros((2, 120, 160, 3), np.uint8), np.zeros((120, 160, 3), np.int32)])
    def test_bad_image(self, model, template, image):
        with pytest.raises((ValueError, TypeError), match="image"):
            PoseEstimator(template, model=model).estimate(image, K, "image")

    @pytest.mark.parametrize("bbox", [[0, 0, 0, 10], [1, 2, 3], [0, 0, -5, 5], "box"])
    def test_bad_bbox(self, model, template, bbox):
        with pytest.raises((ValueError, TypeError), match="bbox"):
            PoseEstimator(template, model=model).estimate(np.zeros((64, 64, 3), np.uint8), K, bbox)

    def test_bad_K(self, model, template):
        with pytest.raises(ValueError, match="K"):
            PoseEstimator(template, model=model).estimate(np.zeros((64, 64, 3), np.uint8), np.eye(2))

    def test_accepts_float_and_tensor_images(self, template):
        """uint8 HWC, float HWC in [0, 1] and a float [3, H, W] tensor of the same picture: the same matches."""
        loose = tiny_pose_model(coarse={"threshold": 0.0})
        est = PoseEstimator(template, model=loose, crop_size=64, refine="none")
        u8 = np.random.default_rng(3).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        f = u8.astype(np.float32) / 255.0
        a = est.estimate(u8, K, "image")
        b = est.estimate(f, K, "image")
        c = est.estimate(torch.from_numpy(f).permute(2, 0, 1), K, "image")
        assert a.n_matches > 0
        for r in (b, c):
            assert r.n_matches == a.n_matches and np.array_equal(r.matches["conf"], a.matches["conf"])

    @pytest.mark.parametrize("kw", [{"crop_size": 30}, {"reproj_px": 0}, {"refine": "4d"}, {"ransac_iters": 0},
                                    {"precision": "fp16"}, {"retrieval_views": -1}, {"retrieval_views": True},
                                    {"retrieval_views": 1.5}, {"rotations": ()}, {"rotations": (0.0, float("nan"))},
                                    {"rotations": 90.0}, {"rotations": ("a",)}, {"first_pass_points": -1},
                                    {"first_pass_points": 2.5}, {"first_pass_points": True}, {"corr_window": 4},
                                    {"corr_window": 1}, {"corr_window": -3}, {"corr_window": 5.0},
                                    {"corr_window": 5, "refine": "2d"}, {"corr_temperature": 0.0},
                                    {"corr_temperature": "0.1"}, {"subcell_temperature": -0.1},
                                    {"subcell_temperature": True}, {"robust_px": -1.0}, {"merge_deg": -1.0},
                                    {"merge_trans": True}, {"merge_deg": float("inf")}, {"robust_px": "4"},
                                    {"depth_calibration": 0.0}, {"depth_calibration": -1.0},
                                    {"depth_calibration": float("nan")},
                                    {"depth_calibration": True}, {"depth_calibration": "0.99"}])
    def test_bad_config(self, kw):
        with pytest.raises(ValueError):
            EstimatorConfig(**kw)

    def test_2d_refinement_needs_the_fine_matcher(self, template):
        no_fine = tiny_pose_model(fine={"enabled": False})
        with pytest.raises(ValueError, match="fine matcher"):
            PoseEstimator(template, model=no_fine, refine="2d")
        assert PoseEstimator(template, model=tiny_pose_model(), refine="2d").config.refine == "2d"

    def test_backbone_must_match_the_template(self, template):
        other = tiny_pose_model(backbone={"block_dims": (8, 16, 24)})
        with pytest.raises(ValueError, match="backbone"):
            PoseEstimator(template, model=other)


class TestWeights:
    def test_random_initialisation_is_seeded(self):
        a, ida = W.load_model("random", config=tiny_model_config())
        b, idb = W.load_model("random", config=tiny_model_config())
        assert ida == idb == "random:tiny:0"
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
        state = torch.random.get_rng_state()
        W.load_model("random", config=tiny_model_config(), seed=3)
        assert torch.equal(state, torch.random.get_rng_state())        # the global RNG is untouched

    def test_default_path_absent_gives_a_notice(self, monkeypatch, tmp_path):
        monkeypatch.setattr(W, "DEFAULT_WEIGHTS", tmp_path / "none.safetensors")
        with pytest.warns(UserWarning, match="no trained weights"):
            assert W.resolve_weights(None) is None
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert W.resolve_weights("random") is None

    def test_default_path_present_is_loaded(self, monkeypatch, tmp_path, model):
        p = tmp_path / "cpu_small.safetensors"
        model.save_weights(p)
        monkeypatch.setattr(W, "DEFAULT_WEIGHTS", p)
        m, wid = W.load_model(None)
        assert wid.startswith("sha256:") and m.config == model.config
        assert all(torch.equal(x, y) for x, y in zip(m.state_dict().values(), model.state_dict().values()))

    def test_weights_file_and_template_must_agree(self, tmp_path, model):
        p = tmp_path / "w.safetensors"
        model.save_weights(p)
        tpl = build_template(plane_views(2), weights=p, max_points=50, crop_size=64)
        assert tpl.weights_id == W.weights_id(p)
        est = PoseEstimator(tpl, weights=p, crop_size=64)           # same weights: fine
        assert all(torch.equal(x, y) for x, y in zip(est.model.state_dict().values(), model.state_dict().values()))
        with pytest.raises(ValueError, match="rebuild the template"):
            PoseEstimator(tpl, weights="random")
        # inference-only changes load into the same weights; architecture changes need other weights
        est = PoseEstimator(tpl, weights=p, overrides={"transformer": {"prune_keep": (0.3, 0.3)}})
        assert est.model.config.transformer.prune_keep == (0.3, 0.3)
        with pytest.raises(ValueError, match="trained that way"):
            PoseEstimator(tpl, weights=p, overrides={"backbone": {"grayscale": True}})

    def test_weights_id_names_the_tensors_not_the_metadata(self, tmp_path, model):
        """Recording other inference settings (a new file, other metadata, other bytes) keeps the id, so the
        templates stay valid; any change of a tensor changes it; a file that is not safetensors is a ValueError."""
        p = tmp_path / "w.safetensors"
        model.save_weights(p)
        q = W.record_inference_settings(p, tmp_path / "w2.safetensors",
                                        {"retrieval_views": 3, "depth_calibration": 0.995}, match_threshold=0.3)
        assert p.read_bytes() != q.read_bytes() and W.weights_id(q) == W.weights_id(p)
        tpl = build_template(plane_views(2), weights=p, max_points=50, crop_size=64)
        est = PoseEstimator(tpl, weights=q, crop_size=64)
        assert est.config.retrieval_views == 3 and est.model.config.coarse.threshold == 0.3
        assert est.config.depth_calibration == 0.995
        assert PoseEstimator(tpl, weights=p, crop_size=64).config.depth_calibration == 1
        other = tiny_pose_model()
        with torch.no_grad():
            next(other.parameters()).add_(1e-3)
        other.save_weights(tmp_path / "w3.safetensors")
        assert W.weights_id(tmp_path / "w3.safetensors") != W.weights_id(p)
        (tmp_path / "bad.safetensors").write_bytes(b"\xff" * 16)
        with pytest.raises(ValueError, match="not a readable safetensors"):
            W.weights_id(tmp_path / "bad.safetensors")

    @pytest.mark.parametrize("weights,match", [("missing.safetensors", "no such file"), (3, "expected None")])
    def test_bad_weights(self, weights, match):
        with pytest.raises((ValueError, TypeError), match=match):
            W.resolve_weights(weights)

    def test_overrides_are_validated(self):
        cfg = tiny_model_config()
        with pytest.raises(ValueError, match="unknown config part"):
            W.apply_overrides(cfg, {"nope": {}})
        with pytest.raises(ValueError, match="unknown fields"):
            W.apply_overrides(cfg, {"coarse": {"nope": 1}})
        new = W.apply_overrides(cfg, {"coarse": {"threshold": 0.5}})
        assert new.coarse.threshold == 0.5 and cfg.coarse.threshold == 0.0 and dataclasses.is_dataclass(new)

    def test_template_path_is_accepted(self, tmp_path, model, template):
        p = template.save(tmp_path / "t.safetensors")
        assert PoseEstimator(p, model=model).template.num_points == template.num_points
        with pytest.raises(TypeError, match="template"):
            PoseEstimator(42, model=model)
        assert isinstance(Template.load(p), Template)


def rotation_matrix_z(deg: float) -> np.ndarray:
    c, s_ = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


class TestCandidateMerge:
    """merge_deg / merge_trans: the two best candidates' inliers pooled into one PnP when their poses agree."""

    @staticmethod
    def _result(R, t, n, seed, noise=0.3, t_pose=None):
        """A candidate with n matches drawn at pose (R, t) (noise px) whose own PnP pose has ``t_pose`` (or t)."""
        rng = np.random.default_rng(seed)
        X = rng.uniform(-80, 80, (n, 3))
        uv = (X @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:] + rng.normal(0, noise, (n, 2))
        m = {"kpts2d": uv, "pts3d": X, "conf": np.ones(n), "inliers": np.ones(n, bool),
             "template_idx": np.arange(n) + 1000 * seed}
        tp = t if t_pose is None else np.asarray(t_pose, float)
        return PoseResult(R, tp, 1.0, n, m, {}, None, R, tp)

    def test_agreeing_candidates_are_pooled(self, template, model):
        est = PoseEstimator(template, model=model, refine="none")
        R, t = np.eye(3), np.array([5.0, -3.0, 600.0])
        a = self._result(R, t, 20, 1, t_pose=t + [0, 0, 12.0])   # the best one (more inliers), its depth off
        b = self._result(R, t, 15, 2, t_pose=t + [0, 0, 9.0])
        m = est._merge(a, b, K, 1.0)
        assert m.ok and m.n_matches == 35 and len(m.matches["kpts2d"]) == 35
        assert set(m.matches["template_idx"]) == set(a.matches["template_idx"]) | set(b.matches["template_idx"])
        assert m.R_init is m.R and m.t_init is m.t
        # the pooled PnP recovers the pose the matches were drawn from, not best's 12-mm-deep one
        assert np.linalg.norm(m.t - t) < 0.5 * np.linalg.norm(a.t - t)
        assert 0 < m.score <= 1 and m.score == m.matches["inliers"].sum() / 35

    def test_thresholds_in_image_pixels(self, template, model, monkeypatch):
        """The pooled matches are in image pixels: the crop thresholds are divided by the crop's scale."""
        import posematcher.pose.estimator as E

        est = PoseEstimator(template, model=model, refine="none", reproj_px=8.0, robust_px=4.0)
        R, t = np.eye(3), np.array([5.0, -3.0, 600.0])
        seen = {}
        real = E.solve_pnp

        def spy(kp, X, K_, reproj, *a, **k):
            seen.update(reproj=reproj, robust=k["robust_px"], K=K_)
            return real(kp, X, K_, reproj, *a, **k)

        monkeypatch.setattr(E, "solve_pnp", spy)
        est._merge(self._result(R, t, 20, 1), self._result(R, t, 15, 2), K, 2.5)
        assert seen["reproj"] == pytest.approx(8.0 / 2.5) and seen["robust"] == pytest.approx(4.0 / 2.5)
        assert seen["K"] is K

    def test_disagreeing_candidates_keep_the_best(self, template, model):
        est = PoseEstimator(template, model=model, refine="none")
        R, t = np.eye(3), np.array([5.0, -3.0, 600.0])
        a = self._result(R, t, 20, 1)
        far = self._result(rotation_matrix_z(30.0) @ R, t, 15, 2)
        assert est._merge(a, far, K, 1.0) is a
        deep = self._result(R, t * 1.3, 15, 3)
        assert est._merge(a, deep, K, 1.0) is a
        none = PoseResult(None, None, 0.0, 0, {}, {}, "no match")
        assert est._merge(a, none, K, 1.0) is a

    def test_off(self, template, model, monkeypatch):
        """merge_deg = 0: estimate returns the best candidate itself (no merge is tried)."""
        est = PoseEstimator(template, model=model, refine="none", merge_deg=0.0, rotations=(0.0, 90.0))
        monkeypatch.setattr(est, "_merge", lambda *a, **k: pytest.fail("merge with merge_deg=0"))
        img = (np.random.default_rng(4).random((96, 96, 3)) * 255).astype(np.uint8)
        est.estimate(img, K, "image")
        on = PoseEstimator(template, model=model, refine="none", rotations=(0.0, 90.0))   # the default: on
        calls = []
        real = on._merge
        monkeypatch.setattr(on, "_merge", lambda *a, **k: calls.append(a) or real(*a, **k))
        on.estimate(img, K, "image")
        assert len(calls) == 1


class TestRollRefine:
    """``roll_refine``: the residual roll of the best pose against its reference view taken out by one more
    second pass on the rolled crop."""

    def test_residual_roll_of_pure_rolls_and_tilted_views(self):
        from posematcher.data.geometry import rot_z
        from posematcher.data.geometry import residual_roll_deg

        R = random_rotations(1, 7)[0]
        for deg in (-170.0, -22.5, 0.0, 7.5, 90.0, 179.0):
            assert residual_roll_deg(rot_z(deg) @ R, R) == pytest.approx(deg, abs=1e-9)
        # a reference view 10 degrees out of plane from the query: the roll is still found to about a degree
        tilt = cv2_rodrigues([np.radians(10.0), 0.0, 0.0])
        assert residual_roll_deg(rot_z(30.0) @ tilt @ R, R) == pytest.approx(30.0, abs=1.0)

    def _scene(self, model, **config):
        tpl = build_template(plane_views(4), model=model, weights_id="test:tiny", max_points=200, crop_size=64,
                             rotations=(0.0, 120.0, 240.0))
        X, R, t = _object_and_pose(2)
        uv = (X @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        x0, y0 = uv.min(0)
        bbox = [x0, y0, *(uv.max(0) - uv.min(0))]
        est = PoseEstimator(tpl, model=tiny_pose_model(coarse={"threshold": 0.0}), crop_size=64, refine="none",
                            retrieval_views=2, rotation_candidates=1, merge_deg=0.0, **config)
        return tpl, X, R, t, uv, bbox, est

    def _fake_network(self, est, X, uv, monkeypatch):
        """The network replaced: the object's true projections in the crop it is given (``A``), half of them
        moved 30 px off on the first call; records each call's (A, roll, sel)."""
        from posematcher.data.geometry import apply_affine

        calls = []

        def net(crop, Kc, A, pred1=None, roll=None, sel=None):
            kp = apply_affine(np.asarray(A, np.float64), uv)
            if not calls:
                kp = kp.copy()
                kp[::2] += 30.0
            calls.append((np.asarray(A, np.float64), roll, None if sel is None else sel.clone()))
            n = len(kp)
            return kp, X.astype(np.float64), np.ones(n), Kc, A, np.arange(n), {}, None

        fixed = torch.tensor([0.1, 0.3, 0.9, 0.05, 0.2, 0.8, 0.01, 0.4, 0.03, 0.02, 0.04, 0.7])
        monkeypatch.setattr(est, "view_scores", lambda pred: fixed.clone())
        monkeypatch.setattr(est, "_network", net)
        return calls

    def test_second_pass_on_the_crop_rolled_by_the_residual(self, model, monkeypatch):
        from posematcher.data.geometry import residual_roll_deg

        tpl, X, R, t, uv, bbox, est = self._scene(model, roll_refine=(0.0,))
        calls = self._fake_network(est, X, uv, monkeypatch)
        first = {}
        real_pose = est._pose

        def pose(*a):
            res = real_pose(*a)
            first.setdefault("res", res)
            return res

        monkeypatch.setattr(est, "_pose", pose)
        image = np.zeros((240, 320, 3), np.uint8)
        res = est.estimate(image, K, bbox)
        assert len(calls) == 2                                  # the candidate, then the rolled crop
        (A0, roll0, _), (A1, roll1, sel1) = calls
        assert roll0 == roll1 == 2                              # roll 2 has the best views (2 and 5)
        # the same views as the candidate's second pass
        assert set(tpl.view_idx[sel1].tolist()) == {2, 5}
        # rolled by the residual between the candidate's pose (rolled back to the query camera) and view 2
        R0 = first["res"].R                                     # in the unrolled crop's camera = the query's
        want = residual_roll_deg(tpl.view_R[2].double().numpy(), R0)
        assert abs(want) > 1.0
        turn = A1[:, :2] @ np.linalg.inv(A0[:, :2])
        assert np.degrees(np.arctan2(turn[1, 0], turn[0, 0])) == pytest.approx(want, abs=1e-6)
        # the exact matches of the rolled crop win, and their pose is rolled back to the query camera
        assert res.ok and res.rotation_deg == pytest.approx(want)
        assert rotation_angle_deg(res.R, R) < 0.5 and np.linalg.norm(res.t - t) < 0.01 * np.linalg.norm(t)
        assert res.n_inliers == len(X) and len(res.candidates) == 2
        assert res.candidates[1]["n_inliers"] < len(X)
        assert "roll_refine" in res.timings

    def test_off_runs_one_second_pass(self, model, monkeypatch):
        _, X, R, t, uv, bbox, est = self._scene(model)
        assert est.config.roll_refine == ()
        calls = self._fake_network(est, X, uv, monkeypatch)
        res = est.estimate(np.zeros((240, 320, 3), np.uint8), K, bbox)
        assert len(calls) == 1 and len(res.candidates) == 1 and "roll_refine" not in res.timings

    def test_offsets_give_one_rolled_crop_each(self, model, monkeypatch):
        from posematcher.data.geometry import residual_roll_deg

        tpl, X, R, t, uv, bbox, est = self._scene(model, roll_refine=(0.0, 7.5))
        calls = self._fake_network(est, X, uv, monkeypatch)
        res = est.estimate(np.zeros((240, 320, 3), np.uint8), K, bbox)
        assert len(calls) == 3 and len(res.candidates) == 3
        A0 = calls[0][0]
        turns = [np.degrees(np.arctan2(*(a[:, :2] @ np.linalg.inv(A0[:, :2]))[[1, 0], 0])) for a, _, _ in calls[1:]]
        assert turns[1] - turns[0] == pytest.approx(7.5, abs=1e-6)
        assert sorted(c["rotation_deg"] for c in res.candidates)[1:] == pytest.approx(sorted(turns))

    @pytest.mark.parametrize("value", [1.0, ("a",), (float("nan"),)])
    def test_bad_value(self, value):
        with pytest.raises((TypeError, ValueError), match="roll_refine"):
            EstimatorConfig(roll_refine=value)


def cv2_rodrigues(rvec):
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
