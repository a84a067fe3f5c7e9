// Disparity warp: hand-computed values (integer and fractional disparities,
// invalid positions, the last-column rule), forward and backward against the
// scalar reference, layouts and thread counts.
#include "test_util.h"

#include <limits>

using namespace msfnet_test;

namespace {

double tol_for(at::ScalarType dtype) { return dtype == at::kFloat ? 1e-6 : 1e-14; }
double rtol_for(at::ScalarType dtype) { return dtype == at::kFloat ? 1e-5 : 1e-12; }

}  // namespace

// feature rows [10, 20, 30, 40] (W = 4), two rows of disparities:
//   row 0: d = 0, 1, 0.25, -0.5
//     x=0: x2=0    -> F[0]                       = 10
//     x=1: x2=0    -> F[0]                       = 10
//     x=2: x2=1.75 -> 0.25 F[1] + 0.75 F[2]      = 27.5
//     x=3: x2=3.5  -> L=3, R=min(4, 3)=3: F[3]   = 40  (last-column rule)
//   row 1: d = 0.5, -3, NaN, 2.5
//     x=0: x2=-0.5 < 0   -> 0, invalid
//     x=1: x2=4 >= W     -> 0, invalid
//     x=2: NaN           -> 0, invalid
//     x=3: x2=0.5 -> 0.5 F[0] + 0.5 F[1] = 15
TEST(warp_hand_values) {
  const double nan = std::numeric_limits<double>::quiet_NaN();
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    Context ctx(dtype_name(dtype));
    const at::Tensor feature = literal({10, 20, 30, 40, 10, 20, 30, 40}, {1, 1, 2, 4}, dtype);
    const at::Tensor disparity = literal({0, 1, 0.25, -0.5, 0.5, -3, nan, 2.5}, {1, 1, 2, 4}, dtype);
    const auto [out, valid] = msfnet_caffe::disparity_warp_cpu(feature, disparity);
    EXPECT_EQ(out.scalar_type(), dtype);
    EXPECT_EQ(valid.scalar_type(), dtype);
    EXPECT_CLOSE(out, literal({10, 10, 27.5, 40, 0, 0, 0, 15}, {1, 1, 2, 4}), tol_for(dtype),
                 "out");
    EXPECT_IDENTICAL(valid, literal({1, 1, 1, 1, 0, 0, 0, 1}, {1, 1, 2, 4}, dtype), "valid");

    // grad_out = 1:
    //   row 0: grad_F[0] = 1 + 1 (x=0, x=1, a=0), grad_F[1] = 0.25, grad_F[2] = 0.75,
    //          grad_F[3] = 0.5 + 0.5 (L = R = 3);
    //          grad_d = -(F[R] - F[L]) = -10, -10, -10, -(40 - 40) = 0
    //   row 1: only x=3 (L=0, R=1, a=0.5): grad_F = [0.5, 0.5, 0, 0],
    //          grad_d = [0, 0, 0, -(20 - 10)]
    const auto [grad_f, grad_d] =
        msfnet_caffe::disparity_warp_backward_cpu(at::ones_like(out), feature, disparity);
    EXPECT_CLOSE(grad_f, literal({2, 0.25, 0.75, 1, 0.5, 0.5, 0, 0}, {1, 1, 2, 4}),
                 tol_for(dtype), "grad_feature");
    EXPECT_CLOSE(grad_d, literal({-10, -10, -10, 0, 0, 0, 0, -10}, {1, 1, 2, 4}),
                 tol_for(dtype), "grad_disparity");
  }
}

// Integer disparities shift the row exactly; x - d outside [0, W) is 0.
TEST(warp_integer_disparities) {
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    Context ctx(dtype_name(dtype));
    const at::Tensor feature =
        literal({1, 2, 3, 4, 5, -1, -2, -3, -4, -5}, {1, 2, 1, 5}, dtype);  // C = 2
    for (int64_t d : {-5, -2, -1, 0, 1, 3, 5}) {
      Context ctx2("d = " + std::to_string(d));
      const at::Tensor disparity = at::full({1, 1, 1, 5}, static_cast<double>(d), dtype);
      const auto [out, valid] = msfnet_caffe::disparity_warp_cpu(feature, disparity);
      std::vector<double> e(10, 0.0), ev(5, 0.0);
      for (int64_t x = 0; x < 5; ++x) {
        const int64_t src = x - d;
        if (src < 0 || src >= 5) continue;
        ev[x] = 1;
        e[x] = static_cast<double>(src + 1);
        e[5 + x] = -static_cast<double>(src + 1);
      }
      EXPECT_IDENTICAL(out, literal(e, {1, 2, 1, 5}, dtype), "out");
      EXPECT_IDENTICAL(valid, literal(ev, {1, 1, 1, 5}, dtype), "valid");
    }
  }
}

