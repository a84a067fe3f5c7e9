// A caching CPU allocator for torch tensors' large blocks, as PyTorch's CUDA allocator caches device memory.
//
// glibc's malloc maps a large block (above its mmap threshold) afresh and unmaps it on free, so each training
// iteration's activations fault in zeroed pages again; raising the threshold (mallopt) keeps them in the heap
// but fragments it (the resident set grows above the bytes in use). This allocator maps each block of at least
// kCachedBlockMin bytes itself (sizes rounded up to a multiple of 1/32 of their power of two), keeps it when
// freed and serves a later request from a cached block of its size class or up to 1/8 larger. A request that
// finds none gets fresh memory while the bytes mapped stay within 9/8 of the most ever in use; past that, the
// head of a larger cached block (at most twice its size, the tail unmapped), or the largest smaller one grown
// with mremap (its pages kept, only the tail new) after evicting other cached blocks (the smallest that covers
// what must go, else the largest). Smaller blocks go to torch's default CPU allocator.
#pragma once

#include <cstddef>
#include <cstdint>

namespace msfnet_caffe {

constexpr size_t kCachedBlockMin = size_t{1} << 20;  // 1 MiB

struct CachingAllocatorStats {
  int64_t in_use_bytes;       // in tensors now
  int64_t cached_bytes;       // mapped, free, kept for reuse
  int64_t mapped_bytes;       // in_use + cached
  int64_t peak_in_use_bytes;
  int64_t peak_mapped_bytes;
  int64_t hits;               // requests served by a cached block of their class
  int64_t trims;              // requests served by the head of a larger cached block
  int64_t grows;              // requests served by a smaller cached block grown (mremap)
  int64_t misses;             // requests that mapped fresh memory
  int64_t unmapped_bytes;     // given back to the kernel, in all
};

// Makes it torch's CPU allocator (c10::SetCPUAllocator) for the rest of the process; false if it already was.
// Blocks allocated before keep their own deleter.
bool install_caching_cpu_allocator();
bool caching_cpu_allocator_installed();
CachingAllocatorStats caching_cpu_allocator_stats();
// Unmaps every cached (free) block; returns the bytes given back.
int64_t release_cached_cpu_blocks();

}  // namespace msfnet_caffe
