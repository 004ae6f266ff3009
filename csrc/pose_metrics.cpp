// ADD / ADD-S pose errors and the exact KD-tree they share (see pose_metrics.h for shapes and semantics).
#include "pose_metrics.h"

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

#ifdef _OPENMP
#include <omp.h>
#endif

// The lane searches below are SIMD over queries; where AVX-512 is available, let GCC use full 512-bit vectors
// (its default for recent Intel targets is 256) and search 16 queries at once.
#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__)
#pragma GCC target("prefer-vector-width=512")
#endif

namespace pm {
namespace {

using Mat3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
using Vec3 = Eigen::Vector3d;
using Node = PointIndex::Node;

constexpr int64_t kChunk = 2048;  // points of one pose per task (keeps K = 1 parallel too)

inline int threads_for(int num_threads, int64_t tasks) {
#ifdef _OPENMP
  const int n = num_threads > 0 ? num_threads : omp_get_max_threads();
#else
  const int n = 1;
  (void)num_threads;
#endif
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(n, tasks)));
}

inline double sq(double v) { return v * v; }

// An upper bound of a squared distance, inflated a little so that the point realising it is never pruned by
// rounding (the search then always returns an actually computed distance).
inline double inflate(double d2) { return d2 * (1.0 + 1e-9) + 1e-300; }

// Mean over points of ||D x + dt|| for one pose; x read through (X, Y, Z) with a stride.
inline double add_range(const Mat3& D, const Vec3& dt, const double* X, const double* Y, const double* Z,
                        int64_t stride, int64_t begin, int64_t end) {
  const double d00 = D(0, 0), d01 = D(0, 1), d02 = D(0, 2), d10 = D(1, 0), d11 = D(1, 1), d12 = D(1, 2),
               d20 = D(2, 0), d21 = D(2, 1), d22 = D(2, 2), e0 = dt(0), e1 = dt(1), e2 = dt(2);
  double s = 0.0;
#pragma omp simd reduction(+ : s)
  for (int64_t i = begin; i < end; ++i) {
    const double x = X[i * stride], y = Y[i * stride], z = Z[i * stride];
    const double a = d00 * x + d01 * y + d02 * z + e0;
    const double b = d10 * x + d11 * y + d12 * z + e1;
    const double c = d20 * x + d21 * y + d22 * z + e2;
    s += std::sqrt(a * a + b * b + c * c);
  }
  return s;
}

// ADD over K poses with the point layout given by (X, Y, Z, stride); tasks = (pose, chunk of points).
void add_impl(const double* X, const double* Y, const double* Z, int64_t stride, int64_t P, const double* R_est,
              const double* t_est, const double* R_gt, const double* t_gt, int64_t K, double* out,
              int num_threads) {
  if (K <= 0) return;
  const int64_t nch = (P + kChunk - 1) / kChunk;
  const int64_t ntasks = K * nch;
  std::vector<double> part(static_cast<size_t>(ntasks));
  const int nt = threads_for(num_threads, ntasks);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nt) if (nt > 1)
  for (int64_t task = 0; task < ntasks; ++task) {
    const int64_t k = task / nch, c = task % nch;
    const Mat3 D = Eigen::Map<const Mat3>(R_est + 9 * k) - Eigen::Map<const Mat3>(R_gt + 9 * k);
    const Vec3 dt = Eigen::Map<const Vec3>(t_est + 3 * k) - Eigen::Map<const Vec3>(t_gt + 3 * k);
    part[task] = add_range(D, dt, X, Y, Z, stride, c * kChunk, std::min(P, (c + 1) * kChunk));
  }
  for (int64_t k = 0; k < K; ++k) {
    double s = 0.0;
    for (int64_t c = 0; c < nch; ++c) s += part[k * nch + c];
    out[k] = s / static_cast<double>(P);
  }
}

// How one pose's ADD-S is searched (chosen from R_est).
enum Mode : int {
  kOrthogonal = 0,  // R_e^T R_e = I (to 1e-12): distances in the model frame, y = R_e^T (g - t_e)
  kGeneral = 1,     // invertible R_e: camera-frame distances ||h - R_e q||, box bounds scaled by sigma_min^2
  kBrute = 2,       // singular / cond > 1e6: brute force in the camera frame
};

#ifdef __AVX512F__
constexpr int kLanes = 16;
#else
constexpr int kLanes = 8;
#endif
static_assert(kChunk % kLanes == 0, "chunks hold whole lane groups");

