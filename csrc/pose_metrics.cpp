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

// The cell grid of pose_metrics.h: cells of side h (the model points' median nearest-neighbour spacing) over the
// model's box plus a margin; the cells within three cells of a model point are built (fewer rings where that would
// exceed 2^18 cells), each keeping, as coordinates, every point within r_c = d_c + h sqrt(3) of its centre (d_c: the
// centre's nearest distance).  For a query q in the
// cell, |q - centre| <= h sqrt(3) / 2, so its nearest point p* has |p* - q| <= d_c + h sqrt(3) / 2 and
// |p* - centre| <= r_c: the list holds p*.  r_c is inflated by a relative 1e-9 and an absolute slack covering the
// rounding of the cell lookup.  Cells not built, or with more than kCap points, send their queries to the tree.
struct CellGrid {
  static constexpr int32_t kCap = 128;
  static constexpr int64_t kMaxCells = int64_t{1} << 22;  // the dense cell table: 16 MB at most
  static constexpr int64_t kMaxBuilt = int64_t{1} << 18;  // built cells (their lists: <= 128 MB of indices)
  static constexpr int64_t kMaxStored = int64_t{1} << 23; // candidate coordinates kept: <= 192 MB
  static constexpr int64_t kRing = 3;  // fine cells built within kRing cells of a model point (fewer if too many)
  static constexpr int64_t kMaxOuterCells = int64_t{1} << 15;  // the outer grid's cells (all built)
  static constexpr double kOuterSpacing = 4.0;                 // its cell side, in model spacings (at least)
  double lo[3] = {0, 0, 0};
  double inv_h = 0.0;
  int64_t n[3] = {0, 0, 0};
  std::vector<int32_t> id_of;   // [n0 n1 n2] dense cell -> built cell, -1 none
  std::vector<int32_t> start;   // [built + 1]: cell id's candidates are start[id] .. start[id + 1] - 1
  std::vector<double> xyz;      // candidate coordinates, cell by cell, each cell one block [x..., y..., z...]

  bool empty() const { return start.empty(); }

  // The built cell of a model-frame point, or -1.
  inline int32_t cell(double qx, double qy, double qz) const {
    const double a = (qx - lo[0]) * inv_h, b = (qy - lo[1]) * inv_h, c = (qz - lo[2]) * inv_h;
    if (!(a >= 0.0 && b >= 0.0 && c >= 0.0 && a < n[0] && b < n[1] && c < n[2])) return -1;
    return id_of[(static_cast<int64_t>(c) * n[1] + static_cast<int64_t>(b)) * n[0] + static_cast<int64_t>(a)];
  }

  // Squared distance from q to the nearest candidate of built cell id.
  inline double nearest2(int32_t id, double qx, double qy, double qz) const {
    double m = std::numeric_limits<double>::infinity();
    const int32_t c = start[id + 1] - start[id];
    const double* X = xyz.data() + 3 * static_cast<int64_t>(start[id]);
    const double *Y = X + c, *Z = X + 2 * c;
#pragma omp simd reduction(min : m)
    for (int32_t j = 0; j < c; ++j) {
      const double d = sq(qx - X[j]) + sq(qy - Y[j]) + sq(qz - Z[j]);
      m = d < m ? d : m;
    }
    return m;
  }

  // Asks the cache for the start of cell id's block (the list of a query a few steps ahead).
  inline void prefetch(int32_t id) const {
    const char* p = reinterpret_cast<const char*>(xyz.data() + 3 * static_cast<int64_t>(start[id]));
    const int64_t bytes = 24 * static_cast<int64_t>(start[id + 1] - start[id]);
    for (int64_t o = 0; o < std::min<int64_t>(bytes, 1024); o += 64) __builtin_prefetch(p + o);
  }

  // The median distance from up to 128 points (evenly spread in tree order) to their nearest other point (> 0).
  static double spacing(const PointIndex& t) {
    const int64_t P = t.P_, S = std::min<int64_t>(P, 128);
    std::vector<double> d;
    for (int64_t k = 0; k < S; ++k) {
      const int64_t i = k * P / S;
      double m = std::numeric_limits<double>::infinity();
      for (int64_t j = 0; j < P; ++j) {
        const double v = sq(t.x_[i] - t.x_[j]) + sq(t.y_[i] - t.y_[j]) + sq(t.z_[i] - t.z_[j]);
        if (v > 0.0 && v < m) m = v;
      }
      if (std::isfinite(m)) d.push_back(std::sqrt(m));
    }
    if (d.empty()) return 0.0;
    std::nth_element(d.begin(), d.begin() + d.size() / 2, d.end());
    return d[d.size() / 2];
  }

