// Linear attention / IO-Layer attention kernels (see linear_attention.h for shapes and the math).
//
// Data layout [B, R, H, C] interleaves the heads, so one (batch, head) pair's rows are strided.  Walking one
// head at a time through the whole sequence is latency-bound (a 128-byte read every 1 KiB), so the kernels are
// token-major instead: the work is split into chunks of kChunk consecutive tokens of one batch element (a
// contiguous slab of memory that then stays in L2), and every head is processed from that slab before moving
// on.  Per chunk, phi of the whole slab (all heads) goes into a thread-local buffer in one vectorised pass
// (masked rows set to zero, which removes them from every product), and each head's rows are used in place as
// strided Eigen maps by the GEMMs:
//
//   forward, keys:     KVa_h += [phi(K)^T V | colsum phi(K)]     [D, Dv+1]: [KV | Ksum]
//   forward, queries:  R = phi(Q) [KVa_self | KVa_cross]         one GEMM for the one or two attentions
//                      out_a = R[:, a, :Dv] / (R[:, a, Dv] + eps)
//   backward, queries: dNa = [g / z | -(g . out) / z]            z = phi(q) . Ksum + eps, per attention
//                      dphi(Q) = dNa [KVa_1 | ...]^T,  dKVa_a += phi(Q)^T dNa_a
//   backward, keys:    dphi(K) = V dKV^T + dKsum,      dV = phi(K) dKV
//   with d/dx phi(x) = min(phi(x), 1).
//
// Reductions over the sequence (KVa forward, dKVa backward) are split in groups of kGroup chunks: each group
// is one task writing its own double-precision partial, and partials are summed in group order afterwards.
// So results are deterministic and independent of the thread count.  Masked rows have phi = 0 and 1/z = 0:
// they add nothing to the reductions and get zero outputs and gradients.  Each chunk of every floating input
// is also checked for NaN/Inf on its first touch (the functions return a bit set of the offending inputs).
//
// The products are small (n <= 128 rows, D = Dv = 32 in the paper) and run as register-blocked micro-kernels
// whose epilogues finish each output row in registers (normalisation, chain rule through phi) and write it
// once, with non-temporal stores for large outputs; the forward also prefetches the next query chunk from the
// epilogue.  Measured on the 4800 + 16384 token IO-Layer forward (1 thread, CPU time, busy machine): a
// per-(batch, head) walk with Eigen GEMMs 58 ms; token-major chunks 38 ms; + these micro-kernels 28 ms; + fused
// epilogues / phi / NaN scan, streaming stores, prefetch ~24 ms.
#include "linear_attention.h"

#include <Eigen/Core>

#include <algorithm>
#include <atomic>
#include <cstring>
#include <type_traits>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define PM_X86 1
#endif

// Eigen's packet types are SIMD vector types (__m512, ...); GCC warns that their attributes are dropped when
// they are template arguments (is_same_v, unpacket_traits), which is harmless here.
#pragma GCC diagnostic ignored "-Wignored-attributes"

