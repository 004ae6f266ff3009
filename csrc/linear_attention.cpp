// Linear attention / IO-Layer attention kernels (see linear_attention.h for shapes and the math).
//
// Structure: per (batch, head) pair, one OpenMP task.  Rows of the [B, R, H, C] tensors for that head are
// strided (stride H * C); each block of kBlock rows is gathered into a contiguous thread-local buffer, phi is
// applied there (vectorised Eigen array ops), and the block goes through Eigen GEMMs:
//
//   forward, keys:     KVa += phi(K_blk)^T [V_blk | 1]                ([D, Dv+1], double accumulation)
//   forward, queries:  R = phi(Q_blk) [KVa_1 | ... | KVa_n]           (n = 1 or 2 attentions sharing phi(Q))
//                      out_a = R[:, a, :Dv] / (R[:, a, Dv] + eps)
//   backward, queries: dNa = [g / z | -(g . out) / z] per attention   (z = phi(q) . Ksum + eps)
//                      dphi(Q) = dNa [KVa_1 | ...]^T,   dKVa_a += phi(Q)^T dNa_a
//   backward, keys:    dphi(K) = [V | 1] dKVa^T,        dV = phi(K) dKV
//   and d/dx phi(x) = min(phi(x), 1).
// Masked rows are skipped in the reductions and written as zeros in the row outputs.
#include "linear_attention.h"

#include <Eigen/Core>

