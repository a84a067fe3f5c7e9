// Argument checks shared by the operators. Each failure raises a Python
// ValueError or TypeError (TORCH_CHECK_VALUE / TORCH_CHECK_TYPE) that names
// the operator, the argument, its shape or dtype and what was expected. They
// run before any kernel touches memory.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <cstdint>

namespace msfnet_caffe {

inline void check_nchw(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK_VALUE(t.defined(), op, ": ", name, " is an undefined tensor");
  TORCH_CHECK_VALUE(t.dim() == 4, op, ": ", name,
                    " must be a 4-D (N, C, H, W) tensor, got shape ", t.sizes());
}

inline void check_floating(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble,
                   op, ": ", name, " must be float32 or float64, got ",
                   t.scalar_type(), " (shape ", t.sizes(), ")");
}

// `other` must match `ref` in dtype and device.
inline void check_same_kind(const char* op, const char* ref_name,
                            const at::Tensor& ref, const char* name,
                            const at::Tensor& other) {
  TORCH_CHECK_TYPE(other.scalar_type() == ref.scalar_type(), op, ": ", name,
                   " has dtype ", other.scalar_type(), " but ", ref_name,
                   " has dtype ", ref.scalar_type());
  TORCH_CHECK_VALUE(other.device() == ref.device(), op, ": ", name,
                    " is on device ", other.device(), " but ", ref_name,
                    " is on device ", ref.device());
}

inline void check_cpu(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK_VALUE(t.device().is_cpu(), op, ": ", name,
                    " must be a CPU tensor for the C++ kernel, got device ",
                    t.device());
}

}  // namespace msfnet_caffe