// Squared distance from point q to box [lo, hi].
inline double point_box(const double* q, const double* lo, const double* hi) {
  double s = 0.0;
  for (int d = 0; d < 3; ++d) {
    const double g = std::max(0.0, std::max(lo[d] - q[d], q[d] - hi[d]));
    s += g * g;
  }
  return s;
}

}  // namespace

// Exact nearest neighbour (with its index) of single model-frame queries: depth first, nearer child first,
// a child entered only when its box is closer than the current best.
struct NNSearch {
  const PointIndex::Node* nodes;
  const double *X, *Y, *Z;
  double q[3] = {0, 0, 0};
  double best = 0.0;
  int32_t best_i = -1;

  explicit NNSearch(const PointIndex& t) : nodes(t.nodes_.data()), X(t.x_.data()), Y(t.y_.data()), Z(t.z_.data()) {}

  void visit(int32_t ni) {
    const Node& n = nodes[ni];
    if (n.dim < 0) {
      for (int32_t i = n.a; i < n.b; ++i) {
        const double d = sq(q[0] - X[i]) + sq(q[1] - Y[i]) + sq(q[2] - Z[i]);
        if (d < best) {
          best = d;
          best_i = i;
        }
      }
      return;
    }
    int32_t first = n.a, second = n.b;
    if (q[n.dim] >= n.split) std::swap(first, second);
    if (point_box(q, nodes[first].lo, nodes[first].hi) < best) visit(first);
    if (point_box(q, nodes[second].lo, nodes[second].hi) < best) visit(second);
  }

  // Searches with `bound` (an upper bound of the squared NN distance, or +inf).
  void run(double bound) {
    best = bound;
    best_i = -1;
    if (point_box(q, nodes[0].lo, nodes[0].hi) < best) visit(0);
  }
};

// Exact ADD-S nearest distances of W queries searched together, one SIMD lane each: a node is entered when its
// box may still improve the bound of any lane (nearer child first, by the lanes' mean), and a leaf reached is
// scanned for all lanes at once.  Queries arrive as W consecutive model points in tree order (spatially
// compact), so the lanes mostly need the same nodes.
template <int MODE, int W>
struct LaneSearch {
  const PointIndex::Node* nodes;
  const double *X, *Y, *Z;
  alignas(64) double yx[W], yy[W], yz[W];  // queries in the model frame (box bounds; kOrthogonal: distances too)
  alignas(64) double hx[W], hy[W], hz[W];  // kGeneral: queries in the camera frame, minus t_e (distances)
  alignas(64) double best[W];              // squared-distance bounds
  double cy[3] = {0, 0, 0};                // mean of the lanes (visiting order)
  const double* R = nullptr;               // kGeneral: R_e (row-major)
  double s2 = 1.0;                         // kGeneral: sigma_min(R_e)^2

  explicit LaneSearch(const PointIndex& t) : nodes(t.nodes_.data()), X(t.x_.data()), Y(t.y_.data()), Z(t.z_.data()) {}

  inline bool any_within(const Node& n) const {
    const double lo0 = n.lo[0], lo1 = n.lo[1], lo2 = n.lo[2], hi0 = n.hi[0], hi1 = n.hi[1], hi2 = n.hi[2];
    const double sc = MODE == kGeneral ? s2 : 1.0;
    int any = 0;
#pragma omp simd reduction(| : any)
    for (int l = 0; l < W; ++l) {
      const double gx = std::max(std::max(lo0 - yx[l], yx[l] - hi0), 0.0);
      const double gy = std::max(std::max(lo1 - yy[l], yy[l] - hi1), 0.0);
      const double gz = std::max(std::max(lo2 - yz[l], yz[l] - hi2), 0.0);
      any |= (sc * (gx * gx + gy * gy + gz * gz) < best[l]) ? 1 : 0;
    }
    return any != 0;
  }