#include <algorithm>
#include <cstring>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace pm {
namespace {

template <typename T>
using Mat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <typename T>
using MapMat = Eigen::Map<Mat<T>>;
template <typename T>
using CMapMat = Eigen::Map<const Mat<T>>;

constexpr int64_t kBlock = 256;  // rows per gathered block

// A [B, R, H, C] tensor (C-contiguous), addressed by (batch, row, head).
template <typename T>
struct Tok {
  const T* p;
  int64_t R, H, C;
  const T* row(int64_t b, int64_t r, int64_t h) const { return p + ((b * R + r) * H + h) * C; }
};

template <typename T>
struct OutTok {
  T* p;
  int64_t R, H, C;
  T* row(int64_t b, int64_t r, int64_t h) const { return p + ((b * R + r) * H + h) * C; }
};

// Masks are read as bytes (any non-zero byte = valid), so a NumPy bool view of arbitrary bytes is no UB.
inline bool valid(const bool* mask, int64_t b, int64_t R, int64_t r) {
  return !mask || reinterpret_cast<const unsigned char*>(mask)[b * R + r] != 0;
}

// phi in place on the first n rows of X; if P is given, P = phi'(x) = min(phi(x), 1).
template <typename T>
void apply_phi(Mat<T>& X, int64_t n, Mat<T>* P) {
  auto A = X.topRows(n).array();
  A = A.max(T(0)) + A.min(T(0)).exp();
  if (P) P->topRows(n).array() = A.min(T(1));
}

// Thread-local buffers.
template <typename T>
struct Work {
  Mat<T> X, P, Va, R, dN, dX, part, Z;
  Mat<double> acc;
  std::vector<int64_t> idx;
  Work(int64_t D, int64_t Dv, int64_t n_attn)
      : X(kBlock, D), P(kBlock, D), Va(kBlock, Dv + 1), R(kBlock, n_attn * (Dv + 1)),
        dN(kBlock, n_attn * (Dv + 1)), dX(kBlock, std::max(D, Dv)), part(D, n_attn * (Dv + 1)),
        Z(kBlock, n_attn), acc(D, n_attn * (Dv + 1)), idx(kBlock) {}
};

// Gathers the valid rows of block [r0, r1) of head (b, h) into w.X (and [v | 1] into w.Va when v is given);
// returns their count, their row numbers in w.idx.
template <typename T>
int64_t gather(Work<T>& w, const Tok<T>& x, const Tok<T>* v, const bool* mask, int64_t b, int64_t h, int64_t r0,
               int64_t r1) {
  int64_t n = 0;
  for (int64_t r = r0; r < r1; ++r) {
    if (!valid(mask, b, x.R, r)) continue;
    std::memcpy(&w.X(n, 0), x.row(b, r, h), sizeof(T) * x.C);
    if (v) {
      std::memcpy(&w.Va(n, 0), v->row(b, r, h), sizeof(T) * v->C);
      w.Va(n, v->C) = T(1);
    }
    w.idx[n++] = r;
  }
  return n;
}

template <typename T>
void zero_masked_rows(const OutTok<T>& o, const bool* mask, int64_t b, int64_t h, int64_t r0, int64_t r1) {
  if (!mask) return;
  for (int64_t r = r0; r < r1; ++r)
    if (!valid(mask, b, o.R, r)) std::memset(o.row(b, r, h), 0, sizeof(T) * o.C);
}

// kva [D, Dv + 1] = [sum_s phi(k_s) v_s^T | sum_s phi(k_s)] over valid s, for head (b, h).
template <typename T>
void kv_reduce(Work<T>& w, const Tok<T>& k, const Tok<T>& v, const bool* mask, int64_t b, int64_t h, T* kva) {
  const int64_t D = k.C, Dv1 = v.C + 1;
  auto acc = w.acc.leftCols(Dv1);
  acc.setZero();
  auto part = w.part.leftCols(Dv1);
  for (int64_t r0 = 0; r0 < k.R; r0 += kBlock) {
    const int64_t n = gather(w, k, &v, mask, b, h, r0, std::min(k.R, r0 + kBlock));
    if (n == 0) continue;
    apply_phi(w.X, n, static_cast<Mat<T>*>(nullptr));
    part.noalias() = w.X.topRows(n).transpose() * w.Va.topRows(n);
    acc += part.template cast<double>();
  }
  MapMat<T>(kva, D, Dv1) = acc.template cast<T>();
}

// Row outputs of n_attn attentions sharing the queries q: out[a] = phi(q) KV_a / (phi(q) . Ksum_a + eps),
// W = [KVa_0 | KVa_1 | ...]  [D, n_attn * (Dv + 1)].
template <typename T>
void query_forward(Work<T>& w, const Tok<T>& q, const bool* mask, int64_t b, int64_t h, const Mat<T>& W,
                   const OutTok<T>* outs, int n_attn, T eps) {
  const int64_t Dv = outs[0].C, Dv1 = Dv + 1;
  for (int64_t r0 = 0; r0 < q.R; r0 += kBlock) {
    const int64_t r1 = std::min(q.R, r0 + kBlock);
    for (int a = 0; a < n_attn; ++a) zero_masked_rows(outs[a], mask, b, h, r0, r1);
    const int64_t n = gather(w, q, static_cast<const Tok<T>*>(nullptr), mask, b, h, r0, r1);
    if (n == 0) continue;
    apply_phi(w.X, n, static_cast<Mat<T>*>(nullptr));
    w.R.topRows(n).noalias() = w.X.topRows(n) * W;
    for (int64_t i = 0; i < n; ++i) {
      const T* Ri = &w.R(i, 0);
      for (int a = 0; a < n_attn; ++a) {
        const T* num = Ri + a * Dv1;
        const T inv = T(1) / (num[Dv] + eps);
        T* o = outs[a].row(b, w.idx[i], h);
        for (int64_t j = 0; j < Dv; ++j) o[j] = num[j] * inv;
      }
    }
  }
}

// Query side of the backward for n_attn attentions sharing q (W, outs as in query_forward; grads[a] nullptr =
// zero gradient).  Writes dq for head (b, h) and returns in w.acc [D, n_attn * (Dv + 1)] the gradients of
// each attention's KVa (zero blocks for absent gradients).
template <typename T>
void query_backward(Work<T>& w, const Tok<T>& q, const bool* mask, int64_t b, int64_t h, const Mat<T>& W,
                    const Tok<T>* outs, const Tok<T>* grads, int n_attn, T eps, const OutTok<T>& dq) {
  const int64_t D = q.C, Dv = outs[0].C, Dv1 = Dv + 1;
  w.acc.setZero();
  // Active attentions (present gradient), packed: Wa = [KVa_a ...], Ks = [Ksum_a ...].
  int act[2], n_act = 0;
  for (int a = 0; a < n_attn; ++a)
    if (grads[a].p) act[n_act++] = a;
  if (n_act == 0) {
    for (int64_t r = 0; r < q.R; ++r) std::memset(dq.row(b, r, h), 0, sizeof(T) * D);
    return;
  }
  Mat<T> Wa(D, n_act * Dv1), Ks(D, n_act);
  for (int c = 0; c < n_act; ++c) {
    Wa.middleCols(c * Dv1, Dv1) = W.middleCols(act[c] * Dv1, Dv1);
    Ks.col(c) = W.col(act[c] * Dv1 + Dv);
  }
  auto dN = w.dN.leftCols(n_act * Dv1);
  auto part = w.part.leftCols(n_act * Dv1);
  auto acc = w.acc.leftCols(n_act * Dv1);
  auto Z = w.Z.leftCols(n_act);
  auto dX = w.dX.leftCols(D);
  for (int64_t r0 = 0; r0 < q.R; r0 += kBlock) {
    const int64_t r1 = std::min(q.R, r0 + kBlock);
    zero_masked_rows(dq, mask, b, h, r0, r1);
    const int64_t n = gather(w, q, static_cast<const Tok<T>*>(nullptr), mask, b, h, r0, r1);
    if (n == 0) continue;
    apply_phi(w.X, n, &w.P);
    Z.topRows(n).noalias() = w.X.topRows(n) * Ks;
    for (int64_t i = 0; i < n; ++i) {
      for (int c = 0; c < n_act; ++c) {
        const T* g = grads[act[c]].row(b, w.idx[i], h);
        const T* o = outs[act[c]].row(b, w.idx[i], h);
        T* d = &dN(i, c * Dv1);
        const T inv = T(1) / (Z(i, c) + eps);
        T dot = 0;
        for (int64_t j = 0; j < Dv; ++j) {
          dot += g[j] * o[j];
          d[j] = g[j] * inv;
        }
        d[Dv] = -dot * inv;
      }
    }
    dX.topRows(n).noalias() = dN.topRows(n) * Wa.transpose();
    for (int64_t i = 0; i < n; ++i) {
      T* o = dq.row(b, w.idx[i], h);
      const T* x = &dX(i, 0);
      const T* p = &w.P(i, 0);
      for (int64_t d = 0; d < D; ++d) o[d] = x[d] * p[d];
    }
    part.noalias() = w.X.topRows(n).transpose() * dN.topRows(n);
    acc += part.template cast<double>();
  }
  // Unpack the active blocks into their attention's slot (from the last, so no block is overwritten early).
  for (int c = n_act - 1; c >= 0; --c) {
    if (act[c] != c) {
      w.acc.middleCols(act[c] * Dv1, Dv1) = w.acc.middleCols(c * Dv1, Dv1);
      w.acc.middleCols(c * Dv1, Dv1).setZero();
    }
  }
}

// Key/value side of the backward for head (b, h): from dKVa [D, Dv + 1] (gradient of [KV | Ksum]) writes
// dk = ([v | 1] dKVa^T) * phi'(k), dv = phi(k) dKV.
template <typename T>
void key_backward(Work<T>& w, const Tok<T>& k, const Tok<T>& v, const bool* mask, int64_t b, int64_t h,
                  const Mat<T>& dKVa, const OutTok<T>& dk, const OutTok<T>& dv) {
  const int64_t D = k.C, Dv = v.C;
  auto dX = w.dX.leftCols(D);
  auto dV = w.R.leftCols(Dv);
  for (int64_t r0 = 0; r0 < k.R; r0 += kBlock) {
    const int64_t r1 = std::min(k.R, r0 + kBlock);
    zero_masked_rows(dk, mask, b, h, r0, r1);
    zero_masked_rows(dv, mask, b, h, r0, r1);
    const int64_t n = gather(w, k, &v, mask, b, h, r0, r1);
    if (n == 0) continue;
    apply_phi(w.X, n, &w.P);
    dX.topRows(n).noalias() = w.Va.topRows(n) * dKVa.transpose();
    dV.topRows(n).noalias() = w.X.topRows(n) * dKVa.leftCols(Dv);
    for (int64_t i = 0; i < n; ++i) {
      T* ok = dk.row(b, w.idx[i], h);
      T* ov = dv.row(b, w.idx[i], h);
      const T* x = &dX(i, 0);
      const T* p = &w.P(i, 0);
      for (int64_t d = 0; d < D; ++d) ok[d] = x[d] * p[d];
      const T* y = &dV(i, 0);
      for (int64_t j = 0; j < Dv; ++j) ov[j] = y[j];
    }
  }
}

// Runs body(state, bh) for bh in [0, BH) on up to num_threads threads (<= 0: the OpenMP default), one
// body.make_state() per thread.  Each (batch, head) is done by one thread start to end, so the results do not
// depend on the thread count.
template <typename F>
void for_each_head(int64_t BH, int num_threads, F&& body) {
#ifdef _OPENMP
  const int64_t want = num_threads > 0 ? num_threads : omp_get_max_threads();
#else
  const int64_t want = 1;
#endif
  const int nt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(want, BH)));
  (void)nt;
