"""Inference: object templates, the pose estimator, PnP and the SIFT baseline.

* :class:`Template` / :func:`build_template` -- the feature point cloud of an object from posed reference views.
* :class:`PoseEstimator` -> :class:`PoseResult` -- crop, network, PnP RANSAC, 3D refinement.
* :func:`solve_pnp` -- EPnP RANSAC + LM; :class:`SiftEstimator` -- the classical baseline.
* :class:`ReferenceViews`, :func:`select_views_fps` -- reference views and the template-count subset.
* :mod:`.weights` -- the shipped weights path, random initialisation, :func:`load_model`.
"""
from .estimator import REFINE_MODES, EstimatorConfig, PoseEstimator, PoseResult, zoom_crop
from .pnp import ROBUST_PX, PnPResult, solve_pnp
from .sift import SiftConfig, SiftEstimator
from .template import Template, build_template
from .views import ReferenceViews, View, select_views_fps
from .weights import DEFAULT_WEIGHTS, load_model

__all__ = ["Template", "build_template", "PoseEstimator", "PoseResult", "EstimatorConfig", "REFINE_MODES",
           "zoom_crop", "solve_pnp", "PnPResult", "ROBUST_PX", "SiftEstimator", "SiftConfig", "ReferenceViews", "View",
           "select_views_fps", "DEFAULT_WEIGHTS", "load_model"]
