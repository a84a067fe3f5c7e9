// Every argument check of the C++ entry points throws the documented c10
// exception type (c10::ValueError -> Python ValueError, c10::TypeError ->
// Python TypeError) with the operator and the argument named in the message.
#include "test_util.h"

using namespace msfnet_test;

namespace {

at::Tensor t(at::IntArrayRef sizes, at::ScalarType dtype = at::kFloat) {
  return at::zeros(sizes, dtype);
}

// A valid configuration (k=1, D=2, pad=2, strides 1, two directions,
// MULTIPLY) for (1, 2, 3, 8) inputs; output (1, 5, 3, 8).
const int64_t kK = 1, kD = 2, kPad = 2, kS1 = 1, kS2 = 1, kSd = 0, kType = 0;

at::Tensor fwd(const at::Tensor& f1, const at::Tensor& f2, int64_t k = kK, int64_t D = kD,
               int64_t pad = kPad, int64_t s1 = kS1, int64_t s2 = kS2, int64_t sd = kSd,
               int64_t type = kType) {
  return msfnet_caffe::correlation1d_cpu(f1, f2, k, D, pad, s1, s2, sd, type, false);
}

std::tuple<at::Tensor, at::Tensor> bwd(const at::Tensor& g, const at::Tensor& f1,
                                       const at::Tensor& f2, int64_t k = kK, int64_t D = kD,
                                       int64_t pad = kPad, int64_t s1 = kS1, int64_t s2 = kS2,
                                       int64_t sd = kSd, int64_t type = kType) {
  return msfnet_caffe::correlation1d_backward_cpu(g, f1, f2, k, D, pad, s1, s2, sd, type,
                                                  false);
}

}  // namespace

TEST(correlation1d_valid_arguments_pass) {
  const at::Tensor f = t({1, 2, 3, 8});
  at::Tensor out;
  try {
    out = fwd(f, f);
  } catch (const std::exception& e) {
    record_failure(__FILE__, __LINE__, std::string("valid call threw: ") + e.what());
    return;
  }
  EXPECT_TRUE((out.sizes().vec() == std::vector<int64_t>{1, 5, 3, 8}));
  EXPECT_EQ(std::get<0>(bwd(at::zeros_like(out), f, f)).dim(), 4);
}

TEST(correlation1d_rank) {
  const at::Tensor f = t({1, 2, 3, 8});
  EXPECT_THROWS(fwd(t({2, 3, 8}), f), c10::ValueError, "correlation1d", "f1", "4-D");
  EXPECT_THROWS(fwd(f, t({1, 1, 2, 3, 8})), c10::ValueError, "correlation1d", "f2", "4-D");
  EXPECT_THROWS(fwd(at::Tensor(), f), c10::ValueError, "f1", "undefined");
  EXPECT_THROWS(fwd(f, at::Tensor()), c10::ValueError, "f2", "undefined");
}

TEST(correlation1d_shape_mismatch) {
  const at::Tensor f = t({1, 2, 3, 8});
  EXPECT_THROWS(fwd(f, t({1, 2, 3, 9})), c10::ValueError, "f1 and f2", "same shape");
  EXPECT_THROWS(fwd(f, t({2, 2, 3, 8})), c10::ValueError, "f1 and f2", "same shape");
  EXPECT_THROWS(fwd(f, t({1, 3, 3, 8})), c10::ValueError, "f1 and f2", "same shape");
  EXPECT_THROWS(fwd(t({1, 0, 3, 8}), t({1, 0, 3, 8})), c10::ValueError, "f1", "channel");
}

TEST(correlation1d_dtypes) {
  const at::Tensor f = t({1, 2, 3, 8});
  for (at::ScalarType bad : {at::kInt, at::kLong, at::kHalf, at::kBFloat16, at::kBool}) {
    Context ctx(c10::toString(bad));
    EXPECT_THROWS(fwd(t({1, 2, 3, 8}, bad), t({1, 2, 3, 8}, bad)), c10::TypeError, "f1",
                  "float32 or float64");
  }
  // Mixed dtypes: f2 is named against f1.
  EXPECT_THROWS(fwd(f, t({1, 2, 3, 8}, at::kDouble)), c10::TypeError, "f2", "dtype", "f1");
  EXPECT_THROWS(fwd(t({1, 2, 3, 8}, at::kDouble), f), c10::TypeError, "f2", "dtype", "f1");
  EXPECT_THROWS(fwd(f, t({1, 2, 3, 8}, at::kInt)), c10::TypeError, "f2", "dtype");
}

