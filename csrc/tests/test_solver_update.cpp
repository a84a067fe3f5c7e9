// The fused solver update: SGD and Adam against the same arithmetic spelled
// out in ATen operations (one rounding per operation, the float32 root as the
// float64 root rounded, as the Python reference path does it), every rule on
// every instruction set and thread count giving the same bits, and the
// argument checks. tests/test_solver_fused_update.py compares every rule with
// the Python reference path itself.
#include "test_util.h"

#include <cmath>
#include <limits>
#include <vector>

using namespace msfnet_test;

namespace {

const char* const kRules[] = {"SGD", "Nesterov", "AdaGrad", "RMSProp", "AdaDelta", "Adam"};

bool has_two_histories(const std::string& rule) { return rule == "AdaDelta" || rule == "Adam"; }

// Sizes around the vector widths (4, 8, 16 floats) and across the kernel's
// 32768-element tasks.
const int64_t kSizes[] = {0, 1, 3, 4, 5, 7, 8, 9, 15, 16, 17, 31, 33, 100, 32768 * 2 + 13};

struct UpdateState {
  at::Tensor weight, diff, history, history2;

  UpdateState clone() const {
    return {weight.clone(), diff.clone(), history.clone(),
            history2.defined() ? history2.clone() : at::Tensor()};
  }
};

UpdateState random_state(int64_t count, bool two_histories, uint64_t seed) {
  at::manual_seed(seed);
  UpdateState s;
  s.weight = at::randn({count});
  s.diff = at::randn({count});
  s.history = at::randn({count}).abs();  // AdaGrad / RMSProp / AdaDelta histories are sums of squares
  if (two_histories) s.history2 = at::randn({count}).abs();
  return s;
}

// L2, local decay 0.01, iter_size 2; rate 0.05 (Adam: times a correction).
constexpr float kDecay = 0.01f, kScale = 0.5f, kRate = 0.05f;

void run_fused(const std::string& rule, UpdateState& s) {
  std::vector<at::Tensor> second;
  if (s.history2.defined()) second.push_back(s.history2);
  msfnet_caffe::solver_update_cpu({s.weight}, {s.diff}, {s.history}, second, rule, "L2", kScale,
                                  {kDecay}, {kRate}, 0.9, 0.999, 0.98, 1e-8);
}

at::Tensor regularized(const UpdateState& s) {
  return at::add(at::mul(s.diff, kScale), at::mul(s.weight, kDecay));
}

at::Tensor float32_sqrt(const at::Tensor& x) { return at::sqrt(x.to(at::kDouble)).to(at::kFloat); }

}  // namespace

TEST(solver_update_sgd_matches_aten_arithmetic) {
  for (int64_t count : kSizes) {
    Context ctx("count " + std::to_string(count));
    UpdateState fused = random_state(count, false, 1);
    const UpdateState start = fused.clone();
    run_fused("SGD", fused);
    const at::Tensor g = regularized(start);
    const at::Tensor h = at::add(at::mul(start.history, 0.9f), at::mul(g, kRate));
    EXPECT_IDENTICAL(fused.history, h, "history");
    EXPECT_IDENTICAL(fused.diff, h, "update value");
    EXPECT_IDENTICAL(fused.weight, at::sub(start.weight, h), "weight");
  }
}

TEST(solver_update_adam_matches_aten_arithmetic) {
  const float beta1 = 0.9f, beta2 = 0.999f;
  for (int64_t count : kSizes) {
    Context ctx("count " + std::to_string(count));
    UpdateState fused = random_state(count, true, 2);
    const UpdateState start = fused.clone();
    run_fused("Adam", fused);
    const at::Tensor g = regularized(start);
    const at::Tensor m = at::add(at::mul(start.history, beta1), at::mul(g, 1.0f - beta1));
    const at::Tensor v =
        at::add(at::mul(start.history2, beta2), at::mul(at::mul(g, g), 1.0f - beta2));
    const at::Tensor update = at::mul(at::div(m, at::add(float32_sqrt(v), 1e-8f)), kRate);
    EXPECT_IDENTICAL(fused.history, m, "m");
    EXPECT_IDENTICAL(fused.history2, v, "v");
    EXPECT_IDENTICAL(fused.diff, update, "update value");
    EXPECT_IDENTICAL(fused.weight, at::sub(start.weight, update), "weight");
  }
}

TEST(solver_update_same_bits_on_every_isa_and_thread_count) {
  for (const char* rule : kRules) {
    for (int64_t count : kSizes) {
      const UpdateState start = random_state(count, has_two_histories(rule), 3);
      UpdateState expected = start.clone();
      {
        IsaScope isa("generic");
        ThreadsScope threads(1);
        run_fused(rule, expected);
      }
      for (const std::string& isa : available_isas()) {
        for (int threads : {1, 2, 3}) {
          Context ctx(std::string(rule) + " count " + std::to_string(count) + " isa " + isa +
                      " threads " + std::to_string(threads));
          IsaScope isa_scope(isa);
          ThreadsScope thread_scope(threads);
          UpdateState got = start.clone();
          run_fused(rule, got);
          EXPECT_IDENTICAL(got.weight, expected.weight, "weight");
          EXPECT_IDENTICAL(got.diff, expected.diff, "update value");
          EXPECT_IDENTICAL(got.history, expected.history, "history");
          if (has_two_histories(rule)) EXPECT_IDENTICAL(got.history2, expected.history2, "history2");
        }
      }
    }
  }
}

