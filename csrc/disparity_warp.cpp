// Disparity warp (SGRM's guidance): samples the right feature at x - d with
// linear interpolation along x, as Caffe's FlowWarp does in 2-D with fill
// ZERO. With x2 = x - d[n, 0, y, x]:
//   valid iff 0 <= x2 < W; L = floor(x2); R = min(L + 1, W - 1); a = x2 - L
//   out[n, c, y, x] = valid ? (1 - a) F[n, c, y, L] + a F[n, c, y, R] : 0
// Backward: F gets (1 - a) g at L and a g at R; d gets
// -sum_c g (F[R] - F[L]) where valid. Output shapes: out (N, C, H, W),
// valid (N, 1, H, W). Parallel over (n, y) rows: a row of the gradient is
// written by exactly one thread, so results do not depend on the threads.
#include "ops.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

#include "checks.h"

namespace msfnet_caffe {
namespace {

constexpr const char* kOp = "disparity_warp";

void check_warp_inputs(const at::Tensor& feature, const at::Tensor& disparity) {
  check_nchw(kOp, "feature", feature);
  check_nchw(kOp, "disparity", disparity);
  check_floating(kOp, "feature", feature);
  check_same_kind(kOp, "feature", feature, "disparity", disparity);
  check_cpu(kOp, "feature", feature);
  TORCH_CHECK_VALUE(disparity.size(1) == 1 && disparity.size(0) == feature.size(0) &&
                        disparity.size(2) == feature.size(2) &&
                        disparity.size(3) == feature.size(3),
                    kOp, ": disparity must have shape (N, 1, H, W) = [", feature.size(0),
                    ", 1, ", feature.size(2), ", ", feature.size(3),
                    "] to match feature of shape ", feature.sizes(), ", got ",
                    disparity.sizes());
}

// Sampling positions of one row, shared by every channel: the two columns
// and their weights 1 - a and a; invalid positions keep weight 0.
template <typename T>
struct RowSamples {
  explicit RowSamples(int64_t width)
      : left(width), right(width), weight_left(width), weight_right(width), valid(width) {}
  void compute(const T* disparity, int64_t stride, int64_t width) {
    for (int64_t x = 0; x < width; ++x) {
      const T x2 = static_cast<T>(x) - disparity[x * stride];
      // Written so that NaN disparities are invalid.
      const bool inside = x2 >= T(0) && x2 < static_cast<T>(width);
      valid[x] = inside;
      if (inside) {
        const int64_t l = static_cast<int64_t>(std::floor(x2));
        const T a = x2 - static_cast<T>(l);
        left[x] = l;
        right[x] = l + 1 < width ? l + 1 : width - 1;
        weight_left[x] = T(1) - a;
        weight_right[x] = a;
      } else {
        left[x] = right[x] = 0;
        weight_left[x] = weight_right[x] = T(0);
      }
    }
  }
  std::vector<int64_t> left, right;
  std::vector<T> weight_left, weight_right;
  std::vector<unsigned char> valid;
};

// out_row[x] = valid ? (1 - a) F[L] + a F[R] : 0 for one channel; the
// column stride is a template parameter so contiguous rows index directly.
template <typename T, typename Stride>
inline void warp_row(const RowSamples<T>& s, const T* f_row, Stride fw, int64_t width, T* o_row) {
  for (int64_t x = 0; x < width; ++x) {
    const T sampled = s.weight_left[x] * f_row[s.left[x] * fw] + s.weight_right[x] * f_row[s.right[x] * fw];
    o_row[x] = s.valid[x] ? sampled : T(0);
  }
}

struct UnitStride {
  operator int64_t() const { return 1; }
};

}  // namespace

std::tuple<at::Tensor, at::Tensor> disparity_warp_cpu(const at::Tensor& feature,
                                                      const at::Tensor& disparity) {
  check_warp_inputs(feature, disparity);
  const int64_t N = feature.size(0), C = feature.size(1), H = feature.size(2),
                W = feature.size(3);
  const auto contiguous = feature.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor out = at::empty({N, C, H, W}, contiguous);
  at::Tensor valid = at::empty({N, 1, H, W}, contiguous);
  if (N * H * W == 0) return {out, valid};
  AT_DISPATCH_FLOATING_TYPES(feature.scalar_type(), "disparity_warp_cpu", [&] {
    const scalar_t* f = feature.const_data_ptr<scalar_t>();
    const scalar_t* d = disparity.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    scalar_t* v = valid.mutable_data_ptr<scalar_t>();
    const int64_t fn = feature.stride(0), fc = feature.stride(1), fh = feature.stride(2),
                  fw = feature.stride(3);
    const int64_t dn = disparity.stride(0), dh = disparity.stride(2), dw = disparity.stride(3);
    at::parallel_for(0, N * H, 1, [&](int64_t begin, int64_t end) {
      RowSamples<scalar_t> s(W);
      for (int64_t row = begin; row < end; ++row) {
        const int64_t n = row / H, y = row % H;
        s.compute(d + n * dn + y * dh, dw, W);
        scalar_t* v_row = v + (n * H + y) * W;
        for (int64_t x = 0; x < W; ++x) v_row[x] = s.valid[x] ? scalar_t(1) : scalar_t(0);
        for (int64_t c = 0; c < C; ++c) {
          const scalar_t* f_row = f + n * fn + c * fc + y * fh;
          scalar_t* o_row = o + ((n * C + c) * H + y) * W;
          if (fw == 1) {
            warp_row(s, f_row, UnitStride{}, W, o_row);
          } else {
            warp_row(s, f_row, fw, W, o_row);
          }
        }
      }
    });
  });
  return {out, valid};
}

std::tuple<at::Tensor, at::Tensor> disparity_warp_backward_cpu(
    const at::Tensor& grad_output, const at::Tensor& feature, const at::Tensor& disparity) {
  check_warp_inputs(feature, disparity);
  check_nchw(kOp, "grad_output", grad_output);
  check_same_kind(kOp, "feature", feature, "grad_output", grad_output);
  TORCH_CHECK_VALUE(grad_output.sizes() == feature.sizes(), kOp,
                    ": grad_output must have feature's shape ", feature.sizes(), ", got ",
                    grad_output.sizes());
  const int64_t N = feature.size(0), C = feature.size(1), H = feature.size(2),
                W = feature.size(3);
  const auto contiguous = feature.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor grad_feature = at::empty({N, C, H, W}, contiguous);
  at::Tensor grad_disparity = at::empty({N, 1, H, W}, contiguous);
  if (N * H * W == 0) return {grad_feature, grad_disparity};
  AT_DISPATCH_FLOATING_TYPES(feature.scalar_type(), "disparity_warp_backward_cpu", [&] {
    const scalar_t* g = grad_output.const_data_ptr<scalar_t>();
    const scalar_t* f = feature.const_data_ptr<scalar_t>();
    const scalar_t* d = disparity.const_data_ptr<scalar_t>();
    scalar_t* gf = grad_feature.mutable_data_ptr<scalar_t>();
    scalar_t* gd = grad_disparity.mutable_data_ptr<scalar_t>();
    const int64_t gn = grad_output.stride(0), gc = grad_output.stride(1),
                  gh = grad_output.stride(2), gw = grad_output.stride(3);
    const int64_t fn = feature.stride(0), fc = feature.stride(1), fh = feature.stride(2),
                  fw = feature.stride(3);
    const int64_t dn = disparity.stride(0), dh = disparity.stride(2), dw = disparity.stride(3);
    at::parallel_for(0, N * H, 1, [&](int64_t begin, int64_t end) {
      RowSamples<scalar_t> s(W);
      // The right-hand contributions go to a separate row: with a smooth
      // disparity R of x is L of x + 1, and adding both into one row would
      // chain every update through the previous store.
      std::vector<scalar_t> right_part(W);
      for (int64_t row = begin; row < end; ++row) {
        const int64_t n = row / H, y = row % H;
        s.compute(d + n * dn + y * dh, dw, W);
        scalar_t* gd_row = gd + (n * H + y) * W;
        for (int64_t x = 0; x < W; ++x) gd_row[x] = scalar_t(0);
        for (int64_t c = 0; c < C; ++c) {
          const scalar_t* g_row = g + n * gn + c * gc + y * gh;
          const scalar_t* f_row = f + n * fn + c * fc + y * fh;
          scalar_t* gf_row = gf + ((n * C + c) * H + y) * W;
          for (int64_t x = 0; x < W; ++x) gf_row[x] = right_part[x] = scalar_t(0);
          for (int64_t x = 0; x < W; ++x) {
            if (!s.valid[x]) continue;
            const scalar_t go = g_row[x * gw];
            const int64_t l = s.left[x], r = s.right[x];
            gf_row[l] += s.weight_left[x] * go;
            right_part[r] += s.weight_right[x] * go;
            gd_row[x] -= go * (f_row[r * fw] - f_row[l * fw]);
          }
          for (int64_t x = 0; x < W; ++x) gf_row[x] += right_part[x];
        }
      }
    });
  });
  return {grad_feature, grad_disparity};
}

}  // namespace msfnet_caffe
