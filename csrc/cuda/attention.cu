// CUDA kernels of the fused Gaussian / softmax vector attention (formula and
// per-pair math: csrc/attention_math.h; op semantics: docs/ops.md).
//
// Thread layout (all kernels): a group of G threads (G a power of two <= 32)
// owns one row (a query row n, or a key row m for the CSR kernel); each
// thread owns V consecutive channels (16-byte loads: V = 4 for float, 8 for
// half/bfloat16 when C and the pointers allow, else V = 1) and strides by
// G*V over the channels, so any C works.  The K neighbours are walked in
// registers; accumulation (type A) is float32 for float32/float16/bfloat16
// and float64 for float64.
//
// Forward: one pass; softmax uses an online (running max) log-sum-exp and
// also writes lse[n,c] (type A) for the backward.
// Backward, rows kernel: grad_q[n] and grad_pe[n,j] are row-local; grad_k
// and grad_v are scattered with atomics into type-A buffers (16-byte float4
// atomics on sm_90), or, when `deterministic`, gathered by a second kernel over key rows
// through a reverse-neighbour CSR (stable sort of idx on the device), which
// recomputes each pair's weight and sums in a fixed order.
// Neither a nor k[idx]/v[idx] is stored as an (N, K, C) tensor.
// idx entries outside [0, M) are skipped like -1 (never read); the range
// check is the wrapper's opt-in (a host sync).

#include <ATen/ATen.h>
#include <ATen/AccumulateType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "checks.h"
#include "attention_math.h"

#include <cuda_runtime.h>

#include <cstdint>
#include <type_traits>

namespace grt {
namespace {

constexpr int kThreads = 256;

template <typename T>
using acc_t = at::acc_type<T, /*is_cuda=*/true>;  // float, or double for double

template <typename T, int V>
struct alignas(sizeof(T) * V) Pack {
  T x[V];
};

template <typename T, int V, typename A>
__device__ __forceinline__ void load(const T* __restrict__ p, A (&f)[V]) {
  const Pack<T, V> pk = *reinterpret_cast<const Pack<T, V>*>(p);
#pragma unroll
  for (int i = 0; i < V; ++i) f[i] = static_cast<A>(pk.x[i]);
}

template <typename T, int V, typename A>
__device__ __forceinline__ void store(T* __restrict__ p, const A (&f)[V]) {
  Pack<T, V> pk;
#pragma unroll
  for (int i = 0; i < V; ++i) pk.x[i] = static_cast<T>(f[i]);
  *reinterpret_cast<Pack<T, V>*>(p) = pk;
}

template <int V, typename A>
__device__ __forceinline__ void atomic_add_vec(A* p, const A (&x)[V]) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr bool kFloat4 = std::is_same_v<A, float> && V % 4 == 0;
#else
  constexpr bool kFloat4 = false;
#endif
  if constexpr (kFloat4) {
#pragma unroll
    for (int i = 0; i < V; i += 4) atomicAdd(reinterpret_cast<float4*>(p + i), make_float4(x[i], x[i + 1], x[i + 2], x[i + 3]));
  } else {
#pragma unroll
    for (int i = 0; i < V; ++i) atomicAdd(p + i, x[i]);
  }
}

// ----------------------------------------------------------------- forward

template <typename T, int V, bool SOFTMAX, bool PIV>
__global__ void __launch_bounds__(kThreads)
    gva_fwd_kernel(const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
                   const T* __restrict__ pe, const int64_t* __restrict__ idx, T* __restrict__ out,
                   acc_t<T>* __restrict__ lse, int64_t N, int64_t M, int K, int C, int G) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % G;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
  if (n >= N) return;
  const int64_t* __restrict__ in = idx + n * K;
  for (int c0 = lane * V; c0 < C; c0 += G * V) {
    A qv[V], acc[V], mx[V], s[V];
    load<T, V>(q + n * C + c0, qv);
#pragma unroll
    for (int i = 0; i < V; ++i) {
      acc[i] = A(0);
      mx[i] = -INFINITY;
      s[i] = A(0);
    }
#pragma unroll 4
    for (int j = 0; j < K; ++j) {
      // An absent neighbour reads row 0 (M > 0 here) and contributes nothing:
      // branch-free loads let the unrolled iterations' loads overlap.
      const int64_t m = in[j];
      const bool ok = valid_index(m, M);
      const int64_t ms = ok ? m : 0;
      A kv[V], vv[V], pv[V];
      load<T, V>(k + ms * C + c0, kv);
      load<T, V>(v + ms * C + c0, vv);
      load<T, V>(pe + (n * K + j) * C + c0, pv);
#pragma unroll
      for (int i = 0; i < V; ++i) {
        const A z = pair_z(qv[i], kv[i], pv[i]);
        const A val = pair_value<A, PIV>(vv[i], pv[i]);
        if (SOFTMAX) {
          if (!ok) {
          } else if (z > mx[i]) {  // new running max: rescale what was summed so far
            const A sc = gexp(mx[i] - z);
            s[i] = s[i] * sc + A(1);
            acc[i] = acc[i] * sc + val;
            mx[i] = z;
          } else {
            const A e = gexp(z - mx[i]);
            s[i] += e;
            acc[i] += e * val;
          }
        } else {
          acc[i] += ok ? gaussian_weight(z) * val : A(0);
        }
      }
    }
    if (SOFTMAX) {
      A l[V];
#pragma unroll
      for (int i = 0; i < V; ++i) softmax_finish(mx[i], s[i], acc[i], l[i]);
      store<A, V>(lse + n * C + c0, l);
    }
    store<T, V>(out + n * C + c0, acc);
  }
}