TEST(correlation1d_device) {
  const at::Tensor f = t({1, 2, 3, 8});
  const at::Tensor meta = at::empty({1, 2, 3, 8}, at::TensorOptions().device(at::kMeta));
  EXPECT_THROWS(fwd(meta, meta), c10::ValueError, "f1", "CPU");
  EXPECT_THROWS(fwd(f, meta), c10::ValueError, "f2", "device");
}

TEST(correlation1d_parameters) {
  const at::Tensor f = t({1, 2, 3, 8});
  EXPECT_THROWS(fwd(f, f, 2), c10::ValueError, "kernel_size", "odd");
  EXPECT_THROWS(fwd(f, f, 0), c10::ValueError, "kernel_size");
  EXPECT_THROWS(fwd(f, f, -1), c10::ValueError, "kernel_size");
  EXPECT_THROWS(fwd(f, f, kK, -1), c10::ValueError, "max_displacement", ">= 0");
  EXPECT_THROWS(fwd(f, f, kK, kD, -1), c10::ValueError, "pad must be >= 0");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, 0), c10::ValueError, "stride_1", ">= 1");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, -2), c10::ValueError, "stride_1");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, kS1, 0), c10::ValueError, "stride_2", ">= 1");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, kS1, kS2, 2), c10::ValueError, "single_direction");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, kS1, kS2, -2), c10::ValueError, "single_direction");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, kS1, kS2, kSd, 2), c10::ValueError,
                "correlation_type");
  EXPECT_THROWS(fwd(f, f, kK, kD, kPad, kS1, kS2, kSd, -1), c10::ValueError,
                "correlation_type");
}

TEST(correlation1d_empty_output) {
  // W + 2 pad < 2 border: W = 3, pad = 0, D = 2 (border 2).
  const at::Tensor narrow = t({1, 1, 1, 3});
  EXPECT_THROWS(fwd(narrow, narrow, 1, 2, 0), c10::ValueError, "empty output", "pad",
                "max_displacement");
  // W + 2 pad == 2 border is empty too: W = 4, pad = 0, D = 2.
  const at::Tensor exact = t({1, 1, 1, 4});
  EXPECT_THROWS(fwd(exact, exact, 1, 2, 0), c10::ValueError, "empty output");
  // ... and with kernel_size: W = 4, pad = 1, D = 2, k = 3 (border 3).
  const at::Tensor k3 = t({1, 1, 3, 4});
  EXPECT_THROWS(fwd(k3, k3, 3, 2, 1), c10::ValueError, "empty output", "kernel_size");
  // The smallest non-empty case passes: W = 5, pad = 0, D = 2.
  const at::Tensor ok = t({1, 1, 1, 5});
  EXPECT_EQ(fwd(ok, ok, 1, 2, 0).size(3), 1);
  // Height H <= kernel_size - 1.
  const at::Tensor flat = t({1, 1, 2, 9});
  EXPECT_THROWS(fwd(flat, flat, 3, 1, 1), c10::ValueError, "empty output", "height",
                "kernel_size");
}

TEST(correlation1d_backward_checks) {
  const at::Tensor f = t({1, 2, 3, 8});
  const at::Tensor g = t({1, 5, 3, 8});
  // The forward checks run in the backward too.
  EXPECT_THROWS(bwd(g, t({2, 3, 8}), f), c10::ValueError, "f1", "4-D");
  EXPECT_THROWS(bwd(g, f, t({1, 2, 3, 7})), c10::ValueError, "f1 and f2");
  EXPECT_THROWS(bwd(g, f, f, 4), c10::ValueError, "kernel_size");
  EXPECT_THROWS(bwd(g, t({1, 2, 3, 8}, at::kInt), t({1, 2, 3, 8}, at::kInt)), c10::TypeError,
                "f1");
  // grad_output itself.
  EXPECT_THROWS(bwd(t({5, 3, 8}), f, f), c10::ValueError, "grad_output", "4-D");
  EXPECT_THROWS(bwd(at::Tensor(), f, f), c10::ValueError, "grad_output", "undefined");
  EXPECT_THROWS(bwd(t({1, 4, 3, 8}), f, f), c10::ValueError, "grad_output", "shape");
  EXPECT_THROWS(bwd(t({1, 5, 3, 9}), f, f), c10::ValueError, "grad_output", "shape");
  EXPECT_THROWS(bwd(t({2, 5, 3, 8}), f, f), c10::ValueError, "grad_output", "shape");
  // Right shape for a different configuration (sd = +1 has 3 channels).
  EXPECT_THROWS(bwd(t({1, 3, 3, 8}), f, f), c10::ValueError, "grad_output", "shape");
  EXPECT_THROWS(bwd(t({1, 5, 3, 8}, at::kDouble), f, f), c10::TypeError, "grad_output",
                "dtype");
}

