// Includes the kernel file named by GRT_ISA_KERNELS once per instruction set, into the
// namespaces isa_default, isa_avx2 and isa_avx512 that GRT_CALL_ISA_COPY (cpu_isa.h) calls.
// The AVX2 and AVX-512 copies may use the FMA unit (every CPU with either has one; best_isa checks
// it): GRT_ISA_FMA is 1 there, 0 in the baseline copy, for kernels that fuse multiply-adds
// explicitly (the attention's; -ffp-contract=off keeps the compiler from doing it anywhere).
// Usage, inside the including file's namespace:
//     #define GRT_ISA_KERNELS "cpu/segment_kernels.inc"
//     #include "cpu/isa_copies.inc"
#define GRT_ISA_FMA 0
namespace isa_default {
#include GRT_ISA_KERNELS
}  // namespace isa_default
#undef GRT_ISA_FMA

#if GRT_CPU_MULTI_ISA
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#define GRT_ISA_FMA 1
namespace isa_avx2 {
#include GRT_ISA_KERNELS
}  // namespace isa_avx2
#undef GRT_ISA_FMA
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512bw,avx512dq,fma")
#define GRT_ISA_FMA 1
namespace isa_avx512 {
#include GRT_ISA_KERNELS
}  // namespace isa_avx512
#undef GRT_ISA_FMA
#pragma GCC pop_options
#endif

#undef GRT_ISA_KERNELS