// ----------------------------------------------------------------- backward

// Rows kernel: grad_q, grad_pe; with ATOMIC also grad_k/grad_v (type-A buffers).
template <typename T, int V, bool SOFTMAX, bool PIV, bool ATOMIC>
__global__ void __launch_bounds__(kThreads)
    gva_bwd_rows_kernel(const T* __restrict__ go, const T* __restrict__ q, const T* __restrict__ k,
                        const T* __restrict__ v, const T* __restrict__ pe, const int64_t* __restrict__ idx,
                        const T* __restrict__ out, const acc_t<T>* __restrict__ lse, T* __restrict__ gq,
                        T* __restrict__ gpe, acc_t<T>* __restrict__ gk, acc_t<T>* __restrict__ gv, int64_t N,
                        int64_t M, int K, int C, int G) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % G;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
  if (n >= N) return;
  const int64_t* __restrict__ in = idx + n * K;
  for (int c0 = lane * V; c0 < C; c0 += G * V) {
    A qv[V], gv_[V], ov[V], lv[V], acc[V];
    load<T, V>(q + n * C + c0, qv);
    load<T, V>(go + n * C + c0, gv_);
    if (SOFTMAX) {
      load<T, V>(out + n * C + c0, ov);
      load<A, V>(lse + n * C + c0, lv);
    } else {
#pragma unroll
      for (int i = 0; i < V; ++i) ov[i] = lv[i] = A(0);
    }
#pragma unroll
    for (int i = 0; i < V; ++i) acc[i] = A(0);
#pragma unroll 4
    for (int j = 0; j < K; ++j) {
      const int64_t m = in[j];
      const bool ok = valid_index(m, M);
      const int64_t ms = ok ? m : 0;  // absent neighbour: read row 0, grads 0 (see forward)
      A kv[V], vv[V], pv[V], dz[V], ga[V], gpv[V];
      load<T, V>(k + ms * C + c0, kv);
      load<T, V>(v + ms * C + c0, vv);
      load<T, V>(pe + (n * K + j) * C + c0, pv);
#pragma unroll
      for (int i = 0; i < V; ++i) {
        pair_grad<A, SOFTMAX, PIV>(qv[i], kv[i], vv[i], pv[i], gv_[i], ov[i], lv[i], dz[i], ga[i]);
        dz[i] = ok ? dz[i] : A(0);
        ga[i] = ok ? ga[i] : A(0);
        acc[i] += dz[i];
        gpv[i] = PIV ? dz[i] + ga[i] : dz[i];
      }
      store<T, V>(gpe + (n * K + j) * C + c0, gpv);
      if (ATOMIC && ok) {
#pragma unroll
        for (int i = 0; i < V; ++i) dz[i] = -dz[i];
        atomic_add_vec<V>(gk + m * C + c0, dz);
        atomic_add_vec<V>(gv + m * C + c0, ga);
      }
    }
    store<T, V>(gq + n * C + c0, acc);
  }
}

