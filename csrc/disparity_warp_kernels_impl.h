// Disparity warp row kernels, compiled once per instruction set by
// cpu_kernels_<isa>.cpp after kernel_support_impl.h. The sampling positions
// of a row are computed once (32-bit column indices, weights 1 - a and a,
// validity as 1/0) and shared by every channel; the per-channel loops are
// then simple enough for the compiler to vectorise with gathers where the
// ISA has them. The feature gradient is a scatter and stays scalar.

#ifndef MSFNET_CAFFE_KERNEL_SUPPORT_IMPL
#error "include kernel_support_impl.h first"
#endif

namespace msfnet_caffe {
namespace MSFNET_CAFFE_ISA_NAMESPACE {
namespace {

inline float floor_of(float v) { return __builtin_floorf(v); }
inline double floor_of(double v) { return __builtin_floor(v); }

// x2 = x - d; valid iff 0 <= x2 < W (NaN fails both comparisons);
// L = floor(x2), R = min(L + 1, W - 1), a = x2 - L. Invalid positions get
// L = R = 0 and zero weights.
template <typename T>
void row_samples(const T* disparity, int64_t stride, int64_t width, int32_t* left,
                 int32_t* right, T* weight_left, T* weight_right, T* valid) {
  for (int64_t x = 0; x < width; ++x) {
    const T x2 = static_cast<T>(x) - disparity[x * stride];
    const bool inside = x2 >= T(0) && x2 < static_cast<T>(width);
    const T l = inside ? floor_of(x2) : T(0);
    const T a = inside ? x2 - l : T(0);
    const int32_t li = static_cast<int32_t>(l);
    left[x] = li;
    right[x] = li + 1 < width ? li + 1 : static_cast<int32_t>(width - 1);
    weight_left[x] = inside ? T(1) - a : T(0);
    weight_right[x] = a;
    valid[x] = inside ? T(1) : T(0);
  }
}

// One channel of a row. The pointers are restrict parameters (GCC ignores
// restrict on local variables) so the loop vectorises, with gathers on AVX2
// and AVX-512.
template <typename T>
inline void warp_channel_row(const T* __restrict__ f, const int32_t* __restrict__ l,
                             const int32_t* __restrict__ r, const T* __restrict__ wl,
                             const T* __restrict__ wr, const T* __restrict__ v,
                             int64_t width, T* __restrict__ o) {
  for (int64_t x = 0; x < width; ++x) {
    const T sampled = wl[x] * f[l[x]] + wr[x] * f[r[x]];
    o[x] = v[x] != T(0) ? sampled : T(0);
  }
}

// d out / d d = -(F[R] - F[L]), summed over channels into gd.
template <typename T>
inline void warp_disparity_grad_row(const T* __restrict__ go, const T* __restrict__ f,
                                    const int32_t* __restrict__ l,
                                    const int32_t* __restrict__ r,
                                    const T* __restrict__ v, int64_t width,
                                    T* __restrict__ gd) {
  for (int64_t x = 0; x < width; ++x) {
    const T slope_term = go[x] * (f[l[x]] - f[r[x]]);
    gd[x] += v[x] != T(0) ? slope_term : T(0);
  }
}

template <typename T>
void warp_forward_rows(const DisparityWarpGeometry& g, const T* feature, Strides4 fs,
                       const T* disparity, Strides4 ds, T* out, T* valid,
                       int64_t row_begin, int64_t row_end) {
  const int64_t W = g.width;
  Scratch<int32_t> left(W), right(W);
  Scratch<T> weight_left(W), weight_right(W);
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t n = row / g.height, y = row % g.height;
    T* valid_row = valid + row * W;
    row_samples(disparity + n * ds.n + y * ds.h, ds.w, W, left.data, right.data,
                weight_left.data, weight_right.data, valid_row);
    // Written directly: streaming the rows out through a cached copy was
    // slower here (the gathers, not the output, bound this loop).
    for (int64_t c = 0; c < g.channels; ++c) {
      warp_channel_row(feature + n * fs.n + c * fs.c + y * fs.h, left.data, right.data,
                       weight_left.data, weight_right.data, valid_row, W,
                       out + ((n * g.channels + c) * g.height + y) * W);
    }
  }
}

// Channels scattered together: the positions and weights of x are loaded
// once for all of them.
constexpr int kWarpChannelGroup = 4;

// Feature gradient of `count` (<= kWarpChannelGroup) channels of one row:
// (1 - a) g goes to L and a g to R. The two go to separate scratch rows: with
// a smooth disparity R of x is L of x + 1, and adding both into one row
// would chain every update through the previous store. Invalid positions
// have zero weights and L = R = 0; the select keeps a NaN or inf gradient
// there from reaching column 0.
template <typename T>
void warp_feature_grad_rows(const T* const* go, int count, const int32_t* l,
                            const int32_t* r, const T* wl, const T* wr, const T* v,
                            int64_t width, T* left_parts, T* right_parts, T* const* gf) {
  for (int64_t k = 0; k < count * width; ++k) left_parts[k] = right_parts[k] = T(0);
  if (count == kWarpChannelGroup) {
    for (int64_t x = 0; x < width; ++x) {
      const bool inside = v[x] != T(0);
      const int32_t lx = l[x], rx = r[x];
      const T a = wl[x], b = wr[x];
#pragma GCC unroll 4
      for (int k = 0; k < kWarpChannelGroup; ++k) {
        const T gv = inside ? go[k][x] : T(0);
        left_parts[k * width + lx] += a * gv;
        right_parts[k * width + rx] += b * gv;
      }
    }
  } else {
    for (int k = 0; k < count; ++k) {
      for (int64_t x = 0; x < width; ++x) {
        const T gv = v[x] != T(0) ? go[k][x] : T(0);
        left_parts[k * width + l[x]] += wl[x] * gv;
        right_parts[k * width + r[x]] += wr[x] * gv;
      }
    }
  }
  for (int k = 0; k < count; ++k) {
    write_sum_row(gf[k], left_parts + k * width, right_parts + k * width, width);
  }
}

template <typename T>
void warp_backward_rows(const DisparityWarpGeometry& g, const T* grad, Strides4 gs,
                        const T* feature, Strides4 fs, const T* disparity, Strides4 ds,
                        T* grad_feature, T* grad_disparity, int64_t row_begin,
                        int64_t row_end) {
  const int64_t W = g.width;
  Scratch<int32_t> left(W), right(W);
  Scratch<T> weight_left(W), weight_right(W), valid(W);
  Scratch<T> left_parts(kWarpChannelGroup * W), right_parts(kWarpChannelGroup * W);
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t n = row / g.height, y = row % g.height;
    row_samples(disparity + n * ds.n + y * ds.h, ds.w, W, left.data, right.data,
                weight_left.data, weight_right.data, valid.data);
    T* gd = grad_disparity + row * W;
    for (int64_t x = 0; x < W; ++x) gd[x] = T(0);
    for (int64_t c0 = 0; c0 < g.channels; c0 += kWarpChannelGroup) {
      const int count = static_cast<int>(min_i64(kWarpChannelGroup, g.channels - c0));
      const T* go[kWarpChannelGroup];
      T* gf[kWarpChannelGroup];
      for (int k = 0; k < count; ++k) {
        const int64_t c = c0 + k;
        go[k] = grad + n * gs.n + c * gs.c + y * gs.h;
        gf[k] = grad_feature + ((n * g.channels + c) * g.height + y) * W;
        warp_disparity_grad_row(go[k], feature + n * fs.n + c * fs.c + y * fs.h, left.data,
                                right.data, valid.data, W, gd);
      }
      warp_feature_grad_rows(go, count, left.data, right.data, weight_left.data,
                             weight_right.data, valid.data, W, left_parts.data,
                             right_parts.data, gf);
    }
  }
  streaming_fence();
}

}  // namespace

const DisparityWarpKernelSet& disparity_warp_kernel_set() {
  static const DisparityWarpKernelSet set = {
      {&warp_forward_rows<float>, &warp_backward_rows<float>},
      {&warp_forward_rows<double>, &warp_backward_rows<double>},
  };
  return set;
}

}  // namespace MSFNET_CAFFE_ISA_NAMESPACE
}  // namespace msfnet_caffe