// The boundary cases: x2 just below W - 1 interpolates towards the last
// column; x2 in [W - 1, W) uses R = W - 1 for both taps; x2 = W and beyond,
// x2 < 0, and +-inf disparities are invalid.
TEST(warp_boundaries_and_last_column) {
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    Context ctx(dtype_name(dtype));
    const at::Tensor feature = literal({1, 2, 4, 8}, {1, 1, 1, 4}, dtype);
    const double inf = std::numeric_limits<double>::infinity();
    // One row per case: the case's disparity at x = 3, d = 0 at x = 0..2.
    const std::vector<double> disparities{0.5,  0.0,  -0.25, -0.75, -1.0, 3.0,
                                          3.25, inf,  -inf,  1.5};
    const int64_t H = static_cast<int64_t>(disparities.size());
    at::Tensor f = feature.expand({1, 1, H, 4}).contiguous();
    std::vector<double> d(H * 4, 0.0);
    for (int64_t y = 0; y < H; ++y) d[y * 4 + 3] = disparities[y];
    const at::Tensor disparity = literal(d, {1, 1, H, 4}, dtype);
    const auto [out, valid] = msfnet_caffe::disparity_warp_cpu(f, disparity);
    // Expected at x = 3 (x2 = 3 - d):
    const std::vector<double> expected_out{
        0.5 * 4 + 0.5 * 8,  // x2 = 2.5
        8,                  // x2 = 3: L = R = 3
        8,                  // x2 = 3.25: L = 3, R = min(4, 3) = 3
        8,                  // x2 = 3.75
        0,                  // x2 = 4 = W: invalid
        1,                  // x2 = 0
        0,                  // x2 = -0.25: invalid
        0,                  // d = +inf: x2 = -inf, invalid
        0,                  // d = -inf: x2 = +inf, invalid
        0.5 * 2 + 0.5 * 4,  // x2 = 1.5
    };
    const std::vector<double> expected_valid{1, 1, 1, 1, 0, 1, 0, 0, 0, 1};
    const at::Tensor out3 = out.select(3, 3).reshape({H});
    const at::Tensor valid3 = valid.select(3, 3).reshape({H});
    EXPECT_CLOSE(out3, literal(expected_out, {H}), tol_for(dtype), "out at x = 3");
    EXPECT_IDENTICAL(valid3, literal(expected_valid, {H}, dtype), "valid at x = 3");
    // Columns 0..2 have d = 0: the identity.
    EXPECT_IDENTICAL(out.narrow(3, 0, 3), f.narrow(3, 0, 3).contiguous(), "identity columns");

    // Backward at x = 3 with grad_out = 1: in [W - 1, W) both taps are the
    // last column, so grad_disparity is -(F[3] - F[3]) = 0 there.
    const auto [grad_f, grad_d] =
        msfnet_caffe::disparity_warp_backward_cpu(at::ones_like(out), f, disparity);
    const std::vector<double> expected_gd3{-(8 - 4), 0, 0, 0, 0, -(2 - 1), 0, 0, 0, -(4 - 2)};
    EXPECT_CLOSE(grad_d.select(3, 3).reshape({H}), literal(expected_gd3, {H}), tol_for(dtype),
                 "grad_disparity at x = 3");
    // grad_feature of row 1 (d = 0 everywhere): the identity.
    EXPECT_CLOSE(grad_f.select(2, 1).reshape({4}), literal({1, 1, 1, 1}, {4}), tol_for(dtype),
                 "grad_feature of a zero-disparity row");
    // Row 2: x = 0..2 (d = 0) give F[0..2] one each; x = 3 (x2 = 3.25,
    // L = R = 3, a = 0.25) gives F[3] (1 - a) + a = 1.
    EXPECT_CLOSE(grad_f.select(2, 2).reshape({4}), literal({1, 1, 1, 1}, {4}), tol_for(dtype),
                 "grad_feature of the last-column row");
  }
}

