// The fused solver update: Caffe's per-parameter ApplyUpdate (iter_size
// normalisation, L1 / L2 regularisation, the update rule's history and
// update value, w -= update) in one pass over each parameter, instead of the
// dozen whole-tensor passes of the Python reference path. The arithmetic is
// the reference's, bit for bit (solver_update_kernels.h).
//
// One call updates a list of parameters (the Solver passes all of them) in
// one parallel region over their elements laid end to end: a region per
// parameter would cost a thread wake-up each, which on a busy machine (the
// other threads descheduled) is milliseconds apiece. Every element is
// computed by one thread and depends on nothing else, so the results do not
// depend on the threads or on how the parameters are grouped into calls.
#include "ops.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <string>
#include <vector>

#include "checks.h"
#include "cpu_isa.h"
#include "solver_update_kernels.h"

namespace msfnet_caffe {
namespace {

constexpr const char* kOp = "solver_update_";

// Elements per task: 4 x 128 KiB of arrays, enough to hide the task's start.
constexpr int64_t kGrainElements = 32768;

SolverRule parse_rule(const std::string& name) {
  if (name == "SGD") return SolverRule::kSgd;
  if (name == "Nesterov") return SolverRule::kNesterov;
  if (name == "AdaGrad") return SolverRule::kAdaGrad;
  if (name == "RMSProp") return SolverRule::kRmsProp;
  if (name == "AdaDelta") return SolverRule::kAdaDelta;
  if (name == "Adam") return SolverRule::kAdam;
  TORCH_CHECK_VALUE(false, kOp,
                    ": rule must be one of SGD, Nesterov, AdaGrad, RMSProp, AdaDelta, Adam; got '",
                    name, "'");
}

bool uses_second_history(SolverRule rule) {
  return rule == SolverRule::kAdaDelta || rule == SolverRule::kAdam;
}

std::string entry_name(const char* list, size_t index) {
  return std::string(list) + "[" + std::to_string(index) + "]";
}

// `t` must be a contiguous float32 CPU tensor of `weight`'s shape.
void check_update_tensor(const std::string& name, const at::Tensor& t, const std::string& weight_name,
                         const at::Tensor& weight) {
  TORCH_CHECK_VALUE(t.defined(), kOp, ": ", name, " is an undefined tensor");
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat, kOp, ": ", name,
                   " must be float32 (the fused update's kernels are float32 only), got ",
                   t.scalar_type(), " (shape ", t.sizes(), ")");
  check_cpu(kOp, name.c_str(), t);
  TORCH_CHECK_VALUE(t.sizes() == weight.sizes(), kOp, ": ", name, " must have ", weight_name,
                    "'s shape ", weight.sizes(), ", got ", t.sizes());
  TORCH_CHECK_VALUE(t.is_contiguous(), kOp, ": ", name,
                    " must be contiguous (the kernel walks it as one flat array), got shape ",
                    t.sizes(), " with strides ", t.strides());
}

// Every tensor is written: no two may share memory, within a parameter or
// across parameters (two threads would race on it). Contiguous tensors fill
// [data, data + numel), so sorted by start, overlapping neighbours show it.
void check_all_disjoint(const std::vector<std::pair<std::string, const at::Tensor*>>& tensors) {
  struct Span {
    const char* begin;
    const char* end;
    size_t entry;
  };
  std::vector<Span> spans;
  spans.reserve(tensors.size());
  for (size_t i = 0; i < tensors.size(); ++i) {
    const at::Tensor& t = *tensors[i].second;
    if (t.numel() == 0) continue;
    const char* begin = static_cast<const char*>(t.const_data_ptr());
    spans.push_back({begin, begin + t.numel() * t.element_size(), i});
  }
  std::sort(spans.begin(), spans.end(),
            [](const Span& a, const Span& b) { return a.begin < b.begin; });
  for (size_t i = 1; i < spans.size(); ++i) {
    // The span reaching furthest so far is the one i would overlap first;
    // with sorted starts and no overlap yet, that is span i - 1.
    TORCH_CHECK_VALUE(spans[i].begin >= spans[i - 1].end, kOp, ": ",
                      tensors[spans[i].entry].first, " and ", tensors[spans[i - 1].entry].first,
                      " share memory; the update writes both, so they must be separate tensors");
  }
}

const SolverUpdateKernelSet& select_kernels() { return MSFNET_CAFFE_SELECT_KERNELS(kOp, solver_update_kernels); }

}  // namespace

