// A size-class cache in front of the CPU tensor allocator (grt.host_memory, docs/model.md).
//
// Training on the CPU frees and re-allocates the same large activations every
// step, but each batch has its own point count, so every step asks for blocks
// of slightly different sizes.  glibc then either maps every large block afresh
// (its default: each step faults its activations in again) or, with mmap off,
// fragments its heap and keeps growing it for new sizes (faults again, and a
// heap that grows well past the step's peak).  Page faults are expensive in a VM: on
// the 2-core development machine a step with new sizes spent 1-3 s in the
// kernel, next to 5-7 s of work in torch.
//
// This allocator rounds every block of at least kMinBytes up to one of four
// size classes per power of two (at most 25% more), keeps freed blocks per
// class and hands them out again: a new batch of a similar size reuses the
// previous step's pages.  Smaller blocks go to the allocator it replaces.
// Freed blocks are kept up to `limit_bytes` in all; above that a freed block
// goes back to the system.  Blocks are 64-byte aligned (c10::alloc_cpu).
//
// grt::host_cache_install(limit_bytes) makes it the process's CPU allocator
// (c10::SetCPUAllocator); tensors allocated before keep their own deleter.
// A fork (DataLoader workers) takes the lock first, so the child never
// inherits it held.  grt::host_cache_stats() -> [cached bytes, blocks in use,
// hits, misses, released blocks].

#include <torch/library.h>

#include <c10/core/CPUAllocator.h>
#include <c10/core/impl/alloc_cpu.h>

#ifndef _WIN32
#include <pthread.h>
#endif

#include <cstdint>
#include <map>
#include <mutex>
#include <new>
#include <unordered_map>
#include <vector>

namespace grt {
namespace {

constexpr size_t kMinBytes = size_t(1) << 20;

// n rounded up to a multiple of 2^(floor(log2 n) - 2): four classes per power of two.
size_t size_class(size_t n) {
  const int lg = 63 - __builtin_clzll(static_cast<unsigned long long>(n));
  const size_t step = size_t(1) << (lg - 2);
  return (n + step - 1) & ~(step - 1);
}

class HostCache final : public c10::Allocator {
 public:
  HostCache(c10::Allocator* base, size_t limit) : base_(base), limit_(limit) {}

  c10::DataPtr allocate(size_t n) override {
    if (n < kMinBytes) return base_->allocate(n);
    const size_t cls = size_class(n);
    void* p = take(cls);
    if (p == nullptr) {
      try {
        p = c10::alloc_cpu(cls);
      } catch (const c10::Error&) {  // out of memory: give the cached blocks back and try once more
        release_all();
        p = c10::alloc_cpu(cls);
      }
      std::lock_guard<std::mutex> g(mu_);
      size_of_[p] = cls;
      ++misses_;
      ++in_use_;
    }
    return {p, p, &HostCache::free_block, c10::Device(c10::DeviceType::CPU)};
  }

  void copy_data(void* dest, const void* src, std::size_t count) const override {
    default_copy_data(dest, src, count);
  }

  // The deleter of the cache's blocks, and the raw deleter of every pointer allocate() returned (small
  // blocks, not in the cache's table, go to the base allocator's raw deleter).
  static void free_block(void* p) { instance()->give_back(p); }
  c10::DeleterFnPtr raw_deleter() const override { return &HostCache::free_block; }

  std::vector<int64_t> stats() {
    std::lock_guard<std::mutex> g(mu_);
    return {static_cast<int64_t>(cached_), static_cast<int64_t>(in_use_), static_cast<int64_t>(hits_),
            static_cast<int64_t>(misses_), static_cast<int64_t>(released_)};
  }

  void set_limit(size_t limit) {
    std::lock_guard<std::mutex> g(mu_);
    limit_ = limit;
  }

  static HostCache*& instance() {
    static HostCache* inst = nullptr;  // never destroyed: tensors may be freed during interpreter teardown
    return inst;
  }

  std::mutex mu_;

 private:
  void* take(size_t cls) {
    std::lock_guard<std::mutex> g(mu_);
    auto it = free_.find(cls);
    if (it == free_.end() || it->second.empty()) return nullptr;
    void* p = it->second.back();
    it->second.pop_back();
    cached_ -= cls;
    ++hits_;
    ++in_use_;
    return p;
  }

  void give_back(void* p) {
    bool small = false, drop = false;
    {
      std::lock_guard<std::mutex> g(mu_);
      const auto it = size_of_.find(p);
      if (it == size_of_.end()) {
        small = true;  // a small block of the base allocator, freed through raw_deleter()
      } else {
        const size_t cls = it->second;
        --in_use_;
        if (cached_ + cls <= limit_) {
          free_[cls].push_back(p);
          cached_ += cls;
        } else {
          size_of_.erase(it);
          ++released_;
          drop = true;
        }
      }
    }
    if (small) {
      const c10::DeleterFnPtr base_free = base_->raw_deleter();
      TORCH_INTERNAL_ASSERT(base_free != nullptr, "grt host cache: the base CPU allocator has no raw deleter");
      base_free(p);
    } else if (drop) {
      c10::free_cpu(p);
    }
  }

  void release_all() {
    std::vector<void*> drop;
    {
      std::lock_guard<std::mutex> g(mu_);
      for (auto& [cls, blocks] : free_) {
        for (void* p : blocks) {
          size_of_.erase(p);
          drop.push_back(p);
        }
        blocks.clear();
      }
      released_ += drop.size();
      cached_ = 0;
    }
    for (void* p : drop) c10::free_cpu(p);
  }

  c10::Allocator* base_;
  size_t limit_;
  size_t cached_ = 0, in_use_ = 0, hits_ = 0, misses_ = 0, released_ = 0;
  std::map<size_t, std::vector<void*>> free_;
  std::unordered_map<void*, size_t> size_of_;
};

void lock_for_fork() { HostCache::instance()->mu_.lock(); }
void unlock_after_fork() { HostCache::instance()->mu_.unlock(); }

// Installs the cache (once) or changes its limit; true when it is the CPU allocator afterwards.
bool host_cache_install(int64_t limit_bytes) {
  TORCH_CHECK_VALUE(limit_bytes >= 0, "grt.host_cache_install: limit_bytes must be >= 0, got ", limit_bytes);
  static std::mutex install_mu;
  std::lock_guard<std::mutex> g(install_mu);
  HostCache*& inst = HostCache::instance();
  if (inst == nullptr) {
    c10::Allocator* base = c10::GetCPUAllocator();
    if (base->raw_deleter() == nullptr) return false;  // small blocks could not be freed through ours
    inst = new HostCache(base, static_cast<size_t>(limit_bytes));
#ifndef _WIN32
    pthread_atfork(&lock_for_fork, &unlock_after_fork, &unlock_after_fork);
#endif
    c10::SetCPUAllocator(inst, /*priority=*/1);
  } else {
    inst->set_limit(static_cast<size_t>(limit_bytes));
  }
  return c10::GetCPUAllocator() == inst;
}

std::vector<int64_t> host_cache_stats() {
  HostCache* inst = HostCache::instance();
  return inst == nullptr ? std::vector<int64_t>{0, 0, 0, 0, 0} : inst->stats();
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_FRAGMENT(grt, m) {
  // Put the size-class host cache in front of the CPU allocator (or change its limit of cached bytes).
  m.def("host_cache_install(int limit_bytes) -> bool", &grt::host_cache_install);
  // [cached bytes, blocks in use, hits, misses, released blocks]; zeros before install.
  m.def("host_cache_stats() -> int[]", &grt::host_cache_stats);
}
