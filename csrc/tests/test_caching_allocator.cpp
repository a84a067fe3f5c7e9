// The caching CPU allocator: once installed, torch's CPU tensors of at least
// kCachedBlockMin bytes come from it and a freed block serves the next request
// of its size class; smaller ones stay the default allocator's; the bytes
// mapped stay within 9/8 of the peak in use; release gives the cache back.
// Tests run in order in one process (the allocator is process-wide).
#include "caching_allocator.h"

#include <ATen/ATen.h>
#include <c10/core/CPUAllocator.h>

#include "test_harness.h"

using namespace msfnet_test;
using msfnet_caffe::caching_cpu_allocator_stats;

namespace {

constexpr int64_t kMiB = int64_t{1} << 20;

at::Tensor floats(int64_t bytes) { return at::empty({bytes / 4}, at::kFloat); }

}  // namespace

TEST(installs_once) {
  EXPECT_TRUE(!msfnet_caffe::caching_cpu_allocator_installed());
  EXPECT_TRUE(msfnet_caffe::install_caching_cpu_allocator());
  EXPECT_TRUE(msfnet_caffe::caching_cpu_allocator_installed());
  EXPECT_TRUE(!msfnet_caffe::install_caching_cpu_allocator());  // already
}

TEST(a_freed_large_block_serves_the_next_request_of_its_class) {
  auto before = caching_cpu_allocator_stats();
  void* first;
  {
    at::Tensor a = floats(8 * kMiB);
    first = a.data_ptr();
    a.fill_(1.0f);
  }
  at::Tensor b = floats(8 * kMiB - 4096);  // the same class (8 MiB rounded up by 1/32 of 8 MiB)
  EXPECT_TRUE(b.data_ptr() == first);
  auto after = caching_cpu_allocator_stats();
  EXPECT_EQ(after.misses - before.misses, 1);
  EXPECT_EQ(after.hits - before.hits, 1);
  EXPECT_EQ(after.in_use_bytes - before.in_use_bytes, 8 * kMiB);
}

TEST(small_blocks_stay_with_the_default_allocator) {
  auto before = caching_cpu_allocator_stats();
  at::Tensor small = floats(kMiB - 4);
  small.fill_(2.0f);
  auto after = caching_cpu_allocator_stats();
  EXPECT_EQ(after.hits + after.misses + after.trims + after.grows,
            before.hits + before.misses + before.trims + before.grows);
  EXPECT_EQ(after.in_use_bytes, before.in_use_bytes);
}

TEST(raw_allocate_and_raw_deallocate_take_both_kinds) {
  c10::Allocator* allocator = c10::GetCPUAllocator();
  void* large = allocator->raw_allocate(4 * kMiB);
  void* small = allocator->raw_allocate(100);
  EXPECT_TRUE(large != nullptr && small != nullptr);
  auto in_use = caching_cpu_allocator_stats().in_use_bytes;
  allocator->raw_deallocate(large);
  allocator->raw_deallocate(small);
  EXPECT_EQ(caching_cpu_allocator_stats().in_use_bytes, in_use - 4 * kMiB);
}

TEST(the_mapped_bytes_stay_within_nine_eighths_of_the_peak_in_use) {
  msfnet_caffe::release_cached_cpu_blocks();
  // Rounds of different sizes, each freed before the next: a cache that kept every size would map their sum.
  for (int round = 0; round < 3; ++round) {
    for (int64_t mib = 2; mib <= 40; mib += 3) {
      at::Tensor t = floats(mib * kMiB);
      t.fill_(static_cast<float>(mib));
      EXPECT_NEAR(t[0].item<float>(), static_cast<float>(mib), 0.0);
      auto s = caching_cpu_allocator_stats();
      EXPECT_TRUE(s.mapped_bytes <= s.peak_in_use_bytes + s.peak_in_use_bytes / 8);
      EXPECT_EQ(s.mapped_bytes, s.in_use_bytes + s.cached_bytes);
    }
  }
}

TEST(a_larger_cached_block_is_trimmed_and_a_smaller_one_grown_past_the_limit) {
  msfnet_caffe::release_cached_cpu_blocks();
  auto start = caching_cpu_allocator_stats();
  {
    at::Tensor big = floats(64 * kMiB);  // the peak in use is now at least 64 MiB
  }
  // With 64 MiB cached, 32 MiB + another 64 MiB in use go past 9/8 of the peak: the cached 64 MiB block's head
  // serves the first request.
  {
    at::Tensor half = floats(32 * kMiB);
    at::Tensor full = floats(64 * kMiB);
    half.fill_(1.0f);
    full.fill_(2.0f);
    EXPECT_NEAR(half.sum().item<double>() + full.sum().item<double>(), 8.0 * kMiB + 32.0 * kMiB, 0.0);
  }
  auto after = caching_cpu_allocator_stats();
  EXPECT_TRUE(after.trims + after.grows > start.trims + start.grows);
  EXPECT_TRUE(after.mapped_bytes <= after.peak_in_use_bytes + after.peak_in_use_bytes / 8);
}

TEST(release_gives_every_cached_block_back) {
  { at::Tensor t = floats(16 * kMiB); }
  auto before = caching_cpu_allocator_stats();
  EXPECT_TRUE(before.cached_bytes >= 16 * kMiB);
  int64_t released = msfnet_caffe::release_cached_cpu_blocks();
  auto after = caching_cpu_allocator_stats();
  EXPECT_EQ(released, before.cached_bytes);
  EXPECT_EQ(after.cached_bytes, 0);
  EXPECT_EQ(after.mapped_bytes, after.in_use_bytes);
}

MSFNET_TEST_MAIN()
