// Softmax over all entries of each cloud, per channel: CUDA kernels of
// grt::segment_softmax(_backward).  The formula, layout and edge cases are
// those of the CPU kernels (csrc/cpu/segment.cpp, which also holds the
// Autograd kernel of both backends).
//
// Three kernels each way, whatever the number of clouds B, no atomics (so
// bitwise repeatable) and no host sync:
//   1. partial: block (g, b, channel tile) walks every G-th group of kThreadsY
//      entries of cloud b (G blocks per cloud, from the mean cloud size) and
//      writes one partial per (b, g, channel): forward (max, sum of exp) with
//      the running rescale of an online softmax, backward sum of g * w; and the
//      valid-entry count per (b, g).
//   2. combine: a thread per (b, channel) merges the G partials into the
//      cloud's statistics (forward: max and factor or divisor, backward: t).
//   3. write: the layout of kernel 1; every entry's output from them.
// A block is kThreadsX channels x kThreadsY entries: a warp reads 32
// consecutive channels of one entry (coalesced rows).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <climits>
#include <cstdint>
#include <limits>
#include <optional>
#include <type_traits>

#include "checks.h"

namespace grt {
namespace cuda {
namespace {

constexpr int kThreadsX = 32;  // channels per block
constexpr int kThreadsY = 8;   // entries per block step
constexpr int64_t kEntriesPerBlock = 256;
constexpr int64_t kMaxBlocksPerCloud = 1024;

template <typename acc_t>
__device__ __forceinline__ acc_t dexp(acc_t x) {
  if constexpr (std::is_same_v<acc_t, double>) {
    return ::exp(x);
  } else {
    return expf(x);
  }
}

struct Geometry {
  int64_t B, N, K, C;
  int G;  // blocks per cloud
};

// What the block of a partial / write kernel covers: cloud b, its g-th share of the entries
// (first, first + step, ... < last for this thread's row of the block) and channel c.
struct Span {
  int64_t b, slot, c, first, last, step;
  __device__ Span(const int64_t* off, const Geometry& geo) {
    b = blockIdx.x / geo.G;
    slot = blockIdx.x;  // = b * G + g
    c = static_cast<int64_t>(blockIdx.y) * kThreadsX + threadIdx.x;
    int64_t start, end;
    segment(off, b, geo.N, start, end);
    first = start * geo.K + (blockIdx.x % geo.G) * kThreadsY + threadIdx.y;
    last = end * geo.K;
    step = static_cast<int64_t>(geo.G) * kThreadsY;
  }
};

// The block's valid-entry count (the per-row counts of its kThreadsY rows, in sc) into pcount.
__device__ __forceinline__ void write_count(const int* sc, int64_t slot, int* pcount) {
  if (threadIdx.x == 0 && threadIdx.y == 0 && blockIdx.y == 0) {
    int total = 0;
    for (int y = 0; y < kThreadsY; ++y) total += sc[y];
    pcount[slot] = total;
  }
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreadsX* kThreadsY)
    forward_partial(const scalar_t* __restrict__ x, const bool* __restrict__ mask, const int64_t* __restrict__ off,
                    Geometry geo, acc_t* __restrict__ pmax, acc_t* __restrict__ psum, int* __restrict__ pcount) {
  __shared__ acc_t sm[kThreadsY][kThreadsX];
  __shared__ acc_t ss[kThreadsY][kThreadsX];
  __shared__ int sc[kThreadsY];
  const int tx = threadIdx.x, ty = threadIdx.y;
  const Span sp(off, geo);
  acc_t m = std::numeric_limits<acc_t>::lowest(), s = acc_t(0);
  int n = 0;
  for (int64_t e = sp.first; e < sp.last; e += sp.step) {
    if (mask != nullptr && !mask[e]) continue;
    ++n;
    if (sp.c < geo.C) {
      const acc_t v = static_cast<acc_t>(x[e * geo.C + sp.c]);
      if (v > m) {  // a new maximum: rescale the sum (NaN never gets here; its exp makes s NaN)
        s = s * dexp(m - v) + acc_t(1);
        m = v;
      } else {
        s += dexp(v - m);
      }
    }
  }
  sm[ty][tx] = m;
  ss[ty][tx] = s;
  if (tx == 0) sc[ty] = n;
  __syncthreads();
  if (ty != 0) return;
  for (int y = 1; y < kThreadsY; ++y) {
    const acc_t m2 = sm[y][tx], s2 = ss[y][tx];
    const acc_t mm = m2 > m ? m2 : m;
    s = s * dexp(m - mm) + s2 * dexp(m2 - mm);
    m = mm;
  }
  if (sp.c < geo.C) {
    pmax[sp.slot * geo.C + sp.c] = m;
    psum[sp.slot * geo.C + sp.c] = s;
  }
  write_count(sc, sp.slot, pcount);
}

// stat_a = the cloud's max, stat_b = n / S (mean_one) or S.
template <typename acc_t>
__global__ void forward_combine(const acc_t* __restrict__ pmax, const acc_t* __restrict__ psum,
                                const int* __restrict__ pcount, Geometry geo, bool mean_one, acc_t* __restrict__ stat_a,
                                acc_t* __restrict__ stat_b) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= geo.B * geo.C) return;
  const int64_t b = i / geo.C, c = i % geo.C;
  acc_t m = std::numeric_limits<acc_t>::lowest(), s = acc_t(0);
  int64_t n = 0;
  for (int g = 0; g < geo.G; ++g) {
    const int64_t slot = b * geo.G + g;
    const acc_t m2 = pmax[slot * geo.C + c], s2 = psum[slot * geo.C + c];
    const acc_t mm = m2 > m ? m2 : m;
    s = s * dexp(m - mm) + s2 * dexp(m2 - mm);
    m = mm;
    n += pcount[slot];
  }
  const acc_t sum = s < std::numeric_limits<acc_t>::min() ? std::numeric_limits<acc_t>::min() : s;
  stat_a[i] = m;
  stat_b[i] = mean_one ? static_cast<acc_t>(n) / sum : sum;
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kThreadsX* kThreadsY)
    forward_write(const scalar_t* __restrict__ x, const bool* __restrict__ mask, const int64_t* __restrict__ off,
                  Geometry geo, bool mean_one, const acc_t* __restrict__ stat_a, const acc_t* __restrict__ stat_b,
                  acc_t* __restrict__ w) {
  const Span sp(off, geo);
  if (sp.c >= geo.C) return;
  const acc_t m = stat_a[sp.b * geo.C + sp.c], f = stat_b[sp.b * geo.C + sp.c];
  for (int64_t e = sp.first; e < sp.last; e += sp.step) {
    const bool valid = mask == nullptr || mask[e];
    const acc_t ex = valid ? dexp(static_cast<acc_t>(x[e * geo.C + sp.c]) - m) : acc_t(0);
    w[e * geo.C + sp.c] = mean_one ? ex * f : ex / f;
  }
}

template <typename acc_t>
__global__ void __launch_bounds__(kThreadsX* kThreadsY)
    backward_partial(const acc_t* __restrict__ gr, const acc_t* __restrict__ w, const bool* __restrict__ mask,
                     const int64_t* __restrict__ off, Geometry geo, acc_t* __restrict__ pdot, int* __restrict__ pcount) {
  __shared__ acc_t sd[kThreadsY][kThreadsX];
  __shared__ int sc[kThreadsY];
  const int tx = threadIdx.x, ty = threadIdx.y;
  const Span sp(off, geo);
  acc_t d = acc_t(0);
  int n = 0;
  for (int64_t e = sp.first; e < sp.last; e += sp.step) {
    if (mask != nullptr && !mask[e]) continue;
    ++n;
    if (sp.c < geo.C) d += gr[e * geo.C + sp.c] * w[e * geo.C + sp.c];
  }
  sd[ty][tx] = d;
  if (tx == 0) sc[ty] = n;
  __syncthreads();
  if (ty != 0) return;
  for (int y = 1; y < kThreadsY; ++y) d += sd[y][tx];
  if (sp.c < geo.C) pdot[sp.slot * geo.C + sp.c] = d;
  write_count(sc, sp.slot, pcount);
}

template <typename acc_t>
__global__ void backward_combine(const acc_t* __restrict__ pdot, const int* __restrict__ pcount, Geometry geo,
                                 bool mean_one, acc_t* __restrict__ stat_t) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= geo.B * geo.C) return;
  const int64_t b = i / geo.C, c = i % geo.C;
  acc_t d = acc_t(0);
  int64_t n = 0;
  for (int g = 0; g < geo.G; ++g) {
    const int64_t slot = b * geo.G + g;
    d += pdot[slot * geo.C + c];
    n += pcount[slot];
  }
  stat_t[i] = n > 0 ? d / (mean_one ? static_cast<acc_t>(n) : acc_t(1)) : acc_t(0);
}

