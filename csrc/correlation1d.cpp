// ATen front end of Correlation1D: argument checks, output allocation,
// instruction-set dispatch and the parallel loop over rows.
#include "ops.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "checks.h"
#include "correlation1d_kernels.h"
#include "cpu_isa.h"
#include "kernel_dispatch.h"

namespace msfnet_caffe {
namespace {

constexpr const char* kOp = "correlation1d";

const Correlation1dKernelSet& select_kernels() { return MSFNET_CAFFE_SELECT_KERNELS(kOp, correlation1d_kernels); }

Correlation1dGeometry checked_geometry(const at::Tensor& f1, const at::Tensor& f2,
                                       int64_t kernel_size, int64_t max_displacement,
                                       int64_t pad, int64_t stride_1, int64_t stride_2,
                                       int64_t single_direction,
                                       int64_t correlation_type, bool do_abs) {
  check_nchw(kOp, "f1", f1);
  check_nchw(kOp, "f2", f2);
  check_floating(kOp, "f1", f1);
  check_same_kind(kOp, "f1", f1, "f2", f2);
  check_cpu(kOp, "f1", f1);
  TORCH_CHECK_VALUE(f1.sizes() == f2.sizes(), kOp, ": f1 and f2 must have the same shape, got f1 ",
                    f1.sizes(), " and f2 ", f2.sizes());
  TORCH_CHECK_VALUE(kernel_size >= 1 && kernel_size % 2 == 1, kOp,
                    ": kernel_size must be odd and >= 1, got ", kernel_size);
  TORCH_CHECK_VALUE(max_displacement >= 0, kOp, ": max_displacement must be >= 0, got ",
                    max_displacement);
  TORCH_CHECK_VALUE(pad >= 0, kOp, ": pad must be >= 0, got ", pad);
  TORCH_CHECK_VALUE(stride_1 >= 1, kOp, ": stride_1 must be >= 1, got ", stride_1);
  TORCH_CHECK_VALUE(stride_2 >= 1, kOp, ": stride_2 must be >= 1, got ", stride_2);
  TORCH_CHECK_VALUE(single_direction >= -1 && single_direction <= 1, kOp,
                    ": single_direction must be -1, 0 or 1, got ", single_direction);
  TORCH_CHECK_VALUE(correlation_type == kMultiply || correlation_type == kSubtract, kOp,
                    ": correlation_type must be 0 (MULTIPLY) or 1 (SUBTRACT), got ",
                    correlation_type);
  TORCH_CHECK_VALUE(f1.size(1) >= 1, kOp, ": f1 must have at least one channel, got shape ",
                    f1.sizes());
  const Correlation1dGeometry g = make_correlation1d_geometry(
      f1.size(0), f1.size(1), f1.size(2), f1.size(3), kernel_size, max_displacement,
      pad, stride_1, stride_2, single_direction, correlation_type, do_abs);
  TORCH_CHECK_VALUE(g.out_width >= 1, kOp, ": empty output: f1 of shape ", f1.sizes(),
                    " has padded width W + 2*pad = ", g.padded_width,
                    ", which must exceed 2*(max_displacement + (kernel_size - 1)/2) = ",
                    2 * (max_displacement + g.kernel_radius));
  TORCH_CHECK_VALUE(g.out_height >= 1, kOp, ": empty output: f1 of shape ", f1.sizes(),
                    " has height ", g.height, ", which must exceed kernel_size - 1 = ",
                    kernel_size - 1);
  return g;
}

at::Tensor forward_unchecked(const Correlation1dGeometry& g, const at::Tensor& f1,
                             const at::Tensor& f2) {
  at::Tensor out = at::empty({g.batch, g.out_channels, g.out_height, g.out_width},
                             f1.options().memory_format(at::MemoryFormat::Contiguous));
  if (out.numel() == 0) return out;
  const Correlation1dKernelSet& set = select_kernels();
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "correlation1d_cpu", [&] {
    const auto& kernels = kernels_for<scalar_t>(set);
    const scalar_t* f1_data = f1.const_data_ptr<scalar_t>();
    const scalar_t* f2_data = f2.const_data_ptr<scalar_t>();
    scalar_t* out_data = out.mutable_data_ptr<scalar_t>();
    const Strides4 s1 = strides_of(f1), s2 = strides_of(f2);
    at::parallel_for(0, g.batch * g.out_height, 1, [&](int64_t begin, int64_t end) {
      kernels.forward(g, f1_data, s1, f2_data, s2, out_data, begin, end);
    });
  });
  return out;
}

}  // namespace

