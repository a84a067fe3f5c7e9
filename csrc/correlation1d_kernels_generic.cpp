// Correlation1D row kernels for the baseline instruction set of the build
// (SSE2 on x86-64, NEON on AArch64): 16-byte vectors.
#include "correlation1d_kernels.h"

#define MSFNET_CAFFE_ISA_NAMESPACE isa_generic
#define MSFNET_CAFFE_ISA_NAME "generic"
#define MSFNET_CAFFE_VECTOR_BYTES 16
#include "correlation1d_kernels_impl.h"

namespace msfnet_caffe {
const Correlation1dKernelSet& correlation1d_kernels_generic() {
  return isa_generic::kernel_set();
}
}  // namespace msfnet_caffe
