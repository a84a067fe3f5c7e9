// A 2-D convolution with few output channels (stride 1, one group, zero
// padding, any kernel and dilation): Caffe's Convolution for MSFNet's
// disparity predictions (num_output 1 over 32 to 1025 channels), where
// oneDNN's kernels run at a tenth of the memory bandwidth they need.
//   out[n, o, y, x] = bias[o] + sum_{c, ky, kx} weight[o, c, ky, kx] *
//                     input[n, c, y - pad_h + ky dil_h, x - pad_w + kx dil_w]
//   out_height = H + 2 pad_h - dil_h (kH - 1), out_width likewise
// (zero where the input index is outside the image). The cost is about
// C_out x C_in x kH x kW multiply-adds per pixel with one pass over the input,
// so it pays for a few output channels only (the layer decides when).
// Forward is parallel over output rows, backward over input channels: each
// output element is written by exactly one thread, in an order that does not
// depend on the threads.
#include "ops.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>

#include "checks.h"
#include "cpu_isa.h"
#include "few_output_conv_kernels.h"
#include "kernel_dispatch.h"

namespace msfnet_caffe {
namespace {

constexpr const char* kOp = "few_output_conv2d";
// The widest vector (AVX-512) in elements of the smallest type, float32: the
// padded gradient rows are long enough for every ISA's whole-vector loops.
constexpr int64_t kMaxLanes = 64 / sizeof(float);

int64_t round_up_to(int64_t v, int64_t m) { return (v + m - 1) / m * m; }

FewOutputConvGeometry check_and_measure(const at::Tensor& input, const at::Tensor& weight,
                                        at::IntArrayRef padding, at::IntArrayRef dilation) {
  check_nchw(kOp, "input", input);
  TORCH_CHECK_VALUE(weight.defined() && weight.dim() == 4, kOp,
                    ": weight must be a 4-D (C_out, C_in, kH, kW) tensor, got shape ",
                    weight.defined() ? weight.sizes() : at::IntArrayRef{});
  check_floating(kOp, "input", input);
  check_same_kind(kOp, "input", input, "weight", weight);
  check_cpu(kOp, "input", input);
  TORCH_CHECK_VALUE(padding.size() == 2 && dilation.size() == 2, kOp,
                    ": padding and dilation must have 2 values (h, w), got ", padding, " and ",
                    dilation);
  TORCH_CHECK_VALUE(padding[0] >= 0 && padding[1] >= 0, kOp, ": padding must be >= 0, got ",
                    padding);
  TORCH_CHECK_VALUE(dilation[0] >= 1 && dilation[1] >= 1, kOp, ": dilation must be >= 1, got ",
                    dilation);
  TORCH_CHECK_VALUE(weight.size(1) == input.size(1), kOp, ": weight of shape ", weight.sizes(),
                    " takes ", weight.size(1), " input channels but input of shape ",
                    input.sizes(), " has ", input.size(1), " (one group only)");
  TORCH_CHECK_VALUE(weight.size(0) >= 1 && weight.size(2) >= 1 && weight.size(3) >= 1, kOp,
                    ": weight must have at least one output channel and a kernel of at least "
                    "1 x 1, got shape ",
                    weight.sizes());
  FewOutputConvGeometry g{};
  g.batch = input.size(0);
  g.in_channels = input.size(1);
  g.height = input.size(2);
  g.width = input.size(3);
  g.out_channels = weight.size(0);
  g.kernel_h = weight.size(2);
  g.kernel_w = weight.size(3);
  g.pad_h = padding[0];
  g.pad_w = padding[1];
  g.dilation_h = dilation[0];
  g.dilation_w = dilation[1];
  g.out_height = g.height + 2 * g.pad_h - g.dilation_h * (g.kernel_h - 1);
  g.out_width = g.width + 2 * g.pad_w - g.dilation_w * (g.kernel_w - 1);
  TORCH_CHECK_VALUE(g.out_height >= 1 && g.out_width >= 1, kOp, ": the kernel of shape ",
                    weight.sizes(), " with dilation ", dilation,
                    " is larger than the padded input of shape ", input.sizes(),
                    " with padding ", padding, " (output ", g.out_height, " x ", g.out_width,
                    ")");
  return g;
}

const FewOutputConvKernelSet& select_kernels() { return MSFNET_CAFFE_SELECT_KERNELS(kOp, few_output_conv_kernels); }

}  // namespace

at::Tensor few_output_conv2d_cpu(const at::Tensor& input_in, const at::Tensor& weight_in,
                                 const std::optional<at::Tensor>& bias_in,
                                 at::IntArrayRef padding, at::IntArrayRef dilation) {
  const FewOutputConvGeometry g = check_and_measure(input_in, weight_in, padding, dilation);
  at::Tensor bias;
  if (bias_in.has_value() && bias_in->defined()) {
    bias = *bias_in;
    check_same_kind(kOp, "input", input_in, "bias", bias);
    TORCH_CHECK_VALUE(bias.dim() == 1 && bias.size(0) == g.out_channels, kOp,
                      ": bias must have shape [", g.out_channels, "] (weight's C_out), got ",
                      bias.sizes());
    bias = bias.contiguous();
  }
  const at::Tensor input = unit_x_stride(input_in);
  const at::Tensor weight = weight_in.contiguous();
  at::Tensor out = at::empty({g.batch, g.out_channels, g.out_height, g.out_width},
                             input.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const FewOutputConvKernelSet& set = select_kernels();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "few_output_conv2d_cpu", [&] {
    const auto& kernels = kernels_for<scalar_t>(set);
    const scalar_t* x = input.const_data_ptr<scalar_t>();
    const scalar_t* w = weight.const_data_ptr<scalar_t>();
    const scalar_t* b = bias.defined() ? bias.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    const Strides4 xs = strides_of(input);
    at::parallel_for(0, g.batch * g.out_height, 1, [&](int64_t begin, int64_t end) {
      kernels.forward(g, x, xs, w, b, o, begin, end);
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> few_output_conv2d_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& input_in, const at::Tensor& weight_in,
    at::IntArrayRef padding, at::IntArrayRef dilation) {
  const FewOutputConvGeometry g = check_and_measure(input_in, weight_in, padding, dilation);
  check_nchw(kOp, "grad_output", grad_output);
  check_same_kind(kOp, "input", input_in, "grad_output", grad_output);
  TORCH_CHECK_VALUE(grad_output.size(0) == g.batch && grad_output.size(1) == g.out_channels &&
                        grad_output.size(2) == g.out_height &&
                        grad_output.size(3) == g.out_width,
                    kOp, ": grad_output must have the output's shape [", g.batch, ", ",
                    g.out_channels, ", ", g.out_height, ", ", g.out_width, "], got ",
                    grad_output.sizes());
  const at::Tensor input = unit_x_stride(input_in);
  const at::Tensor weight = weight_in.contiguous();
  const auto contiguous = input.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor grad_input = at::empty({g.batch, g.in_channels, g.height, g.width}, contiguous);
  at::Tensor grad_weight = at::zeros(weight.sizes(), contiguous);
  if (g.batch == 0 || g.in_channels == 0) return {grad_input, grad_weight};
  // The output gradient in zero-padded rows (see few_output_conv_kernels.h):
  // the margins cover every read of both gradients' whole-vector loops.
  const int64_t left_margin = (g.kernel_w - 1) * g.dilation_w;
  const int64_t padded_row_length =
      left_margin +
      std::max(g.pad_w + round_up_to(g.width, kMaxLanes), round_up_to(g.out_width, kMaxLanes)) +
      kMaxLanes;
  at::Tensor grad_padded =
      at::zeros({g.batch, g.out_channels, g.out_height, padded_row_length}, contiguous);
  grad_padded.narrow(3, left_margin, g.out_width).copy_(grad_output);
  const FewOutputConvKernelSet& set = select_kernels();
  AT_DISPATCH_FLOATING_TYPES(input.scalar_type(), "few_output_conv2d_backward_cpu", [&] {
    const auto& kernels = kernels_for<scalar_t>(set);
    const scalar_t* gp = grad_padded.const_data_ptr<scalar_t>();
    const scalar_t* x = input.const_data_ptr<scalar_t>();
    const scalar_t* w = weight.const_data_ptr<scalar_t>();
    scalar_t* gi = grad_input.mutable_data_ptr<scalar_t>();
    scalar_t* gw = grad_weight.mutable_data_ptr<scalar_t>();
    const Strides4 xs = strides_of(input);
    at::parallel_for(0, g.in_channels, 1, [&](int64_t begin, int64_t end) {
      kernels.backward(g, gp, padded_row_length, left_margin, x, xs, w, gi, gw, begin, end);
    });
  });
  return {grad_input, grad_weight};
}

}  // namespace msfnet_caffe
