// Pose error metrics of the BOP toolkit (bop_toolkit_lib/pose_error.py): ADD (`add`) and ADD-S (`adi`).
//
// Shapes (all buffers row-major, C-contiguous, float64; the binding converts float32 inputs to float64):
//   points  [P, 3]     model points in the model frame (mm), P >= 1
//   R_est   [K, 3, 3]  estimated object-to-camera rotations (x_cam = R x_obj + t)
//   t_est   [K, 3]
//   R_gt    [K, 3, 3]  ground-truth poses
//   t_gt    [K, 3]
//   out     [K]        float64 errors, in the points' unit
//
//   ADD   out[k] = mean_p || (R_e p + t_e) - (R_g p + t_g) ||
//   ADD-S out[k] = mean_p min_q || (R_g p + t_g) - (R_e q + t_e) ||        (BOP `adi`)
//
// ADD-S is computed exactly (no approximation) through one KD-tree over the model points, built once in the
// model frame: for a rotation R_e,  min_q ||R_g p + t_g - R_e q - t_e|| = min_q ||R_e^T (R_g p + t_g - t_e) - q||,
// so every pose queries the same tree.  Estimates R_e that are not orthogonal (to 1e-12) are still handled
// exactly: the distance is evaluated in the camera frame and the model-frame box bounds are scaled by the
// smallest singular value of R_e; a singular or badly conditioned R_e (cond > 1e6) falls back to brute force
// for that pose.  Queries are searched 8 (16 with AVX-512) at a time, one SIMD lane each: consecutive model
// points in tree order (spatially compact), mapped into the model frame, descend the tree together; a node is
// entered when its box could improve any lane's bound, a leaf reached is scanned for all lanes at once.  Each
// bound starts at the distance from the query to the point's own estimate-posed copy.  Coordinates so large that
// squared distances overflow (|x| > ~1e150) give +inf errors, never a crash.
//
// With many poses (grid = -1, the default: K >= kGridMinPoses; 1: always; 0: never) ADD-S first builds a cell grid
// over the model's box: cells of the model's point spacing, built within three cells of a model point (fewer rings
// where the first call's K P would not pay for them), each keeping every point that can be the nearest neighbour of
// a query inside it (the points within d_c + the cell's diagonal of its centre, d_c the centre's nearest distance),
// so a query in a cell scans that short list instead of descending the tree.  From kOuterMinQueries queries (K P)
// on, or with grid = 1, an outer grid answers the queries the cell grid does not hold (empty space: estimates far
// from the truth): coarser cells (4 model spacings at least, 2^15 cells at most) over the box grown by half its
// extent, every cell built by the same rule.  Queries in neither (or in a cell whose list would exceed 128 points)
// and non-orthogonal estimates take the tree.  Exact either way.  The grids are built once per index, by the first
// call that wants them (thread-safe), and bounded (2^18 built cells, 2^23 stored candidates each).
//
// Threading: OpenMP over (pose, chunk of points) tasks; partial sums are reduced in a fixed order, so results
// are bit-identical for every thread count.  Entry points never touch Python objects (callable without the GIL);
// a built PointIndex is immutable and its methods are safe to call concurrently.
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

namespace pm {

struct CellGrid;

// ADD errors of K poses: out [K].
void pose_add(const double* points, int64_t P, const double* R_est, const double* t_est, const double* R_gt,
              const double* t_gt, int64_t K, double* out, int num_threads);

// Exact nearest-neighbour index (KD-tree, median splits on the widest dimension, bucket leaves, SoA leaf storage)
// over a fixed set of 3-D points.
class PointIndex {
 public:
  static constexpr int kDefaultLeafSize = 32;
  static constexpr int64_t kGridMinPoses = 16;    // grid = -1: the cell grid from this many poses on
  static constexpr int64_t kOuterMinQueries = int64_t{1} << 21;  // grid = -1: the outer grid too from K P >= this

  // points [P, 3] float64, P >= 1 (P < 2^31), leaf_size >= 1.  Copies the points.
  PointIndex(const double* points, int64_t P, int leaf_size = kDefaultLeafSize);
  ~PointIndex();
  PointIndex(const PointIndex&) = delete;
  PointIndex& operator=(const PointIndex&) = delete;

  int64_t size() const { return P_; }
  // The points in their original order, [P, 3].
  void copy_points(double* out) const;

  // Exact nearest neighbours of queries [Q, 3] (same frame as the points): Euclidean distance dist [Q] and the
  // index into the original points idx [Q] (a point at the minimal distance).
  void nearest(const double* queries, int64_t Q, double* dist, int64_t* idx, int num_threads) const;

  // ADD-S errors of K poses of the indexed model points: out [K].  grid: -1 auto, 0 the tree only, 1 the cell
  // grid (where it applies); the results agree to rounding.
  void adds(const double* R_est, const double* t_est, const double* R_gt, const double* t_gt, int64_t K,
            double* out, int num_threads, int grid = -1) const;

  // ADD errors of K poses of the indexed model points: out [K] (no index needed; offered for symmetry).
  void add(const double* R_est, const double* t_est, const double* R_gt, const double* t_gt, int64_t K,
           double* out, int num_threads) const;

  struct Node {
    int32_t a, b;         // internal: children (left, right); leaf: point range [a, b) in tree order
    int32_t dim;          // split dimension, -1 for a leaf
    double split;         // internal: midpoint between the children along dim (visiting order)
    double lo[3], hi[3];  // exact bounding box of the node's points
  };

 private:
  int32_t build(int32_t lo, int32_t hi, std::vector<int32_t>& perm, const double* pts);
  // Sum of the ADD-S distances of one pose over the tree-ordered points [begin, end).
  double adds_range(const double* Re, const double* te, const double* Rg, const double* tg, int mode, double s2,
                    int32_t begin, int32_t end, const CellGrid* grid, const CellGrid* outer) const;

  // The cell grid (outer = false) or the outer grid (true), built by the first adds call that wants it and kept
  // (immutable once built); nullptr where it does not apply.
  // `queries` (K P of the first call) sizes the cell grid's rings.
  const CellGrid* cell_grid(int num_threads, bool outer, int64_t queries) const;

  int64_t P_ = 0;
  mutable std::once_flag grid_once_[2];
  mutable std::unique_ptr<CellGrid> grid_[2];
  int leaf_size_ = kDefaultLeafSize;
  std::vector<Node> nodes_;          // depth-first order, root first
  std::vector<double> x_, y_, z_;    // points in tree order (structure of arrays)
  std::vector<int32_t> order_;       // tree position -> original index

  friend struct NNSearch;
  friend struct CellGrid;
  template <int MODE, int W>
  friend struct LaneSearch;
};

// ADD-S errors of K poses (builds a PointIndex over the points, then PointIndex::adds): out [K].
void pose_adds(const double* points, int64_t P, const double* R_est, const double* t_est, const double* R_gt,
               const double* t_gt, int64_t K, double* out, int num_threads, int grid = -1);

}  // namespace pm
