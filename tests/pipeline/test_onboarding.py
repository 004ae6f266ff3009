"""Onboarding from a CAD mesh: meshes as users have them (OBJ + MTL + texture, PLY with vertex colours), their
units, bad meshes as one-line errors, the rendered reference views, `build-template --mesh` and
`evaluate --onboarding mesh`."""
from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from posematcher import cli
from posematcher.data.objects import PLAIN_GREY, detect_units, load_user_mesh
from posematcher.data.procedural import textured_box
from posematcher.pose import ReferenceViews


def write_obj(path, obj, scale=1.0, texture=True):
    """``obj`` (an ObjectModel with a UV texture) as an OBJ + MTL + PNG in the file units ``1 / scale`` mm."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"mtllib {path.stem}.mtl"] if texture else []
    lines += [f"v {x * scale:.6f} {y * scale:.6f} {z * scale:.6f}" for x, y, z in obj.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in obj.uv]
    lines += ["usemtl skin"] if texture else []
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in obj.faces]
    path.write_text("\n".join(lines) + "\n")
    if texture:
        path.with_suffix(".mtl").write_text(f"newmtl skin\nmap_Kd {path.stem}.png\n")
        cv2.imwrite(str(path.with_suffix(".png")), np.ascontiguousarray(obj.texture[..., ::-1]))
    return path


def write_colored_ply(path, obj, colors):
    """``obj``'s geometry as an ASCII PLY with per-vertex colours ``colors [V, 3]``."""
    V, F = len(obj.vertices), len(obj.faces)
    head = ["ply", "format ascii 1.0", f"element vertex {V}", "property float x", "property float y",
            "property float z", "property uchar red", "property uchar green", "property uchar blue",
            f"element face {F}", "property list uchar int vertex_indices", "end_header"]
    body = [f"{x} {y} {z} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(obj.vertices, colors)]
    body += [f"3 {a} {b} {c}" for a, b, c in obj.faces]
    path.write_text("\n".join(head + body) + "\n")
    return path


@pytest.fixture(scope="module")
def box():
    return textured_box()


class TestMeshes:
    def test_obj_with_mtl_and_texture(self, box, tmp_path):
        obj = load_user_mesh(write_obj(tmp_path / "box.obj", box), units="mm")
        assert obj.texture_mode == "uv" and obj.texture.shape == box.texture.shape
        assert obj.diameter == pytest.approx(box.diameter, rel=1e-4)

    @pytest.mark.parametrize("scale,unit", [(1.0, "mm"), (0.1, "cm"), (0.001, "m")])
    def test_units_detected_with_a_note_and_overridden(self, box, tmp_path, scale, unit):
        p = write_obj(tmp_path / f"box_{unit}.obj", box, scale)
        with pytest.warns(UserWarning, match=f"read as {unit} \\(153 mm\\)"):
            obj = load_user_mesh(p)
        assert obj.diameter == pytest.approx(box.diameter, rel=1e-4)
        with warnings.catch_warnings():
            warnings.simplefilter("error")                   # an explicit unit: no note
            forced = load_user_mesh(p, units="mm")
        assert forced.diameter == pytest.approx(box.diameter * scale, rel=1e-4)
        assert [detect_units(d) for d in (0.15, 15.0, 150.0)] == ["m", "cm", "mm"]

    def test_ply_with_vertex_colours(self, box, tmp_path):
        cols = np.random.default_rng(0).integers(0, 256, (len(box.vertices), 3))
        obj = load_user_mesh(write_colored_ply(tmp_path / "box.ply", box, cols), units="mm")
        assert obj.texture_mode == "vertex" and np.array_equal(obj.vertex_colors, cols.astype(np.uint8))

    def test_a_mesh_without_colour_is_plain_with_a_warning(self, box, tmp_path):
        p = write_obj(tmp_path / "bare.obj", box, texture=False)
        with pytest.warns(UserWarning, match="no texture or vertex colours: rendered plain grey"):
            obj = load_user_mesh(p, units="mm")
        assert obj.texture_mode == "vertex" and (obj.vertex_colors == PLAIN_GREY).all()
        one = load_user_mesh(write_colored_ply(tmp_path / "red.ply", box, [(200, 20, 20)] * len(box.vertices)),
                             units="mm")                     # one uniform colour is kept, without a warning
        assert (one.vertex_colors == (200, 20, 20)).all()

    def test_bad_meshes_name_the_file_and_the_problem(self, box, tmp_path):
        p = write_obj(tmp_path / "missing_tex.obj", box)
        p.with_suffix(".png").unlink()
        with pytest.raises(ValueError, match="missing_tex.mtl names 'missing_tex.png', which does not exist"):
            load_user_mesh(p, units="mm")
        pts = tmp_path / "points.ply"
        pts.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                       "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
        with pytest.raises(ValueError, match="no faces"):
            load_user_mesh(pts, units="mm")
        nan = write_colored_ply(tmp_path / "nan.ply", box, [(9, 9, 9)] * len(box.vertices))
        nan.write_text(nan.read_text().replace(f"{box.vertices[0][0]} ", "nan ", 1))
        with pytest.raises(ValueError, match="non-finite"):
            load_user_mesh(nan, units="mm")
        tex = tmp_path / "tex.ply"
        tex.write_text(write_colored_ply(tmp_path / "t.ply", box, [(9, 9, 9)] * len(box.vertices)).read_text()
                       .replace("format ascii 1.0", "format ascii 1.0\ncomment TextureFile gone.png"))
        with pytest.raises(ValueError, match="'gone.png' \\(comment TextureFile\\), which does not exist"):
            load_user_mesh(tex, units="mm")
        with pytest.raises(FileNotFoundError, match="no such file"):
            load_user_mesh(tmp_path / "nothing.obj")
        with pytest.raises(ValueError, match="units"):
            load_user_mesh(p, units="inch")


class TestReferenceViews:
    def test_views_from_a_mesh(self, box, tmp_path, gl):
        from posematcher.data.geometry import pairwise_rotation_angles_deg

        views = ReferenceViews.from_mesh(write_obj(tmp_path / "box.obj", box), 20, units="mm", obj_id=3)
        assert len(views) == 20 and views.obj_id == 3 and views.diameter == pytest.approx(box.diameter, rel=1e-4)
        assert views.source["views"] == 20 and views.source["mesh_sha256"] and views.render_seconds > 0
        ang = pairwise_rotation_angles_deg(views.R, views.R) + np.eye(20) * 360
        assert ang.min(1).max() < 70                            # a sphere of directions, no view far from another
        v = views[0]
        assert v.mask.mean() > 0.2 and (v.depth[v.mask] > 0).all() and (v.rgb[~v.mask] == 0).all()
        # the depth back-projects onto the mesh: every masked pixel lies within the object's extent
        from posematcher.data.geometry import backproject, to_object

        ys, xs = np.nonzero(v.mask)
        X = to_object(backproject(np.stack([xs, ys], 1).astype(float), v.depth[ys, xs], v.K), v.R, v.t)
        assert (np.abs(X) <= np.asarray([60.0, 40.0, 25.0]) + 1.0).all()


class TestCommands:
    def test_build_template_from_a_mesh(self, box, tmp_path, tiny_weights, capsys, gl):
        from posematcher.pose import Template

        out = tmp_path / "box.safetensors"
        rc = cli.main(["build-template", "--mesh", str(write_obj(tmp_path / "box.obj", box)), "--views", "12",
                       "--units", "mm", "--out", str(out), "--points", "256", "--template-crop", "64",
                       "--template-rotations", "0", "--weights", str(tiny_weights), "--no-progress"])
        text = capsys.readouterr().out
        assert rc == 0 and "12 views rendered from" in text and "onboarding" in text
        tpl = Template.load(out)
        assert tpl.num_points == 256 and tpl.meta["source"]["views"] == 12

    def test_build_template_needs_one_source(self, tmp_path, capsys):
        rc = cli.main(["build-template", "--bop", str(tmp_path), "--out", str(tmp_path / "x.safetensors")])
        assert rc == 2 and "--obj-id" in capsys.readouterr().err

    def test_evaluate_with_mesh_onboarding(self, tiny_bop, tiny_weights, tmp_path):
        from posematcher.eval import EvalConfig, evaluate
        from posematcher.pose import Template

        cfg = EvalConfig(weights=str(tiny_weights), objects=(1,), max_queries=1, onboarding="mesh",
                         onboarding_views=10, estimator={"crop_size": 64},
                         template={"max_points": 128, "crop_size": 64})
        evaluate(tiny_bop, tmp_path, cfg, progress=False)
        run = json.loads((tmp_path / "run.json").read_text())
        assert run["onboarding"] == "mesh" and run["onboarding_seconds"]["1"]["render"] > 0
        assert run["onboarding_seconds"]["1"]["total"] >= run["onboarding_seconds"]["1"]["render"]
        src = Template.load(tmp_path / "templates" / "obj_000001.safetensors").meta["source"]
        assert src["mesh"].endswith("models/obj_000001.ply") and src["views"] == 10


class TestWholeImage:
    """Mesh in, whole image in, pose out: the shipped weights onboard the procedural box from its OBJ and find it
    in a 640x480 scene without a box."""

    @pytest.fixture(scope="class")
    @classmethod
    def onboarded(cls, box, tmp_path_factory, gl):
        from posematcher.pose import PoseEstimator, build_template

        d = tmp_path_factory.mktemp("whole")
        views = ReferenceViews.from_mesh(write_obj(d / "box.obj", box), 60, units="mm", obj_id=1)
        tpl = build_template(views, max_points=4096, rotations=(0.0, 90.0, 180.0, 270.0))
        return tpl, PoseEstimator(tpl)

    def _scene(self, box, seed):
        from posematcher.data.generate import default_K, place_object
        from posematcher.data.geometry import look_at
        from posematcher.data.render import BackgroundSampler, Light, Renderer

        rng = np.random.default_rng(seed)
        K = default_K(640, 480)
        d = rng.normal(size=3)
        R, _ = look_at(d / np.linalg.norm(d), 1.0)
        t = place_object(box.diameter, K, rng.uniform(130, 200), (640, 480), rng, margin=0.5)
        r = Renderer(640, 480)
        try:
            out = r.render(box, K, R, t, Light(), BackgroundSampler().sample(rng, 480, 640))
        finally:
            r.release()
        from posematcher.data.bop import mask_bbox

        return out.rgb, K, R, t, mask_bbox(out.mask)

    @pytest.mark.parametrize("seed", [1, 2])
    def test_pose_without_a_box(self, box, onboarded, seed):
        from posematcher.eval.metrics import box_iou as _iou
        from posematcher.ops import add

        tpl, est = onboarded
        rgb, K, R, t, gt_box = self._scene(box, seed)
        loc = est.localise(rgb, K)
        assert loc["bbox"] is not None and _iou(loc["bbox"], gt_box) > 0.3, (loc, gt_box)
        res = est.estimate(rgb, K)                              # no box
        assert res.ok and _iou(res.bbox, gt_box) > 0.6, (res.bbox, gt_box)
        err = float(add(box.vertices.astype(np.float64), res.R[None], res.t[None], R[None], t[None])[0])
        assert err < 0.1 * box.diameter, err
        assert {"localise", "reframe", "total"} <= set(res.timings)

    def test_object_not_found_is_a_result(self, onboarded):
        _, est = onboarded
        res = est.estimate(np.zeros((240, 320, 3), np.uint8), np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]))
        assert not res.ok and res.reason.startswith("object not found") and "in the box the localisation" in res.reason


def test_evaluate_without_boxes_records_the_localisation(tiny_bop, tiny_weights, tmp_path):
    from posematcher.eval import EvalConfig, evaluate

    cfg = EvalConfig(weights=str(tiny_weights), objects=(1,), max_queries=2, detections="none",
                     estimator={"crop_size": 64, "localise_points": 256}, template={"max_points": 128, "crop_size": 64})
    s = evaluate(tiny_bop, tmp_path, cfg, progress=False)
    run = json.loads((tmp_path / "run.json").read_text())
    loc = run["localisation"]
    assert run["boxes"] == "none" and loc["n"] == s["n_queries"] == 2
    assert 0.0 <= loc["mean_iou"] <= 1.0 and 0.0 <= loc["recall_50"] <= 1.0 and loc["localise_ms_median"] > 0
    import csv

    rows = list(csv.DictReader(open(tmp_path / "queries.csv")))
    ious = [float(r["loc_iou"]) for r in rows]
    assert len(ious) == 2 and abs(sum(ious) / 2 - loc["mean_iou"]) < 1e-3       # per query, and their mean
