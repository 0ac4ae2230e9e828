// Flush-to-zero for subnormal floats in every CPU thread torch computes on (grt.denormals,
// docs/model.md).
//
// Subnormal (denormal) floats, |x| < 1.18e-38 in float32, are slow on x86: an
// instruction that reads or writes one takes a microcode assist of about a
// hundred cycles.  A training step of the network makes them in ordinary
// places: a Gaussian weight exp(-z^2/2) of a pair with |z| of 13-14, an
// exponential of the ADS/AUS cloud-wide softmax far below its maximum, the
// products of their gradients.  About 1% of the positional encodings'
// gradients are subnormal at the deepest levels, and the GEMMs of the
// positional-encoding MLP's backward that read them run 2-3.5x slower than on
// the same numbers without them (benchmarks/RESULTS.md).
//
// x86 has two MXCSR bits for this: FTZ (bit 15) writes a subnormal result as
// zero, DAZ (bit 6) reads a subnormal input as zero.  MXCSR is per thread:
// torch.set_flush_denormal sets it in the calling thread only, while the
// GEMMs and elementwise kernels also run on the intra-op (OpenMP) threads.
// set_flush_denormals(on) sets or clears both bits in the calling thread and
// in every thread of ATen's intra-op pool (one at::parallel_for index per
// thread; MKL and oneDNN run on the same OpenMP threads).  Threads the pool
// creates later copy the MXCSR of the thread that creates them, the caller.
// Elsewhere than x86-64 it does nothing.

#include <torch/library.h>

#include <ATen/Parallel.h>

#if defined(__x86_64__) || defined(_M_X64)
#include <xmmintrin.h>
#define GRT_HAVE_MXCSR 1
#else
#define GRT_HAVE_MXCSR 0
#endif

#include <cstdint>
#include <mutex>
#include <map>
#include <thread>
#include <vector>

namespace grt {
namespace {

#if GRT_HAVE_MXCSR
constexpr unsigned kFtzDaz = 0x8040u;  // FTZ | DAZ
#endif

// Runs f (returning bool) in the calling thread and in each intra-op thread;
// f's last result per distinct thread.
template <typename F>
std::map<std::thread::id, bool> in_every_thread(F&& f) {
  std::mutex mu;
  std::map<std::thread::id, bool> seen;
  auto once = [&] {
    const bool r = f();
    const std::lock_guard<std::mutex> lock(mu);
    seen[std::this_thread::get_id()] = r;
  };
  once();
  const int64_t n = at::get_num_threads();
  if (n > 1 && !at::in_parallel_region()) {
    at::parallel_for(0, n, 1, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) once();
    });
  }
  return seen;
}

#if GRT_HAVE_MXCSR
bool flushing() { return (_mm_getcsr() & kFtzDaz) == kFtzDaz; }
#endif

// Sets (on) or clears FTZ and DAZ in the calling thread and the intra-op
// threads; the number of threads set (0 where the CPU has no MXCSR).
int64_t set_flush_denormals(bool on) {
#if GRT_HAVE_MXCSR
  return static_cast<int64_t>(in_every_thread([on] {
                                const unsigned csr = _mm_getcsr();
                                _mm_setcsr(on ? (csr | kFtzDaz) : (csr & ~kFtzDaz));
                                return true;
                              }).size());
#else
  (void)on;
  return 0;
#endif
}

// [threads with FTZ and DAZ both set, threads looked at]: the calling thread
// and the intra-op threads ([0, 0] where the CPU has no MXCSR).
std::vector<int64_t> flush_denormals_state() {
#if GRT_HAVE_MXCSR
  int64_t flushed = 0;
  const auto seen = in_every_thread([] { return flushing(); });
  for (const auto& kv : seen) flushed += kv.second ? 1 : 0;
  return {flushed, static_cast<int64_t>(seen.size())};
#else
  return {0, 0};
#endif
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_FRAGMENT(grt, m) {
  // FTZ + DAZ on (or off) in the calling thread and every intra-op thread; -> threads changed.
  m.def("set_flush_denormals(bool on) -> int", &grt::set_flush_denormals);
  // [threads flushing subnormals, threads looked at] over the calling thread and the intra-op threads.
  m.def("flush_denormals_state() -> int[]", &grt::flush_denormals_state);
}
