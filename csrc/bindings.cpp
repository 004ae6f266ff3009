// The one Python binding of posematcher's kernels (module posematcher._core).
// Each op's section validates its arguments (csrc/common.h policy), allocates outputs, releases the GIL and
// calls the op's C++ entry point declared in csrc/<op>.h.  Keep one section an op.
#include <pybind11/pybind11.h>

#include "common.h"

namespace py = pybind11;

// ==== section: linear_attention / io_attention (csrc/linear_attention.h) ====
// ==== end section: linear_attention ====

// ==== section: dual_softmax_match (csrc/dual_softmax.h) ====
#include <Python.h>

#include <cstring>
#include <limits>
#include <string>

#include "dual_softmax.h"

namespace pm_match_bind {
// Scalar arguments of the matching / pruning bindings: TypeError for a wrong type, ValueError for a bad value.
inline std::string type_name(const py::handle& obj) {
  return std::string(py::str(py::type::of(obj).attr("__name__")));
}

inline double float_scalar(const py::handle& obj, const char* name, const char* expected) {
  PyObject* p = obj.ptr();
  if (PyBool_Check(p) || !(PyFloat_Check(p) || PyLong_Check(p))) {
    throw py::type_error(std::string(name) + ": expected " + expected + ", got " + type_name(obj));
  }
  const double v = PyFloat_Check(p) ? PyFloat_AsDouble(p) : PyLong_AsDouble(p);
  if (PyErr_Occurred()) {
    PyErr_Clear();
    throw py::value_error(std::string(name) + ": expected " + expected + ", got an out-of-range number");
  }
  return v;
}

inline long long int_scalar(const py::handle& obj, const char* name, const char* expected) {
  PyObject* p = obj.ptr();
  if (PyBool_Check(p) || !PyIndex_Check(p)) {
    throw py::type_error(std::string(name) + ": expected " + expected + ", got " + type_name(obj));
  }
  py::object as_int = py::reinterpret_steal<py::object>(PyNumber_Index(p));
  if (!as_int) throw py::error_already_set();
  int overflow = 0;
  const long long v = PyLong_AsLongLongAndOverflow(as_int.ptr(), &overflow);
  if (overflow || (v == -1 && PyErr_Occurred())) {
    PyErr_Clear();
    throw py::value_error(std::string(name) + ": expected " + expected + ", got an out-of-range integer");
  }
  return v;
}

inline int threads_arg(const py::handle& obj) {
  const long long n = int_scalar(obj, "num_threads", "an int >= 0 (0: the OpenMP default)");
  if (n < 0 || n > 4096) {
    throw py::value_error("num_threads: expected an int in [0, 4096] (0: the OpenMP default), got " +
                          std::to_string(n));
  }
  return static_cast<int>(n);
}

template <typename T>
py::tuple run_dual_softmax(const py::array& fi, const py::array& fo, const bool* mi, const bool* mo,
                           const pm::DualSoftmaxParams& prm) {
  py::array_t<T> obj({static_cast<py::ssize_t>(prm.B), static_cast<py::ssize_t>(prm.M)});
  pm::DualSoftmaxMatches<T> res;
  {
    py::gil_scoped_release release;
    pm::dual_softmax_match<T>(static_cast<const T*>(fi.data()), static_cast<const T*>(fo.data()), mi, mo, prm,
                              obj.mutable_data(), &res);
  }
  const auto K = static_cast<py::ssize_t>(res.conf.size());
  auto vec = [K](const std::vector<int64_t>& v) {
    py::array_t<int64_t> a(K);
    if (K) std::memcpy(a.mutable_data(), v.data(), sizeof(int64_t) * K);
    return a;
  };
  py::array_t<T> conf(K);
  if (K) std::memcpy(conf.mutable_data(), res.conf.data(), sizeof(T) * K);
  return py::make_tuple(vec(res.batch), vec(res.idx_i), vec(res.idx_o), conf, obj);
}

py::tuple dual_softmax_match_py(const py::handle& feat_i, const py::handle& feat_o, const py::handle& temperature,
                                const py::handle& threshold, const py::handle& mask_i, const py::handle& mask_o,
                                const py::handle& scale, const py::handle& num_threads) {
  pm::DType dt;
  py::array fi = pm::float_arg(feat_i, "feat_i", "[B, N, C]", 3, &dt, true);
  py::array fo = pm::float_arg(feat_o, "feat_o", "[B, M, C]", 3, &dt, false);
  pm::expect_dim(fo, 0, fi.shape(0), "feat_o", "[B, M, C] (B and C as feat_i)");
  pm::expect_dim(fo, 2, fi.shape(2), "feat_o", "[B, M, C] (B and C as feat_i)");
  pm::DualSoftmaxParams prm;
  prm.B = fi.shape(0);
  prm.N = fi.shape(1);
  prm.C = fi.shape(2);
  prm.M = fo.shape(1);
  if (prm.N > std::numeric_limits<int32_t>::max() || prm.M > std::numeric_limits<int32_t>::max()) {
    throw py::value_error("feat_i, feat_o: N and M must be < 2^31");
  }
  prm.temperature = float_scalar(temperature, "temperature", "a finite float > 0");
  if (!(prm.temperature > 0) || !std::isfinite(prm.temperature)) {
    throw py::value_error("temperature: expected a finite float > 0, got " + std::string(py::repr(temperature)));
  }
  prm.threshold = float_scalar(threshold, "threshold", "a float in [0, 1]");
  if (!(prm.threshold >= 0 && prm.threshold <= 1)) {
    throw py::value_error("threshold: expected a float in [0, 1], got " + std::string(py::repr(threshold)));
  }
  py::array keep_i, keep_o;
  const bool* mi = pm::mask_arg(mask_i, "mask_i", "[B, N]", {prm.B, prm.N}, &keep_i);
  const bool* mo = pm::mask_arg(mask_o, "mask_o", "[B, M]", {prm.B, prm.M}, &keep_o);
  if (!py::isinstance<py::str>(scale)) {
    throw py::type_error("scale: expected a str, 'sqrt_dim' or 'cosine', got " + type_name(scale));
  }
  const std::string sc = py::str(scale);
  if (sc == "sqrt_dim") prm.scale = pm::SimilarityScale::SqrtDim;
  else if (sc == "cosine") prm.scale = pm::SimilarityScale::Cosine;
  else throw py::value_error("scale: expected 'sqrt_dim' or 'cosine', got '" + sc + "'");
  prm.num_threads = threads_arg(num_threads);
  if (dt == pm::DType::F32) return run_dual_softmax<float>(fi, fo, mi, mo, prm);
  return run_dual_softmax<double>(fi, fo, mi, mo, prm);
}
}  // namespace pm_match_bind
// ==== end section: dual_softmax_match ====

