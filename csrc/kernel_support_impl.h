// Helpers of the ISA-specific kernels. Included, after the kernels' own
// declaration headers and inside a target pragma, by cpu_kernels_<isa>.cpp,
// which first defines
//   MSFNET_CAFFE_ISA_NAMESPACE  namespace of this copy (isa_generic, ...)
//   MSFNET_CAFFE_VECTOR_BYTES   vector register width in bytes
// Everything here and in the *_kernels_impl.h files has internal linkage or
// lives in the ISA namespace and uses no std:: templates, so no inline
// function compiled for a wider ISA can be picked by the linker for code that
// runs on a narrower one.
#ifndef MSFNET_CAFFE_ISA_NAMESPACE
#error "define MSFNET_CAFFE_ISA_NAMESPACE before including this file"
#endif
#define MSFNET_CAFFE_KERNEL_SUPPORT_IMPL 1

namespace msfnet_caffe {
namespace MSFNET_CAFFE_ISA_NAMESPACE {
namespace {

constexpr int kVectorBytes = MSFNET_CAFFE_VECTOR_BYTES;

template <typename T>
struct VectorOf;
template <>
struct VectorOf<float> {
  typedef float type __attribute__((vector_size(kVectorBytes)));
};
template <>
struct VectorOf<double> {
  typedef double type __attribute__((vector_size(kVectorBytes)));
};

template <typename V, typename T>
inline V load(const T* p) {
  V v;
  __builtin_memcpy(&v, p, sizeof(V));
  return v;
}

template <typename V, typename T>
inline void store(T* p, V v) {
  __builtin_memcpy(p, &v, sizeof(V));
}

template <typename V>
inline V vector_abs(V v) {
  return v < 0 ? -v : v;
}

// sign(v) in {-1, 0, 1}; the derivative of |v| that Caffe's SUBTRACT uses.
template <typename V>
inline V vector_sign(V v) {
  const V zero = {};
  return v > 0 ? zero + 1 : (v < 0 ? zero - 1 : zero);
}

template <typename T>
inline T scalar_abs(T v) {
  return v < 0 ? -v : v;
}

inline int64_t min_i64(int64_t a, int64_t b) { return a < b ? a : b; }
inline int64_t max_i64(int64_t a, int64_t b) { return a > b ? a : b; }
// Floor and ceiling of a / b for b > 0 and any sign of a.
inline int64_t floor_div(int64_t a, int64_t b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }
inline int64_t ceil_div(int64_t a, int64_t b) { return -floor_div(-a, b); }
inline int64_t round_up(int64_t v, int64_t m) { return (v + m - 1) / m * m; }

// Streaming (non-temporal) stores of whole vectors where x86 has them. Kernel
// outputs are much larger than the caches and are not read again by the same
// kernel, so writing them through the cache would first read every line
// (write-allocate) and double their memory traffic. Callers finish with
// streaming_fence() so the stores are ordered before other threads read.
#if defined(__x86_64__)
#if MSFNET_CAFFE_VECTOR_BYTES == 64
inline void stream(float* p, VectorOf<float>::type v) { _mm512_stream_ps(p, (__m512)v); }
inline void stream(double* p, VectorOf<double>::type v) { _mm512_stream_pd(p, (__m512d)v); }
#elif MSFNET_CAFFE_VECTOR_BYTES == 32
inline void stream(float* p, VectorOf<float>::type v) { _mm256_stream_ps(p, (__m256)v); }
inline void stream(double* p, VectorOf<double>::type v) { _mm256_stream_pd(p, (__m256d)v); }
#else
inline void stream(float* p, VectorOf<float>::type v) { _mm_stream_ps(p, (__m128)v); }
inline void stream(double* p, VectorOf<double>::type v) { _mm_stream_pd(p, (__m128d)v); }
#endif
inline void streaming_fence() { _mm_sfence(); }
#else
template <typename T, typename V>
inline void stream(T* p, V v) {
  store(p, v);
}
inline void streaming_fence() {}
#endif

// dst[i] = scale * src[i] (|.| when take_abs) for i < count, streaming the
// aligned middle of dst.
template <typename T>
void write_scaled_row(T* dst, const T* src, int64_t count, T scale, bool take_abs) {
  typedef typename VectorOf<T>::type V;
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  int64_t i = 0;
  for (; i < count && reinterpret_cast<uintptr_t>(dst + i) % kVectorBytes != 0; ++i) {
    const T v = src[i] * scale;
    dst[i] = take_abs ? scalar_abs(v) : v;
  }
  for (; i + lanes <= count; i += lanes) {
    const V v = load<V>(src + i) * scale;
    stream(dst + i, take_abs ? vector_abs(v) : v);
  }
  for (; i < count; ++i) {
    const T v = src[i] * scale;
    dst[i] = take_abs ? scalar_abs(v) : v;
  }
}

// dst[i] = a[i] + b[i] for i < count, streaming the aligned middle of dst.
template <typename T>
void write_sum_row(T* dst, const T* a, const T* b, int64_t count) {
  typedef typename VectorOf<T>::type V;
  constexpr int64_t lanes = kVectorBytes / sizeof(T);
  int64_t i = 0;
  for (; i < count && reinterpret_cast<uintptr_t>(dst + i) % kVectorBytes != 0; ++i) {
    dst[i] = a[i] + b[i];
  }
  for (; i + lanes <= count; i += lanes) stream(dst + i, load<V>(a + i) + load<V>(b + i));
  for (; i < count; ++i) dst[i] = a[i] + b[i];
}

// Zero-initialised scratch memory, owned by one kernel call.
template <typename T>
struct Scratch {
  explicit Scratch(int64_t size) : data(new T[size > 0 ? size : 1]()) {}
  ~Scratch() { delete[] data; }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
  T* data;
};

}  // namespace
}  // namespace MSFNET_CAFFE_ISA_NAMESPACE
}  // namespace msfnet_caffe