namespace pm {
namespace {

template <typename T>
using Mat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <typename T>
using MapMat = Eigen::Map<Mat<T>>;
template <typename T>
using CMapMat = Eigen::Map<const Mat<T>>;

constexpr int64_t kChunk = 128;  // tokens per chunk
constexpr int64_t kGroup = 8;    // chunks per reduction task

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

template <typename T>
bool all_finite(const T* p, int64_t n);

// Non-finite input flags (bit = input index in the public function's argument order).
struct Flags {
  std::atomic<uint32_t> bits{0};
  template <typename T>
  void check(const T* p, int64_t n, int bit) {
    if (p && !all_finite(p, n)) bits.fetch_or(1u << bit, std::memory_order_relaxed);
  }
};

// Outputs larger than kStreamBytes are written with non-temporal stores (no read-for-ownership of the
// destination lines, no eviction of the inputs from cache): they will not be in cache when next read anyway.
// Only the SIMD epilogues stream, and only into 64-byte aligned tensors (the bindings allocate them so); rows of
// D or Dv elements are then whole cache lines (D, Dv multiples of the packet).
constexpr int64_t kStreamBytes = int64_t(4) << 20;

inline bool streamable(const void* p, int64_t bytes) {
  return p && bytes >= kStreamBytes && reinterpret_cast<std::uintptr_t>(p) % 64 == 0;
}

// Orders this thread's non-temporal stores before whatever follows (the end of the parallel region).
inline void store_fence() {
#if defined(PM_X86) && defined(__SSE2__)
  _mm_sfence();
#endif
}

// One set of keys/values: k [B, R, H, D], v [B, R, H, Dv], mask [B, R] (nullable).
template <typename T>
struct KeySide {
  const T *k, *v;
  const bool* mask;
  int64_t R;
  int bit_k, bit_v;
  T* kv_out;         // forward: [B, H, D, Dv + 1]
  const T* kv_in;    // backward: the forward's kv
  T *dk, *dv;        // backward outputs
};

// One set of queries q [B, R, H, D] attending to n_attn (1 or 2) key sides.
template <typename T>
struct QuerySide {
  const T* q;
  const bool* mask;
  int64_t R;
  int bit_q;
  int n_attn;
  int key[2];            // key side of each attention
  T* out[2];             // forward outputs [B, R, H, Dv]
  const T* out_in[2];    // backward: the forward's outputs
  const T* grad[2];      // backward: their gradients (nullptr = zero)
  int bit_out[2], bit_grad[2];
  T* dq;                 // backward output
};

struct Dims {
  int64_t B, H, D, Dv;
};

// Masks are read as bytes (any non-zero byte = valid), so a NumPy bool view of arbitrary bytes is no UB.
inline bool valid(const bool* mask, int64_t i) {
  return !mask || reinterpret_cast<const unsigned char*>(mask)[i] != 0;
}

// ---------------------------------------------------------------------------------------------------------
// Small GEMMs.  Every product of these kernels is one of two shapes over a chunk of n <= kChunk rows:
//   xw:  Y[i, :NC] = sum_k X[i, k] W[k, :NC]           (rows of X, W, Y strided)
//   xty: A[d, :NC] += sum_i X[i, d] Y[i, :NC], d < D    (A contiguous [D, NC])
// with NC = D, Dv or a few of them side by side.  When NC is a multiple of the SIMD packet (16 floats /
// 8 doubles with AVX-512) they run as register-blocked micro-kernels on Eigen's portable packet layer (no
// packing, operands read in place from L1/L2, accumulators in registers); otherwise (odd head widths, no
// SIMD) through Eigen's general product on strided maps.  Eigen's GEMM costs about 2.5x more at these sizes.
template <typename T>
using Packet = typename Eigen::internal::packet_traits<T>::type;
template <typename T>
constexpr int kPacket = Eigen::internal::unpacket_traits<Packet<T>>::size;
constexpr int kRegs = EIGEN_ARCH_DEFAULT_NUMBER_OF_REGISTERS;
constexpr int kMaxNP = 6;  // widest fast-path NC, in packets

constexpr int block_rows(int np) { return std::max(1, std::min(8, (kRegs - np - 2) / np)); }

// Packet store, non-temporal if `stream` (p then packet-aligned).
template <typename T, typename P>
inline void store(T* p, const P& x, bool stream) {
#if defined(PM_X86)
  if (stream) {
#if defined(__AVX512F__)
    if constexpr (std::is_same_v<P, __m512>) return _mm512_stream_ps(p, x);
    if constexpr (std::is_same_v<P, __m512d>) return _mm512_stream_pd(p, x);
#endif
#if defined(__AVX__)
    if constexpr (std::is_same_v<P, __m256>) return _mm256_stream_ps(p, x);
    if constexpr (std::is_same_v<P, __m256d>) return _mm256_stream_pd(p, x);
#endif
#if defined(__SSE2__)
    if constexpr (std::is_same_v<P, __m128>) return _mm_stream_ps(p, x);
    if constexpr (std::is_same_v<P, __m128d>) return _mm_stream_pd(p, x);
#endif
  }
#endif
  (void)stream;
  Eigen::internal::pstoreu(p, x);
}

// x - x is 0 for finite x and NaN for NaN/Inf, so a running sum of it is 0 iff all are finite (four
// independent sums: one would be bound by the latency of the add).
template <typename T>
bool all_finite(const T* p, int64_t n) {
  using namespace Eigen::internal;
  using P = Packet<T>;
  constexpr int PS = kPacket<T>;
  P a0 = pset1<P>(T(0)), a1 = a0, a2 = a0, a3 = a0;
  int64_t i = 0;
  for (; i + 4 * PS <= n; i += 4 * PS) {
    const P x0 = ploadu<P>(p + i), x1 = ploadu<P>(p + i + PS), x2 = ploadu<P>(p + i + 2 * PS),
            x3 = ploadu<P>(p + i + 3 * PS);
    a0 = padd(a0, psub(x0, x0));
    a1 = padd(a1, psub(x1, x1));
    a2 = padd(a2, psub(x2, x2));
    a3 = padd(a3, psub(x3, x3));
  }
  T s = predux(padd(padd(a0, a1), padd(a2, a3)));
  for (; i < n; ++i) s += p[i] - p[i];
  return s == T(0);
}

// exp(x) for x <= 0 (float: Cephes expf polynomial, ~1 ulp, with the 2^m scale built directly in the
// exponent bits, valid because m is in [-126, 0] after clamping x >= -87; exp(-87) ~ 1.6e-38 stands in for
// anything smaller).  double: Eigen's pexp.
template <typename P>
P exp_nonpos(const P& x) {
  return Eigen::internal::pexp(x);
}
#if !defined(EIGEN_DONT_VECTORIZE)
template <>
[[maybe_unused]] Packet<float> exp_nonpos<Packet<float>>(const Packet<float>& x_in) {
  using namespace Eigen::internal;
  using P = Packet<float>;
  if constexpr (kPacket<float> == 1) {
    return pexp(x_in);
  } else {
    using PI = typename unpacket_traits<P>::integer_packet;
    const P x = pmax(x_in, pset1<P>(-87.0f));
    const P m = pfloor(pmadd(x, pset1<P>(1.44269504088896341f), pset1<P>(0.5f)));
    P r = pmadd(m, pset1<P>(-0.693359375f), x);
    r = pmadd(m, pset1<P>(2.12194440e-4f), r);
    P y = pset1<P>(1.9875691500e-4f);
    y = pmadd(y, r, pset1<P>(1.3981999507e-3f));
    y = pmadd(y, r, pset1<P>(8.3334519073e-3f));
    y = pmadd(y, r, pset1<P>(4.1665795894e-2f));
    y = pmadd(y, r, pset1<P>(1.6666665459e-1f));
    y = pmadd(y, r, pset1<P>(5.0000001201e-1f));
    y = pmadd(y, pmul(r, r), padd(r, pset1<P>(1.0f)));
    const PI e = plogical_shift_left<23>(padd(pcast<P, PI>(m), pset1<PI>(127)));
    return pmul(y, preinterpret<P>(e));
  }
}
#endif

// dst[:n] = phi(src[:n]) = max(x, 0) + exp(min(x, 0)); returns whether src is all finite (one pass).
template <typename T>
bool phi_finite(const T* src, T* dst, int64_t n) {
  using namespace Eigen::internal;
  using P = Packet<T>;
  constexpr int PS = kPacket<T>;
  const P zero = pset1<P>(T(0));
  P acc = zero;
  int64_t i = 0;
  if constexpr (PS > 1) {
    for (; i + PS <= n; i += PS) {
      const P x = ploadu<P>(src + i);
      acc = padd(acc, psub(x, x));
      pstoreu(dst + i, padd(pmax(x, zero), exp_nonpos(pmin(x, zero))));
    }
  }
  T s = predux(acc);
  for (; i < n; ++i) {
    const T x = src[i];
    s += x - x;
    dst[i] = x > T(0) ? x + T(1) : std::exp(x);
  }
  return s == T(0);
}

template <typename T>
using CStrided = Eigen::Map<const Mat<T>, 0, Eigen::OuterStride<>>;
template <typename T>
using Strided = Eigen::Map<Mat<T>, 0, Eigen::OuterStride<>>;

// Epilogues of xw_fixed: what to do with a finished output row (NP packets in registers).
template <typename T>
struct StoreRow {  // Y[i] = row
  T* Y;
  int64_t ys;
  bool stream;
  template <int NP>
  void row(int64_t i, const Packet<T>* acc) const {
    for (int p = 0; p < NP; ++p) store(Y + i * ys + p * kPacket<T>, acc[p], stream);
  }
};

template <typename T>
struct NormalizeRow {  // row = [num_0 | num_1 | z_0 z_1 0..]: out_a[i] = num_a * scale[i] / (z_a + eps)
  T* out[2];
  int64_t os;
  const T* scale;  // 1 valid / 0 masked, per row
  T eps;
  int n_attn, npa;  // attentions, packets per attention
  bool stream;
  const char* pf;   // prefetch (nullable): pf_per_row bytes of the next chunk per output row
  int64_t pf_per_row;
  template <int NP>
  void row(int64_t i, const Packet<T>* acc) const {
    using namespace Eigen::internal;
    using P = Packet<T>;
    // Locals: the packet stores may alias anything, members would be reloaded after each one.
    const char* pf_ = pf;
    const int64_t pf_row_ = pf_per_row, os_ = os;
    const int na = n_attn, np = npa;
    const bool st = stream;
    T* const out_[2] = {out[0], out[1]};
    if (pf_)
      for (int64_t o = 0; o < pf_row_; o += 64) __builtin_prefetch(pf_ + i * pf_row_ + o, 0, 3);
    T z[kPacket<T>];
    pstoreu(z, padd(acc[NP - 1], pset1<P>(eps)));
    const T sc = scale[i];
    for (int a = 0; a < na; ++a) {
      const P inv = pset1<P>(sc / z[a]);
      for (int p = 0; p < np; ++p) store(out_[a] + i * os_ + p * kPacket<T>, pmul(acc[a * np + p], inv), st);
    }
  }
};

template <typename T>
struct DphiRow {  // out[i] = (row + add) * min(X[i], 1)   (the chain rule through phi; add nullable)
  T* out;
  int64_t os;
  const T* X;
  int64_t xs;
  const T* add;
  bool stream;
  template <int NP>
  void row(int64_t i, const Packet<T>* acc) const {
    using namespace Eigen::internal;
    using P = Packet<T>;
    constexpr int PS = kPacket<T>;
    const P one = pset1<P>(T(1));
    for (int p = 0; p < NP; ++p) {
      const P g = add ? padd(acc[p], ploadu<P>(add + p * PS)) : acc[p];
      store(out + i * os + p * PS, pmul(g, pmin(ploadu<P>(X + i * xs + p * PS), one)), stream);
    }
  }
};

template <typename T, int NP, int RB, typename Epi>
void xw_fixed(const T* X, int64_t xs, int64_t n, int64_t K, const T* W, int64_t ws, const Epi& epi, int64_t i0) {
  using namespace Eigen::internal;
  using P = Packet<T>;
  constexpr int PS = kPacket<T>;
  int64_t i = 0;
  for (; i + RB <= n; i += RB) {
    P acc[RB][NP];
    for (int r = 0; r < RB; ++r)
      for (int p = 0; p < NP; ++p) acc[r][p] = pset1<P>(T(0));
    const T* x = X + i * xs;
    for (int64_t k = 0; k < K; ++k) {
      P wk[NP];
      for (int p = 0; p < NP; ++p) wk[p] = ploadu<P>(W + k * ws + p * PS);
      for (int r = 0; r < RB; ++r) {
        const P xr = pset1<P>(x[r * xs + k]);
        for (int p = 0; p < NP; ++p) acc[r][p] = pmadd(xr, wk[p], acc[r][p]);
      }
    }
    for (int r = 0; r < RB; ++r) epi.template row<NP>(i0 + i + r, acc[r]);
  }
  if constexpr (RB > 1) {
    if (i < n) xw_fixed<T, NP, 1>(X + i * xs, xs, n - i, K, W, ws, epi, i0 + i);
  }
}

// The micro-kernel for NC = NP * packet (NP <= kMaxNP); false if NC has no fast path.
template <typename T, typename Epi>
bool xw_fast(const T* X, int64_t xs, int64_t n, int64_t K, const T* W, int64_t ws, int64_t NC, const Epi& epi) {
  constexpr int PS = kPacket<T>;
  if (PS == 1 || NC % PS != 0) return false;
  switch (NC / PS) {
    case 1: xw_fixed<T, 1, block_rows(1)>(X, xs, n, K, W, ws, epi, 0); return true;
    case 2: xw_fixed<T, 2, block_rows(2)>(X, xs, n, K, W, ws, epi, 0); return true;
    case 3: xw_fixed<T, 3, block_rows(3)>(X, xs, n, K, W, ws, epi, 0); return true;
    case 4: xw_fixed<T, 4, block_rows(4)>(X, xs, n, K, W, ws, epi, 0); return true;
    case 5: xw_fixed<T, 5, block_rows(5)>(X, xs, n, K, W, ws, epi, 0); return true;
    case 6: xw_fixed<T, 6, block_rows(6)>(X, xs, n, K, W, ws, epi, 0); return true;
    default: return false;
  }
}

template <typename T, int NP, int DB>
void xty_fixed(const T* X, int64_t xs, const T* Y, int64_t ys, int64_t n, int64_t D, T* A) {
  using namespace Eigen::internal;
  using P = Packet<T>;
  constexpr int PS = kPacket<T>, NC = NP * PS;
  int64_t d0 = 0;
  for (; d0 + DB <= D; d0 += DB) {
    P acc[DB][NP];
    for (int r = 0; r < DB; ++r)
      for (int p = 0; p < NP; ++p) acc[r][p] = ploadu<P>(A + (d0 + r) * NC + p * PS);
    for (int64_t i = 0; i < n; ++i) {
      P y[NP];
      for (int p = 0; p < NP; ++p) y[p] = ploadu<P>(Y + i * ys + p * PS);
      const T* x = X + i * xs + d0;
      for (int r = 0; r < DB; ++r) {
        const P xr = pset1<P>(x[r]);
        for (int p = 0; p < NP; ++p) acc[r][p] = pmadd(xr, y[p], acc[r][p]);
      }
    }
    for (int r = 0; r < DB; ++r)
      for (int p = 0; p < NP; ++p) pstoreu(A + (d0 + r) * NC + p * PS, acc[r][p]);
  }
  if constexpr (DB > 1) {
    if (d0 < D) xty_fixed<T, NP, 1>(X + d0, xs, Y, ys, n, D - d0, A + d0 * NC);
  }
}

template <typename T>
void xw(const T* X, int64_t xs, int64_t n, int64_t K, const T* W, int64_t ws, int64_t NC, T* Y, int64_t ys) {
  if (xw_fast(X, xs, n, K, W, ws, NC, StoreRow<T>{Y, ys, false})) return;
  Strided<T>(Y, n, NC, Eigen::OuterStride<>(ys)).noalias() =
      CStrided<T>(X, n, K, Eigen::OuterStride<>(xs)) * CStrided<T>(W, K, NC, Eigen::OuterStride<>(ws));
}

template <typename T>
void xty(const T* X, int64_t xs, const T* Y, int64_t ys, int64_t n, int64_t D, int64_t NC, T* A) {
  constexpr int PS = kPacket<T>;
  if (PS > 1 && NC % PS == 0 && NC / PS <= kMaxNP) {
    switch (NC / PS) {
      case 1: return xty_fixed<T, 1, block_rows(1)>(X, xs, Y, ys, n, D, A);
      case 2: return xty_fixed<T, 2, block_rows(2)>(X, xs, Y, ys, n, D, A);
      case 3: return xty_fixed<T, 3, block_rows(3)>(X, xs, Y, ys, n, D, A);
      case 4: return xty_fixed<T, 4, block_rows(4)>(X, xs, Y, ys, n, D, A);
      case 5: return xty_fixed<T, 5, block_rows(5)>(X, xs, Y, ys, n, D, A);
      case 6: return xty_fixed<T, 6, block_rows(6)>(X, xs, Y, ys, n, D, A);
      default: break;
    }
  }
  MapMat<T>(A, D, NC).noalias() +=
      CStrided<T>(X, n, D, Eigen::OuterStride<>(xs)).transpose() * CStrided<T>(Y, n, NC, Eigen::OuterStride<>(ys));
}

// s[:D] += sum_i c_i X[i, :D] (c = nullptr: c_i = 1).
template <typename T>
void weighted_rowsum(const T* X, int64_t xs, int64_t n, int64_t D, const T* c, int64_t cs, T* s) {
  using namespace Eigen::internal;
  using P = Packet<T>;
  constexpr int PS = kPacket<T>;
  if (PS > 1 && D % PS == 0) {
    for (int64_t i = 0; i < n; ++i) {
      const T* x = X + i * xs;
      const P ci = pset1<P>(c ? c[i * cs] : T(1));
      for (int64_t d = 0; d < D; d += PS) pstoreu(s + d, pmadd(ci, ploadu<P>(x + d), ploadu<P>(s + d)));
    }
    return;
  }
  for (int64_t i = 0; i < n; ++i) {
    const T* x = X + i * xs;
    const T ci = c ? c[i * cs] : T(1);
    for (int64_t d = 0; d < D; ++d) s[d] += ci * x[d];
  }
}

// dn[:Dv] = g * inv, returns -(g . y) * inv (one attention's part of a dN row).
template <typename T>
T dn_row(const T* g, const T* y, int64_t Dv, T inv, T* dn) {
  using namespace Eigen::internal;
  using P = Packet<T>;
  constexpr int PS = kPacket<T>;
  T dot = 0;
  int64_t j = 0;
  if constexpr (PS > 1) {
    if (Dv % PS == 0) {
      P acc = pset1<P>(T(0));
      const P s = pset1<P>(inv);
      for (; j < Dv; j += PS) {
        const P gj = ploadu<P>(g + j);
        acc = pmadd(gj, ploadu<P>(y + j), acc);
        pstoreu(dn + j, pmul(gj, s));
      }
      dot = predux(acc);
    }
  }
  for (; j < Dv; ++j) {
    dot += g[j] * y[j];
    dn[j] = g[j] * inv;
  }
  return -dot * inv;
}

// ---------------------------------------------------------------------------------------------------------

// Columns of the per-head query operand Wq = [KV_0 | KV_1 | Ksum_0 Ksum_1 0..]: NA * Dv, then the Ksum block
// padded to a packet so that one xw gives numerators and denominators.
template <typename T>
int64_t zpad(int n_attn) {
  return ceil_div(n_attn, kPacket<T>) * kPacket<T>;
}

// Thread-local buffers.
template <typename T>
struct Work {
  Mat<T> X;       // phi of a chunk, all heads: [kChunk, H * D], masked rows zero
  Mat<T> R;       // xw outputs of one head: [kChunk, up to 2 Dv + zpad] / [kChunk, D]
  Mat<T> dN;      // [kChunk, 2 (Dv + 1)]: [dn_0 | dn_1 | dz_0 dz_1]
  Mat<T> part;    // [D, Dv]
  std::vector<T> ks, inv;
  explicit Work(const Dims& d)
      : X(kChunk, d.H * d.D), R(kChunk, std::max(2 * d.Dv + zpad<T>(2), d.D)), dN(kChunk, 2 * (d.Dv + 1)),
        part(d.D, d.Dv), ks(d.D), inv(kChunk) {}
};

// Chunk [r0, r1) of batch b of x [B, R, H, D] -> w.X[:n] = phi(x) (masked rows zero); checks x for NaN/Inf.
template <typename T>
void phi_chunk(Work<T>& w, Flags& f, const T* x, int bit, const bool* mask, int64_t b, int64_t R, int64_t HD,
               int64_t r0, int64_t r1) {
  const int64_t n = r1 - r0;
  if (!phi_finite(x + (b * R + r0) * HD, w.X.data(), n * HD)) f.bits.fetch_or(1u << bit, std::memory_order_relaxed);
  if (mask)
    for (int64_t i = 0; i < n; ++i)
      if (!valid(mask, b * R + r0 + i)) w.X.row(i).setZero();
}

// Checks chunk [r0, r1) of y [B, R, H, C] for NaN/Inf.
template <typename T>
void check_chunk(Flags& f, const T* y, int bit, int64_t b, int64_t R, int64_t HC, int64_t r0, int64_t r1) {
  f.check(y ? y + (b * R + r0) * HC : nullptr, (r1 - r0) * HC, bit);
}

// Forward key reduction of one group (b, rows [r0, r1)): acc [H, D, Dv + 1] (double) = this group's
// sum of [phi(k) v^T | phi(k)].
template <typename T>
void kv_group(Work<T>& w, Flags& f, const Dims& d, const KeySide<T>& s, int64_t b, int64_t r0, int64_t r1,
              double* acc) {
  const int64_t D = d.D, Dv = d.Dv, Dv1 = Dv + 1, H = d.H, HD = H * D, HDv = H * Dv;
  Eigen::Map<Mat<double>> A(acc, H * D, Dv1);
  A.setZero();
  for (int64_t c0 = r0; c0 < r1; c0 += kChunk) {
    const int64_t c1 = std::min(r1, c0 + kChunk), n = c1 - c0;
    phi_chunk(w, f, s.k, s.bit_k, s.mask, b, s.R, HD, c0, c1);
    check_chunk(f, s.v, s.bit_v, b, s.R, HDv, c0, c1);
    const T* V = s.v + (b * s.R + c0) * HDv;
    for (int64_t h = 0; h < H; ++h) {
      const T* K = w.X.data() + h * D;
      w.part.setZero();
      xty(K, HD, V + h * Dv, HDv, n, D, Dv, w.part.data());
      std::fill(w.ks.begin(), w.ks.end(), T(0));
      weighted_rowsum(K, HD, n, D, static_cast<const T*>(nullptr), 0, w.ks.data());
      A.block(h * D, 0, D, Dv) += w.part.template cast<double>();
      for (int64_t k = 0; k < D; ++k) A(h * D + k, Dv) += w.ks[k];
    }
  }
}

// Forward outputs of one query chunk (b, rows [r0, r1)); Wq[h] [D, NA Dv + zpad] (see zpad).  Outputs go
// straight to the tensors (`stream`: non-temporal stores).
template <typename T>
void query_fwd_chunk(Work<T>& w, Flags& f, const Dims& d, T eps, const QuerySide<T>& s, const Mat<T>* Wq, int64_t b,
                     int64_t r0, int64_t r1, bool stream) {
  const int64_t D = d.D, Dv = d.Dv, H = d.H, HD = H * D, HDv = H * Dv, n = r1 - r0, nA = s.n_attn;
  const int64_t NC = nA * Dv + zpad<T>(s.n_attn);
  phi_chunk(w, f, s.q, s.bit_q, s.mask, b, s.R, HD, r0, r1);
  T* dst[2];
  for (int a = 0; a < nA; ++a) dst[a] = s.out[a] + (b * s.R + r0) * HDv;
  T* scale = w.inv.data();
  for (int64_t i = 0; i < n; ++i) scale[i] = valid(s.mask, b * s.R + r0 + i) ? T(1) : T(0);
  const bool fused = Dv % kPacket<T> == 0;
  // Spread over the heads' rows: prefetch of the next chunk of q (if it fits the same pattern).
  const int64_t next_rows = std::min(kChunk, d.B * s.R - (b * s.R + r1));
  const char* pf_next = next_rows == n ? reinterpret_cast<const char*>(s.q + (b * s.R + r1) * HD) : nullptr;
  const int64_t pf_row = HD * int64_t(sizeof(T)) / H;
  T* R = w.R.data();
  for (int64_t h = 0; h < H; ++h) {
    const T* Q = w.X.data() + h * D;
    if (fused) {
      NormalizeRow<T> epi{{dst[0] + h * Dv, nA > 1 ? dst[1] + h * Dv : nullptr}, HDv, scale, eps,
                          static_cast<int>(nA), static_cast<int>(Dv / kPacket<T>), stream,
                          pf_next ? pf_next + h * n * pf_row : nullptr, pf_row};
      if (xw_fast(Q, HD, n, D, Wq[h].data(), NC, NC, epi)) continue;
    }
    xw(Q, HD, n, D, Wq[h].data(), NC, NC, R, NC);
    for (int64_t i = 0; i < n; ++i) {
      const T* r = R + i * NC;
      for (int a = 0; a < nA; ++a) {
        const T inv = scale[i] / (r[nA * Dv + a] + eps);
        T* y = dst[a] + i * HDv + h * Dv;
        const T* num = r + a * Dv;
        for (int64_t j = 0; j < Dv; ++j) y[j] = num[j] * inv;
      }
    }
  }
}

// Per-head backward operands of a query side (active attentions c = 0 .. n_act-1 only):
//   Wq [D, NA Dv + zpad] as in the forward (its Ksum block gives z), and
//   Wb [n_act (Dv + 1), D] = [KV_c^T ... ; Ksum_c^T ...], so that dphi(q) = [dn_c ... | dz_c ...] Wb.
template <typename T>
struct QueryOperands {
  std::vector<Mat<T>> Wq, Wb;
};

// Backward of one query group (b, rows [r0, r1)): writes dq for those rows and acc [H, D, NA (Dv + 1)]
// (double) = this group's gradient of each attention's [KV | Ksum] (zero blocks for absent gradients).
template <typename T>
void query_bwd_group(Work<T>& w, Flags& f, const Dims& d, T eps, const QuerySide<T>& s, const QueryOperands<T>& op,
                     int64_t b, int64_t r0, int64_t r1, double* acc, bool stream) {
  const int64_t D = d.D, Dv = d.Dv, Dv1 = Dv + 1, H = d.H, HD = H * D, HDv = H * Dv, nA = s.n_attn;
  const int64_t NCq = nA * Dv + zpad<T>(s.n_attn), ZP = zpad<T>(s.n_attn);
  Eigen::Map<Mat<double>> A(acc, H * D, nA * Dv1);
  A.setZero();
  int act[2], n_act = 0;  // attentions with a gradient
  for (int a = 0; a < nA; ++a)
    if (s.grad[a]) act[n_act++] = a;
  const int64_t Kb = n_act * Dv1;  // dN row: [dn_0 .. | dz_0 ..]
  for (int64_t c0 = r0; c0 < r1; c0 += kChunk) {
    const int64_t c1 = std::min(r1, c0 + kChunk), n = c1 - c0;
    T* dq = s.dq + (b * s.R + c0) * HD;
    if (n_act == 0) {
      check_chunk(f, s.q, s.bit_q, b, s.R, HD, c0, c1);
      for (int a = 0; a < nA; ++a) check_chunk(f, s.out_in[a], s.bit_out[a], b, s.R, HDv, c0, c1);
      std::memset(dq, 0, sizeof(T) * n * HD);
      continue;
    }
    for (int a = 0; a < nA; ++a) {
      check_chunk(f, s.out_in[a], s.bit_out[a], b, s.R, HDv, c0, c1);
      check_chunk(f, s.grad[a], s.bit_grad[a], b, s.R, HDv, c0, c1);
    }
    phi_chunk(w, f, s.q, s.bit_q, s.mask, b, s.R, HD, c0, c1);
    T* dN = w.dN.data();
    T* R = w.R.data();
    for (int64_t h = 0; h < H; ++h) {
      const T* Q = w.X.data() + h * D;
      // z_a = phi(q) . Ksum_a  ->  R[:, a]
      xw(Q, HD, n, D, op.Wq[h].data() + nA * Dv, NCq, ZP, R, ZP);
      for (int64_t i = 0; i < n; ++i) {
        const bool ok = valid(s.mask, b * s.R + c0 + i);
        const int64_t o = ((b * s.R + c0 + i) * H + h) * Dv;
        T* dn = dN + i * Kb;
        for (int c = 0; c < n_act; ++c) {
          const T inv = ok ? T(1) / (R[i * ZP + act[c]] + eps) : T(0);
          dn[n_act * Dv + c] = dn_row(s.grad[act[c]] + o, s.out_in[act[c]] + o, Dv, inv, dn + c * Dv);
        }
      }
      // dphi(q) = dN Wb;  dq = dphi(q) * phi'(q)
      if (!xw_fast(dN, Kb, n, Kb, op.Wb[h].data(), D, D, DphiRow<T>{dq + h * D, HD, Q, HD, nullptr, stream})) {
        xw(dN, Kb, n, Kb, op.Wb[h].data(), D, D, R, D);
        for (int64_t i = 0; i < n; ++i) {
          const T* x = Q + i * HD;
          const T* g = R + i * D;
          T* y = dq + i * HD + h * D;
          for (int64_t k = 0; k < D; ++k) y[k] = g[k] * std::min(x[k], T(1));
        }
      }
      // dKV_a += phi(q)^T dn_a,  dKsum_a += phi(q)^T dz_a
      for (int c = 0; c < n_act; ++c) {
        w.part.setZero();
        xty(Q, HD, dN + c * Dv, Kb, n, D, Dv, w.part.data());
        std::fill(w.ks.begin(), w.ks.end(), T(0));
        weighted_rowsum(Q, HD, n, D, dN + n_act * Dv + c, Kb, w.ks.data());
        A.block(h * D, act[c] * Dv1, D, Dv) += w.part.template cast<double>();
        for (int64_t k = 0; k < D; ++k) A(h * D + k, act[c] * Dv1 + Dv) += w.ks[k];
      }
    }
  }
}

// Per-head backward operands of a key side: dKVT [Dv, D] = dKV^T, dKV [D, Dv], dKs [D] (gradient of Ksum).
template <typename T>
struct KeyOperands {
  std::vector<Mat<T>> dKVT, dKV, dKs;
};

// Backward of one key chunk (b, rows [r0, r1)): dk = (v dKV^T + dKsum) * phi'(k), dv = phi(k) dKV.
template <typename T>
void key_bwd_chunk(Work<T>& w, Flags& f, const Dims& d, const KeySide<T>& s, const KeyOperands<T>& op, int64_t b,
                   int64_t r0, int64_t r1, bool stream) {
  const int64_t D = d.D, Dv = d.Dv, H = d.H, HD = H * D, HDv = H * Dv, n = r1 - r0;
  phi_chunk(w, f, s.k, s.bit_k, s.mask, b, s.R, HD, r0, r1);
  check_chunk(f, s.v, s.bit_v, b, s.R, HDv, r0, r1);
  const T* V = s.v + (b * s.R + r0) * HDv;
  T* dk = s.dk + (b * s.R + r0) * HD;
  T* dv = s.dv + (b * s.R + r0) * HDv;
  T* R = w.R.data();
  for (int64_t h = 0; h < H; ++h) {
    const T* K = w.X.data() + h * D;
    const T* dks = op.dKs[h].data();
    if (!xw_fast(V + h * Dv, HDv, n, Dv, op.dKVT[h].data(), D, D, DphiRow<T>{dk + h * D, HD, K, HD, dks, stream})) {
      xw(V + h * Dv, HDv, n, Dv, op.dKVT[h].data(), D, D, R, D);
      for (int64_t i = 0; i < n; ++i) {
        const T* x = K + i * HD;
        const T* g = R + i * D;
        T* y = dk + i * HD + h * D;
        for (int64_t k = 0; k < D; ++k) y[k] = (g[k] + dks[k]) * std::min(x[k], T(1));
      }
    }
    if (!xw_fast(K, HD, n, D, op.dKV[h].data(), Dv, Dv, StoreRow<T>{dv + h * Dv, HDv, stream}))
      xw(K, HD, n, D, op.dKV[h].data(), Dv, Dv, dv + h * Dv, HDv);
  }
}

// Runs f(work, item) for item in [0, n) on up to num_threads threads (<= 0: OpenMP default), one Work per
// thread (allocated before the parallel region, so that std::bad_alloc reaches the caller).  Items write
// disjoint outputs, so the schedule does not affect the results; it is static (each thread a contiguous run of
// items, neighbouring chunks in memory).
template <typename T, typename F>
void parallel_items(const Dims& d, int64_t n, int num_threads, F&& f) {
  if (n == 0) return;
#ifdef _OPENMP
  const int64_t want = num_threads > 0 ? num_threads : omp_get_max_threads();
#else
  const int64_t want = 1;
#endif
  const int nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(want, n)));
  std::vector<Work<T>> works;
  works.reserve(nt);
  for (int t = 0; t < nt; ++t) works.emplace_back(d);
#pragma omp parallel num_threads(nt)
  {
#ifdef _OPENMP
    Work<T>& w = works[omp_get_thread_num()];
#else
    Work<T>& w = works[0];
#endif
#pragma omp for schedule(static)
    for (int64_t i = 0; i < n; ++i) f(w, i);
    store_fence();
  }
}

