# Standalone CMake build of msfnet-caffe's C++ CPU operators and their C++
# unit tests. (setup.py builds the same kernels as the Python extension
# msfnet_caffe._C; this build produces a plain shared library instead, which
# Python loads with torch.ops.load_library.)
#
# Torch is found through the CMake config shipped in the torch wheel; pass its
# location with
#
#   cmake -S . -B build/cmake -G Ninja \
#     -DCMAKE_PREFIX_PATH=$(python -c 'import torch; print(torch.utils.cmake_prefix_path)')
#   cmake --build build/cmake -j2
#   ctest --test-dir build/cmake --output-on-failure
#
# and load the operators in Python with
#
#   import torch
#   torch.ops.load_library("build/cmake/libmsfnet_caffe_ops.so")
#   torch.ops.msfnet_caffe.cpu_isa()
#
# Options:
#   MSFNET_CAFFE_BUILD_TESTS  build and register the C++ unit tests (ON)
cmake_minimum_required(VERSION 3.18)

# Release (-O3) unless the user chose a build type; must precede project() for
# single-config generators to pick it up consistently.
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING
      "Build type (Debug, Release, RelWithDebInfo, MinSizeRel)" FORCE)
endif()

project(msfnet_caffe_ops LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

option(MSFNET_CAFFE_BUILD_TESTS "Build the C++ unit tests (csrc/tests)" ON)

# Provides the imported target `torch` (with TORCH_CXX_FLAGS such as
# -D_GLIBCXX_USE_CXX11_ABI as interface compile options) and
# TORCH_LIBRARIES. Caffe2's config may warn about kineto on CPU-only wheels;
# that is harmless.
find_package(Torch REQUIRED)

# Directory holding libtorch.so / libc10.so, used as the build and install
# rpath so that the library and the tests run without LD_LIBRARY_PATH.
get_target_property(_msfnet_torch_location torch IMPORTED_LOCATION)
if(NOT _msfnet_torch_location)
  get_target_property(_msfnet_torch_location torch IMPORTED_LOCATION_RELEASE)
endif()
if(_msfnet_torch_location)
  get_filename_component(MSFNET_CAFFE_TORCH_LIB_DIR "${_msfnet_torch_location}" DIRECTORY)
else()
  set(MSFNET_CAFFE_TORCH_LIB_DIR "${TORCH_INSTALL_PREFIX}/lib")
endif()
message(STATUS "msfnet_caffe_ops: torch libraries in ${MSFNET_CAFFE_TORCH_LIB_DIR}")

# The operator library. csrc/python_module.cpp is deliberately absent: it is
# the Python extension's module init (it includes Python.h) and belongs to the
# setup.py build only.
set(MSFNET_CAFFE_OPS_SOURCES
  csrc/correlation1d.cpp
  csrc/cpu_isa.cpp
  csrc/cpu_kernels_generic.cpp
  csrc/cpu_kernels_avx2.cpp
  csrc/cpu_kernels_avx512.cpp
  csrc/caching_allocator.cpp
  csrc/disparity_warp.cpp
  csrc/few_output_conv.cpp
  csrc/register_ops.cpp
  csrc/solver_update.cpp
  csrc/solver_update_kernels.cpp
)

add_library(msfnet_caffe_ops SHARED ${MSFNET_CAFFE_OPS_SOURCES})
target_include_directories(msfnet_caffe_ops PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/csrc>)
# PUBLIC: users of the library (the tests) call at:: functions themselves.
target_link_libraries(msfnet_caffe_ops PUBLIC ${TORCH_LIBRARIES})
# CMake's Release flags for GCC/Clang are already -O3 -DNDEBUG; -O3 is
# repeated per target so that a user-edited CMAKE_CXX_FLAGS_RELEASE cannot
# lower the kernels' optimisation level.
target_compile_options(msfnet_caffe_ops PRIVATE -Wall $<$<CONFIG:Release>:-O3>)
# The fused solver update must round every product on its own, as the Python
# reference path does: no contraction into FMAs in its kernels. The file also
# says so itself with a pragma (setup.py's flags cannot differ per file).
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  set_source_files_properties(csrc/solver_update_kernels.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
endif()
# With torch's OpenMP backend at::parallel_for expands to an OpenMP pragma in
# our own sources: without OpenMP the kernels would run on one thread. The
# libgomp.so.1 linked here resolves, at run time, to the copy torch loads.
find_package(OpenMP)
if(OpenMP_CXX_FOUND)
  target_link_libraries(msfnet_caffe_ops PRIVATE OpenMP::OpenMP_CXX)
else()
  message(WARNING "msfnet_caffe_ops: OpenMP not found; the kernels will run on one thread")
endif()
# RPATH: exactly torch's lib directory, in the build tree too
# (BUILD_WITH_INSTALL_RPATH). CMake's automatic build rpath would also pick up
# the bogus MKL link directories of Caffe2's caffe2::mkl target
# (/lib/intel64, /lib/intel64_win, ...) and an empty entry, which the dynamic
# loader reads as the current directory.
set_target_properties(msfnet_caffe_ops PROPERTIES
  # libmsfnet_caffe_ops.so, no SONAME version suffix: torch.ops.load_library
  # is given the file itself.
  OUTPUT_NAME msfnet_caffe_ops
  BUILD_WITH_INSTALL_RPATH ON
  INSTALL_RPATH "${MSFNET_CAFFE_TORCH_LIB_DIR}")

include(GNUInstallDirs)
install(TARGETS msfnet_caffe_ops LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})

if(MSFNET_CAFFE_BUILD_TESTS)
  enable_testing()
  # One executable per test file, each registered with ctest under its own
  # name. The harness (csrc/tests/test_harness.h) is header-only.
  set(MSFNET_CAFFE_TESTS
    test_correlation1d_values
    test_correlation1d_reference
    test_correlation1d_layout
    test_disparity_warp
    test_argument_checks
    test_solver_update
    test_caching_allocator
  )
  foreach(_test IN LISTS MSFNET_CAFFE_TESTS)
    add_executable(${_test} csrc/tests/${_test}.cpp)
    target_link_libraries(${_test} PRIVATE msfnet_caffe_ops)
    target_compile_options(${_test} PRIVATE -Wall)
    # Runs from the build tree without LD_LIBRARY_PATH: rpath = the
    # directory of libmsfnet_caffe_ops.so and torch's lib directory (set
    # explicitly, for the reason given above).
    set_target_properties(${_test} PROPERTIES
      BUILD_WITH_INSTALL_RPATH ON
      INSTALL_RPATH "$<TARGET_FILE_DIR:msfnet_caffe_ops>;${MSFNET_CAFFE_TORCH_LIB_DIR}")
    add_test(NAME ${_test} COMMAND ${_test})
    # The tests choose the kernels' ISA (setenv/unsetenv of
    # MSFNET_CAFFE_CPU_ISA) and the thread count (at::set_num_threads)
    # themselves.
    set_tests_properties(${_test} PROPERTIES TIMEOUT 120)
  endforeach()
endif()
