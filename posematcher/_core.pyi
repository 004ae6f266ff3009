"""Type stubs of the compiled extension ``posematcher._core`` (csrc/bindings.cpp), and of its builds per x86-64
level, ``posematcher._core_baseline``, ``_core_avx2`` and ``_core_avx512``: the same functions
(``posematcher.ops._core`` loads one).

Arrays are NumPy arrays, C-contiguous, one floating dtype per call (float32 or float64, set by the first tensor
argument); masks are bool arrays (True = valid) or None.  Bad arguments raise TypeError / ValueError naming the
argument.  Each op has its own section below.
"""
from __future__ import annotations

import numpy as np
import numpy.typing as npt

has_openmp: bool
isa: str  # "native" (-march=native), "baseline", "avx2" or "avx512": the build's instruction-set level

# ---- pose_metrics ----
# Arrays: NumPy float32 or float64 (one dtype per call), C-contiguous, finite; results float64.
# num_threads <= 0: the OpenMP default.  TypeError: not an array / wrong dtype; ValueError: shape, NaN/Inf.

def pose_add(
    points: npt.NDArray[np.floating],  # [P, 3], P >= 1
    R_est: npt.NDArray[np.floating],  # [K, 3, 3]
    t_est: npt.NDArray[np.floating],  # [K, 3]
    R_gt: npt.NDArray[np.floating],  # [K, 3, 3]
    t_gt: npt.NDArray[np.floating],  # [K, 3]
    num_threads: int = 0,
) -> npt.NDArray[np.float64]: ...  # [K] ADD (BOP pose_error.add)

def pose_adds(
    points: npt.NDArray[np.floating],
    R_est: npt.NDArray[np.floating],
    t_est: npt.NDArray[np.floating],
    R_gt: npt.NDArray[np.floating],
    t_gt: npt.NDArray[np.floating],
    num_threads: int = 0,
) -> npt.NDArray[np.float64]: ...  # [K] ADD-S (BOP pose_error.adi), exact

class PointIndex:
    """Exact KD-tree over points [P, 3] (copied to float64); immutable, thread-safe."""

    kGridMinPoses: int  # grid=-1: the cell grid from this many poses on
    kOuterMinQueries: int  # grid=-1: the outer grid too from this many poses x points on
    def __init__(self, points: npt.NDArray[np.floating], leaf_size: int = 32) -> None: ...
    @property
    def num_points(self) -> int: ...
    @property
    def points(self) -> npt.NDArray[np.float64]: ...  # [P, 3], a copy in the original order
    def nearest(
        self, queries: npt.NDArray[np.floating], num_threads: int = 0
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]: ...  # ([Q], [Q])
    def adds(
        self,
        R_est: npt.NDArray[np.floating],
        t_est: npt.NDArray[np.floating],
        R_gt: npt.NDArray[np.floating],
        t_gt: npt.NDArray[np.floating],
        num_threads: int = 0,
    ) -> npt.NDArray[np.float64]: ...  # [K]
    def add(
        self,
        R_est: npt.NDArray[np.floating],
        t_est: npt.NDArray[np.floating],
        R_gt: npt.NDArray[np.floating],
        t_gt: npt.NDArray[np.floating],
        num_threads: int = 0,
    ) -> npt.NDArray[np.float64]: ...  # [K]

# ---- end pose_metrics ----


_F = npt.NDArray[np.floating]
_M = npt.NDArray[np.bool_] | None

# ---- linear_attention ----
# csrc/linear_attention.h.  Shapes: q [B, L, H, D], k [B, S, H, D], v [B, S, H, Dv]; IO-Layer image tensors
# [B, N, H, *], object tensors [B, M, H, *]; kv = the forward's saved [KV | Ksum] per head, [B, H, D, Dv + 1].
# num_threads <= 0: the OpenMP default.  The GIL is released while the kernels run.

def linear_attention_fwd(q: _F, k: _F, v: _F, q_mask: _M = None, kv_mask: _M = None, eps: float = 1e-6,
                         num_threads: int = 0) -> tuple[_F, _F]:
    """-> (out [B, L, H, Dv], kv [B, H, D, Dv + 1])."""

def linear_attention_bwd(q: _F, k: _F, v: _F, q_mask: _M, kv_mask: _M, out: _F, kv: _F, grad_out: _F,
                         eps: float = 1e-6, num_threads: int = 0) -> tuple[_F, _F, _F]:
    """-> (dq [B, L, H, D], dk [B, S, H, D], dv [B, S, H, Dv])."""

def io_attention_fwd(q_i: _F, k_i: _F, v_i: _F, q_o: _F, k_o: _F, v_o: _F, mask_i: _M = None, mask_o: _M = None,
                     eps: float = 1e-6, num_threads: int = 0) -> tuple[_F, _F, _F, _F, _F, _F]:
    """-> (self_i [B, N, H, Dv], cross_i [B, N, H, Dv], self_o [B, M, H, Dv], cross_o [B, M, H, Dv],
    kv_i, kv_o [B, H, D, Dv + 1])."""

def io_attention_bwd(q_i: _F, k_i: _F, v_i: _F, q_o: _F, k_o: _F, v_o: _F, mask_i: _M, mask_o: _M, self_i: _F,
                     cross_i: _F, self_o: _F, cross_o: _F, kv_i: _F, kv_o: _F, g_self_i: _F | None,
                     g_cross_i: _F | None, g_self_o: _F | None, g_cross_o: _F | None, eps: float = 1e-6,
                     num_threads: int = 0) -> tuple[_F, _F, _F, _F, _F, _F]:
    """Output gradients may be None (= zero).  -> (dq_i, dk_i, dv_i, dq_o, dk_o, dv_o)."""

# ---- end linear_attention ----


# ---- dual_softmax_match ----
def dual_softmax_match(
    feat_i: npt.NDArray[np.floating],  # [B, N, C]
    feat_o: npt.NDArray[np.floating],  # [B, M, C]
    temperature: float = 0.1,
    threshold: float = 0.1,
    mask_i: npt.NDArray[np.bool_] | None = None,  # [B, N]
    mask_o: npt.NDArray[np.bool_] | None = None,  # [B, M]
    scale: str = "cosine",  # or "sqrt_dim"
    num_threads: int = 0,
) -> tuple[
    npt.NDArray[np.int64],  # batch [K]
    npt.NDArray[np.int64],  # idx_i [K]
    npt.NDArray[np.int64],  # idx_o [K]
    npt.NDArray[np.floating],  # conf [K]
    npt.NDArray[np.floating],  # obj_score [B, M]
]: ...

# ---- topk_prune ----
def topk_prune(
    score: npt.NDArray[np.floating],  # [B, M], no NaN
    k: int,  # in [1, M]
    num_threads: int = 0,
) -> npt.NDArray[np.int64]: ...  # [B, k], ascending per row