  // Builds the grid of `t` (left empty for tiny or degenerate models, where the tree alone is as fast).
  // outer = false: the fine grid (cells of the model spacing, built within kRing cells of a model point);
  // outer = true: the outer grid (coarser cells over the box plus half its extent, every cell built), which
  // answers the queries that land in empty space, inside or around the model's box.
  void build(const PointIndex& t, int num_threads, bool outer, int64_t budget) {
    const int64_t P = t.P_;
    if (P < 64) return;
    const Node& root = t.nodes_[0];
    double emax = 0.0, cmax = 0.0;
    for (int d = 0; d < 3; ++d) {
      emax = std::max(emax, root.hi[d] - root.lo[d]);
      cmax = std::max({cmax, std::abs(root.lo[d]), std::abs(root.hi[d])});
    }
    if (!(emax > 0.0) || !(emax < 1e100) || !(cmax < 1e100)) return;
    const double h0 = spacing(t);
    if (!(h0 > 1e-6 * emax)) return;
    const double margin = (outer ? 0.5 : 0.05) * emax;
    const int64_t max_cells = outer ? kMaxOuterCells : kMaxCells;
    double h = h0;
    if (outer) {  // at least kOuterSpacing model spacings, and no more than max_cells cells
      double vol = 1.0;
      for (int d = 0; d < 3; ++d) vol *= std::max(root.hi[d] - root.lo[d] + 2.0 * margin, h0);
      h = std::max(kOuterSpacing * h0, std::cbrt(vol / static_cast<double>(max_cells)));
    }
    for (;;) {  // coarser cells until the dense table fits
      int64_t total = 1;
      for (int d = 0; d < 3; ++d) {
        n[d] = static_cast<int64_t>(std::ceil((root.hi[d] - root.lo[d] + 2.0 * margin) / h)) + 1;
        total *= n[d];
      }
      if (total <= max_cells) break;
      h *= 1.25;
    }
    for (int d = 0; d < 3; ++d) lo[d] = root.lo[d] - margin;
    inv_h = 1.0 / h;
    const int64_t total = n[0] * n[1] * n[2];
    std::vector<int64_t> todo;
    if (outer) {  // every cell
      id_of.assign(static_cast<size_t>(total), -2);
      todo.resize(static_cast<size_t>(total));
      std::iota(todo.begin(), todo.end(), int64_t{0});
    } else {  // the cells within kRing cells of a model point (fewer where that would be too many cells)
      for (int64_t ring = kRing; ring >= 1; --ring) {
        const int64_t limit = ring > 1 ? std::min(budget, kMaxBuilt) : kMaxBuilt;  // one ring whatever the budget
        id_of.assign(static_cast<size_t>(total), -1);
        todo.clear();
        for (int64_t i = 0; i < P && static_cast<int64_t>(todo.size()) <= limit; ++i) {
          const int64_t a = static_cast<int64_t>((t.x_[i] - lo[0]) * inv_h),
                        b = static_cast<int64_t>((t.y_[i] - lo[1]) * inv_h),
                        c = static_cast<int64_t>((t.z_[i] - lo[2]) * inv_h);
          for (int64_t dc = -ring; dc <= ring; ++dc)
            for (int64_t db = -ring; db <= ring; ++db)
              for (int64_t da = -ring; da <= ring; ++da) {
                const int64_t aa = a + da, bb = b + db, cc = c + dc;
                if (aa < 0 || bb < 0 || cc < 0 || aa >= n[0] || bb >= n[1] || cc >= n[2]) continue;
                const int64_t id = (cc * n[1] + bb) * n[0] + aa;
                if (id_of[id] == -1) {
                  id_of[id] = -2;
                  todo.push_back(id);
                }
              }
        }
        if (static_cast<int64_t>(todo.size()) <= limit) break;
      }
    }
    if (static_cast<int64_t>(todo.size()) > kMaxBuilt) {  // a huge model: the tree alone
      id_of.clear();
      return;
    }
    const double diag = h * std::sqrt(3.0);
    const double slack = 1e-6 * h + 1e-14 * (cmax + margin + emax);
    const int64_t nb = static_cast<int64_t>(todo.size());
    std::vector<std::vector<int32_t>> lists(static_cast<size_t>(nb));
    std::vector<uint8_t> ok(static_cast<size_t>(nb), 0);
    const int nt = threads_for(num_threads, nb / 256 + 1);
#pragma omp parallel for schedule(dynamic, 64) num_threads(nt) if (nt > 1)
    for (int64_t k = 0; k < nb; ++k) {
      const int64_t id = todo[k];
      const int64_t a = id % n[0], b = (id / n[0]) % n[1], c = id / (n[0] * n[1]);
      NNSearch s(t);
      s.q[0] = lo[0] + (a + 0.5) * h;
      s.q[1] = lo[1] + (b + 0.5) * h;
      s.q[2] = lo[2] + (c + 0.5) * h;
      s.run(std::numeric_limits<double>::infinity());
      const double r = (std::sqrt(s.best) + diag) * (1.0 + 1e-9) + slack;
      if (collect(t, 0, s.q, r * r, lists[k])) ok[k] = 1;
      else lists[k].clear();
    }
    start.assign(1, 0);
    int64_t stored = 0;
    for (int64_t k = 0; k < nb; ++k) {
      if (!ok[k] || stored + static_cast<int64_t>(lists[k].size()) > kMaxStored) {
        id_of[todo[k]] = -1;
        continue;
      }
      id_of[todo[k]] = static_cast<int32_t>(start.size() - 1);
      for (const int32_t j : lists[k]) xyz.push_back(t.x_[j]);
      for (const int32_t j : lists[k]) xyz.push_back(t.y_[j]);
      for (const int32_t j : lists[k]) xyz.push_back(t.z_[j]);
      stored += static_cast<int64_t>(lists[k].size());
      start.push_back(static_cast<int32_t>(stored));
    }
  }

