#include "cpu_isa.h"

#include <c10/util/Exception.h>

#include <cstdlib>
#include <cstring>

namespace msfnet_caffe {

CpuIsa selected_cpu_isa(const char* op) {
  CpuIsa cap = CpuIsa::kAvx512;
  // Read at every call (cheap next to any kernel) so a test can change it.
  if (const char* env = std::getenv("MSFNET_CAFFE_CPU_ISA")) {
    if (std::strcmp(env, "generic") == 0) {
      cap = CpuIsa::kGeneric;
    } else if (std::strcmp(env, "avx2") == 0) {
      cap = CpuIsa::kAvx2;
    } else if (std::strcmp(env, "avx512") != 0 && env[0] != '\0') {
      TORCH_CHECK_VALUE(false, op,
                        ": MSFNET_CAFFE_CPU_ISA must be one of generic, avx2, avx512; got '",
                        env, "'");
    }
  }
#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
  if (cap >= CpuIsa::kAvx512 && __builtin_cpu_supports("avx512f") &&
      __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl")) {
    return CpuIsa::kAvx512;
  }
  if (cap >= CpuIsa::kAvx2 && __builtin_cpu_supports("avx2") &&
      __builtin_cpu_supports("fma")) {
    return CpuIsa::kAvx2;
  }
#endif
  return CpuIsa::kGeneric;
}

const char* cpu_isa_name(CpuIsa isa) {
  switch (isa) {
    case CpuIsa::kAvx512:
      return "avx512";
    case CpuIsa::kAvx2:
      return "avx2";
    case CpuIsa::kGeneric:
      break;
  }
  return "generic";
}

}  // namespace msfnet_caffe
