// A caching CPU allocator for large blocks (see caching_allocator.h).
#include "caching_allocator.h"

#include <c10/core/CPUAllocator.h>
#include <c10/util/Exception.h>
#include <sys/mman.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <map>
#include <mutex>
#include <unordered_map>

namespace msfnet_caffe {
namespace {

// Sizes within 1/32 of each other share a size class: the rounding wastes at most 3.1 % of a block.
size_t round_to_class(size_t nbytes) {
  size_t power = size_t{1} << (63 - __builtin_clzll(static_cast<unsigned long long>(nbytes)));
  size_t step = power / 32;
  return (nbytes + step - 1) / step * step;
}

class CachingCpuAllocator final : public c10::Allocator {
 public:
  c10::DataPtr allocate(size_t nbytes) override {
    // Small blocks are the default allocator's, with its deleter (and its profiler reports).
    if (nbytes < kCachedBlockMin) return fallback()->allocate(nbytes);
    void* data = take(round_to_class(nbytes));
    return {data, data, &release, c10::Device(c10::DeviceType::CPU)};
  }

  // raw_deallocate may be given either kind of block: release tells them apart.
  c10::DeleterFnPtr raw_deleter() const override { return &release; }

  void copy_data(void* dest, const void* src, std::size_t count) const override {
    if (count > 0) std::memcpy(dest, src, count);
  }

  CachingAllocatorStats stats() {
    std::lock_guard<std::mutex> lock(mutex_);
    return stats_;
  }

  int64_t release_cached() {
    std::lock_guard<std::mutex> lock(mutex_);
    int64_t released = 0;
    while (!free_.empty()) released += unmap_free(free_.begin());
    return released;
  }

  static CachingCpuAllocator& instance() {
    // Never destroyed: tensors may be freed during static destruction.
    static auto* allocator = new CachingCpuAllocator();
    return *allocator;
  }

 private:
  static c10::Allocator* fallback() { return c10::GetDefaultCPUAllocator(); }

  static void release(void* data) {
    if (data == nullptr) return;
    if (!instance().give_back(data)) fallback()->raw_deleter()(data);
  }

  // A block of `size` bytes (a class size, page aligned): a cached block of its class or up to 1/8 larger (a
  // hit); else a fresh mapping while the bytes mapped stay within the limit (9/8 of the most bytes ever in use,
  // this request included); past it, the head of a larger cached block (its tail unmapped), or the largest
  // smaller cached block grown with mremap (its pages kept) after evicting as many other cached bytes. So a
  // repeated pattern of allocations (training iterations) is served from the cache, without the first-touch
  // page faults of fresh memory, and the bytes mapped stay within the limit.
  void* take(size_t size) {
    std::lock_guard<std::mutex> lock(mutex_);
    auto fit = free_.lower_bound(size);
    if (fit != free_.end() && fit->first <= size + size / 8) {
      void* data = fit->second;
      size_t block = fit->first;
      free_.erase(fit);
      stats_.cached_bytes -= block;
      ++stats_.hits;
      return hand_out(data, block);
    }
    int64_t peak = std::max(stats_.peak_in_use_bytes, stats_.in_use_bytes + static_cast<int64_t>(size));
    int64_t limit = peak + peak / 8;
    // Over the limit: the head of a larger cached block when it is at most twice the size (little of it is
    // unmapped), else the largest smaller block grown, else the head of the larger one after all. (Trimming a
    // much larger block, say an occasional workspace, would only make it fresh memory again next time.)
    bool over = stats_.mapped_bytes + static_cast<int64_t>(size) > limit;
    bool smaller_cached = !free_.empty() && free_.begin()->first < size;
    if (over && fit != free_.end() && (fit->first <= 2 * size || !smaller_cached)) {
      void* data = fit->second;
      size_t block = fit->first;
      free_.erase(fit);
      stats_.cached_bytes -= block;
      munmap(static_cast<char*>(data) + size, block - size);
      stats_.mapped_bytes -= block - size;
      stats_.unmapped_bytes += block - size;
      ++stats_.trims;
      return hand_out(data, size);
    }
#if defined(__linux__)  // mremap is Linux's
    if (over && smaller_cached) {
      // Grow the largest cached block below `size` to it (mremap keeps its pages, so only the new tail is fresh
      // memory), after unmapping as many other cached bytes as the limit asks.
      auto largest = std::prev(free_.lower_bound(size));
      void* old_data = largest->second;
      size_t old_size = largest->first;
      free_.erase(largest);
      stats_.cached_bytes -= old_size;
      stats_.mapped_bytes -= old_size;
      evict(stats_.mapped_bytes + static_cast<int64_t>(size) - limit);
      void* data = mremap(old_data, old_size, size, MREMAP_MAYMOVE);
      if (data != MAP_FAILED) {
        stats_.mapped_bytes += size;
        ++stats_.grows;
        return hand_out(data, size);
      }
      munmap(old_data, old_size);
      stats_.unmapped_bytes += old_size;
    }
#endif
    evict(stats_.mapped_bytes + static_cast<int64_t>(size) - limit);  // nothing to do within the limit
    void* data = mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (data == MAP_FAILED && !free_.empty()) {  // out of memory: give every cached block back, try once more
      while (!free_.empty()) unmap_free(free_.begin());
      data = mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    }
    TORCH_CHECK(data != MAP_FAILED, "msfnet_caffe caching CPU allocator: cannot map ", size, " bytes (",
                std::strerror(errno), ")");
    stats_.mapped_bytes += size;
    ++stats_.misses;
    return hand_out(data, size);
  }

