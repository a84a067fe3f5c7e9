// One instruction set's copy of the fused solver update's range kernels.
// Included by solver_update_kernels.cpp once per ISA, inside that ISA's target
// pragma, after it defines
//   MSFNET_CAFFE_ISA_NAMESPACE  namespace of this copy (isa_generic, ...)
//   MSFNET_CAFFE_VECTOR_BYTES   vector register width in bytes
// Everything here has internal linkage or lives in the ISA namespace, so no
// function compiled for a wider ISA can stand in for a narrower one's.
//
// Bit-for-bit agreement with the Python reference path rests on three things:
// the operations and their order are those of msfnet_caffe/solver (each
// commented line names the reference expression it mirrors); no product is
// fused into a following sum (the translation unit turns contraction off:
// see solver_update_kernels.cpp); and the float32 square root is the
// correctly rounded IEEE one (sqrtss / sqrtps), which is what the reference's
// float64 root rounded to float32 gives.
#ifndef MSFNET_CAFFE_ISA_NAMESPACE
#error "define MSFNET_CAFFE_ISA_NAMESPACE before including this file"
#endif

namespace msfnet_caffe {
namespace MSFNET_CAFFE_ISA_NAMESPACE {
namespace {

typedef float FloatVector __attribute__((vector_size(MSFNET_CAFFE_VECTOR_BYTES)));
constexpr int64_t kLanes = MSFNET_CAFFE_VECTOR_BYTES / sizeof(float);

inline FloatVector load_vector(const float* p) {
  FloatVector v;
  __builtin_memcpy(&v, p, sizeof(v));
  return v;
}

inline void store_vector(float* p, FloatVector v) { __builtin_memcpy(p, &v, sizeof(v)); }

inline float square_root(float x) { return __builtin_sqrtf(x); }

inline FloatVector square_root(FloatVector x) {
#if defined(__x86_64__) && MSFNET_CAFFE_VECTOR_BYTES == 64
  // The masked form with every lane selected: GCC 12's _mm512_sqrt_ps starts
  // from an undefined vector and warns (-Wmaybe-uninitialized).
  return (FloatVector)_mm512_mask_sqrt_ps((__m512)x, (__mmask16)0xFFFF, (__m512)x);
#elif defined(__x86_64__) && MSFNET_CAFFE_VECTOR_BYTES == 32
  return (FloatVector)_mm256_sqrt_ps((__m256)x);
#elif defined(__x86_64__) && MSFNET_CAFFE_VECTOR_BYTES == 16
  return (FloatVector)_mm_sqrt_ps((__m128)x);
#else
  for (int64_t lane = 0; lane < kLanes; ++lane) x[lane] = __builtin_sqrtf(x[lane]);
  return x;
#endif
}

// torch.sign's values: 1, -1, and +0 for +-0 and NaN.
inline float sign_of(float w) { return w > 0 ? 1.0f : (w < 0 ? -1.0f : 0.0f); }

inline FloatVector sign_of(FloatVector w) {
  const FloatVector zero = {};
  return w > 0 ? zero + 1.0f : (w < 0 ? zero - 1.0f : zero);
}

// The float32 constants the rules derive from the SolverParameter fields,
// each computed as update_rules.py computes it (np.float32 arithmetic).
struct RuleConstants {
  float momentum, keep;         // m and 1 - m
  float momentum2, keep2;       // Adam's beta2 and 1 - beta2
  float rms_decay, rms_keep;    // RMSProp's decay and 1 - decay
  float nesterov_current;       // 1 + m
  float nesterov_previous;      // -m
};

inline RuleConstants rule_constants(const SolverUpdateArguments& a) {
  RuleConstants c;
  c.momentum = a.momentum;
  c.keep = 1.0f - a.momentum;
  c.momentum2 = a.momentum2;
  c.keep2 = 1.0f - a.momentum2;
  c.rms_decay = a.rms_decay;
  c.rms_keep = 1.0f - a.rms_decay;
  c.nesterov_current = 1.0f + a.momentum;
  c.nesterov_previous = -a.momentum;
  return c;
}

// One element (Lane = float) or one vector of elements (Lane = FloatVector):
// w, g (in: the diff; out: the update value), h1, h2 (the histories).
template <SolverRule rule, typename Lane>
inline void update_lanes(const SolverUpdateArguments& a, const RuleConstants& c, Lane& w,
                         Lane& g, Lane& h1, Lane& h2) {
  // Solver.apply_update: diff.mul_(1 / iter_size) when iter_size != 1.
  if (a.scale_diff) g = g * a.diff_scale;
  // Solver._regularize: diff.add_(w * local_decay) or diff.add_(sign(w) * local_decay).
  if (a.regularization == SolverRegularization::kL2) {
    g = g + w * a.local_decay;
  } else if (a.regularization == SolverRegularization::kL1) {
    g = g + sign_of(w) * a.local_decay;
  }
  Lane update;
  if constexpr (rule == SolverRule::kSgd) {
    // _axpby(local_rate, diff, momentum, h): h = h * m + diff * rate; the update is h.
    h1 = h1 * c.momentum + g * a.local_rate;
    update = h1;
  } else if constexpr (rule == SolverRule::kNesterov) {
    // h' = h * m + diff * rate; update = h * (-m) + h' * (1 + m).
    const Lane previous = h1;
    h1 = h1 * c.momentum + g * a.local_rate;
    update = previous * c.nesterov_previous + h1 * c.nesterov_current;
  } else if constexpr (rule == SolverRule::kAdaGrad) {
    // h += diff * diff; update = (diff / (sqrt(h) + delta)) * rate.
    h1 = h1 + g * g;
    update = (g / (square_root(h1) + a.delta)) * a.local_rate;
  } else if constexpr (rule == SolverRule::kRmsProp) {
    // h = h * decay + (diff * diff) * (1 - decay); update as AdaGrad's.
    h1 = h1 * c.rms_decay + (g * g) * c.rms_keep;
    update = (g / (square_root(h1) + a.delta)) * a.local_rate;
  } else if constexpr (rule == SolverRule::kAdaDelta) {
    // gradients h1 = h1 * m + (diff * diff) * (1 - m);
    // step = diff * sqrt((h2 + delta) / (h1 + delta));
    // updates h2 = h2 * m + (step * step) * (1 - m); update = step * rate.
    h1 = h1 * c.momentum + (g * g) * c.keep;
    const Lane step = g * square_root((h2 + a.delta) / (h1 + a.delta));
    h2 = h2 * c.momentum + (step * step) * c.keep;
    update = step * a.local_rate;
  } else {
    static_assert(rule == SolverRule::kAdam, "a rule without a kernel");
    // m = m * beta1 + diff * (1 - beta1); v = v * beta2 + (diff * diff) * (1 - beta2);
    // update = (m / (sqrt(v) + delta)) * (rate * correction).
    h1 = h1 * c.momentum + g * c.keep;
    h2 = h2 * c.momentum2 + (g * g) * c.keep2;
    update = (h1 / (square_root(h2) + a.delta)) * a.local_rate;
  }
  g = update;
  // Net::Update: w -= update.
  w = w - update;
}

constexpr bool uses_second_history(SolverRule rule) {
  return rule == SolverRule::kAdaDelta || rule == SolverRule::kAdam;
}

template <SolverRule rule>
void update_range(const SolverUpdateArguments& a, int64_t begin, int64_t end) {
  const RuleConstants c = rule_constants(a);
  constexpr bool two_histories = uses_second_history(rule);
  int64_t i = begin;
  for (; i + kLanes <= end; i += kLanes) {
    FloatVector w = load_vector(a.weight + i), g = load_vector(a.diff + i),
                h1 = load_vector(a.history + i), h2 = {};
    if constexpr (two_histories) h2 = load_vector(a.history2 + i);
    update_lanes<rule>(a, c, w, g, h1, h2);
    store_vector(a.weight + i, w);
    store_vector(a.diff + i, g);
    store_vector(a.history + i, h1);
    if constexpr (two_histories) store_vector(a.history2 + i, h2);
  }
  for (; i < end; ++i) {
    float w = a.weight[i], g = a.diff[i], h1 = a.history[i], h2 = 0.0f;
    if constexpr (two_histories) h2 = a.history2[i];
    update_lanes<rule>(a, c, w, g, h1, h2);
    a.weight[i] = w;
    a.diff[i] = g;
    a.history[i] = h1;
    if constexpr (two_histories) a.history2[i] = h2;
  }
}

}  // namespace

const SolverUpdateKernelSet& solver_update_kernel_set() {
  static const SolverUpdateKernelSet set = {{
      &update_range<SolverRule::kSgd>,
      &update_range<SolverRule::kNesterov>,
      &update_range<SolverRule::kAdaGrad>,
      &update_range<SolverRule::kRmsProp>,
      &update_range<SolverRule::kAdaDelta>,
      &update_range<SolverRule::kAdam>,
  }};
  return set;
}

}  // namespace MSFNET_CAFFE_ISA_NAMESPACE
}  // namespace msfnet_caffe