template <typename acc_t>
__global__ void __launch_bounds__(kThreadsX* kThreadsY)
    backward_write(const acc_t* __restrict__ gr, const acc_t* __restrict__ w, const bool* __restrict__ mask,
                   const int64_t* __restrict__ off, Geometry geo, const acc_t* __restrict__ stat_t,
                   acc_t* __restrict__ gx) {
  const Span sp(off, geo);
  if (sp.c >= geo.C) return;
  const acc_t t = stat_t[sp.b * geo.C + sp.c];
  for (int64_t e = sp.first; e < sp.last; e += sp.step) {
    const bool valid = mask == nullptr || mask[e];
    const int64_t i = e * geo.C + sp.c;
    gx[i] = valid ? w[i] * (gr[i] - t) : acc_t(0);
  }
}

// Blocks per cloud from the mean cloud (host-known sizes only: N, K, B).
Geometry geometry(const at::Tensor& t, int64_t B) {
  Geometry geo;
  geo.B = B;
  geo.N = t.size(0);
  geo.K = t.dim() == 3 ? t.size(1) : 1;
  geo.C = t.size(-1);
  const int64_t mean = (geo.N * geo.K + B - 1) / std::max<int64_t>(B, 1);
  int64_t G = std::min<int64_t>(std::max<int64_t>((mean + kEntriesPerBlock - 1) / kEntriesPerBlock, 1),
                                kMaxBlocksPerCloud);
  G = std::max<int64_t>(std::min<int64_t>(G, INT_MAX / std::max<int64_t>(B, 1)), 1);
  geo.G = static_cast<int>(G);
  return geo;
}