// (side, batch, unit) of a flat work-item index over several sides, each split in units of `unit` rows.
struct ItemMap {
  std::vector<int64_t> start, per_b;  // first item and items per batch element of each side
  int64_t total = 0;
  template <typename Side>
  ItemMap(const Side* sides, int n, int64_t B, int64_t unit) {
    for (int i = 0; i < n; ++i) {
      start.push_back(total);
      per_b.push_back(ceil_div(sides[i].R, unit));
      total += B * per_b.back();
    }
  }
  void locate(int64_t item, int* side, int64_t* b, int64_t* u) const {
    int s = static_cast<int>(start.size()) - 1;
    while (item < start[s]) --s;
    *side = s;
    *b = (item - start[s]) / per_b[s];
    *u = (item - start[s]) % per_b[s];
  }
};

// Wq[h] of query side q, batch b (see zpad) from the [B, H, D, Dv + 1] kv tensors of its key sides.
template <typename T>
std::vector<Mat<T>> query_operand(const Dims& d, const QuerySide<T>& q, const T* const* kv, int64_t b) {
  const int64_t D = d.D, Dv = d.Dv, Dv1 = Dv + 1, nA = q.n_attn;
  std::vector<Mat<T>> W(d.H, Mat<T>::Zero(D, nA * Dv + zpad<T>(q.n_attn)));
  for (int64_t h = 0; h < d.H; ++h)
    for (int a = 0; a < nA; ++a) {
      const CMapMat<T> KVa(kv[q.key[a]] + (b * d.H + h) * D * Dv1, D, Dv1);
      W[h].middleCols(a * Dv, Dv) = KVa.leftCols(Dv);
      W[h].col(nA * Dv + a) = KVa.col(Dv);
    }
  return W;
}

