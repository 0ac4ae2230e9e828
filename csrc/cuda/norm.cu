// GELU(LayerNorm(x)) (+ residual): CUDA kernels of grt::layer_norm_gelu(_backward).  The
// formula and edge cases are those of csrc/cpu/norm.cpp (which also holds the Autograd kernel).
//
// Rows of up to kMaxC = 512 channels (every width of the paper's network) take fused kernels;
// wider rows take PyTorch's kernels one after the other (csrc/norm_composite.h).
//   forward: a warp per row; lane l holds the channels l, l + 32, ... (CPL = ceil(C / 32) per
//     lane, a template argument) in registers; mean, then the centred variance, by warp
//     shuffles (two passes over registers, no E[x^2] - mean^2 cancellation); one write of y
//     and of the row's mean and rstd.  One kernel instead of layer_norm, GELU and the add.
//   backward: kernel 1, a warp per row (grid-stride), recomputes h and a from x, mean and rstd,
//     writes grad_x, and keeps the warp's grad_weight / grad_bias sums in registers; the warps
//     of a block add theirs into shared memory one warp after another, and the block writes one
//     partial row; kernel 2 sums the partials per channel in block order.  No atomics, so
//     bitwise repeatable; two kernels instead of GELU's backward and layer_norm's two or three.
// Accumulation in float32 (float64 for float64); GELU is the exact one (normcdf).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <optional>
#include <tuple>
#include <type_traits>

#include "checks.h"
#include "norm_composite.h"

