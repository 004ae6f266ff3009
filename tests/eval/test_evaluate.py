"""``posematcher evaluate`` end to end on a tiny rendered BOP benchmark (two textured boxes)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from posematcher import cli
from posematcher.pose.config import TemplateConfig
from posematcher.eval import EvalConfig, evaluate, validate_summary
from posematcher.eval.report import read_bop_results

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sift_run(tiny_bop, tmp_path_factory):
    out = tmp_path_factory.mktemp("sift")
    rc = cli.main(["evaluate", "--bop", str(tiny_bop), "--method", "sift", "--out", str(out), "--viz",
                   str(out / "viz"), "--viz-max", "2", "--no-progress"])
    assert rc == 0
    return out


class TestSift:
    def test_high_add_rate_on_a_textured_object(self, sift_run):
        s = json.loads((sift_run / "summary.json").read_text())
        validate_summary(s)
        assert s["method"] == "sift" and s["n_queries"] == 12 and set(s["objects"]) == {"1", "2"}
        assert s["objects"]["1"]["add_s_01d"] >= 0.8 and s["mean"]["add_s_01d"] >= 0.6
        assert s["objects"]["1"]["proj_5px"] >= 0.6 and s["seconds_per_query"] > 0      # a time is recorded (the bench times it)

    def test_outputs(self, sift_run, tiny_bop):
        for f in ("results.md", "results.csv", "queries.csv", "curves.csv", "run.json"):
            assert (sift_run / f).is_file(), f
        for f in ("accuracy_curves.png", "rates.png"):
            assert (sift_run / f).read_bytes()[:8] == PNG
        md = (sift_run / "results.md").read_text()
        assert "| **mean** |" in md and "ADD(-S)@0.1d" in md and "procedural/box2" in md
        rows = (sift_run / "results.csv").read_text().splitlines()
        assert rows[0] == "obj_id,object,n,add_s_01d,proj_5px,cm5deg5" and rows[-1].startswith("mean,")
        bop = read_bop_results(sift_run / f"sift_{tiny_bop.name}-test.csv")
        q = (sift_run / "queries.csv").read_text().splitlines()
        n_pose = sum(1 for line in q[1:] if line.split(",")[6] != "nan")
        assert len(bop) == n_pose > 0 and all(abs(np.linalg.det(r["R"]) - 1) < 1e-6 for r in bop)
        curves = (sift_run / "curves.csv").read_text().splitlines()
        assert curves[0] == "obj_id,curve,threshold,accuracy" and len(curves) == 1 + 2 * 3 * 51
        viz = sorted((sift_run / "viz").glob("*.png"))
        assert len(viz) == 4 and all(p.read_bytes()[:8] == PNG for p in viz)
        run = json.loads((sift_run / "run.json").read_text())
        assert run["boxes"] == "detections_gt-jitter.json" and run["config"]["method"] == "sift"
        # the machine the seconds were measured on
        from posematcher.ops import CORE_ISA
        from posematcher.ops.cpu import cpu_model_name

        assert run["cpu"] == cpu_model_name() and run["threads"] >= 1 and run["kernels_isa"] == CORE_ISA

    def test_gt_boxes_and_object_subset(self, tiny_bop, tmp_path):
        s = evaluate(tiny_bop, tmp_path, EvalConfig(method="sift", objects="procedural/box2", detections="gt",
                                                   max_queries=2), progress=False)
        assert list(s["objects"]) == ["2"] and s["n_queries"] == 2


class TestPoseMatcher:
    def test_runs_end_to_end_with_ablation_flags(self, tiny_bop, tiny_weights, tmp_path):
        cfg = EvalConfig(method="posematcher", weights=str(tiny_weights), objects=(1,), max_queries=2, prune=30,
                         estimator={"crop_size": 64}, template={"max_points": 256, "view_percent": 50, "crop_size": 64})
        s = evaluate(tiny_bop, tmp_path, cfg, progress=False)
        validate_summary(s)
        assert s["n_queries"] == 2 and s["method"] == "posematcher"
        run = json.loads((tmp_path / "run.json").read_text())
        assert run["network_overrides"] == {"transformer": {"prune_keep": [0.7, 0.7]}}
        assert run["network"]["transformer"]["prune_keep"] == [0.7, 0.7] and run["weights_id"].startswith("sha256:")
        from posematcher.pose import Template

        tpl = Template.load(tmp_path / "templates" / "obj_000001.safetensors")
        assert tpl.num_points == 256 and tpl.num_views == 15 and tpl.meta["view_percent"] == 50.0
        # a second run reuses the cached template (same settings), a different budget rebuilds it
        mtime = (tmp_path / "templates" / "obj_000001.safetensors").stat().st_mtime_ns
        evaluate(tiny_bop, tmp_path, cfg, progress=False)
        assert (tmp_path / "templates" / "obj_000001.safetensors").stat().st_mtime_ns == mtime
        evaluate(tiny_bop, tmp_path, dataclasses.replace(cfg, template={**cfg.template, "max_points": 128}),
                 progress=False)
        assert Template.load(tmp_path / "templates" / "obj_000001.safetensors").num_points == 128

    def test_template_cache_is_per_dataset(self, tiny_weights, tmp_path, gl):
        """Two datasets whose object 1 differs (a 100 mm vs a 40 mm box), evaluated into one folder: the second
        run must build its own template, never reuse the first one's (same settings, same file name)."""
        from posematcher.data.generate import make_benchmark
        from posematcher.data.procedural import textured_box
        from posematcher.pose import Template

        roots = {}
        for name, dims in (("big", (100.0, 100.0, 100.0)), ("small", (40.0, 40.0, 40.0))):
            roots[name] = tmp_path / name
            make_benchmark([textured_box(dims, seed=2)], roots[name], n_refs=6, n_queries=1, size=(160, 120),
                           seed=0)
        out = tmp_path / "out"
        cfg = EvalConfig(method="posematcher", weights=str(tiny_weights), max_queries=1, detections="gt",
                         estimator={"crop_size": 64}, template={"max_points": 64, "crop_size": 64})
        tp = out / "templates" / "obj_000001.safetensors"
        extent = {}
        for name in ("big", "small", "big"):
            evaluate(roots[name], out, cfg, progress=False)
            tpl = Template.load(tp)
            assert tpl.meta["source"]["dataset"] == str(roots[name].resolve())
            assert tpl.meta["source"]["split"] == "train" and tpl.meta["source"]["annotations"].startswith("sha256:")
            extent[name] = float(tpl.pts3d.abs().max())
        # the points are those of the dataset's own object: a 100 mm box reaches 50 mm, a 40 mm box 20 mm
        assert extent["big"] > 40.0 and extent["small"] < 21.0
        # the same dataset and settings again: reused (the file is not rewritten)
        mtime = tp.stat().st_mtime_ns
        evaluate(roots["big"], out, cfg, progress=False)
        assert tp.stat().st_mtime_ns == mtime

    def test_template_key_names_every_dependency(self, tiny_bop):
        from posematcher.eval.evaluate import _template_key
        from posematcher.pose import ReferenceViews

        views = ReferenceViews.from_bop(tiny_bop, 1, "train")
        cfg = TemplateConfig(max_points=128, crop_size=64, view_percent=50, crop_pad=1.2)
        k = _template_key(views, cfg, "sha256:abc")
        assert set(k) == {"source", "view_ids", "weights_id", "max_points", "view_percent", "sampling", "crop_size",
                          "crop_pad", "seed", "rotations"}
        assert k["source"]["dataset"] == str(tiny_bop.resolve()) and len(k["view_ids"]) == 15
        assert k["crop_pad"] == 1.2 and k["max_points"] == 128 and k["crop_size"] == 64 and k["rotations"] == [0.0]
        rot = _template_key(views, dataclasses.replace(cfg, rotations=(0.0, 90.0)), "sha256:abc")
        assert rot["rotations"] == [0.0, 90.0]

    def test_template_for_reuses_only_a_matching_file(self, tiny_bop, tiny_weights, tmp_path):
        """template_for (evaluate's and the diagnostic scripts' one way to get a template): a file built with the
        same views, weights and settings is loaded as is; another point budget rebuilds, written only with save."""
        from posematcher.eval.evaluate import template_for
        from posematcher.pose import ReferenceViews
        from posematcher.pose.weights import load_model

        model, wid = load_model(str(tiny_weights))
        views = ReferenceViews.from_bop(tiny_bop, 1, "train")
        cfg = EvalConfig(template={"max_points": 128, "crop_size": 64}).template_config(model)
        path = tmp_path / "obj_000001.safetensors"
        built = template_for(views, path, cfg, model, wid)
        assert path.is_file() and built.num_points == 128 and built.weights_id == wid
        mtime = path.stat().st_mtime_ns
        again = template_for(views, path, cfg, model, wid)
        assert path.stat().st_mtime_ns == mtime and torch.equal(again.feat_c, built.feat_c)
        other = template_for(views, path, dataclasses.replace(cfg, max_points=64), model, wid, save=False)
        assert other.num_points == 64 and path.stat().st_mtime_ns == mtime      # rebuilt, the file left alone
        assert template_for(views, None, cfg, model, wid).num_points == 128

    @pytest.mark.parametrize("rot", [90.0, (), (0.0, 360.0), (0.0, float("inf")), ("a",)])
    def test_bad_template_rotations(self, rot):
        with pytest.raises(ValueError, match="rotations"):
            EvalConfig(template={"rotations": rot})

    def test_template_rotations_in_the_cache_key(self):
        """A template file from before rotated copies (no "rotations" field) is the plain template: it matches
        the key without copies and never one with copies; a file with copies matches only its own angles."""
        from types import SimpleNamespace

        from posematcher.eval.evaluate import _template_ok

        want = {"max_points": 128, "rotations": [0.0]}
        old = SimpleNamespace(meta={"max_points": 128})
        assert _template_ok(old, want) and not _template_ok(old, {**want, "rotations": [0.0, 90.0]})
        new = SimpleNamespace(meta={"max_points": 128, "rotations": [0.0, 90.0]})
        assert _template_ok(new, {**want, "rotations": [0.0, 90.0]}) and not _template_ok(new, want)
        assert not _template_ok(SimpleNamespace(meta={"rotations": [0.0]}), want)   # max_points missing

    def test_match_threshold_overrides_the_network(self, tiny_bop, tiny_weights, tmp_path):
        cfg = EvalConfig(method="posematcher", weights=str(tiny_weights), objects=(1,), max_queries=1,
                         match_threshold=0.0, estimator={"crop_size": 64}, template={"max_points": 128, "crop_size": 64})
        evaluate(tiny_bop, tmp_path, cfg, progress=False)
        run = json.loads((tmp_path / "run.json").read_text())
        assert run["network_overrides"] == {"coarse": {"threshold": 0.0}}
        assert run["network"]["coarse"]["threshold"] == 0.0
        # threshold 0 keeps every mutual nearest neighbour: some matches even with the tiny weights
        q = (tmp_path / "queries.csv").read_text().splitlines()
        assert int(q[1].split(",")[q[0].split(",").index("n_matches")]) > 0

    def test_depth_calibration_reaches_the_estimator(self, tiny_bop, tiny_weights, tmp_path, monkeypatch):
        """--depth-calibration: in the config of the estimator that runs the queries and in run.json; None takes
        the weights' recorded value (1 where they record none)."""
        from posematcher.pose import weights as W
        from posematcher.pose.estimator import PoseEstimator

        seen = []
        real = PoseEstimator.estimate
        monkeypatch.setattr(PoseEstimator, "estimate", lambda self, *a, **k: seen.append(self.config.depth_calibration)
                            or real(self, *a, **k))
        recorded = W.record_inference_settings(tiny_weights, tmp_path / "cal.safetensors", {"depth_calibration": 0.8})
        base = EvalConfig(method="posematcher", weights=str(tiny_weights), objects=(1,), max_queries=2,
                          estimator={"crop_size": 64}, template={"max_points": 128, "crop_size": 64})
        cal = {"crop_size": 64, "depth_calibration": 0.5}
        for cfg, want in ((dataclasses.replace(base, estimator=cal), 0.5), (base, 1.0),
                          (dataclasses.replace(base, weights=str(recorded)), 0.8),
                          (dataclasses.replace(base, weights=str(recorded), estimator={**cal, "depth_calibration": 1.0}),
                           1.0)):
            seen.clear()
            evaluate(tiny_bop, tmp_path / "out", cfg, progress=False)
            assert seen == [want, want]
            assert json.loads((tmp_path / "out" / "run.json").read_text())["estimator"]["depth_calibration"] == want

    def test_architecture_flags_need_matching_weights(self, tiny_bop, tiny_weights, tmp_path):
        for kw in ({"grayscale": True}, {"layer": "onepose"}):
            with pytest.raises(ValueError, match="trained that way"):
                evaluate(tiny_bop, tmp_path, EvalConfig(weights=str(tiny_weights), objects=(1,), **kw),
                         progress=False)


