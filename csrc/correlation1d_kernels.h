// Row kernels of Correlation1D, compiled once per instruction set
// (generic, AVX2+FMA, AVX-512). The ATen front end picks one set at run time
// and calls it from at::parallel_for; each call handles a contiguous range of
// rows and allocates its own scratch buffers, so rows never share state.
#pragma once

#include "correlation1d_geometry.h"
#include "cpu_isa.h"

namespace msfnet_caffe {

template <typename T>
struct Correlation1dRowKernels {
  // Output rows [row_begin, row_end) of the flattened (N * out_height) range.
  // out is a contiguous (N, out_channels, out_height, out_width) tensor.
  void (*forward)(const Correlation1dGeometry& geometry, const T* f1,
                  Strides4 f1_strides, const T* f2, Strides4 f2_strides,
                  T* out, int64_t row_begin, int64_t row_end);
  // Input rows [row_begin, row_end) of the flattened (N * H) range: writes
  // those rows of the contiguous (N, C, H, W) grad_f1 and grad_f2.
  void (*backward)(const Correlation1dGeometry& geometry, const T* grad_out,
                   Strides4 grad_strides, const T* f1, Strides4 f1_strides,
                   const T* f2, Strides4 f2_strides, T* grad_f1, T* grad_f2,
                   int64_t row_begin, int64_t row_end);
};

struct Correlation1dKernelSet {
  Correlation1dRowKernels<float> f32;
  Correlation1dRowKernels<double> f64;
};

// One per instruction set; the AVX ones exist only on x86-64 GCC/Clang builds.
const Correlation1dKernelSet& correlation1d_kernels_generic();
#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
const Correlation1dKernelSet& correlation1d_kernels_avx2();
const Correlation1dKernelSet& correlation1d_kernels_avx512();
#endif

}  // namespace msfnet_caffe