// ==== section: topk_prune (csrc/topk_prune.h) ====
#include "topk_prune.h"

namespace pm_prune_bind {
template <typename T>
void expect_no_nan(const py::array& a, const char* name) {
  const T* p = static_cast<const T*>(a.data());
  bool ok = true;
  for (py::ssize_t i = 0; i < a.size(); ++i) ok &= !std::isnan(p[i]);
  if (!ok) throw py::value_error(std::string(name) + ": contains NaN (use -inf for points that must be pruned)");
}

template <typename T>
py::array run_topk(const py::array& s, int64_t k, int nt) {
  const int64_t B = s.shape(0), M = s.shape(1);
  py::array_t<int64_t> idx({static_cast<py::ssize_t>(B), static_cast<py::ssize_t>(k)});
  {
    py::gil_scoped_release release;
    pm::topk_prune<T>(static_cast<const T*>(s.data()), B, M, k, idx.mutable_data(), nt);
  }
  return idx;
}

py::array topk_prune_py(const py::handle& score, const py::handle& k, const py::handle& num_threads) {
  const char* expected = "[B, M]";
  py::array s = pm::as_array(score, "score", expected);
  const pm::DType dt = pm::float_dtype(s, "score", expected);
  pm::expect_ndim(s, 2, "score", expected);
  pm::expect_contiguous(s, "score");
  const int64_t M = s.shape(1);
  if (M < 1) throw py::value_error("score: expected shape [B, M] with M >= 1, got " + pm::shape_str(s));
  if (dt == pm::DType::F32) expect_no_nan<float>(s, "score");
  else expect_no_nan<double>(s, "score");
  const long long kk = pm_match_bind::int_scalar(k, "k", "an int in [1, M]");
  if (kk < 1 || kk > M) {
    throw py::value_error("k: expected an int in [1, M] = [1, " + std::to_string(M) + "], got " + std::to_string(kk));
  }
  const int nt = pm_match_bind::threads_arg(num_threads);
  if (dt == pm::DType::F32) return run_topk<float>(s, kk, nt);
  return run_topk<double>(s, kk, nt);
}
}  // namespace pm_prune_bind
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
  m.def("dual_softmax_match", &pm_match_bind::dual_softmax_match_py, py::arg("feat_i"), py::arg("feat_o"),
        py::arg("temperature") = 0.1, py::arg("threshold") = 0.2, py::arg("mask_i") = py::none(),
        py::arg("mask_o") = py::none(), py::arg("scale") = "sqrt_dim", py::arg("num_threads") = 0,
        "Streaming dual-softmax matcher (csrc/dual_softmax.h): feat_i [B, N, C], feat_o [B, M, C] (float32 or\n"
        "float64 ndarrays), optional bool masks [B, N] / [B, M]. Returns (batch, idx_i, idx_o) int64 [K], conf [K]\n"
        "and obj_score [B, M] = sum_i P. Never forms the N x M matrix.");
  // ==== end module defs: dual_softmax_match ====
  // ==== module defs: topk_prune ====
  m.def("topk_prune", &pm_prune_bind::topk_prune_py, py::arg("score"), py::arg("k"), py::arg("num_threads") = 0,
        "Top-k selection (csrc/topk_prune.h): score [B, M] float32/float64 ndarray (no NaN), k in [1, M].\n"
        "Returns idx int64 [B, k]: the k highest scores (ties: lower index), indices ascending. O(M).");
  // ==== end module defs: topk_prune ====
  // ==== module defs: pose_metrics ====
  // ==== end module defs: pose_metrics ====
}