  inline void leaf(const Node& n) {
    const double* qx = MODE == kGeneral ? hx : yx;
    const double* qy = MODE == kGeneral ? hy : yy;
    const double* qz = MODE == kGeneral ? hz : yz;
    double b[W];
    for (int l = 0; l < W; ++l) b[l] = best[l];
    for (int32_t j = n.a; j < n.b; ++j) {
      double px = X[j], py = Y[j], pz = Z[j];
      if constexpr (MODE == kGeneral) {
        const double ex = R[0] * px + R[1] * py + R[2] * pz, ey = R[3] * px + R[4] * py + R[5] * pz,
                     ez = R[6] * px + R[7] * py + R[8] * pz;
        px = ex;
        py = ey;
        pz = ez;
      }
#pragma omp simd
      for (int l = 0; l < W; ++l) {
        const double d = sq(qx[l] - px) + sq(qy[l] - py) + sq(qz[l] - pz);
        b[l] = d < b[l] ? d : b[l];
      }
    }
    for (int l = 0; l < W; ++l) best[l] = b[l];
  }

  void visit(int32_t ni) {
    const Node& n = nodes[ni];
    if (n.dim < 0) {
      leaf(n);
      return;
    }
    int32_t first = n.a, second = n.b;
    if (cy[n.dim] >= n.split) std::swap(first, second);
    if (any_within(nodes[first])) visit(first);
    if (any_within(nodes[second])) visit(second);
  }

  // All W lanes must be set (pad a short group with copies of a real query).
  void run() {
    double c0 = 0.0, c1 = 0.0, c2 = 0.0;
    for (int l = 0; l < W; ++l) {
      c0 += yx[l];
      c1 += yy[l];
      c2 += yz[l];
    }
    cy[0] = c0 / W;
    cy[1] = c1 / W;
    cy[2] = c2 / W;
    if (any_within(nodes[0])) visit(0);
  }
};

PointIndex::PointIndex(const double* pts, int64_t P, int leaf_size) : P_(P), leaf_size_(std::max(1, leaf_size)) {
  std::vector<int32_t> perm(static_cast<size_t>(P));
  std::iota(perm.begin(), perm.end(), 0);
  nodes_.reserve(static_cast<size_t>(4 * (P / leaf_size_) + 2));
  if (P > 0) build(0, static_cast<int32_t>(P), perm, pts);
  order_ = perm;
  x_.resize(P);
  y_.resize(P);
  z_.resize(P);
  for (int64_t i = 0; i < P; ++i) {
    x_[i] = pts[3 * perm[i]];
    y_[i] = pts[3 * perm[i] + 1];
    z_[i] = pts[3 * perm[i] + 2];
  }
}

int32_t PointIndex::build(int32_t lo, int32_t hi, std::vector<int32_t>& perm, const double* pts) {
  const int32_t id = static_cast<int32_t>(nodes_.size());
  nodes_.push_back(Node{lo, hi, -1, 0.0, {0, 0, 0}, {0, 0, 0}});
  double mn[3] = {pts[3 * perm[lo]], pts[3 * perm[lo] + 1], pts[3 * perm[lo] + 2]};
  double mx[3] = {mn[0], mn[1], mn[2]};
  for (int32_t i = lo + 1; i < hi; ++i) {
    for (int d = 0; d < 3; ++d) {
      const double v = pts[3 * perm[i] + d];
      mn[d] = std::min(mn[d], v);
      mx[d] = std::max(mx[d], v);
    }
  }
  for (int d = 0; d < 3; ++d) {
    nodes_[id].lo[d] = mn[d];
    nodes_[id].hi[d] = mx[d];
  }
  if (hi - lo <= leaf_size_) return id;
  int dim = 0;
  for (int d = 1; d < 3; ++d)
    if (mx[d] - mn[d] > mx[dim] - mn[dim]) dim = d;
  // Median split by count (also splits duplicates, so leaves stay small whatever the data).
  const int32_t mid = lo + (hi - lo) / 2;
  std::nth_element(perm.begin() + lo, perm.begin() + mid, perm.begin() + hi,
                   [&](int32_t a, int32_t b) { return pts[3 * a + dim] < pts[3 * b + dim]; });
  double lo_val = -std::numeric_limits<double>::infinity();
  for (int32_t i = lo; i < mid; ++i) lo_val = std::max(lo_val, pts[3 * perm[i] + dim]);
  const double hi_val = pts[3 * perm[mid] + dim];
  const int32_t left = build(lo, mid, perm, pts);
  const int32_t right = build(mid, hi, perm, pts);
  Node& n = nodes_[id];
  n.a = left;
  n.b = right;
  n.dim = dim;
  n.split = 0.5 * lo_val + 0.5 * hi_val;
  return id;
}

void PointIndex::copy_points(double* out) const {
  for (int64_t i = 0; i < P_; ++i) {
    const int64_t o = order_[i];
    out[3 * o] = x_[i];
    out[3 * o + 1] = y_[i];
    out[3 * o + 2] = z_[i];
  }
}

