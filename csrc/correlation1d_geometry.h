// Geometry of Caffe's Correlation1D layer (DispNet fork), shared by the ATen
// front end and the ISA-specific kernels. Plain C++ only: the kernel
// translation units include this under a target pragma and must not pull in
// any torch header.
#pragma once

#include <cstdint>

namespace msfnet_caffe {

// Values of Caffe's CorrelationParameter.CorrelationType enum.
enum CorrelationType : int64_t { kMultiply = 0, kSubtract = 1 };

// Strides (in elements) of an (N, C, H, W) tensor, any memory layout.
struct Strides4 {
  int64_t n, c, h, w;
};

// Everything a kernel needs to know about one Correlation1D call.
//   kr = (k - 1) / 2, border = D + kr, R = D / s2
//   out_width  = ceil((W + 2P - 2 border) / s1)
//   out_height = ceil((H - 2 kr) / s1)
//   out_channels = R + 1 (single_direction != 0) or 2R + 1
// Output (c, y, x) reads the k x k patch whose top-left corner is
// (y s1, x s1 + D) in f1's zero-padded width, and the same patch moved by
// displacement(c) = (c + shift) s2 along x in f2.
struct Correlation1dGeometry {
  int64_t batch = 0, channels = 0, height = 0, width = 0;
  int64_t kernel_size = 1, max_displacement = 0, pad = 0;
  int64_t stride_1 = 1, stride_2 = 1;
  int64_t single_direction = 0;
  int64_t correlation_type = kMultiply;
  bool do_abs = false;

  int64_t kernel_radius = 0;
  int64_t grid_radius = 0;  // R
  int64_t shift = 0;        // -R, 0 or -(R + 1)
  int64_t padded_width = 0;
  int64_t out_channels = 0, out_height = 0, out_width = 0;
  // Padded-x extent read from f1 for one output row: (out_width - 1) s1 + k,
  // starting at padded x = D.
  int64_t span = 0;

  int64_t displacement(int64_t c) const { return (c + shift) * stride_2; }
  int64_t min_displacement() const { return displacement(0); }
  int64_t max_displacement_used() const { return displacement(out_channels - 1); }
};

// Fills the derived fields from the input sizes and parameters. Leaves the
// output sizes <= 0 when the output would be empty; validation is the
// caller's job (the ATen front end reports it with argument names).
inline Correlation1dGeometry make_correlation1d_geometry(
    int64_t batch, int64_t channels, int64_t height, int64_t width,
    int64_t kernel_size, int64_t max_displacement, int64_t pad,
    int64_t stride_1, int64_t stride_2, int64_t single_direction,
    int64_t correlation_type, bool do_abs) {
  Correlation1dGeometry g;
  g.batch = batch;
  g.channels = channels;
  g.height = height;
  g.width = width;
  g.kernel_size = kernel_size;
  g.max_displacement = max_displacement;
  g.pad = pad;
  g.stride_1 = stride_1;
  g.stride_2 = stride_2;
  g.single_direction = single_direction;
  g.correlation_type = correlation_type;
  g.do_abs = do_abs;

  g.kernel_radius = (kernel_size - 1) / 2;
  g.grid_radius = max_displacement / stride_2;
  g.shift = single_direction == 0   ? -g.grid_radius
            : single_direction > 0 ? 0
                                   : -(g.grid_radius + 1);
  g.padded_width = width + 2 * pad;
  g.out_channels =
      single_direction != 0 ? g.grid_radius + 1 : 2 * g.grid_radius + 1;
  const int64_t border = max_displacement + g.kernel_radius;
  const int64_t free_width = g.padded_width - 2 * border;
  const int64_t free_height = height - 2 * g.kernel_radius;
  // Ceil division of a positive numerator; an empty extent stays 0.
  g.out_width = free_width > 0 ? (free_width + stride_1 - 1) / stride_1 : 0;
  g.out_height = free_height > 0 ? (free_height + stride_1 - 1) / stride_1 : 0;
  g.span = g.out_width > 0 ? (g.out_width - 1) * stride_1 + kernel_size : 0;
  return g;
}

}  // namespace msfnet_caffe