#pragma omp parallel num_threads(nt)
  {
    auto state = body.make_state();
#pragma omp for schedule(dynamic, 1)
    for (int64_t bh = 0; bh < BH; ++bh) body(state, bh);
  }
}

}  // namespace

template <typename T>
void linear_attention_forward(const T* q, const T* k, const T* v, const bool* q_mask, const bool* kv_mask,
                              int64_t B, int64_t L, int64_t S, int64_t H, int64_t D, int64_t Dv, T eps, T* out,
                              T* kv, int num_threads) {
  const Tok<T> tq{q, L, H, D}, tk{k, S, H, D}, tv{v, S, H, Dv};
  const OutTok<T> to{out, L, H, Dv};
  const int64_t Dv1 = Dv + 1;
  struct Body {
    const Tok<T>&tq, &tk, &tv;
    const OutTok<T>& to;
    const bool *qm, *km;
    int64_t H, D, Dv;
    T eps;
    T* kv;
    Work<T> make_state() const { return Work<T>(D, Dv, 1); }
    void operator()(Work<T>& w, int64_t bh) const {
      const int64_t b = bh / H, h = bh % H, Dv1 = Dv + 1;
      T* kva = kv + bh * D * Dv1;
      kv_reduce(w, tk, tv, km, b, h, kva);
      const Mat<T> W = CMapMat<T>(kva, D, Dv1);
      query_forward(w, tq, qm, b, h, W, &to, 1, eps);
    }
  } body{tq, tk, tv, to, q_mask, kv_mask, H, D, Dv, eps, kv};
  (void)Dv1;
  for_each_head(B * H, num_threads, body);
}