void PointIndex::nearest(const double* queries, int64_t Q, double* dist, int64_t* idx, int num_threads) const {
  if (Q <= 0) return;
  const int64_t nch = (Q + kChunk - 1) / kChunk;
  const int nt = threads_for(num_threads, nch);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nt) if (nt > 1)
  for (int64_t c = 0; c < nch; ++c) {
    NNSearch s(*this);
    double prev_q[3] = {0, 0, 0}, prev_d = 0.0;
    const int64_t end = std::min(Q, (c + 1) * kChunk);
    for (int64_t i = c * kChunk; i < end; ++i) {
      for (int d = 0; d < 3; ++d) s.q[d] = queries[3 * i + d];
      double bound = std::numeric_limits<double>::infinity();
      if (i > c * kChunk) {  // warm start: the previous query's distance plus the step to this one
        const double step = std::sqrt(sq(s.q[0] - prev_q[0]) + sq(s.q[1] - prev_q[1]) + sq(s.q[2] - prev_q[2]));
        bound = inflate(sq(prev_d + step));
      }
      s.run(bound);
      if (s.best_i < 0) {  // only with overflowing (|x| > 1e150) coordinates: scan everything
        s.best_i = 0;
        s.best = sq(s.q[0] - x_[0]) + sq(s.q[1] - y_[0]) + sq(s.q[2] - z_[0]);
        for (int32_t j = 1; j < static_cast<int32_t>(P_); ++j) {
          const double d = sq(s.q[0] - x_[j]) + sq(s.q[1] - y_[j]) + sq(s.q[2] - z_[j]);
          if (d < s.best) {
            s.best = d;
            s.best_i = j;
          }
        }
      }
      dist[i] = std::sqrt(s.best);
      idx[i] = order_[s.best_i];
      for (int d = 0; d < 3; ++d) prev_q[d] = s.q[d];
      prev_d = dist[i];
    }
  }
}

double PointIndex::adds_range(const double* Re_p, const double* te_p, const double* Rg_p, const double* tg_p,
                              int mode, double s2, int32_t begin, int32_t end) const {
  constexpr int W = kLanes;
  const Eigen::Map<const Mat3> Re(Re_p), Rg(Rg_p);
  const Eigen::Map<const Vec3> te(te_p), tg(tg_p);
  const Vec3 dtc = tg - te;  // camera frame, minus t_e: h = R_g x + (t_g - t_e)
  double sum = 0.0;
  if (mode == kBrute) {
    const double* R = Re_p;
    for (int32_t i = begin; i < end; ++i) {
      const Vec3 h = Rg * Vec3(x_[i], y_[i], z_[i]) + dtc;
      double m = std::numeric_limits<double>::infinity();
#pragma omp simd reduction(min : m)
      for (int32_t j = 0; j < static_cast<int32_t>(P_); ++j) {
        const double x = x_[j], y = y_[j], z = z_[j];
        const double d = sq(h(0) - (R[0] * x + R[1] * y + R[2] * z)) + sq(h(1) - (R[3] * x + R[4] * y + R[5] * z)) +
                         sq(h(2) - (R[6] * x + R[7] * y + R[8] * z));
        m = d < m ? d : m;
      }
      sum += std::sqrt(m);
    }
    return sum;
  }
  if (mode == kOrthogonal) {
    // y = R_e^T (R_g x + t_g - t_e) = A x + b;  ||y - q|| is the camera-frame distance ||h - R_e q||.
    const Mat3 A = Re.transpose() * Rg;
    const Vec3 b = Re.transpose() * dtc;
    LaneSearch<kOrthogonal, W> s(*this);
    for (int32_t g = begin; g < end; g += W) {
      const int m = static_cast<int>(std::min<int32_t>(W, end - g));
      for (int l = 0; l < W; ++l) {
        const int32_t j = g + std::min(l, m - 1);
        const double x = x_[j], y = y_[j], z = z_[j];
        const double v0 = A(0, 0) * x + A(0, 1) * y + A(0, 2) * z + b(0);
        const double v1 = A(1, 0) * x + A(1, 1) * y + A(1, 2) * z + b(1);
        const double v2 = A(2, 0) * x + A(2, 1) * y + A(2, 2) * z + b(2);
        s.yx[l] = v0;
        s.yy[l] = v1;
        s.yz[l] = v2;
        s.best[l] = inflate(sq(v0 - x) + sq(v1 - y) + sq(v2 - z));  // bound: the point's own estimate-posed copy
      }
      s.run();
      for (int l = 0; l < m; ++l) sum += std::sqrt(s.best[l]);
    }
    return sum;
  }
  // kGeneral: descend in the model frame at y = R_e^{-1} h; evaluate ||h - R_e q|| exactly.
  const Mat3 Rinv = Re.inverse();
  LaneSearch<kGeneral, W> s(*this);
  s.R = Re_p;
  s.s2 = s2;
  for (int32_t g = begin; g < end; g += W) {
    const int m = static_cast<int>(std::min<int32_t>(W, end - g));
    for (int l = 0; l < W; ++l) {
      const int32_t j = g + std::min(l, m - 1);
      const Vec3 xv(x_[j], y_[j], z_[j]);
      const Vec3 h = Rg * xv + dtc;
      const Vec3 y = Rinv * h;
      s.hx[l] = h(0);
      s.hy[l] = h(1);
      s.hz[l] = h(2);
      s.yx[l] = y(0);
      s.yy[l] = y(1);
      s.yz[l] = y(2);
      s.best[l] = inflate((h - Re * xv).squaredNorm());
    }
    s.run();
    for (int l = 0; l < m; ++l) sum += std::sqrt(s.best[l]);
  }
  return sum;
}

