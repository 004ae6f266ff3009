cmake_minimum_required(VERSION 3.18)
project(posematcher_core LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

list(APPEND CMAKE_MODULE_PATH ${CMAKE_CURRENT_SOURCE_DIR}/cmake)
include(PosematcherOptions)
include(PosematcherDeps)

# One op a file; bindings.cpp is the only file that knows about Python.
file(GLOB POSEMATCHER_OP_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/*.cpp)
pybind11_add_module(_core MODULE ${POSEMATCHER_OP_SOURCES})
target_include_directories(_core PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
target_link_libraries(_core PRIVATE Eigen3::Eigen OpenMP::OpenMP_CXX)
target_compile_definitions(_core PRIVATE EIGEN_DONT_PARALLELIZE)
posematcher_apply_options(_core)

if(POSEMATCHER_INPLACE)
  set_target_properties(_core PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/posematcher)
endif()
install(TARGETS _core LIBRARY DESTINATION posematcher)