template <typename T>
void linear_attention_backward(const T* q, const T* k, const T* v, const bool* q_mask, const bool* kv_mask,
                               const T* out, const T* kv, const T* grad_out, int64_t B, int64_t L, int64_t S,
                               int64_t H, int64_t D, int64_t Dv, T eps, T* dq, T* dk, T* dv, int num_threads) {
  const Tok<T> tq{q, L, H, D}, tk{k, S, H, D}, tv{v, S, H, Dv}, to{out, L, H, Dv}, tg{grad_out, L, H, Dv};
  const OutTok<T> tdq{dq, L, H, D}, tdk{dk, S, H, D}, tdv{dv, S, H, Dv};
  struct Body {
    const Tok<T>&tq, &tk, &tv, &to, &tg;
    const OutTok<T>&tdq, &tdk, &tdv;
    const bool *qm, *km;
    int64_t H, D, Dv;
    T eps;
    const T* kv;
    Work<T> make_state() const { return Work<T>(D, Dv, 1); }
    void operator()(Work<T>& w, int64_t bh) const {
      const int64_t b = bh / H, h = bh % H, Dv1 = Dv + 1;
      const Mat<T> W = CMapMat<T>(kv + bh * D * Dv1, D, Dv1);
      query_backward(w, tq, qm, b, h, W, &to, &tg, 1, eps, tdq);
      const Mat<T> dKVa = w.acc.template cast<T>();
      key_backward(w, tk, tv, km, b, h, dKVa, tdk, tdv);
    }
  } body{tq, tk, tv, to, tg, tdq, tdk, tdv, q_mask, kv_mask, H, D, Dv, eps, kv};
  for_each_head(B * H, num_threads, body);
}

