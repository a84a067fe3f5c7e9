// The row kernels compiled for AVX-512 F/DQ/VL (64-byte vectors).
// tune=icelake-server lets GCC's cost model use gathers (the warp's loops).
// Built on x86-64 GCC/Clang only.
#include "cpu_isa.h"

#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
#define MSFNET_CAFFE_ISA_NAMESPACE isa_avx512
#define MSFNET_CAFFE_VECTOR_BYTES 64
#define MSFNET_CAFFE_ISA_TARGET "avx512f,avx512dq,avx512vl,avx2,fma,tune=icelake-server"
#include "cpu_kernels_isa.inc"

namespace msfnet_caffe {
const Correlation1dKernelSet& correlation1d_kernels_avx512() {
  return isa_avx512::correlation1d_kernel_set();
}
const DisparityWarpKernelSet& disparity_warp_kernels_avx512() {
  return isa_avx512::disparity_warp_kernel_set();
}
const FewOutputConvKernelSet& few_output_conv_kernels_avx512() {
  return isa_avx512::few_output_conv_kernel_set();
}
}  // namespace msfnet_caffe
#endif