TEST(disparity_warp_checks) {
  const at::Tensor feature = t({2, 3, 4, 5});
  const at::Tensor disparity = t({2, 1, 4, 5});
  EXPECT_EQ(std::get<0>(msfnet_caffe::disparity_warp_cpu(feature, disparity)).dim(), 4);
  using msfnet_caffe::disparity_warp_cpu;
  EXPECT_THROWS(disparity_warp_cpu(t({3, 4, 5}), disparity), c10::ValueError,
                "disparity_warp", "feature", "4-D");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 4, 5})), c10::ValueError, "disparity",
                "4-D");
  EXPECT_THROWS(disparity_warp_cpu(at::Tensor(), disparity), c10::ValueError, "feature",
                "undefined");
  // Disparity with C != 1, and N / H / W mismatches.
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 3, 4, 5})), c10::ValueError, "disparity",
                "(N, 1, H, W)");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 2, 4, 5})), c10::ValueError, "disparity");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({1, 1, 4, 5})), c10::ValueError, "disparity");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 1, 3, 5})), c10::ValueError, "disparity");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 1, 4, 6})), c10::ValueError, "disparity");
  // dtypes
  EXPECT_THROWS(disparity_warp_cpu(t({2, 3, 4, 5}, at::kInt), t({2, 1, 4, 5}, at::kInt)),
                c10::TypeError, "feature", "float32 or float64");
  EXPECT_THROWS(disparity_warp_cpu(t({2, 3, 4, 5}, at::kHalf), t({2, 1, 4, 5}, at::kHalf)),
                c10::TypeError, "feature");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 1, 4, 5}, at::kDouble)), c10::TypeError,
                "disparity", "dtype", "feature");
  EXPECT_THROWS(disparity_warp_cpu(feature, t({2, 1, 4, 5}, at::kLong)), c10::TypeError,
                "disparity", "dtype");
  // device
  const auto meta = at::TensorOptions().device(at::kMeta);
  EXPECT_THROWS(disparity_warp_cpu(at::empty({2, 3, 4, 5}, meta), at::empty({2, 1, 4, 5}, meta)),
                c10::ValueError, "feature", "CPU");
}

TEST(disparity_warp_backward_checks) {
  using msfnet_caffe::disparity_warp_backward_cpu;
  const at::Tensor feature = t({2, 3, 4, 5});
  const at::Tensor disparity = t({2, 1, 4, 5});
  const at::Tensor grad = t({2, 3, 4, 5});
  EXPECT_EQ(std::get<1>(disparity_warp_backward_cpu(grad, feature, disparity)).size(1), 1);
  EXPECT_THROWS(disparity_warp_backward_cpu(grad, feature, t({2, 3, 4, 5})), c10::ValueError,
                "disparity");
  EXPECT_THROWS(disparity_warp_backward_cpu(grad, t({2, 3, 4, 5}, at::kInt), disparity),
                c10::TypeError, "feature");
  EXPECT_THROWS(disparity_warp_backward_cpu(t({3, 4, 5}), feature, disparity), c10::ValueError,
                "grad_output", "4-D");
  EXPECT_THROWS(disparity_warp_backward_cpu(t({2, 1, 4, 5}), feature, disparity),
                c10::ValueError, "grad_output", "shape");
  EXPECT_THROWS(disparity_warp_backward_cpu(t({2, 3, 4, 6}), feature, disparity),
                c10::ValueError, "grad_output", "shape");
  EXPECT_THROWS(disparity_warp_backward_cpu(t({2, 3, 4, 5}, at::kDouble), feature, disparity),
                c10::TypeError, "grad_output", "dtype");
}

