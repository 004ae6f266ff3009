# Type stubs of the compiled extension posematcher._core (csrc/bindings.cpp); one section an op.
# Arrays are NumPy ndarrays, C-contiguous, float32 or float64 (one dtype a call); bad input raises
# TypeError / ValueError naming the argument.  num_threads = 0 uses the OpenMP default.
import numpy as np
import numpy.typing as npt

# ---- dual_softmax_match ----
def dual_softmax_match(
    feat_i: npt.NDArray[np.floating],  # [B, N, C]
    feat_o: npt.NDArray[np.floating],  # [B, M, C]
    temperature: float = 0.1,
    threshold: float = 0.2,
    mask_i: npt.NDArray[np.bool_] | None = None,  # [B, N]
    mask_o: npt.NDArray[np.bool_] | None = None,  # [B, M]
    scale: str = "sqrt_dim",  # or "cosine"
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
