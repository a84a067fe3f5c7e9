// Correlation1D results must not depend on the memory layout of the inputs
// (non-contiguous views, channels-last) or on the number of threads: both
// are compared bit for bit with the contiguous, single-thread result.
#include "test_util.h"

using namespace msfnet_test;

namespace {

std::vector<CorrConfig> configs() {
  std::vector<CorrConfig> out;
  auto add = [&](int64_t k, int64_t D, int64_t pad, int64_t s1, int64_t s2, int64_t sd,
                 int64_t type, bool abs) {
    out.push_back(CorrConfig{k, D, pad, s1, s2, sd, type, abs});
  };
  add(1, 4, 4, 1, 1, 0, 0, false);  // the k = 1, s1 = 1 fast path
  add(3, 4, 2, 2, 2, 0, 1, true);   // box sum, strides, SUBTRACT, abs
  add(1, 3, 5, 1, 1, -1, 0, true);  // sd = -1
  add(3, 2, 2, 1, 1, 1, 1, false);  // sd = +1, SUBTRACT
  return out;
}

}  // namespace

TEST(non_contiguous_and_channels_last_inputs) {
  at::manual_seed(7);
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    const auto opts = at::TensorOptions().dtype(dtype);
    const at::Tensor f1 = at::randn({2, 9, 6, 19}, opts);
    const at::Tensor f2 = at::randn({2, 9, 6, 19}, opts);
    const std::vector<Variant> v1 = layout_variants(f1), v2 = layout_variants(f2);
    for (const CorrConfig& c : configs()) {
      for (const std::string& isa : available_isas()) {
        IsaScope scope(isa);
        Context ctx(std::string(dtype_name(dtype)) + " " + c.str() + " isa " + isa);
        const at::Tensor ref = run_forward(f1, f2, c);
        const at::Tensor grad = at::randn(ref.sizes(), opts);
        const auto ref_grads = run_backward(grad, f1, f2, c);
        const std::vector<Variant> vg = layout_variants(grad);
        for (size_t i = 0; i < v1.size(); ++i) {
          // f1 and f2 in the same layout, and f2 in a different one.
          for (size_t j : {i, (i + 1) % v2.size()}) {
            Context ctx2("f1 " + v1[i].name + ", f2 " + v2[j].name);
            const at::Tensor out = run_forward(v1[i].tensor, v2[j].tensor, c);
            EXPECT_TRUE(out.is_contiguous());
            EXPECT_IDENTICAL(out, ref, "forward");
            const at::Tensor& g = vg[(i + j) % vg.size()].tensor;
            Context ctx3("grad_output " + vg[(i + j) % vg.size()].name);
            const auto grads = run_backward(g, v1[i].tensor, v2[j].tensor, c);
            EXPECT_TRUE(std::get<0>(grads).is_contiguous());
            EXPECT_TRUE(std::get<1>(grads).is_contiguous());
            EXPECT_IDENTICAL(std::get<0>(grads), std::get<0>(ref_grads), "grad_f1");
            EXPECT_IDENTICAL(std::get<1>(grads), std::get<1>(ref_grads), "grad_f2");
          }
        }
      }
    }
  }
}

// A few layouts also checked against the reference, in case the contiguous
// path and the strided one were wrong in the same way.
TEST(non_contiguous_matches_reference) {
  at::manual_seed(8);
  const at::Tensor f1 = at::randn({2, 5, 4, 15}, at::kDouble);
  const at::Tensor f2 = at::randn({2, 5, 4, 15}, at::kDouble);
  for (const CorrConfig& c : configs()) {
    const at::Tensor expected = naive_correlation1d(f1, f2, c);
    const at::Tensor grad = at::randn(expected.sizes(), at::kDouble);
    const auto expected_grads = naive_correlation1d_backward(grad, f1, f2, c);
    const std::vector<Variant> v1 = layout_variants(f1), v2 = layout_variants(f2),
                               vg = layout_variants(grad);
    for (size_t i = 0; i < v1.size(); ++i) {
      Context ctx(c.str() + " layout " + v1[i].name);
      EXPECT_CLOSE(run_forward(v1[i].tensor, v2[i].tensor, c), expected, 1e-10, "forward");
      const auto grads = run_backward(vg[i].tensor, v1[i].tensor, v2[i].tensor, c);
      EXPECT_CLOSE(std::get<0>(grads), expected_grads.first, 1e-10, "grad_f1");
      EXPECT_CLOSE(std::get<1>(grads), expected_grads.second, 1e-10, "grad_f2");
    }
  }
}

TEST(results_do_not_depend_on_thread_count) {
  at::manual_seed(9);
  for (at::ScalarType dtype : {at::kFloat, at::kDouble}) {
    const auto opts = at::TensorOptions().dtype(dtype);
    // Several rows per thread and a row count that does not split evenly.
    const at::Tensor f1 = at::randn({3, 12, 11, 41}, opts);
    const at::Tensor f2 = at::randn({3, 12, 11, 41}, opts);
    for (const CorrConfig& c : configs()) {
      for (const std::string& isa : available_isas()) {
        IsaScope scope(isa);
        Context ctx(std::string(dtype_name(dtype)) + " " + c.str() + " isa " + isa);
        at::Tensor ref, grad;
        std::tuple<at::Tensor, at::Tensor> ref_grads;
        {
          ThreadsScope threads(1);
          ref = run_forward(f1, f2, c);
          grad = at::randn(ref.sizes(), opts);
          ref_grads = run_backward(grad, f1, f2, c);
        }
        for (int n : {2, 3}) {
          ThreadsScope threads(n);
          Context ctx2("threads " + std::to_string(n));
          EXPECT_EQ(at::get_num_threads(), n);
          EXPECT_IDENTICAL(run_forward(f1, f2, c), ref, "forward");
          const auto grads = run_backward(grad, f1, f2, c);
          EXPECT_IDENTICAL(std::get<0>(grads), std::get<0>(ref_grads), "grad_f1");
          EXPECT_IDENTICAL(std::get<1>(grads), std::get<1>(ref_grads), "grad_f2");
        }
      }
    }
  }
}

MSFNET_TEST_MAIN()