// Keys kernel (deterministic path): grad_k[m], grad_v[m] summed over the
// pairs p = n*K + j with idx[p] == m, in increasing p (CSR rowptr/perm).
template <typename T, int V, bool SOFTMAX, bool PIV>
__global__ void __launch_bounds__(kThreads)
    gva_bwd_keys_kernel(const T* __restrict__ go, const T* __restrict__ q, const T* __restrict__ k,
                        const T* __restrict__ v, const T* __restrict__ pe, const T* __restrict__ out,
                        const acc_t<T>* __restrict__ lse, const int64_t* __restrict__ rowptr,
                        const int64_t* __restrict__ perm, T* __restrict__ gk, T* __restrict__ gv, int64_t M, int K,
                        int C, int G) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % G;
  const int64_t m = static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
  if (m >= M) return;
  const int64_t r0 = rowptr[m], r1 = rowptr[m + 1];
  for (int c0 = lane * V; c0 < C; c0 += G * V) {
    A kv[V], vv[V], ak[V], av[V];
    load<T, V>(k + m * C + c0, kv);
    load<T, V>(v + m * C + c0, vv);
#pragma unroll
    for (int i = 0; i < V; ++i) ak[i] = av[i] = A(0);
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t p = perm[r];
      const int64_t n = p / K;
      A qv[V], pv[V], gv_[V], ov[V], lv[V];
      load<T, V>(q + n * C + c0, qv);
      load<T, V>(pe + p * C + c0, pv);
      load<T, V>(go + n * C + c0, gv_);
      if (SOFTMAX) {
        load<T, V>(out + n * C + c0, ov);
        load<A, V>(lse + n * C + c0, lv);
      } else {
#pragma unroll
        for (int i = 0; i < V; ++i) ov[i] = lv[i] = A(0);
      }
#pragma unroll
      for (int i = 0; i < V; ++i) {
        A dz, ga;
        pair_grad<A, SOFTMAX, PIV>(qv[i], kv[i], vv[i], pv[i], gv_[i], ov[i], lv[i], dz, ga);
        ak[i] -= dz;
        av[i] += ga;
      }
    }
    store<T, V>(gk + m * C + c0, ak);
    store<T, V>(gv + m * C + c0, av);
  }
}

// ----------------------------------------------------------------- host side

bool aligned16(const at::Tensor& t) {
  return !t.defined() || t.numel() == 0 || reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0;
}

// Channels per thread: a 16-byte vector where C and every pointer allow it.
template <typename T>
int pick_vec(int64_t C, std::initializer_list<at::Tensor> ts) {
  constexpr int VMAX = 16 / sizeof(T);
  if (C % VMAX != 0) return 1;
  for (const auto& t : ts)
    if (!aligned16(t)) return 1;
  return VMAX;
}

int group_size(int64_t C, int vec) {
  const int64_t chunks = (C + vec - 1) / vec;
  int g = 1;
  while (g < 32 && g < chunks) g *= 2;
  return g;
}

unsigned grid_for(int64_t rows, int G) {
  const int64_t per_block = kThreads / G;
  return static_cast<unsigned>((rows + per_block - 1) / per_block);
}

void check_cuda_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pe,
                       const at::Tensor& idx, c10::string_view mode) {
  check_attention_inputs(q, k, v, pe, idx, mode);
  check_attention_dtype(q, {at::kFloat, at::kHalf, at::kBFloat16, at::kDouble});
}

// f(T{}) for the element type T of st (one of check_cuda_inputs' dtypes).
template <typename F>
void dispatch_dtype(at::ScalarType st, F&& f) {
  switch (st) {
    case at::kFloat: f(float{}); break;
    case at::kHalf: f(at::Half{}); break;
    case at::kBFloat16: f(at::BFloat16{}); break;
    case at::kDouble: f(double{}); break;
    default: TORCH_INTERNAL_ASSERT(false, "gaussian_vector_attention (CUDA): unsupported dtype ", st);
  }
}

