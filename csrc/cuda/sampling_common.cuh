// Device helpers shared by the CUDA sampling kernels (fps.cu, knn.cu).
#pragma once

#include <cuda_runtime.h>

#include <cstdint>

namespace grt {
namespace cuda {

// Order-preserving unsigned code of a float: a < b  <=>  code(a) < code(b)
// (-inf < -1 < 0 < ... < +inf; running distances and FPS keys are never NaN or
// -0).  Shared by the FPS kernels of fps.cu and fps_small.cuh.
__device__ __forceinline__ unsigned int order_code(float v) {
  const unsigned int b = __float_as_uint(v);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}
__device__ __forceinline__ unsigned long long order_code(double v) {
  const unsigned long long b = static_cast<unsigned long long>(__double_as_longlong(v));
  return (b & 0x8000000000000000ull) ? ~b : (b | 0x8000000000000000ull);
}

// Round-to-nearest arithmetic that the compiler may not contract into FMA:
// the CPU kernels perform exactly these operations in this order, so the
// squared distances (and hence FPS indices) agree bit for bit.
__device__ __forceinline__ float sub_rn(float a, float b) { return __fsub_rn(a, b); }
__device__ __forceinline__ float mul_rn(float a, float b) { return __fmul_rn(a, b); }
__device__ __forceinline__ float add_rn(float a, float b) { return __fadd_rn(a, b); }
__device__ __forceinline__ double sub_rn(double a, double b) { return __dsub_rn(a, b); }
__device__ __forceinline__ double mul_rn(double a, double b) { return __dmul_rn(a, b); }
__device__ __forceinline__ double add_rn(double a, double b) { return __dadd_rn(a, b); }

template <typename scalar_t>
__device__ __forceinline__ scalar_t inf_of() {
  return scalar_t(INFINITY);
}

// d = sum_a (p[a] - c[a])^2, column by column.
template <typename scalar_t, int DIM>
__device__ __forceinline__ scalar_t sqdist_fixed(const scalar_t (&p)[DIM], const scalar_t* c) {
  scalar_t dx = sub_rn(p[0], c[0]);
  scalar_t d = mul_rn(dx, dx);
#pragma unroll
  for (int a = 1; a < DIM; ++a) {
    dx = sub_rn(p[a], c[a]);
    d = add_rn(d, mul_rn(dx, dx));
  }
  return d;
}

template <typename scalar_t>
__device__ __forceinline__ scalar_t sqdist_ptr(const scalar_t* p, const scalar_t* c, int dims) {
  scalar_t dx = sub_rn(p[0], c[0]);
  scalar_t d = mul_rn(dx, dx);
  for (int a = 1; a < dims; ++a) {
    dx = sub_rn(p[a], c[a]);
    d = add_rn(d, mul_rn(dx, dx));
  }
  return d;
}

}  // namespace cuda
}  // namespace grt
