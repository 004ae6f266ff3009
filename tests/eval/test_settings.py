"""Each estimator and template setting is declared once (posematcher.pose.config): the CLI exposes each field
exactly once with the field's default, and `evaluate` passes each one through unchanged to the estimator and the
template it builds."""
from __future__ import annotations

import dataclasses
import json

import pytest

from posematcher import cli
from posematcher.eval import EvalConfig, evaluate
from posematcher.pose.config import EstimatorConfig, TemplateConfig, recorded_keys

# a value other than the default for every field, valid together (a new field must be added here)
ESTIMATOR_VALUES = {
    "crop_size": 64, "crop_pad": 1.4, "reproj_px": 6.0, "robust_px": 2.0, "subcell_temperature": 0.05,
    "merge_deg": 10.0, "merge_trans": 0.2, "ransac_iters": 50, "ransac_confidence": 0.99, "refine": "none",
    "seed": 3, "cache_object": False, "precision": "auto", "retrieval_views": 2, "rotations": (0.0, 180.0),
    "rotation_candidates": 1, "first_pass_points": 64, "first_pass_layers": 1, "corr_window": 3,
    "corr_temperature": 0.2, "depth_calibration": 0.9, "roll_refine": (0.0,), "localise_points": 512,
    "localise_size": 320, "localise_radius": 8, "localise_rounds": 2,
}
TEMPLATE_VALUES = {"max_points": 96, "crop_size": 64, "crop_pad": 1.3, "rotations": (0.0, 180.0),
                   "sampling": "fps", "view_percent": 50.0, "seed": 2, "batch_size": 4}
SUBCOMMANDS = {"estimate": (EstimatorConfig,), "evaluate": (EstimatorConfig, TemplateConfig),
               "demo": (EstimatorConfig, TemplateConfig), "build-template": (TemplateConfig,)}


def _cli_text(v) -> str:
    if isinstance(v, tuple):
        return ",".join(str(a) for a in v) if v else "none"
    return str(v).lower() if isinstance(v, bool) else str(v)


def _flag_of(cls, name: str) -> str:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return "--" + (f.metadata["flag"] or name.replace("_", "-"))


def test_the_value_tables_cover_every_field():
    assert set(ESTIMATOR_VALUES) == {f.name for f in dataclasses.fields(EstimatorConfig)}
    assert set(TEMPLATE_VALUES) == {f.name for f in dataclasses.fields(TemplateConfig)}
    for cls, vals in ((EstimatorConfig, ESTIMATOR_VALUES), (TemplateConfig, TEMPLATE_VALUES)):
        cfg = cls(**vals)
        for f in dataclasses.fields(cls):
            assert getattr(cfg, f.name) == vals[f.name] != f.default, f.name


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_the_cli_exposes_each_field_once_with_its_default(command):
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command").choices[command]
    for cls in SUBCOMMANDS[command]:
        for f in dataclasses.fields(cls):
            flag = _flag_of(cls, f.name)
            acts = [a for a in sub._actions if flag in a.option_strings]
            assert len(acts) == 1, (command, flag)
            (act,) = acts
            assert act.default is None                   # not given: the weights' setting, else the field's default
            d = f.default
            shown = ("none" if d == () else ",".join(f"{a:g}" for a in d)) if isinstance(d, tuple) else \
                str(d).lower() if isinstance(d, bool) else str(d)
            assert act.help.endswith(f"{shown})"), act.help
            assert f.metadata["help"] in act.help
            assert ("the weights' setting" in act.help) == bool(f.metadata["recorded"])


@pytest.mark.parametrize("cls,vals", [(EstimatorConfig, ESTIMATOR_VALUES), (TemplateConfig, TEMPLATE_VALUES)])
def test_each_flag_reaches_its_field_unchanged(cls, vals, monkeypatch, tmp_path):
    """`posematcher evaluate --FLAG VALUE`: EvalConfig carries exactly {field: value}, for each field alone."""
    seen = []
    import posematcher.eval as E

    monkeypatch.setattr(E, "evaluate", lambda bop, out, cfg, **kw: seen.append(cfg) or {})
    (tmp_path / "results.md").write_text("")
    for name, v in vals.items():
        seen.clear()
        rc = cli.main(["evaluate", "--bop", "x", "--out", str(tmp_path), _flag_of(cls, name), _cli_text(v)])
        assert rc == 0
        (cfg,) = seen
        got = cfg.estimator if cls is EstimatorConfig else cfg.template
        assert got == {name: v}, name
        assert (cfg.template if cls is EstimatorConfig else cfg.estimator) == {}


