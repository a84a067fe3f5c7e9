// Kernels of the few-output 2-D convolution (few_output_conv.cpp), compiled
// once per instruction set like Correlation1D's (see correlation1d_kernels.h).
// Plain C++ only: included under a target pragma.
#pragma once

#include <cstdint>

#include "correlation1d_geometry.h"  // Strides4
#include "cpu_isa.h"

namespace msfnet_caffe {

// One call: stride 1, one group, zero padding.
//   out_height = height + 2 pad_h - dilation_h (kernel_h - 1)
//   out_width  = width  + 2 pad_w - dilation_w (kernel_w - 1)
struct FewOutputConvGeometry {
  int64_t batch, in_channels, out_channels, height, width;
  int64_t kernel_h, kernel_w, pad_h, pad_w, dilation_h, dilation_w;
  int64_t out_height, out_width;
};

template <typename T>
struct FewOutputConvKernels {
  // Output rows [row_begin, row_end) of the flattened (N * out_height) range
  // (every output channel of them). input has unit stride along x; weight is a
  // contiguous (out_channels, in_channels, kernel_h, kernel_w) tensor; bias
  // (out_channels) or null; out a contiguous (N, out_channels, out_height,
  // out_width) tensor.
  void (*forward)(const FewOutputConvGeometry& geometry, const T* input, Strides4 input_strides,
                  const T* weight, const T* bias, T* out, int64_t row_begin, int64_t row_end);
  // Input channels [channel_begin, channel_end): their rows of the contiguous
  // grad_input (N, in_channels, height, width) and their entries of the
  // contiguous grad_weight. grad_padded holds the output gradient as
  // (N, out_channels, out_height) rows of padded_row_length elements, each row
  // starting with left_margin zeros, then out_width values, then zeros.
  void (*backward)(const FewOutputConvGeometry& geometry, const T* grad_padded,
                   int64_t padded_row_length, int64_t left_margin, const T* input,
                   Strides4 input_strides, const T* weight, T* grad_input, T* grad_weight,
                   int64_t channel_begin, int64_t channel_end);
};

struct FewOutputConvKernelSet {
  FewOutputConvKernels<float> f32;
  FewOutputConvKernels<double> f64;
};

const FewOutputConvKernelSet& few_output_conv_kernels_generic();
#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
const FewOutputConvKernelSet& few_output_conv_kernels_avx2();
const FewOutputConvKernelSet& few_output_conv_kernels_avx512();
#endif

}  // namespace msfnet_caffe