std::tuple<at::Tensor, at::Tensor> gva_forward_cuda(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
                                                    const at::Tensor& pe_, const at::Tensor& idx_,
                                                    c10::string_view mode, bool pe_in_value) {
  check_cuda_inputs(q_, k_, v_, pe_, idx_, mode);
  const c10::cuda::CUDAGuard guard(q_.device());
  const bool softmax = mode == "softmax";
  auto q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous(), pe = pe_.contiguous(),
       idx = idx_.contiguous();
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0);
  const int K = static_cast<int>(M == 0 ? 0 : idx.size(1));  // no key rows: every neighbour is absent
  auto out = at::empty({N, C}, q.options());
  const auto lse_options = q.options().dtype(attention_lse_dtype(q.scalar_type()));
  auto lse = softmax ? at::empty({N, C}, lse_options) : at::empty({0}, lse_options);
  if (N == 0 || C == 0) return {out, lse};
  auto stream = at::cuda::getCurrentCUDAStream();
  dispatch_dtype(q.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    const int vec = pick_vec<T>(C, {q, k, v, pe, out, lse});
    const int G = group_size(C, vec);
    with_flags(softmax, pe_in_value, [&](auto sm, auto pv) {
      constexpr bool SM = decltype(sm)::value, PV = decltype(pv)::value;
      constexpr int VMAX = 16 / sizeof(T);
      auto launch = [&](auto vtag) {
        constexpr int VV = decltype(vtag)::value;
        gva_fwd_kernel<T, VV, SM, PV><<<grid_for(N, G), kThreads, 0, stream>>>(
            q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(), idx.data_ptr<int64_t>(),
            out.data_ptr<T>(), softmax ? lse.data_ptr<acc_t<T>>() : nullptr, N, M, K, static_cast<int>(C), G);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      if (vec == VMAX) launch(std::integral_constant<int, VMAX>{});
      else launch(std::integral_constant<int, 1>{});
    });
  });
  return {out, lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> gva_backward_cuda(
    const at::Tensor& go_, const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& pe_,
    const at::Tensor& idx_, const at::Tensor& out_, const at::Tensor& lse_, c10::string_view mode, bool pe_in_value,
    bool deterministic) {
  check_cuda_inputs(q_, k_, v_, pe_, idx_, mode);
  const c10::cuda::CUDAGuard guard(q_.device());
  const bool softmax = mode == "softmax";
  check_attention_backward_inputs(go_, q_, out_, lse_, softmax);
  auto go = go_.contiguous(), q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous(),
       pe = pe_.contiguous(), idx = idx_.contiguous();
  at::Tensor out = softmax ? out_.contiguous() : at::Tensor(), lse = softmax ? lse_.contiguous() : at::Tensor();
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0);
  const int K = static_cast<int>(idx.size(1));
  auto gq = at::empty_like(q), gpe = at::empty_like(pe);
  if (N == 0 || C == 0 || M == 0 || K == 0) {
    gq.zero_();
    gpe.zero_();
    return {gq, at::zeros_like(k), at::zeros_like(v), gpe};
  }
  const at::ScalarType acc_dtype = attention_lse_dtype(q.scalar_type());
  at::Tensor gk, gv, gk_acc, gv_acc, rowptr, perm;
  if (deterministic) {
    gk = at::empty_like(k);
    gv = at::empty_like(v);
    auto flat = idx.reshape({-1});
    auto keys = at::where(flat.ge(0).logical_and(flat.lt(M)), flat, at::scalar_tensor(M, flat.options()));
    auto sorted = at::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false);
    perm = std::get<1>(sorted).contiguous();
    rowptr = at::searchsorted(std::get<0>(sorted), at::arange(M + 1, flat.options())).contiguous();
  } else {
    gk_acc = at::zeros({M, C}, k.options().dtype(acc_dtype));
    gv_acc = at::zeros({M, C}, v.options().dtype(acc_dtype));
  }
  auto stream = at::cuda::getCurrentCUDAStream();
  dispatch_dtype(q.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    const int vec = pick_vec<T>(C, {go, q, k, v, pe, out, lse, gq, gpe, gk, gv, gk_acc, gv_acc});
    const int G = group_size(C, vec);
    with_flags(softmax, pe_in_value, [&](auto sm, auto pv) {
      constexpr bool SM = decltype(sm)::value, PV = decltype(pv)::value;
      constexpr int VMAX = 16 / sizeof(T);
      auto launch = [&](auto vtag) {
        constexpr int VV = decltype(vtag)::value;
        const T* outp = SM ? out.data_ptr<T>() : nullptr;
        const acc_t<T>* lsep = SM ? lse.data_ptr<acc_t<T>>() : nullptr;
        if (deterministic) {
          gva_bwd_rows_kernel<T, VV, SM, PV, false><<<grid_for(N, G), kThreads, 0, stream>>>(
              go.data_ptr<T>(), q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(),
              idx.data_ptr<int64_t>(), outp, lsep, gq.data_ptr<T>(), gpe.data_ptr<T>(), nullptr, nullptr, N, M, K,
              static_cast<int>(C), G);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
          gva_bwd_keys_kernel<T, VV, SM, PV><<<grid_for(M, G), kThreads, 0, stream>>>(
              go.data_ptr<T>(), q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(), outp, lsep,
              rowptr.data_ptr<int64_t>(), perm.data_ptr<int64_t>(), gk.data_ptr<T>(), gv.data_ptr<T>(), M, K,
              static_cast<int>(C), G);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        } else {
          gva_bwd_rows_kernel<T, VV, SM, PV, true><<<grid_for(N, G), kThreads, 0, stream>>>(
              go.data_ptr<T>(), q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(),
              idx.data_ptr<int64_t>(), outp, lsep, gq.data_ptr<T>(), gpe.data_ptr<T>(), gk_acc.data_ptr<acc_t<T>>(),
              gv_acc.data_ptr<acc_t<T>>(), N, M, K, static_cast<int>(C), G);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        }
      };
      if (vec == VMAX) launch(std::integral_constant<int, VMAX>{});
      else launch(std::integral_constant<int, 1>{});
    });
  });
  if (!deterministic) {
    gk = acc_dtype == k.scalar_type() ? gk_acc : gk_acc.to(k.scalar_type());
    gv = acc_dtype == v.scalar_type() ? gv_acc : gv_acc.to(v.scalar_type());
  }
  return {gq, gk, gv, gpe};
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CUDA, m) {
  m.impl("gaussian_vector_attention", &grt::gva_forward_cuda);
  m.impl("gaussian_vector_attention_backward", &grt::gva_backward_cuda);
}
