"""Renderer: analytic checks on a cube, texture orientation, errors, context reuse (EGL must be available)."""
from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest
import trimesh

from posematcher.data.geometry import axis_angle, backproject, to_object
from posematcher.data.objects import ObjectModel
from posematcher.data.render import BackgroundSampler, Light, Renderer, gl_context, random_light

K = np.array([[300.0, 0.0, 80.3], [0.0, 310.0, 59.6], [0.0, 0.0, 1.0]])
W, H = 160, 120


def ray_box_mask(K, R, t, half, W, H):
    """Analytic silhouette of the cube [-half, half]^3 at pose (R, t): slab ray casting at every pixel centre."""
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3).astype(np.float64) @ np.linalg.inv(K).T
    o = -R.T @ t                                    # camera centre in the object frame
    d = rays @ R                                    # ray directions in the object frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return (tmax >= tmin) & (tmax > 0)


class TestRenderCube:
    def test_front_face_box_and_depth(self, gl, cube):
        out = Renderer(W, H).render(cube, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
        # the front face z = 950 mm projects to u = cx +- fx * 50 / 950, v = cy +- fy * 50 / 950
        u0, u1 = np.ceil(K[0, 2] - K[0, 0] * 50 / 950), np.floor(K[0, 2] + K[0, 0] * 50 / 950)
        v0, v1 = np.ceil(K[1, 2] - K[1, 1] * 50 / 950), np.floor(K[1, 2] + K[1, 1] * 50 / 950)
        ys, xs = np.nonzero(out.mask)
        assert (xs.min(), xs.max(), ys.min(), ys.max()) == (u0, u1, v0, v1)
        assert np.abs(out.depth[out.mask] - 950.0).max() < 1e-3
        assert (out.depth[~out.mask] == 0).all()
        assert out.rgb.dtype == np.uint8 and out.depth.dtype == np.float32 and out.mask.dtype == bool

    def test_rotated_cube_matches_ray_casting(self, gl, cube):
        R = axis_angle(np.array([1.0, 2.0, 0.5]), 0.7)
        t = np.array([8.0, -5.0, 600.0])
        out = Renderer(W, H).render(cube, K, R, t)
        expected = ray_box_mask(K, R, t, 50.0, W, H).reshape(H, W)
        assert expected.sum() > 2000
        assert (out.mask != expected).sum() <= 3          # ties exactly on an edge only
        # every rendered depth back-projects onto the cube's surface
        vs, us = np.nonzero(out.mask)
        X = to_object(backproject(np.stack([us, vs], 1), out.depth[vs, us], K), R, t)
        assert np.abs(np.abs(X).max(1) - 50.0).max() < 0.05

    def test_background_and_colour(self, gl):
        m = trimesh.creation.box((100.0, 100.0, 100.0))
        cols = np.tile([[255, 0, 0, 255]], (len(m.vertices), 1))
        cols[::2, 0] = 200                                  # non-uniform colours are kept as vertex colours
        m.visual.vertex_colors = cols
        red = ObjectModel.from_trimesh(m, "test/red")
        assert red.texture_mode == "vertex"
        bg = np.full((H, W, 3), 77, np.uint8)
        out = Renderer(W, H).render(red, K, np.eye(3), np.array([0.0, 0.0, 1000.0]), Light(), bg)
        assert (out.rgb[~out.mask] == 77).all()
        c = out.rgb[out.mask].mean(0)
        assert c[0] > 150 and c[1] < 20 and c[2] < 20


class TestTextureOrientation:
    def test_uv_image_top_left_is_rendered_top_left(self, gl):
        # a square facing the camera; texture quadrants: top-left red, top-right green, bottom-left blue, else white
        v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], float)   # camera y is down
        f = np.array([[0, 1, 2], [0, 2, 3]])
        uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)   # OBJ convention: v = 1 is the image top
        tex = np.full((64, 64, 3), 255, np.uint8)
        tex[:32, :32] = (255, 0, 0)
        tex[:32, 32:] = (0, 255, 0)
        tex[32:, :32] = (0, 0, 255)
        quad = ObjectModel.from_arrays("test/quad", v, f, uv=uv, texture=tex)
        out = Renderer(W, H).render(quad, K, np.eye(3), np.array([0.0, 0.0, 500.0]),
                                    Light(ambient=1.0, diffuse=0.0, specular=0.0))
        cu, cv, d = int(K[0, 2]), int(K[1, 2]), 15
        assert tuple(out.rgb[cv - d, cu - d]) == (255, 0, 0)
        assert tuple(out.rgb[cv - d, cu + d]) == (0, 255, 0)
        assert tuple(out.rgb[cv + d, cu - d]) == (0, 0, 255)
        assert tuple(out.rgb[cv + d, cu + d]) == (255, 255, 255)


