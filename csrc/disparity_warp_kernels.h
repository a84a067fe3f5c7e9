// Row kernels of the disparity warp, compiled once per instruction set like
// Correlation1D's (see correlation1d_kernels.h). The feature, grad_output and
// all outputs have unit stride along x (the front end makes them so); the
// disparity may have any strides.
#pragma once

#include <cstdint>

#include "correlation1d_geometry.h"  // Strides4
#include "cpu_isa.h"

namespace msfnet_caffe {

struct DisparityWarpGeometry {
  int64_t batch, channels, height, width;
};

template <typename T>
struct DisparityWarpRowKernels {
  // Rows [row_begin, row_end) of the flattened (N * H) range; out (N, C, H, W)
  // and valid (N, 1, H, W) are contiguous.
  void (*forward)(const DisparityWarpGeometry& geometry, const T* feature,
                  Strides4 feature_strides, const T* disparity,
                  Strides4 disparity_strides, T* out, T* valid,
                  int64_t row_begin, int64_t row_end);
  // grad_feature (N, C, H, W) and grad_disparity (N, 1, H, W) are contiguous.
  void (*backward)(const DisparityWarpGeometry& geometry, const T* grad_out,
                   Strides4 grad_strides, const T* feature,
                   Strides4 feature_strides, const T* disparity,
                   Strides4 disparity_strides, T* grad_feature,
                   T* grad_disparity, int64_t row_begin, int64_t row_end);
};

struct DisparityWarpKernelSet {
  DisparityWarpRowKernels<float> f32;
  DisparityWarpRowKernels<double> f64;
};

const DisparityWarpKernelSet& disparity_warp_kernels_generic();
#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
const DisparityWarpKernelSet& disparity_warp_kernels_avx2();
const DisparityWarpKernelSet& disparity_warp_kernels_avx512();
#endif

}  // namespace msfnet_caffe