void solver_update_cpu(at::TensorList weights, at::TensorList diffs, at::TensorList histories,
                       at::TensorList histories2, const std::string& rule_name,
                       const std::string& regularization, double diff_scale,
                       at::ArrayRef<double> local_decays, at::ArrayRef<double> local_rates,
                       double momentum, double momentum2, double rms_decay, double delta) {
  const SolverRule rule = parse_rule(rule_name);
  TORCH_CHECK_VALUE(regularization == "L2" || regularization == "L1", kOp,
                    ": regularization must be L2 or L1, got '", regularization, "'");
  const size_t count = weights.size();
  const bool two_histories = uses_second_history(rule);
  TORCH_CHECK_VALUE(diffs.size() == count && histories.size() == count &&
                        local_decays.size() == count && local_rates.size() == count,
                    kOp, ": weights, diffs, histories, local_decays and local_rates must have one ",
                    "entry per parameter; got ", count, ", ", diffs.size(), ", ", histories.size(),
                    ", ", local_decays.size(), " and ", local_rates.size());
  if (two_histories) {
    TORCH_CHECK_VALUE(histories2.size() == count, kOp, ": rule ", rule_name,
                      " keeps two history blobs; histories2 must have one entry per parameter (",
                      count, "), got ", histories2.size());
  } else {
    TORCH_CHECK_VALUE(histories2.empty(), kOp, ": rule ", rule_name,
                      " keeps one history blob; histories2 must be empty, got ", histories2.size(),
                      " tensors");
  }
  std::vector<std::pair<std::string, const at::Tensor*>> written;
  written.reserve(count * (two_histories ? 4 : 3));
  for (size_t i = 0; i < count; ++i) {
    const std::string weight_name = entry_name("weights", i);
    check_update_tensor(weight_name, weights[i], weight_name, weights[i]);
    written.emplace_back(weight_name, &weights[i]);
    const std::pair<const char*, const at::Tensor*> others[] = {
        {"diffs", &diffs[i]},
        {"histories", &histories[i]},
        {"histories2", two_histories ? &histories2[i] : nullptr}};
    for (const auto& [list, tensor] : others) {
      if (tensor == nullptr) continue;
      const std::string name = entry_name(list, i);
      check_update_tensor(name, *tensor, weight_name, weights[i]);
      written.emplace_back(name, tensor);
    }
  }
  check_all_disjoint(written);

  // The Python callers pass float32 values as Python floats (doubles): the
  // conversions below are exact for them.
  std::vector<SolverUpdateArguments> parameters(count);
  std::vector<int64_t> starts(count + 1, 0);  // parameter i's elements: [starts[i], starts[i + 1])
  for (size_t i = 0; i < count; ++i) {
    SolverUpdateArguments& a = parameters[i];
    a.weight = weights[i].mutable_data_ptr<float>();
    a.diff = diffs[i].mutable_data_ptr<float>();
    a.history = histories[i].mutable_data_ptr<float>();
    a.history2 = two_histories ? histories2[i].mutable_data_ptr<float>() : nullptr;
    a.local_decay = static_cast<float>(local_decays[i]);
    // The reference path adds nothing at all when the local decay is 0
    // (adding w * 0 would still turn a -0 gradient into +0).
    a.regularization = a.local_decay == 0.0f      ? SolverRegularization::kNone
                       : regularization == "L2" ? SolverRegularization::kL2
                                                : SolverRegularization::kL1;
    a.diff_scale = static_cast<float>(diff_scale);
    a.scale_diff = a.diff_scale != 1.0f;
    a.local_rate = static_cast<float>(local_rates[i]);
    a.momentum = static_cast<float>(momentum);
    a.momentum2 = static_cast<float>(momentum2);
    a.rms_decay = static_cast<float>(rms_decay);
    a.delta = static_cast<float>(delta);
    starts[i + 1] = starts[i] + weights[i].numel();
  }
  const SolverUpdateRangeKernel kernel = select_kernels().rule[static_cast<int>(rule)];
  at::parallel_for(0, starts[count], kGrainElements, [&](int64_t begin, int64_t end) {
    // The last parameter starting at or before `begin`, then each one the
    // range reaches (empty parameters are skipped by their empty range).
    size_t i = std::upper_bound(starts.begin(), starts.end(), begin) - starts.begin() - 1;
    for (; i < count && starts[i] < end; ++i) {
      const int64_t from = std::max(begin, starts[i]) - starts[i];
      const int64_t to = std::min(end, starts[i + 1]) - starts[i];
      if (from < to) kernel(parameters[i], from, to);
    }
  });
  // The dispatcher does not record a custom operator's writes: bump the
  // version counters as torch's own in-place operations do, so that autograd
  // still notices if a tensor it saved for a backward pass was changed.
  for (const auto& entry : written) entry.second->unsafeGetTensorImpl()->bump_version();
}

}  // namespace msfnet_caffe