  bool give_back(void* data) {
    std::lock_guard<std::mutex> lock(mutex_);
    auto found = in_use_.find(data);
    if (found == in_use_.end()) return false;
    size_t size = found->second;
    in_use_.erase(found);
    stats_.in_use_bytes -= size;
    stats_.cached_bytes += size;
    free_.emplace(size, data);
    return true;
  }

  // Every branch of take() ends here: the block is in use, and the peaks follow.
  void* hand_out(void* data, size_t size) {
    in_use_[data] = size;
    stats_.in_use_bytes += size;
    if (stats_.in_use_bytes > stats_.peak_in_use_bytes) stats_.peak_in_use_bytes = stats_.in_use_bytes;
    if (stats_.mapped_bytes > stats_.peak_mapped_bytes) stats_.peak_mapped_bytes = stats_.mapped_bytes;
    return data;
  }

  // Unmaps cached blocks of `deficit` bytes or more in all: the smallest single block that covers what is left
  // when there is one, else the largest; so few bytes are unmapped (and faulted in again when next needed).
  void evict(int64_t deficit) {
    while (deficit > 0 && !free_.empty()) {
      auto block = free_.lower_bound(static_cast<size_t>(deficit));
      if (block == free_.end()) block = std::prev(free_.end());
      deficit -= static_cast<int64_t>(unmap_free(block));
    }
  }

  size_t unmap_free(std::multimap<size_t, void*>::iterator block) {
    size_t size = block->first;
    munmap(block->second, size);
    free_.erase(block);
    stats_.cached_bytes -= size;
    stats_.mapped_bytes -= size;
    stats_.unmapped_bytes += size;
    return size;
  }

  std::mutex mutex_;
  std::multimap<size_t, void*> free_;            // cached blocks by size
  std::unordered_map<void*, size_t> in_use_;      // our blocks now in tensors
  CachingAllocatorStats stats_{};
};

}  // namespace

bool install_caching_cpu_allocator() {
  auto& allocator = CachingCpuAllocator::instance();
  if (c10::GetCPUAllocator() == &allocator) return false;
  c10::SetCPUAllocator(&allocator, /*priority=*/1);
  TORCH_CHECK(c10::GetCPUAllocator() == &allocator,
              "msfnet_caffe: the caching CPU allocator was not installed (another allocator has a higher priority)");
  return true;
}

bool caching_cpu_allocator_installed() { return c10::GetCPUAllocator() == &CachingCpuAllocator::instance(); }

CachingAllocatorStats caching_cpu_allocator_stats() { return CachingCpuAllocator::instance().stats(); }

int64_t release_cached_cpu_blocks() { return CachingCpuAllocator::instance().release_cached(); }

}  // namespace msfnet_caffe