// Empty batches (N = 0) and channel-less features are valid and give empty
// results of the right shape.
TEST(empty_batch_is_valid) {
  const at::Tensor f = t({0, 2, 3, 8});
  const at::Tensor out = fwd(f, f);
  EXPECT_TRUE((out.sizes().vec() == std::vector<int64_t>{0, 5, 3, 8}));
  EXPECT_TRUE((std::get<1>(bwd(out, f, f)).sizes().vec() == std::vector<int64_t>{0, 2, 3, 8}));
  const at::Tensor feature = t({2, 0, 3, 5}), disparity = t({2, 1, 3, 5});
  const auto warped = msfnet_caffe::disparity_warp_cpu(feature, disparity);
  EXPECT_EQ(std::get<0>(warped).numel(), 0);
  EXPECT_EQ(std::get<1>(warped).sum().item<double>(), 2.0 * 3 * 5);  // d = 0: all valid
  const auto grads = msfnet_caffe::disparity_warp_backward_cpu(feature, feature, disparity);
  EXPECT_EQ(std::get<1>(grads).abs().sum().item<double>(), 0.0);
}

// The few-output convolution: every check fires before any kernel runs.
TEST(few_output_conv2d_checks) {
  using msfnet_caffe::few_output_conv2d_backward_cpu;
  using msfnet_caffe::few_output_conv2d_cpu;
  const at::Tensor x = t({1, 3, 4, 8}), w = t({1, 3, 3, 3});
  const std::vector<int64_t> one{1, 1}, zero{0, 0};
  EXPECT_EQ(few_output_conv2d_cpu(x, w, std::nullopt, one, one).size(3), 8);
  EXPECT_THROWS(few_output_conv2d_cpu(t({3, 4, 8}), w, std::nullopt, one, one), c10::ValueError,
                "few_output_conv2d", "input", "4-D");
  EXPECT_THROWS(few_output_conv2d_cpu(x, t({3, 3, 3}), std::nullopt, one, one), c10::ValueError,
                "weight", "4-D");
  EXPECT_THROWS(few_output_conv2d_cpu(x, at::Tensor(), std::nullopt, one, one), c10::ValueError,
                "weight", "4-D");
  EXPECT_THROWS(few_output_conv2d_cpu(x, t({1, 2, 3, 3}), std::nullopt, one, one), c10::ValueError,
                "takes 2 input channels", "has 3");
  EXPECT_THROWS(few_output_conv2d_cpu(x, t({0, 3, 3, 3}), std::nullopt, one, one), c10::ValueError,
                "at least one output channel");
  EXPECT_THROWS(few_output_conv2d_cpu(x, w, std::nullopt, std::vector<int64_t>{-1, 1}, one),
                c10::ValueError, "padding must be >= 0");
  EXPECT_THROWS(few_output_conv2d_cpu(x, w, std::nullopt, one, std::vector<int64_t>{1, 0}),
                c10::ValueError, "dilation must be >= 1");
  EXPECT_THROWS(few_output_conv2d_cpu(x, w, std::nullopt, std::vector<int64_t>{1}, one),
                c10::ValueError, "2 values");
  EXPECT_THROWS(few_output_conv2d_cpu(t({1, 3, 2, 8}), t({1, 3, 5, 3}), std::nullopt, zero, one),
                c10::ValueError, "larger than the padded input");
  EXPECT_THROWS(few_output_conv2d_cpu(x, w, t({2}), one, one), c10::ValueError, "bias",
                "shape [1]");
  EXPECT_THROWS(few_output_conv2d_cpu(t({1, 3, 4, 8}, at::kInt), t({1, 3, 3, 3}, at::kInt),
                                      std::nullopt, one, one),
                c10::TypeError, "input", "float32 or float64");
  EXPECT_THROWS(few_output_conv2d_cpu(x, t({1, 3, 3, 3}, at::kDouble), std::nullopt, one, one),
                c10::TypeError, "weight", "dtype");
  EXPECT_THROWS(few_output_conv2d_backward_cpu(t({1, 1, 4, 7}), x, w, one, one), c10::ValueError,
                "grad_output", "output's shape");
  EXPECT_THROWS(few_output_conv2d_backward_cpu(t({1, 1, 4, 8}, at::kDouble), x, w, one, one),
                c10::TypeError, "grad_output", "dtype");
}

// Both exception types are c10::Error subclasses (what Python-facing code
// and generic C++ callers catch).
TEST(exception_hierarchy) {
  const at::Tensor f = t({1, 2, 3, 8});
  EXPECT_THROWS(fwd(f, f, 2), c10::Error, "kernel_size");
  EXPECT_THROWS(fwd(t({1, 2, 3, 8}, at::kInt), t({1, 2, 3, 8}, at::kInt)), c10::Error, "f1");
}

MSFNET_TEST_MAIN()
