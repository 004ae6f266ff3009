"""The PoseMatcher network (Castro & Kim, ICCV 2023), one module a file.

Build it with :func:`build_model`; :class:`PoseMatcher` documents the input/output dict keys
(docs/batch_format.md).  Importing this package sets no global torch flags.
"""
from .backbone import BasicBlock, ResNetFPN
from .build import build_model
from .coarse_matcher import CoarseMatcher
from .corr_refine import coarse_expectation, correlation_refine
from .config import (BackboneConfig, CoarseConfig, FineConfig, PoseMatcherConfig, RefinerConfig,
                     TransformerConfig)
from .encoder_layer import EncoderLayer
from .fine_matcher import FineMatcher
from .fine_preprocess import FinePreprocess
from .io_layer import IOLayer
from .onepose_layer import OnePoseLayer
from .patch_pnp import PatchPnPNet
from .pose_refinement import apply_refinement, project_centroid, refinement_targets
from .posematcher import PoseMatcher
from .position_encoding_2d import PositionEncodingSine2D
from .position_encoding_3d import PositionEncoding3D
from .refiner3d import Refiner3D

__all__ = [
    "build_model", "PoseMatcher",
    "PoseMatcherConfig", "BackboneConfig", "TransformerConfig", "CoarseConfig", "FineConfig", "RefinerConfig",
    "ResNetFPN", "BasicBlock", "PositionEncodingSine2D", "PositionEncoding3D", "EncoderLayer", "IOLayer",
    "OnePoseLayer", "CoarseMatcher", "FinePreprocess", "FineMatcher", "Refiner3D", "PatchPnPNet",
    "apply_refinement", "refinement_targets", "project_centroid", "correlation_refine", "coarse_expectation",
]
