// Shared helpers of the C++ unit tests: straightforward scalar (double)
// implementations of the operator formulas, tensor comparisons, and control
// of the Correlation1D instruction set and the thread count.
//
// The reference implementations below are written from the formulas only
// (csrc/correlation1d_geometry.h and the header comment of
// csrc/disparity_warp.cpp), deliberately without the library's geometry
// helper, so that they check it too:
//
// Correlation1D (Caffe's DispNet fork), f1, f2: (N, C, H, W):
//   kr = (k - 1) / 2, border = D + kr, R = D / s2, Wp = W + 2P
//   OW = ceil((Wp - 2 border) / s1), OH = ceil((H - 2 kr) / s1)
//   channels OC = 2R + 1 with displacement(c) = (c - R) s2      (sd = 0)
//                 R + 1 with displacement(c) = c s2             (sd = +1)
//                 R + 1 with displacement(c) = (c - R - 1) s2   (sd = -1)
//   raw[n, c, y, x] = 1 / (k k C) * sum_{j, i < k, ch} term(a, b)
//     a = f1p[n, ch, y s1 + j, x s1 + D + i]          (f1 zero-padded by P in x)
//     b = f2p[n, ch, y s1 + j, x s1 + D + i + displacement(c)]
//     MULTIPLY: term = a b (b = 0 outside the image)
//     SUBTRACT: term = |a - b| where the f2 position is inside the padded
//               row [0, Wp) (b = 0 in the padding), 0 outside it
//   out = do_abs ? |raw| : raw
// Backward: the gradient of sum(grad_out * out) by the chain rule, with
// d|v|/dv = sign(v) (sign(0) = 0); padding positions receive nothing.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "ops.h"
#include "test_harness.h"

namespace msfnet_test {

// ---------------------------------------------------------------------------
// Correlation1D reference

struct CorrConfig {
  int64_t kernel_size = 1, max_displacement = 0, pad = 0;
  int64_t stride_1 = 1, stride_2 = 1;
  int64_t single_direction = 0;
  int64_t correlation_type = 0;  // 0 MULTIPLY, 1 SUBTRACT
  bool do_abs = false;

