"""The settings of the pose stage, each declared once: :class:`EstimatorConfig` (the estimator's) and
:class:`TemplateConfig` (how a template is built).

Each field is declared with :func:`setting`: its default, what it does (the help the CLI shows and the class
docstring lists), its check, and whether the weights record it.  Settings are resolved once, LightGlue-style:

    the field's default  ->  the value recorded with the weights (their ``"inference"`` metadata)  ->  the user's

(:meth:`EstimatorConfig.for_model`, :meth:`TemplateConfig.for_model`).  The CLI generates its flags from these
fields (``posematcher.cli.add_config_flags``), so a new setting is one declaration here.  The weights file records
the settings its run was validated with (:func:`~posematcher.pose.weights.record_inference_settings`), under
the keys :func:`recorded_keys` lists.

Example:
    >>> EstimatorConfig().rotations
    (0.0,)
    >>> EstimatorConfig.for_model(None, crop_size=192).crop_size
    192
    >>> "template_points" in recorded_keys()
    True
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from ..checks import check_bool, check_choice, check_int, check_real
from ..data.geometry import check_angles
from ..grid import check_crop_size
from ..ops.cpu import PRECISIONS

__all__ = ["EstimatorConfig", "TemplateConfig", "REFINE_MODES", "SAMPLINGS", "ROBUST_PX", "setting", "recorded_keys",
           "recorded_settings", "check_overrides"]

REFINE_MODES = ("3d", "2d", "none")
SAMPLINGS = ("uniform", "fps")
# the final Huber refinement's scale for the network's matches (coarse cell centres), pixels, chosen on the
# validation benchmark (docs/training.md)
ROBUST_PX = 4.0


def setting(default: Any, help: str, check: Callable[[Any, str], Any], *, recorded: str | bool = False,
            flag: str | None = None, choices: tuple | None = None):
    """A settings field: ``default``; ``help`` (one paragraph: what it does, what special values mean); ``check(value,
    name)`` returns the value normalised or raises a ValueError naming ``name``; ``recorded``: True (or the metadata
    key) when the weights record it; ``flag``: the CLI flag without dashes (default: the field name with dashes);
    ``choices``: the allowed values (the CLI's choices)."""
    return field(default=default, metadata={"help": help, "check": check, "recorded": recorded, "flag": flag,
                                            "choices": choices})


def _pos_int(v, n):
    return check_int(v, n, min=1)


def _nonneg_int(note):
    return lambda v, n: check_int(v, n, min=0, note=note)


def _nonneg_real(note):
    return lambda v, n: check_real(v, n, min=0, note=note)


def _pos_real(v, n):
    return check_real(v, n, min=0, min_open=True)


def _choice(choices):
    return lambda v, n: check_choice(v, n, choices)


def _angles(v, n):
    return check_angles(v, n)


def _angles_or_off(v, n):
    return () if isinstance(v, (tuple, list)) and len(v) == 0 else check_angles(v, n)


def _odd_window(v, n):
    w = check_int(v, n, min=0, note="0: off, else odd >= 3")
    if w and (w < 3 or w % 2 == 0):
        raise ValueError(f"{n}: expected 0 (off) or an odd int >= 3, got {v!r}")
    return w


class _Settings:
    """What :class:`EstimatorConfig` and :class:`TemplateConfig` share: the field checks, the merge with the
    weights' recorded settings, the CLI's view of the fields."""

    def _check_fields(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, f.metadata["check"](getattr(self, f.name), f.name))

    @classmethod
    def recorded_fields(cls) -> dict[str, str]:
        """``{field name: metadata key}`` of the fields the weights record."""
        out = {}
        for f in dataclasses.fields(cls):
            rec = f.metadata["recorded"]
            if rec:
                out[f.name] = f.name if rec is True else rec
        return out

    @classmethod
    def for_model(cls, model=None, **changes):
        """The settings resolved once: the defaults, then those recorded with ``model``'s weights (its
        ``inference`` attribute: :func:`recorded_settings`), then ``changes`` (TypeError for an unknown name)."""
        check_overrides(cls, changes, cls.__name__)
        rec = recorded_settings(model)
        base = {name: rec[key] for name, key in cls.recorded_fields().items() if key in rec}
        return cls(**{**base, **changes})

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        return {f.name: f.default for f in dataclasses.fields(cls)}


def _document(cls):
    """Appends the fields' help to the class docstring (``Attributes:``)."""
    import textwrap

    lines = [textwrap.fill(f"{f.name}: {f.metadata['help']}" + (" Recorded with the weights." if f.metadata["recorded"]
                                                                 else ""), 112, initial_indent=" " * 8,
                           subsequent_indent=" " * 12) for f in dataclasses.fields(cls)]
    cls.__doc__ = (cls.__doc__ or "").rstrip() + "\n\n    Attributes:\n" + "\n".join(lines) + "\n"
    return cls


@_document
@dataclass(frozen=True)
class EstimatorConfig(_Settings):
    """Inference settings of :class:`~posematcher.pose.PoseEstimator` (the network's own settings live in its
    config).  The defaults here apply where the weights record none (:meth:`for_model`)."""
    crop_size: int = setting(256, "side of the square query crop, pixels (a multiple of 8).", check_crop_size,
                             recorded=True)
    crop_pad: float = setting(1.5, "the crop is the box's longer side times this (training's dynamic zoom-in).",
                              _pos_real, recorded=True)
    reproj_px: float = setting(8.0, "PnP RANSAC inlier threshold, crop pixels (a coarse cell is 8 px).", _pos_real)
    robust_px: float = setting(ROBUST_PX, "scale of the PnP pose's final Huber refinement over the matches within "
                               "twice reproj_px, crop pixels (0: off).", _nonneg_real("0: off"))
    subcell_temperature: float = setting(
        0.0, "> 0: each coarse keypoint moves to the softmax-weighted mean of the 3 x 3 query cells around its cell, "
        "weighted by their coarse similarity to the matched point over this temperature (0: the cell centre).",
        _nonneg_real("0: off"))
    merge_deg: float = setting(
        20.0, "when the two best candidates' PnP poses agree (rotations within this many degrees, translations "
        "within merge_trans of the distance), one PnP on the union of their inliers gives the pose (not with "
        "refine 3d; 0: off).", _nonneg_real("0: off"))
    merge_trans: float = setting(0.1, "the translation tolerance of the candidate merge, a fraction of the distance.",
                                 _nonneg_real("0: off"))
    ransac_iters: int = setting(1000, "PnP RANSAC iterations.", _pos_int)
    ransac_confidence: float = setting(0.999, "PnP RANSAC confidence, in (0, 1).",
                                       lambda v, n: check_real(v, n, min=0, max=1, min_open=True, max_open=True))
    refine: str = setting("3d", "after PnP: 3d (the 3D refinement, the paper's best), 2d (PnP on the 2D fine "
                          "matcher's keypoints; the network needs fine.enabled) or none (PnP on the coarse matches).",
                          _choice(REFINE_MODES), recorded=True, choices=REFINE_MODES)
    seed: int = setting(0, "RANSAC's random seed.", _nonneg_int(""), flag="ransac-seed")
    cache_object: bool = setting(True, "compute the template's query-independent network work (3D position "
                                 "encoding, the first IO-Layer's object side) once and reuse it for every query "
                                 "(same results; ~7 x Cc floats a template point).", check_bool)
    precision: str = setting("fp32", "the network's precision: fp32, bf16 (CPU autocast: convolutions and linear "
                             "layers in bf16; attention, matching, pruning and refinement geometry in fp32) or auto "
                             "(bf16 only where the CPU has native bf16: AMX / AVX512-BF16; elsewhere bf16 is "
                             "emulated and slower than fp32).", _choice(PRECISIONS), choices=PRECISIONS)
    retrieval_views: int = setting(
        0, "0: match the whole template (the paper). K > 0: two passes, the first over the whole template scores "
        "each reference view by the pruning confidence of its surviving points, the second matches the points of "
        "the K best views only (with rotated template copies: the K best views of one roll).",
        _nonneg_int("0: the whole template"), recorded=True)
    rotations: tuple[float, ...] = setting(
        (0.0,), "in-plane rotation hypotheses of the query crop, degrees (0: one pass, the paper); each runs the "
        "network, PnP and refinement on the crop rotated about its centre, the most PnP inliers win.",
        _angles, recorded=True)
    rotation_candidates: int = setting(
        0, "with view retrieval: only the N candidates (query rotation, template roll) whose first pass scores "
        "best go on to the second pass and PnP (0: all).", _nonneg_int("0: every candidate"), recorded=True)
    first_pass_points: int = setting(
        0, "with view retrieval: the first pass (which only ranks views and candidates) on N template points "
        "strided over the template (0: all).", _nonneg_int("0: the whole template"), recorded=True)
    first_pass_layers: int = setting(
        0, "with view retrieval: the first pass stops after K IO-Layers and ranks the views by that layer's "
        "pruning score (0: the whole network).", _nonneg_int("0: the whole network"), recorded=True)
    corr_window: int = setting(
        0, "0: PnP on the coarse cell centres (or the 2D fine matcher's keypoints). Odd W >= 3: each coarse "
        "keypoint moves to the soft-argmax of the correlation of its template point's fine feature with the "
        "query's fine map over W x W pixels (not with refine 2d).", _odd_window, recorded=True)
    corr_temperature: float = setting(0.1, "the softmax temperature of corr_window (> 0).", _pos_real,
                                      recorded=True)
    depth_calibration: float = setting(
        1.0, "the final pose's translation times this (> 0; 1: off): the weights' calibration of their depth bias "
        "(the projected centre stays, the image size changes by 1 / this; R_init, t_init keep the uncorrected "
        "pose).", _pos_real, recorded=True)
    roll_refine: tuple[float, ...] = setting(
        (), "with view retrieval and rotated template copies: the best pose's residual roll against its "
        "reference view is taken out, one rolled crop and second pass per offset here, degrees, competing with "
        "the candidates (empty: off; 0: one crop at the residual).", _angles_or_off, recorded=True)

    localise_points: int = setting(
        8192, "without a box: template points (strided over views and rolls) the localisation pass matches the "
        "whole image against, at match threshold 0.", _pos_int)
    localise_size: int = setting(
        640, "without a box: the localisation pass runs on the image scaled so its longer side is at most this "
        "(pixels, a multiple of 8).", check_crop_size)
    localise_radius: int = setting(
        12, "without a box: the matches within this many coarse cells of the density peak of the localisation "
        "pass's matches give its PnP, whose projected model is the first box.", _pos_int)
    localise_rounds: int = setting(
        1, "without a box: times the box is re-framed from the pose estimated in it (the projected model) and the "
        "pose estimated again (0: the localised box's pose).", _nonneg_int(""))

    def __post_init__(self) -> None:
        self._check_fields()
        if self.corr_window and self.refine == "2d":
            raise ValueError("corr_window: the correlation refinement replaces the 2D fine matcher's keypoints; "
                             "use one of corr_window > 0 and refine='2d'")


@_document
@dataclass(frozen=True)
class TemplateConfig(_Settings):
    """How :func:`~posematcher.pose.build_template` builds a template from reference views.  The defaults here
    apply where the weights record none (:meth:`for_model`)."""
    max_points: int = setting(16384, "the template's point budget (the paper: 16k), spread evenly over the views.",
                              _pos_int, recorded="template_points", flag="points")
    crop_size: int = setting(256, "side of the square reference crop, pixels (a multiple of 8).", check_crop_size,
                             recorded="template_crop", flag="template-crop")
    crop_pad: float = setting(1.2, "the reference crop is the mask box times this.", _pos_real,
                              recorded="template_crop_pad", flag="template-crop-pad")
    rotations: tuple[float, ...] = setting(
        (0.0,), "in-plane rotated copies of every reference crop, degrees (0: none, the paper); keypoints a turned "
        "crop cuts off are left out of that copy.", lambda v, n: check_angles(v, n, distinct=True),
        recorded="template_rotations", flag="template-rotations")
    sampling: str = setting("uniform", "keypoint sampling in each view's mask: uniform (random mask pixels) or fps "
                            "(farthest-point).", _choice(SAMPLINGS), choices=SAMPLINGS, flag="sampling")
    view_percent: float = setting(100.0, "percentage of the reference views used, farthest-point over "
                                  "orientations (the paper's template-count ablation: 10/25/50/75/100).",
                                  lambda v, n: check_real(v, n, min=0, max=100, min_open=True),
                                  flag="template-percent")
    seed: int = setting(0, "the keypoint sampling's random seed.", _nonneg_int(""), flag="template-seed")
    batch_size: int = setting(8, "reference crops per backbone call.", _pos_int, flag="template-batch")

    def __post_init__(self) -> None:
        self._check_fields()


def recorded_keys() -> dict[str, tuple[type, str]]:
    """``{metadata key: (settings class, field name)}`` of every setting the weights may record."""
    return {key: (cls, name) for cls in (EstimatorConfig, TemplateConfig)
            for name, key in cls.recorded_fields().items()}


def recorded_settings(model=None) -> dict[str, Any]:
    """The settings recorded with ``model``'s weights (its ``inference`` attribute, ``{}`` without one), keys of
    :func:`recorded_keys` only (others are ignored), lists as tuples."""
    rec = dict(getattr(model, "inference", None) or {})
    keys = recorded_keys()
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in rec.items() if k in keys}


def check_overrides(cls, overrides: Mapping[str, Any] | None, name: str) -> dict[str, Any]:
    """``overrides`` (field -> value of the settings class ``cls``) as a dict with its values checked and
    normalised by ``cls``'s own checks; TypeError naming ``name`` for a non-mapping or an unknown field."""
    if overrides is None:
        return {}
    if not isinstance(overrides, Mapping):
        raise TypeError(f"{name}: expected a mapping of {cls.__name__} fields to values, got "
                        f"{type(overrides).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(set(overrides) - set(names))
    if bad:
        raise TypeError(f"{name}: unknown settings {bad} (expected some of {names})")
    ok = cls(**overrides)                       # the field checks, their messages
    return {k: getattr(ok, k) for k in overrides}