void check_grid(const Geometry& geo) {
  TORCH_CHECK_VALUE(geo.B * geo.G <= INT_MAX && (geo.C + kThreadsX - 1) / kThreadsX <= 65535,
                    GRT_SEGSM "too many clouds (", geo.B, ") or channels (", geo.C, ") for the CUDA kernels");
}

at::Tensor segment_softmax_cuda(const at::Tensor& scores, const at::Tensor& offset,
                                const std::optional<at::Tensor>& mask, bool mean_one) {
  check_segment_inputs(scores, offset, mask);
  const c10::cuda::CUDAGuard guard(scores.device());
  const at::ScalarType wt = accumulation_dtype(scores.scalar_type());
  at::Tensor w = at::empty(scores.sizes(), scores.options().dtype(wt));
  const int64_t B = offset.numel();
  if (w.numel() == 0 || B == 0) return w.zero_();
  const Geometry geo = geometry(scores, B);
  check_grid(geo);
  const at::Tensor x = scores.contiguous(), off = offset.to(at::kLong).contiguous();
  at::Tensor keep;
  const bool* mp = segment_mask_data(mask, keep);
  const int64_t slots = geo.B * geo.G;
  at::Tensor part = at::empty({2 * slots * geo.C + 2 * geo.B * geo.C}, scores.options().dtype(wt));
  at::Tensor count = at::empty({slots}, scores.options().dtype(at::kInt));
  const dim3 block(kThreadsX, kThreadsY);
  const dim3 grid(static_cast<unsigned int>(slots), static_cast<unsigned int>((geo.C + kThreadsX - 1) / kThreadsX));
  const int64_t stats = geo.B * geo.C;
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "grt_segment_softmax_cuda", [&] {
    using acc_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;
    acc_t* pmax = part.data_ptr<acc_t>();
    acc_t* psum = pmax + slots * geo.C;
    acc_t* sa = psum + slots * geo.C;
    acc_t* sb = sa + stats;
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const int64_t* op = off.data_ptr<int64_t>();
    forward_partial<scalar_t, acc_t><<<grid, block, 0, stream>>>(xp, mp, op, geo, pmax, psum, count.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    forward_combine<acc_t><<<static_cast<unsigned int>((stats + 255) / 256), 256, 0, stream>>>(
        pmax, psum, count.data_ptr<int>(), geo, mean_one, sa, sb);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    forward_write<scalar_t, acc_t><<<grid, block, 0, stream>>>(xp, mp, op, geo, mean_one, sa, sb, w.data_ptr<acc_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return w;
}

at::Tensor segment_softmax_backward_cuda(const at::Tensor& grad, const at::Tensor& weights, const at::Tensor& offset,
                                         const std::optional<at::Tensor>& mask, bool mean_one) {
  check_segment_backward_inputs(grad, weights, offset, mask);
  const c10::cuda::CUDAGuard guard(weights.device());
  at::Tensor gx = at::empty(weights.sizes(), weights.options());
  const int64_t B = offset.numel();
  if (gx.numel() == 0 || B == 0) return gx.zero_();
  const Geometry geo = geometry(weights, B);
  check_grid(geo);
  const at::Tensor g = grad.contiguous(), w = weights.contiguous(), off = offset.to(at::kLong).contiguous();
  at::Tensor keep;
  const bool* mp = segment_mask_data(mask, keep);
  const int64_t slots = geo.B * geo.G, stats = geo.B * geo.C;
  at::Tensor part = at::empty({slots * geo.C + stats}, weights.options());
  at::Tensor count = at::empty({slots}, weights.options().dtype(at::kInt));
  const dim3 block(kThreadsX, kThreadsY);
  const dim3 grid(static_cast<unsigned int>(slots), static_cast<unsigned int>((geo.C + kThreadsX - 1) / kThreadsX));
  const auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(w.scalar_type(), "grt_segment_softmax_backward_cuda", [&] {
    scalar_t* pdot = part.data_ptr<scalar_t>();
    scalar_t* st = pdot + slots * geo.C;
    const scalar_t *gp = g.data_ptr<scalar_t>(), *wp = w.data_ptr<scalar_t>();
    const int64_t* op = off.data_ptr<int64_t>();
    backward_partial<scalar_t><<<grid, block, 0, stream>>>(gp, wp, mp, op, geo, pdot, count.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    backward_combine<scalar_t><<<static_cast<unsigned int>((stats + 255) / 256), 256, 0, stream>>>(
        pdot, count.data_ptr<int>(), geo, mean_one, st);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    backward_write<scalar_t><<<grid, block, 0, stream>>>(gp, wp, mp, op, geo, st, gx.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return gx;
}

}  // namespace
}  // namespace cuda
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CUDA, m) {
  m.impl("segment_softmax", &grt::cuda::segment_softmax_cuda);
  m.impl("segment_softmax_backward", &grt::cuda::segment_softmax_backward_cuda);
}
