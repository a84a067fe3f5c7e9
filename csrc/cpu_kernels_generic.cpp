// The row kernels for the baseline instruction set of the build (SSE2 on
// x86-64, NEON on AArch64): 16-byte vectors.
#define MSFNET_CAFFE_ISA_NAMESPACE isa_generic
#define MSFNET_CAFFE_VECTOR_BYTES 16
#include "cpu_kernels_isa.inc"

namespace msfnet_caffe {
const Correlation1dKernelSet& correlation1d_kernels_generic() {
  return isa_generic::correlation1d_kernel_set();
}
const DisparityWarpKernelSet& disparity_warp_kernels_generic() {
  return isa_generic::disparity_warp_kernel_set();
}
const FewOutputConvKernelSet& few_output_conv_kernels_generic() {
  return isa_generic::few_output_conv_kernel_set();
}
}  // namespace msfnet_caffe
