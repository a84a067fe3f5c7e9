// Few-output 2-D convolution kernels, compiled once per instruction set by
// cpu_kernels_<isa>.cpp after kernel_support_impl.h (see there for the rules
// this code follows).
//
// Method. Rows are copied into zero-filled buffers in padded coordinates, so
// the inner loops need no bounds checks and run over whole vectors along x.
// Forward, per output row: for each input channel, its kernel_h input rows
// are copied once and every (ky, kx) tap of every output channel adds
// w * row[x + kx dilation_w] into the row's accumulators. Backward, per input
// channel (so no two threads write the same gradient): every input row is
// copied once; with each output row oy = iy + pad_h - ky dilation_h that it
// meets, it gives the weight gradient's dot products (summed in double per
// row, so the long sums over N x H x W stay accurate) and the input gradient
// row, sum over (co, ky, kx) of w * grad_row[x + pad_w - kx dilation_w].

#ifndef MSFNET_CAFFE_KERNEL_SUPPORT_IMPL
#error "include kernel_support_impl.h first"
#endif

namespace msfnet_caffe {
namespace MSFNET_CAFFE_ISA_NAMESPACE {
namespace {

template <typename T>
inline double lane_sum(typename VectorOf<T>::type v) {
  constexpr int lanes = kVectorBytes / sizeof(T);
  double sum = 0;
  for (int i = 0; i < lanes; ++i) sum += static_cast<double>(v[i]);
  return sum;
}

// acc[x] += sum over kx of w[kx] * row[x + kx * dilation] for x < count (a
// multiple of the vector width); KW > 0 fixes kernel_w at compile time.
template <int KW, typename T>
inline void add_taps(T* __restrict__ acc, const T* __restrict__ row, const T* __restrict__ w,
                     int64_t kernel_w, int64_t dilation, int64_t count) {
  typedef typename VectorOf<T>::type V;
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  const int64_t taps = KW > 0 ? KW : kernel_w;
  for (int64_t x = 0; x < count; x += lanes) {
    V s = load<V>(acc + x);
    for (int64_t kx = 0; kx < taps; ++kx) s += w[kx] * load<V>(row + x + kx * dilation);
    store(acc + x, s);
  }
}

template <typename T>
inline void add_taps_any(T* acc, const T* row, const T* w, int64_t kernel_w, int64_t dilation,
                         int64_t count) {
  switch (kernel_w) {
    case 1: add_taps<1>(acc, row, w, kernel_w, dilation, count); break;
    case 3: add_taps<3>(acc, row, w, kernel_w, dilation, count); break;
    case 5: add_taps<5>(acc, row, w, kernel_w, dilation, count); break;
    default: add_taps<0>(acc, row, w, kernel_w, dilation, count); break;
  }
}

// dots[kx] += sum over x < count of grad[x] * row[x + kx * dilation], in
// double once the row's vector partial sums are formed.
template <int KW, typename T>
inline void add_dots(double* dots, const T* __restrict__ grad, const T* __restrict__ row,
                     int64_t kernel_w, int64_t dilation, int64_t count) {
  typedef typename VectorOf<T>::type V;
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  if constexpr (KW > 0) {
    V s[KW] = {};
    for (int64_t x = 0; x < count; x += lanes) {
      const V g = load<V>(grad + x);
#pragma GCC unroll 8
      for (int kx = 0; kx < KW; ++kx) s[kx] += g * load<V>(row + x + kx * dilation);
    }
    for (int kx = 0; kx < KW; ++kx) dots[kx] += lane_sum<T>(s[kx]);
  } else {
    for (int64_t kx = 0; kx < kernel_w; ++kx) {
      V s0 = {}, s1 = {};
      int64_t x = 0;
      for (; x + 2 * lanes <= count; x += 2 * lanes) {
        s0 += load<V>(grad + x) * load<V>(row + x + kx * dilation);
        s1 += load<V>(grad + x + lanes) * load<V>(row + x + lanes + kx * dilation);
      }
      for (; x < count; x += lanes) s0 += load<V>(grad + x) * load<V>(row + x + kx * dilation);
      dots[kx] += lane_sum<T>(s0) + lane_sum<T>(s1);
    }
  }
}

template <typename T>
inline void add_dots_any(double* dots, const T* grad, const T* row, int64_t kernel_w,
                         int64_t dilation, int64_t count) {
  switch (kernel_w) {
    case 1: add_dots<1>(dots, grad, row, kernel_w, dilation, count); break;
    case 3: add_dots<3>(dots, grad, row, kernel_w, dilation, count); break;
    case 5: add_dots<5>(dots, grad, row, kernel_w, dilation, count); break;
    default: add_dots<0>(dots, grad, row, kernel_w, dilation, count); break;
  }
}

// Length of a padded input row: reads reach x + (kernel_w - 1) dilation_w for
// x below out_width rounded up to whole vectors; the data sit at [pad_w,
// pad_w + width), which ends at out_width + extent - pad_w, inside it.
template <typename T>
int64_t padded_input_length(const FewOutputConvGeometry& g) {
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  return round_up(g.out_width, lanes) + (g.kernel_w - 1) * g.dilation_w + lanes;
}

template <typename T>
void copy_row(T* dst, const T* src, int64_t count) {
  if (count > 0) __builtin_memcpy(dst, src, count * sizeof(T));
}

template <typename T>
void conv_forward_rows(const FewOutputConvGeometry& g, const T* input, Strides4 is,
                       const T* weight, const T* bias, T* out, int64_t row_begin,
                       int64_t row_end) {
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  const int64_t span = round_up(g.out_width, lanes);
  const int64_t row_length = padded_input_length<T>(g);
  const int64_t taps = g.kernel_h * g.kernel_w;
  Scratch<T> rows(g.kernel_h * row_length), acc(g.out_channels * span);
  Scratch<int64_t> used(g.kernel_h);
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t n = row / g.out_height, oy = row % g.out_height;
    for (int64_t co = 0; co < g.out_channels; ++co) {
      const T start = bias != nullptr ? bias[co] : T(0);
      for (int64_t x = 0; x < span; ++x) acc.data[co * span + x] = start;
    }
    for (int64_t c = 0; c < g.in_channels; ++c) {
      int64_t count = 0;
      for (int64_t ky = 0; ky < g.kernel_h; ++ky) {
        const int64_t iy = oy - g.pad_h + ky * g.dilation_h;
        if (iy < 0 || iy >= g.height) continue;
        copy_row(rows.data + ky * row_length + g.pad_w, input + n * is.n + c * is.c + iy * is.h,
                 g.width);
        used.data[count++] = ky;
      }
      for (int64_t co = 0; co < g.out_channels; ++co) {
        const T* w = weight + (co * g.in_channels + c) * taps;
        for (int64_t k = 0; k < count; ++k) {
          const int64_t ky = used.data[k];
          add_taps_any(acc.data + co * span, rows.data + ky * row_length, w + ky * g.kernel_w,
                       g.kernel_w, g.dilation_w, span);
        }
      }
    }
    for (int64_t co = 0; co < g.out_channels; ++co) {
      copy_row(out + ((n * g.out_channels + co) * g.out_height + oy) * g.out_width,
               acc.data + co * span, g.out_width);
    }
  }
}

template <typename T>
void conv_backward_channels(const FewOutputConvGeometry& g, const T* grad_padded,
                            int64_t padded_row_length, int64_t left_margin, const T* input,
                            Strides4 is, const T* weight, T* grad_input, T* grad_weight,
                            int64_t channel_begin, int64_t channel_end) {
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  const int64_t out_span = round_up(g.out_width, lanes);
  const int64_t in_span = round_up(g.width, lanes);
  const int64_t row_length = padded_input_length<T>(g);
  const int64_t taps = g.kernel_h * g.kernel_w;
  Scratch<T> row(row_length), grad_row(in_span);
  Scratch<T> flipped(g.kernel_w);
  Scratch<double> dots(g.out_channels * taps);
  for (int64_t c = channel_begin; c < channel_end; ++c) {
    for (int64_t k = 0; k < g.out_channels * taps; ++k) dots.data[k] = 0;
    for (int64_t n = 0; n < g.batch; ++n) {
      for (int64_t iy = 0; iy < g.height; ++iy) {
        copy_row(row.data + g.pad_w, input + n * is.n + c * is.c + iy * is.h, g.width);
        for (int64_t x = 0; x < in_span; ++x) grad_row.data[x] = T(0);
        for (int64_t ky = 0; ky < g.kernel_h; ++ky) {
          const int64_t oy = iy + g.pad_h - ky * g.dilation_h;
          if (oy < 0 || oy >= g.out_height) continue;
          for (int64_t co = 0; co < g.out_channels; ++co) {
            const T* grad = grad_padded + ((n * g.out_channels + co) * g.out_height + oy) *
                                              padded_row_length;
            const T* w = weight + (co * g.in_channels + c) * taps + ky * g.kernel_w;
            add_dots_any(dots.data + (co * g.kernel_h + ky) * g.kernel_w, grad + left_margin,
                         row.data, g.kernel_w, g.dilation_w, out_span);
            // grad_input[x] += w[kx] * grad[x + pad_w - kx dilation_w]: the
            // taps of add_taps read forward, so walk kx backwards from the
            // leftmost read, grad + left_margin + pad_w - (kernel_w - 1) d.
            for (int64_t kx = 0; kx < g.kernel_w; ++kx) flipped.data[kx] = w[g.kernel_w - 1 - kx];
            add_taps_any(grad_row.data,
                         grad + left_margin + g.pad_w - (g.kernel_w - 1) * g.dilation_w,
                         flipped.data, g.kernel_w, g.dilation_w, in_span);
          }
        }
        copy_row(grad_input + ((n * g.in_channels + c) * g.height + iy) * g.width, grad_row.data,
                 g.width);
      }
    }
    for (int64_t co = 0; co < g.out_channels; ++co) {
      for (int64_t k = 0; k < taps; ++k) {
        grad_weight[(co * g.in_channels + c) * taps + k] = static_cast<T>(dots.data[co * taps + k]);
      }
    }
  }
}

}  // namespace

const FewOutputConvKernelSet& few_output_conv_kernel_set() {
  static const FewOutputConvKernelSet set = {
      {&conv_forward_rows<float>, &conv_backward_channels<float>},
      {&conv_forward_rows<double>, &conv_backward_channels<double>},
  };
  return set;
}

}  // namespace MSFNET_CAFFE_ISA_NAMESPACE
}  // namespace msfnet_caffe