def test_evaluate_passes_every_setting_through(tiny_bop, tiny_weights, tmp_path, monkeypatch):
    """All fields changed at once: the estimator that runs the queries and the template it matches against have
    exactly those settings, and run.json records them."""
    from posematcher.pose import estimator as E

    configs = []
    real = E.PoseEstimator.estimate
    monkeypatch.setattr(E.PoseEstimator, "estimate", lambda self, *a, **k: configs.append(self.config) or
                        real(self, *a, **k))
    cfg = EvalConfig(weights=str(tiny_weights), objects=(1,), max_queries=1, detections="gt",
                     estimator=ESTIMATOR_VALUES, template=TEMPLATE_VALUES)
    evaluate(tiny_bop, tmp_path, cfg, progress=False)
    assert configs == [EstimatorConfig(**ESTIMATOR_VALUES)]
    from posematcher.pose import Template

    meta = Template.load(tmp_path / "templates" / "obj_000001.safetensors").meta
    assert (meta["max_points"], meta["crop_size"], meta["crop_pad"], meta["rotations"], meta["sampling"],
            meta["view_percent"], meta["seed"]) == (96, 64, 1.3, [0.0, 180.0], "fps", 50.0, 2)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["estimator"] == {k: list(v) if isinstance(v, tuple) else v for k, v in ESTIMATOR_VALUES.items()}
    assert run["template"] == {k: list(v) if isinstance(v, tuple) else v for k, v in TEMPLATE_VALUES.items()}


def test_resolution_order(tiny_weights, tmp_path):
    """The field's default, then the weights' recorded value, then the user's."""
    from posematcher.pose import weights as W

    rec = W.record_inference_settings(tiny_weights, tmp_path / "w.safetensors",
                                      {"rotations": (0.0, 90.0), "template_points": 200})
    model, _ = W.load_model(str(rec))
    assert EstimatorConfig.for_model(None).rotations == (0.0,)
    assert EstimatorConfig.for_model(model).rotations == (0.0, 90.0)
    assert EstimatorConfig.for_model(model, rotations=(0.0, 45.0)).rotations == (0.0, 45.0)
    assert TemplateConfig.for_model(model).max_points == 200
    assert TemplateConfig.for_model(model, max_points=10).max_points == 10
    # a recorded value that is not a setting is ignored; an unknown setting given is an error
    model.inference = {**model.inference, "no_such_setting": 1}
    assert EstimatorConfig.for_model(model).rotations == (0.0, 90.0)
    with pytest.raises(TypeError, match="no_such_setting"):
        EstimatorConfig.for_model(model, no_such_setting=1)
    with pytest.raises(ValueError, match="rotations"):
        W.record_inference_settings(tiny_weights, tmp_path / "bad.safetensors", {"rotations": ()})
    with pytest.raises(ValueError, match="unknown keys"):
        W.record_inference_settings(tiny_weights, tmp_path / "bad.safetensors", {"rotation": (0.0,)})
    assert set(recorded_keys()) >= {"crop_size", "rotations", "template_points", "template_rotations"}


@pytest.mark.parametrize("overrides,err,msg", [({"ransac_iters": 0}, ValueError, "ransac_iters"),
                                               ({"ransac_iters": True}, ValueError, "ransac_iters"),
                                               ({"rotation": (0.0,)}, TypeError, "unknown settings"),
                                               ([("crop_size", 64)], TypeError, "mapping")])
def test_bad_overrides_name_the_setting(overrides, err, msg):
    with pytest.raises(err, match=msg):
        EvalConfig(estimator=overrides)
