// A minimal unit-test harness for the C++ tests (no GoogleTest available).
//
//   TEST(name) { EXPECT_TRUE(...); EXPECT_EQ(a, b); EXPECT_NEAR(a, b, tol);
//                EXPECT_THROWS(statement, ExceptionType, "substring", ...); }
//   MSFNET_TEST_MAIN()
//
// Each TEST runs in registration order; a failed expectation is reported with
// file, line and the active Context strings and the test goes on. An
// exception escaping a test fails it. The executable returns non-zero when any
// test failed, which is what ctest looks at. `./test_x substring` runs only
// the tests whose name contains `substring`.
#pragma once

#include <chrono>
#include <cstdio>
#include <cstring>
#include <exception>
#include <sstream>
#include <string>
#include <vector>

namespace msfnet_test {

struct TestCase {
  const char* name;
  void (*fn)();
};

inline std::vector<TestCase>& registry() {
  static std::vector<TestCase> tests;
  return tests;
}

struct Registrar {
  Registrar(const char* name, void (*fn)()) { registry().push_back({name, fn}); }
};

struct State {
  int failures = 0;         // in the running test
  int reported = 0;         // failures printed in the running test
  int expectations = 0;     // in the running test
  std::vector<std::string> context;
};

inline State& state() {
  static State s;
  return s;
}

// Printed failures per test; the remaining ones are only counted.
constexpr int kMaxReportedFailures = 25;

// RAII: adds a line of context (a configuration, a dtype) to every failure
// reported while it lives.
class Context {
 public:
  explicit Context(std::string text) { state().context.push_back(std::move(text)); }
  ~Context() { state().context.pop_back(); }
  Context(const Context&) = delete;
  Context& operator=(const Context&) = delete;
};

inline void record_pass() { ++state().expectations; }

inline void record_failure(const char* file, int line, const std::string& message) {
  State& s = state();
  ++s.expectations;
  ++s.failures;
  if (++s.reported > kMaxReportedFailures) return;
  std::fprintf(stderr, "  FAILED %s:%d: %s\n", file, line, message.c_str());
  for (const std::string& c : s.context) std::fprintf(stderr, "    in: %s\n", c.c_str());
}

template <typename T>
std::string to_string(const T& v) {
  std::ostringstream os;
  os.precision(17);
  os << v;
  return os.str();
}

inline bool contains(const std::string& haystack, const char* needle) {
  return haystack.find(needle) != std::string::npos;
}

inline int run_all(int argc, char** argv) {
  const char* filter = argc > 1 ? argv[1] : nullptr;
  int failed_tests = 0, run = 0;
  const auto start_all = std::chrono::steady_clock::now();
  for (const TestCase& t : registry()) {
    if (filter && std::strstr(t.name, filter) == nullptr) continue;
    ++run;
    State& s = state();
    s.failures = s.reported = s.expectations = 0;
    s.context.clear();
    std::fprintf(stderr, "[ RUN  ] %s\n", t.name);
    const auto start = std::chrono::steady_clock::now();
    try {
      t.fn();
    } catch (const std::exception& e) {
      record_failure(__FILE__, __LINE__,
                     std::string("unexpected exception escaped the test: ") + e.what());
    } catch (...) {
      record_failure(__FILE__, __LINE__, "unexpected non-std exception escaped the test");
    }
    const double ms = std::chrono::duration<double, std::milli>(
                          std::chrono::steady_clock::now() - start)
                          .count();
    if (s.failures > 0) {
      ++failed_tests;
      std::fprintf(stderr, "[ FAIL ] %s: %d of %d expectations failed (%.0f ms)\n", t.name,
                   s.failures, s.expectations, ms);
    } else {
      std::fprintf(stderr, "[  OK  ] %s: %d expectations (%.0f ms)\n", t.name,
                   s.expectations, ms);
    }
  }
  const double total_ms = std::chrono::duration<double, std::milli>(
                              std::chrono::steady_clock::now() - start_all)
                              .count();
  std::fprintf(stderr, "%d of %d tests passed (%.0f ms)\n", run - failed_tests, run, total_ms);
  if (run == 0) {
    std::fprintf(stderr, "no test matched\n");
    return 1;
  }
  return failed_tests == 0 ? 0 : 1;
}

}  // namespace msfnet_test

#define MSFNET_TEST_CONCAT_(a, b) a##b
#define MSFNET_TEST_CONCAT(a, b) MSFNET_TEST_CONCAT_(a, b)

