# Third-party dependencies of posematcher._core: pybind11, Eigen 3 (header-only) and OpenMP.
find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

find_package(Eigen3 3.3 CONFIG QUIET)
if(NOT TARGET Eigen3::Eigen)
  message(FATAL_ERROR "Eigen 3 not found: install it with `apt-get install libeigen3-dev`")
endif()

find_package(OpenMP REQUIRED COMPONENTS CXX)
