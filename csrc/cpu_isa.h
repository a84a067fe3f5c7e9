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

// The kernel set that `isa` runs, of an operator whose kernels are compiled once
// per instruction set (cpu_kernels_isa.inc): use MSFNET_CAFFE_SELECT_KERNELS.
template <typename KernelSet>
const KernelSet& kernels_of_isa(CpuIsa isa, const KernelSet& (*generic)(),
                                const KernelSet& (*avx2)(), const KernelSet& (*avx512)()) {
  switch (isa) {
    case CpuIsa::kAvx512:
      return avx512();
    case CpuIsa::kAvx2:
      return avx2();
    default:
      return generic();
  }
}

}  // namespace msfnet_caffe

// The kernel set `<name>_generic()`, `<name>_avx2()` or `<name>_avx512()` that
// selected_cpu_isa(op) picks (only the generic one off x86-64).
#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
#define MSFNET_CAFFE_SELECT_KERNELS(op, name)                          \
  ::msfnet_caffe::kernels_of_isa(::msfnet_caffe::selected_cpu_isa(op), \
                                 name##_generic, name##_avx2, name##_avx512)
#else
#define MSFNET_CAFFE_SELECT_KERNELS(op, name) name##_generic()
#endif
