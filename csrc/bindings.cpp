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
#include <algorithm>
#include <limits>
#include <memory>
#include <vector>

#include "pose_metrics.h"

namespace pose_metrics_binding {

// A validated float32/float64 argument copied to float64 (the kernels compute in float64).
std::vector<double> to_f64(const py::array& a, pm::DType dt) {
  std::vector<double> v(static_cast<size_t>(a.size()));
  if (dt == pm::DType::F64) {
    const double* p = static_cast<const double*>(a.data());
    std::copy(p, p + a.size(), v.begin());
  } else {
    const float* p = static_cast<const float*>(a.data());
    for (py::ssize_t i = 0; i < a.size(); ++i) v[i] = static_cast<double>(p[i]);
  }
  return v;
}

// points [P, 3], P >= 1 (sets the dtype when set_dtype).
std::vector<double> points_arg(const py::object& obj, const char* name, pm::DType* dt, bool set_dtype,
                               int64_t* P) {
  const char* exp = "[P, 3] (P >= 1)";
  py::array a = pm::float_arg(obj, name, exp, 2, dt, set_dtype);
  pm::expect_dim(a, 1, 3, name, exp);
  if (a.shape(0) < 1) throw py::value_error(std::string(name) + ": expected shape " + exp + ", got " + pm::shape_str(a));
  if (a.shape(0) > std::numeric_limits<int32_t>::max())
    throw py::value_error(std::string(name) + ": at most 2^31 - 1 points, got " + pm::shape_str(a));
  *P = a.shape(0);
  return to_f64(a, *dt);
}

struct Poses {
  std::vector<double> R_est, t_est, R_gt, t_gt;
  int64_t K = 0;
};

// R_est [K, 3, 3], t_est [K, 3], R_gt [K, 3, 3], t_gt [K, 3]; K >= 0 from R_est.
Poses poses_arg(const py::object& R_est, const py::object& t_est, const py::object& R_gt, const py::object& t_gt,
                pm::DType* dt, bool set_dtype) {
  const char* eR = "[K, 3, 3]";
  const char* et = "[K, 3]";
  py::array Re = pm::float_arg(R_est, "R_est", eR, 3, dt, set_dtype);
  pm::expect_dim(Re, 1, 3, "R_est", eR);
  pm::expect_dim(Re, 2, 3, "R_est", eR);
  const py::ssize_t K = Re.shape(0);
  py::array te = pm::float_arg(t_est, "t_est", et, 2, dt, false);
  pm::expect_dim(te, 0, K, "t_est", "[K, 3] (K from R_est)");
  pm::expect_dim(te, 1, 3, "t_est", et);
  py::array Rg = pm::float_arg(R_gt, "R_gt", eR, 3, dt, false);
  pm::expect_dim(Rg, 0, K, "R_gt", "[K, 3, 3] (K from R_est)");
  pm::expect_dim(Rg, 1, 3, "R_gt", eR);
  pm::expect_dim(Rg, 2, 3, "R_gt", eR);
  py::array tg = pm::float_arg(t_gt, "t_gt", et, 2, dt, false);
  pm::expect_dim(tg, 0, K, "t_gt", "[K, 3] (K from R_est)");
  pm::expect_dim(tg, 1, 3, "t_gt", et);
  Poses p;
  p.K = K;
  p.R_est = to_f64(Re, *dt);
  p.t_est = to_f64(te, *dt);
  p.R_gt = to_f64(Rg, *dt);
  p.t_gt = to_f64(tg, *dt);
  return p;
}

using Kernel = void (*)(const double*, int64_t, const double*, const double*, const double*, const double*, int64_t,
                        double*, int);

py::array_t<double> pose_fn(Kernel fn, const py::object& points, const py::object& R_est, const py::object& t_est,
                            const py::object& R_gt, const py::object& t_gt, int num_threads) {
  pm::DType dt = pm::DType::F64;
  int64_t P = 0;
  const std::vector<double> pts = points_arg(points, "points", &dt, true, &P);
  const Poses p = poses_arg(R_est, t_est, R_gt, t_gt, &dt, false);
  py::array_t<double> out(static_cast<py::ssize_t>(p.K));
  double* o = out.mutable_data();
  const int nt = pm::resolve_threads(num_threads);
  {
    py::gil_scoped_release release;
    fn(pts.data(), P, p.R_est.data(), p.t_est.data(), p.R_gt.data(), p.t_gt.data(), p.K, o, nt);
  }
  return out;
}

template <typename Method>
py::array_t<double> index_fn(const pm::PointIndex& index, Method method, const py::object& R_est,
                             const py::object& t_est, const py::object& R_gt, const py::object& t_gt,
                             int num_threads) {
  pm::DType dt = pm::DType::F64;
  const Poses p = poses_arg(R_est, t_est, R_gt, t_gt, &dt, true);
  py::array_t<double> out(static_cast<py::ssize_t>(p.K));
  double* o = out.mutable_data();
  const int nt = pm::resolve_threads(num_threads);
  {
    py::gil_scoped_release release;
    (index.*method)(p.R_est.data(), p.t_est.data(), p.R_gt.data(), p.t_gt.data(), p.K, o, nt);
  }
  return out;
}

const char* kPoseDoc =
    "(points [P, 3], R_est [K, 3, 3], t_est [K, 3], R_gt [K, 3, 3], t_gt [K, 3], num_threads=0) -> [K] float64.\n"
    "float32 or float64 NumPy arrays of one dtype, C-contiguous, finite; computed in float64.  num_threads <= 0:\n"
    "the OpenMP default.  TypeError for a non-array / wrong dtype, ValueError for a wrong shape, NaN or Inf.";

void define(py::module_& m) {
  m.def(
      "pose_add",
      [](const py::object& points, const py::object& R_est, const py::object& t_est, const py::object& R_gt,
         const py::object& t_gt, int num_threads) {
        return pose_fn(&pm::pose_add, points, R_est, t_est, R_gt, t_gt, num_threads);
      },
      py::arg("points"), py::arg("R_est"), py::arg("t_est"), py::arg("R_gt"), py::arg("t_gt"),
      py::arg("num_threads") = 0, (std::string("ADD (BOP pose_error.add) ") + kPoseDoc).c_str());
  m.def(
      "pose_adds",
      [](const py::object& points, const py::object& R_est, const py::object& t_est, const py::object& R_gt,
         const py::object& t_gt, int num_threads) {
        return pose_fn(&pm::pose_adds, points, R_est, t_est, R_gt, t_gt, num_threads);
      },
      py::arg("points"), py::arg("R_est"), py::arg("t_est"), py::arg("R_gt"), py::arg("t_gt"),
      py::arg("num_threads") = 0,
      (std::string("ADD-S (BOP pose_error.adi), exact, via a KD-tree built for this call ") + kPoseDoc).c_str());

  py::class_<pm::PointIndex, std::shared_ptr<pm::PointIndex>>(
      m, "PointIndex",
      "Exact KD-tree over model points [P, 3] (float32/float64, copied to float64), built once; immutable and\n"
      "safe to query from several threads.")
      .def(py::init([](const py::object& points, int leaf_size) {
             if (leaf_size < 1 || leaf_size > 1024)
               throw py::value_error("leaf_size: expected an int in [1, 1024], got " + std::to_string(leaf_size));
             pm::DType dt = pm::DType::F64;
             int64_t P = 0;
             const std::vector<double> pts = points_arg(points, "points", &dt, true, &P);
             py::gil_scoped_release release;
             return std::make_shared<pm::PointIndex>(pts.data(), P, leaf_size);
           }),
           py::arg("points"), py::arg("leaf_size") = static_cast<int>(pm::PointIndex::kDefaultLeafSize))
      .def_property_readonly("num_points", &pm::PointIndex::size)
      .def_property_readonly(
          "points",
          [](const pm::PointIndex& self) {
            py::array_t<double> out({static_cast<py::ssize_t>(self.size()), static_cast<py::ssize_t>(3)});
            self.copy_points(out.mutable_data());
            return out;
          },
          "The indexed points [P, 3] float64 (a copy, original order).")
      .def(
          "nearest",
          [](const pm::PointIndex& self, const py::object& queries, int num_threads) {
            pm::DType dt = pm::DType::F64;
            const char* exp = "[Q, 3]";
            py::array q = pm::float_arg(queries, "queries", exp, 2, &dt, true);
            pm::expect_dim(q, 1, 3, "queries", exp);
            const std::vector<double> qv = to_f64(q, dt);
            const py::ssize_t Q = q.shape(0);
            py::array_t<double> dist(Q);
            py::array_t<int64_t> idx(Q);
            double* d = dist.mutable_data();
            int64_t* ix = idx.mutable_data();
            const int nt = pm::resolve_threads(num_threads);
            {
              py::gil_scoped_release release;
              self.nearest(qv.data(), Q, d, ix, nt);
            }
            return py::make_tuple(dist, idx);
          },
          py::arg("queries"), py::arg("num_threads") = 0,
          "(queries [Q, 3], num_threads=0) -> (dist [Q] float64, idx [Q] int64): exact nearest indexed point.")
      .def(
          "adds",
          [](const pm::PointIndex& self, const py::object& R_est, const py::object& t_est, const py::object& R_gt,
             const py::object& t_gt, int num_threads) {
            return index_fn(self, &pm::PointIndex::adds, R_est, t_est, R_gt, t_gt, num_threads);
          },
          py::arg("R_est"), py::arg("t_est"), py::arg("R_gt"), py::arg("t_gt"), py::arg("num_threads") = 0,
          "(R_est [K, 3, 3], t_est [K, 3], R_gt [K, 3, 3], t_gt [K, 3], num_threads=0) -> ADD-S [K] float64.")
      .def(
          "add",
          [](const pm::PointIndex& self, const py::object& R_est, const py::object& t_est, const py::object& R_gt,
             const py::object& t_gt, int num_threads) {
            return index_fn(self, &pm::PointIndex::add, R_est, t_est, R_gt, t_gt, num_threads);
          },
          py::arg("R_est"), py::arg("t_est"), py::arg("R_gt"), py::arg("t_gt"), py::arg("num_threads") = 0,
          "(R_est [K, 3, 3], t_est [K, 3], R_gt [K, 3, 3], t_gt [K, 3], num_threads=0) -> ADD [K] float64.");
}

}  // namespace pose_metrics_binding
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
  pose_metrics_binding::define(m);
  // ==== end module defs: pose_metrics ====
}
