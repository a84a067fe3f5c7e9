// Correlation1D on tiny inputs whose outputs are worked out by hand, for
// every instruction set, plus the instruction-set selection itself.
#include "test_util.h"

using namespace msfnet_test;

namespace {

// f1 = [1, 2, 3], f2 = [4, 5, 6] as (1, 1, 1, 3) tensors.
at::Tensor row(std::vector<double> v, at::ScalarType dtype) {
  const int64_t w = static_cast<int64_t>(v.size());
  return literal(std::move(v), {1, 1, 1, w}, dtype);
}


// Runs `body(dtype)` for float32 and float64 under every instruction set.
template <typename Body>
void for_each_isa_and_dtype(Body body) {
  for (const std::string& isa : all_isas()) {
    IsaScope scope(isa);
    Context ctx("MSFNET_CAFFE_CPU_ISA=" + isa + " (runs " + expected_isa(isa) + ")");
    for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
      Context ctx2(dtype_name(dtype));
      body(dtype);
    }
  }
}

// Exact in float32 too: the values below are small integers or k/9 sums.
double tol_for(at::ScalarType dtype) { return dtype == at::kFloat ? 1e-6 : 1e-14; }

}  // namespace

TEST(isa_selection_follows_environment) {
  for (const std::string& isa : all_isas()) {
    IsaScope scope(isa);
    const std::string got = msfnet_caffe::cpu_isa();
    EXPECT_EQ(got, expected_isa(isa));
    if (cpu_supports_isa(isa)) EXPECT_EQ(got, isa);
  }
  {
    IsaScope scope("");  // unset: the best the CPU has
    EXPECT_EQ(msfnet_caffe::cpu_isa(), expected_isa("avx512"));
  }
  std::fprintf(stderr, "  CPU kernel sets available here:");
  for (const std::string& isa : available_isas()) std::fprintf(stderr, " %s", isa.c_str());
  std::fprintf(stderr, "\n");
}

TEST(isa_environment_rejects_unknown_value) {
  IsaScope scope("sse9");
  EXPECT_THROWS(msfnet_caffe::cpu_isa(), c10::ValueError,
                "MSFNET_CAFFE_CPU_ISA", "sse9");
}

// N=1, C=1, H=1, W=3, D=1, pad=1, k=1: out[c, 0, x] = f1[x] * f2[x + c - 1],
// zero outside the image.
TEST(multiply_k1_two_directions) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = row({1, 2, 3}, dtype), f2 = row({4, 5, 6}, dtype);
    const at::Tensor out = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, 0, 0, false});
    EXPECT_EQ(out.scalar_type(), dtype);
    const at::Tensor expected = literal(
        {
            0, 8, 15,   // d = -1: f1[x] f2[x - 1]
            4, 10, 18,  // d =  0
            5, 12, 0,   // d = +1: f1[x] f2[x + 1]
        },
        {1, 3, 1, 3});
    EXPECT_CLOSE(out, expected, tol_for(dtype), "forward");

    // grad_out = 1: grad_f1[x] = sum_d f2[x + d], grad_f2[x'] = sum_d f1[x' - d].
    const auto grads = run_backward(at::ones_like(out), f1, f2,
                                    CorrConfig{1, 1, 1, 1, 1, 0, 0, false});
    EXPECT_CLOSE(std::get<0>(grads), literal({9, 15, 11}, {1, 1, 1, 3}), tol_for(dtype),
                 "grad_f1");
    EXPECT_CLOSE(std::get<1>(grads), literal({3, 6, 5}, {1, 1, 1, 3}), tol_for(dtype),
                 "grad_f2");
  });
}

// Two channels: the sum over channels is divided by C = 2.
TEST(multiply_k1_two_channels_normalised) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = literal({1, 2, 3, 1, 1, 1}, {1, 2, 1, 3}, dtype);
    const at::Tensor f2 = literal({4, 5, 6, 2, 2, 2}, {1, 2, 1, 3}, dtype);
    const at::Tensor out = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, 0, 0, false});
    const at::Tensor expected = literal(
        {
            0, 10 / 2.0, 17 / 2.0,       // d = -1
            6 / 2.0, 12 / 2.0, 20 / 2.0,  // d =  0
            7 / 2.0, 14 / 2.0, 0,        // d = +1
        },
        {1, 3, 1, 3});
    EXPECT_CLOSE(out, expected, tol_for(dtype), "forward");
  });
}

