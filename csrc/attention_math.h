// The math of the fused Gaussian / softmax vector attention, written once for
// the CPU (csrc/cpu/attention.cpp) and CUDA (csrc/cuda/attention.cu) kernels
// (op semantics: docs/ops.md):
//
//   z[n,j,c] = q[n,c] - k[idx[n,j],c] + pe[n,j,c]
//   gaussian: a = exp(-z^2/2);   softmax: a = softmax_j(z)  (valid j only)
//   out[n,c] = sum_j a[n,j,c] * (v[idx[n,j],c] + (pe_in_value ? pe[n,j,c] : 0))
//
// Every function is GRT_HD (__host__ __device__ under nvcc) and templated on
// the arithmetic type T: the input dtype on the CPU (float, double), the
// accumulation type on CUDA (float, or double for float64 inputs).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>

#include "hd.h"

namespace grt {

// |z| beyond this gives a == 0 in float and double alike (exp(-z^2/2)
// underflows from |z| ~ 39); clamping keeps z^2 and z * a finite for any
// finite input.  Exactly representable in float, so T(kZClamp) is exact.
constexpr float kZClamp = 1.0e4f;

// Ternaries, not fminf/std::min: they vectorise on the CPU, and a NaN z stays
// NaN (fminf/fmaxf would turn it into a finite clamp bound, a silently
// wrong weight).
template <typename T>
GRT_HD T clampz(T z) {
  z = z < T(-kZClamp) ? T(-kZClamp) : z;
  return z > T(kZClamp) ? T(kZClamp) : z;
}

// idx entries outside [0, M) (the padding -1, or an unchecked bad value)
// take no part: the kernels never read out of range.
GRT_HD bool valid_index(int64_t m, int64_t M) { return m >= 0 && m < M; }

// a * b + c.  With FMA (the host copies built for an FMA unit, csrc/cpu/isa_copies.inc), fused
// with one rounding: IEEE defines that result exactly, so every such copy gives the same bits.
// Without, a product and a sum, each rounded (-ffp-contract=off keeps them apart).  Device code
// always takes the second form in source (nvcc contracts it as it sees fit).
template <bool FMA, typename T>
GRT_HD T madd(T a, T b, T c) {
#if !defined(__CUDA_ARCH__)
  if constexpr (FMA) {
    if constexpr (std::is_same_v<T, float>) {
      return __builtin_fmaf(a, b, c);
    } else {
      return __builtin_fma(a, b, c);
    }
  }
#endif
  return a * b + c;
}

// exp.  Device: expf / exp.  Host float: a branch-free Cephes-style exp (range
// reduction by ln 2, degree-5 polynomial, 2^n assembled in the exponent bits;
// ~2 ulp) that the compiler vectorises, unlike std::exp; exact 0 below -87.
// Under FMA its multiply-adds are fused (a quarter off the attention's float32 CPU forward on
// the 2-core AVX2 EPYC); without, each product and each sum is rounded on its own.
// Host double: std::exp (float64 is the accuracy path).
// gexp_nonpos is that exp for arguments <= 0 (or NaN), as every exp of the
// attention is (-z^2/2, and z - max or z - lse in the softmax mode); gexp adds
// the clamp at the top for any argument (on the 2-core EPYC, that clamp and the
// one of z, both left out of the attention, took a third of its Gaussian CPU forward).
template <bool FMA = false>
GRT_HD float gexp_nonpos(float x) {
#if defined(__CUDA_ARCH__)
  return expf(x);
#else
  const float xc = x < -87.0f ? -87.0f : x;
  const float t = madd<FMA>(xc, 1.44269504088896341f, 12582912.0f);  // round(x / ln2) via 1.5 * 2^23
  const float fn = t - 12582912.0f;
  const float r = madd<FMA>(fn, 2.12194440e-4f, madd<FMA>(fn, -0.693359375f, xc));  // xc - fn * ln2, in two parts
  float p = 1.9875691500e-4f;
  p = madd<FMA>(p, r, 1.3981999507e-3f);
  p = madd<FMA>(p, r, 8.3334519073e-3f);
  p = madd<FMA>(p, r, 4.1665795894e-2f);
  p = madd<FMA>(p, r, 1.6666665459e-1f);
  p = madd<FMA>(p, r, 5.0000001201e-1f);
  const float y = madd<FMA>(p * r, r, r) + 1.0f;  // p r^2 + r + 1
  const int32_t bits = (static_cast<int32_t>(fn) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  const float res = y * scale;  // computed unconditionally, so the select below if-converts
  return x < -87.0f ? 0.0f : res;
#endif
}

// Any argument: the top clamped at 88 first (e^88 for larger x).
GRT_HD float gexp(float x) {
#if defined(__CUDA_ARCH__)
  return expf(x);
#else
  return gexp_nonpos(x > 88.0f ? 88.0f : x);
#endif
}

GRT_HD double gexp(double x) {
#if defined(__CUDA_ARCH__)
  return ::exp(x);
#else
  return std::exp(x);
#endif
}

template <bool FMA = false>
GRT_HD double gexp_nonpos(double x) {
  return gexp(x);
}

GRT_HD float glog(float x) {
#if defined(__CUDA_ARCH__)
  return logf(x);
#else
  return std::log(x);
#endif
}

GRT_HD double glog(double x) {
#if defined(__CUDA_ARCH__)
  return ::log(x);
#else
  return std::log(x);
#endif
}

// z of one (n, j, c) pair.
template <typename T>
GRT_HD T pair_z(T qc, T kc, T pc) {
  return qc - kc + pc;
}

// The value a pair's weight multiplies.
template <typename T, bool PIV>
GRT_HD T pair_value(T vc, T pc) {
  return PIV ? vc + pc : vc;
}

// Gaussian weight exp(-z^2/2).  No clamp of z is needed: beyond |z| = 1e4 the
// weight is 0 either way, and z = +-inf gives exp(-inf) = 0, as clampz(z) would.
template <typename T, bool FMA = false>
GRT_HD T gaussian_weight(T z) {
  return gexp_nonpos<FMA>(T(-0.5) * z * z);
}

// Backward of one (n, j, c) pair: dz = dL/dz and ga = dL/d(value) = g * a.
// gc = grad_out[n,c]; softmax needs oc = out[n,c] and lc = lse[n,c] (the
// forward's log-sum-exp), the Gaussian mode neither.
template <typename T, bool SOFTMAX, bool PIV, bool FMA = false>
GRT_HD void pair_grad(T qc, T kc, T vc, T pc, T gc, T oc, T lc, T& dz, T& ga) {
  const T val = pair_value<T, PIV>(vc, pc);
  if (SOFTMAX) {
    const T a = gexp_nonpos<FMA>(pair_z(qc, kc, pc) - lc);  // lc >= the row's largest z
    ga = gc * a;
    dz = ga * (val - oc);
  } else {
    // The host float exp is exactly 0 below -87 (|z| > 13.2): there z's factor in dz is
    // taken as a zero of z's sign.  The same bits as with clampz(z), infinite z included,
    // from one select on exp's own comparison instead of the two-sided clamp.
#if defined(__CUDA_ARCH__)
    constexpr bool kHostFloat = false;
#else
    constexpr bool kHostFloat = std::is_same_v<T, float>;
#endif
    const T z = kHostFloat ? pair_z(qc, kc, pc) : clampz(pair_z(qc, kc, pc));
    const T x = T(-0.5) * z * z;
    const T a = gexp_nonpos<FMA>(x);
    ga = gc * a;
    const T zf = kHostFloat && x < T(-87) ? (z < T(0) ? T(-0.0) : T(0)) : z;  // z is not NaN there
    dz = -zf * ga * val;
  }
}

// Softmax finish of one (n, c): out = acc / s and lse = mx + log(s) over the
// valid neighbours, both 0 where there was none (s == 0 exactly; s >= 1
// otherwise, or NaN, which then propagates).
template <typename T>
GRT_HD void softmax_finish(T mx, T s, T& acc, T& lse) {
  const bool any = s != T(0);
  lse = any ? mx + glog(s) : T(0);
  acc = any ? acc / s : T(0);
}

// Host: calls f(integral_constant<bool, a>, integral_constant<bool, b>), so
// the two runtime flags (softmax, pe_in_value) become template arguments.
template <typename F>
void with_flags(bool a, bool b, F&& f) {
  using Y = std::true_type;
  using N = std::false_type;
  if (a) {
    if (b) f(Y{}, Y{}); else f(Y{}, N{});
  } else {
    if (b) f(N{}, Y{}); else f(N{}, N{});
  }
}

}  // namespace grt
