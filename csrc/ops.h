// C++ entry points of msfnet-caffe's custom CPU operators. They are
// registered as torch operators in the `msfnet_caffe` namespace by
// register_ops.cpp; the C++ unit tests call them directly.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <optional>
#include <string>
#include <tuple>

namespace msfnet_caffe {

// Caffe's Correlation1D (DispNet fork). f1, f2: (N, C, H, W), same shape.
// Returns (N, out_channels, out_height, out_width), see
// correlation1d_geometry.h for the formulas.
at::Tensor correlation1d_cpu(const at::Tensor& f1, const at::Tensor& f2,
                             int64_t kernel_size, int64_t max_displacement,
                             int64_t pad, int64_t stride_1, int64_t stride_2,
                             int64_t single_direction, int64_t correlation_type,
                             bool do_abs);

// Gradients of correlation1d_cpu with respect to f1 and f2 (both contiguous
// (N, C, H, W)) given the gradient of its output.
std::tuple<at::Tensor, at::Tensor> correlation1d_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& f1, const at::Tensor& f2,
    int64_t kernel_size, int64_t max_displacement, int64_t pad,
    int64_t stride_1, int64_t stride_2, int64_t single_direction,
    int64_t correlation_type, bool do_abs);

// Name of the instruction set whose kernels run on this CPU ("avx512",
// "avx2" or "generic"); MSFNET_CAFFE_CPU_ISA may lower it.
std::string cpu_isa();

// Disparity warp: out[n, c, y, x] = feature[n, c, y, x - d[n, 0, y, x]],
// linear along x; positions with x - d outside [0, W) are 0. feature:
// (N, C, H, W), disparity: (N, 1, H, W). Returns (out (N, C, H, W),
// valid (N, 1, H, W) with 1 where x - d is inside the image, else 0).
std::tuple<at::Tensor, at::Tensor> disparity_warp_cpu(const at::Tensor& feature,
                                                      const at::Tensor& disparity);

// Gradients of disparity_warp_cpu's `out` with respect to feature and
// disparity.
std::tuple<at::Tensor, at::Tensor> disparity_warp_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& feature,
    const at::Tensor& disparity);

// A 2-D convolution with few output channels: stride 1, one group, zero
// padding (h, w), dilation (h, w); input (N, C, H, W), weight
// (C_out, C, kH, kW), bias (C_out) or none. Returns the contiguous
// (N, C_out, H + 2 pad_h - dil_h (kH - 1), W + 2 pad_w - dil_w (kW - 1))
// output of torch.nn.functional.conv2d with the same arguments.
at::Tensor few_output_conv2d_cpu(const at::Tensor& input, const at::Tensor& weight,
                                 const std::optional<at::Tensor>& bias,
                                 at::IntArrayRef padding, at::IntArrayRef dilation);

// Gradients of few_output_conv2d_cpu's output with respect to input and
// weight (contiguous, the shapes of input and weight); the bias gradient is
// grad_output summed over (N, H, W), left to the caller.
std::tuple<at::Tensor, at::Tensor> few_output_conv2d_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& input, const at::Tensor& weight,
    at::IntArrayRef padding, at::IntArrayRef dilation);

// Caffe's ApplyUpdate for a list of learnable parameters, fused into one
// pass over each and bit for bit the Python reference path's arithmetic
// (msfnet_caffe/solver): per parameter i, diff *= diff_scale (when it is not
// 1); diff += local_decays[i] * w (L2) or local_decays[i] * sign(w) (L1),
// skipped when that is 0; the rule's (SGD, Nesterov, AdaGrad, RMSProp,
// AdaDelta, Adam) history update; diff = the update value; w -= update.
// local_rates[i] is the factor of the update's last product (Adam: rate *
// lr_mult * bias correction, rounded to float32). weights[i], diffs[i],
// histories[i] and histories2[i] (AdaDelta and Adam; histories2 is empty for
// the others): contiguous float32 CPU tensors of one shape, no two tensors of
// the call sharing memory; all are updated in place.
void solver_update_cpu(at::TensorList weights, at::TensorList diffs, at::TensorList histories,
                       at::TensorList histories2, const std::string& rule,
                       const std::string& regularization, double diff_scale,
                       at::ArrayRef<double> local_decays, at::ArrayRef<double> local_rates,
                       double momentum, double momentum2, double rms_decay, double delta);

}  // namespace msfnet_caffe
