// Linear attention (Katharopoulos et al. 2020, LoFTR's form) and the IO-Layer's fused four-way attention:
// forward and backward kernels over raw C-contiguous buffers (validation lives in bindings.cpp).
//
// Layout (LoFTR, heads interleaved): queries q [B, L, H, D], keys k [B, S, H, D], values v [B, S, H, Dv],
// element (b, l, h, d) at ((b * L + l) * H + h) * D + d.  Masks q_mask [B, L], kv_mask [B, S] (bool, True =
// valid, nullptr = all valid).  With phi(x) = elu(x) + 1 = max(x, 0) + exp(min(x, 0)):
//
//     out[b, l, h] = phi(q_l)^T KV / (phi(q_l) . Ksum + eps),   KV = sum_s phi(k_s) v_s^T,  Ksum = sum_s phi(k_s)
//
// over valid s; masked query rows give zero output rows (and zero gradients), masked keys/values contribute
// nothing (and get zero gradients).
//
// Saved state: `kv` [B, H, D, Dv + 1] holds, per (b, h), the augmented matrix [KV | Ksum] (row d = KV[d, :],
// then Ksum[d]).  The forward writes it; the backward reads it (and the forward outputs) instead of redoing
// the key reduction.  phi(q), phi(k) are recomputed in the backward (cheap, saves memory).
//
// dtype T: float or double.  float32 products run in float within chunks of 128 tokens; the reductions over
// the sequence (KV, Ksum and their gradients) accumulate chunk partials in double.
//
// Threads: OpenMP over chunks of tokens (all heads of a chunk together, token-major, so memory is read
// sequentially), `num_threads` > 0 as given, <= 0 for the OpenMP default.  Products are Eigen GEMMs
// (single-threaded: EIGEN_DONT_PARALLELIZE).  Results do not depend on the thread count (reductions are
// summed in a fixed order).  The kernels touch no Python object and may run with the GIL released.
//
// Validation: the caller checks shapes, dtypes, contiguity (bindings.cpp).  The NaN/Inf check of the large
// inputs is fused into the kernels (each chunk is checked while it is in cache, saving a full pass over
// memory): each function returns a bit set of the inputs that hold a NaN or Inf (bit i = the i-th
// floating-point pointer argument, masks not counted, 0 = all finite); the outputs are then unspecified.
// The saved `kv` inputs of the backward are NOT checked (small; the caller checks them).
#pragma once

#include <cstdint>

namespace pm {

// Linear attention forward: out [B, L, H, Dv], kv [B, H, D, Dv + 1] (see above).  Bits: q 0, k 1, v 2.
template <typename T>
uint32_t linear_attention_forward(const T* q, const T* k, const T* v, const bool* q_mask, const bool* kv_mask,
                              int64_t B, int64_t L, int64_t S, int64_t H, int64_t D, int64_t Dv, T eps, T* out,
                              T* kv, int num_threads);

// Linear attention backward: from the forward's inputs, its `out` and `kv`, and grad_out [B, L, H, Dv],
// writes dq [B, L, H, D], dk [B, S, H, D], dv [B, S, H, Dv].  Bits: q 0, k 1, v 2, out 3, grad_out 5.
template <typename T>
uint32_t linear_attention_backward(const T* q, const T* k, const T* v, const bool* q_mask, const bool* kv_mask,
                               const T* out, const T* kv, const T* grad_out, int64_t B, int64_t L, int64_t S,
                               int64_t H, int64_t D, int64_t Dv, T eps, T* dq, T* dk, T* dv, int num_threads);

// IO-Layer forward.  Image q_i, k_i [B, N, H, D], v_i [B, N, H, Dv]; object q_o, k_o [B, M, H, D],
// v_o [B, M, H, Dv]; mask_i [B, N], mask_o [B, M] (nullable).  Writes
//   self_i  = LA(q_i, k_i, v_i) [B, N, H, Dv]     cross_i = LA(q_i, k_o, v_o) [B, N, H, Dv]
//   self_o  = LA(q_o, k_o, v_o) [B, M, H, Dv]     cross_o = LA(q_o, k_i, v_i) [B, M, H, Dv]
// and kv_i, kv_o [B, H, D, Dv + 1]; phi(q), phi(k), KV and Ksum of each modality are computed once, and
// each query block does one GEMM against [KV_self | Ksum_self | KV_cross | Ksum_cross].
// Bits: q_i 0, k_i 1, v_i 2, q_o 3, k_o 4, v_o 5.
template <typename T>
uint32_t io_attention_forward(const T* q_i, const T* k_i, const T* v_i, const T* q_o, const T* k_o, const T* v_o,
                          const bool* mask_i, const bool* mask_o, int64_t B, int64_t N, int64_t M, int64_t H,
                          int64_t D, int64_t Dv, T eps, T* self_i, T* cross_i, T* self_o, T* cross_o, T* kv_i,
                          T* kv_o, int num_threads);

// IO-Layer backward.  Gradients g_self_i, g_cross_i [B, N, H, Dv], g_self_o, g_cross_o [B, M, H, Dv]; any may be
// nullptr (= zero; that attention is skipped).  Writes dq_i, dk_i [B, N, H, D], dv_i [B, N, H, Dv],
// dq_o, dk_o [B, M, H, D], dv_o [B, M, H, Dv].  Bits: q_i 0 ... v_o 5, self_i 6, cross_i 7, self_o 8,
// cross_o 9, g_self_i 12, g_cross_i 13, g_self_o 14, g_cross_o 15.
template <typename T>
uint32_t io_attention_backward(const T* q_i, const T* k_i, const T* v_i, const T* q_o, const T* k_o, const T* v_o,
                           const bool* mask_i, const bool* mask_o, const T* self_i, const T* cross_i,
                           const T* self_o, const T* cross_o, const T* kv_i, const T* kv_o, const T* g_self_i,
                           const T* g_cross_i, const T* g_self_o, const T* g_cross_o, int64_t B, int64_t N,
                           int64_t M, int64_t H, int64_t D, int64_t Dv, T eps, T* dq_i, T* dk_i, T* dv_i, T* dq_o,
                           T* dk_o, T* dv_o, int num_threads);

}  // namespace pm