std::string cpu_isa() { return cpu_isa_name(selected_cpu_isa("cpu_isa")); }

at::Tensor correlation1d_cpu(const at::Tensor& f1, const at::Tensor& f2,
                             int64_t kernel_size, int64_t max_displacement,
                             int64_t pad, int64_t stride_1, int64_t stride_2,
                             int64_t single_direction, int64_t correlation_type,
                             bool do_abs) {
  const Correlation1dGeometry g =
      checked_geometry(f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2,
                       single_direction, correlation_type, do_abs);
  return forward_unchecked(g, f1, f2);
}

std::tuple<at::Tensor, at::Tensor> correlation1d_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& f1, const at::Tensor& f2,
    int64_t kernel_size, int64_t max_displacement, int64_t pad, int64_t stride_1,
    int64_t stride_2, int64_t single_direction, int64_t correlation_type,
    bool do_abs) {
  const Correlation1dGeometry g =
      checked_geometry(f1, f2, kernel_size, max_displacement, pad, stride_1, stride_2,
                       single_direction, correlation_type, do_abs);
  check_nchw(kOp, "grad_output", grad_output);
  check_same_kind(kOp, "f1", f1, "grad_output", grad_output);
  const std::vector<int64_t> expected{g.batch, g.out_channels, g.out_height, g.out_width};
  TORCH_CHECK_VALUE(grad_output.sizes() == at::IntArrayRef(expected), kOp,
                    ": grad_output must have the output's shape ", at::IntArrayRef(expected),
                    ", got ", grad_output.sizes());

  at::Tensor grad = grad_output;
  if (do_abs) {
    // d|v|/dv = sign(v) of the value before the absolute value.
    Correlation1dGeometry raw = g;
    raw.do_abs = false;
    grad = grad_output * forward_unchecked(raw, f1, f2).sign();
  }
  at::Tensor grad_f1 = at::empty(f1.sizes(), f1.options().memory_format(at::MemoryFormat::Contiguous));
  at::Tensor grad_f2 = at::empty(f2.sizes(), f2.options().memory_format(at::MemoryFormat::Contiguous));
  if (grad_f1.numel() == 0) return {grad_f1, grad_f2};
  const Correlation1dKernelSet& set = select_kernels();
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "correlation1d_backward_cpu", [&] {
    const auto& kernels = kernels_for<scalar_t>(set);
    const scalar_t* grad_data = grad.const_data_ptr<scalar_t>();
    const scalar_t* f1_data = f1.const_data_ptr<scalar_t>();
    const scalar_t* f2_data = f2.const_data_ptr<scalar_t>();
    scalar_t* g1 = grad_f1.mutable_data_ptr<scalar_t>();
    scalar_t* g2 = grad_f2.mutable_data_ptr<scalar_t>();
    const Strides4 gs = strides_of(grad), s1 = strides_of(f1), s2 = strides_of(f2);
    at::parallel_for(0, g.batch * g.height, 1, [&](int64_t begin, int64_t end) {
      kernels.backward(g, grad_data, gs, f1_data, s1, f2_data, s2, g1, g2, begin, end);
    });
  });
  return {grad_f1, grad_f2};
}

}  // namespace msfnet_caffe
