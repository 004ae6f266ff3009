// Streaming dual-softmax matcher: see dual_softmax.h for the contract, the algorithm and the bounds.
#include "dual_softmax.h"

#include <Eigen/Core>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <sstream>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

// The element-wise passes are bound by vector throughput: let GCC use full AVX-512 vectors where -march allows.
#if defined(__GNUC__) && !defined(__clang__) && defined(__AVX512F__)
#pragma GCC push_options
#pragma GCC target("prefer-vector-width=512")
#define PM_DS_POP_OPTIONS 1
#endif

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"  // wide vectors stay inside this file's inlined helpers: no ABI crossing
#endif

namespace pm {
namespace {

// Eigen's caches of blocking sizes are statics: initialise them once, before any thread uses Eigen.
const bool kEigenInit = (Eigen::initParallel(), true);

// Aligned allocator that leaves new elements uninitialised (every buffer is written before it is read): no serial
// zero-filling of the ~25 MB of buffers; their pages are first touched by the threads that fill them.
template <typename T>
struct UninitAllocator : Eigen::aligned_allocator<T> {
  using value_type = T;
  template <typename U>
  struct rebind {
    using other = UninitAllocator<U>;
  };
  UninitAllocator() = default;
  template <typename U>
  UninitAllocator(const UninitAllocator<U>&) noexcept {}
  template <typename U>
  void construct(U* p) noexcept(std::is_nothrow_default_constructible<U>::value) {
    ::new (static_cast<void*>(p)) U;
  }
  template <typename U, typename... Args>
  void construct(U* p, Args&&... args) {
    ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
  }
};
template <typename T>
using AVec = std::vector<T, UninitAllocator<T>>;
template <typename T>
using RowMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
// Index type of the per-column argmax: as wide as T, so that the SIMD loops mixing both vectorise well.
template <typename T>
using IdxT = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;

constexpr int64_t kMaxStripe = 64;    // rows of a stripe (a stripe's S is h x M, per thread)
constexpr int64_t kMaxChunks = 16;    // chunks of stripes with their own column accumulators (thread-count free)
constexpr int64_t kGemmCols = 1024;   // columns per GEMM call (the packed fo block stays in L2)
constexpr int64_t kColBlock = 512;    // columns per block of the column pass (its accumulators stay in L1)
constexpr int kMaxCand = 64;          // candidate columns per row for the one-pass path (threshold >= ~1/63)
constexpr double kCandSlack = 1e-3;   // log-domain margin of the candidate test (absorbs rounding)
constexpr double kNormEps = 1e-12;    // torch.nn.functional.normalize's eps

#define PM_DS_INLINE inline __attribute__((always_inline))

// n (integral values) as integers: a cast for a scalar, a lane-wise conversion for a vector.
template <typename XI, typename X>
PM_DS_INLINE XI to_int(X n) {
  if constexpr (std::is_arithmetic_v<X>) {
    return static_cast<XI>(n);
  } else {
    return __builtin_convertvector(n, XI);
  }
}

// exp(x), one implementation for a scalar X (with its integer XI) and for a vector of them (GCC / Clang vector
// extensions; Simd below), so a value never depends on whether, or in which lane, it was computed vectorised
// (argmax ties stay exact ties).  Used with x <= 0; below the smallest normal it returns 0.  float: Cephes expf
// (~1 ulp); double: degree-13 Taylor on |r| <= ln2/2 (~1-2 ulp).  Needs IEEE arithmetic (no -ffast-math, which
// would fold the rounding trick away).
template <typename X, typename XI>
PM_DS_INLINE X exp_f32(X x) {
  const X lo = X{} + -87.33654f, hi = X{} + 88.0f, zero = X{};
  X xc = x < lo ? lo : x;
  xc = xc > hi ? hi : xc;
  // Round to nearest by the 1.5 * 2^23 trick (std::floor would be a libm call in the vector loops).
  const X n = (xc * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  X r = xc - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  const X z = r * r;
  X y = X{} + 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * z + r + 1.0f;
  const XI bits = (to_int<XI>(n) + 127) << 23;
  X sc;
  std::memcpy(&sc, &bits, sizeof(X));
  return x < lo ? zero : y * sc;
}

template <typename X, typename XI>
PM_DS_INLINE X exp_f64(X x) {
  const X lo = X{} + -708.3964185322641, hi = X{} + 709.0, zero = X{};
  X xc = x < lo ? lo : x;
  xc = xc > hi ? hi : xc;
  const X n = (xc * 1.4426950408889634 + 6755399441055744.0) - 6755399441055744.0;
  X r = xc - n * 6.93147180369123816490e-01;
  r = r - n * 1.90821492927058770002e-10;
  X y = X{} + 1.0 / 6227020800.0;
  y = y * r + 1.0 / 479001600.0;
  y = y * r + 1.0 / 39916800.0;
  y = y * r + 1.0 / 3628800.0;
  y = y * r + 1.0 / 362880.0;
  y = y * r + 1.0 / 40320.0;
  y = y * r + 1.0 / 5040.0;
  y = y * r + 1.0 / 720.0;
  y = y * r + 1.0 / 120.0;
  y = y * r + 1.0 / 24.0;
  y = y * r + 1.0 / 6.0;
  y = y * r + 0.5;
  y = y * r + 1.0;
  y = y * r + 1.0;
  const XI bits = (to_int<XI>(n) + 1023) << 52;
  X sc;
  std::memcpy(&sc, &bits, sizeof(X));
  return x < lo ? zero : y * sc;
}

inline float exp_det(float x) { return exp_f32<float, int32_t>(x); }
inline double exp_det(double x) { return exp_f64<double, int64_t>(x); }

template <typename T>
constexpr T kNegInf = -std::numeric_limits<T>::infinity();

// Explicit SIMD for the element-wise passes over S (GCC / Clang vector extensions: the compiler lowers them to the
// widest vectors -march allows -- AVX-512, AVX2, or SSE2 pairs for portable wheels).  GCC's auto-vectoriser left
// these loops scalar in the parallel region (exp_det's clamps and the argmax selects), ~5x slower than the GEMM.
// kLanes is a multiple of the vector width on every target, and every entry of S goes through the same vector
// code (rows are padded to kLanes with -inf), so an entry's value never depends on where it sits.
// -DPM_DS_LANES=16 builds the AVX-512 lane count on any machine (the tests of that path on an AVX2 machine).
#if defined(PM_DS_LANES)
constexpr int64_t kLanes = PM_DS_LANES;
#elif defined(__AVX512F__)
constexpr int64_t kLanes = 16;
#else
constexpr int64_t kLanes = 8;
#endif
static_assert(kLanes == 4 || kLanes == 8 || kLanes == 16, "PM_DS_LANES: 4, 8 or 16 (Mp pads rows to 16)");

template <typename T>
struct Simd;
template <>
struct Simd<float> {
  typedef float V __attribute__((vector_size(kLanes * 4)));
  typedef int32_t VI __attribute__((vector_size(kLanes * 4)));
};
template <>
struct Simd<double> {
  typedef double V __attribute__((vector_size(kLanes * 8)));
  typedef int64_t VI __attribute__((vector_size(kLanes * 8)));
};

template <typename V, typename T>
PM_DS_INLINE V vload(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}
template <typename V, typename T>
PM_DS_INLINE void vstore(T* p, const V& v) {
  std::memcpy(p, &v, sizeof(V));
}
template <typename V, typename T>
PM_DS_INLINE V vsplat(T x) {
  return V{} + x;
}
template <typename T, typename V>
PM_DS_INLINE T vmax_lanes(const V& v) {
  T m = v[0];
  for (int64_t k = 1; k < kLanes; ++k) m = v[k] > m ? v[k] : m;
  return m;
}
template <typename T, typename V>
PM_DS_INLINE T vsum_lanes(const V& v) {  // pairwise, a fixed order
  V a = v;
  for (int64_t w = kLanes / 2; w >= 1; w /= 2)
    for (int64_t k = 0; k < w; ++k) a[k] += a[k + w];
  return a[0];
}

// exp_det on a vector: the same implementation.
PM_DS_INLINE Simd<float>::V vexp(Simd<float>::V x) { return exp_f32<Simd<float>::V, Simd<float>::VI>(x); }
PM_DS_INLINE Simd<double>::V vexp(Simd<double>::V x) { return exp_f64<Simd<double>::V, Simd<double>::VI>(x); }

inline int64_t round_lanes(int64_t n) { return (n + kLanes - 1) / kLanes * kLanes; }

// Stripe height for nv valid rows: at least ~8 stripes when there are few rows (parallelism), at most 64.
inline int64_t stripe_rows(int64_t nv) {
  const int64_t h = ((nv + 7) / 8 + 7) / 8 * 8;
  return std::clamp<int64_t>(h, 8, kMaxStripe);
}

// Per-batch, read-only context of the parallel passes.
template <typename T>
struct Ctx {
  using I = IdxT<T>;
  const T* fi = nullptr;  // [N, C] of this batch
  const T* fo = nullptr;  // [M, C]
  const bool* mo = nullptr;  // [M] or nullptr
  const T* colscale = nullptr;  // [M] cosine: 1 / (max(|f_o|, eps) * temperature)
  const T* packed_fo = nullptr;  // fo packed by pack_fo
  const I* rows = nullptr;  // [nv] valid rows, ascending
  int64_t N = 0, M = 0, C = 0, Mp = 0, nv = 0, h = 0;
  T alpha = 1;
  bool cosine = false, contiguous_rows = false, one_pass = false;
  T cand_lo = 0;  // candidate test: (S - m_r) - ls_r >= cand_lo
  int kc = 0;     // candidate capacity per row
  // pass-1 outputs, indexed by global row
  T* row_m = nullptr;
  T* row_ls = nullptr;
  T* row_s = nullptr;  // sum of exp(S - row_m)
  I* cand_o = nullptr;
  T* cand_s = nullptr;
  int* cand_n = nullptr;
};

// Column accumulators of one chunk, relative to the running column max m: s = sum exp(S - m),
// s2 = sum exp(S - m) * softmax_row, v = max (S - m) + log softmax_row (log P + const) at row idx.
template <typename T>
struct ColAcc {
  T* m;
  T* s;
  T* s2;
  T* v;
  IdxT<T>* idx;
};

template <typename T>
struct Work {
  AVec<T> S, cm, A, B, mr, sr, ls, mns, l1, l2, u;
  Work(int64_t h, int64_t Mp, int64_t C)
      : S(h * Mp), cm(Mp), A(h * std::max<int64_t>(C, 1)), B(h * std::max<int64_t>(C, 1)), mr(h), sr(h), ls(h),
        mns(kColBlock), l1(kColBlock), l2(kColBlock), u(kGemmCols) {}
};

// Rows rows[0..hh) of feat_i as a row-major hh x C block: a view when possible, else gathered (and normalised).
template <typename T>
const T* load_rows(const Ctx<T>& c, const IdxT<T>* rows, int64_t hh, bool contiguous, Work<T>& w) {
  if (contiguous && !c.cosine) return c.fi + static_cast<int64_t>(rows[0]) * c.C;
  for (int64_t r = 0; r < hh; ++r) {
    const T* src = c.fi + static_cast<int64_t>(rows[r]) * c.C;
    T* dst = w.A.data() + r * c.C;
    if (c.cosine) {
      double n2 = 0;
#pragma omp simd reduction(+ : n2)
      for (int64_t k = 0; k < c.C; ++k) n2 += static_cast<double>(src[k]) * src[k];
      const T inv = static_cast<T>(1.0 / std::max(std::sqrt(n2), kNormEps));
      for (int64_t k = 0; k < c.C; ++k) dst[k] = src[k] * inv;
    } else {
      std::memcpy(dst, src, sizeof(T) * c.C);
    }
  }
  return w.A.data();
}

// The similarity GEMM.  S (h x M, row-major, row stride Mp) is Eigen's column-major S^T = fo * fi_stripe^T, so
// fo is Eigen's left operand: it is packed once per batch (pack_fo) and every stripe only packs its h x C rows
// (pack_stripe), then gebp_kernel runs per column block.  This is Eigen's own GEMM (general_matrix_matrix_product
// does the same packing and kernel calls) without re-packing fo for each stripe, which cost ~20% of the time.
// (Eigen < 3.4, or -DPM_DS_NO_PREPACK: the plain Eigen product per block, which re-packs fo for each stripe.)
#if EIGEN_VERSION_AT_LEAST(3, 4, 0) && !defined(PM_DS_NO_PREPACK)
#define PM_DS_PREPACKED 1
template <typename T>
struct Gemm {
  using Index = Eigen::Index;
  using Traits = Eigen::internal::gebp_traits<T, T>;
  using LhsMapper = Eigen::internal::const_blas_data_mapper<T, Index, Eigen::RowMajor>;
  using RhsMapper = Eigen::internal::const_blas_data_mapper<T, Index, Eigen::ColMajor>;
  using ResMapper = Eigen::internal::blas_data_mapper<T, Index, Eigen::ColMajor>;
  Eigen::internal::gemm_pack_lhs<T, Index, LhsMapper, Traits::mr, Traits::LhsProgress,
                                 typename Traits::LhsPacket4Packing, Eigen::RowMajor>
      pack_lhs;
  Eigen::internal::gemm_pack_rhs<T, Index, RhsMapper, Traits::nr, Eigen::ColMajor> pack_rhs;
  Eigen::internal::gebp_kernel<T, T, Index, ResMapper, Traits::mr, Traits::nr, false, false> gebp;
};
#endif

// Packs fo [M, C] block by block (kGemmCols rows each) into packed (M * C values).
template <typename T>
void pack_fo(const T* fo, int64_t M, int64_t C, T* packed, int nt) {
#ifdef PM_DS_PREPACKED
  if (C == 0) return;
  const int64_t nb = (M + kGemmCols - 1) / kGemmCols;
#pragma omp parallel for num_threads(nt) schedule(dynamic, 1)
  for (int64_t j = 0; j < nb; ++j) {
    Gemm<T> g;
    const int64_t o0 = j * kGemmCols, wb = std::min(kGemmCols, M - o0);
    g.pack_lhs(packed + o0 * C, typename Gemm<T>::LhsMapper(fo + o0 * C, C), C, wb);
  }
#else
  (void)fo, (void)M, (void)C, (void)packed, (void)nt;
#endif
}

// Packs the stripe's rows A [hh, C] (row-major) as Eigen's right operand (C x hh, column-major).
template <typename T>
void pack_stripe(const Ctx<T>& c, const T* A, int64_t hh, Work<T>& w) {
#ifdef PM_DS_PREPACKED
  if (c.C == 0) return;
  Gemm<T> g;
  g.pack_rhs(w.B.data(), typename Gemm<T>::RhsMapper(A, c.C), c.C, hh);
#else
  (void)c, (void)A, (void)hh, (void)w;
#endif
}

// S[0..hh), columns [o0, o0 + wb) = the similarity (after pack_stripe); masked columns -> -inf when mask is set.
template <typename T>
void gemm_block(const Ctx<T>& c, const T* A, int64_t hh, int64_t o0, int64_t wb, Work<T>& w, bool mask) {
  T* S = w.S.data();
  for (int64_t r = 0; r < hh; ++r) std::fill(S + r * c.Mp + o0, S + r * c.Mp + o0 + wb, T(0));
  if (c.C > 0) {
#ifdef PM_DS_PREPACKED
    Gemm<T> g;
    typename Gemm<T>::ResMapper res(S + o0, c.Mp);
    g.gebp(res, c.packed_fo + o0 * c.C, w.B.data(), wb, c.C, hh, c.alpha);
#else
    using CMap = Eigen::Map<const RowMat<T>>;
    Eigen::Map<RowMat<T>, Eigen::Unaligned, Eigen::OuterStride<>> Sb(S + o0, hh, wb, Eigen::OuterStride<>(c.Mp));
    Sb.noalias() += c.alpha * (CMap(A, hh, c.C) * CMap(c.fo + o0 * c.C, wb, c.C).transpose());
#endif
  }
  (void)A;
  if (c.cosine) {
    const T* cs = c.colscale + o0;
    for (int64_t r = 0; r < hh; ++r) {
      T* row = S + r * c.Mp + o0;
#pragma omp simd
      for (int64_t o = 0; o < wb; ++o) row[o] *= cs[o];
    }
  }
  if (mask && c.mo) {
    const bool* mo = c.mo + o0;
    for (int64_t r = 0; r < hh; ++r) {
      T* row = S + r * c.Mp + o0;
#pragma omp simd
      for (int64_t o = 0; o < wb; ++o) row[o] = mo[o] ? row[o] : kNegInf<T>;
    }
  }
}

template <typename T>
void push_candidate(const Ctx<T>& c, int64_t g, IdxT<T> o, T x) {
  int& n = c.cand_n[g];
  IdxT<T>* co = c.cand_o + g * c.kc;
  T* cs = c.cand_s + g * c.kc;
  if (n < c.kc) {
    co[n] = o;
    cs[n] = x;
    ++n;
    return;
  }
  // Full (possible only through rounding): keep the kc largest S, lower index first among equals.
  int jm = 0;
  for (int j = 1; j < c.kc; ++j)
    if (cs[j] < cs[jm] || (cs[j] == cs[jm] && co[j] > co[jm])) jm = j;
  if (x > cs[jm]) {
    co[jm] = o;
    cs[jm] = x;
  }
}

// Pass 1 over one stripe (valid rows rows[r0 .. r0 + hh)): exact row LSEs, column statistics into acc, candidates.
template <typename T>
void stripe_pass(const Ctx<T>& c, int64_t r0, int64_t hh, Work<T>& w, const ColAcc<T>& acc) {
  using I = IdxT<T>;
  const int64_t M = c.M, Mp = c.Mp;
  const bool contiguous = c.contiguous_rows;
  const T* A = load_rows(c, c.rows + r0, hh, contiguous, w);
  pack_stripe(c, A, hh, w);
  T* S = w.S.data();
  T* cm = w.cm.data();
  T* mr = w.mr.data();
  T* sr = w.sr.data();
  T* ls = w.ls.data();
  using V = typename Simd<T>::V;
  using VI = typename Simd<T>::VI;
  std::fill(cm, cm + Mp, kNegInf<T>);
  std::fill(mr, mr + hh, kNegInf<T>);
  std::fill(sr, sr + hh, T(0));
  // The vector loops run to a multiple of kLanes: the padding columns [M, Mp) of S are -inf (exp -> 0, never a max).
  for (int64_t r = 0; r < hh; ++r) std::fill(S + r * Mp + M, S + (r + 1) * Mp, kNegInf<T>);

  // Stage 1: S by column blocks; online row max / sum of exp and the stripe's column max while the block is hot.
  for (int64_t o0 = 0; o0 < M; o0 += kGemmCols) {
    const int64_t wb = std::min(kGemmCols, M - o0), wv = round_lanes(wb);
    gemm_block(c, A, hh, o0, wb, w, true);
    T* cmb = cm + o0;
    for (int64_t r = 0; r < hh; ++r) {
      const T* row = S + r * Mp + o0;
      V bmv = vsplat<V>(kNegInf<T>);
      for (int64_t o = 0; o < wv; o += kLanes) {
        const V x = vload<V>(row + o);
        const V cv = vload<V>(cmb + o);
        bmv = x > bmv ? x : bmv;
        vstore(cmb + o, V(x > cv ? x : cv));
      }
      const T bm = vmax_lanes<T>(bmv);
      if (bm > mr[r]) {
        sr[r] *= exp_det(mr[r] - bm);
        mr[r] = bm;
      }
      if (mr[r] == kNegInf<T>) continue;
      const V mv = vsplat<V>(mr[r]);
      V sv = V{};
      for (int64_t o = 0; o < wv; o += kLanes) sv += vexp(vload<V>(row + o) - mv);
      sr[r] += vsum_lanes<T>(sv);
    }
  }
  for (int64_t r = 0; r < hh; ++r) {
    // Every valid row has a valid column (the caller skips batches without one): sr >= 1, mr finite.
    ls[r] = std::log(sr[r]);
    const int64_t g = c.rows[r0 + r];
    c.row_m[g] = mr[r];
    c.row_ls[g] = ls[r];
    c.row_s[g] = sr[r];
  }

  // Stage 2: column statistics, rescaled to the new running column max, block by block.
  const T cand_lo = c.cand_lo;
  T* mns = w.mns.data();
  T* l1 = w.l1.data();
  T* l2 = w.l2.data();
  const V zero = V{}, ninf = vsplat<V>(kNegInf<T>);
  for (int64_t o0 = 0; o0 < M; o0 += kColBlock) {
    const int64_t wb = std::min(kColBlock, M - o0), wv = round_lanes(wb);
    T* am = acc.m + o0;
    T* as = acc.s + o0;
    T* as2 = acc.s2 + o0;
    T* av = acc.v + o0;
    I* ai = acc.idx + o0;
    const T* cmb = cm + o0;
    for (int64_t o = 0; o < wv; o += kLanes) {
      const V mo = vload<V>(am + o);
      const V cmv = vload<V>(cmb + o);
      const V mn = cmv > mo ? cmv : mo;
      const V base = mn == ninf ? zero : mn;  // all rows masked so far: keep the sums at 0, no NaN
      const V d = mo - base;
      const V f = vexp(d);
      vstore(as + o, V(vload<V>(as + o) * f));
      vstore(as2 + o, V(vload<V>(as2 + o) * f));
      vstore(av + o, V(vload<V>(av + o) + d));
      vstore(am + o, mn);
      vstore(mns + o, base);
      vstore(l1 + o, zero);
      vstore(l2 + o, zero);
    }
    for (int64_t r = 0; r < hh; ++r) {
      const T* row = S + r * Mp + o0;
      // The stripe (h x M) is larger than L2 and the segments are short: fetch the next one ahead.
      const T* next = r + 1 < hh ? row + Mp : (o0 + kColBlock < M ? S + o0 + kColBlock : nullptr);
      if (next) {
        const int64_t nb = std::min<int64_t>(kColBlock, M - (r + 1 < hh ? o0 : o0 + kColBlock));
        for (int64_t j = 0; j < nb; j += 64 / static_cast<int64_t>(sizeof(T))) __builtin_prefetch(next + j);
      }
      const I gi = c.rows[r0 + r];
      const V mv = vsplat<V>(mr[r]), lv = vsplat<V>(ls[r]), clo = vsplat<V>(cand_lo);
      const VI giv = vsplat<VI>(gi);
      VI anyv = VI{};
      for (int64_t o = 0; o < wv; o += kLanes) {
        const V x = vload<V>(row + o);
        const V d = x - vload<V>(mns + o);
        const V e = vexp(d);
        const V rl = (x - mv) - lv;  // log softmax_row
        const V rr = vexp(rl);
        vstore(l1 + o, V(vload<V>(l1 + o) + e));
        vstore(l2 + o, V(vload<V>(l2 + o) + e * rr));
        const V t = d + rl;
        const V a = vload<V>(av + o);
        const VI up = t > a;
        vstore(av + o, V(up ? t : a));
        vstore(ai + o, VI(up ? giv : vload<VI>(ai + o)));
        anyv |= rl >= clo;
      }
      bool any = false;
      for (int64_t k = 0; k < kLanes; ++k) any |= anyv[k] != 0;
      if (c.one_pass && any) {
        const T m = mr[r], l = ls[r];
        for (int64_t o = 0; o < wb; ++o) {
          const T x = row[o];
          const T rl = (x - m) - l;
          if (rl >= cand_lo) push_candidate(c, gi, static_cast<I>(o0 + o), x);
        }
      }
    }
    for (int64_t o = 0; o < wv; o += kLanes) {
      vstore(as + o, V(vload<V>(as + o) + vload<V>(l1 + o)));
      vstore(as2 + o, V(vload<V>(as2 + o) + vload<V>(l2 + o)));
    }
  }
}

template <typename T>
void check_range_impl(const T* fi, const T* fo, const DualSoftmaxParams& p) {
  const double limit = static_cast<double>(std::numeric_limits<T>::max()) / 8;
  auto max_norm = [&](const T* x, int64_t rows) {  // in double: no overflow of the squares; O((N + M) C), serial
    double best = 0;
    for (int64_t r = 0; r < rows; ++r) {
      const T* xr = x + r * p.C;
      double n2 = 0;
#pragma omp simd reduction(+ : n2)
      for (int64_t k = 0; k < p.C; ++k) n2 += static_cast<double>(xr[k]) * static_cast<double>(xr[k]);
      best = std::max(best, n2);
    }
    return std::sqrt(best);
  };
  const char* dt = sizeof(T) == 4 ? "float32" : "float64";
  if (!(p.temperature > 0) || !std::isfinite(p.temperature)) {
    throw std::invalid_argument("temperature: expected a finite float > 0, got " + std::to_string(p.temperature));
  }
  const double no = max_norm(fo, p.B * p.M);
  std::ostringstream msg;
  if (p.scale == SimilarityScale::Cosine) {
    if (!(no <= limit) || !(1.0 / (kNormEps * p.temperature) <= limit)) {
      msg << "feat_o / temperature: the cosine similarity / temperature could overflow " << dt << " (max |f_o| = " << no
          << ", temperature = " << p.temperature << "; need max |f_o| and 1e12 / temperature <= " << limit << ")";
      throw std::invalid_argument(msg.str());
    }
    return;
  }
  if (p.C == 0) return;
  const double ni = max_norm(fi, p.B * p.N);
  const double alpha = 1.0 / (static_cast<double>(p.C) * p.temperature);
  const double bound = ni * no * std::max(1.0, alpha);
  if (!(bound <= limit)) {
    msg << "feat_i, feat_o: |<f_i, f_o>| / C / temperature could overflow " << dt << " (bound max|f_i| * max|f_o| * "
        << "max(1, 1/(C*temperature)) = " << bound << " > " << limit << "); rescale the features or use float64";
    throw std::invalid_argument(msg.str());
  }
}

template <typename T>
void match_impl(const T* feat_i, const T* feat_o, const bool* mask_i, const bool* mask_o, const DualSoftmaxParams& p,
                T* obj_score, DualSoftmaxMatches<T>* out) {
  using I = IdxT<T>;
  check_range_impl(feat_i, feat_o, p);
  const int64_t B = p.B, N = p.N, M = p.M, C = p.C;
  out->batch.clear();
  out->idx_i.clear();
  out->idx_o.clear();
  out->conf.clear();
  std::fill(obj_score, obj_score + B * M, T(0));
  if (B == 0 || N == 0 || M == 0) return;

  int nt = 1;
#ifdef _OPENMP
  nt = p.num_threads > 0 ? p.num_threads : omp_get_max_threads();
#endif
  const int64_t Mp = (M + 15) / 16 * 16;
  const int64_t h_max = stripe_rows(N);
  const int64_t max_stripes = (N + h_max - 1) / h_max;
  // Chunks per batch: min(stripes of its nv valid rows, kMaxChunks), and fewer valid rows can make more (shorter)
  // stripes than N rows do (N = 65, nv = 64: 5 stripes of 16 rows, 8 of 8), so size for kMaxChunks.
  const int64_t q_max = kMaxChunks;
  nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(nt, max_stripes)));

