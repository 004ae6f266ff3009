// The one Python binding of posematcher's kernels (module posematcher._core).
// Each op's section validates its arguments (csrc/common.h policy), allocates outputs, releases the GIL and
// calls the op's C++ entry point declared in csrc/<op>.h.  Keep one section an op.
#include <pybind11/pybind11.h>

#include "common.h"

namespace py = pybind11;

// ==== section: linear_attention / io_attention (csrc/linear_attention.h) ====
// ==== end section: linear_attention ====

// ==== section: dual_softmax_match (csrc/dual_softmax.h) ====
// ==== end section: dual_softmax_match ====

// ==== section: topk_prune (csrc/topk_prune.h) ====
// ==== end section: topk_prune ====

// ==== section: pose_metrics (csrc/pose_metrics.h) ====
// ==== end section: pose_metrics ====

PYBIND11_MODULE(_core, m) {
  m.doc() = "posematcher C++/Eigen CPU kernels (see posematcher.ops for the typed, autograd-aware API)";
#ifdef _OPENMP
  m.attr("has_openmp") = true;
#else
  m.attr("has_openmp") = false;
#endif
  // ==== module defs: linear_attention ====
  // ==== end module defs: linear_attention ====
  // ==== module defs: dual_softmax_match ====
  // ==== end module defs: dual_softmax_match ====
  // ==== module defs: topk_prune ====
  // ==== end module defs: topk_prune ====
  // ==== module defs: pose_metrics ====
  // ==== end module defs: pose_metrics ====
}
