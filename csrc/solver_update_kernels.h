// Range kernels of the fused solver update (solver_update.cpp), compiled once
// per instruction set in solver_update_kernels.cpp. Each one walks elements
// [begin, end) of one learnable parameter and does, element by element, what
// the Python reference path (msfnet_caffe/solver: Solver._regularize and the
// UpdateRule.update_value methods) does tensor by tensor: every product,
// sum, quotient and square root rounded to float32 on its own, in the same
// order, so that both paths give the same bits.
#pragma once

#include <cstdint>

#include "cpu_isa.h"

namespace msfnet_caffe {

// SolverParameter.type values with a fused kernel.
enum class SolverRule { kSgd = 0, kNesterov, kAdaGrad, kRmsProp, kAdaDelta, kAdam };
constexpr int kSolverRuleCount = 6;

// What Solver._regularize adds to the diff: nothing (local_decay 0), L2's
// local_decay * w or L1's local_decay * sign(w).
enum class SolverRegularization { kNone = 0, kL2, kL1 };

// One parameter's arrays (contiguous float32, `count` elements each) and the
// float32 constants of its update.
struct SolverUpdateArguments {
  float* weight;    // w, updated: w - update
  float* diff;      // the gradient in, the update value out (Caffe's diff)
  float* history;   // the rule's first history blob
  float* history2;  // AdaDelta's and Adam's second history blob, else null
  SolverRegularization regularization;
  bool scale_diff;   // iter_size != 1: the diff is first multiplied by diff_scale
  float diff_scale;  // 1 / iter_size
  float local_decay;
  // The factor of the update's last product: rate * lr_mult, for Adam times
  // the bias correction (the caller rounds that product to float32).
  float local_rate;
  float momentum;   // SGD, Nesterov, AdaDelta; Adam's beta1
  float momentum2;  // Adam's beta2
  float rms_decay;  // RMSProp
  float delta;      // AdaGrad, RMSProp, AdaDelta, Adam
};

typedef void (*SolverUpdateRangeKernel)(const SolverUpdateArguments& arguments, int64_t begin,
                                        int64_t end);

struct SolverUpdateKernelSet {
  SolverUpdateRangeKernel rule[kSolverRuleCount];  // indexed by SolverRule
};

const SolverUpdateKernelSet& solver_update_kernels_generic();
#if defined(MSFNET_CAFFE_HAVE_X86_KERNELS)
const SolverUpdateKernelSet& solver_update_kernels_avx2();
const SolverUpdateKernelSet& solver_update_kernels_avx512();
#endif

}  // namespace msfnet_caffe