template <typename T>
void io_attention_forward(const T* q_i, const T* k_i, const T* v_i, const T* q_o, const T* k_o, const T* v_o,
                          const bool* mask_i, const bool* mask_o, int64_t B, int64_t N, int64_t M, int64_t H,
                          int64_t D, int64_t Dv, T eps, T* self_i, T* cross_i, T* self_o, T* cross_o, T* kv_i,
                          T* kv_o, int num_threads) {
  const Tok<T> tqi{q_i, N, H, D}, tki{k_i, N, H, D}, tvi{v_i, N, H, Dv};
  const Tok<T> tqo{q_o, M, H, D}, tko{k_o, M, H, D}, tvo{v_o, M, H, Dv};
  const OutTok<T> outs_i[2] = {{self_i, N, H, Dv}, {cross_i, N, H, Dv}};
  const OutTok<T> outs_o[2] = {{self_o, M, H, Dv}, {cross_o, M, H, Dv}};
  struct Body {
    const Tok<T>&tqi, &tki, &tvi, &tqo, &tko, &tvo;
    const OutTok<T>*outs_i, *outs_o;
    const bool *mi, *mo;
    int64_t H, D, Dv;
    T eps;
    T *kv_i, *kv_o;
    Work<T> make_state() const { return Work<T>(D, Dv, 2); }
    void operator()(Work<T>& w, int64_t bh) const {
      const int64_t b = bh / H, h = bh % H, Dv1 = Dv + 1;
      T* kvai = kv_i + bh * D * Dv1;
      T* kvao = kv_o + bh * D * Dv1;
      kv_reduce(w, tki, tvi, mi, b, h, kvai);
      kv_reduce(w, tko, tvo, mo, b, h, kvao);
      Mat<T> W(D, 2 * Dv1);
      W.leftCols(Dv1) = CMapMat<T>(kvai, D, Dv1);
      W.rightCols(Dv1) = CMapMat<T>(kvao, D, Dv1);
      query_forward(w, tqi, mi, b, h, W, outs_i, 2, eps);  // [self_i | cross_i]
      W.leftCols(Dv1) = CMapMat<T>(kvao, D, Dv1);
      W.rightCols(Dv1) = CMapMat<T>(kvai, D, Dv1);
      query_forward(w, tqo, mo, b, h, W, outs_o, 2, eps);  // [self_o | cross_o]
    }
  } body{tqi, tki, tvi, tqo, tko, tvo, outs_i, outs_o, mask_i, mask_o, H, D, Dv, eps, kv_i, kv_o};
  for_each_head(B * H, num_threads, body);
}