template <typename T>
uint32_t forward(const Dims& d, T eps, const KeySide<T>* keys, int nk, const QuerySide<T>* queries, int nq,
                 int num_threads) {
  const int64_t B = d.B, H = d.H, D = d.D, Dv1 = d.Dv + 1, HK = H * D * Dv1;
  Flags flags;
  // 1. Key reductions: one double partial per (side, b, group), summed in group order.
  const int64_t G = kChunk * kGroup;
  const ItemMap groups(keys, nk, B, G);
  std::vector<double> partial(static_cast<size_t>(groups.total * HK));
  parallel_items<T>(d, groups.total, num_threads, [&](Work<T>& w, int64_t item) {
    int s;
    int64_t b, g;
    groups.locate(item, &s, &b, &g);
    kv_group(w, flags, d, keys[s], b, g * G, std::min(keys[s].R, (g + 1) * G), partial.data() + item * HK);
  });
  for (int s = 0; s < nk; ++s) {
    for (int64_t b = 0; b < B; ++b) {
      Mat<double> sum = Mat<double>::Zero(H * D, Dv1);
      for (int64_t g = 0; g < groups.per_b[s]; ++g)
        sum += Eigen::Map<Mat<double>>(partial.data() + (groups.start[s] + b * groups.per_b[s] + g) * HK, H * D,
                                       Dv1);
      MapMat<T>(keys[s].kv_out + b * HK, H * D, Dv1) = sum.template cast<T>();
    }
  }
  // 2. Query rows, chunk by chunk.
  const T* kv[2] = {keys[0].kv_out, nk > 1 ? keys[1].kv_out : nullptr};
  std::vector<std::vector<Mat<T>>> Wq(nq * B);
  for (int s = 0; s < nq; ++s)
    for (int64_t b = 0; b < B; ++b) Wq[s * B + b] = query_operand(d, queries[s], kv, b);
  bool stream_q[2] = {false, false};
  for (int s = 0; s < nq; ++s) {
    const int64_t bytes = B * queries[s].R * H * d.Dv * int64_t(sizeof(T));
    stream_q[s] = streamable(queries[s].out[0], bytes) &&
                  (queries[s].n_attn < 2 || streamable(queries[s].out[1], bytes));
  }
  const ItemMap chunks(queries, nq, B, kChunk);
  parallel_items<T>(d, chunks.total, num_threads, [&](Work<T>& w, int64_t item) {
    int s;
    int64_t b, c;
    chunks.locate(item, &s, &b, &c);
    const QuerySide<T>& q = queries[s];
    query_fwd_chunk(w, flags, d, eps, q, Wq[s * B + b].data(), b, c * kChunk, std::min(q.R, (c + 1) * kChunk),
                    stream_q[s]);
  });
  return flags.bits.load();
}