  const T thr = static_cast<T>(p.threshold);
  // One pass when a row's possible matches (softmax_row >= threshold) fit in kMaxCand candidates.
  const double cap = p.threshold > 0 ? std::exp(kCandSlack) / p.threshold : 1e300;
  const bool one_pass = cap + 1 <= kMaxCand;
  const int kc = one_pass ? static_cast<int>(std::floor(cap)) + 1 : 0;
  const T cand_lo = one_pass ? static_cast<T>(std::log(p.threshold) - kCandSlack) : std::numeric_limits<T>::infinity();

  std::vector<Work<T>> work;
  work.reserve(nt);
  for (int t = 0; t < nt; ++t) work.emplace_back(h_max, Mp, C);
  AVec<T> accT(static_cast<size_t>(q_max) * 4 * Mp);
  AVec<I> accI(static_cast<size_t>(q_max) * Mp);
  AVec<T> colscale(p.scale == SimilarityScale::Cosine ? Mp : 0);
#ifdef PM_DS_PREPACKED
  AVec<T> packed_fo(static_cast<size_t>(M) * C + 64);
#else
  AVec<T> packed_fo;
#endif
  AVec<T> col_m(Mp), col_ls(Mp), col_s(Mp), col_lp(Mp), col_ms(Mp), col_lss(Mp);
  std::fill(col_ms.begin() + M, col_ms.end(), T(0));  // padding columns of the second pass: u = -inf there
  std::fill(col_lss.begin() + M, col_lss.end(), std::numeric_limits<T>::infinity());
  AVec<I> col_idx(Mp);
  AVec<T> row_m(N), row_ls(N), row_s(N), row_conf(N);
  AVec<I> rows(N), row_best(N);
  std::vector<int> cand_n(N);
  AVec<I> cand_o(static_cast<size_t>(N) * kc);
  AVec<T> cand_s(static_cast<size_t>(N) * kc);
  std::vector<unsigned char> is_cand(N);

