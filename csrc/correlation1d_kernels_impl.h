// Correlation1D row kernels, written once with GCC/Clang vector extensions
// and compiled once per instruction set by cpu_kernels_<isa>.cpp, after
// kernel_support_impl.h (see there for the rules this code follows).
//
// Method. A row of f1 and of f2 is copied into a zero-filled buffer in
// padded coordinates with a margin on both sides, so every displacement reads
// inside the buffer and outside reads see zeros (no bounds checks in the
// inner loops). Per displacement c the kernel forms the product row
//   prod_c[x] = sum_ch f1p[ch, x] * f2p[ch, x + d_c]   (|f1p - f2p| for SUBTRACT)
// over the padded span read by the output row, vectorised along x, with a
// register tile of displacements that shares each f1 load. The k x k box sum
// and the stride s1 are applied to prod afterwards. The backward pass does
// the transpose: the (box-expanded) output gradient G_c of an input row gives
//   grad_f1p[ch, x]  = sum_c G_c[x]       * f2p[ch, x + d_c]
//   grad_f2p[ch, x2] = sum_c G_c[x2 - d_c] * f1p[ch, x2 - d_c]
// and is parallel over input rows, so no two threads write the same row.

#ifndef MSFNET_CAFFE_KERNEL_SUPPORT_IMPL
#error "include kernel_support_impl.h first"
#endif