template <typename T>
uint32_t backward(const Dims& d, T eps, const KeySide<T>* keys, int nk, const QuerySide<T>* queries, int nq,
                  int num_threads) {
  const int64_t B = d.B, H = d.H, D = d.D, Dv = d.Dv, Dv1 = Dv + 1, HK = H * D * Dv1;
  Flags flags;
  // Query operands.
  const T* kv[2] = {keys[0].kv_in, nk > 1 ? keys[1].kv_in : nullptr};
  std::vector<QueryOperands<T>> qop(nq * B);
  for (int s = 0; s < nq; ++s) {
    const QuerySide<T>& q = queries[s];
    int act[2], n_act = 0;
    for (int a = 0; a < q.n_attn; ++a)
      if (q.grad[a]) act[n_act++] = a;
    for (int64_t b = 0; b < B; ++b) {
      QueryOperands<T>& op = qop[s * B + b];
      op.Wq = query_operand(d, q, kv, b);
      op.Wb.assign(H, Mat<T>(n_act * Dv1, D));
      for (int64_t h = 0; h < H; ++h)
        for (int c = 0; c < n_act; ++c) {
          const CMapMat<T> KVa(kv[q.key[act[c]]] + (b * H + h) * D * Dv1, D, Dv1);
          op.Wb[h].middleRows(c * Dv, Dv) = KVa.leftCols(Dv).transpose();
          op.Wb[h].row(n_act * Dv + c) = KVa.col(Dv).transpose();
        }
    }
  }
  // 1. Query groups: dq, and double partials of each attention's d[KV | Ksum].
  const int64_t G = kChunk * kGroup;
  const ItemMap groups(queries, nq, B, G);
  std::vector<int64_t> pstart(nq + 1, 0);  // partial offsets: side s items hold n_attn * HK doubles
  for (int s = 0; s < nq; ++s) pstart[s + 1] = pstart[s] + B * groups.per_b[s] * queries[s].n_attn * HK;
  std::vector<double> partial(static_cast<size_t>(pstart[nq]));
  parallel_items<T>(d, groups.total, num_threads, [&](Work<T>& w, int64_t item) {
    int s;
    int64_t b, g;
    groups.locate(item, &s, &b, &g);
    const QuerySide<T>& q = queries[s];
    double* acc = partial.data() + pstart[s] + (b * groups.per_b[s] + g) * q.n_attn * HK;
    query_bwd_group(w, flags, d, eps, q, qop[s * B + b], b, g * G, std::min(q.R, (g + 1) * G), acc,
                    streamable(q.dq, B * q.R * H * D * int64_t(sizeof(T))));
  });
  // 2. Sum the partials into each key side's operands, in a fixed order.
  std::vector<KeyOperands<T>> kop(nk * B);
  for (int k = 0; k < nk; ++k) {
    for (int64_t b = 0; b < B; ++b) {
      Mat<double> sum = Mat<double>::Zero(H * D, Dv1);
      for (int s = 0; s < nq; ++s) {
        const QuerySide<T>& q = queries[s];
        for (int a = 0; a < q.n_attn; ++a) {
          if (q.key[a] != k) continue;
          for (int64_t g = 0; g < groups.per_b[s]; ++g) {
            Eigen::Map<const Mat<double>> P(partial.data() + pstart[s] + (b * groups.per_b[s] + g) * q.n_attn * HK,
                                            H * D, q.n_attn * Dv1);
            sum += P.middleCols(a * Dv1, Dv1);
          }
        }
      }
      KeyOperands<T>& op = kop[k * B + b];
      op.dKVT.resize(H), op.dKV.resize(H), op.dKs.resize(H);
      for (int64_t h = 0; h < H; ++h) {
        op.dKV[h] = sum.block(h * D, 0, D, Dv).template cast<T>();
        op.dKVT[h] = op.dKV[h].transpose();
        op.dKs[h] = sum.block(h * D, Dv, D, 1).template cast<T>();
      }
    }
  }
  // 3. Key chunks: dk, dv.
  const ItemMap chunks(keys, nk, B, kChunk);
  parallel_items<T>(d, chunks.total, num_threads, [&](Work<T>& w, int64_t item) {
    int s;
    int64_t b, c;
    chunks.locate(item, &s, &b, &c);
    const KeySide<T>& k = keys[s];
    key_bwd_chunk(w, flags, d, k, kop[s * B + b], b, c * kChunk, std::min(k.R, (c + 1) * kChunk),
                  streamable(k.dk, B * k.R * H * D * int64_t(sizeof(T))) &&
                      streamable(k.dv, B * k.R * H * d.Dv * int64_t(sizeof(T))));
  });
  return flags.bits.load();
}

}  // namespace

