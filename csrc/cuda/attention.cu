// CUDA kernels of the fused Gaussian / softmax vector attention (DESIGN.md §2).
//
//   z[n,j,c] = q[n,c] - k[idx[n,j],c] + pe[n,j,c]
//   gaussian: a = exp(-z^2/2);   softmax: a = softmax_j(z)  (valid j only)
//   out[n,c] = sum_j a[n,j,c] * (v[idx[n,j],c] + (pe_in_value ? pe[n,j,c] : 0))
//
// Thread layout (all kernels): a group of G threads (G a power of two <= 32)
// owns one row (a query row n, or a key row m for the CSR kernel); each
// thread owns V consecutive channels (16-byte loads: V = 4 for float, 8 for
// half/bfloat16 when C and the pointers allow, else V = 1) and strides by
// G*V over the channels, so any C works.  The K neighbours are walked in
// registers; accumulation is float32 for every dtype.
//
// Forward: one pass; softmax uses an online (running max) log-sum-exp and
// also writes lse[n,c] (float32) for the backward.
// Backward, rows kernel: grad_q[n] and grad_pe[n,j] are row-local; grad_k
// and grad_v are scattered with float32 atomics (16-byte vector atomics on
// sm_90), or, when `deterministic`, gathered by a second kernel over key rows
// through a reverse-neighbour CSR (stable sort of idx on the device), which
// recomputes each pair's weight and sums in a fixed order.
// Neither a nor k[idx]/v[idx] is stored as an (N, K, C) tensor.

#include <ATen/ATen.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "attention_checks.h"

#include <cuda_runtime.h>

#include <cstdint>
#include <type_traits>