class TestRenderExceptions:
    def test_zero_focal(self, gl, cube):
        Kb = K.copy()
        Kb[0, 0] = 0.0
        with pytest.raises(ValueError, match="focal"):
            Renderer(W, H).render(cube, Kb, np.eye(3), np.array([0.0, 0.0, 500.0]))

    def test_not_a_rotation(self, gl, cube):
        with pytest.raises(ValueError, match="not a rotation"):
            Renderer(W, H).render(cube, K, np.diag([1.0, 2.0, 1.0]), np.array([0.0, 0.0, 500.0]))
        with pytest.raises(ValueError, match="not a rotation"):
            Renderer(W, H).render(cube, K, np.diag([1.0, 1.0, -1.0]), np.array([0.0, 0.0, 500.0]))

    def test_bad_shapes_and_types(self, gl, cube):
        with pytest.raises(ValueError, match="K"):
            Renderer(W, H).render(cube, np.eye(2), np.eye(3), np.zeros(3))
        with pytest.raises(ValueError, match="t of shape"):
            Renderer(W, H).render(cube, K, np.eye(3), np.zeros(4))
        with pytest.raises(TypeError, match="ObjectModel"):
            Renderer(W, H).render("cube", K, np.eye(3), np.array([0.0, 0.0, 500.0]))
        with pytest.raises(ValueError, match="width"):
            Renderer(0, 10)
        with pytest.raises(ValueError, match="background"):
            Renderer(W, H).render(cube, K, np.eye(3), np.array([0.0, 0.0, 500.0]), background=np.zeros((5, 5, 3)))