  std::string str() const {
    std::ostringstream os;
    os << "k=" << kernel_size << " D=" << max_displacement << " pad=" << pad
       << " s1=" << stride_1 << " s2=" << stride_2 << " sd=" << single_direction
       << " type=" << (correlation_type == 0 ? "MULTIPLY" : "SUBTRACT")
       << " abs=" << (do_abs ? 1 : 0);
    return os.str();
  }
};

inline at::Tensor run_forward(const at::Tensor& f1, const at::Tensor& f2,
                              const CorrConfig& c) {
  return msfnet_caffe::correlation1d_cpu(f1, f2, c.kernel_size, c.max_displacement, c.pad,
                                         c.stride_1, c.stride_2, c.single_direction,
                                         c.correlation_type, c.do_abs);
}

inline std::tuple<at::Tensor, at::Tensor> run_backward(const at::Tensor& grad,
                                                       const at::Tensor& f1,
                                                       const at::Tensor& f2,
                                                       const CorrConfig& c) {
  return msfnet_caffe::correlation1d_backward_cpu(
      grad, f1, f2, c.kernel_size, c.max_displacement, c.pad, c.stride_1, c.stride_2,
      c.single_direction, c.correlation_type, c.do_abs);
}

struct NaiveCorrShape {
  int64_t N, C, H, W;
  int64_t kr, R, Wp, OC, OH, OW;
  int64_t first_c;  // displacement(c) = (c + first_c) * s2
};

inline int64_t ceil_div_positive(int64_t a, int64_t b) { return a <= 0 ? 0 : (a + b - 1) / b; }

inline NaiveCorrShape naive_corr_shape(const at::Tensor& f1, const CorrConfig& c) {
  NaiveCorrShape s;
  s.N = f1.size(0);
  s.C = f1.size(1);
  s.H = f1.size(2);
  s.W = f1.size(3);
  s.kr = (c.kernel_size - 1) / 2;
  s.R = c.max_displacement / c.stride_2;
  s.Wp = s.W + 2 * c.pad;
  s.OW = ceil_div_positive(s.Wp - 2 * (c.max_displacement + s.kr), c.stride_1);
  s.OH = ceil_div_positive(s.H - 2 * s.kr, c.stride_1);
  if (c.single_direction == 0) {
    s.OC = 2 * s.R + 1;
    s.first_c = -s.R;
  } else if (c.single_direction > 0) {
    s.OC = s.R + 1;
    s.first_c = 0;
  } else {
    s.OC = s.R + 1;
    s.first_c = -s.R - 1;
  }
  return s;
}

inline std::vector<double> to_doubles(const at::Tensor& t) {
  at::Tensor d = t.to(at::kDouble).contiguous();
  const double* p = d.const_data_ptr<double>();
  return std::vector<double>(p, p + d.numel());
}

inline at::Tensor from_doubles(const std::vector<double>& v, at::IntArrayRef sizes) {
  at::Tensor t = at::empty(sizes, at::kDouble);
  std::memcpy(t.mutable_data_ptr<double>(), v.data(), v.size() * sizeof(double));
  return t;
}

inline double sign_of(double v) { return v > 0 ? 1.0 : (v < 0 ? -1.0 : 0.0); }

// Visits every term of every output element: fn(out_index, a, b, f1_index,
// f2_index, f2_in_row) with f*_index = -1 for a padding position.
template <typename Fn>
void for_each_corr_term(const NaiveCorrShape& s, const CorrConfig& c,
                        const std::vector<double>& f1, const std::vector<double>& f2,
                        Fn fn) {
  for (int64_t n = 0; n < s.N; ++n)
    for (int64_t oc = 0; oc < s.OC; ++oc) {
      const int64_t disp = (oc + s.first_c) * c.stride_2;
      for (int64_t oy = 0; oy < s.OH; ++oy)
        for (int64_t ox = 0; ox < s.OW; ++ox) {
          const int64_t out_index = ((n * s.OC + oc) * s.OH + oy) * s.OW + ox;
          for (int64_t j = 0; j < c.kernel_size; ++j)
            for (int64_t i = 0; i < c.kernel_size; ++i)
              for (int64_t ch = 0; ch < s.C; ++ch) {
                const int64_t y = oy * c.stride_1 + j;
                const int64_t p1 = ox * c.stride_1 + c.max_displacement + i;  // padded x
                const int64_t p2 = p1 + disp;
                const int64_t x1 = p1 - c.pad, x2 = p2 - c.pad;
                const int64_t row = ((n * s.C + ch) * s.H + y) * s.W;
                const int64_t i1 = (x1 >= 0 && x1 < s.W) ? row + x1 : -1;
                const int64_t i2 = (x2 >= 0 && x2 < s.W) ? row + x2 : -1;
                const double a = i1 >= 0 ? f1[i1] : 0.0;
                const double b = i2 >= 0 ? f2[i2] : 0.0;
                const bool in_row = p2 >= 0 && p2 < s.Wp;
                fn(out_index, a, b, i1, i2, in_row);
              }
        }
    }
}

// Forward in double. Returns the (N, OC, OH, OW) output; *raw (if given)
// receives the value before do_abs.
inline at::Tensor naive_correlation1d(const at::Tensor& f1_t, const at::Tensor& f2_t,
                                      const CorrConfig& c, at::Tensor* raw_out = nullptr) {
  const NaiveCorrShape s = naive_corr_shape(f1_t, c);
  const std::vector<double> f1 = to_doubles(f1_t), f2 = to_doubles(f2_t);
  std::vector<double> raw(s.N * s.OC * s.OH * s.OW, 0.0);
  const bool subtract = c.correlation_type == 1;
  for_each_corr_term(s, c, f1, f2,
                     [&](int64_t o, double a, double b, int64_t, int64_t, bool in_row) {
                       if (subtract) {
                         if (in_row) raw[o] += std::fabs(a - b);
                       } else {
                         raw[o] += a * b;
                       }
                     });
  const double scale = 1.0 / static_cast<double>(c.kernel_size * c.kernel_size * s.C);
  std::vector<double> out(raw.size());
  for (size_t i = 0; i < raw.size(); ++i) {
    raw[i] *= scale;
    out[i] = c.do_abs ? std::fabs(raw[i]) : raw[i];
  }
  if (raw_out) *raw_out = from_doubles(raw, {s.N, s.OC, s.OH, s.OW});
  return from_doubles(out, {s.N, s.OC, s.OH, s.OW});
}

// Gradients of sum(grad * out) with respect to f1 and f2, in double.
inline std::pair<at::Tensor, at::Tensor> naive_correlation1d_backward(
    const at::Tensor& grad_t, const at::Tensor& f1_t, const at::Tensor& f2_t,
    const CorrConfig& c) {
  const NaiveCorrShape s = naive_corr_shape(f1_t, c);
  at::Tensor raw_t;
  naive_correlation1d(f1_t, f2_t, c, &raw_t);
  const std::vector<double> raw = to_doubles(raw_t);
  const std::vector<double> f1 = to_doubles(f1_t), f2 = to_doubles(f2_t);
  std::vector<double> grad = to_doubles(grad_t);
  const double scale = 1.0 / static_cast<double>(c.kernel_size * c.kernel_size * s.C);
  for (size_t i = 0; i < grad.size(); ++i) {
    grad[i] *= scale * (c.do_abs ? sign_of(raw[i]) : 1.0);
  }
  std::vector<double> g1(f1.size(), 0.0), g2(f2.size(), 0.0);
  const bool subtract = c.correlation_type == 1;
  for_each_corr_term(s, c, f1, f2,
                     [&](int64_t o, double a, double b, int64_t i1, int64_t i2, bool in_row) {
                       const double go = grad[o];
                       if (subtract) {
                         if (!in_row) return;
                         const double sg = sign_of(a - b);
                         if (i1 >= 0) g1[i1] += go * sg;
                         if (i2 >= 0) g2[i2] -= go * sg;
                       } else {
                         if (i1 >= 0) g1[i1] += go * b;
                         if (i2 >= 0) g2[i2] += go * a;
                       }
                     });
  return {from_doubles(g1, f1_t.sizes()), from_doubles(g2, f2_t.sizes())};
}

// ---------------------------------------------------------------------------
// Disparity warp reference. x2 = x - d is formed in the input's precision T
// (as the kernel does), so validity and floor agree exactly; the
// interpolation is in double.

template <typename T>
struct WarpSample {
  bool valid;
  int64_t left, right;
  double a;
};

template <typename T>
WarpSample<T> warp_sample(int64_t x, T d, int64_t W) {
  const T x2 = static_cast<T>(x) - d;
  WarpSample<T> s{false, 0, 0, 0.0};
  if (!(x2 >= T(0) && x2 < static_cast<T>(W))) return s;  // NaN -> invalid
  s.valid = true;
  s.left = static_cast<int64_t>(std::floor(x2));
  s.right = std::min<int64_t>(s.left + 1, W - 1);
  s.a = static_cast<double>(x2) - static_cast<double>(s.left);
  return s;
}

template <typename T>
std::pair<at::Tensor, at::Tensor> naive_warp_impl(const at::Tensor& feature,
                                                  const at::Tensor& disparity) {
  const int64_t N = feature.size(0), C = feature.size(1), H = feature.size(2),
                W = feature.size(3);
  const std::vector<double> f = to_doubles(feature);
  at::Tensor d_t = disparity.contiguous();
  const T* d = d_t.const_data_ptr<T>();
  std::vector<double> out(N * C * H * W, 0.0), valid(N * H * W, 0.0);
  for (int64_t n = 0; n < N; ++n)
    for (int64_t y = 0; y < H; ++y)
      for (int64_t x = 0; x < W; ++x) {
        const WarpSample<T> s = warp_sample<T>(x, d[(n * H + y) * W + x], W);
        valid[(n * H + y) * W + x] = s.valid ? 1.0 : 0.0;
        if (!s.valid) continue;
        for (int64_t ch = 0; ch < C; ++ch) {
          const int64_t row = ((n * C + ch) * H + y) * W;
          out[row + x] = (1.0 - s.a) * f[row + s.left] + s.a * f[row + s.right];
        }
      }
  return {from_doubles(out, {N, C, H, W}), from_doubles(valid, {N, 1, H, W})};
}

inline std::pair<at::Tensor, at::Tensor> naive_warp(const at::Tensor& feature,
                                                    const at::Tensor& disparity) {
  return feature.scalar_type() == at::kFloat ? naive_warp_impl<float>(feature, disparity)
                                             : naive_warp_impl<double>(feature, disparity);
}

template <typename T>
std::pair<at::Tensor, at::Tensor> naive_warp_backward_impl(const at::Tensor& grad_t,
                                                           const at::Tensor& feature,
                                                           const at::Tensor& disparity) {
  const int64_t N = feature.size(0), C = feature.size(1), H = feature.size(2),
                W = feature.size(3);
  const std::vector<double> f = to_doubles(feature), g = to_doubles(grad_t);
  at::Tensor d_t = disparity.contiguous();
  const T* d = d_t.const_data_ptr<T>();
  std::vector<double> gf(N * C * H * W, 0.0), gd(N * H * W, 0.0);
  for (int64_t n = 0; n < N; ++n)
    for (int64_t y = 0; y < H; ++y)
      for (int64_t x = 0; x < W; ++x) {
        const WarpSample<T> s = warp_sample<T>(x, d[(n * H + y) * W + x], W);
        if (!s.valid) continue;
        for (int64_t ch = 0; ch < C; ++ch) {
          const int64_t row = ((n * C + ch) * H + y) * W;
          const double go = g[row + x];
          gf[row + s.left] += (1.0 - s.a) * go;
          gf[row + s.right] += s.a * go;
          gd[(n * H + y) * W + x] -= go * (f[row + s.right] - f[row + s.left]);
        }
      }
  return {from_doubles(gf, {N, C, H, W}), from_doubles(gd, {N, 1, H, W})};
}

inline std::pair<at::Tensor, at::Tensor> naive_warp_backward(const at::Tensor& grad,
                                                             const at::Tensor& feature,
                                                             const at::Tensor& disparity) {
  return feature.scalar_type() == at::kFloat
             ? naive_warp_backward_impl<float>(grad, feature, disparity)
             : naive_warp_backward_impl<double>(grad, feature, disparity);
}

// ---------------------------------------------------------------------------
// Tensor comparisons

inline std::string shape_str(const at::Tensor& t) {
  std::ostringstream os;
  os << t.sizes();
  return os.str();
}

// |actual - expected| <= rtol * (|expected| + max|expected|) elementwise,
// i.e. relative to the element and to the tensor's scale (sums that cancel
// keep the absolute rounding error of their terms).
inline void expect_close(const at::Tensor& actual, const at::Tensor& expected, double rtol,
                         const std::string& what, const char* file, int line) {
  if (actual.sizes() != expected.sizes()) {
    record_failure(file, line,
                   what + ": shape " + shape_str(actual) + " != expected " +
                       shape_str(expected));
    return;
  }
  const std::vector<double> a = to_doubles(actual), e = to_doubles(expected);
  double scale = 0.0;
  for (double v : e) scale = std::max(scale, std::fabs(v));
  int64_t bad = 0, worst = -1;
  double worst_excess = 0.0;
  for (size_t i = 0; i < a.size(); ++i) {
    const double tol = rtol * (std::fabs(e[i]) + scale);
    const double err = std::fabs(a[i] - e[i]);
    if (!(err <= tol)) {  // also catches NaN
      ++bad;
      const double excess = std::isnan(err) ? INFINITY : err - tol;
      if (worst < 0 || excess > worst_excess) {
        worst = static_cast<int64_t>(i);
        worst_excess = excess;
      }
    }
  }
  if (bad == 0) {
    record_pass();
    return;
  }
  std::ostringstream os;
  os.precision(10);
  os << what << ": " << bad << " of " << a.size() << " elements differ (rtol " << rtol
     << ", scale " << scale << "); worst at flat index " << worst << ": got " << a[worst]
     << ", expected " << e[worst];
  record_failure(file, line, os.str());
}

// Same dtype, same shape and the same bits in every element.
inline void expect_identical(const at::Tensor& actual, const at::Tensor& expected,
                             const std::string& what, const char* file, int line) {
  if (actual.scalar_type() != expected.scalar_type() || actual.sizes() != expected.sizes()) {
    record_failure(file, line,
                   what + ": dtype/shape " + std::string(c10::toString(actual.scalar_type())) +
                       shape_str(actual) + " != " +
                       std::string(c10::toString(expected.scalar_type())) +
                       shape_str(expected));
    return;
  }
  const at::Tensor a = actual.contiguous(), e = expected.contiguous();
  const size_t bytes = a.numel() * a.element_size();
  if (std::memcmp(a.const_data_ptr(), e.const_data_ptr(), bytes) == 0) {
    record_pass();
    return;
  }
  const at::Tensor diff = (a.to(at::kDouble) - e.to(at::kDouble)).abs();
  std::ostringstream os;
  os.precision(10);
  os << what << ": not bit-identical; max |difference| " << diff.max().item<double>()
     << ", " << (a != e).sum().item<int64_t>() << " of " << a.numel() << " elements differ";
  record_failure(file, line, os.str());
}

#define EXPECT_CLOSE(actual, expected, rtol, what) \
  ::msfnet_test::expect_close((actual), (expected), (rtol), (what), __FILE__, __LINE__)
#define EXPECT_IDENTICAL(actual, expected, what) \
  ::msfnet_test::expect_identical((actual), (expected), (what), __FILE__, __LINE__)

// Literal expected values: a tensor of `dtype` with the given sizes.
inline at::Tensor literal(std::vector<double> values, at::IntArrayRef sizes,
                          at::ScalarType dtype = at::kDouble) {
  return from_doubles(values, sizes).to(dtype);
}

// ---------------------------------------------------------------------------
// Instruction set and threads

inline const std::vector<std::string>& all_isas() {
  static const std::vector<std::string> isas{"generic", "avx2", "avx512"};
  return isas;
}

inline bool cpu_supports_isa(const std::string& isa) {
  if (isa == "generic") return true;
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  if (isa == "avx2") return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  if (isa == "avx512") {
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq") &&
           __builtin_cpu_supports("avx512vl");
  }
#endif
  return false;
}

// The kernel set the library should pick under MSFNET_CAFFE_CPU_ISA=`cap`.
inline std::string expected_isa(const std::string& cap) {
  if (cap == "avx512" && cpu_supports_isa("avx512")) return "avx512";
  if ((cap == "avx512" || cap == "avx2") && cpu_supports_isa("avx2")) return "avx2";
  return "generic";
}

// The distinct kernel sets this CPU can run (each capped request that
// selects a different set).
inline std::vector<std::string> available_isas() {
  std::vector<std::string> out;
  for (const std::string& isa : all_isas()) {
    if (cpu_supports_isa(isa)) out.push_back(isa);
  }
  return out;
}

// Sets MSFNET_CAFFE_CPU_ISA for its lifetime (the library reads it on every
// call) and restores the previous state afterwards.
class IsaScope {
 public:
  explicit IsaScope(const std::string& isa) {
    if (const char* old = std::getenv("MSFNET_CAFFE_CPU_ISA")) {
      had_old_ = true;
      old_ = old;
    }
    if (isa.empty()) {
      unsetenv("MSFNET_CAFFE_CPU_ISA");
    } else {
      setenv("MSFNET_CAFFE_CPU_ISA", isa.c_str(), 1);
    }
  }
  ~IsaScope() {
    if (had_old_) {
      setenv("MSFNET_CAFFE_CPU_ISA", old_.c_str(), 1);
    } else {
      unsetenv("MSFNET_CAFFE_CPU_ISA");
    }
  }
  IsaScope(const IsaScope&) = delete;
  IsaScope& operator=(const IsaScope&) = delete;

