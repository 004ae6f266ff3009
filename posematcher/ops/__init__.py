"""posematcher's kernels: typed wrappers over the C++ core (``posematcher._core``) with autograd, and the
pure-torch references they are tested against.  Every op takes ``backend="auto" | "core" | "torch"``.
"""
from ._core import CORE_ISA, HAS_CORE
from .attention import io_attention, io_attention_ref, linear_attention, linear_attention_ref
from .matching import Matches, dual_softmax_dense, dual_softmax_match, dual_softmax_match_ref, matches_from_dense
from .metrics import ModelIndex, accuracy_curve, add, add_or_adds, adds
from ._validate import is_non_finite_error
from .prune import num_kept, topk_prune, topk_prune_ref

__all__ = [
    "HAS_CORE", "CORE_ISA",
    "linear_attention", "linear_attention_ref", "io_attention", "io_attention_ref",
    "Matches", "dual_softmax_match", "dual_softmax_match_ref", "dual_softmax_dense", "matches_from_dense",
    "topk_prune", "topk_prune_ref", "num_kept",
    "add", "adds", "add_or_adds", "accuracy_curve", "ModelIndex", "is_non_finite_error",
]