// Several parameters in one call: the same bits as one call each.
TEST(solver_update_one_call_for_many_parameters) {
  const int64_t counts[] = {40000, 0, 7, 70001, 1};
  std::vector<UpdateState> together, alone;
  for (int64_t count : counts) together.push_back(random_state(count, true, 4 + count));
  for (const UpdateState& s : together) alone.push_back(s.clone());
  std::vector<at::Tensor> w, g, m, v;
  for (const UpdateState& s : together) {
    w.push_back(s.weight);
    g.push_back(s.diff);
    m.push_back(s.history);
    v.push_back(s.history2);
  }
  const std::vector<double> decays{0.0, 0.01, 0.02, 0.0, 0.03}, rates{0.1, 0.2, 0.3, 0.4, 0.5};
  ThreadsScope threads(2);
  msfnet_caffe::solver_update_cpu(w, g, m, v, "Adam", "L1", 0.5, decays, rates, 0.9, 0.999, 0, 1e-8);
  for (size_t i = 0; i < alone.size(); ++i) {
    Context ctx("parameter " + std::to_string(i));
    UpdateState& s = alone[i];
    msfnet_caffe::solver_update_cpu({s.weight}, {s.diff}, {s.history}, {s.history2}, "Adam", "L1",
                                    0.5, {decays[i]}, {rates[i]}, 0.9, 0.999, 0, 1e-8);
    EXPECT_IDENTICAL(together[i].weight, s.weight, "weight");
    EXPECT_IDENTICAL(together[i].diff, s.diff, "update value");
    EXPECT_IDENTICAL(together[i].history, s.history, "m");
    EXPECT_IDENTICAL(together[i].history2, s.history2, "v");
  }
}

TEST(solver_update_argument_checks) {
  const at::Tensor w = at::zeros({2, 3});
  auto call = [](const at::Tensor& weight, const at::Tensor& diff, const at::Tensor& history,
                 std::vector<at::Tensor> histories2, const std::string& rule,
                 const std::string& regularization = "L2") {
    msfnet_caffe::solver_update_cpu({weight}, {diff}, {history}, histories2, rule, regularization,
                                    1, {0.0}, {0.1}, 0.9, 0.999, 0, 1e-8);
  };
  const at::Tensor z = at::zeros({2, 3});
  EXPECT_THROWS(call(w, z.clone(), z.clone(), {}, "Adagrad"), c10::ValueError, "solver_update_",
                "rule", "Adagrad");
  EXPECT_THROWS(call(w, z.clone(), z.clone(), {}, "SGD", "L3"), c10::ValueError, "regularization",
                "L3");
  EXPECT_THROWS(call(w, z.to(at::kDouble), z.clone(), {}, "SGD"), c10::TypeError, "diffs[0]",
                "float32", "Double");
  EXPECT_THROWS(call(w, at::zeros({3, 2}), z.clone(), {}, "SGD"), c10::ValueError, "diffs[0]",
                "weights[0]'s shape", "[3, 2]");
  EXPECT_THROWS(call(w, at::zeros({3, 2}).t(), z.clone(), {}, "SGD"), c10::ValueError, "diffs[0]",
                "contiguous", "strides");
  EXPECT_THROWS(call(w, w, z.clone(), {}, "SGD"), c10::ValueError, "diffs[0]", "weights[0]",
                "share memory");
  EXPECT_THROWS(call(w, z.clone(), z.clone(), {}, "Adam"), c10::ValueError, "Adam", "histories2",
                "one entry per parameter");
  EXPECT_THROWS(call(w, z.clone(), z.clone(), {z.clone()}, "SGD"), c10::ValueError, "SGD",
                "histories2", "empty");
  const at::Tensor h = z.clone();
  EXPECT_THROWS(call(w, z.clone(), h, {h}, "AdaDelta"), c10::ValueError, "histories2[0]",
                "histories[0]", "share memory");
  EXPECT_THROWS(call(at::Tensor(), z.clone(), z.clone(), {}, "SGD"), c10::ValueError, "weights[0]",
                "undefined");
  EXPECT_THROWS(msfnet_caffe::solver_update_cpu({w}, {z.clone()}, {z.clone()}, {}, "SGD", "L2", 1,
                                                {0.0, 0.0}, {0.1}, 0.9, 0, 0, 0),
                c10::ValueError, "one entry per parameter", "got 1, 1, 1, 2 and 1");
  // Across parameters: the second weight is a view into the first.
  const at::Tensor big = at::zeros({8});
  EXPECT_THROWS(msfnet_caffe::solver_update_cpu(
                    {big, big.slice(0, 2, 4)}, {at::zeros({8}), at::zeros({2})},
                    {at::zeros({8}), at::zeros({2})}, {}, "SGD", "L2", 1, {0.0, 0.0}, {0.1, 0.1},
                    0.9, 0, 0, 0),
                c10::ValueError, "weights[1]", "weights[0]", "share memory");
}

MSFNET_TEST_MAIN()
