"""Views, the three-view sampler, its ground truth, augmentations and the Dataset (on a tiny rendered cache)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from posematcher.data.geometry import (apply_affine, crop_K, look_at, pairwise_rotation_angles_deg, project,
                                       random_rotation, rotation_angle_deg)
from posematcher.data.render import Renderer
from posematcher.data.three_view import (ThreeViewConfig, ThreeViewDataset, coarse_cell_centres, crop_view,
                                         dzi_box, fibonacci_views, photometric, refinement_targets,
                                         sample_extra, sample_negative, sample_positive,
                                         sample_template_points)

CFG = ThreeViewConfig(query_size=(96, 96), template_size=(64, 64), points_per_template=384, min_px=64)


class TestViews:
    def test_fibonacci_views_look_at_the_object(self):
        R, t = fibonacci_views(50, inplane_deg=(0.0, 90.0), distances=(400.0, 800.0))
        assert R.shape == (200, 3, 3) and t.shape == (200, 3)
        assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1.0)
        K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        uv, z = project(np.zeros((1, 3)), R[0], t[0], K)
        assert np.allclose(uv, [[320, 240]]) and z[0] == pytest.approx(400.0)
        # in-plane copies of a view differ by exactly the roll
        assert rotation_angle_deg(R[0], R[50]) == pytest.approx(90.0, abs=1e-6)

    def test_positive_angles_in_range(self):
        R, _ = fibonacci_views(250)
        A = pairwise_rotation_angles_deg(R, R)
        rng = np.random.default_rng(0)
        for q in range(0, 250, 7):
            for _ in range(5):
                p = sample_positive(A[q], rng, 5.0, 25.0, exclude=q)
                assert p != q and 5.0 <= A[q, p] <= 25.0

    def test_positive_fallback_and_negative(self):
        a = np.array([0.0, 40.0, 31.0, 170.0, 90.0, 100.0, 150.0, 160.0, 120.0])
        rng = np.random.default_rng(0)
        assert sample_positive(a, rng, 5, 25, exclude=0) == 2           # none in range: the closest to it
        far = {sample_negative(a, rng, k=5, exclude=0) for _ in range(200)}
        assert far == {3, 5, 6, 7, 8}                                   # uniform among the 5 farthest
        with pytest.raises(ValueError, match="T\\+"):
            sample_positive(np.zeros(1), rng, exclude=0)


    def test_extra_views_near_the_query(self):
        a = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 170.0, 12.0])
        rng = np.random.default_rng(0)
        seen = set()
        for _ in range(200):
            e = sample_extra(a, rng, 3, 45.0, exclude=(0, 1, 7))
            assert len(e) == len(set(e)) == 3
            assert not {0, 1, 7} & set(e) and all(a[i] <= 45.0 for i in e)
            seen |= set(e)
        assert seen == {2, 3, 4, 8}                                      # uniform among those within 45 degrees
        # too few within: the nearest others fill up; never more than the views there are
        assert set(sample_extra(a, rng, 2, 11.0, exclude=(0,))) == {1, 8}
        assert set(sample_extra(a, rng, 2, 5.0, exclude=(0,))) == {1, 8}
        assert sorted(sample_extra(a, rng, 20, 45.0, exclude=(0,))) == list(range(1, 9))
        for bad in (dict(n=-1), dict(n=1.5), dict(max_deg=0.0), dict(max_deg=float("nan"))):
            with pytest.raises(ValueError, match=next(iter(bad))):
                sample_extra(a, rng, **{"n": 2, "max_deg": 45.0, **bad})


class TestBackProjection:
    def test_round_trip_within_half_a_pixel(self, gl, cube):
        K = np.array([[200.0, 0, 63.7], [0, 210.0, 64.2], [0, 0, 1]])
        R = random_rotation(np.random.default_rng(3))
        t = np.array([5.0, -3.0, 400.0])
        out = Renderer(128, 128).render(cube, K, R, t)
        uv, pts = sample_template_points(out.mask, out.depth, K, R, t, 500, np.random.default_rng(0))
        assert len(uv) == 500 and (uv == np.round(uv)).all() and out.mask[uv[:, 1].astype(int), uv[:, 0].astype(int)].all()
        assert np.abs(np.abs(pts).max(1) - 50.0).max() < 0.05             # on the cube's surface
        back, _ = project(pts, R, t, K)
        assert np.abs(back - uv).max() < 0.5
        few, _ = sample_template_points(out.mask, out.depth, K, R, t, 10 ** 6, np.random.default_rng(0))
        assert len(few) == int(out.mask.sum())                          # fewer pixels than M: all of them


class TestAugmentations:
    def test_crop_updates_K(self):
        rng = np.random.default_rng(1)
        K = np.array([[572.4, 0, 325.3], [0, 572.4, 242.0], [0, 0, 1]])
        box = dzi_box((200.0, 150.0, 80.0, 60.0), (96, 128), rng)
        img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        crop, Kc, A = crop_view(img, K, box, (96, 128))
        assert crop.shape == (96, 128, 3)
        pts = rng.normal(size=(50, 3)) * 30
        R, t = look_at(np.array([0.3, 0.2, 1.0]), 700.0)
        uv, _ = project(pts, R, t, K)
        uvc, _ = project(pts, R, t, Kc)
        assert np.abs(apply_affine(A, uv) - uvc).max() < 1e-9 and np.allclose(crop_K(K, A), Kc)
        # each crop pixel shows the image bilinearly sampled where the inverse affine maps it (OpenCV's warp
        # quantises the weights to 1/32: within 2 grey levels on this noise image)
        Ai = np.linalg.inv(np.vstack([A, [0, 0, 1]]))[:2]
        for u, v in ((40, 30), (0, 0), (127, 95), (77, 12)):
            x, y = apply_affine(Ai, np.array([[u, v]], np.float64))[0]
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            fx, fy = x - x0, y - y0
            f = img.astype(np.float64)
            want = ((1 - fx) * (1 - fy) * f[y0, x0] + fx * (1 - fy) * f[y0, x0 + 1]
                    + (1 - fx) * fy * f[y0 + 1, x0] + fx * fy * f[y0 + 1, x0 + 1])
            assert np.abs(crop[v, u].astype(np.float64) - want).max() <= 2.0, (u, v, crop[v, u], want)

    def test_dzi_box_is_random_but_bounded(self):
        rng = np.random.default_rng(0)
        boxes = np.array([dzi_box((100, 100, 50, 40), (64, 64), rng) for _ in range(200)])
        cx, s = boxes[:, 0] + boxes[:, 2] / 2, boxes[:, 2]
        assert np.all(np.abs(cx - 125) <= 0.25 * 50 + 1e-9) and np.ptp(cx) > 10
        assert np.all((s >= 50 * 1.5 * 0.75 - 1e-9) & (s <= 50 * 1.5 * 1.25 + 1e-9))
        assert dzi_box((100, 100, 50, 40), (64, 64), None) == (87.5, 82.5, 75.0, 75.0)

    def test_photometric_changes_colours_in_range(self):
        rng = np.random.default_rng(0)
        img = rng.random((32, 32, 3)).astype(np.float32)
        out = photometric(img, rng)
        assert out.shape == img.shape and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1
        assert np.abs(out - img).mean() > 1e-3

    def test_refinement_targets_undo_the_perturbation(self):
        rng = np.random.default_rng(2)
        Kc = np.array([[300.0, 0, 64], [0, 300.0, 64], [0, 0, 1]])
        R, t = random_rotation(rng), np.array([10.0, -20.0, 600.0])
        r = refinement_targets(R, t, Kc, rng, 15.0, 16.0, (0.85, 1.15))
        assert rotation_angle_deg(r["R_init"], R) <= 15.0 + 1e-9
        p = lambda x: (Kc @ x)[:2] / (Kc @ x)[2]
        assert np.allclose(p(t) - p(r["t_init"]), r["gt_offset_2d"], atol=1e-9)
        assert np.linalg.norm(r["gt_offset_2d"]) <= 16.0
        assert t[2] / r["t_init"][2] == pytest.approx(float(r["gt_zoom"])) and 0.85 <= r["gt_zoom"] <= 1.15


class TestGroundTruth:
    def test_matches_project_within_one_coarse_cell(self, small_cache):
        ds = ThreeViewDataset(small_cache, CFG)
        cells = coarse_cell_centres(*CFG.query_size)
        n_matched = 0
        for i in range(0, len(ds), 23):
            b = ds[i]
            m = b["gt_match"].numpy()
            ok = m >= 0
            n_matched += ok.sum()
            kp = b["gt_kpts"].numpy()
            assert np.abs(kp[m[ok]] - cells[ok]).max() < 8.0
            assert b["gt_visible"].numpy()[m[ok]].all()
        assert n_matched > 100

    def test_visibility_agrees_with_the_box_faces(self, small_cache):
        """Obj 1 is an 80 x 60 x 40 mm box: a surface point is visible iff its face normal points at the camera."""
        ds = ThreeViewDataset(small_cache, CFG.__class__(**{**CFG.__dict__, "canonical_change": False}), obj_ids=[1])
        half = np.array([40.0, 30.0, 20.0])
        agree, total = 0, 0
        for i in range(0, len(ds), 17):
            b = ds[i]
            P = b["template_pts3d"].reshape(-1, 3).numpy()
            valid = b["template_mask"].reshape(-1).numpy()
            R, t = b["R"].double().numpy(), b["t"].double().numpy()
            kp = b["gt_kpts"].numpy()
            H, W = CFG.query_size
            in_crop = (kp[:, 0] >= 0) & (kp[:, 0] < W - 1) & (kp[:, 1] >= 0) & (kp[:, 1] < H - 1)
            face = np.argmax(np.abs(P) / half, axis=1)
            n = np.zeros_like(P)
            n[np.arange(len(P)), face] = np.sign(P[np.arange(len(P)), face])
            cam = -R.T @ t
            facing = ((cam - P) * n).sum(1) > 0.05 * np.linalg.norm(cam - P, axis=1)   # not grazing
            grazing = np.abs(((cam - P) * n).sum(1)) <= 0.05 * np.linalg.norm(cam - P, axis=1)
            sel = valid & in_crop & ~grazing
            agree += (b["gt_visible"].numpy()[sel] == facing[sel]).sum()
            total += sel.sum()
        assert total > 500 and agree / total > 0.97

    def test_canonical_frame_change_keeps_correspondences(self, small_cache):
        on = ThreeViewDataset(small_cache, CFG, seed=4)
        off = ThreeViewDataset(small_cache, CFG.__class__(**{**CFG.__dict__, "canonical_change": False}), seed=4)
        for i in (3, 111):
            a, b = on[i], off[i]
            # everything seen is identical; only the object frame moved
            for k in ("image", "template_images", "template_kpts", "template_mask", "gt_match", "gt_visible",
                      "t", "K", "gt_offset_2d", "gt_zoom"):
                assert torch.equal(a[k], b[k]), k
            assert torch.allclose(a["gt_kpts"], b["gt_kpts"], atol=1e-3)
            Rc = (a["R"].double().T @ b["R"].double())                 # R_on = R_off Rc^T
            assert not torch.allclose(Rc, torch.eye(3, dtype=torch.float64), atol=1e-3)
            assert torch.allclose(a["template_pts3d"].double(), b["template_pts3d"].double() @ Rc.T, atol=1e-2)
            # the template points still project onto their template keypoints, and onto gt_kpts in the query
            for j in range(2):
                valid = a["template_mask"][j]
                uv, _ = project(a["template_pts3d"][j][valid].double().numpy(), a["template_R"][j].double().numpy(),
                                a["template_t"][j].double().numpy(), a["template_K"][j].double().numpy())
                assert np.abs(uv - a["template_kpts"][j][valid].numpy()).max() < 0.5
            uvq, _ = project(a["template_pts3d"].reshape(-1, 3).double().numpy(), a["R"].double().numpy(),
                             a["t"].double().numpy(), a["K"].double().numpy())
            mask = a["template_mask"].reshape(-1).numpy()
            assert np.abs(uvq[mask] - a["gt_kpts"].numpy()[mask]).max() < 0.05

    def test_inplane_roll_keeps_correspondences(self, small_cache):
        """A rolled query: the crop is the unrolled one turned about its centre, and R, t, K of the batch are
        the rolled camera's (the template points project onto gt_kpts through them; matches stay within a cell)."""
        rolled = ThreeViewDataset(small_cache, CFG.__class__(**{**CFG.__dict__, "inplane_rot_deg": 180.0}), seed=4)
        plain = ThreeViewDataset(small_cache, CFG, seed=4)
        cells = coarse_cell_centres(*CFG.query_size)
        angles, n_matched = [], 0
        for i in (3, 50, 111):
            a, b = rolled[i], plain[i]
            for k in ("template_images", "template_kpts", "template_pts3d", "template_mask"):
                assert torch.equal(a[k], b[k]), k
            # the roll: R_a = Rz R_b about the optical axis, the same t norm
            Rz = a["R"].double() @ b["R"].double().T
            assert torch.allclose(Rz[2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-4)
            angles.append(np.degrees(np.arctan2(float(Rz[1, 0]), float(Rz[0, 0]))))
            assert torch.allclose(a["t"].norm(), b["t"].norm(), rtol=1e-5)
            P = a["template_pts3d"].reshape(-1, 3).double().numpy()
            mask = a["template_mask"].reshape(-1).numpy()
            uv, _ = project(P, a["R"].double().numpy(), a["t"].double().numpy(), a["K"].double().numpy())
            assert np.abs(uv[mask] - a["gt_kpts"].numpy()[mask]).max() < 0.05
            m = a["gt_match"].numpy()
            ok = m >= 0
            n_matched += ok.sum()
            assert np.abs(a["gt_kpts"].numpy()[m[ok]] - cells[ok]).max() < 8.0
        assert n_matched > 20 and max(abs(x) for x in angles) > 5.0

    def test_inplane_roll_range_is_checked(self):
        with pytest.raises(ValueError, match="inplane_rot_deg"):
            CFG.__class__(inplane_rot_deg=200.0)


class TestInplaneRotation:
    def test_rolled_camera_sees_the_rotated_image(self):
        from posematcher.data.geometry import apply_affine, compose_affine, inplane_rotation

        rng = np.random.default_rng(0)
        K = np.array([[410.0, 0, 70.2], [0, 410.0, 58.9], [0, 0, 1]])
        R, t = random_rotation(rng), np.array([12.0, -8.0, 500.0])
        X = rng.normal(size=(20, 3)) * 40
        uv, _ = project(X, R, t, K)
        for deg in (0.0, 33.0, 90.0, -150.0):
            A, Rz, Kr = inplane_rotation(K, deg, (63.5, 63.5))
            assert np.allclose(Kr @ Rz, np.vstack([A, [0, 0, 1]]) @ K, atol=1e-9)
            uv_r, _ = project(X, Rz @ R, Rz @ t, Kr)
            assert np.allclose(apply_affine(A, uv), uv_r, atol=1e-9)
            assert np.allclose(apply_affine(A, [[63.5, 63.5]]), [[63.5, 63.5]])        # turns about the centre
        A1 = np.array([[2.0, 0, 3], [0, 2.0, -1]])
        A2, _, _ = inplane_rotation(K, 40.0, (10.0, 5.0))
        p = rng.normal(size=(5, 2))
        assert np.allclose(apply_affine(compose_affine(A2, A1), p), apply_affine(A2, apply_affine(A1, p)))


class TestDataset:
    def test_batch_keys_shapes_dtypes(self, small_cache):
        ds = ThreeViewDataset(small_cache, CFG)
        assert len(ds) == 200
        b = torch.utils.data.default_collate([ds[0], ds[1]])
        H, W = CFG.query_size
        Mt, T = CFG.points_per_template, 2
        spec = {"image": ((2, 3, H, W), torch.float32), "K": ((2, 3, 3), torch.float32),
                "template_images": ((2, T, 3, 64, 64), torch.float32), "template_kpts": ((2, T, Mt, 2), torch.float32),
                "template_pts3d": ((2, T, Mt, 3), torch.float32), "template_mask": ((2, T, Mt), torch.bool),
                "R": ((2, 3, 3), torch.float32), "t": ((2, 3), torch.float32),
                "gt_match": ((2, (H // 8) * (W // 8)), torch.int64), "gt_kpts": ((2, T * Mt, 2), torch.float32),
                "gt_visible": ((2, T * Mt), torch.bool), "R_init": ((2, 3, 3), torch.float32),
                "t_init": ((2, 3), torch.float32), "gt_offset_2d": ((2, 2), torch.float32),
                "gt_zoom": ((2,), torch.float32), "diameter": ((2,), torch.float32), "obj_id": ((2,), torch.int64),
                "template_R": ((2, T, 3, 3), torch.float32), "template_t": ((2, T, 3), torch.float32),
                "template_K": ((2, T, 3, 3), torch.float32)}
        assert set(b) == set(spec)
        for k, (shape, dtype) in spec.items():
            assert tuple(b[k].shape) == shape and b[k].dtype == dtype, k
        assert 0 <= b["image"].min() and b["image"].max() <= 1
        assert (b["gt_match"] < T * Mt).all() and (b["gt_match"] >= -1).all()
        assert b["diameter"][0] == pytest.approx(np.sqrt(80 ** 2 + 60 ** 2 + 40 ** 2), rel=1e-4)

    def test_templates_are_the_sampled_views(self, small_cache):
        ds = ThreeViewDataset(small_cache, CFG)
        rng = np.random.default_rng(0)
        in_range = 0
        for i in range(0, 200, 7):
            q, p, n, ang = ds.sample_indices(i, rng)
            I = ds.instances
            assert I[p].obj_id == I[q].obj_id == I[n].obj_id and len({q, p, n}) == 3
            a = rotation_angle_deg(I[q].R, I[p].R)
            others = np.delete(ang, ds._pos_in_group[q][1])
            if ((others >= 5) & (others <= 25)).any():       # 100 views: a few (near the poles) have no candidate
                assert 5.0 <= a <= 25.0
                in_range += 1
            else:
                assert a == pytest.approx(others[np.argmin(np.maximum(5 - others, others - 25))])
            # T- is on the other side: among the 5 farthest viewpoints
            d = ds._dirs[I[q].obj_id]
            pos = ds._pos_in_group[q][1]
            va = np.degrees(np.arccos(np.clip(d @ d[pos], -1, 1)))
            va[pos] = -1
            assert ds._pos_in_group[n][1] in np.argsort(-va)[:5]
        assert in_range >= 24

    def test_extra_templates_are_near_views_with_ground_truth(self, small_cache):
        cfg = CFG.__class__(**{**CFG.__dict__, "extra_templates": 3, "canonical_change": False})
        ds = ThreeViewDataset(small_cache, cfg)
        Mt, T = cfg.points_per_template, 5
        extra_gt = 0
        for i in range(0, 200, 25):
            s = ds[i]
            assert s["template_images"].shape == (T, 3, 64, 64) and s["template_pts3d"].shape == (T, Mt, 3)
            assert s["gt_kpts"].shape == (T * Mt, 2) and (s["gt_match"] < T * Mt).all()
            Rq = s["R"].double().numpy()
            Rt = s["template_R"].double().numpy()
            assert len({tuple(np.round(R, 6).ravel()) for R in Rt}) == T   # five different views
            # the extras: within 45 degrees of the query, or (too few there) the nearest of the other views
            group = pairwise_rotation_angles_deg(Rq[None], ds._R[int(s["obj_id"])])[0]
            picked = [rotation_angle_deg(Rq, R) for R in Rt]
            rest = np.sort(group)[1:]                                     # without the query itself (angle 0)
            for a in picked[:2]:
                rest = np.delete(rest, np.argmin(np.abs(rest - a)))
            within = int((rest <= 45.0).sum())
            extra = np.sort(picked[2:])
            if within >= 3:
                assert extra.max() <= 45.0 + 1e-3, picked
            else:
                assert np.allclose(extra, np.sort(rest)[:3], atol=1e-3), (picked, np.sort(rest)[:4])
            extra_gt += int((s["gt_match"] >= 2 * Mt).sum())
        assert extra_gt > 0                    # near views share the query's surface: some cells match their points
        # the extras come from a generator of their own: the rest of the sample is the one without them
        plain = ThreeViewDataset(small_cache, CFG.__class__(**{**CFG.__dict__, "canonical_change": False}))
        a, b = plain[25], ds[25]
        for k in ("image", "K", "R", "t", "R_init", "t_init", "gt_offset_2d", "gt_zoom"):
            assert torch.equal(a[k], b[k]), k
        for k in ("template_images", "template_kpts", "template_pts3d", "template_mask", "template_R"):
            assert torch.equal(a[k], b[k][:2]), k
        with pytest.raises(ValueError, match="extra_templates: 98 extra templates need >= 101 usable views"):
            ThreeViewDataset(small_cache, CFG.__class__(**{**CFG.__dict__, "extra_templates": 98}))
        with pytest.raises(ValueError, match="extra_templates"):
            CFG.__class__(extra_templates=-1)
        with pytest.raises(ValueError, match="extra_max_deg"):
            CFG.__class__(extra_max_deg=0.0)

    def test_deterministic_and_epochs(self, small_cache):
        ds = ThreeViewDataset(small_cache, CFG, seed=7)
        a, b = ds[5], ds[5]
        assert all(torch.equal(a[k], b[k]) for k in a)
        ds.set_epoch(1)
        assert not torch.equal(ds[5]["image"], a["image"])

    def test_dataloader_with_two_workers(self, small_cache):
        ds = ThreeViewDataset(small_cache, CFG)
        dl = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2, shuffle=False)
        it = iter(dl)
        b0, b1 = next(it), next(it)
        assert b0["image"].shape == (3, 3, 96, 96) and b1["obj_id"].shape == (3,)
        assert torch.equal(b0["image"][1], ds[1]["image"])

    def test_bad_config_and_data(self, small_cache, tmp_path):
        with pytest.raises(ValueError, match="multiples of stride"):
            ThreeViewConfig(query_size=(100, 96))
        with pytest.raises(ValueError, match="pos_range_deg"):
            ThreeViewConfig(pos_range_deg=(30.0, 10.0))
        with pytest.raises(FileNotFoundError):
            ThreeViewDataset(tmp_path / "nothing", CFG)
        with pytest.raises(ValueError, match="no object with two or more"):
            ThreeViewDataset(small_cache, CFG, obj_ids=[99])
        with pytest.raises(IndexError):
            ThreeViewDataset(small_cache, CFG)[10 ** 6]