namespace grt {
namespace cuda {
namespace {

constexpr int kWarps = 8;  // warps per block
constexpr int kMaxC = 512;
constexpr int kRowsPerWarp = 4;  // backward: at least this many rows per warp before more blocks

template <typename T>
using acc_t = std::conditional_t<std::is_same_v<T, double>, double, float>;

template <typename A>
__device__ __forceinline__ A warp_sum(A v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

__device__ __forceinline__ float cdf(float a) { return normcdff(a); }
__device__ __forceinline__ double cdf(double a) { return normcdf(a); }
__device__ __forceinline__ float pdf(float a) { return 0.3989422804014327f * expf(-0.5f * a * a); }
__device__ __forceinline__ double pdf(double a) { return 0.3989422804014327 * ::exp(-0.5 * a * a); }
__device__ __forceinline__ float rsqrt_acc(float v) { return rsqrtf(v); }
__device__ __forceinline__ double rsqrt_acc(double v) { return 1.0 / ::sqrt(v); }

template <typename T, int CPL>
__global__ void __launch_bounds__(kWarps * 32)
    lng_forward(const T* __restrict__ x, const T* __restrict__ w, const T* __restrict__ b,
                const T* __restrict__ res, T* __restrict__ y, acc_t<T>* __restrict__ mean,
                acc_t<T>* __restrict__ rstd, int64_t N, int C, acc_t<T> eps) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % 32;
  A wv[CPL], bv[CPL];
#pragma unroll
  for (int i = 0; i < CPL; ++i) {
    const int c = lane + 32 * i;
    wv[i] = c < C ? static_cast<A>(w[c]) : A(0);
    bv[i] = c < C ? static_cast<A>(b[c]) : A(0);
  }
  const int64_t stride = static_cast<int64_t>(gridDim.x) * kWarps;
  for (int64_t n = static_cast<int64_t>(blockIdx.x) * kWarps + threadIdx.x / 32; n < N; n += stride) {
    const T* __restrict__ xr = x + n * C;
    A xv[CPL];
    A s = A(0);
#pragma unroll
    for (int i = 0; i < CPL; ++i) {
      const int c = lane + 32 * i;
      xv[i] = c < C ? static_cast<A>(xr[c]) : A(0);
      s += xv[i];
    }
    const A mu = warp_sum(s) / C;
    A q = A(0);
#pragma unroll
    for (int i = 0; i < CPL; ++i) {
      const int c = lane + 32 * i;
      const A d = c < C ? xv[i] - mu : A(0);
      q += d * d;
    }
    const A rs = rsqrt_acc(warp_sum(q) / C + eps);
#pragma unroll
    for (int i = 0; i < CPL; ++i) {
      const int c = lane + 32 * i;
      if (c < C) {
        const A a = (xv[i] - mu) * rs * wv[i] + bv[i];
        A out = a * cdf(a);
        if (res != nullptr) out += static_cast<A>(res[n * C + c]);
        y[n * C + c] = static_cast<T>(out);
      }
    }
    if (lane == 0) {
      mean[n] = mu;
      rstd[n] = rs;
    }
  }
}

template <typename T, int CPL>
__global__ void __launch_bounds__(kWarps * 32)
    lng_backward_rows(const T* __restrict__ g, const T* __restrict__ x, const T* __restrict__ w,
                      const T* __restrict__ b, const acc_t<T>* __restrict__ mean, const acc_t<T>* __restrict__ rstd,
                      T* __restrict__ gx, acc_t<T>* __restrict__ part_w, acc_t<T>* __restrict__ part_b, int64_t N,
                      int C) {
  using A = acc_t<T>;
  extern __shared__ __align__(16) unsigned char smem_raw[];
  A* sw = reinterpret_cast<A*>(smem_raw);  // (C,) grad_weight sums of the block
  A* sb = sw + C;                          // (C,) grad_bias sums
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  A wv[CPL], bv[CPL], aw[CPL], ab[CPL];
#pragma unroll
  for (int i = 0; i < CPL; ++i) {
    const int c = lane + 32 * i;
    wv[i] = c < C ? static_cast<A>(w[c]) : A(0);
    bv[i] = c < C ? static_cast<A>(b[c]) : A(0);
    aw[i] = ab[i] = A(0);
  }
  const int64_t stride = static_cast<int64_t>(gridDim.x) * kWarps;
  for (int64_t n = static_cast<int64_t>(blockIdx.x) * kWarps + warp; n < N; n += stride) {
    const A mu = mean[n], rs = rstd[n];
    A h[CPL], gh[CPL];
    A s1 = A(0), s2 = A(0);
#pragma unroll
    for (int i = 0; i < CPL; ++i) {
      const int c = lane + 32 * i;
      h[i] = gh[i] = A(0);
      if (c < C) {
        h[i] = (static_cast<A>(x[n * C + c]) - mu) * rs;
        const A a = h[i] * wv[i] + bv[i];
        const A da = static_cast<A>(g[n * C + c]) * (cdf(a) + a * pdf(a));
        aw[i] += da * h[i];
        ab[i] += da;
        gh[i] = da * wv[i];
        s1 += gh[i];
        s2 += gh[i] * h[i];
      }
    }
    s1 = warp_sum(s1) / C;
    s2 = warp_sum(s2) / C;
#pragma unroll
    for (int i = 0; i < CPL; ++i) {
      const int c = lane + 32 * i;
      if (c < C) gx[n * C + c] = static_cast<T>(rs * (gh[i] - s1 - h[i] * s2));
    }
  }
  // the block's sums, warp after warp in a fixed order
  for (int k = 0; k < kWarps; ++k) {
    if (warp == k) {
#pragma unroll
      for (int i = 0; i < CPL; ++i) {
        const int c = lane + 32 * i;
        if (c < C) {
          sw[c] = k == 0 ? aw[i] : sw[c] + aw[i];
          sb[c] = k == 0 ? ab[i] : sb[c] + ab[i];
        }
      }
    }
    __syncthreads();
  }
  for (int c = threadIdx.x; c < C; c += blockDim.x) {
    part_w[static_cast<int64_t>(blockIdx.x) * C + c] = sw[c];
    part_b[static_cast<int64_t>(blockIdx.x) * C + c] = sb[c];
  }
}

// grad_weight / grad_bias: the G partial rows summed per channel, in block order.
template <typename T>
__global__ void lng_backward_sum(const acc_t<T>* __restrict__ part_w, const acc_t<T>* __restrict__ part_b,
                                 T* __restrict__ gw, T* __restrict__ gb, int G, int C) {
  using A = acc_t<T>;
  const int c = blockIdx.x * blockDim.x + threadIdx.x;
  if (c >= C) return;
  A sw = A(0), sb = A(0);
  for (int k = 0; k < G; ++k) {
    sw += part_w[static_cast<int64_t>(k) * C + c];
    sb += part_b[static_cast<int64_t>(k) * C + c];
  }
  gw[c] = static_cast<T>(sw);
  gb[c] = static_cast<T>(sb);
}

// f(integral_constant<int, CPL>) for the channels per lane that C needs (C <= kMaxC).
template <typename F>
void with_cpl(int C, F&& f) {
  if (C <= 32) return f(std::integral_constant<int, 1>{});
  if (C <= 64) return f(std::integral_constant<int, 2>{});
  if (C <= 128) return f(std::integral_constant<int, 4>{});
  if (C <= 256) return f(std::integral_constant<int, 8>{});
  f(std::integral_constant<int, 16>{});
}

int sm_count() {
  return at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_cuda(const at::Tensor& x_, const at::Tensor& weight_,
                                                                    const at::Tensor& bias_, double eps,
                                                                    const std::optional<at::Tensor>& residual) {
  check_norm_inputs(x_, weight_, bias_, eps, residual);
  const c10::cuda::CUDAGuard guard(x_.device());
  if (x_.size(1) > kMaxC) return layer_norm_gelu_composite(x_, weight_, bias_, eps, residual);
  const at::Tensor x = x_.contiguous(), w = weight_.contiguous(), b = bias_.contiguous();
  const bool has_res = residual.has_value() && residual->defined();
  const at::Tensor res = has_res ? residual->contiguous() : at::Tensor();
  const int64_t N = x.size(0);
  const int C = static_cast<int>(x.size(1));
  at::Tensor y = at::empty_like(x);
  const auto st = x.options().dtype(accumulation_dtype(x.scalar_type()));
  at::Tensor mean = at::empty({N}, st), rstd = at::empty({N}, st);
  if (N == 0) return {y, mean, rstd};
  const int64_t blocks = std::min<int64_t>((N + kWarps - 1) / kWarps, static_cast<int64_t>(sm_count()) * 16);
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "grt_layer_norm_gelu_cuda", [&] {
    using A = acc_t<scalar_t>;
    with_cpl(C, [&](auto cpl) {
      lng_forward<scalar_t, decltype(cpl)::value><<<blocks, kWarps * 32, 0, stream>>>(
          x.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(), b.data_ptr<scalar_t>(),
          has_res ? res.data_ptr<scalar_t>() : nullptr, y.data_ptr<scalar_t>(), mean.data_ptr<A>(),
          rstd.data_ptr<A>(), N, C, static_cast<A>(eps));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {y, mean, rstd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_backward_cuda(
    const at::Tensor& grad_, const at::Tensor& x_, const at::Tensor& weight_, const at::Tensor& bias_,
    const at::Tensor& mean_, const at::Tensor& rstd_) {
  check_norm_backward_inputs(grad_, x_, weight_, bias_, mean_, rstd_);
  const c10::cuda::CUDAGuard guard(x_.device());
  if (x_.size(1) > kMaxC) return layer_norm_gelu_backward_composite(grad_, x_, weight_, bias_, mean_, rstd_);
  const at::Tensor g = grad_.contiguous(), x = x_.contiguous(), w = weight_.contiguous(), b = bias_.contiguous(),
                   mean = mean_.contiguous(), rstd = rstd_.contiguous();
  const int64_t N = x.size(0);
  const int C = static_cast<int>(x.size(1));
  at::Tensor gx = at::empty_like(x), gw = at::empty_like(w), gb = at::empty_like(b);
  if (N == 0) return {gx, gw.zero_(), gb.zero_()};
  const int64_t per_block = static_cast<int64_t>(kWarps) * kRowsPerWarp;
  const int G = static_cast<int>(std::min<int64_t>((N + per_block - 1) / per_block, static_cast<int64_t>(sm_count()) * 4));
  const auto st = x.options().dtype(accumulation_dtype(x.scalar_type()));
  at::Tensor part_w = at::empty({G, C}, st), part_b = at::empty({G, C}, st);
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "grt_layer_norm_gelu_backward_cuda", [&] {
    using A = acc_t<scalar_t>;
    with_cpl(C, [&](auto cpl) {
      lng_backward_rows<scalar_t, decltype(cpl)::value><<<G, kWarps * 32, 2 * C * sizeof(A), stream>>>(
          g.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(), b.data_ptr<scalar_t>(),
          mean.data_ptr<A>(), rstd.data_ptr<A>(), gx.data_ptr<scalar_t>(), part_w.data_ptr<A>(),
          part_b.data_ptr<A>(), N, C);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
    lng_backward_sum<scalar_t><<<(C + 127) / 128, 128, 0, stream>>>(part_w.data_ptr<A>(), part_b.data_ptr<A>(),
                                                                    gw.data_ptr<scalar_t>(), gb.data_ptr<scalar_t>(),
                                                                    G, C);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {gx, gw, gb};
}

}  // namespace
}  // namespace cuda
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CUDA, m) {
  m.impl("layer_norm_gelu", &grt::cuda::layer_norm_gelu_cuda);
  m.impl("layer_norm_gelu_backward", &grt::cuda::layer_norm_gelu_backward_cuda);
}
