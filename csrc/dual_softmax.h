// Streaming dual-softmax matcher (LoFTR's coarse matching) that never materialises the N x M score matrix.
//
// Inputs (C-contiguous, row-major; T = float or double, one dtype for all floating inputs):
//   feat_i  T    [B, N, C]   image token features
//   feat_o  T    [B, M, C]   object point features
//   mask_i  bool [B, N]      True = valid token (nullptr: all valid)
//   mask_o  bool [B, M]      True = valid point (nullptr: all valid)
// Similarity:  scale = SqrtDim: S = <f_i, f_o> / C / temperature          (LoFTR: both features / sqrt(C))
//              scale = Cosine:  S = <f_i/|f_i|, f_o/|f_o|> / temperature  (norms clamped below at 1e-12, as
//                                                                          torch.nn.functional.normalize)
// P = softmax over o of S (rows) * softmax over i of S (columns), computed over the valid entries only;
// masked entries have P = 0 and a batch with no valid token or no valid point has P = 0 everywhere.
// Outputs:
//   obj_score T [B, M]        obj_score[b, o] = sum_i P[b, i, o]   (the caller allocates it)
//   matches                   every (b, i, o) that is a mutual argmax of P (ties: the lowest index, as
//                             torch.argmax) with P >= threshold and P > 0, sorted by (b, i); conf = P there.
//
// Algorithm (per batch): the valid rows are cut into stripes of h <= 64 rows; a stripe's S (h x M, in column
// blocks computed by an Eigen GEMM) is kept in a per-thread buffer, which gives the exact row log-sum-exps; the
// column statistics (online max / sum of exp, sum of P, argmax of P) are accumulated per chunk of stripes and
// merged in chunk order.  Row argmaxes: with threshold >= ~1/63 a row's match can only be a column with
// softmax_row >= threshold, and there are at most 1/threshold of them, so they are kept as candidates during
// the one GEMM pass; with a smaller threshold a second GEMM pass recomputes the stripes that hold some column's
// argmax (bit-identical S).  Statistics and argmaxes are computed in the log domain relative to running maxima,
// so |S| up to the overflow bound below stays finite (no exp overflows); conf is softmax_row * softmax_col as the
// reference computes it (underflows to 0 where the reference's does).
// Extra memory (values): M * C (fo packed once per batch for the GEMM) + M * (5 * 16 + 64 * threads) (column
// accumulators of 16 chunks, a 64-row stripe per thread) + N / threshold (candidates): independent of N * M
// (measured peak memory: bench/README.md, bench/bm_dual_softmax.py).
//
// Determinism: stripes and chunks depend on N, M and the masks only, never on num_threads, so the results are
// bit-identical for any thread count; argmax ties go to the lowest index.
//
// Errors (std::invalid_argument, a ValueError in Python): the bound on |S| that guarantees no overflow,
//   SqrtDim: max_i |f_i| * max_o |f_o| * max(1, 1/(C*temperature)) <= max(T) / 8,
//   Cosine:  max_o |f_o| <= max(T) / 8 and 1e12 / temperature <= max(T) / 8,
// is exceeded (for float32 with C = 256 and temperature 0.1: |x| up to ~1e18; |x| <= 1e4 gives |S| <= ~1e9).
#pragma once

#include <cstdint>
#include <vector>

namespace pm {

enum class SimilarityScale { SqrtDim, Cosine };

struct DualSoftmaxParams {
  int64_t B = 0, N = 0, M = 0, C = 0;
  double temperature = 0.1;
  double threshold = 0.1;                              // the defaults: the model's coarse matching
  SimilarityScale scale = SimilarityScale::Cosine;     // (posematcher.model.config.CoarseConfig)
  int num_threads = 0;  // <= 0: the OpenMP default
};

template <typename T>
struct DualSoftmaxMatches {
  std::vector<int64_t> batch, idx_i, idx_o;
  std::vector<T> conf;
};

// Lanes of the explicit-SIMD element-wise passes this build uses (16 with AVX-512 or -DPM_DS_LANES=16, else 8).
int dual_softmax_lanes();

// Throws std::invalid_argument when the similarity could overflow T (see the bound above).
template <typename T>
void dual_softmax_check_range(const T* feat_i, const T* feat_o, const DualSoftmaxParams& p);

// Runs the matcher (calls dual_softmax_check_range first); obj_score has B * M entries.
template <typename T>
void dual_softmax_match(const T* feat_i, const T* feat_o, const bool* mask_i, const bool* mask_o,
                        const DualSoftmaxParams& p, T* obj_score, DualSoftmaxMatches<T>* out);

extern template void dual_softmax_check_range<float>(const float*, const float*, const DualSoftmaxParams&);
extern template void dual_softmax_check_range<double>(const double*, const double*, const DualSoftmaxParams&);
extern template void dual_softmax_match<float>(const float*, const float*, const bool*, const bool*,
                                               const DualSoftmaxParams&, float*, DualSoftmaxMatches<float>*);
extern template void dual_softmax_match<double>(const double*, const double*, const bool*, const bool*,
                                                const DualSoftmaxParams&, double*, DualSoftmaxMatches<double>*);

}  // namespace pm