namespace msfnet_caffe {
namespace MSFNET_CAFFE_ISA_NAMESPACE {
namespace {

// Register tile sizes: displacements per forward tile, channels per backward
// tile. Eight accumulators plus the shared operand fit every ISA's register
// file (16 registers for AVX2, 32 for AVX-512).
constexpr int kTile = 8;

// Placement of padded rows in the scratch buffers (all in elements).
template <typename T>
struct RowLayout {
  static constexpr int64_t kLanes = kVectorBytes / sizeof(T);
  explicit RowLayout(const Correlation1dGeometry& g)
      : left(g.max_displacement + g.stride_2 + kLanes),
        stride(left + g.padded_width + g.max_displacement +
               (kTile + 1) * g.stride_2 + 2 * kLanes),
        first_x(g.max_displacement),
        span(g.span),
        span_rounded(round_up(g.span, kLanes)),
        // Padded x range of f2 that receives gradient from the span.
        f2_first_x(g.max_displacement + g.min_displacement()),
        f2_span_rounded(round_up(
            g.span + g.max_displacement_used() - g.min_displacement(), kLanes)) {}
  int64_t left;    // buffer index of padded x = 0
  int64_t stride;  // elements per channel row in a buffer
  int64_t first_x, span, span_rounded;
  int64_t f2_first_x, f2_span_rounded;
};

// Copies row `src` (C values of stride sc, W values of stride sw) into the
// padded buffer. Only the data region is written, so padding and margins keep
// the zeros they were allocated with.
template <typename T>
void fill_padded_rows(const Correlation1dGeometry& g, const RowLayout<T>& layout,
                      const T* src, int64_t sc, int64_t sw, T* dst) {
  for (int64_t ch = 0; ch < g.channels; ++ch) {
    const T* s = src + ch * sc;
    T* d = dst + ch * layout.stride + layout.left + g.pad;
    if (sw == 1) {
      __builtin_memcpy(d, s, sizeof(T) * g.width);
    } else {
      for (int64_t x = 0; x < g.width; ++x) d[x] = s[x * sw];
    }
  }
}

// prod[c][i .. i + lanes) for displacements c in [c0, c0 + TileSize),
// summing channels [ch0, ch1); accumulates into prod unless `first`.
template <typename T, int TileSize, bool Subtract>
inline void product_tile(const Correlation1dGeometry& g, const RowLayout<T>& layout,
                         const T* f1_rows, const T* f2_rows, int64_t c0, int64_t ch0,
                         int64_t ch1, bool first, int64_t i, T* prod) {
  typedef typename VectorOf<T>::type V;
  const int64_t s2 = g.stride_2;
  const int64_t ld = layout.stride;
  V acc[TileSize];
#pragma GCC unroll 16
  for (int t = 0; t < TileSize; ++t) {
    acc[t] = first ? V{} : load<V>(prod + (c0 + t) * layout.span_rounded + i);
  }
  const int64_t x = layout.left + layout.first_x + i;
  const T* a = f1_rows + ch0 * ld + x;
  const T* b = f2_rows + ch0 * ld + x + g.displacement(c0);
  for (int64_t ch = ch0; ch < ch1; ++ch, a += ld, b += ld) {
    const V va = load<V>(a);
#pragma GCC unroll 16
    for (int t = 0; t < TileSize; ++t) {
      const V vb = load<V>(b + t * s2);
      if (Subtract) {
        acc[t] += vector_abs(va - vb);
      } else {
        acc[t] += va * vb;
      }
    }
  }
#pragma GCC unroll 16
  for (int t = 0; t < TileSize; ++t) {
    store(prod + (c0 + t) * layout.span_rounded + i, acc[t]);
  }
}

template <typename T, bool Subtract>
void row_products(const Correlation1dGeometry& g, const RowLayout<T>& layout,
                  const T* f1_rows, const T* f2_rows, T* prod) {
  constexpr int64_t lanes = RowLayout<T>::kLanes;
  // Channel blocks, and all displacements of one x vector before the next,
  // keep the f1/f2 values being reused in the L1 cache.
  const int64_t block = 32;
  for (int64_t ch0 = 0; ch0 < g.channels; ch0 += block) {
    const int64_t ch1 = min_i64(ch0 + block, g.channels);
    const bool first = ch0 == 0;
    for (int64_t i = 0; i < layout.span_rounded; i += lanes) {
      int64_t c = 0;
      for (; c + kTile <= g.out_channels; c += kTile) {
        product_tile<T, kTile, Subtract>(g, layout, f1_rows, f2_rows, c, ch0, ch1,
                                         first, i, prod);
      }
      for (; c < g.out_channels; ++c) {
        product_tile<T, 1, Subtract>(g, layout, f1_rows, f2_rows, c, ch0, ch1,
                                     first, i, prod);
      }
    }
  }
}

// First and one-past-last span index i whose f2 read x + d_c lies inside the
// padded row [0, W + 2P). Outside it a SUBTRACT term contributes 0 (a read
// outside the padded buffer contributes nothing, as for MULTIPLY).
inline void inside_range(const Correlation1dGeometry& g, int64_t first_x,
                         int64_t span, int64_t c, int64_t* lo, int64_t* hi) {
  const int64_t d = g.displacement(c);
  int64_t l = -first_x - d;
  int64_t h = g.padded_width - first_x - d;
  *lo = l < 0 ? 0 : (l > span ? span : l);
  *hi = h < *lo ? *lo : (h > span ? span : h);
}

template <typename T>
void forward_rows(const Correlation1dGeometry& g, const T* f1, Strides4 f1s,
                  const T* f2, Strides4 f2s, T* out, int64_t row_begin,
                  int64_t row_end) {
  const RowLayout<T> layout(g);
  const bool subtract = g.correlation_type == kSubtract;
  Scratch<T> f1_rows(g.channels * layout.stride);
  Scratch<T> f2_rows(g.channels * layout.stride);
  Scratch<T> prod(g.out_channels * layout.span_rounded);
  const T scale = T(1) / T(g.kernel_size * g.kernel_size * g.channels);
  const int64_t plane = g.out_height * g.out_width;
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t n = row / g.out_height;
    const int64_t y = row % g.out_height;
    T* out_row = out + n * g.out_channels * plane + y * g.out_width;
    for (int64_t j = 0; j < g.kernel_size; ++j) {
      const int64_t r = y * g.stride_1 + j;
      fill_padded_rows(g, layout, f1 + n * f1s.n + r * f1s.h, f1s.c, f1s.w,
                       f1_rows.data);
      fill_padded_rows(g, layout, f2 + n * f2s.n + r * f2s.h, f2s.c, f2s.w,
                       f2_rows.data);
      if (subtract) {
        row_products<T, true>(g, layout, f1_rows.data, f2_rows.data, prod.data);
      } else {
        row_products<T, false>(g, layout, f1_rows.data, f2_rows.data, prod.data);
      }
      for (int64_t c = 0; c < g.out_channels; ++c) {
        T* p = prod.data + c * layout.span_rounded;
        if (subtract) {
          int64_t lo, hi;
          inside_range(g, layout.first_x, layout.span, c, &lo, &hi);
          for (int64_t i = 0; i < lo; ++i) p[i] = 0;
          for (int64_t i = hi; i < layout.span; ++i) p[i] = 0;
        }
        T* o = out_row + c * plane;
        if (g.kernel_size == 1 && g.stride_1 == 1) {
          // The common case (DispNetC, MSFNet): the product row is the output
          // row, streamed out scaled.
          write_scaled_row(o, p, g.out_width, scale, g.do_abs);
          continue;
        }
        for (int64_t x = 0; x < g.out_width; ++x) {
          const T* window = p + x * g.stride_1;
          T sum = j == 0 ? T(0) : o[x];
          for (int64_t i = 0; i < g.kernel_size; ++i) sum += window[i];
          o[x] = sum;
        }
      }
    }
    if (g.kernel_size == 1 && g.stride_1 == 1) continue;
    for (int64_t c = 0; c < g.out_channels; ++c) {
      T* o = out_row + c * plane;
      for (int64_t x = 0; x < g.out_width; ++x) {
        const T v = o[x] * scale;
        o[x] = g.do_abs ? scalar_abs(v) : v;
      }
    }
  }
  streaming_fence();
}

// grad_f1p over the span for channels [ch0, ch0 + TileSize).
template <typename T, int TileSize, bool Subtract>
void grad_f1_tile(const Correlation1dGeometry& g, const RowLayout<T>& layout,
                  const T* grad_rows, const T* f1_rows, const T* f2_rows,
                  int64_t ch0, T* grad_f1_rows) {
  typedef typename VectorOf<T>::type V;
  constexpr int64_t lanes = RowLayout<T>::kLanes;
  const int64_t ld = layout.stride;
  const int64_t x0 = layout.left + layout.first_x;
  for (int64_t i = 0; i < layout.span_rounded; i += lanes) {
    V acc[TileSize];
    V va[TileSize];
#pragma GCC unroll 16
    for (int t = 0; t < TileSize; ++t) {
      acc[t] = V{};
      if (Subtract) va[t] = load<V>(f1_rows + (ch0 + t) * ld + x0 + i);
    }
    for (int64_t c = 0; c < g.out_channels; ++c) {
      const V vg = load<V>(grad_rows + c * ld + x0 + i);
      const T* b = f2_rows + ch0 * ld + x0 + i + g.displacement(c);
#pragma GCC unroll 16
      for (int t = 0; t < TileSize; ++t) {
        const V vb = load<V>(b + t * ld);
        if (Subtract) {
          acc[t] += vg * vector_sign(va[t] - vb);
        } else {
          acc[t] += vg * vb;
        }
      }
    }
#pragma GCC unroll 16
    for (int t = 0; t < TileSize; ++t) {
      store(grad_f1_rows + (ch0 + t) * ld + x0 + i, acc[t]);
    }
  }
}

// grad_f2p over the f2 span for channels [ch0, ch0 + TileSize).
template <typename T, int TileSize, bool Subtract>
void grad_f2_tile(const Correlation1dGeometry& g, const RowLayout<T>& layout,
                  const T* grad_rows, const T* f1_rows, const T* f2_rows,
                  int64_t ch0, T* grad_f2_rows) {
  typedef typename VectorOf<T>::type V;
  constexpr int64_t lanes = RowLayout<T>::kLanes;
  const int64_t ld = layout.stride;
  const int64_t x0 = layout.left + layout.f2_first_x;
  for (int64_t i = 0; i < layout.f2_span_rounded; i += lanes) {
    V acc[TileSize];
    V vb[TileSize];
#pragma GCC unroll 16
    for (int t = 0; t < TileSize; ++t) {
      acc[t] = V{};
      if (Subtract) vb[t] = load<V>(f2_rows + (ch0 + t) * ld + x0 + i);
    }
    // Only displacements whose G_c window [x2 - d_c, x2 - d_c + lanes)
    // meets the span, where G is nonzero: skips the empty corners of the band.
    const int64_t x2 = layout.f2_first_x + i;
    const int64_t d_low = x2 - layout.first_x - layout.span + 1;
    const int64_t d_high = x2 + lanes - 1 - layout.first_x;
    const int64_t c_begin = max_i64(0, ceil_div(d_low, g.stride_2) - g.shift);
    const int64_t c_end = min_i64(g.out_channels, floor_div(d_high, g.stride_2) - g.shift + 1);
    for (int64_t c = c_begin; c < c_end; ++c) {
      const int64_t back = x0 + i - g.displacement(c);
      const V vg = load<V>(grad_rows + c * ld + back);
      const T* a = f1_rows + ch0 * ld + back;
#pragma GCC unroll 16
      for (int t = 0; t < TileSize; ++t) {
        const V va = load<V>(a + t * ld);
        if (Subtract) {
          acc[t] -= vg * vector_sign(va - vb[t]);
        } else {
          acc[t] += vg * va;
        }
      }
    }
#pragma GCC unroll 16
    for (int t = 0; t < TileSize; ++t) {
      store(grad_f2_rows + (ch0 + t) * ld + x0 + i, acc[t]);
    }
  }
}

template <typename T, bool Subtract>
void row_gradients(const Correlation1dGeometry& g, const RowLayout<T>& layout,
                   const T* grad_rows, const T* f1_rows, const T* f2_rows,
                   T* grad_f1_rows, T* grad_f2_rows) {
  int64_t ch = 0;
  for (; ch + kTile <= g.channels; ch += kTile) {
    grad_f1_tile<T, kTile, Subtract>(g, layout, grad_rows, f1_rows, f2_rows, ch,
                                     grad_f1_rows);
    grad_f2_tile<T, kTile, Subtract>(g, layout, grad_rows, f1_rows, f2_rows, ch,
                                     grad_f2_rows);
  }
  for (; ch < g.channels; ++ch) {
    grad_f1_tile<T, 1, Subtract>(g, layout, grad_rows, f1_rows, f2_rows, ch,
                                 grad_f1_rows);
    grad_f2_tile<T, 1, Subtract>(g, layout, grad_rows, f1_rows, f2_rows, ch,
                                 grad_f2_rows);
  }
}

template <typename T>
void backward_rows(const Correlation1dGeometry& g, const T* grad, Strides4 gs,
                   const T* f1, Strides4 f1s, const T* f2, Strides4 f2s,
                   T* grad_f1, T* grad_f2, int64_t row_begin, int64_t row_end) {
  const RowLayout<T> layout(g);
  const bool subtract = g.correlation_type == kSubtract;
  const int64_t ld = layout.stride;
  Scratch<T> f1_rows(g.channels * ld);
  Scratch<T> f2_rows(g.channels * ld);
  Scratch<T> grad_f1_rows(g.channels * ld);
  Scratch<T> grad_f2_rows(g.channels * ld);
  Scratch<T> grad_rows(g.out_channels * ld);
  const T scale = T(1) / T(g.kernel_size * g.kernel_size * g.channels);
  const int64_t plane = g.height * g.width;
  for (int64_t row = row_begin; row < row_end; ++row) {
    const int64_t n = row / g.height;
    const int64_t r = row % g.height;
    // G_c: the gradient of the output rows that read input row r, spread
    // back over the padded x of their k x k windows. Only the span is ever
    // written, so only the span needs clearing.
    const bool direct = g.kernel_size == 1 && g.stride_1 == 1 && gs.w == 1;
    if (!direct) {
      for (int64_t c = 0; c < g.out_channels; ++c) {
        T* gc = grad_rows.data + c * ld + layout.left + layout.first_x;
        for (int64_t i = 0; i < layout.span; ++i) gc[i] = 0;
      }
    }
    bool touched = false;
    for (int64_t j = 0; j < g.kernel_size; ++j) {
      const int64_t top = r - j;
      if (top < 0 || top % g.stride_1 != 0) continue;
      const int64_t y = top / g.stride_1;
      if (y >= g.out_height) continue;
      touched = true;
      for (int64_t c = 0; c < g.out_channels; ++c) {
        const T* src = grad + n * gs.n + c * gs.c + y * gs.h;
        T* dst = grad_rows.data + c * ld + layout.left + layout.first_x;
        if (direct) {
          for (int64_t x = 0; x < g.out_width; ++x) dst[x] = src[x] * scale;
          continue;
        }
        for (int64_t x = 0; x < g.out_width; ++x) {
          const T v = src[x * gs.w] * scale;
          T* window = dst + x * g.stride_1;
          for (int64_t i = 0; i < g.kernel_size; ++i) window[i] += v;
        }
      }
    }
    T* out1 = grad_f1 + n * g.channels * plane + r * g.width;
    T* out2 = grad_f2 + n * g.channels * plane + r * g.width;
    if (!touched) {
      for (int64_t ch = 0; ch < g.channels; ++ch) {
        for (int64_t x = 0; x < g.width; ++x) {
          out1[ch * plane + x] = 0;
          out2[ch * plane + x] = 0;
        }
      }
      continue;
    }
    if (subtract) {
      for (int64_t c = 0; c < g.out_channels; ++c) {
        int64_t lo, hi;
        inside_range(g, layout.first_x, layout.span, c, &lo, &hi);
        T* gc = grad_rows.data + c * ld + layout.left + layout.first_x;
        for (int64_t i = 0; i < lo; ++i) gc[i] = 0;
        for (int64_t i = hi; i < layout.span; ++i) gc[i] = 0;
      }
    }
    fill_padded_rows(g, layout, f1 + n * f1s.n + r * f1s.h, f1s.c, f1s.w,
                     f1_rows.data);
    fill_padded_rows(g, layout, f2 + n * f2s.n + r * f2s.h, f2s.c, f2s.w,
                     f2_rows.data);
    if (subtract) {
      row_gradients<T, true>(g, layout, grad_rows.data, f1_rows.data,
                             f2_rows.data, grad_f1_rows.data, grad_f2_rows.data);
    } else {
      row_gradients<T, false>(g, layout, grad_rows.data, f1_rows.data,
                              f2_rows.data, grad_f1_rows.data,
                              grad_f2_rows.data);
    }
    // Drop the padding: only real pixels have a gradient.
    for (int64_t ch = 0; ch < g.channels; ++ch) {
      write_scaled_row(out1 + ch * plane, grad_f1_rows.data + ch * ld + layout.left + g.pad,
                       g.width, T(1), false);
      write_scaled_row(out2 + ch * plane, grad_f2_rows.data + ch * ld + layout.left + g.pad,
                       g.width, T(1), false);
    }
  }
  streaming_fence();
}

}  // namespace

const Correlation1dKernelSet& correlation1d_kernel_set() {
  static const Correlation1dKernelSet set = {
      {&forward_rows<float>, &backward_rows<float>},
      {&forward_rows<double>, &backward_rows<double>},
  };
  return set;
}

}  // namespace MSFNET_CAFFE_ISA_NAMESPACE
}  // namespace msfnet_caffe
