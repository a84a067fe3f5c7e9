// Correlation1D row kernels compiled for AVX-512 F/DQ/VL (64-byte vectors). Only
// called after a run-time check that the CPU has them.
#include "correlation1d_kernels.h"

#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("avx512f,avx512dq,avx512vl,avx2,fma"))), apply_to = function)
#else
#pragma GCC push_options
#pragma GCC target("avx512f,avx512dq,avx512vl,avx2,fma")
#endif

#define MSFNET_CAFFE_ISA_NAMESPACE isa_avx512
#define MSFNET_CAFFE_ISA_NAME "avx512"
#define MSFNET_CAFFE_VECTOR_BYTES 64
#include "correlation1d_kernels_impl.h"

#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif

namespace msfnet_caffe {
const Correlation1dKernelSet& correlation1d_kernels_avx512() {
  return isa_avx512::kernel_set();
}
}  // namespace msfnet_caffe
#endif
