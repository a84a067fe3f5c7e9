// Correlation1D forward and backward against the scalar double reference of
// test_util.h on random inputs, over a grid of configurations, for float32
// and float64 and every instruction set this CPU runs.
#include "test_util.h"

using namespace msfnet_test;

namespace {

struct Shape {
  int64_t N, C, H, W, D, pad;
};

// Batch 2, odd sizes; pad below, above and equal to D; C = 1, a channel
// count with an 8-wide tile plus a remainder, and one past the 32-channel
// block of the forward kernel; enough width for several vectors and
// displacement tiles of 8 plus a remainder.
const Shape kShapes[] = {
    {2, 3, 5, 13, 4, 2},    // pad < D
    {2, 10, 4, 37, 9, 11},  // pad > D, up to 19 displacement channels
    {2, 1, 3, 9, 3, 3},     // pad == D, C = 1
    {2, 35, 3, 11, 2, 3},   // C > 32
};

std::vector<CorrConfig> grid(const Shape& s) {
  std::vector<CorrConfig> out;
  for (int64_t k : {1, 3})
    for (int64_t s1 : {1, 2})
      for (int64_t s2 : {1, 2})
        for (int64_t sd : {-1, 0, 1})
          for (int64_t type : {0, 1})
            for (bool abs : {false, true}) {
              out.push_back(CorrConfig{k, s.D, s.pad, s1, s2, sd, type, abs});
            }
  return out;
}

double rtol_for(at::ScalarType dtype) { return dtype == at::kFloat ? 1e-4 : 1e-10; }

std::string shape_str(const Shape& s) {
  std::ostringstream os;
  os << "N=" << s.N << " C=" << s.C << " H=" << s.H << " W=" << s.W;
  return os.str();
}

void check_grid(at::ScalarType dtype, uint64_t seed) {
  at::manual_seed(seed);
  const std::vector<std::string> isas = available_isas();
  int configs = 0;
  for (const Shape& s : kShapes) {
    for (const CorrConfig& c : grid(s)) {
      Context ctx(std::string(dtype_name(dtype)) + " " + shape_str(s) + " " + c.str());
      const auto opts = at::TensorOptions().dtype(dtype);
      const at::Tensor f1 = at::randn({s.N, s.C, s.H, s.W}, opts);
      const at::Tensor f2 = at::randn({s.N, s.C, s.H, s.W}, opts);
      const at::Tensor expected = naive_correlation1d(f1, f2, c);
      const at::Tensor grad = at::randn(expected.sizes(), opts);
      const auto expected_grads = naive_correlation1d_backward(grad, f1, f2, c);
      ++configs;
      for (const std::string& isa : isas) {
        IsaScope scope(isa);
        Context ctx2("isa " + isa);
        EXPECT_EQ(msfnet_caffe::cpu_isa(), isa);
        const at::Tensor out = run_forward(f1, f2, c);
        EXPECT_EQ(out.scalar_type(), dtype);
        EXPECT_TRUE(out.is_contiguous());
        EXPECT_CLOSE(out, expected, rtol_for(dtype), "forward");
        const auto grads = run_backward(grad, f1, f2, c);
        EXPECT_EQ(std::get<0>(grads).scalar_type(), dtype);
        EXPECT_EQ(std::get<1>(grads).scalar_type(), dtype);
        EXPECT_CLOSE(std::get<0>(grads), expected_grads.first, rtol_for(dtype), "grad_f1");
        EXPECT_CLOSE(std::get<1>(grads), expected_grads.second, rtol_for(dtype), "grad_f2");
      }
    }
  }
  std::fprintf(stderr, "  %s: %d configurations x %zu instruction sets\n", dtype_name(dtype),
               configs, isas.size());
}

}  // namespace

TEST(reference_grid_float32) { check_grid(at::kFloat, 1234); }

TEST(reference_grid_float64) { check_grid(at::kDouble, 5678); }

// Larger displacement ranges and stride combinations the grid does not
// cover, e.g. D not a multiple of s2, s2 > D (a single displacement), D = 0,
// and the DispNet-like k=1, D=P configuration on a wider row.
TEST(reference_extra_configurations) {
  struct Extra {
    Shape s;
    int64_t k, s1, s2, sd, type;
    bool abs;
  };
  const Extra extras[] = {
      {{2, 4, 3, 21, 5, 5}, 1, 1, 3, 0, 0, false},   // R = 1, D % s2 != 0
      {{2, 4, 3, 21, 2, 1}, 1, 1, 3, 0, 1, false},   // s2 > D: R = 0
      {{2, 4, 3, 21, 2, 1}, 1, 1, 3, -1, 1, true},   // R = 0, sd = -1: d = -3
      {{2, 5, 3, 15, 0, 0}, 3, 1, 1, 0, 0, false},   // D = 0
      {{2, 5, 3, 15, 0, 2}, 1, 2, 1, 1, 1, true},    // D = 0, sd = +1
      {{1, 16, 2, 67, 20, 20}, 1, 1, 1, 0, 0, false},  // DispNetC-like, 41 channels
      {{1, 16, 2, 67, 20, 20}, 1, 1, 2, -1, 1, false},
      {{2, 9, 7, 19, 3, 0}, 3, 2, 1, 1, 0, true},    // pad = 0
  };
  at::manual_seed(42);
  for (const Extra& e : extras) {
    const CorrConfig c{e.k, e.s.D, e.s.pad, e.s1, e.s2, e.sd, e.type, e.abs};
    for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
      Context ctx(std::string(dtype_name(dtype)) + " " + shape_str(e.s) + " " + c.str());
      const auto opts = at::TensorOptions().dtype(dtype);
      const at::Tensor f1 = at::randn({e.s.N, e.s.C, e.s.H, e.s.W}, opts);
      const at::Tensor f2 = at::randn({e.s.N, e.s.C, e.s.H, e.s.W}, opts);
      const at::Tensor expected = naive_correlation1d(f1, f2, c);
      const at::Tensor grad = at::randn(expected.sizes(), opts);
      const auto expected_grads = naive_correlation1d_backward(grad, f1, f2, c);
      for (const std::string& isa : available_isas()) {
        IsaScope scope(isa);
        Context ctx2("isa " + isa);
        EXPECT_CLOSE(run_forward(f1, f2, c), expected, rtol_for(dtype), "forward");
        const auto grads = run_backward(grad, f1, f2, c);
        EXPECT_CLOSE(std::get<0>(grads), expected_grads.first, rtol_for(dtype), "grad_f1");
        EXPECT_CLOSE(std::get<1>(grads), expected_grads.second, rtol_for(dtype), "grad_f2");
      }
    }
  }
}

MSFNET_TEST_MAIN()