  for (int64_t b = 0; b < B; ++b) {
    const bool* mi = mask_i ? mask_i + b * N : nullptr;
    const bool* mo = mask_o ? mask_o + b * M : nullptr;
    T* obj = obj_score + b * M;
    int64_t nv = 0;
    for (int64_t i = 0; i < N; ++i)
      if (!mi || mi[i]) rows[nv++] = static_cast<I>(i);
    const int64_t mv = mo ? std::count(mo, mo + M, true) : M;
    if (nv == 0 || mv == 0) continue;  // no valid pair: P = 0, no matches

    Ctx<T> c;
    c.fi = feat_i + b * N * C;
    c.fo = feat_o + b * M * C;
    c.mo = mo;
    c.rows = rows.data();
    c.N = N;
    c.M = M;
    c.C = C;
    c.Mp = Mp;
    c.nv = nv;
    c.h = stripe_rows(nv);
    c.cosine = p.scale == SimilarityScale::Cosine;
    c.alpha = c.cosine || C == 0 ? T(c.cosine ? 1 : 0) : static_cast<T>(1.0 / (static_cast<double>(C) * p.temperature));
    c.contiguous_rows = nv == N;
    c.one_pass = one_pass;
    c.cand_lo = cand_lo;
    c.kc = kc;
    c.row_m = row_m.data();
    c.row_ls = row_ls.data();
    c.row_s = row_s.data();
    c.cand_o = cand_o.data();
    c.cand_s = cand_s.data();
    c.cand_n = cand_n.data();
    std::fill(cand_n.begin(), cand_n.end(), 0);
    // Dynamic schedules below: on a loaded machine a descheduled thread then costs its check-in, not its share.
    if (c.cosine) {
#pragma omp parallel for num_threads(nt) schedule(dynamic, 256)
      for (int64_t o = 0; o < M; ++o) {
        double n2 = 0;  // vectorised (a serial double chain: ~2.5 ms at M = 16384, C = 96)
#pragma omp simd reduction(+ : n2)
        for (int64_t k = 0; k < C; ++k) n2 += static_cast<double>(c.fo[o * C + k]) * c.fo[o * C + k];
        colscale[o] = static_cast<T>(1.0 / (std::max(std::sqrt(n2), kNormEps) * p.temperature));
      }
      c.colscale = colscale.data();
    }

    pack_fo(c.fo, M, C, packed_fo.data(), nt);
    c.packed_fo = packed_fo.data();

    const int64_t ns = (nv + c.h - 1) / c.h;
    const int64_t Q = std::min(ns, kMaxChunks);
    auto acc_of = [&](int64_t q) {
      T* base = accT.data() + q * 4 * Mp;
      return ColAcc<T>{base, base + Mp, base + 2 * Mp, base + 3 * Mp, accI.data() + q * Mp};
    };

    // Pass 1: chunks of consecutive stripes, each with its own accumulators (fixed by nv, not by threads).
#pragma omp parallel for num_threads(nt) schedule(dynamic, 1)
    for (int64_t q = 0; q < Q; ++q) {
      int tid = 0;
#ifdef _OPENMP
      tid = omp_get_thread_num();
#endif
      const ColAcc<T> acc = acc_of(q);
      std::fill(acc.m, acc.m + Mp, kNegInf<T>);
      std::fill(acc.s, acc.s + Mp, T(0));
      std::fill(acc.s2, acc.s2 + Mp, T(0));
      std::fill(acc.v, acc.v + Mp, kNegInf<T>);
      std::fill(acc.idx, acc.idx + Mp, I(-1));
      const int64_t s0 = q * ns / Q, s1 = (q + 1) * ns / Q;
      for (int64_t s = s0; s < s1; ++s) {
        const int64_t r0 = s * c.h;
        stripe_pass(c, r0, std::min(c.h, nv - r0), work[tid], acc);
      }
    }

    // Merge the chunks in order (earlier chunk = lower rows wins ties), per column.
#pragma omp parallel for num_threads(nt) schedule(dynamic, 1024)
    for (int64_t o = 0; o < M; ++o) {
      T m = kNegInf<T>;
      for (int64_t q = 0; q < Q; ++q) m = std::max(m, accT[q * 4 * Mp + o]);
      if (m == kNegInf<T>) {  // masked column
        col_m[o] = kNegInf<T>;
        col_idx[o] = -1;
        col_ms[o] = 0;
        col_lss[o] = std::numeric_limits<T>::infinity();
        obj[o] = 0;
        continue;
      }
      T s = 0, s2 = 0, vb = kNegInf<T>;
      I ib = -1;
      for (int64_t q = 0; q < Q; ++q) {
        const ColAcc<T> a = acc_of(q);
        if (a.m[o] == kNegInf<T>) continue;
        const T d = a.m[o] - m;
        const T f = exp_det(d);
        s += a.s[o] * f;
        s2 += a.s2[o] * f;
        const T vq = a.v[o] + d;
        if (vq > vb) {
          vb = vq;
          ib = a.idx[o];
        }
      }
      col_m[o] = m;
      col_ls[o] = std::log(s);
      col_s[o] = s;
      col_ms[o] = m;
      col_lss[o] = col_ls[o];
      col_idx[o] = ib;
      col_lp[o] = vb - col_ls[o];  // log P at the column argmax
      obj[o] = s2 / s;
    }

    // The confidence of a match, computed as the reference does (softmax_row * softmax_col, linear domain, the
    // same underflow), so that P == threshold cases (e.g. exact 1/k splits of tied scores) agree with it.
    auto conf_at = [&](int64_t g, I o, T x) {
      return (std::exp(x - row_m[g]) / row_s[g]) * (std::exp(x - col_m[o]) / col_s[o]);
    };

    // Row argmaxes (in the log domain) and mutual check.
    if (one_pass) {  // at most kc candidates a row: serial
      for (int64_t r = 0; r < nv; ++r) {
        const int64_t g = rows[r];
        row_best[g] = -1;
        const int n = cand_n[g];
        T bu = kNegInf<T>;
        I bo = -1;
        T bx = 0;
        for (int j = 0; j < n; ++j) {
          const I o = cand_o[g * kc + j];
          const T x = cand_s[g * kc + j];
          const T u = ((x - row_m[g]) - row_ls[g]) + ((x - col_m[o]) - col_ls[o]);
          if (u > bu || (u == bu && o < bo)) {
            bu = u;
            bo = o;
            bx = x;
          }
        }
        if (bo >= 0 && col_idx[bo] == static_cast<I>(g)) {
          const T pc = conf_at(g, bo, bx);
          if (pc >= thr && pc > 0) {
            row_best[g] = bo;
            row_conf[g] = pc;
          }
        }
      }
      for (int64_t r = 0; r < nv; ++r) {
        const int64_t g = rows[r];
        if (row_best[g] < 0) continue;
        out->batch.push_back(b);
        out->idx_i.push_back(g);
        out->idx_o.push_back(row_best[g]);
        out->conf.push_back(row_conf[g]);
      }
      continue;
    }

    // Small threshold: a second GEMM pass for the rows that are some eligible column's argmax (eligible: P at the
    // column argmax >= threshold, tested with a margin; the exact test is conf_at below).  It recomputes whole
    // pass-1 stripes (same rows, packing and blocks), so S is bit-identical to pass 1 and consistent with its
    // row / column statistics; stripes without such a row are skipped.
    std::fill(is_cand.begin(), is_cand.end(), 0);
    const T lp_lo = p.threshold > 0 ? static_cast<T>(std::log(p.threshold) - kCandSlack) : kNegInf<T>;
    for (int64_t o = 0; o < M; ++o) {
      if (col_idx[o] >= 0 && col_lp[o] >= lp_lo) is_cand[col_idx[o]] = 1;
    }
    std::vector<int64_t> stripes;
    for (int64_t s = 0; s < ns; ++s) {
      const int64_t r0 = s * c.h, r1 = std::min(nv, r0 + c.h);
      bool any = false;
      for (int64_t r = r0; r < r1 && !any; ++r) any = is_cand[rows[r]] != 0;
      if (any) stripes.push_back(s);
    }
    const int64_t ns2 = static_cast<int64_t>(stripes.size());
#pragma omp parallel for num_threads(nt) schedule(dynamic, 1)
    for (int64_t j = 0; j < ns2; ++j) {
      int tid = 0;
#ifdef _OPENMP
      tid = omp_get_thread_num();
#endif
      Work<T>& w = work[tid];
      const int64_t r0 = stripes[j] * c.h, hh = std::min(c.h, nv - r0);
      const T* A = load_rows(c, c.rows + r0, hh, c.contiguous_rows, w);
      pack_stripe(c, A, hh, w);
      T* S = w.S.data();
      T bu[kMaxStripe], bx[kMaxStripe];
      I bo[kMaxStripe];
      std::fill(bu, bu + hh, kNegInf<T>);
      std::fill(bx, bx + hh, T(0));
      std::fill(bo, bo + hh, I(-1));
      using V = typename Simd<T>::V;
      for (int64_t r = 0; r < hh; ++r) std::fill(S + r * Mp + M, S + (r + 1) * Mp, kNegInf<T>);  // padding
      for (int64_t o0 = 0; o0 < M; o0 += kGemmCols) {
        const int64_t wb = std::min(kGemmCols, M - o0), wv = round_lanes(wb);
        gemm_block(c, A, hh, o0, wb, w, true);
        const T* cms = col_ms.data() + o0;    // masked column: 0
        const T* clss = col_lss.data() + o0;  // masked column: +inf
        T* u = w.u.data();
        for (int64_t r = 0; r < hh; ++r) {
          const int64_t g = rows[r0 + r];
          if (!is_cand[g]) continue;
          const V rm = vsplat<V>(row_m[g]), rls = vsplat<V>(row_ls[g]);
          const T* row = S + r * Mp + o0;
          V mxv = vsplat<V>(kNegInf<T>);
          for (int64_t o = 0; o < wv; o += kLanes) {
            const V x = vload<V>(row + o);
            const V uo = ((x - rm) - rls) + ((x - vload<V>(cms + o)) - vload<V>(clss + o));  // log P + const
            vstore(u + o, uo);                                                                // masked: -inf
            mxv = uo > mxv ? uo : mxv;
          }
          const T mx = vmax_lanes<T>(mxv);
          if (mx > bu[r]) {
            int64_t o = 0;
            while (u[o] != mx) ++o;
            bu[r] = mx;
            bo[r] = static_cast<I>(o0 + o);
            bx[r] = row[o];
          }
        }
      }
      for (int64_t r = 0; r < hh; ++r) {
        const int64_t g = rows[r0 + r];
        row_best[g] = -1;
        if (is_cand[g] && bo[r] >= 0 && col_idx[bo[r]] == static_cast<I>(g)) {
          const T pc = conf_at(g, bo[r], bx[r]);
          if (pc >= thr && pc > 0) {
            row_best[g] = bo[r];
            row_conf[g] = pc;
          }
        }
      }
    }
    for (int64_t j = 0; j < ns2; ++j) {
      const int64_t r0 = stripes[j] * c.h, r1 = std::min(nv, r0 + c.h);
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t g = rows[r];
        if (row_best[g] < 0) continue;
        out->batch.push_back(b);
        out->idx_i.push_back(g);
        out->idx_o.push_back(row_best[g]);
        out->conf.push_back(row_conf[g]);
      }
    }
  }
}

}  // namespace

int dual_softmax_lanes() { return static_cast<int>(kLanes); }

template <typename T>
void dual_softmax_check_range(const T* feat_i, const T* feat_o, const DualSoftmaxParams& p) {
  check_range_impl(feat_i, feat_o, p);
}

template <typename T>
void dual_softmax_match(const T* feat_i, const T* feat_o, const bool* mask_i, const bool* mask_o,
                        const DualSoftmaxParams& p, T* obj_score, DualSoftmaxMatches<T>* out) {
  (void)kEigenInit;
  match_impl(feat_i, feat_o, mask_i, mask_o, p, obj_score, out);
}

template void dual_softmax_check_range<float>(const float*, const float*, const DualSoftmaxParams&);
template void dual_softmax_check_range<double>(const double*, const double*, const DualSoftmaxParams&);
template void dual_softmax_match<float>(const float*, const float*, const bool*, const bool*,
                                        const DualSoftmaxParams&, float*, DualSoftmaxMatches<float>*);
template void dual_softmax_match<double>(const double*, const double*, const bool*, const bool*,
                                         const DualSoftmaxParams&, double*, DualSoftmaxMatches<double>*);

}  // namespace pm

#ifdef PM_DS_POP_OPTIONS
#pragma GCC pop_options
#endif
