"""``posematcher evaluate`` end to end on a tiny rendered BOP benchmark (two textured boxes)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from posematcher import cli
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
        assert s["objects"]["1"]["proj_5px"] >= 0.6 and 0 < s["seconds_per_query"] < 10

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

    def test_gt_boxes_and_object_subset(self, tiny_bop, tmp_path):
        s = evaluate(tiny_bop, tmp_path, EvalConfig(method="sift", objects="procedural/box2", detections="gt",
                                                   max_queries=2), progress=False)
        assert list(s["objects"]) == ["2"] and s["n_queries"] == 2


class TestPoseMatcher:
    def test_runs_end_to_end_with_ablation_flags(self, tiny_bop, tiny_weights, tmp_path):
        cfg = EvalConfig(method="posematcher", weights=str(tiny_weights), objects=(1,), max_queries=2,
                         template_points=256, template_percent=50, prune=30, crop_size=64, template_crop=64)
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
        import dataclasses

        evaluate(tiny_bop, tmp_path, dataclasses.replace(cfg, template_points=128), progress=False)
        assert Template.load(tmp_path / "templates" / "obj_000001.safetensors").num_points == 128

    def test_template_cache_is_per_dataset(self, tiny_weights, tmp_path, gl):
        """Two datasets whose object 1 differs (a 100 mm vs a 40 mm box), evaluated into one folder: the second
        run must build its own template, never reuse the first one's (same settings, same file name)."""
        from posematcher.data.procedural import textured_box
        from posematcher.eval.synthetic import make_synthetic_benchmark
        from posematcher.pose import Template

        roots = {}
        for name, dims in (("big", (100.0, 100.0, 100.0)), ("small", (40.0, 40.0, 40.0))):
            roots[name] = tmp_path / name
            make_synthetic_benchmark([textured_box(dims, seed=2)], roots[name], n_refs=6, n_queries=1,
                                     size=(160, 120), seed=0)
        out = tmp_path / "out"
        cfg = EvalConfig(method="posematcher", weights=str(tiny_weights), max_queries=1, template_points=64,
                         crop_size=64, template_crop=64, detections="gt")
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
        cfg = EvalConfig(method="sift", template_points=128, template_crop=64, template_percent=50)
        k = _template_key(views, cfg, "sha256:abc", 1.2)
        assert set(k) == {"source", "view_ids", "weights_id", "max_points", "view_percent", "sampling", "crop_size",
                          "crop_pad", "seed"}
        assert k["source"]["dataset"] == str(tiny_bop.resolve()) and len(k["view_ids"]) == 15
        assert k["crop_pad"] == 1.2 and k["max_points"] == 128 and k["crop_size"] == 64

    def test_match_threshold_overrides_the_network(self, tiny_bop, tiny_weights, tmp_path):
        cfg = EvalConfig(method="posematcher", weights=str(tiny_weights), objects=(1,), max_queries=1,
                         template_points=128, match_threshold=0.0, crop_size=64, template_crop=64)
        evaluate(tiny_bop, tmp_path, cfg, progress=False)
        run = json.loads((tmp_path / "run.json").read_text())
        assert run["network_overrides"] == {"coarse": {"threshold": 0.0}}
        assert run["network"]["coarse"]["threshold"] == 0.0
        # threshold 0 keeps every mutual nearest neighbour: some matches even with the tiny weights
        q = (tmp_path / "queries.csv").read_text().splitlines()
        assert int(q[1].split(",")[q[0].split(",").index("n_matches")]) > 0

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
                                           (["--detections", "missing.json"], "missing")])
    def test_one_line_exit_2(self, tiny_bop, tmp_path, capsys, extra, msg):
        rc = cli.main(["evaluate", "--bop", str(tiny_bop), "--method", "sift", "--out", str(tmp_path),
                       "--no-progress", *extra])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err and msg in err, err
