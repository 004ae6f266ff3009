"""Type stubs of the compiled extension posematcher._core (one section per op)."""
from __future__ import annotations

import numpy as np
import numpy.typing as npt

has_openmp: bool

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
