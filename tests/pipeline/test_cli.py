"""The ``posematcher`` subcommands of the pipeline: --help, happy paths, and bad input as one line + exit 2."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from posematcher import cli

COMMANDS = ("demo", "render", "make-benchmark", "train", "build-template", "estimate", "evaluate", "bench")


def _one_line_error(rc, err, cmd, msg):
    assert rc == 2, err
    assert err.count("\n") == 1 and err.startswith(f"posematcher {cmd}: error:"), err
    assert "Traceback" not in err and msg in err, err


@pytest.fixture(scope="module")
def template_file(tiny_bop, tiny_weights, tmp_path_factory):
    out = tmp_path_factory.mktemp("tpl") / "obj1.safetensors"
    rc = cli.main(["build-template", "--bop", str(tiny_bop), "--obj-id", "1", "--out", str(out), "--points", "128",
                   "--template-crop", "64", "--weights", str(tiny_weights), "--template-percent", "25", "--no-progress"])
    assert rc == 0 and out.is_file()
    return out


@pytest.fixture(scope="module")
def query(tiny_bop):
    from posematcher.data.bop import BopDataset

    ds = BopDataset(tiny_bop, "test")
    return ds.root / "test" / "000001" / "rgb" / "000000.png", ds.camera(1, 0)[0]


class TestHelp:
    @pytest.mark.parametrize("cmd", COMMANDS)
    def test_each_subcommand_has_help(self, cmd, capsys):
        with pytest.raises(SystemExit) as e:
            cli.main([cmd, "--help"])
        assert e.value.code == 0 and "usage: posematcher " + cmd in capsys.readouterr().out

    def test_all_subcommands_are_registered(self):
        sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
        assert set(COMMANDS) <= set(sub.choices)

    def test_usage_errors_are_one_line(self, capsys):
        with pytest.raises(SystemExit) as e:
            cli.main(["estimate", "--image", "x.png"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and "--template" in err

    @pytest.mark.parametrize("argv,msg", [(["evaluate", "--bop", ".", "--precision", "fp16"], "--precision"),
                                          (["estimate", "--template", "t", "--image", "i", "--precision", "x"],
                                           "--precision")])
    def test_bad_choice_is_one_line(self, capsys, argv, msg):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and msg in err


class TestBuildTemplateAndEstimate:
    def test_build_template(self, template_file, tiny_weights):
        from posematcher.pose import Template

        tpl = Template.load(template_file)
        assert tpl.num_points == 128 and tpl.obj_id == 1 and tpl.num_views == 8   # 25 % of 30 views
        assert tpl.meta["name"].endswith("obj_000001") and tpl.meta["diameter"] > 100

    def test_estimate_prints_json(self, template_file, tiny_weights, query, tmp_path, capsys):
        img, K = query
        out, viz = tmp_path / "r.json", tmp_path / "r.png"
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(img), "--K",
                       f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--bbox", "100,60,120,120", "--weights",
                       str(tiny_weights), "--crop-size", "64", "--out", str(out), "--viz", str(viz)])
        assert rc == 0
        d = json.loads(capsys.readouterr().out)
        assert d == json.loads(out.read_text())
        assert set(d) == {"R", "t", "score", "n_matches", "n_inliers", "reason", "rotation_deg", "timings_ms", "obj_id",
                          "bbox"}
        assert (d["R"] is None) == (d["reason"] is not None) and d["obj_id"] == 1 and d["bbox"] == [100, 60, 120, 120]
        assert viz.read_bytes()[:4] == b"\x89PNG"

    def test_camera_json_forms(self, template_file, tiny_weights, query, tmp_path, capsys):
        img, K = query
        for i, cam in enumerate(({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
                                 {"cam_K": K.reshape(-1).tolist()}, K.tolist())):
            p = tmp_path / f"cam{i}.json"
            p.write_text(json.dumps(cam))
            rc = cli.main(["estimate", "--template", str(template_file), "--image", str(img), "--camera", str(p),
                           "--weights", str(tiny_weights), "--crop-size", "64"])
            assert rc == 0 and "n_matches" in capsys.readouterr().out


class TestBadInput:
    def test_missing_template(self, tmp_path, query, capsys):
        rc = cli.main(["estimate", "--template", str(tmp_path / "no.safetensors"), "--image", str(query[0]),
                       "--K", "500,500,160,120"])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "no such file")

    def test_missing_image(self, template_file, tmp_path, capsys):
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(tmp_path / "none.png"),
                       "--K", "500,500,160,120"])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "no such file")

    def test_unreadable_image(self, template_file, tmp_path, capsys):
        p = tmp_path / "junk.png"
        p.write_bytes(b"not an image")
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(p), "--K", "500,500,160,120"])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "not a readable image")

    def test_wrong_image_shape(self, template_file, tiny_weights, tmp_path, capsys):
        p = tmp_path / "tiny.png"
        cv2.imwrite(str(p), np.zeros((4, 4, 3), np.uint8))
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(p), "--K", "500,500,2,2",
                       "--weights", str(tiny_weights)])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "expected shape [H, W, 3]")

    def test_malformed_camera_json(self, template_file, query, tmp_path, capsys):
        p = tmp_path / "cam.json"
        p.write_text("{fx: 500,")
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(query[0]), "--camera", str(p)])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "not valid JSON")
        p.write_text('{"focal": 500}')
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(query[0]), "--camera", str(p)])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "expected {fx, fy, cx, cy}")

    @pytest.mark.parametrize("K,msg", [("500,500,160", "fx,fy,cx,cy"), ("a,b,c,d", "fx,fy,cx,cy"),
                                       ("-5,500,160,120", "focal lengths")])
    def test_bad_K(self, template_file, tiny_weights, query, capsys, K, msg):
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(query[0]), f"--K={K}",
                       "--weights", str(tiny_weights)])
        _one_line_error(rc, capsys.readouterr().err, "estimate", msg)

    def test_template_weights_mismatch(self, template_file, query, capsys):
        rc = cli.main(["estimate", "--template", str(template_file), "--image", str(query[0]), "--K",
                       "500,500,160,120", "--weights", "random"])
        _one_line_error(rc, capsys.readouterr().err, "estimate", "rebuild the template")

    def test_build_template_unknown_object(self, tiny_bop, tmp_path, capsys):
        rc = cli.main(["build-template", "--bop", str(tiny_bop), "--obj-id", "7", "--out", str(tmp_path / "t"),
                       "--no-progress"])
        _one_line_error(rc, capsys.readouterr().err, "build-template", "obj_id: 7 is not an object")

    def test_build_template_missing_dataset(self, tmp_path, capsys):
        rc = cli.main(["build-template", "--bop", str(tmp_path / "nope"), "--obj-id", "1", "--out", "t"])
        _one_line_error(rc, capsys.readouterr().err, "build-template", "no such BOP dataset folder")

    def test_malformed_models_info(self, tiny_bop, tmp_path, capsys):
        import shutil

        bad = tmp_path / "bad"
        shutil.copytree(tiny_bop / "models", bad / "models")
        shutil.copytree(tiny_bop / "train", bad / "train")
        (bad / "models" / "models_info.json").write_text("{not json")
        rc = cli.main(["build-template", "--bop", str(bad), "--obj-id", "1", "--out", str(tmp_path / "t")])
        _one_line_error(rc, capsys.readouterr().err, "build-template", "invalid JSON")

    def test_evaluate_unknown_object(self, tiny_bop, tmp_path, capsys):
        rc = cli.main(["evaluate", "--bop", str(tiny_bop), "--objects", "3", "--out", str(tmp_path)])
        _one_line_error(rc, capsys.readouterr().err, "evaluate", "unknown object id 3")

    def test_bad_threads(self, tiny_bop, tmp_path, capsys):
        rc = cli.main(["evaluate", "--bop", str(tiny_bop), "--threads", "0", "--out", str(tmp_path)])
        _one_line_error(rc, capsys.readouterr().err, "evaluate", "--threads")

    def test_demo_bad_counts(self, tmp_path, capsys):
        rc = cli.main(["demo", "--out", str(tmp_path), "--queries", "0", "--no-progress"])
        _one_line_error(rc, capsys.readouterr().err, "demo", "queries")


class TestBenchAndTrain:
    def test_bench_passes_arguments_through(self, monkeypatch):
        seen = []
        monkeypatch.setattr(cli, "_bench_main", lambda: lambda argv: seen.append(argv) or 0)
        assert cli.main(["bench", "--quick", "--only", "bm_pipeline"]) == 0
        assert cli.main(["bench", "--", "--threads", "1"]) == 0
        assert seen == [["--quick", "--only", "bm_pipeline"], ["--threads", "1"]]

    def test_bench_finds_run_all(self):
        main = cli._bench_main()
        assert callable(main) and main.__module__ == "posematcher_bench_run_all"

    def test_train_is_registered(self, capsys):
        sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
        assert "train" in sub.choices


class TestErrorPolicy:
    """Only bad input is a one-liner: an internal error (a bug) keeps its traceback; --debug shows every one."""

    @staticmethod
    def _package_function(src: str):
        """A function compiled as if it were posematcher code (its frames point into the package)."""
        ns: dict = {}
        exec(compile(src, cli.__file__, "exec"), ns)
        return ns["f"]

    def _run_estimate_raising(self, monkeypatch, fn, argv_extra=()):
        monkeypatch.setattr(cli, "_threads", lambda args: fn())
        return cli.main([*argv_extra, "estimate", "--template", "t.safetensors", "--image", "i.png",
                         "--K", "1,1,0,0"])

    @pytest.mark.parametrize("src,exc", [
        ("def f():\n    return None + 1\n", TypeError),                         # an operation of our code fails
        ("def f():\n    import numpy as np\n    np.zeros(3).reshape(2, 2)\n", ValueError),   # inside numpy
        ("def f():\n    return {}['x']\n", KeyError),
    ])
    def test_internal_errors_keep_the_traceback(self, monkeypatch, capsys, src, exc):
        with pytest.raises(exc):
            self._run_estimate_raising(monkeypatch, self._package_function(src))
        assert capsys.readouterr().err == ""

    def test_library_argument_checks_are_one_line(self, monkeypatch, capsys):
        from posematcher.data.geometry import check_K

        rc = self._run_estimate_raising(monkeypatch, lambda: check_K(np.eye(2)))
        _one_line_error(rc, capsys.readouterr().err, "estimate", "K: expected")

    def test_missing_file_from_open_is_one_line(self, monkeypatch, tmp_path, capsys):
        rc = self._run_estimate_raising(monkeypatch, lambda: open(tmp_path / "nope.txt"))
        _one_line_error(rc, capsys.readouterr().err, "estimate", "nope.txt")

    @pytest.mark.parametrize("where", ["before", "after"])
    def test_debug_shows_the_traceback_of_bad_input(self, tmp_path, query, where):
        argv = ["estimate", "--template", str(tmp_path / "no.safetensors"), "--image", str(query[0]),
                "--K", "500,500,160,120"]
        with pytest.raises(ValueError, match="no such file"):
            cli.main(["--debug", *argv] if where == "before" else [*argv, "--debug"])

    def test_input_error_type(self):
        assert issubclass(cli.InputError, ValueError)
        with pytest.raises(cli.InputError, match="--K"):
            cli._read_K(type("A", (), {"K": "1,2", "camera": None})())
