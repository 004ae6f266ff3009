// The one Python binding of posematcher's kernels (module posematcher._core).
// Each op's section validates its arguments (csrc/common.h policy), allocates outputs, releases the GIL and
// calls the op's C++ entry point declared in csrc/<op>.h.  Keep one section an op.
#include <pybind11/pybind11.h>

#include "common.h"

namespace py = pybind11;

// ==== section: linear_attention / io_attention (csrc/linear_attention.h) ====
#include <algorithm>
#include <functional>
#include <type_traits>
#include <cstdlib>
#include <new>
#include <vector>

#include "linear_attention.h"

namespace pm_la {
using pm::DType;

constexpr double kDefaultEps = 1e-6;
constexpr long long kMaxThreads = 1024;

// A 4-D float tensor argument: the common.h policy (pm::float_arg) except the NaN/Inf scan, which the kernels
// do on each chunk while it is in cache (a separate pass costs about as much as the whole forward's memory
// traffic); `raise_nonfinite` turns their report into the ValueError.  Also requires dtype alignment.
py::array tensor4(const py::handle& obj, const char* name, const char* expected, DType* dt, bool set_dtype) {
  py::array a = pm::as_array(obj, name, expected);
  if (set_dtype) *dt = pm::float_dtype(a, name, expected);
  else pm::expect_dtype(a, *dt, name, expected);
  pm::expect_ndim(a, 4, name, expected);
  pm::expect_contiguous(a, name);
  const std::size_t align = *dt == DType::F32 ? alignof(float) : alignof(double);
  if (reinterpret_cast<std::uintptr_t>(a.data()) % align != 0) {
    throw py::value_error(std::string(name) + ": expected an aligned array " + expected + " (call .copy())");
  }
  return a;
}

// Bit i of a kernel's report = the i-th floating input in `names` holds a NaN or Inf.
void raise_nonfinite(uint32_t bits, std::initializer_list<const char*> names) {
  if (!bits) return;
  int i = 0;
  for (const char* n : names) {
    if (bits & (1u << i)) throw py::value_error(std::string(n) + ": contains NaN or Inf");
    ++i;
  }
  throw py::value_error("an input contains NaN or Inf");
}

// Optional tensor argument: None -> absent (nullptr data).
struct OptArray {
  py::array a;
  bool present = false;
};

OptArray opt_tensor4(const py::handle& obj, const char* name, const char* expected, DType* dt,
                     std::initializer_list<py::ssize_t> shape) {
  OptArray r;
  if (obj.is_none()) return r;
  r.a = tensor4(obj, name, expected, dt, false);
  int axis = 0;
  for (py::ssize_t s : shape) pm::expect_dim(r.a, axis++, s, name, expected);
  r.present = true;
  return r;
}

void expect_dims(const py::array& a, std::initializer_list<py::ssize_t> shape, const char* name,
                 const char* expected) {
  int axis = 0;
  for (py::ssize_t s : shape) pm::expect_dim(a, axis++, s, name, expected);
}

void expect_positive(const py::array& a, std::initializer_list<int> axes, const char* name, const char* expected) {
  for (int axis : axes) {
    if (a.shape(axis) < 1) {
      throw py::value_error(std::string(name) + ": expected shape " + expected + " with dim " +
                            std::to_string(axis) + " >= 1, got " + pm::shape_str(a));
    }
  }
}

double eps_arg(const py::handle& obj) {
  if (!(PyFloat_Check(obj.ptr()) || PyLong_Check(obj.ptr())) || PyBool_Check(obj.ptr())) {
    throw py::type_error("eps: expected a float > 0, got " + std::string(py::str(py::type::of(obj).attr("__name__"))));
  }
  const double e = PyFloat_AsDouble(obj.ptr());
  if (e == -1.0 && PyErr_Occurred()) {
    PyErr_Clear();
    throw py::value_error("eps: expected a finite float > 0 (out of range)");
  }
  if (!std::isfinite(e) || !(e > 0.0)) throw py::value_error("eps: expected a finite float > 0, got " + std::to_string(e));
  return e;
}

int threads_arg(const py::handle& obj) {
  if (!PyLong_Check(obj.ptr()) || PyBool_Check(obj.ptr())) {
    throw py::type_error("num_threads: expected an int (<= 0: OpenMP default), got " +
                         std::string(py::str(py::type::of(obj).attr("__name__"))));
  }
  int overflow = 0;
  const long long n = PyLong_AsLongLongAndOverflow(obj.ptr(), &overflow);
  if (overflow > 0 || n > kMaxThreads) {
    throw py::value_error("num_threads: expected an int <= " + std::to_string(kMaxThreads));
  }
  return overflow < 0 || n <= 0 ? 0 : static_cast<int>(n);
}

template <typename T>
const T* ptr(const py::array& a) {
  return static_cast<const T*>(a.data());
}

template <typename T>
const T* ptr(const OptArray& a) {
  return a.present ? static_cast<const T*>(a.a.data()) : nullptr;
}

// A new C-contiguous output array, 64-byte aligned (the kernels then write large outputs with streaming
// stores, which need aligned rows; NumPy's own allocations are only 16-byte aligned).
template <typename T>
py::array_t<T> empty(std::initializer_list<py::ssize_t> shape) {
  std::size_t n = 1;
  for (py::ssize_t s : shape) n *= static_cast<std::size_t>(s);
  const std::size_t bytes = std::max<std::size_t>(64, (n * sizeof(T) + 63) / 64 * 64);
  void* p = std::aligned_alloc(64, bytes);
  if (!p) throw std::bad_alloc();
  py::capsule owner(p, [](void* q) { std::free(q); });
  return py::array_t<T>(std::vector<py::ssize_t>(shape), static_cast<T*>(p), owner);
}

// q, k, v of one linear attention.  Returns (B, L, S, H, D, Dv).
struct QKV {
  py::array q, k, v;
  py::ssize_t B, L, S, H, D, Dv;
};

// `rq`, `rk`: the letters of the query and key row counts in messages (L, S for one attention; N or M for the
// image / object tensors of the IO-Layer).
QKV qkv_args(const py::handle& q, const py::handle& k, const py::handle& v, const char* nq, const char* nk,
             const char* nv, DType* dt, bool set_dtype, const char* rq = "L", const char* rk = "S") {
  const std::string eq = std::string("[B, ") + rq + ", H, D]";
  const std::string ek = std::string("[B, ") + rk + ", H, D] (B, H, D as " + nq + ")";
  const std::string ev = std::string("[B, ") + rk + ", H, Dv] (B, " + rk + ", H as " + nk + ")";
  QKV r;
  r.q = tensor4(q, nq, eq.c_str(), dt, set_dtype);
  expect_positive(r.q, {2, 3}, nq, eq.c_str());
  r.B = r.q.shape(0), r.L = r.q.shape(1), r.H = r.q.shape(2), r.D = r.q.shape(3);
  r.k = tensor4(k, nk, ek.c_str(), dt, false);
  pm::expect_dim(r.k, 0, r.B, nk, ek.c_str());
  pm::expect_dim(r.k, 2, r.H, nk, ek.c_str());
  pm::expect_dim(r.k, 3, r.D, nk, ek.c_str());
  r.S = r.k.shape(1);
  r.v = tensor4(v, nv, ev.c_str(), dt, false);
  expect_dims(r.v, {r.B, r.S, r.H}, nv, ev.c_str());
  expect_positive(r.v, {3}, nv, ev.c_str());
  r.Dv = r.v.shape(3);
  return r;
}

py::tuple linear_attention_fwd(const py::handle& q, const py::handle& k, const py::handle& v,
                               const py::handle& q_mask, const py::handle& kv_mask, const py::handle& eps,
                               const py::handle& num_threads) {
  DType dt;
  QKV a = qkv_args(q, k, v, "q", "k", "v", &dt, true);
  py::array keep_qm, keep_km;
  const bool* qm = pm::mask_arg(q_mask, "q_mask", "[B, L]", {a.B, a.L}, &keep_qm);
  const bool* km = pm::mask_arg(kv_mask, "kv_mask", "[B, S]", {a.B, a.S}, &keep_km);
  const double e = eps_arg(eps);
  const int nt = threads_arg(num_threads);
  auto run = [&](auto tag) -> py::tuple {
    using T = decltype(tag);
    auto out = empty<T>({a.B, a.L, a.H, a.Dv});
    auto kv = empty<T>({a.B, a.H, a.D, a.Dv + 1});
    T *po = out.mutable_data(), *pkv = kv.mutable_data();
    uint32_t bad;
    {
      py::gil_scoped_release release;
      bad = pm::linear_attention_forward<T>(ptr<T>(a.q), ptr<T>(a.k), ptr<T>(a.v), qm, km, a.B, a.L, a.S, a.H,
                                            a.D, a.Dv, static_cast<T>(e), po, pkv, nt);
    }
    raise_nonfinite(bad, {"q", "k", "v"});
    return py::make_tuple(out, kv);
  };
  return dt == DType::F32 ? run(float{}) : run(double{});
}

py::tuple linear_attention_bwd(const py::handle& q, const py::handle& k, const py::handle& v,
                               const py::handle& q_mask, const py::handle& kv_mask, const py::handle& out,
                               const py::handle& kv, const py::handle& grad_out, const py::handle& eps,
                               const py::handle& num_threads) {
  DType dt;
  QKV a = qkv_args(q, k, v, "q", "k", "v", &dt, true);
  py::array keep_qm, keep_km;
  const bool* qm = pm::mask_arg(q_mask, "q_mask", "[B, L]", {a.B, a.L}, &keep_qm);
  const bool* km = pm::mask_arg(kv_mask, "kv_mask", "[B, S]", {a.B, a.S}, &keep_km);
  py::array ao = tensor4(out, "out", "[B, L, H, Dv] (the forward's output)", &dt, false);
  expect_dims(ao, {a.B, a.L, a.H, a.Dv}, "out", "[B, L, H, Dv] (the forward's output)");
  py::array akv = tensor4(kv, "kv", "[B, H, D, Dv + 1] (the forward's saved kv)", &dt, false);
  expect_dims(akv, {a.B, a.H, a.D, a.Dv + 1}, "kv", "[B, H, D, Dv + 1] (the forward's saved kv)");
  pm::expect_finite(akv, dt, "kv");
  py::array ag = tensor4(grad_out, "grad_out", "[B, L, H, Dv]", &dt, false);
  expect_dims(ag, {a.B, a.L, a.H, a.Dv}, "grad_out", "[B, L, H, Dv]");
  const double e = eps_arg(eps);
  const int nt = threads_arg(num_threads);
  auto run = [&](auto tag) -> py::tuple {
    using T = decltype(tag);
    auto dq = empty<T>({a.B, a.L, a.H, a.D});
    auto dk = empty<T>({a.B, a.S, a.H, a.D});
    auto dv = empty<T>({a.B, a.S, a.H, a.Dv});
    T *pdq = dq.mutable_data(), *pdk = dk.mutable_data(), *pdv = dv.mutable_data();
    uint32_t bad;
    {
      py::gil_scoped_release release;
      bad = pm::linear_attention_backward<T>(ptr<T>(a.q), ptr<T>(a.k), ptr<T>(a.v), qm, km, ptr<T>(ao),
                                             ptr<T>(akv), ptr<T>(ag), a.B, a.L, a.S, a.H, a.D, a.Dv,
                                             static_cast<T>(e), pdq, pdk, pdv, nt);
    }
    raise_nonfinite(bad, {"q", "k", "v", "out", "kv", "grad_out"});
    return py::make_tuple(dq, dk, dv);
  };
  return dt == DType::F32 ? run(float{}) : run(double{});
}

// Validated inputs of the IO-Layer: image (N tokens) and object (M points) Q/K/V and masks.
struct IO {
  QKV i, o;
  py::array keep_mi, keep_mo;
  const bool *mi, *mo;
};

IO io_args(const py::handle& q_i, const py::handle& k_i, const py::handle& v_i, const py::handle& q_o,
           const py::handle& k_o, const py::handle& v_o, const py::handle& mask_i, const py::handle& mask_o,
           DType* dt) {
  IO r;
  r.i = qkv_args(q_i, k_i, v_i, "q_i", "k_i", "v_i", dt, true, "N", "N");
  pm::expect_dim(r.i.k, 1, r.i.L, "k_i", "[B, N, H, D] (B, N, H, D as q_i)");
  r.o = qkv_args(q_o, k_o, v_o, "q_o", "k_o", "v_o", dt, false, "M", "M");
  const char* eo = "[B, M, H, D] (B, H, D as q_i)";
  pm::expect_dim(r.o.q, 0, r.i.B, "q_o", eo);
  pm::expect_dim(r.o.q, 2, r.i.H, "q_o", eo);
  pm::expect_dim(r.o.q, 3, r.i.D, "q_o", eo);
  pm::expect_dim(r.o.k, 1, r.o.L, "k_o", "[B, M, H, D] (B, M, H, D as q_o)");
  pm::expect_dim(r.o.v, 3, r.i.Dv, "v_o", "[B, M, H, Dv] (Dv as v_i)");
  r.mi = pm::mask_arg(mask_i, "mask_i", "[B, N]", {r.i.B, r.i.L}, &r.keep_mi);
  r.mo = pm::mask_arg(mask_o, "mask_o", "[B, M]", {r.o.B, r.o.L}, &r.keep_mo);
  return r;
}

py::tuple io_attention_fwd(const py::handle& q_i, const py::handle& k_i, const py::handle& v_i,
                           const py::handle& q_o, const py::handle& k_o, const py::handle& v_o,
                           const py::handle& mask_i, const py::handle& mask_o, const py::handle& eps,
                           const py::handle& num_threads) {
  DType dt;
  IO a = io_args(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, &dt);
  const double e = eps_arg(eps);
  const int nt = threads_arg(num_threads);
  const auto B = a.i.B, N = a.i.L, M = a.o.L, H = a.i.H, D = a.i.D, Dv = a.i.Dv;
  auto run = [&](auto tag) -> py::tuple {
    using T = decltype(tag);
    auto si = empty<T>({B, N, H, Dv}), ci = empty<T>({B, N, H, Dv});
    auto so = empty<T>({B, M, H, Dv}), co = empty<T>({B, M, H, Dv});
    auto kvi = empty<T>({B, H, D, Dv + 1}), kvo = empty<T>({B, H, D, Dv + 1});
    T *psi = si.mutable_data(), *pci = ci.mutable_data(), *pso = so.mutable_data(), *pco = co.mutable_data();
    T *pkvi = kvi.mutable_data(), *pkvo = kvo.mutable_data();
    uint32_t bad;
    {
      py::gil_scoped_release release;
      bad = pm::io_attention_forward<T>(ptr<T>(a.i.q), ptr<T>(a.i.k), ptr<T>(a.i.v), ptr<T>(a.o.q),
                                        ptr<T>(a.o.k), ptr<T>(a.o.v), a.mi, a.mo, B, N, M, H, D, Dv,
                                        static_cast<T>(e), psi, pci, pso, pco, pkvi, pkvo, nt);
    }
    raise_nonfinite(bad, {"q_i", "k_i", "v_i", "q_o", "k_o", "v_o"});
    return py::make_tuple(si, ci, so, co, kvi, kvo);
  };
  return dt == DType::F32 ? run(float{}) : run(double{});
}

py::tuple io_attention_bwd(const py::handle& q_i, const py::handle& k_i, const py::handle& v_i,
                           const py::handle& q_o, const py::handle& k_o, const py::handle& v_o,
                           const py::handle& mask_i, const py::handle& mask_o, const py::handle& self_i,
                           const py::handle& cross_i, const py::handle& self_o, const py::handle& cross_o,
                           const py::handle& kv_i, const py::handle& kv_o, const py::handle& g_self_i,
                           const py::handle& g_cross_i, const py::handle& g_self_o, const py::handle& g_cross_o,
                           const py::handle& eps, const py::handle& num_threads) {
  DType dt;
  IO a = io_args(q_i, k_i, v_i, q_o, k_o, v_o, mask_i, mask_o, &dt);
  const auto B = a.i.B, N = a.i.L, M = a.o.L, H = a.i.H, D = a.i.D, Dv = a.i.Dv;
  const char* ei = "[B, N, H, Dv]";
  const char* eo = "[B, M, H, Dv]";
  const char* ekv = "[B, H, D, Dv + 1] (the forward's saved kv)";
  py::array asi = tensor4(self_i, "self_i", ei, &dt, false);
  expect_dims(asi, {B, N, H, Dv}, "self_i", ei);
  py::array aci = tensor4(cross_i, "cross_i", ei, &dt, false);
  expect_dims(aci, {B, N, H, Dv}, "cross_i", ei);
  py::array aso = tensor4(self_o, "self_o", eo, &dt, false);
  expect_dims(aso, {B, M, H, Dv}, "self_o", eo);
  py::array aco = tensor4(cross_o, "cross_o", eo, &dt, false);
  expect_dims(aco, {B, M, H, Dv}, "cross_o", eo);
  py::array akvi = tensor4(kv_i, "kv_i", ekv, &dt, false);
  expect_dims(akvi, {B, H, D, Dv + 1}, "kv_i", ekv);
  py::array akvo = tensor4(kv_o, "kv_o", ekv, &dt, false);
  expect_dims(akvo, {B, H, D, Dv + 1}, "kv_o", ekv);
  pm::expect_finite(akvi, dt, "kv_i");
  pm::expect_finite(akvo, dt, "kv_o");
  // Gradients: None = zero.
  const OptArray gsi = opt_tensor4(g_self_i, "g_self_i", "[B, N, H, Dv] or None", &dt, {B, N, H, Dv});
  const OptArray gci = opt_tensor4(g_cross_i, "g_cross_i", "[B, N, H, Dv] or None", &dt, {B, N, H, Dv});
  const OptArray gso = opt_tensor4(g_self_o, "g_self_o", "[B, M, H, Dv] or None", &dt, {B, M, H, Dv});
  const OptArray gco = opt_tensor4(g_cross_o, "g_cross_o", "[B, M, H, Dv] or None", &dt, {B, M, H, Dv});
  const double e = eps_arg(eps);
  const int nt = threads_arg(num_threads);
  auto run = [&](auto tag) -> py::tuple {
    using T = decltype(tag);
    auto dqi = empty<T>({B, N, H, D}), dki = empty<T>({B, N, H, D}), dvi = empty<T>({B, N, H, Dv});
    auto dqo = empty<T>({B, M, H, D}), dko = empty<T>({B, M, H, D}), dvo = empty<T>({B, M, H, Dv});
    T *p0 = dqi.mutable_data(), *p1 = dki.mutable_data(), *p2 = dvi.mutable_data();
    T *p3 = dqo.mutable_data(), *p4 = dko.mutable_data(), *p5 = dvo.mutable_data();
    uint32_t bad;
    {
      py::gil_scoped_release release;
      bad = pm::io_attention_backward<T>(ptr<T>(a.i.q), ptr<T>(a.i.k), ptr<T>(a.i.v), ptr<T>(a.o.q), ptr<T>(a.o.k),
                                   ptr<T>(a.o.v), a.mi, a.mo, ptr<T>(asi), ptr<T>(aci), ptr<T>(aso), ptr<T>(aco),
                                   ptr<T>(akvi), ptr<T>(akvo), ptr<T>(gsi), ptr<T>(gci), ptr<T>(gso), ptr<T>(gco),
                                   B, N, M, H, D, Dv, static_cast<T>(e), p0, p1, p2, p3, p4, p5, nt);
    }
    raise_nonfinite(bad, {"q_i", "k_i", "v_i", "q_o", "k_o", "v_o", "self_i", "cross_i", "self_o", "cross_o",
                          "kv_i", "kv_o", "g_self_i", "g_cross_i", "g_self_o", "g_cross_o"});
    return py::make_tuple(dqi, dki, dvi, dqo, dko, dvo);
  };
  return dt == DType::F32 ? run(float{}) : run(double{});
}

}  // namespace pm_la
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
#include <algorithm>
#include <functional>
#include <type_traits>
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

