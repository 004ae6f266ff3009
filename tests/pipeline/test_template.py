"""Templates: building from posed views, the safetensors round trip, farthest-point view subsets."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from posematcher.data.geometry import pairwise_rotation_angles_deg, rot_z
from posematcher.pose import Template, build_template, select_views_fps
from posematcher.pose.template import farthest_point_sampling_2d, sample_keypoints
from tests.factories import plane_views, tiny_pose_model


@pytest.fixture(scope="module")
def model():
    return tiny_pose_model()


@pytest.fixture(scope="module")
def views():
    return plane_views(6)


@pytest.fixture(scope="module")
def template(model, views):
    return build_template(views, model=model, weights_id="test:tiny", max_points=300, crop_size=64)


def _reproject(tpl: Template) -> torch.Tensor:
    R, t, K = tpl.view_R.double(), tpl.view_t.double(), tpl.view_K.double()
    vi = tpl.view_idx
    c = torch.einsum("nij,nj->ni", R[vi], tpl.pts3d.double()) + t[vi]
    uv = torch.einsum("nij,nj->ni", K[vi], c)
    return uv[:, :2] / uv[:, 2:]


class TestBuild:
    def test_cardinality_and_metadata(self, template, model):
        assert template.num_points == 300 and template.num_views == 6
        assert template.feat_c.shape == (300, model.config.backbone.coarse_dim)
        assert template.feat_f.shape == (300, model.config.backbone.fine_dim)
        # the budget is spread evenly: 50 points per view
        assert torch.bincount(template.view_idx, minlength=6).tolist() == [50] * 6
        m = template.meta
        assert m["obj_id"] == 1 and m["diameter"] == 100.0 and m["weights_id"] == "test:tiny"
        assert m["max_points"] == 300 and m["crop_size"] == 64 and m["view_ids"] == list(range(6))
        assert template.model_config == model.config

    def test_points_backproject_onto_the_keypoints(self, template, views):
        # pts3d -> (view pose, crop K) reproduces the keypoints where the features were sampled
        assert torch.allclose(_reproject(template), template.kpts2d.double(), atol=1e-3)
        # the plane views have constant depth 500 mm along z of the camera: every point lies on that plane
        for i in range(template.num_views):
            sel = template.view_idx == i
            c = template.pts3d[sel].double() @ template.view_R[i].double().T + template.view_t[i].double()
            assert torch.allclose(c[:, 2], torch.full_like(c[:, 2], 500.0), atol=1e-2)

    def test_features_are_the_backbone_samples(self, template, model, views):
        from posematcher.data.three_view import crop_view, dzi_box, mask_to_box

        v = views[0]
        sel = template.view_idx == 0
        crop, _, _ = crop_view(v.rgb, v.K, dzi_box(mask_to_box(v.mask), (64, 64), None, pad=1.2), (64, 64))
        x = torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            f = model.extract_template_features(x, template.kpts2d[sel][None])
        assert torch.allclose(f["feat_c"][0], template.feat_c[sel], atol=1e-5)
        assert torch.allclose(f["feat_f"][0], template.feat_f[sel], atol=1e-5)

    def test_deterministic_in_seed(self, model, views, template):
        again = build_template(views, model=model, weights_id="test:tiny", max_points=300, crop_size=64)
        assert torch.equal(again.pts3d, template.pts3d) and torch.equal(again.feat_c, template.feat_c)
        other = build_template(views, model=model, weights_id="test:tiny", max_points=300, crop_size=64, seed=1)
        assert not torch.equal(other.pts3d, template.pts3d)

    def test_view_percent_keeps_the_budget(self, model, views):
        tpl = build_template(views, model=model, max_points=240, crop_size=64, view_percent=50)
        assert tpl.num_views == 3 and tpl.num_points == 240
        assert tpl.meta["view_percent"] == 50.0 and tpl.meta["n_views_available"] == 6

    def test_fps_sampling_spreads_points(self, views):
        rng = np.random.default_rng(0)
        uv_f, _ = sample_keypoints(views[0], 40, "fps", rng)
        uv_u, _ = sample_keypoints(views[0], 40, "uniform", np.random.default_rng(0))

        def min_gap(uv):
            d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
            return d[~np.eye(len(uv), dtype=bool)].min()

        assert len(uv_f) == len(uv_u) == 40
        assert min_gap(uv_f) > 2 * min_gap(uv_u)

    def test_farthest_point_sampling_2d(self):
        pts = np.array([[0.0, 0], [0.1, 0], [10, 0], [10, 10], [0, 10]])
        sel = set(farthest_point_sampling_2d(pts, 4, np.random.default_rng(0)).tolist())
        assert {2, 3, 4} <= sel and len(sel) == 4  # one of the two close points only

    def test_rotated_copies(self, model, views, template):
        """rotations = (0, a, ...): each view becomes one template view per angle with the same 3D points; a copy
        is the view of the rolled camera (its keypoints re-project through view_R/t/K), its features are the
        backbone's samples of the turned crop there, and the unturned copy is the plain template."""
        import cv2

        from posematcher.data.geometry import apply_affine, compose_affine, inplane_rotation
        from posematcher.data.three_view import crop_view, dzi_box, mask_to_box

        rots = (0.0, 90.0, 225.0)
        tpl = build_template(views, model=model, weights_id="test:tiny", max_points=300, crop_size=64,
                             rotations=rots)
        assert tpl.num_views == 18 and tpl.meta["rotations"] == list(rots)
        assert torch.allclose(_reproject(tpl), tpl.kpts2d.double(), atol=1e-3)
        plain = tpl.view_idx % 3 == 0
        assert torch.equal(tpl.pts3d[plain], template.pts3d) and torch.allclose(tpl.feat_c[plain], template.feat_c)
        assert torch.equal(tpl.view_idx[plain] // 3, template.view_idx)
        for r, deg in enumerate(rots):
            j = 3 * 2 + r                                           # view 2 at rots[r]
            sel = tpl.view_idx == j
            # the same 3D points: those whose turned keypoint lies inside the crop (a 90-degree turn of the
            # square crop keeps every one)
            base = tpl.pts3d[tpl.view_idx == 6]
            plain_kp = tpl.kpts2d[tpl.view_idx == 6].double().numpy()
            Ap0, _, _ = inplane_rotation(np.eye(3), deg, (31.5, 31.5))
            turned = apply_affine(Ap0, plain_kp)
            inside = ((turned >= -0.5) & (turned <= 63.5)).all(1)
            assert torch.equal(tpl.pts3d[sel], base[torch.from_numpy(inside)])
            assert torch.allclose(tpl.kpts2d[sel].double(), torch.from_numpy(turned[inside]), atol=1e-3)
            assert torch.allclose(tpl.view_R[j].double(),
                                  torch.from_numpy(rot_z(deg) @ views[2].R), atol=1e-5)
            v = views[2]
            crop, Kc, A = crop_view(v.rgb, v.K, dzi_box(mask_to_box(v.mask), (64, 64), None, pad=1.2), (64, 64))
            Ap, _, _ = inplane_rotation(Kc, deg, (31.5, 31.5))
            Ar = compose_affine(Ap, A)
            img = crop if deg == 0 else cv2.warpAffine(v.rgb, Ar, (64, 64), flags=cv2.INTER_LINEAR,
                                                       borderMode=cv2.BORDER_CONSTANT)
            x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
            with torch.no_grad():
                f = model.extract_template_features(x, tpl.kpts2d[sel][None])
            assert torch.allclose(f["feat_c"][0], tpl.feat_c[sel], atol=1e-5)
        with pytest.raises(ValueError, match="rotated copies"):
            tpl.subset_views(50)

    @pytest.mark.parametrize("kw,err", [({"max_points": 0}, ValueError), ({"sampling": "grid"}, ValueError),
                                        ({"crop_size": 60}, ValueError), ({"view_percent": 0}, ValueError),
                                        ({"model": "net"}, TypeError), ({"rotations": ()}, ValueError),
                                        ({"rotations": (0.0, 360.0)}, ValueError),
                                        ({"rotations": (0.0, float("nan"))}, ValueError),
                                        ({"rotations": 90.0}, ValueError), ({"rotations": (True,)}, ValueError)])
    def test_bad_arguments(self, model, views, kw, err):
        args = {"model": model, "max_points": 10, "crop_size": 64, **kw}
        with pytest.raises(err, match=next(iter(kw)) if "rotations" in kw else None):
            build_template(views, **args)

    def test_rotations_take_integer_arrays(self, model, views, template):
        tpl = build_template(views, model=model, weights_id="test:tiny", max_points=300, crop_size=64,
                             rotations=np.arange(0, 360, 180))
        assert tpl.rotations == (0.0, 180.0) and tpl.num_views == 12
        assert template.rotations == (0.0,)
        # metadata that does not fit the views is refused on construction (and so on load)
        with pytest.raises(ValueError, match="rotations"):
            Template(tpl.feat_c, tpl.feat_f, tpl.pts3d, tpl.kpts2d, tpl.view_idx, tpl.view_R, tpl.view_t, tpl.view_K,
                     {**tpl.meta, "rotations": [0.0, 90.0, 180.0, 270.0]})
        with pytest.raises(ValueError, match="rotations"):
            Template(tpl.feat_c, tpl.feat_f, tpl.pts3d, tpl.kpts2d, tpl.view_idx, tpl.view_R, tpl.view_t, tpl.view_K,
                     {**tpl.meta, "rotations": None})

    def test_no_valid_pixel(self, model):
        v = plane_views(2)
        from posematcher.pose import ReferenceViews, View

        empty = [View(x.rgb, np.zeros_like(x.mask), x.depth, x.K, x.R, x.t) for x in (v[0], v[1])]
        with pytest.raises(ValueError, match="no valid pixel"):
            build_template(ReferenceViews.from_list(empty), model=model, max_points=10, crop_size=64)


class TestSaveLoad:
    def test_round_trip(self, template, tmp_path):
        p = template.save(tmp_path / "t.safetensors")
        back = Template.load(p)
        for k in ("feat_c", "feat_f", "pts3d", "kpts2d", "view_idx", "view_R", "view_t", "view_K"):
            assert torch.equal(getattr(back, k), getattr(template, k)), k
        assert back.meta == {**template.meta, "version": 1}
        assert back.model_config == template.model_config
        # the metadata is JSON in the safetensors header
        from safetensors import safe_open

        with safe_open(str(p), framework="pt") as fh:
            meta = json.loads(fh.metadata()["posematcher_template"])
        assert meta["obj_id"] == 1 and meta["max_points"] == 300

    def test_load_errors(self, tmp_path, template):
        from safetensors.torch import save_file

        with pytest.raises(ValueError, match="no such file"):
            Template.load(tmp_path / "missing.safetensors")
        bad = tmp_path / "bad.safetensors"
        bad.write_bytes(b"not a safetensors file")
        with pytest.raises(ValueError, match="not a readable safetensors"):
            Template.load(bad)
        foreign = tmp_path / "foreign.safetensors"
        save_file({"x": torch.zeros(2)}, str(foreign))
        with pytest.raises(ValueError, match="not a posematcher template"):
            Template.load(foreign)
        newer = tmp_path / "newer.safetensors"
        sd = {k: getattr(template, k).contiguous() for k in ("feat_c", "feat_f", "pts3d", "kpts2d", "view_idx",
                                                           "view_R", "view_t", "view_K")}
        save_file(sd, str(newer), metadata={"posematcher_template": json.dumps({**template.meta, "version": 99})})
        with pytest.raises(ValueError, match="newer"):
            Template.load(newer)

    def test_shapes_are_checked(self, template):
        with pytest.raises(ValueError, match="feat_c"):
            Template(template.feat_c[:-1], template.feat_f, template.pts3d, template.kpts2d, template.view_idx,
                     template.view_R, template.view_t, template.view_K, template.meta)

    def test_to_batch(self, template):
        b = template.to_batch()
        assert b["obj_feat_c"].shape == (1, 300, template.feat_c.shape[1]) and b["obj_mask"].all()


class TestViewSubset:
    def test_fps_over_orientations(self):
        R = np.stack([rot_z(a) for a in range(0, 360, 10)])        # 36 views, 10 degrees apart
        sel = select_views_fps(R, 25)
        assert len(sel) == 9 and list(sel) == sorted(sel)
        ang = pairwise_rotation_angles_deg(R[sel], R[sel])
        # farthest-point: pairwise gaps >= half the best possible (40 deg), every view within 30 deg of a chosen one
        assert ang[~np.eye(9, dtype=bool)].min() >= 20.0 - 1e-6
        assert pairwise_rotation_angles_deg(R, R[sel]).min(1).max() <= 30.0 + 1e-6
        assert len(select_views_fps(R, 100)) == 36 and len(select_views_fps(R, 1)) == 1

    @pytest.mark.parametrize("pct", [0, -5, 101, "50", True])
    def test_bad_percent(self, pct):
        with pytest.raises(ValueError, match="percent"):
            select_views_fps(np.eye(3)[None], pct)

    def test_template_subset(self, template):
        sub = template.subset_views(50)
        assert sub.num_views == 3
        kept = select_views_fps(template.view_R.double().numpy(), 50)
        assert sub.num_points == int(sum((template.view_idx == i).sum() for i in kept))
        assert torch.allclose(_reproject(sub), sub.kpts2d.double(), atol=1e-3)   # views renumbered consistently
        assert sub.meta["view_ids"] == [template.meta["view_ids"][i] for i in kept]