#define TEST(name)                                                             \
  static void name();                                                          \
  static ::msfnet_test::Registrar MSFNET_TEST_CONCAT(name, _registrar)(#name,  \
                                                                       &name); \
  static void name()

#define MSFNET_TEST_MAIN() \
  int main(int argc, char** argv) { return ::msfnet_test::run_all(argc, argv); }

#define EXPECT_TRUE(cond)                                                     \
  do {                                                                        \
    if (cond) {                                                               \
      ::msfnet_test::record_pass();                                           \
    } else {                                                                  \
      ::msfnet_test::record_failure(__FILE__, __LINE__, "expected " #cond);   \
    }                                                                         \
  } while (0)

// EXPECT_TRUE with an extra message (any expression streamable to ostream).
#define EXPECT_TRUE_MSG(cond, msg)                                            \
  do {                                                                        \
    if (cond) {                                                               \
      ::msfnet_test::record_pass();                                           \
    } else {                                                                  \
      std::ostringstream msfnet_os_;                                          \
      msfnet_os_ << "expected " #cond ": " << msg;                            \
      ::msfnet_test::record_failure(__FILE__, __LINE__, msfnet_os_.str());    \
    }                                                                         \
  } while (0)

#define EXPECT_EQ(a, b)                                                       \
  do {                                                                        \
    const auto& msfnet_a_ = (a);                                              \
    const auto& msfnet_b_ = (b);                                              \
    if (msfnet_a_ == msfnet_b_) {                                             \
      ::msfnet_test::record_pass();                                           \
    } else {                                                                  \
      ::msfnet_test::record_failure(                                          \
          __FILE__, __LINE__,                                                 \
          "expected " #a " == " #b ", got " +                                 \
              ::msfnet_test::to_string(msfnet_a_) + " vs " +                  \
              ::msfnet_test::to_string(msfnet_b_));                           \
    }                                                                         \
  } while (0)

#define EXPECT_NEAR(a, b, tol)                                                \
  do {                                                                        \
    const double msfnet_a_ = static_cast<double>(a);                          \
    const double msfnet_b_ = static_cast<double>(b);                          \
    const double msfnet_d_ =                                                  \
        msfnet_a_ > msfnet_b_ ? msfnet_a_ - msfnet_b_ : msfnet_b_ - msfnet_a_; \
    if (msfnet_d_ <= static_cast<double>(tol)) {                              \
      ::msfnet_test::record_pass();                                           \
    } else {                                                                  \
      ::msfnet_test::record_failure(                                          \
          __FILE__, __LINE__,                                                 \
          "expected |" #a " - " #b "| <= " #tol ", got " +                    \
              ::msfnet_test::to_string(msfnet_a_) + " vs " +                  \
              ::msfnet_test::to_string(msfnet_b_));                           \
    }                                                                         \
  } while (0)

// `statement` must throw exactly `exc_type` (or a subclass of it) whose
// message (what()) contains every one of the given substrings.
#define EXPECT_THROWS(statement, exc_type, ...)                                \
  do {                                                                         \
    const char* msfnet_needles_[] = {__VA_ARGS__};                             \
    bool msfnet_ok_ = false;                                                   \
    std::string msfnet_why_;                                                   \
    try {                                                                      \
      statement;                                                               \
      msfnet_why_ = "nothing was thrown";                                      \
    } catch (const exc_type& e) {                                              \
      const std::string msfnet_msg_ = e.what();                                \
      msfnet_ok_ = true;                                                       \
      for (const char* n : msfnet_needles_) {                                  \
        if (!::msfnet_test::contains(msfnet_msg_, n)) {                        \
          msfnet_ok_ = false;                                                  \
          msfnet_why_ += std::string("message lacks '") + n + "'; ";           \
        }                                                                      \
      }                                                                        \
      if (!msfnet_ok_) msfnet_why_ += "message: " + msfnet_msg_;               \
    } catch (const std::exception& e) {                                        \
      msfnet_why_ = std::string("threw another exception type: ") + e.what();  \
    } catch (...) {                                                            \
      msfnet_why_ = "threw a non-std exception";                               \
    }                                                                          \
    if (msfnet_ok_) {                                                          \
      ::msfnet_test::record_pass();                                            \
    } else {                                                                   \
      ::msfnet_test::record_failure(                                           \
          __FILE__, __LINE__,                                                  \
          "expected " #statement " to throw " #exc_type ": " + msfnet_why_);   \
    }                                                                          \
  } while (0)