namespace grt {
namespace {

constexpr int kThreads = 256;
constexpr float kZClamp = 1.0e4f;  // exp(-z^2/2) == 0 long before; keeps z*a finite

template <typename T, int V>
struct alignas(sizeof(T) * V) Pack {
  T x[V];
};

template <typename T, int V>
__device__ __forceinline__ void load(const T* __restrict__ p, float (&f)[V]) {
  const Pack<T, V> pk = *reinterpret_cast<const Pack<T, V>*>(p);
#pragma unroll
  for (int i = 0; i < V; ++i) f[i] = static_cast<float>(pk.x[i]);
}

template <typename T, int V>
__device__ __forceinline__ void store(T* __restrict__ p, const float (&f)[V]) {
  Pack<T, V> pk;
#pragma unroll
  for (int i = 0; i < V; ++i) pk.x[i] = static_cast<T>(f[i]);
  *reinterpret_cast<Pack<T, V>*>(p) = pk;
}

template <int V>
__device__ __forceinline__ void atomic_add_vec(float* p, const float (&x)[V]) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  if constexpr (V % 4 == 0) {
#pragma unroll
    for (int i = 0; i < V; i += 4) atomicAdd(reinterpret_cast<float4*>(p + i), make_float4(x[i], x[i + 1], x[i + 2], x[i + 3]));
    return;
  }
#endif
#pragma unroll
  for (int i = 0; i < V; ++i) atomicAdd(p + i, x[i]);
}

__device__ __forceinline__ bool valid_index(int64_t m, int64_t M) { return m >= 0 && m < M; }

template <bool SOFTMAX, bool PIV>
__device__ __forceinline__ void pair_grad(float qc, float kc, float vc, float pc, float gc, float oc, float lc,
                                          float& dz, float& ga) {
  const float val = PIV ? vc + pc : vc;
  if (SOFTMAX) {
    const float a = expf(qc - kc + pc - lc);
    ga = gc * a;
    dz = ga * (val - oc);
  } else {
    const float z = fminf(fmaxf(qc - kc + pc, -kZClamp), kZClamp);
    const float a = expf(-0.5f * z * z);
    ga = gc * a;
    dz = -z * ga * val;
  }
}

// ----------------------------------------------------------------- forward

template <typename T, int V, bool SOFTMAX, bool PIV>
__global__ void __launch_bounds__(kThreads)
    gva_fwd_kernel(const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
                   const T* __restrict__ pe, const int64_t* __restrict__ idx, T* __restrict__ out,
                   float* __restrict__ lse, int64_t N, int64_t M, int K, int C, int G) {
  const int lane = threadIdx.x % G;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
  if (n >= N) return;
  const int64_t* __restrict__ in = idx + n * K;
  for (int c0 = lane * V; c0 < C; c0 += G * V) {
    float qv[V], acc[V], mx[V], s[V];
    load<T, V>(q + n * C + c0, qv);
#pragma unroll
    for (int i = 0; i < V; ++i) {
      acc[i] = 0.f;
      mx[i] = -INFINITY;
      s[i] = 0.f;
    }
#pragma unroll 4
    for (int j = 0; j < K; ++j) {
      // An absent neighbour reads row 0 (M > 0 here) and contributes nothing:
      // branch-free loads let the unrolled iterations' loads overlap.
      const int64_t m = in[j];
      const bool ok = valid_index(m, M);
      const int64_t ms = ok ? m : 0;
      float kv[V], vv[V], pv[V];
      load<T, V>(k + ms * C + c0, kv);
      load<T, V>(v + ms * C + c0, vv);
      load<T, V>(pe + (n * K + j) * C + c0, pv);
#pragma unroll
      for (int i = 0; i < V; ++i) {
        const float z = qv[i] - kv[i] + pv[i];
        const float val = PIV ? vv[i] + pv[i] : vv[i];
        if (SOFTMAX) {
          if (!ok) {
          } else if (z > mx[i]) {  // new running max: rescale what was summed so far
            const float sc = expf(mx[i] - z);
            s[i] = s[i] * sc + 1.f;
            acc[i] = acc[i] * sc + val;
            mx[i] = z;
          } else {
            const float e = expf(z - mx[i]);
            s[i] += e;
            acc[i] += e * val;
          }
        } else {
          const float zc = fminf(fmaxf(z, -kZClamp), kZClamp);
          const float a = expf(-0.5f * zc * zc);
          acc[i] += ok ? a * val : 0.f;
        }
      }
    }
    if (SOFTMAX) {
      float l[V];
#pragma unroll
      for (int i = 0; i < V; ++i) {
        const bool any = s[i] > 0.f;
        l[i] = any ? mx[i] + logf(s[i]) : 0.f;
        acc[i] = any ? acc[i] / s[i] : 0.f;
      }
      store<float, V>(lse + n * C + c0, l);
    }
    store<T, V>(out + n * C + c0, acc);
  }
}

// ----------------------------------------------------------------- backward

// Rows kernel: grad_q, grad_pe; with ATOMIC also grad_k/grad_v (float32 buffers).
template <typename T, int V, bool SOFTMAX, bool PIV, bool ATOMIC>
__global__ void __launch_bounds__(kThreads)
    gva_bwd_rows_kernel(const T* __restrict__ go, const T* __restrict__ q, const T* __restrict__ k,
                        const T* __restrict__ v, const T* __restrict__ pe, const int64_t* __restrict__ idx,
                        const T* __restrict__ out, const float* __restrict__ lse, T* __restrict__ gq,
                        T* __restrict__ gpe, float* __restrict__ gk, float* __restrict__ gv, int64_t N, int64_t M,
                        int K, int C, int G) {
  const int lane = threadIdx.x % G;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
  if (n >= N) return;
  const int64_t* __restrict__ in = idx + n * K;
  for (int c0 = lane * V; c0 < C; c0 += G * V) {
    float qv[V], gv_[V], ov[V], lv[V], acc[V];
    load<T, V>(q + n * C + c0, qv);
    load<T, V>(go + n * C + c0, gv_);
    if (SOFTMAX) {
      load<T, V>(out + n * C + c0, ov);
      load<float, V>(lse + n * C + c0, lv);
    } else {
#pragma unroll
      for (int i = 0; i < V; ++i) ov[i] = lv[i] = 0.f;
    }
#pragma unroll
    for (int i = 0; i < V; ++i) acc[i] = 0.f;
#pragma unroll 4
    for (int j = 0; j < K; ++j) {
      const int64_t m = in[j];
      const bool ok = valid_index(m, M);
      const int64_t ms = ok ? m : 0;  // absent neighbour: read row 0, grads 0 (see forward)
      float kv[V], vv[V], pv[V], dz[V], ga[V], gpv[V];
      load<T, V>(k + ms * C + c0, kv);
      load<T, V>(v + ms * C + c0, vv);
      load<T, V>(pe + (n * K + j) * C + c0, pv);
#pragma unroll
      for (int i = 0; i < V; ++i) {
        pair_grad<SOFTMAX, PIV>(qv[i], kv[i], vv[i], pv[i], gv_[i], ov[i], lv[i], dz[i], ga[i]);
        dz[i] = ok ? dz[i] : 0.f;
        ga[i] = ok ? ga[i] : 0.f;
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
                        const float* __restrict__ lse, const int64_t* __restrict__ rowptr,
                        const int64_t* __restrict__ perm, T* __restrict__ gk, T* __restrict__ gv, int64_t M, int K,
                        int C, int G) {
  const int lane = threadIdx.x % G;
  const int64_t m = static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
  if (m >= M) return;
  const int64_t r0 = rowptr[m], r1 = rowptr[m + 1];
  for (int c0 = lane * V; c0 < C; c0 += G * V) {
    float kv[V], vv[V], ak[V], av[V];
    load<T, V>(k + m * C + c0, kv);
    load<T, V>(v + m * C + c0, vv);
#pragma unroll
    for (int i = 0; i < V; ++i) ak[i] = av[i] = 0.f;
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t p = perm[r];
      const int64_t n = p / K;
      float qv[V], pv[V], gv_[V], ov[V], lv[V];
      load<T, V>(q + n * C + c0, qv);
      load<T, V>(pe + p * C + c0, pv);
      load<T, V>(go + n * C + c0, gv_);
      if (SOFTMAX) {
        load<T, V>(out + n * C + c0, ov);
        load<float, V>(lse + n * C + c0, lv);
      } else {
#pragma unroll
        for (int i = 0; i < V; ++i) ov[i] = lv[i] = 0.f;
      }
#pragma unroll
      for (int i = 0; i < V; ++i) {
        float dz, ga;
        pair_grad<SOFTMAX, PIV>(qv[i], kv[i], vv[i], pv[i], gv_[i], ov[i], lv[i], dz, ga);
        ak[i] -= dz;
        av[i] += ga;
      }
    }
    store<T, V>(gk + m * C + c0, ak);
    store<T, V>(gv + m * C + c0, av);
  }
}

// ----------------------------------------------------------------- host side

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

void check_common(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pe,
                  const at::Tensor& idx, c10::string_view mode) {
  check_attention_inputs(q, k, v, pe, idx, mode);
  const auto st = q.scalar_type();
  TORCH_CHECK(st == at::kFloat || st == at::kHalf || st == at::kBFloat16,
              "gaussian_vector_attention (CUDA): dtype must be float32, float16 or bfloat16, got ", st);
}

template <typename F>
void dispatch_dtype(at::ScalarType st, F&& f) {
  switch (st) {
    case at::kFloat: f(float{}); break;
    case at::kHalf: f(at::Half{}); break;
    case at::kBFloat16: f(at::BFloat16{}); break;
    default: TORCH_CHECK(false, "gaussian_vector_attention (CUDA): unsupported dtype ", st);
  }
}

std::tuple<at::Tensor, at::Tensor> gva_forward_cuda(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
                                                    const at::Tensor& pe_, const at::Tensor& idx_,
                                                    c10::string_view mode, bool pe_in_value) {
  check_common(q_, k_, v_, pe_, idx_, mode);
  const c10::cuda::CUDAGuard guard(q_.device());
  const bool softmax = mode == "softmax";
  auto q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous(), pe = pe_.contiguous(),
       idx = idx_.contiguous();
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0);
  const int K = static_cast<int>(M == 0 ? 0 : idx.size(1));  // no key rows: every neighbour is absent
  auto out = at::empty({N, C}, q.options());
  auto lse = softmax ? at::empty({N, C}, q.options().dtype(at::kFloat)) : at::empty({0}, q.options().dtype(at::kFloat));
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
            out.data_ptr<T>(), softmax ? lse.data_ptr<float>() : nullptr, N, M, K, static_cast<int>(C), G);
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
  check_common(q_, k_, v_, pe_, idx_, mode);
  const c10::cuda::CUDAGuard guard(q_.device());
  const bool softmax = mode == "softmax";
  TORCH_CHECK(go_.sizes() == q_.sizes() && go_.scalar_type() == q_.scalar_type() && go_.device() == q_.device(),
              "gaussian_vector_attention_backward: grad_out must be (N, C) in the dtype and on the device of q");
  if (softmax) {
    TORCH_CHECK(out_.sizes() == q_.sizes() && out_.scalar_type() == q_.scalar_type() && lse_.sizes() == q_.sizes() &&
                    lse_.scalar_type() == at::kFloat && out_.device() == q_.device() && lse_.device() == q_.device(),
                "gaussian_vector_attention_backward: softmax mode needs the forward's out and lse (N, C)");
  }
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
  const bool f32 = q.scalar_type() == at::kFloat;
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
    gk_acc = at::zeros({M, C}, k.options().dtype(at::kFloat));
    gv_acc = at::zeros({M, C}, v.options().dtype(at::kFloat));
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
        const float* lsep = SM ? lse.data_ptr<float>() : nullptr;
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
              idx.data_ptr<int64_t>(), outp, lsep, gq.data_ptr<T>(), gpe.data_ptr<T>(), gk_acc.data_ptr<float>(),
              gv_acc.data_ptr<float>(), N, M, K, static_cast<int>(C), G);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        }
      };
      if (vec == VMAX) launch(std::integral_constant<int, VMAX>{});
      else launch(std::integral_constant<int, 1>{});
    });
  });
  if (!deterministic) {
    gk = f32 ? gk_acc : gk_acc.to(k.scalar_type());
    gv = f32 ? gv_acc : gv_acc.to(v.scalar_type());
  }
  return {gq, gk, gv, gpe};
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CUDA, m) {
  m.impl("gaussian_vector_attention", &grt::gva_forward_cuda);
  m.impl("gaussian_vector_attention_backward", &grt::gva_backward_cuda);
}