 private:
  bool had_old_ = false;
  std::string old_;
};

class ThreadsScope {
 public:
  explicit ThreadsScope(int n) : old_(at::get_num_threads()) { at::set_num_threads(n); }
  ~ThreadsScope() { at::set_num_threads(old_); }
  ThreadsScope(const ThreadsScope&) = delete;
  ThreadsScope& operator=(const ThreadsScope&) = delete;

 private:
  int old_;
};

inline const char* dtype_name(at::ScalarType t) { return t == at::kFloat ? "float32" : "float64"; }

// ---------------------------------------------------------------------------
// Layout variants holding the same values as a contiguous (N, C, H, W) t.

struct Variant {
  std::string name;
  at::Tensor tensor;
};

inline std::vector<Variant> layout_variants(const at::Tensor& t) {
  std::vector<Variant> v;
  v.push_back({"contiguous", t.contiguous()});
  v.push_back({"channels_last", t.contiguous(at::MemoryFormat::ChannelsLast)});
  // Transposed: stored as (N, C, W, H), viewed as (N, C, H, W).
  v.push_back({"transposed_hw", t.transpose(2, 3).contiguous().transpose(2, 3)});
  // Batch and channel swapped in memory.
  v.push_back({"permuted_nc", t.permute({1, 0, 2, 3}).contiguous().permute({1, 0, 2, 3})});
  // Every other column of a twice-as-wide tensor, at a storage offset.
  {
    at::Tensor big = at::full({t.size(0), t.size(1), t.size(2) + 1, 2 * t.size(3) + 1},
                              std::nan(""), t.options());
    at::Tensor view = big.narrow(2, 1, t.size(2)).slice(3, 1, 2 * t.size(3) + 1, 2);
    view.copy_(t);
    v.push_back({"strided_w", view});
  }
  // A channel slice of a larger tensor (row-contiguous, gaps between channels).
  {
    at::Tensor big = at::full({t.size(0), t.size(1) + 2, t.size(2), t.size(3)}, std::nan(""),
                              t.options());
    at::Tensor view = big.narrow(1, 1, t.size(1));
    view.copy_(t);
    v.push_back({"channel_slice", view});
  }
  return v;
}

}  // namespace msfnet_test
