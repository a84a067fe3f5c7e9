// Body of cpu_kernels_<isa>.cpp: compiles the row kernels of the operators
// for one instruction set. The including file defines
//   MSFNET_CAFFE_ISA_NAMESPACE  namespace of this copy (isa_generic, ...)
//   MSFNET_CAFFE_VECTOR_BYTES   vector register width in bytes
//   MSFNET_CAFFE_ISA_TARGET     (optional) GCC/Clang target string
// and then defines the accessors declared in *_kernels.h. A copy with a target
// is compiled on x86-64 GCC/Clang builds only, and its kernels are called only
// after cpu_isa.cpp has checked that the CPU has that instruction set.
#include <cstdint>

#include "correlation1d_kernels.h"
#include "disparity_warp_kernels.h"
#include "few_output_conv_kernels.h"

#if defined(__x86_64__)
#include <immintrin.h>  // before the target pragma: the streaming stores
#endif

#define MSFNET_CAFFE_PRAGMA_STRING(x) _Pragma(#x)
#define MSFNET_CAFFE_PRAGMA(x) MSFNET_CAFFE_PRAGMA_STRING(x)

#if defined(MSFNET_CAFFE_ISA_TARGET)
#if defined(__clang__)
MSFNET_CAFFE_PRAGMA(clang attribute push(__attribute__((target(MSFNET_CAFFE_ISA_TARGET))), apply_to = function))
#else
#pragma GCC push_options
MSFNET_CAFFE_PRAGMA(GCC target(MSFNET_CAFFE_ISA_TARGET))
#endif
#endif

#include "kernel_support_impl.h"
#include "correlation1d_kernels_impl.h"
#include "disparity_warp_kernels_impl.h"
#include "few_output_conv_kernels_impl.h"

#if defined(MSFNET_CAFFE_ISA_TARGET)
#if defined(__clang__)
#pragma clang attribute pop
#else
#pragma GCC pop_options
#endif
#endif