// SUBTRACT: |f1p - f2p| with f2p = 0 in the padding (which still counts).
TEST(subtract_k1_two_directions) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = row({1, 2, 3}, dtype), f2 = row({4, 5, 6}, dtype);
    const at::Tensor out = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, 0, 1, false});
    const at::Tensor expected = literal(
        {
            1, 2, 2,  // d = -1: |1 - 0|, |2 - 4|, |3 - 5|
            3, 3, 3,  // d =  0
            4, 4, 3,  // d = +1: |1 - 5|, |2 - 6|, |3 - 0|
        },
        {1, 3, 1, 3});
    EXPECT_CLOSE(out, expected, tol_for(dtype), "forward");

    // grad_out = 1: d|a - b|/da = sign(a - b) = -1 wherever b is real
    // (f2 > f1 everywhere here), +1 where b is padding.
    const auto grads = run_backward(at::ones_like(out), f1, f2,
                                    CorrConfig{1, 1, 1, 1, 1, 0, 1, false});
    // grad_f1[x] = sum_d sign(f1[x] - f2p[x + d]):
    //   x=0: +1 (pad) -1 -1 = -1; x=1: -3; x=2: -1 -1 +1 (pad) = -1
    EXPECT_CLOSE(std::get<0>(grads), literal({-1, -3, -1}, {1, 1, 1, 3}), tol_for(dtype),
                 "grad_f1");
    // grad_f2[x'] = -sum over reads of x' of sign(f1 - f2) = +1 per read:
    //   x'=0 is read by (d=-1, x=1) and (d=0, x=0); x'=1 three times; x'=2 twice.
    EXPECT_CLOSE(std::get<1>(grads), literal({2, 3, 2}, {1, 1, 1, 3}), tol_for(dtype),
                 "grad_f2");
  });
}

// single_direction = +1: displacements 0 .. R s2.
TEST(single_direction_positive) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = row({1, 2, 3}, dtype), f2 = row({4, 5, 6}, dtype);
    const at::Tensor mul = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, 1, 0, false});
    EXPECT_CLOSE(mul, literal({4, 10, 18, 5, 12, 0}, {1, 2, 1, 3}), tol_for(dtype),
                 "MULTIPLY");
    const at::Tensor sub = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, 1, 1, false});
    EXPECT_CLOSE(sub, literal({3, 3, 3, 4, 4, 3}, {1, 2, 1, 3}), tol_for(dtype), "SUBTRACT");
  });
}

// single_direction = -1 skips displacement 0: channels are displacements
// -(R + 1) s2 .. -s2 = -2, -1. With D = 1 the d = -2 read of x = 0 falls
// outside the padded row (padded x -1) and contributes 0, even for SUBTRACT;
// the read at padded x 0 is padding (f2p = 0) and does count for SUBTRACT.
TEST(single_direction_negative) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = row({1, 2, 3}, dtype), f2 = row({4, 5, 6}, dtype);
    const at::Tensor mul = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, -1, 0, false});
    EXPECT_CLOSE(mul,
                 literal(
                     {
                         0, 0, 12,  // d = -2: f2[-2] (outside), f2[-1] (pad), f2[0]
                         0, 8, 15,  // d = -1
                     },
                     {1, 2, 1, 3}),
                 tol_for(dtype), "MULTIPLY");
    const at::Tensor sub = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, -1, 1, false});
    EXPECT_CLOSE(sub,
                 literal(
                     {
                         0, 2, 1,  // d = -2: outside row -> 0, |2 - 0|, |3 - 4|
                         1, 2, 2,  // d = -1
                     },
                     {1, 2, 1, 3}),
                 tol_for(dtype), "SUBTRACT");
    // Backward of the SUBTRACT case with grad_out = 1:
    //   grad_f1 = [sign(1-0)=+1 (d=-1 pad), sign(2-0)+sign(2-4) = 0,
    //              sign(3-4)+sign(3-5) = -2]; x=0, d=-2 is outside: nothing.
    //   grad_f2: f2[0] read by (d=-2, x=2: 3-4 < 0) and (d=-1, x=1: 2-4 < 0)
    //            -> +2; f2[1] read by (d=-1, x=2: 3-5 < 0) -> +1; f2[2]: 0.
    const auto grads = run_backward(at::ones_like(sub), f1, f2,
                                    CorrConfig{1, 1, 1, 1, 1, -1, 1, false});
    EXPECT_CLOSE(std::get<0>(grads), literal({1, 0, -2}, {1, 1, 1, 3}), tol_for(dtype),
                 "SUBTRACT grad_f1");
    EXPECT_CLOSE(std::get<1>(grads), literal({2, 1, 0}, {1, 1, 1, 3}), tol_for(dtype),
                 "SUBTRACT grad_f2");
  });
}

// do_abs takes |.| of the normalised value.
TEST(do_abs_multiply) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = row({1, -2, 3}, dtype), f2 = row({4, 5, 6}, dtype);
    const at::Tensor out = run_forward(f1, f2, CorrConfig{1, 1, 1, 1, 1, 0, 0, true});
    EXPECT_CLOSE(out, literal({0, 8, 15, 4, 10, 18, 5, 12, 0}, {1, 3, 1, 3}), tol_for(dtype),
                 "forward");
    // grad_out = 1: grad_f1[x] = sum_d sign(raw) f2[x + d]
    //   raw: d=-1 [0, -8, 15], d=0 [4, -10, 18], d=+1 [5, -12, 0]
    //   x=0: 0*0 + 4 + 5 = 9; x=1: -4 - 5 - 6 = -15; x=2: 5 + 6 + 0 = 11
    const auto grads = run_backward(at::ones_like(out), f1, f2,
                                    CorrConfig{1, 1, 1, 1, 1, 0, 0, true});
    EXPECT_CLOSE(std::get<0>(grads), literal({9, -15, 11}, {1, 1, 1, 3}), tol_for(dtype),
                 "grad_f1");
  });
}