class TestErrors:
    @pytest.mark.parametrize("extra,msg", [(["--objects", "99"], "unknown object id 99"),
                                           (["--objects", "banana"], "neither an object id"),
                                           (["--split", "val"], "no split"),
                                           (["--prune", "120"], "prune"),
                                           (["--match-threshold", "1.5"], "match_threshold"),
                                           (["--retrieval-views", "-1"], "retrieval_views"),
                                           (["--depth-calibration", "0"], "depth_calibration"),
                                           (["--detections", "missing.json"], "missing")])
    def test_one_line_exit_2(self, tiny_bop, tmp_path, capsys, extra, msg):
        rc = cli.main(["evaluate", "--bop", str(tiny_bop), "--method", "sift", "--out", str(tmp_path),
                       "--no-progress", *extra])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err and msg in err, err


# ---------------------------------------------------------------------------------------- real BOP datasets

def _write_scene(root, split, sid, gts, infos):
    """One image (im 0) of a hand-made BOP scene: ``gts`` = [obj_id], ``infos`` = [visib_fract] (JSONs only)."""
    from posematcher.data.bop import write_json

    d = root / split / f"{sid:06d}"
    d.mkdir(parents=True)
    write_json(d / "scene_camera.json", {"0": {"cam_K": [500.0, 0, 160, 0, 500.0, 120, 0, 0, 1], "depth_scale": 1.0}})
    write_json(d / "scene_gt.json", {"0": [{"cam_R_m2c": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                                            "cam_t_m2c": [0.0, 0.0, 500.0 + 10 * k], "obj_id": o}
                                           for k, o in enumerate(gts)]})
    write_json(d / "scene_gt_info.json", {"0": [{"bbox_visib": [10, 10, 50, 50], "px_count_visib": 1000,
                                                 "visib_fract": v} for v in infos]})