TEST(warp_matches_reference) {
  at::manual_seed(11);
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    Context ctx(dtype_name(dtype));
    const auto opts = at::TensorOptions().dtype(dtype);
    const int64_t N = 2, C = 5, H = 7, W = 23;
    const at::Tensor feature = at::randn({N, C, H, W}, opts);
    // Disparities from -4 to W + 4: both sides go out of the image; a third
    // of them are integers (a = 0), a few are NaN.
    at::Tensor disparity = at::rand({N, 1, H, W}, opts) * (W + 8) - 4;
    const at::Tensor integer_mask = at::rand({N, 1, H, W}) < 1.0 / 3;
    disparity = at::where(integer_mask.to(at::kBool), disparity.round(), disparity);
    disparity.view({-1}).slice(0, 0, -1, 17).fill_(std::numeric_limits<double>::quiet_NaN());
    const auto [e_out, e_valid] = naive_warp(feature, disparity);
    const auto [out, valid] = msfnet_caffe::disparity_warp_cpu(feature, disparity);
    EXPECT_CLOSE(out, e_out, rtol_for(dtype), "out");
    EXPECT_IDENTICAL(valid, e_valid.to(dtype), "valid");
    const double valid_fraction = valid.mean().item<double>();
    EXPECT_TRUE_MSG(valid_fraction > 0.3 && valid_fraction < 0.9, valid_fraction);

    const at::Tensor grad = at::randn({N, C, H, W}, opts);
    const auto [e_gf, e_gd] = naive_warp_backward(grad, feature, disparity);
    const auto [gf, gd] = msfnet_caffe::disparity_warp_backward_cpu(grad, feature, disparity);
    EXPECT_EQ(gf.scalar_type(), dtype);
    EXPECT_CLOSE(gf, e_gf, rtol_for(dtype), "grad_feature");
    EXPECT_CLOSE(gd, e_gd, rtol_for(dtype), "grad_disparity");
  }
}

TEST(warp_layouts_and_threads) {
  at::manual_seed(12);
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    const auto opts = at::TensorOptions().dtype(dtype);
    const int64_t N = 3, C = 6, H = 9, W = 17;
    const at::Tensor feature = at::randn({N, C, H, W}, opts);
    const at::Tensor disparity = at::rand({N, 1, H, W}, opts) * (W + 4) - 2;
    const at::Tensor grad = at::randn({N, C, H, W}, opts);
    at::Tensor ref_out, ref_valid, ref_gf, ref_gd;
    {
      ThreadsScope threads(1);
      std::tie(ref_out, ref_valid) = msfnet_caffe::disparity_warp_cpu(feature, disparity);
      std::tie(ref_gf, ref_gd) = msfnet_caffe::disparity_warp_backward_cpu(grad, feature, disparity);
    }
    const std::vector<Variant> vf = layout_variants(feature), vd = layout_variants(disparity),
                               vg = layout_variants(grad);
    for (int n : {1, 2, 3}) {
      ThreadsScope threads(n);
      for (size_t i = 0; i < vf.size(); ++i) {
        const size_t j = (i + n) % vd.size(), k = (i + 2 * n) % vg.size();
        Context ctx(std::string(dtype_name(dtype)) + " threads " + std::to_string(n) +
                    " feature " + vf[i].name + ", disparity " + vd[j].name +
                    ", grad_output " + vg[k].name);
        const auto [out, valid] = msfnet_caffe::disparity_warp_cpu(vf[i].tensor, vd[j].tensor);
        EXPECT_TRUE(out.is_contiguous());
        EXPECT_IDENTICAL(out, ref_out, "out");
        EXPECT_IDENTICAL(valid, ref_valid, "valid");
        const auto [gf, gd] =
            msfnet_caffe::disparity_warp_backward_cpu(vg[k].tensor, vf[i].tensor, vd[j].tensor);
        EXPECT_TRUE(gf.is_contiguous());
        EXPECT_IDENTICAL(gf, ref_gf, "grad_feature");
        EXPECT_IDENTICAL(gd, ref_gd, "grad_disparity");
      }
    }
  }
}

MSFNET_TEST_MAIN()
