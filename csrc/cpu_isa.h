// Run-time choice of the instruction set whose kernels run (cpu_kernels_*.cpp).
#pragma once

// The AVX2 and AVX-512 kernels are built on x86-64 with GCC or Clang, whose
// target pragmas and __builtin_cpu_supports they rely on.
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define MSFNET_CAFFE_HAVE_X86_KERNELS 1
#endif

namespace msfnet_caffe {

enum class CpuIsa { kGeneric = 0, kAvx2 = 1, kAvx512 = 2 };

// The widest instruction set this CPU supports, capped by the environment
// variable MSFNET_CAFFE_CPU_ISA (generic | avx2 | avx512), which lets tests
// run every variant. An unknown value raises a ValueError naming `op`.
CpuIsa selected_cpu_isa(const char* op);

const char* cpu_isa_name(CpuIsa isa);

}  // namespace msfnet_caffe