using Kernel = std::function<void(const double*, int64_t, const double*, const double*, const double*, const double*,
                                   int64_t, double*, int)>;

int grid_arg(int grid) {
  if (grid < -1 || grid > 1) throw py::value_error("grid: expected -1 (auto), 0 (tree only) or 1, got " + std::to_string(grid));
  return grid;
}

py::array_t<double> pose_fn(const Kernel& fn, const py::object& points, const py::object& R_est, const py::object& t_est,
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
py::array_t<double> index_fn(const pm::PointIndex& index, const Method& method, const py::object& R_est,
                             const py::object& t_est, const py::object& R_gt, const py::object& t_gt,
                             int num_threads) {
  pm::DType dt = pm::DType::F64;
  const Poses p = poses_arg(R_est, t_est, R_gt, t_gt, &dt, true);
  py::array_t<double> out(static_cast<py::ssize_t>(p.K));
  double* o = out.mutable_data();
  const int nt = pm::resolve_threads(num_threads);
  {
    py::gil_scoped_release release;
    if constexpr (std::is_member_function_pointer_v<Method>)
      (index.*method)(p.R_est.data(), p.t_est.data(), p.R_gt.data(), p.t_gt.data(), p.K, o, nt);
    else
      method(index, p.R_est.data(), p.t_est.data(), p.R_gt.data(), p.t_gt.data(), p.K, o, nt);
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
         const py::object& t_gt, int num_threads, int grid) {
        const int g = grid_arg(grid);
        return pose_fn([g](const double* a, int64_t P, const double* b, const double* c, const double* d,
                           const double* e, int64_t K, double* o, int nt) { pm::pose_adds(a, P, b, c, d, e, K, o, nt, g); },
                       points, R_est, t_est, R_gt, t_gt, num_threads);
      },
      py::arg("points"), py::arg("R_est"), py::arg("t_est"), py::arg("R_gt"), py::arg("t_gt"),
      py::arg("num_threads") = 0, py::arg("grid") = -1,
      (std::string("ADD-S (BOP pose_error.adi), exact, via a KD-tree built for this call (and, with many poses, a "
                   "cell grid; grid=-1 auto, 0 tree only, 1 grid) ") + kPoseDoc).c_str());

  // module_local: every ISA build of the core defines this type; two of them loaded in one process must not clash
  py::class_<pm::PointIndex, std::shared_ptr<pm::PointIndex>>(
      m, "PointIndex", py::module_local(),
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
      .def_property_readonly_static(
          "kGridMinPoses", [](const py::object&) { return pm::PointIndex::kGridMinPoses; },
          "grid=-1: the cell grid from this many poses on.")
      .def_property_readonly_static(
          "kOuterMinQueries", [](const py::object&) { return pm::PointIndex::kOuterMinQueries; },
          "grid=-1: the outer grid (queries in empty space) too from this many queries (poses x points) on.")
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
             const py::object& t_gt, int num_threads, int grid) {
            const int g = grid_arg(grid);
            return index_fn(
                self,
                [g](const pm::PointIndex& s, const double* a, const double* b, const double* c, const double* d,
                    int64_t K, double* o, int nt) { s.adds(a, b, c, d, K, o, nt, g); },
                R_est, t_est, R_gt, t_gt, num_threads);
          },
          py::arg("R_est"), py::arg("t_est"), py::arg("R_gt"), py::arg("t_gt"), py::arg("num_threads") = 0,
          py::arg("grid") = -1,
          "(R_est [K, 3, 3], t_est [K, 3], R_gt [K, 3, 3], t_gt [K, 3], num_threads=0, grid=-1) -> ADD-S [K] float64\n"
          "(grid: -1 the cell grid from PointIndex.kGridMinPoses poses on and the outer grid from\n"
          "PointIndex.kOuterMinQueries poses x points on, 0 the tree only, 1 both grids).")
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