  // Appends the tree positions of the points within sqrt(r2) of q; false once there are more than kCap.
  static bool collect(const PointIndex& t, int32_t ni, const double* q, double r2, std::vector<int32_t>& out) {
    const Node& nd = t.nodes_[ni];
    if (point_box(q, nd.lo, nd.hi) > r2) return true;
    if (nd.dim < 0) {
      for (int32_t i = nd.a; i < nd.b; ++i) {
        if (sq(q[0] - t.x_[i]) + sq(q[1] - t.y_[i]) + sq(q[2] - t.z_[i]) <= r2) {
          if (static_cast<int32_t>(out.size()) >= kCap) return false;
          out.push_back(i);
        }
      }
      return true;
    }
    return collect(t, nd.a, q, r2, out) && collect(t, nd.b, q, r2, out);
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

PointIndex::~PointIndex() = default;

const CellGrid* PointIndex::cell_grid(int num_threads, bool outer, int64_t queries) const {
  const int i = outer ? 1 : 0;
  std::call_once(grid_once_[i], [&] {
    auto g = std::make_unique<CellGrid>();
    // A cell costs about as much to build as 8 queries through the tree: the cell grid's rings are sized to the
    // first call's work (at least one ring), and kept for later calls.
    g->build(*this, num_threads, outer, std::max<int64_t>(queries / 8, 4096));
    if (!g->empty()) grid_[i] = std::move(g);
  });
  return grid_[i].get();
}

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
                              int mode, double s2, int32_t begin, int32_t end, const CellGrid* grid,
                              const CellGrid* outer) const {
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
    // Queries in a cell of the grid scan its list; the others go W at a time through the tree, each bounded by
    // its own estimate-posed copy and by the previous group's last query (its distance plus the step).
    LaneSearch<kOrthogonal, W> s(*this);
    int32_t miss[W];
    int nm = 0;
    double pq[3] = {0, 0, 0}, pd = std::numeric_limits<double>::infinity();
    auto flush = [&](int m) {
      for (int l = 0; l < W; ++l) {
        const int32_t j = miss[std::min(l, m - 1)];
        const double x = x_[j], y = y_[j], z = z_[j];
        const double v0 = A(0, 0) * x + A(0, 1) * y + A(0, 2) * z + b(0);
        const double v1 = A(1, 0) * x + A(1, 1) * y + A(1, 2) * z + b(1);
        const double v2 = A(2, 0) * x + A(2, 1) * y + A(2, 2) * z + b(2);
        s.yx[l] = v0;
        s.yy[l] = v1;
        s.yz[l] = v2;
        const double own = sq(v0 - x) + sq(v1 - y) + sq(v2 - z);
        const double warm = sq(pd + std::sqrt(sq(v0 - pq[0]) + sq(v1 - pq[1]) + sq(v2 - pq[2])));
        s.best[l] = inflate(std::min(own, warm));
      }
      s.run();
      for (int l = 0; l < m; ++l) sum += std::sqrt(s.best[l]);
      pq[0] = s.yx[m - 1];
      pq[1] = s.yy[m - 1];
      pq[2] = s.yz[m - 1];
      pd = std::sqrt(s.best[m - 1]);
    };
    // The grids' cells of all the queries first, then the scans, each asking the cache for the list a few
    // queries ahead (the lists are ~1 KB blocks spread over tens of MB: without it each scan waits for memory).
    thread_local std::vector<int32_t> cell_id;
    thread_local std::vector<const CellGrid*> cell_grid;
    thread_local std::vector<double> qv;
    const int32_t nq = end - begin;
    if (grid != nullptr || outer != nullptr) {
      cell_id.resize(static_cast<size_t>(nq));
      cell_grid.resize(static_cast<size_t>(nq));
      qv.resize(static_cast<size_t>(3 * nq));
      for (int32_t i = 0; i < nq; ++i) {
        const int32_t j = begin + i;
        const double x = x_[j], y = y_[j], z = z_[j];
        const double v0 = A(0, 0) * x + A(0, 1) * y + A(0, 2) * z + b(0);
        const double v1 = A(1, 0) * x + A(1, 1) * y + A(1, 2) * z + b(1);
        const double v2 = A(2, 0) * x + A(2, 1) * y + A(2, 2) * z + b(2);
        qv[3 * i] = v0;
        qv[3 * i + 1] = v1;
        qv[3 * i + 2] = v2;
        const CellGrid* found = nullptr;
        int32_t id = grid != nullptr ? grid->cell(v0, v1, v2) : -1;
        if (id >= 0) {
          found = grid;
        } else if (outer != nullptr && (id = outer->cell(v0, v1, v2)) >= 0) {
          found = outer;
        }
        cell_id[i] = id;
        cell_grid[i] = found;
      }
    }
    constexpr int32_t kAhead = 4;
    for (int32_t i = 0; i < nq; ++i) {
      const int32_t j = begin + i;
      if (grid != nullptr || outer != nullptr) {
        if (i + kAhead < nq && cell_grid[i + kAhead] != nullptr) cell_grid[i + kAhead]->prefetch(cell_id[i + kAhead]);
        if (cell_grid[i] != nullptr) {
          sum += std::sqrt(cell_grid[i]->nearest2(cell_id[i], qv[3 * i], qv[3 * i + 1], qv[3 * i + 2]));
          continue;
        }
      }
      miss[nm++] = j;
      if (nm == W) {
        flush(W);
        nm = 0;
      }
    }
    if (nm > 0) flush(nm);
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
                      double* out, int num_threads, int grid) const {
  if (K <= 0) return;
  const CellGrid* gp = grid > 0 || (grid < 0 && K >= kGridMinPoses) ? cell_grid(num_threads, false, K * P_) : nullptr;
  const CellGrid* go =
      grid > 0 || (grid < 0 && K * P_ >= kOuterMinQueries) ? cell_grid(num_threads, true, K * P_) : nullptr;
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
                            static_cast<int32_t>(c * kChunk), static_cast<int32_t>(std::min(P_, (c + 1) * kChunk)),
                            gp, go);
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
               const double* t_gt, int64_t K, double* out, int num_threads, int grid) {
  const PointIndex index(points, P);
  index.adds(R_est, t_est, R_gt, t_gt, K, out, num_threads, grid);
}

}  // namespace pm
