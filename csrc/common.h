// Shared helpers of the posematcher kernels: argument validation at the binding and thread control.
//
// Input policy (every binding follows it; the Fuzz classes of tests/ops/test_<op>.py check it):
//   * an argument that is not a NumPy array, or has a non-floating dtype, or a dtype other than the
//     call's dtype (float32 or float64, set by the first tensor argument)     -> TypeError
//   * wrong ndim, mismatched dimension, zero-size where not allowed, non-C-contiguous -> ValueError
//   * NaN or Inf in a floating input                                           -> ValueError
//   * boolean masks: dtype bool, shape as documented in the op's header          -> TypeError/ValueError
// Every message names the argument and the expected shape/dtype.  Python wrappers (posematcher.ops) make
// tensors contiguous and route CUDA / other dtypes to the torch reference before reaching the binding.
// Kernels release the GIL after validation and never touch Python objects while it is released.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <sstream>
#include <string>
#include <type_traits>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace pm {
namespace py = pybind11;

enum class DType { F32, F64 };

// Number of OpenMP threads a kernel uses: n > 0 as given, otherwise the OpenMP default.
inline int resolve_threads(int n) {
#ifdef _OPENMP
  return n > 0 ? n : omp_get_max_threads();
#else
  (void)n;
  return 1;
#endif
}

inline std::string shape_str(const py::array& a) {
  std::ostringstream s;
  s << "[";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s << (i ? ", " : "") << a.shape(i);
  s << "]";
  return s.str();
}

// Casts `obj` to a NumPy array without copying; TypeError if it is not one.
inline py::array as_array(const py::handle& obj, const char* name, const char* expected) {
  if (!py::isinstance<py::array>(obj)) {
    throw py::type_error(std::string(name) + ": expected a NumPy array " + expected + ", got " +
                         std::string(py::str(py::type::of(obj).attr("__name__"))));
  }
  return py::reinterpret_borrow<py::array>(obj);
}

inline DType float_dtype(const py::array& a, const char* name, const char* expected) {
  if (a.dtype().is(py::dtype::of<float>())) return DType::F32;
  if (a.dtype().is(py::dtype::of<double>())) return DType::F64;
  throw py::type_error(std::string(name) + ": expected float32 or float64 " + expected + ", got dtype " +
                       std::string(py::str(a.dtype())));
}

inline void expect_dtype(const py::array& a, DType dt, const char* name, const char* expected) {
  if (float_dtype(a, name, expected) != dt) {
    throw py::type_error(std::string(name) + ": dtype " + std::string(py::str(a.dtype())) +
                         " differs from the other inputs' (" + (dt == DType::F32 ? "float32" : "float64") +
                         "), expected " + expected);
  }
}

inline void expect_ndim(const py::array& a, int ndim, const char* name, const char* expected) {
  if (a.ndim() != ndim) {
    throw py::value_error(std::string(name) + ": expected shape " + expected + " (" + std::to_string(ndim) +
                          " dims), got " + shape_str(a));
  }
}

inline void expect_dim(const py::array& a, int axis, py::ssize_t size, const char* name, const char* expected) {
  if (a.shape(axis) != size) {
    throw py::value_error(std::string(name) + ": expected shape " + expected + ", dim " + std::to_string(axis) +
                          " = " + std::to_string(size) + ", got " + shape_str(a));
  }
}

inline void expect_contiguous(const py::array& a, const char* name) {
  if (!(a.flags() & py::array::c_style)) {
    throw py::value_error(std::string(name) + ": expected a C-contiguous array (call .contiguous())");
  }
}

template <typename T>
inline void expect_finite(const py::array& a, const char* name) {
  // Exponent bits all set <=> Inf or NaN.  An integer OR-reduction over the bit patterns vectorises (a loop of
  // std::isfinite does not); same verdict as std::isfinite on every element.
  using U = std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>;
  constexpr U kExp = sizeof(T) == 4 ? U(0x7f800000u) : U(0x7ff0000000000000ull);
  const T* p = static_cast<const T*>(a.data());
  const py::ssize_t n = a.size();
  U bad = 0;
#pragma omp simd reduction(| : bad)
  for (py::ssize_t i = 0; i < n; ++i) bad |= U((__builtin_bit_cast(U, p[i]) & kExp) == kExp);
  if (bad) throw py::value_error(std::string(name) + ": contains NaN or Inf");
}

inline void expect_finite(const py::array& a, DType dt, const char* name) {
  if (dt == DType::F32) expect_finite<float>(a, name);
  else expect_finite<double>(a, name);
}

// A float tensor argument: ndarray, given dtype (or sets it), ndim, C-contiguous, finite.
inline py::array float_arg(const py::handle& obj, const char* name, const char* expected, int ndim, DType* dt,
                           bool set_dtype) {
  py::array a = as_array(obj, name, expected);
  if (set_dtype) *dt = float_dtype(a, name, expected);
  else expect_dtype(a, *dt, name, expected);
  expect_ndim(a, ndim, name, expected);
  expect_contiguous(a, name);
  expect_finite(a, *dt, name);
  return a;
}

// An optional boolean mask argument (None allowed): returns nullptr for None.
inline const bool* mask_arg(const py::handle& obj, const char* name, const char* expected,
                            std::initializer_list<py::ssize_t> shape, py::array* keep) {
  if (obj.is_none()) return nullptr;
  py::array a = as_array(obj, name, expected);
  if (!a.dtype().is(py::dtype::of<bool>())) {
    throw py::type_error(std::string(name) + ": expected a bool mask " + expected + ", got dtype " +
                         std::string(py::str(a.dtype())));
  }
  expect_ndim(a, static_cast<int>(shape.size()), name, expected);
  int axis = 0;
  for (py::ssize_t s : shape) expect_dim(a, axis++, s, name, expected);
  expect_contiguous(a, name);
  *keep = a;
  return static_cast<const bool*>(a.data());
}

}  // namespace pm