template <typename T>
uint32_t linear_attention_forward(const T* q, const T* k, const T* v, const bool* q_mask, const bool* kv_mask,
                                  int64_t B, int64_t L, int64_t S, int64_t H, int64_t D, int64_t Dv, T eps, T* out,
                                  T* kv, int num_threads) {
  const Dims d{B, H, D, Dv};
  KeySide<T> ks{k, v, kv_mask, S, 1, 2, kv, nullptr, nullptr, nullptr};
  QuerySide<T> qs{q, q_mask, L, 0, 1, {0, 0}, {out, nullptr}, {nullptr, nullptr}, {nullptr, nullptr},
                  {0, 0},    {0, 0}, nullptr};
  return forward(d, eps, &ks, 1, &qs, 1, num_threads);
}

template <typename T>
uint32_t linear_attention_backward(const T* q, const T* k, const T* v, const bool* q_mask, const bool* kv_mask,
                                   const T* out, const T* kv, const T* grad_out, int64_t B, int64_t L, int64_t S,
                                   int64_t H, int64_t D, int64_t Dv, T eps, T* dq, T* dk, T* dv, int num_threads) {
  const Dims d{B, H, D, Dv};
  KeySide<T> ks{k, v, kv_mask, S, 1, 2, nullptr, kv, dk, dv};
  QuerySide<T> qs{q, q_mask, L, 0, 1, {0, 0}, {nullptr, nullptr}, {out, nullptr}, {grad_out, nullptr},
                  {3, 0},    {5, 0}, dq};
  return backward(d, eps, &ks, 1, &qs, 1, num_threads);
}

