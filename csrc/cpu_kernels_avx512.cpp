// The row kernels of both operators compiled for AVX-512 F/DQ/VL (64-byte
// vectors). Only called after a run-time check that the CPU has them
// (cpu_isa.cpp).
#include "correlation1d_kernels.h"
#include "disparity_warp_kernels.h"

#include <cstdint>
#if defined(__x86_64__)
#include <immintrin.h>  // before the target pragma: only the streaming stores
#endif

#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("avx512f,avx512dq,avx512vl,avx2,fma,tune=icelake-server"))), apply_to = function)
#else
#pragma GCC push_options
#pragma GCC target("avx512f,avx512dq,avx512vl,avx2,fma,tune=icelake-server")
#endif

#define MSFNET_CAFFE_ISA_NAMESPACE isa_avx512
#define MSFNET_CAFFE_VECTOR_BYTES 64
#include "kernel_support_impl.h"
#include "correlation1d_kernels_impl.h"
#include "disparity_warp_kernels_impl.h"

#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif

namespace msfnet_caffe {
const Correlation1dKernelSet& correlation1d_kernels_avx512() {
  return isa_avx512::correlation1d_kernel_set();
}
const DisparityWarpKernelSet& disparity_warp_kernels_avx512() {
  return isa_avx512::disparity_warp_kernel_set();
}
}  // namespace msfnet_caffe
#endif