void PointIndex::adds(const double* R_est, const double* t_est, const double* R_gt, const double* t_gt, int64_t K,
                      double* out, int num_threads) const {
  if (K <= 0) return;
  std::vector<int> mode(static_cast<size_t>(K));
  std::vector<double> s2(static_cast<size_t>(K), 1.0);
  for (int64_t k = 0; k < K; ++k) {
    const Eigen::Map<const Mat3> Re(R_est + 9 * k);
    const Eigen::Matrix3d G = Re.transpose() * Re;
    if ((G - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff() <= 1e-12) {
      mode[k] = kOrthogonal;
      continue;
    }
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(G, Eigen::EigenvaluesOnly);
    const double ev_min = eig.eigenvalues()(0), ev_max = eig.eigenvalues()(2);
    if (!(ev_max > 0.0) || !std::isfinite(ev_max) || !(ev_min > 1e-12 * ev_max)) {
      mode[k] = kBrute;
    } else {
      mode[k] = kGeneral;
      s2[k] = ev_min * (1.0 - 1e-9);
    }
  }
  const int64_t nch = (P_ + kChunk - 1) / kChunk;
  const int64_t ntasks = K * nch;
  std::vector<double> part(static_cast<size_t>(ntasks));
  const int nt = threads_for(num_threads, ntasks);
#pragma omp parallel for schedule(dynamic, 1) num_threads(nt) if (nt > 1)
  for (int64_t task = 0; task < ntasks; ++task) {
    const int64_t k = task / nch, c = task % nch;
    part[task] = adds_range(R_est + 9 * k, t_est + 3 * k, R_gt + 9 * k, t_gt + 3 * k, mode[k], s2[k],
                            static_cast<int32_t>(c * kChunk), static_cast<int32_t>(std::min(P_, (c + 1) * kChunk)));
  }
  for (int64_t k = 0; k < K; ++k) {
    double s = 0.0;
    for (int64_t c = 0; c < nch; ++c) s += part[k * nch + c];
    out[k] = s / static_cast<double>(P_);
  }
}

void PointIndex::add(const double* R_est, const double* t_est, const double* R_gt, const double* t_gt, int64_t K,
                     double* out, int num_threads) const {
  add_impl(x_.data(), y_.data(), z_.data(), 1, P_, R_est, t_est, R_gt, t_gt, K, out, num_threads);
}

void pose_add(const double* points, int64_t P, const double* R_est, const double* t_est, const double* R_gt,
              const double* t_gt, int64_t K, double* out, int num_threads) {
  add_impl(points, points + 1, points + 2, 3, P, R_est, t_est, R_gt, t_gt, K, out, num_threads);
}

void pose_adds(const double* points, int64_t P, const double* R_est, const double* t_est, const double* R_gt,
               const double* t_gt, int64_t K, double* out, int num_threads) {
  const PointIndex index(points, P);
  index.adds(R_est, t_est, R_gt, t_gt, K, out, num_threads);
}

}  // namespace pm
