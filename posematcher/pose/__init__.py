"""Inference: object templates, the pose estimator, PnP and the SIFT baseline.

* :class:`Template` / :func:`build_template` -- the feature point cloud of an object from posed reference views.
* :class:`PoseEstimator` -> :class:`PoseResult` -- crop, network, PnP RANSAC, 3D refinement.
* :class:`EstimatorConfig`, :class:`TemplateConfig` -- their settings, each declared once (:mod:`.config`).
* :func:`solve_pnp` -- EPnP RANSAC + LM; :class:`SiftEstimator` -- the classical baseline.
* :class:`ReferenceViews`, :func:`select_views_fps` -- reference views and the template-count subset.
* :mod:`.weights` -- the shipped weights path, random initialisation, :func:`load_model`.
"""
from .config import REFINE_MODES, ROBUST_PX, EstimatorConfig, TemplateConfig
from .estimator import PoseEstimator, PoseResult, zoom_crop
from .pnp import PnPResult, solve_pnp
from .sift import SiftConfig, SiftEstimator
from .template import Template, build_template
from .views import ReferenceViews, View, select_views_fps
from .weights import DEFAULT_WEIGHTS, load_model

__all__ = ["Template", "build_template", "PoseEstimator", "PoseResult", "EstimatorConfig", "TemplateConfig", "REFINE_MODES",
           "zoom_crop", "solve_pnp", "PnPResult", "ROBUST_PX", "SiftEstimator", "SiftConfig", "ReferenceViews", "View",
           "select_views_fps", "DEFAULT_WEIGHTS", "load_model"]
