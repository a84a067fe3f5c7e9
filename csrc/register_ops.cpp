// Operator schemas of the msfnet_caffe namespace and their CPU kernels.
// Fake (meta) kernels, autograd and the reference CUDA kernels are
// registered from Python (msfnet_caffe/ops), as PyTorch recommends for
// custom operators.
#include <torch/library.h>

#include <vector>

#include "caching_allocator.h"
#include "ops.h"

TORCH_LIBRARY(msfnet_caffe, m) {
  m.def(
      "correlation1d(Tensor f1, Tensor f2, int kernel_size, int max_displacement, "
      "int pad, int stride_1, int stride_2, int single_direction, "
      "int correlation_type, bool do_abs) -> Tensor");
  m.def(
      "correlation1d_backward(Tensor grad_output, Tensor f1, Tensor f2, "
      "int kernel_size, int max_displacement, int pad, int stride_1, int stride_2, "
      "int single_direction, int correlation_type, bool do_abs) -> (Tensor, Tensor)");
  m.def("disparity_warp(Tensor feature, Tensor disparity) -> (Tensor, Tensor)");
  m.def(
      "disparity_warp_backward(Tensor grad_output, Tensor feature, Tensor disparity) "
      "-> (Tensor, Tensor)");
  m.def(
      "few_output_conv2d(Tensor input, Tensor weight, Tensor? bias, int[2] padding, "
      "int[2] dilation) -> Tensor");
  m.def(
      "few_output_conv2d_backward(Tensor grad_output, Tensor input, Tensor weight, "
      "int[2] padding, int[2] dilation) -> (Tensor, Tensor)");
  m.def(
      "solver_update_(Tensor(a!)[] weights, Tensor(b!)[] diffs, Tensor(c!)[] histories, "
      "Tensor(d!)[] histories2, str rule, str regularization, float diff_scale, "
      "float[] local_decays, float[] local_rates, float momentum, float momentum2, "
      "float rms_decay, float delta) -> ()");
  m.def("cpu_isa() -> str", &msfnet_caffe::cpu_isa);
  // The caching CPU allocator (caching_allocator.h): no tensors, so one kernel for every backend.
  m.def("caching_allocator_install() -> bool", &msfnet_caffe::install_caching_cpu_allocator);
  m.def("caching_allocator_installed() -> bool", &msfnet_caffe::caching_cpu_allocator_installed);
  m.def("caching_allocator_release() -> int", &msfnet_caffe::release_cached_cpu_blocks);
  m.def("caching_allocator_min_block() -> int", []() { return static_cast<int64_t>(msfnet_caffe::kCachedBlockMin); });
  m.def("caching_allocator_stats() -> int[]", []() {
    auto s = msfnet_caffe::caching_cpu_allocator_stats();
    return std::vector<int64_t>{s.in_use_bytes, s.cached_bytes, s.mapped_bytes, s.peak_in_use_bytes,
                                s.peak_mapped_bytes, s.hits, s.trims, s.grows, s.misses, s.unmapped_bytes};
  });
}

TORCH_LIBRARY_IMPL(msfnet_caffe, CPU, m) {
  m.impl("correlation1d", &msfnet_caffe::correlation1d_cpu);
  m.impl("correlation1d_backward", &msfnet_caffe::correlation1d_backward_cpu);
  m.impl("disparity_warp", &msfnet_caffe::disparity_warp_cpu);
  m.impl("disparity_warp_backward", &msfnet_caffe::disparity_warp_backward_cpu);
  m.impl("few_output_conv2d", &msfnet_caffe::few_output_conv2d_cpu);
  m.impl("few_output_conv2d_backward", &msfnet_caffe::few_output_conv2d_backward_cpu);
  m.impl("solver_update_", &msfnet_caffe::solver_update_cpu);
}