// The module's name and instruction-set level come from the build (cmake/PosematcherOptions.cmake): one source,
// several modules in a wheel (_core_baseline, _core_avx2, _core_avx512), loaded by posematcher/ops/_core.py.
#ifndef PM_MODULE_NAME
#define PM_MODULE_NAME _core
#endif
#ifndef PM_ISA
#define PM_ISA "native"
#endif

PYBIND11_MODULE(PM_MODULE_NAME, m) {
  m.doc() = "posematcher C++/Eigen CPU kernels (see posematcher.ops for the typed, autograd-aware API)";
  m.attr("isa") = PM_ISA;
#ifdef _OPENMP
  m.attr("has_openmp") = true;
#else
  m.attr("has_openmp") = false;
#endif
  // ==== module defs: linear_attention ====
  {
    using namespace pybind11::literals;
    const py::object dflt_eps = py::float_(pm_la::kDefaultEps), dflt_nt = py::int_(0);
    m.def("linear_attention_fwd", &pm_la::linear_attention_fwd, "q"_a, "k"_a, "v"_a, "q_mask"_a = py::none(),
          "kv_mask"_a = py::none(), "eps"_a = dflt_eps, "num_threads"_a = dflt_nt,
          "Linear attention forward (csrc/linear_attention.h): q [B,L,H,D], k [B,S,H,D], v [B,S,H,Dv] float32/64,\n"
          "masks [B,L] / [B,S] bool or None -> (out [B,L,H,Dv], kv [B,H,D,Dv+1] saved for the backward).");
    m.def("linear_attention_bwd", &pm_la::linear_attention_bwd, "q"_a, "k"_a, "v"_a, "q_mask"_a, "kv_mask"_a,
          "out"_a, "kv"_a, "grad_out"_a, "eps"_a = dflt_eps, "num_threads"_a = dflt_nt,
          "Linear attention backward: the forward's inputs, out, kv and grad_out [B,L,H,Dv] -> (dq, dk, dv).");
    m.def("io_attention_fwd", &pm_la::io_attention_fwd, "q_i"_a, "k_i"_a, "v_i"_a, "q_o"_a, "k_o"_a, "v_o"_a,
          "mask_i"_a = py::none(), "mask_o"_a = py::none(), "eps"_a = dflt_eps, "num_threads"_a = dflt_nt,
          "IO-Layer attention forward: image q_i,k_i [B,N,H,D], v_i [B,N,H,Dv], object q_o,k_o [B,M,H,D],\n"
          "v_o [B,M,H,Dv], masks [B,N] / [B,M] -> (self_i, cross_i, self_o, cross_o, kv_i, kv_o).");
    m.def("io_attention_bwd", &pm_la::io_attention_bwd, "q_i"_a, "k_i"_a, "v_i"_a, "q_o"_a, "k_o"_a, "v_o"_a,
          "mask_i"_a, "mask_o"_a, "self_i"_a, "cross_i"_a, "self_o"_a, "cross_o"_a, "kv_i"_a, "kv_o"_a,
          "g_self_i"_a, "g_cross_i"_a, "g_self_o"_a, "g_cross_o"_a, "eps"_a = dflt_eps, "num_threads"_a = dflt_nt,
          "IO-Layer attention backward: the forward's inputs, outputs, kv_i, kv_o and the four output gradients\n"
          "(None = zero) -> (dq_i, dk_i, dv_i, dq_o, dk_o, dv_o).");
  }
  // ==== end module defs: linear_attention ====
  // ==== module defs: dual_softmax_match ====
  m.attr("dual_softmax_lanes") = pm::dual_softmax_lanes();
  m.def("dual_softmax_match", &pm_match_bind::dual_softmax_match_py, py::arg("feat_i"), py::arg("feat_o"),
        py::arg("temperature") = 0.1, py::arg("threshold") = 0.1, py::arg("mask_i") = py::none(),
        py::arg("mask_o") = py::none(), py::arg("scale") = "cosine", py::arg("num_threads") = 0,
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
  pose_metrics_binding::define(m);
  // ==== end module defs: pose_metrics ====
}
