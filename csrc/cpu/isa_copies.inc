// Includes the kernel file named by GRT_ISA_KERNELS once per instruction set, into the
// namespaces isa_default, isa_avx2 and isa_avx512 that GRT_CALL_ISA_COPY (cpu_isa.h) calls.
// Usage, inside the including file's namespace:
//     #define GRT_ISA_KERNELS "cpu/segment_kernels.inc"
//     #include "cpu/isa_copies.inc"
namespace isa_default {
#include GRT_ISA_KERNELS
}  // namespace isa_default

#if GRT_CPU_MULTI_ISA
#pragma GCC push_options
#pragma GCC target("avx2")
namespace isa_avx2 {
#include GRT_ISA_KERNELS
}  // namespace isa_avx2
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512bw,avx512dq")
namespace isa_avx512 {
#include GRT_ISA_KERNELS
}  // namespace isa_avx512
#pragma GCC pop_options
#endif

#undef GRT_ISA_KERNELS