template <typename T>
uint32_t io_attention_forward(const T* q_i, const T* k_i, const T* v_i, const T* q_o, const T* k_o, const T* v_o,
                              const bool* mask_i, const bool* mask_o, int64_t B, int64_t N, int64_t M, int64_t H,
                              int64_t D, int64_t Dv, T eps, T* self_i, T* cross_i, T* self_o, T* cross_o, T* kv_i,
                              T* kv_o, int num_threads) {
  const Dims d{B, H, D, Dv};
  KeySide<T> ks[2] = {{k_i, v_i, mask_i, N, 1, 2, kv_i, nullptr, nullptr, nullptr},
                      {k_o, v_o, mask_o, M, 4, 5, kv_o, nullptr, nullptr, nullptr}};
  QuerySide<T> qs[2] = {
      {q_i, mask_i, N, 0, 2, {0, 1}, {self_i, cross_i}, {nullptr, nullptr}, {nullptr, nullptr}, {0, 0}, {0, 0},
       nullptr},
      {q_o, mask_o, M, 3, 2, {1, 0}, {self_o, cross_o}, {nullptr, nullptr}, {nullptr, nullptr}, {0, 0}, {0, 0},
       nullptr}};
  return forward(d, eps, ks, 2, qs, 2, num_threads);
}

