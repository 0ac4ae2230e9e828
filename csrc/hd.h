// GRT_HD: the qualifier of functions shared by host and device code
// (__host__ __device__ under nvcc, plain inline for the host compiler).
#pragma once

#if defined(__CUDACC__)
#define GRT_HD __host__ __device__ __forceinline__
#else
#define GRT_HD inline
#endif