// kernel_size = 3: N=1, C=1, H=3, W=4, D=1, pad=1. Output (c, 0, x) sums the
// 3 x 3 patch of f1 at columns x .. x+2 times f2 at those columns + d, / 9.
TEST(multiply_kernel_size_3) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 =
        literal({1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12}, {1, 1, 3, 4}, dtype);
    const at::Tensor f2 = literal({1, 0, 2, 1, 0, 1, 1, 3, 2, 1, 0, 1}, {1, 1, 3, 4}, dtype);
    const at::Tensor out = run_forward(f1, f2, CorrConfig{3, 1, 1, 1, 1, 0, 0, false});
    // d = -1, x = 0: rows (0 + 2 + 0) + (0 + 0 + 7) + (0 + 20 + 11) = 40
    // d = -1, x = 1: (2 + 0 + 8) + (0 + 7 + 8) + (20 + 11 + 0) = 56
    // d =  0, x = 0: (1 + 0 + 6) + (0 + 6 + 7) + (18 + 10 + 0) = 48
    // d =  0, x = 1: (0 + 6 + 4) + (6 + 7 + 24) + (10 + 0 + 12) = 69
    // d = +1, x = 0: (0 + 4 + 3) + (5 + 6 + 21) + (9 + 0 + 11) = 59
    // d = +1, x = 1: (4 + 3 + 0) + (6 + 21 + 0) + (0 + 11 + 0) = 45
    const at::Tensor expected = literal({40 / 9.0, 56 / 9.0, 48 / 9.0, 69 / 9.0, 59 / 9.0,
                                         45 / 9.0},
                                        {1, 3, 1, 2});
    EXPECT_CLOSE(out, expected, tol_for(dtype), "forward");
  });
}

// Strides: W=5, D=2, pad=2, k=1, s1=2, s2=2 -> displacements -2, 0, 2 and
// output columns read f1 at x = 0, 2, 4.
TEST(multiply_strides_2) {
  for_each_isa_and_dtype([](at::ScalarType dtype) {
    const at::Tensor f1 = row({1, 2, 3, 4, 5}, dtype), f2 = row({6, 7, 8, 9, 10}, dtype);
    const at::Tensor out = run_forward(f1, f2, CorrConfig{1, 2, 2, 2, 2, 0, 0, false});
    const at::Tensor expected = literal(
        {
            0, 18, 40,  // d = -2: 1*f2[-2], 3*f2[0], 5*f2[2]
            6, 24, 50,  // d =  0
            8, 30, 0,   // d = +2: 1*f2[2], 3*f2[4], 5*f2[6]
        },
        {1, 3, 1, 3});
    EXPECT_CLOSE(out, expected, tol_for(dtype), "forward");
  });
}

// Output geometry: shapes of a few configurations.
TEST(output_shapes) {
  const at::Tensor f = at::zeros({2, 3, 7, 20});
  auto shape = [&](const CorrConfig& c) { return run_forward(f, f, c).sizes().vec(); };
  // k=1, D=4, pad=4: OW = 20 + 8 - 8 = 20, OC = 9
  EXPECT_TRUE((shape(CorrConfig{1, 4, 4, 1, 1, 0, 0, false}) == std::vector<int64_t>{2, 9, 7, 20}));
  // k=3, D=4, pad=2, s1=2: OW = ceil((24 - 10) / 2) = 7, OH = ceil(5 / 2) = 3
  EXPECT_TRUE((shape(CorrConfig{3, 4, 2, 2, 1, 0, 0, false}) == std::vector<int64_t>{2, 9, 3, 7}));
  // s2 = 3, D = 4: R = 1 -> OC = 3 (two directions), 2 (single direction)
  EXPECT_TRUE((shape(CorrConfig{1, 4, 0, 1, 3, 0, 0, false}) == std::vector<int64_t>{2, 3, 7, 12}));
  EXPECT_TRUE((shape(CorrConfig{1, 4, 0, 1, 3, 1, 0, false}) == std::vector<int64_t>{2, 2, 7, 12}));
  EXPECT_TRUE((shape(CorrConfig{1, 4, 0, 1, 3, -1, 0, false}) == std::vector<int64_t>{2, 2, 7, 12}));
  // D = 0: a single channel, f1 . f2 / C
  EXPECT_TRUE((shape(CorrConfig{1, 0, 0, 1, 1, 0, 0, false}) == std::vector<int64_t>{2, 1, 7, 20}));
}

MSFNET_TEST_MAIN()
