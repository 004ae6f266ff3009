"""Drop-in ``torch.nn`` modules over posematcher's kernels (:mod:`posematcher.ops`), ``torch.compile``-safe.

``LinearAttention`` replaces LoFTR's / kornia's module of the same name; ``IOAttention`` is the IO-Layer's fused
four-way attention; ``DualSoftmaxMatcher`` and ``TopKPrune`` wrap the coarse matcher and the pruning.
"""
from .dual_softmax_matcher import DualSoftmaxMatcher
from .io_attention import IOAttention
from .linear_attention import LinearAttention, swap_linear_attention
from .topk_prune import TopKPrune

__all__ = ["LinearAttention", "swap_linear_attention", "IOAttention", "DualSoftmaxMatcher", "TopKPrune"]