class TestBopTargets:
    def test_inst_count_picks_the_most_visible_instances(self, tmp_path):
        """bop_toolkit (eval_calc_scores.py, visib_gt_min = -1): the inst_count GT instances of the object with
        the highest visib_fract are the valid ones, not the first ones in annotation order."""
        from posematcher.data.bop import BopDataset, write_json
        from posematcher.eval.evaluate import _queries

        _write_scene(tmp_path, "test", 1, [1, 2, 1, 1, 2], [0.2, 0.3, 0.9, 0.5, 0.8])
        write_json(tmp_path / "test_targets_bop19.json", [{"im_id": 0, "inst_count": 2, "obj_id": 1, "scene_id": 1},
                                                          {"im_id": 0, "inst_count": 1, "obj_id": 2, "scene_id": 1}])
        ds = BopDataset(tmp_path, "test")
        assert _queries(ds, None) == [(1, 0, 1, 2), (1, 0, 1, 3), (1, 0, 2, 4)]
        assert _queries(ds, {2}) == [(1, 0, 2, 4)]
        # ties keep the annotation order; inst_count above the number of instances takes them all
        _write_scene(tmp_path, "test", 2, [3, 3, 3], [0.5, 0.5, 0.4])
        write_json(tmp_path / "test_targets_bop19.json", [{"im_id": 0, "inst_count": 1, "obj_id": 3, "scene_id": 2},
                                                          {"im_id": 0, "inst_count": 5, "obj_id": 1, "scene_id": 1}])
        ds = BopDataset(tmp_path, "test")
        assert _queries(ds, None) == [(2, 0, 3, 0), (1, 0, 1, 0), (1, 0, 1, 2), (1, 0, 1, 3)]

    def test_metrics_use_models_eval(self, tiny_bop, tmp_path):
        """With models_eval/ (a 2x scaled mesh and another diameter there), the errors and the diameter are those
        of the evaluation models; without it, those of models/."""
        import shutil

        from posematcher.data.bop import BopDataset, BopWriter

        root = tmp_path / "ds"
        shutil.copytree(tiny_bop, root)
        cfg = EvalConfig(method="sift", objects=(1,), max_queries=1, detections="gt")

        def run(out):
            recs = []
            evaluate(root, out, cfg, progress=False, on_query=recs.append)
            return recs[0], json.loads((out / "run.json").read_text())

        plain, run0 = run(tmp_path / "a")
        ds = BopDataset(root, "test")
        assert run0["metrics_models"] == "models" and plain["diameter"] == pytest.approx(ds.diameter(1))
        obj = ds.load_model(1)
        big = dataclasses.replace(obj, vertices=obj.vertices * 2.0)
        BopWriter(root).write_models([big], [1], models_dir="models_eval")
        info = json.loads((root / "models_eval" / "models_info.json").read_text())
        info["1"]["diameter"] = 777.0
        (root / "models_eval" / "models_info.json").write_text(json.dumps(info))
        rec, run1 = run(tmp_path / "b")
        assert run1["metrics_models"] == "models_eval" and rec["diameter"] == 777.0
        assert rec["R"] is not None and np.allclose(rec["R"], plain["R"]) and np.allclose(rec["t"], plain["t"])
        _, R_gt, t_gt = ds.gts(rec["scene_id"], rec["im_id"])[rec["gt_idx"]]

        def add(vertices):
            v = np.asarray(vertices, np.float64)
            return float(np.linalg.norm(v @ (np.asarray(rec["R"]) - R_gt).T + (np.asarray(rec["t"]) - t_gt),
                                        axis=1).mean())

        assert rec["err_add"] == pytest.approx(add(obj.vertices * 2.0), rel=1e-4)
        assert plain["err_add"] == pytest.approx(add(obj.vertices), rel=1e-4)
        assert rec["err_add"] != pytest.approx(plain["err_add"], rel=1e-3)
