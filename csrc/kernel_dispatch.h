// Helpers of the ATen front ends that hand tensors to the row kernels.
#pragma once

#include <ATen/core/Tensor.h>

#include <type_traits>

#include "correlation1d_geometry.h"

namespace msfnet_caffe {

inline Strides4 strides_of(const at::Tensor& t) {
  return {t.stride(0), t.stride(1), t.stride(2), t.stride(3)};
}

// The row kernels index (N, C, H, W) rows directly: a tensor with unit stride
// along x as it is, any other as a contiguous copy.
inline at::Tensor unit_x_stride(const at::Tensor& t) {
  return t.stride(3) == 1 ? t : t.contiguous();
}

// The float or double row kernels of a kernel set.
template <typename T, typename KernelSet>
const auto& kernels_for(const KernelSet& set) {
  static_assert(std::is_same<T, float>::value || std::is_same<T, double>::value,
                "kernels exist for float and double");
  if constexpr (std::is_same<T, float>::value) {
    return set.f32;
  } else {
    return set.f64;
  }
}

}  // namespace msfnet_caffe
