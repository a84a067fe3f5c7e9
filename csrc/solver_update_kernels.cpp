// The fused solver update's range kernels, one copy per instruction set, all
// in this one translation unit so that it alone is compiled without
// floating-point contraction: a product fused into a following sum (FMA)
// would round once where the Python reference path rounds twice, and the
// fused update must give the reference's bits. GCC and Clang contract by
// default in C++ (-ffp-contract=fast), so this file turns it off itself
// (below, for every build: setup.py's flags are per extension, not per
// file), and CMakeLists.txt also passes -ffp-contract=off for it.
// tests/test_solver_fused_update.py checks the disassembly for FMA
// instructions and the results bit for bit.
#include "solver_update_kernels.h"

#include <cstdint>

#if defined(__x86_64__)
#include <immintrin.h>  // before the target pragmas, as in cpu_kernels_isa.inc
#endif

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#define MSFNET_CAFFE_PRAGMA_STRING(x) _Pragma(#x)
#define MSFNET_CAFFE_PRAGMA(x) MSFNET_CAFFE_PRAGMA_STRING(x)

// The baseline instruction set of the build (SSE2 on x86-64): 16 bytes.
#define MSFNET_CAFFE_ISA_NAMESPACE isa_generic
#define MSFNET_CAFFE_VECTOR_BYTES 16
#include "solver_update_kernels_impl.h"
#undef MSFNET_CAFFE_ISA_NAMESPACE
#undef MSFNET_CAFFE_VECTOR_BYTES

namespace msfnet_caffe {
const SolverUpdateKernelSet& solver_update_kernels_generic() {
  return isa_generic::solver_update_kernel_set();
}
}  // namespace msfnet_caffe

#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)

// The target strings leave out "fma" on purpose: the AVX2 copy then has no
// FMA instruction to contract into even if the pragma above were lost. (The
// AVX-512 copy cannot do without them: AVX512F includes its own FMAs.)
#if defined(__clang__)
#define MSFNET_CAFFE_PUSH_TARGET(isa_target) \
  MSFNET_CAFFE_PRAGMA(clang attribute push(__attribute__((target(isa_target))), apply_to = function))
#define MSFNET_CAFFE_POP_TARGET() MSFNET_CAFFE_PRAGMA(clang attribute pop)
#else
#define MSFNET_CAFFE_PUSH_TARGET(isa_target) \
  MSFNET_CAFFE_PRAGMA(GCC push_options) MSFNET_CAFFE_PRAGMA(GCC target(isa_target))
#define MSFNET_CAFFE_POP_TARGET() MSFNET_CAFFE_PRAGMA(GCC pop_options)
#endif

MSFNET_CAFFE_PUSH_TARGET("avx2")
#define MSFNET_CAFFE_ISA_NAMESPACE isa_avx2
#define MSFNET_CAFFE_VECTOR_BYTES 32
#include "solver_update_kernels_impl.h"
#undef MSFNET_CAFFE_ISA_NAMESPACE
#undef MSFNET_CAFFE_VECTOR_BYTES
MSFNET_CAFFE_POP_TARGET()

MSFNET_CAFFE_PUSH_TARGET("avx512f,avx512dq,avx512vl")
#define MSFNET_CAFFE_ISA_NAMESPACE isa_avx512
#define MSFNET_CAFFE_VECTOR_BYTES 64
#include "solver_update_kernels_impl.h"
#undef MSFNET_CAFFE_ISA_NAMESPACE
#undef MSFNET_CAFFE_VECTOR_BYTES
MSFNET_CAFFE_POP_TARGET()

namespace msfnet_caffe {
const SolverUpdateKernelSet& solver_update_kernels_avx2() {
  return isa_avx2::solver_update_kernel_set();
}
const SolverUpdateKernelSet& solver_update_kernels_avx512() {
  return isa_avx512::solver_update_kernel_set();
}
}  // namespace msfnet_caffe

#endif