template <typename T>
void io_attention_backward(const T* q_i, const T* k_i, const T* v_i, const T* q_o, const T* k_o, const T* v_o,
                           const bool* mask_i, const bool* mask_o, const T* self_i, const T* cross_i,
                           const T* self_o, const T* cross_o, const T* kv_i, const T* kv_o, const T* g_self_i,
                           const T* g_cross_i, const T* g_self_o, const T* g_cross_o, int64_t B, int64_t N,
                           int64_t M, int64_t H, int64_t D, int64_t Dv, T eps, T* dq_i, T* dk_i, T* dv_i, T* dq_o,
                           T* dk_o, T* dv_o, int num_threads) {
  const Tok<T> tqi{q_i, N, H, D}, tki{k_i, N, H, D}, tvi{v_i, N, H, Dv};
  const Tok<T> tqo{q_o, M, H, D}, tko{k_o, M, H, D}, tvo{v_o, M, H, Dv};
  const Tok<T> outs_i[2] = {{self_i, N, H, Dv}, {cross_i, N, H, Dv}};
  const Tok<T> outs_o[2] = {{self_o, M, H, Dv}, {cross_o, M, H, Dv}};
  const Tok<T> grads_i[2] = {{g_self_i, N, H, Dv}, {g_cross_i, N, H, Dv}};
  const Tok<T> grads_o[2] = {{g_self_o, M, H, Dv}, {g_cross_o, M, H, Dv}};
  const OutTok<T> tdqi{dq_i, N, H, D}, tdki{dk_i, N, H, D}, tdvi{dv_i, N, H, Dv};
  const OutTok<T> tdqo{dq_o, M, H, D}, tdko{dk_o, M, H, D}, tdvo{dv_o, M, H, Dv};
  struct Body {
    const Tok<T>&tqi, &tki, &tvi, &tqo, &tko, &tvo;
    const Tok<T>*outs_i, *outs_o, *grads_i, *grads_o;
    const OutTok<T>&tdqi, &tdki, &tdvi, &tdqo, &tdko, &tdvo;
    const bool *mi, *mo;
    int64_t H, D, Dv;
    T eps;
    const T *kv_i, *kv_o;
    Work<T> make_state() const { return Work<T>(D, Dv, 2); }
    void operator()(Work<T>& w, int64_t bh) const {
      const int64_t b = bh / H, h = bh % H, Dv1 = Dv + 1;
      const auto KVi = CMapMat<T>(kv_i + bh * D * Dv1, D, Dv1);
      const auto KVo = CMapMat<T>(kv_o + bh * D * Dv1, D, Dv1);
      Mat<T> W(D, 2 * Dv1);
      // Image queries: [self_i (keys i) | cross_i (keys o)].
      W.leftCols(Dv1) = KVi;
      W.rightCols(Dv1) = KVo;
      query_backward(w, tqi, mi, b, h, W, outs_i, grads_i, 2, eps, tdqi);
      Mat<double> dKVi = w.acc.leftCols(Dv1), dKVo = w.acc.rightCols(Dv1);
      // Object queries: [self_o (keys o) | cross_o (keys i)].
      W.leftCols(Dv1) = KVo;
      W.rightCols(Dv1) = KVi;
      query_backward(w, tqo, mo, b, h, W, outs_o, grads_o, 2, eps, tdqo);
      dKVo += w.acc.leftCols(Dv1);
      dKVi += w.acc.rightCols(Dv1);
      key_backward(w, tki, tvi, mi, b, h, Mat<T>(dKVi.template cast<T>()), tdki, tdvi);
      key_backward(w, tko, tvo, mo, b, h, Mat<T>(dKVo.template cast<T>()), tdko, tdvo);
    }
  } body{tqi,     tki,     tvi,  tqo,  tko,  tvo,  outs_i, outs_o, grads_i, grads_o, tdqi, tdki,
         tdvi,    tdqo,    tdko, tdvo, mask_i, mask_o, H,    D,      Dv,      eps,  kv_i, kv_o};
  for_each_head(B * H, num_threads, body);
}

#define PM_INSTANTIATE(T)                                                                                      \
  template void linear_attention_forward<T>(const T*, const T*, const T*, const bool*, const bool*, int64_t,   \
                                            int64_t, int64_t, int64_t, int64_t, int64_t, T, T*, T*, int);       \
  template void linear_attention_backward<T>(const T*, const T*, const T*, const bool*, const bool*, const T*, \
                                             const T*, const T*, int64_t, int64_t, int64_t, int64_t, int64_t,  \
                                             int64_t, T, T*, T*, T*, int);                                     \
  template void io_attention_forward<T>(const T*, const T*, const T*, const T*, const T*, const T*,            \
                                        const bool*, const bool*, int64_t, int64_t, int64_t, int64_t, int64_t, \
                                        int64_t, T, T*, T*, T*, T*, T*, T*, int);                              \
  template void io_attention_backward<T>(const T*, const T*, const T*, const T*, const T*, const T*,           \
                                         const bool*, const bool*, const T*, const T*, const T*, const T*,     \
                                         const T*, const T*, const T*, const T*, const T*, const T*, int64_t,  \
                                         int64_t, int64_t, int64_t, int64_t, int64_t, T, T*, T*, T*, T*, T*,   \
                                         T*, int);

PM_INSTANTIATE(float)
PM_INSTANTIATE(double)
#undef PM_INSTANTIATE

}  // namespace pm