def _child_render(q):
    try:
        import trimesh as tm

        from posematcher.data.objects import ObjectModel as OM
        from posematcher.data.render import Renderer as Rd

        obj = OM.from_trimesh(tm.creation.box((100.0, 100.0, 100.0)), "test/cube")
        out = Rd(W, H).render(obj, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
        q.put(int(out.mask.sum()))
    except RuntimeError as exc:
        q.put(str(exc))


class TestContext:
    def test_one_context_reused(self, gl, cube):
        r1, r2 = Renderer(W, H), Renderer(64, 48)
        a = r1.render(cube, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
        r2.render(cube, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
        b = r1.render(cube, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
        assert gl_context() is gl
        assert (a.rgb == b.rgb).all() and (a.depth == b.depth).all()

    @pytest.mark.parametrize("method", ["fork", "spawn"])
    def test_child_process(self, gl, cube, method):
        """A spawned worker creates its own context and renders the same; a child forked after the parent made a
        context gets a clear error instead of a hang (EGL is not fork-safe)."""
        parent = Renderer(W, H).render(cube, K, np.eye(3), np.array([0.0, 0.0, 1000.0]))
        ctx = mp.get_context(method)
        q = ctx.Queue()
        p = ctx.Process(target=_child_render, args=(q,))
        p.start()
        res = q.get(timeout=120)
        p.join(timeout=60)
        if method == "spawn":
            assert res == int(parent.mask.sum())
        else:
            assert isinstance(res, str) and "spawn" in res


class TestRandomScene:
    def test_random_light_and_backgrounds(self):
        rng = np.random.default_rng(0)
        lights = [random_light(rng) for _ in range(20)]
        assert all(li.direction[2] < 0 for li in lights)           # lit from the camera's side
        bs = BackgroundSampler(materials=())
        imgs = [bs.sample(rng, 48, 64) for _ in range(8)]
        assert all(i.shape == (48, 64, 3) and i.dtype == np.uint8 for i in imgs)
        assert len({i.tobytes() for i in imgs}) == 8
        bs.add(np.zeros((48, 64, 3), np.uint8))
        assert "render" in bs.KINDS and len(bs.pool) == 1
        a = BackgroundSampler(materials=()).sample(np.random.default_rng(5), 32, 32)
        b = BackgroundSampler(materials=()).sample(np.random.default_rng(5), 32, 32)
        assert (a == b).all()


class TestPrintTextures:
    def test_render_cache_with_print_textures(self, gl, mesh_files, tmp_path):
        """print_textures = 1: every procedurally textured object gets a print texture (its own generator: the
        poses are those of the default cache, only the appearance changes); 0 is the default cache."""
        import json

        from posematcher.data.bop import BopDataset
        from posematcher.data.generate import render_training_set
        from posematcher.data.objects import ObjectRef

        refs = [ObjectRef(f"file/{p.stem}", "file", p, 1.0) for p in mesh_files]
        K = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])
        kw = dict(views=3, size=(128, 128), K=K, span_px=(60.0, 100.0), seed=1, rgb_ext=".png", progress=False)
        base = render_training_set(refs, tmp_path / "a", **kw)
        zero = render_training_set(refs, tmp_path / "b", print_textures=0.0, **kw)
        prn = render_training_set(refs, tmp_path / "c", print_textures=1.0, **kw)
        assert "print_textures" not in base and prn["print_textures"] == {"fraction": 1.0, "objects": len(refs)}
        da, db, dc = (BopDataset(tmp_path / n, split="train_pbr") for n in "abc")
        for sid in (1, 2):
            for im in range(3):
                ra, rb, rc = (d.read_rgb(sid, im) for d in (da, db, dc))
                assert np.array_equal(ra, rb)                         # 0: the default cache
                assert not np.array_equal(ra, rc)                     # another texture
            ga = json.loads((tmp_path / "a" / "train_pbr" / f"{sid:06d}" / "scene_gt.json").read_text())
            gc = json.loads((tmp_path / "c" / "train_pbr" / f"{sid:06d}" / "scene_gt.json").read_text())
            assert ga == gc                                           # the same poses
        with pytest.raises(ValueError, match="print_textures"):
            render_training_set(refs, tmp_path / "d", print_textures=1.5, **kw)

    def test_render_cache_with_plain_textures(self, gl, mesh_files, tmp_path):
        """plain_textures = 1: every procedurally textured object becomes texture-poor (one chromaticity inside
        its mask, where shading changes only the brightness), with the default cache's poses; it shares
        print_textures' budget."""
        import json

        from posematcher.data.bop import BopDataset
        from posematcher.data.generate import render_training_set
        from posematcher.data.objects import ObjectRef

        refs = [ObjectRef(f"file/{p.stem}", "file", p, 1.0) for p in mesh_files]
        K = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])
        kw = dict(views=3, size=(128, 128), K=K, span_px=(60.0, 100.0), seed=1, rgb_ext=".png", progress=False)
        base = render_training_set(refs, tmp_path / "a", **kw)
        pln = render_training_set(refs, tmp_path / "p", plain_textures=1.0, **kw)
        assert "plain_textures" not in base and pln["plain_textures"] == {"fraction": 1.0, "objects": len(refs)}
        da, dp = (BopDataset(tmp_path / n, split="train_pbr") for n in "ap")

        def chroma_spread(d, sid, im):
            rgb = d.read_rgb(sid, im).astype(np.float64)[d.read_mask(sid, im, 0)]
            rgb = rgb[rgb.sum(1) > 30]                                 # lit pixels
            c = rgb / rgb.sum(1, keepdims=True)
            return float(c.std(0).sum())

        for sid in (1, 2):
            s_base = np.mean([chroma_spread(da, sid, im) for im in range(3)])
            s_plain = np.mean([chroma_spread(dp, sid, im) for im in range(3)])
            assert s_plain < 0.5 * s_base, (sid, s_plain, s_base)
            ga = json.loads((tmp_path / "a" / "train_pbr" / f"{sid:06d}" / "scene_gt.json").read_text())
            gp = json.loads((tmp_path / "p" / "train_pbr" / f"{sid:06d}" / "scene_gt.json").read_text())
            assert ga == gp
        with pytest.raises(ValueError, match="plain_textures"):
            render_training_set(refs, tmp_path / "d", print_textures=0.5, plain_textures=0.6, **kw)
