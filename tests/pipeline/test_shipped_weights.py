"""The shipped weights through the default path: ``evaluate`` / ``PoseEstimator`` with no weights argument and no
settings load ``posematcher/weights/cpu_xfeat_ft.safetensors`` with the inference settings recorded in it, and
estimate poses of a small fixed rendered object (a procedurally textured box at random rolls, never trained on)
far better than random weights.  A broken weights file, settings drift or a silent fallback to random weights
fails here."""
from __future__ import annotations

import pytest

from posematcher.pose import weights as W

# ADD(-S)@0.1d on the 8 queries below, measured on a 2-core AMD EPYC: the default cpu_xfeat_ft weights with their
# recorded settings 1.0 (8 of 8; also with the earlier recorded settings and with the earlier cpu_xfeat_ft runs'
# weights); cpu_small 1.0 with its recorded settings and 0.75-0.875 with earlier ones; cpu_small with one rotation
# and no template copies (settings lost) 0.375; random weights 0 (no match reaches the threshold).  The floor, 4 of
# 8, leaves room for BLAS/CPU differences and still fails when the settings are dropped.
FLOOR = 0.5


@pytest.fixture(scope="module")
def box_bench(tmp_path_factory, gl):
    from posematcher.eval.synthetic import make_synthetic_benchmark, textured_box

    out = tmp_path_factory.mktemp("box_bench")
    make_synthetic_benchmark([textured_box()], out, n_refs=40, n_queries=8, size=(320, 240), seed=3)
    return out


def test_shipped_weights_are_the_default_and_carry_their_settings():
    assert W.DEFAULT_WEIGHTS.is_file(), "the shipped weights file is missing"
    model, wid = W.load_model(None)
    from posematcher.pose.config import EstimatorConfig, TemplateConfig, recorded_keys

    assert model.inference, "the shipped weights record no inference settings"
    assert set(model.inference) <= set(recorded_keys())
    est, tpl = EstimatorConfig.for_model(model), TemplateConfig.for_model(model)
    # every recorded setting reaches its field
    for key, (cls, name) in recorded_keys().items():
        if key in model.inference:
            got = getattr(est if cls is EstimatorConfig else tpl, name)
            assert list(got) == model.inference[key] if isinstance(got, tuple) else got == model.inference[key], key
    # rotation handling: query rotation hypotheses and/or rotated copies in the template
    assert len(est.rotations) * len(tpl.rotations) > 1 and est.refine in ("none", "3d", "2d")
    assert wid.startswith("sha256:")
    assert model.config.backbone.kind == "xfeat" and W.DEFAULT_WEIGHTS.name == "cpu_xfeat_ft.safetensors"


def test_shipped_weights_estimate_poses(box_bench, tmp_path):
    from posematcher.eval import EvalConfig, evaluate

    shipped = evaluate(box_bench, tmp_path / "shipped", EvalConfig(), progress=False)
    assert shipped["n_queries"] == 8
    assert shipped["mean"]["add_s_01d"] >= FLOOR, shipped["mean"]
    rnd = evaluate(box_bench, tmp_path / "random", EvalConfig(weights="random", max_queries=4), progress=False)
    assert rnd["mean"]["add_s_01d"] < FLOOR
