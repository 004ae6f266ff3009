// Top-k selection for PoseMatcher's object-point pruning.
//
// Inputs:  score T [B, M] (C-contiguous; T = float or double; +-inf allowed, no NaN), k in [1, M].
// Output:  idx int64 [B, k] (caller-allocated): per batch, the k points with the highest score, ties broken by
//          the lower index (the order "score descending, index ascending"), returned in ascending index order.
// Algorithm: O(M) per batch: std::nth_element on a copy of the scores finds the k-th largest value t; one scan in
//          index order then keeps every score > t and the first (k - #{score > t}) scores == t, which yields the
//          indices already sorted (no O(k log k) sort).  -0.0 and +0.0 compare equal (a tie, as in torch.sort).
// Parallel over the batch (OpenMP, num_threads <= 0: the default; at least 2^16 scores a thread); the result does
// not depend on the threads.
// The gather of the kept rows (and its backward) is done by the caller (torch.gather in posematcher.ops.prune).
#pragma once

#include <cstdint>

namespace pm {

template <typename T>
void topk_prune(const T* score, int64_t B, int64_t M, int64_t k, int64_t* idx, int num_threads);

extern template void topk_prune<float>(const float*, int64_t, int64_t, int64_t, int64_t*, int);
extern template void topk_prune<double>(const double*, int64_t, int64_t, int64_t, int64_t*, int);

}  // namespace pm
