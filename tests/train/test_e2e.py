"""``posematcher train`` end to end on the real model, losses and three-view data: a tiny rendered BOP cache
(3 procedural objects), a few steps at a small crop, a checkpoint, a resume, validation on the held-out object,
and weights that :func:`posematcher.model.build_model` loads."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from posematcher.cli import main
from posematcher.train import TrainConfig, latest_checkpoint, load_checkpoint
from posematcher.train.logger import read_csv


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory) -> Path:
    """3 objects x 40 views at 128x128 (an EGL context is required, as for the data tests)."""
    import trimesh

    from posematcher.data.generate import render_training_set
    from posematcher.data.objects import ObjectRef
    from posematcher.data.render import gl_context

    try:
        gl_context()
    except RuntimeError as exc:
        pytest.fail(str(exc), pytrace=False)
    d = tmp_path_factory.mktemp("meshes")
    refs = []
    for name, m in (("box", trimesh.creation.box((80.0, 60.0, 40.0))),
                    ("ball", trimesh.creation.icosphere(subdivisions=2, radius=45.0)),
                    ("can", trimesh.creation.cylinder(radius=30.0, height=90.0, sections=24))):
        p = d / f"{name}.obj"
        m.export(p)
        refs.append(ObjectRef(f"file/{name}", "file", p, 1.0))
    out = tmp_path_factory.mktemp("cache")
    K = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])
    render_training_set(refs, out, views=40, size=(128, 128), K=K, span_px=(60.0, 100.0), seed=1, rgb_ext=".png",
                        progress=False)
    return out


class TestTrainEndToEnd:
    def test_train_resume_validate(self, tiny_cache, tmp_path, capsys):
        run = tmp_path / "run"
        args = ["train", "--preset", "cpu_small", "--data", str(tiny_cache), "--out", str(run), "--crop", "64",
                "--set", "points_per_template=32", "--batch-size", "2", "--set", "queries_per_object=2",
                "--set", "val_fraction=0.34", "--set", "val_max_samples=2", "--set", "val_batch_size=2",
                "--epochs", "2", "--threads", "1", "--no-progress", "--ckpt-every", "1", "--precision", "fp32",
                "--workers", "0"]
        assert main(args + ["--max-steps", "3"]) == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        # 2 training objects x 2 queries = 4 samples = 2 steps of 2 per epoch; max_steps 3 ends the schedule at 3
        assert res["step"] == 3 and res["total_steps"] == 3 and res["finished"]
        rows = read_csv(run / "log.csv")
        assert [int(r["step"]) for r in rows] == [1, 2, 3]
        assert all(np.isfinite(float(r["loss"])) and float(r["loss"]) > 0 for r in rows)
        assert {"loss_c", "loss_f", "loss_z", "loss_2d"} <= set(rows[0])
        val = read_csv(run / "val.csv")
        assert len(val) == 2 and {"coarse_precision", "coarse_recall", "add_s_0.1d", "pnp_ok"} <= set(val[0])
        cfg = TrainConfig.from_json(run / "config.json")
        assert (cfg.model, cfg.crop, cfg.points_per_template, cfg.max_steps) == ("cpu_small", 64, 32, 3)
        ck = load_checkpoint(latest_checkpoint(run / "checkpoints"))
        assert ck.step == 3 and ck.state["epoch"] == 1 and ck.state["epoch_step"] == 1

        from posematcher.model import build_model

        m = build_model("cpu_small", weights=run / "weights.safetensors")
        for k, v in m.state_dict().items():
            assert torch.equal(v, ck.model[k]), k
        s = json.loads((run / "summary.json").read_text())
        assert s["steps"] == 3 and s["finished"]

        # a finished run resumes to a no-op; a changed schedule is refused
        assert main(args + ["--max-steps", "3", "--resume"]) == 0
        assert len(read_csv(run / "log.csv")) == 3
        capsys.readouterr()
        assert main(args + ["--max-steps", "4", "--resume"]) == 2
        assert "max_steps" in capsys.readouterr().err

        # stopped after step 1 and resumed: steps 2 and 3 are bit-identical to the uninterrupted run (fp32, 1 thread)
        args2 = [a if a != str(run) else str(tmp_path / "run2") for a in args] + ["--max-steps", "3"]
        assert main(args2 + ["--stop-at-step", "1"]) == 0
        assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["finished"] is False
        assert main(args2 + ["--resume"]) == 0
        assert [r["loss"] for r in read_csv(tmp_path / "run2" / "log.csv")] == [r["loss"] for r in rows]
        assert read_csv(tmp_path / "run2" / "val.csv") == val