template <typename T>
uint32_t io_attention_backward(const T* q_i, const T* k_i, const T* v_i, const T* q_o, const T* k_o, const T* v_o,
                               const bool* mask_i, const bool* mask_o, const T* self_i, const T* cross_i,
                               const T* self_o, const T* cross_o, const T* kv_i, const T* kv_o, const T* g_self_i,
                               const T* g_cross_i, const T* g_self_o, const T* g_cross_o, int64_t B, int64_t N,
                               int64_t M, int64_t H, int64_t D, int64_t Dv, T eps, T* dq_i, T* dk_i, T* dv_i,
                               T* dq_o, T* dk_o, T* dv_o, int num_threads) {
  const Dims d{B, H, D, Dv};
  KeySide<T> ks[2] = {{k_i, v_i, mask_i, N, 1, 2, nullptr, kv_i, dk_i, dv_i},
                      {k_o, v_o, mask_o, M, 4, 5, nullptr, kv_o, dk_o, dv_o}};
  // Input bits: q_i 0, k_i 1, v_i 2, q_o 3, k_o 4, v_o 5, self_i 6, cross_i 7, self_o 8, cross_o 9,
  // (kv_i 10, kv_o 11: checked by the caller), g_self_i 12, g_cross_i 13, g_self_o 14, g_cross_o 15.
  QuerySide<T> qs[2] = {{q_i, mask_i, N, 0, 2, {0, 1}, {nullptr, nullptr}, {self_i, cross_i}, {g_self_i, g_cross_i},
                         {6, 7}, {12, 13}, dq_i},
                        {q_o, mask_o, M, 3, 2, {1, 0}, {nullptr, nullptr}, {self_o, cross_o}, {g_self_o, g_cross_o},
                         {8, 9}, {14, 15}, dq_o}};
  return backward(d, eps, ks, 2, qs, 2, num_threads);
}

#define PM_INSTANTIATE(T)                                                                                        \
  template uint32_t linear_attention_forward<T>(const T*, const T*, const T*, const bool*, const bool*, int64_t, \
                                                int64_t, int64_t, int64_t, int64_t, int64_t, T, T*, T*, int);     \
  template uint32_t linear_attention_backward<T>(const T*, const T*, const T*, const bool*, const bool*,         \
                                                 const T*, const T*, const T*, int64_t, int64_t, int64_t,        \
                                                 int64_t, int64_t, int64_t, T, T*, T*, T*, int);                 \
  template uint32_t io_attention_forward<T>(const T*, const T*, const T*, const T*, const T*, const T*,          \
                                            const bool*, const bool*, int64_t, int64_t, int64_t, int64_t,        \
                                            int64_t, int64_t, T, T*, T*, T*, T*, T*, T*, int);                   \
  template uint32_t io_attention_backward<T>(const T*, const T*, const T*, const T*, const T*, const T*,         \
                                             const bool*, const bool*, const T*, const T*, const T*, const T*,   \
                                             const T*, const T*, const T*, const T*, const T*, const T*,         \
                                             int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, T, T*, T*, T*, \
                                             T*, T*, T*, int);

PM_INSTANTIATE(float)
PM_INSTANTIATE(double)
#undef PM_INSTANTIATE

}  // namespace pm
