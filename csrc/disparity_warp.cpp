// Disparity warp (SGRM's guidance): samples the right feature at x - d with
// linear interpolation along x, as Caffe's FlowWarp does in 2-D with fill
// ZERO. With x2 = x - d[n, 0, y, x]:
//   valid iff 0 <= x2 < W; L = floor(x2); R = min(L + 1, W - 1); a = x2 - L
//   out[n, c, y, x] = valid ? (1 - a) F[n, c, y, L] + a F[n, c, y, R] : 0
// Backward: F gets (1 - a) g at L and a g at R; d gets
// -sum_c g (F[R] - F[L]) where valid. Output shapes: out (N, C, H, W),
// valid (N, 1, H, W). Parallel over (n, y) rows: a row of the gradient is
// written by exactly one thread, so results do not depend on the threads.
#include "ops.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <limits>

#include "checks.h"
#include "cpu_isa.h"
#include "kernel_dispatch.h"
#include "disparity_warp_kernels.h"

namespace msfnet_caffe {
namespace {

constexpr const char* kOp = "disparity_warp";

void check_warp_inputs(const at::Tensor& feature, const at::Tensor& disparity) {
  check_nchw(kOp, "feature", feature);
  check_nchw(kOp, "disparity", disparity);
  check_floating(kOp, "feature", feature);
  check_same_kind(kOp, "feature", feature, "disparity", disparity);
  check_cpu(kOp, "feature", feature);
  TORCH_CHECK_VALUE(disparity.size(1) == 1 && disparity.size(0) == feature.size(0) &&
                        disparity.size(2) == feature.size(2) &&
                        disparity.size(3) == feature.size(3),
                    kOp, ": disparity must have shape (N, 1, H, W) = [", feature.size(0),
                    ", 1, ", feature.size(2), ", ", feature.size(3),
                    "] to match feature of shape ", feature.sizes(), ", got ",
                    disparity.sizes());
  TORCH_CHECK_VALUE(feature.size(3) < std::numeric_limits<int32_t>::max(), kOp,
                    ": feature width must be below 2^31 - 1, got shape ", feature.sizes());
}

const DisparityWarpKernelSet& select_kernels() { return MSFNET_CAFFE_SELECT_KERNELS(kOp, disparity_warp_kernels); }

}  // namespace

std::tuple<at::Tensor, at::Tensor> disparity_warp_cpu(const at::Tensor& feature_in,
                                                      const at::Tensor& disparity) {
  check_warp_inputs(feature_in, disparity);
  const at::Tensor feature = unit_x_stride(feature_in);
  const DisparityWarpGeometry g{feature.size(0), feature.size(1), feature.size(2),
                                feature.size(3)};
  const auto contiguous = feature.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor out = at::empty({g.batch, g.channels, g.height, g.width}, contiguous);
  at::Tensor valid = at::empty({g.batch, 1, g.height, g.width}, contiguous);
  if (out.numel() == 0 && valid.numel() == 0) return {out, valid};
  const DisparityWarpKernelSet& set = select_kernels();
  AT_DISPATCH_FLOATING_TYPES(feature.scalar_type(), "disparity_warp_cpu", [&] {
    const auto& kernels = kernels_for<scalar_t>(set);
    const scalar_t* f = feature.const_data_ptr<scalar_t>();
    const scalar_t* d = disparity.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    scalar_t* v = valid.mutable_data_ptr<scalar_t>();
    const Strides4 fs = strides_of(feature), ds = strides_of(disparity);
    at::parallel_for(0, g.batch * g.height, 1, [&](int64_t begin, int64_t end) {
      kernels.forward(g, f, fs, d, ds, o, v, begin, end);
    });
  });
  return {out, valid};
}

std::tuple<at::Tensor, at::Tensor> disparity_warp_backward_cpu(
    const at::Tensor& grad_output_in, const at::Tensor& feature_in,
    const at::Tensor& disparity) {
  check_warp_inputs(feature_in, disparity);
  check_nchw(kOp, "grad_output", grad_output_in);
  check_same_kind(kOp, "feature", feature_in, "grad_output", grad_output_in);
  TORCH_CHECK_VALUE(grad_output_in.sizes() == feature_in.sizes(), kOp,
                    ": grad_output must have feature's shape ", feature_in.sizes(), ", got ",
                    grad_output_in.sizes());
  const at::Tensor feature = unit_x_stride(feature_in);
  const at::Tensor grad_output = unit_x_stride(grad_output_in);
  const DisparityWarpGeometry g{feature.size(0), feature.size(1), feature.size(2),
                                feature.size(3)};
  const auto contiguous = feature.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor grad_feature = at::empty({g.batch, g.channels, g.height, g.width}, contiguous);
  at::Tensor grad_disparity = at::empty({g.batch, 1, g.height, g.width}, contiguous);
  if (grad_disparity.numel() == 0) return {grad_feature, grad_disparity};
  const DisparityWarpKernelSet& set = select_kernels();
  AT_DISPATCH_FLOATING_TYPES(feature.scalar_type(), "disparity_warp_backward_cpu", [&] {
    const auto& kernels = kernels_for<scalar_t>(set);
    const scalar_t* go = grad_output.const_data_ptr<scalar_t>();
    const scalar_t* f = feature.const_data_ptr<scalar_t>();
    const scalar_t* d = disparity.const_data_ptr<scalar_t>();
    scalar_t* gf = grad_feature.mutable_data_ptr<scalar_t>();
    scalar_t* gd = grad_disparity.mutable_data_ptr<scalar_t>();
    const Strides4 gs = strides_of(grad_output), fs = strides_of(feature),
                   ds = strides_of(disparity);
    at::parallel_for(0, g.batch * g.height, 1, [&](int64_t begin, int64_t end) {
      kernels.backward(g, go, gs, f, fs, d, ds, gf, gd, begin, end);
    });
  });
  return {grad_feature, grad_disparity};
}

}  // namespace msfnet_caffe
