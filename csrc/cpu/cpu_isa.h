// The x86-64 instruction set the CPU kernels run in (attention and segment_softmax are built
// in several copies, one per instruction set: csrc/cpu/attention.cpp, csrc/cpu/segment.cpp).
//
// GRT_CPU_MULTI_ISA: GCC/Clang on x86-64 Linux build the avx2 and avx512 copies besides the
// baseline; elsewhere only the baseline copy exists.  current_isa(): the widest copy the CPU
// can run, lowered by GRT_CPU_ISA=default|avx2|avx512 (read at every call, so tests can
// compare the copies in one process).
#pragma once

#include <c10/util/Exception.h>

#include <algorithm>
#include <cstdlib>
#include <string>

#if defined(__x86_64__) && defined(__GNUC__) && defined(__linux__)
#define GRT_CPU_MULTI_ISA 1
#else
#define GRT_CPU_MULTI_ISA 0
#endif

namespace grt {

enum class Isa { kDefault, kAvx2, kAvx512 };

inline Isa best_isa() {
#if GRT_CPU_MULTI_ISA
  static const Isa best = [] {
    __builtin_cpu_init();
    // the two wide copies are also built for the FMA unit (csrc/cpu/isa_copies.inc)
    if (!__builtin_cpu_supports("fma")) return Isa::kDefault;
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
        __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq"))
      return Isa::kAvx512;
    return __builtin_cpu_supports("avx2") ? Isa::kAvx2 : Isa::kDefault;
  }();
  return best;
#else
  return Isa::kDefault;
#endif
}

inline Isa current_isa() {
  Isa isa = best_isa();
  if (const char* env = std::getenv("GRT_CPU_ISA")) {
    const std::string want(env);
    const Isa asked = want == "default" ? Isa::kDefault : want == "avx2" ? Isa::kAvx2 : Isa::kAvx512;
    TORCH_CHECK(want == "default" || want == "avx2" || want == "avx512",
                "GRT_CPU_ISA must be default, avx2 or avx512, got '", want, "'");
    isa = std::min(isa, asked);
  }
  return isa;
}

// `return isa_<name>::FN(args...)` for the copy current_isa() picks; the including file defines
// the isa_* namespaces.  FN may name one template argument (`forward<T>`), not two (the comma).
#if GRT_CPU_MULTI_ISA
#define GRT_CALL_ISA_COPY(FN, ...)                   \
  switch (::grt::current_isa()) {                    \
    case ::grt::Isa::kAvx512:                        \
      return isa_avx512::FN(__VA_ARGS__);            \
    case ::grt::Isa::kAvx2:                          \
      return isa_avx2::FN(__VA_ARGS__);              \
    default:                                         \
      return isa_default::FN(__VA_ARGS__);           \
  }
#else
#define GRT_CALL_ISA_COPY(FN, ...) return isa_default::FN(__VA_ARGS__)
#endif

inline const char* isa_name(Isa isa) {
  return isa == Isa::kAvx512 ? "avx512" : isa == Isa::kAvx2 ? "avx2" : "default";
}

}  // namespace grt
