// Correlation1D row kernels compiled for AVX2 + FMA (32-byte vectors). Only
// called after a run-time check that the CPU has both.
#include "correlation1d_kernels.h"

#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("avx2,fma"))), apply_to = function)
#else
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#endif

#define MSFNET_CAFFE_ISA_NAMESPACE isa_avx2
#define MSFNET_CAFFE_ISA_NAME "avx2"
#define MSFNET_CAFFE_VECTOR_BYTES 32
#include "correlation1d_kernels_impl.h"

#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif

namespace msfnet_caffe {
const Correlation1dKernelSet& correlation1d_kernels_avx2() {
  return isa_avx2::kernel_set();
}
}  // namespace msfnet_caffe
#endif
