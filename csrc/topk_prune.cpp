// Top-k selection: see topk_prune.h.
#include "topk_prune.h"

#include <algorithm>
#include <functional>
#include <numeric>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace pm {

template <typename T>
void topk_prune(const T* score, int64_t B, int64_t M, int64_t k, int64_t* idx, int num_threads) {
  if (B <= 0 || k <= 0) return;
  if (k >= M) {
    for (int64_t b = 0; b < B; ++b) std::iota(idx + b * M, idx + (b + 1) * M, int64_t(0));
    return;
  }
  int nt = 1;
#ifdef _OPENMP
  nt = num_threads > 0 ? num_threads : omp_get_max_threads();
#endif
  // At least ~64k scores a thread (a 64k selection takes ~1 ms; below that threads cost more than they save).
  const int64_t grain = int64_t(1) << 16;
  nt = static_cast<int>(
      std::max<int64_t>(1, std::min<int64_t>({static_cast<int64_t>(nt), B, (B * M + grain - 1) / grain})));
  std::vector<T> buf(static_cast<size_t>(nt) * M);  // allocated here: nothing throws inside the parallel region

#pragma omp parallel for num_threads(nt) schedule(dynamic, 1)
  for (int64_t b = 0; b < B; ++b) {
    int tid = 0;
#ifdef _OPENMP
    tid = omp_get_thread_num();
#endif
    const T* s = score + b * M;
    T* v = buf.data() + static_cast<size_t>(tid) * M;
    std::copy(s, s + M, v);
    std::nth_element(v, v + (k - 1), v + M, std::greater<T>());
    const T t = v[k - 1];  // the k-th largest score
    int64_t above = 0;
    for (int64_t o = 0; o < M; ++o) above += s[o] > t;
    int64_t ties = k - above;  // how many scores == t to keep, lowest indices first
    int64_t* out = idx + b * k;
    int64_t n = 0;
    for (int64_t o = 0; o < M && n < k; ++o) {
      if (s[o] > t) {
        out[n++] = o;
      } else if (s[o] == t && ties > 0) {
        out[n++] = o;
        --ties;
      }
    }
  }
}

template void topk_prune<float>(const float*, int64_t, int64_t, int64_t, int64_t*, int);
template void topk_prune<double>(const double*, int64_t, int64_t, int64_t, int64_t*, int);

}  // namespace pm
