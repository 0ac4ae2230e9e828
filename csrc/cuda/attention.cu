// CUDA kernels of the fused Gaussian / softmax vector attention (formula and
// per-pair math: csrc/attention_math.h; op semantics: docs/ops.md).
//
// Thread layout (all kernels): a group of G threads (G a power of two <= 32)
// owns one row (a query row n, or a key row m for the CSR kernel), so a warp
// holds 32/G rows; each thread owns V consecutive channels (one 16-byte
// vector: V = 4 for float, 8 for half/bfloat16, 2 for double, when C, the row
// strides and the pointers allow; else V = 1) and strides by G*V over the
// channels, so any C works.  The K neighbours are walked in chunks of KC: the
// chunk's KC indices are read first, then all its k, v and pe loads are
// issued before any of them is used (KC loads of each in flight per thread);
// k, v, q go through the read-only path (__ldg), pe is streamed (__ldcs,
// evict-first: it is read once) and grad_pe is written with __stcs.
// Accumulation (type A) is float32 for float32/float16/bfloat16 and float64
// for float64.  q, k, v rows may be strided (stride(0) >= C, stride(1) == 1:
// the column chunks of one Linear output), read in place.
//
// Forward: one pass; softmax keeps a running max per channel, rescaled once
// per chunk (KC + 1 exponentials per KC pairs, no data-dependent branch),
// and also writes lse[n,c] (type A) for the backward.
// Backward, rows kernel: grad_q[n] and grad_pe[n,j] are row-local; grad_k
// and grad_v are scattered with atomics into type-A buffers zeroed by
// cudaMemsetAsync (16-byte float4 atomics on sm_90; for half types the
// float32 buffers are then cast by one kernel), or, when `deterministic`,
// gathered by a second kernel over key rows through a reverse-neighbour CSR
// (stable sort of idx on the device), which recomputes each pair's grads and
// sums them in a fixed order.
// Outputs come straight from the caching allocator (every element is then
// written); no zero-fill kernels.  Neither a nor k[idx]/v[idx] is stored as
// an (N, K, C) tensor.
// idx entries outside [0, M) are skipped like -1 (never read); the range
// check is the wrapper's opt-in (a host sync).

#include <ATen/ATen.h>
#include <ATen/AccumulateType.h>
#include <ATen/cuda/CUDAContext.h>
#include <ATen/cuda/EmptyTensor.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "checks.h"
#include "attention_math.h"

#include <cuda_runtime.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <tuple>
#include <type_traits>

namespace grt {
namespace {

constexpr int kThreads = 256;
constexpr int kFwdChunk = 8;  // neighbours whose loads are in flight together (forward)
constexpr int kBwdChunk = 4;  // the same for the backward kernels (more registers per pair)

template <typename T>
using acc_t = at::acc_type<T, /*is_cuda=*/true>;  // float, or double for double

// Sizes and row strides (in elements) of one call.
struct Dims {
  int64_t N, M, ldq, ldk, ldv;
  int K, C, G;
};

// ----------------------------------------------------------------- vector loads and stores

template <int BYTES>
struct Raw;
template <>
struct Raw<2> {
  using type = unsigned short;
};
template <>
struct Raw<4> {
  using type = unsigned int;
};
template <>
struct Raw<8> {
  using type = unsigned long long;
};
template <>
struct Raw<16> {
  using type = uint4;
};

// V consecutive elements of T held as raw words in registers (16-byte words,
// or one smaller word when the whole vector is smaller).
template <typename T, int V>
struct Vec {
  static constexpr int kBytes = static_cast<int>(sizeof(T)) * V;
  static constexpr int kWord = kBytes < 16 ? kBytes : 16;
  static constexpr int kWords = kBytes / kWord;
  using R = typename Raw<kWord>::type;
  R w[kWords];

  template <typename A>
  __device__ __forceinline__ A get(int i) const {
    return static_cast<A>(reinterpret_cast<const T*>(w)[i]);
  }
};

// How a vector is loaded or stored.  kKeep: loads through the read-only path
// (__ldg), for data that other rows may read again (q, k, v, go, out, lse),
// and plain stores.  kStream: evict-first (__ldcs / __stcs), for what is read
// or written exactly once per kernel (pe, grad_pe).
enum class Hint { kKeep, kStream };

template <typename T, int V, Hint H = Hint::kKeep>
__device__ __forceinline__ Vec<T, V> ld(const T* p) {
  using X = Vec<T, V>;
  X r;
  const auto* w = reinterpret_cast<const typename X::R*>(p);
#pragma unroll
  for (int i = 0; i < X::kWords; ++i) {
    if constexpr (H == Hint::kStream) {
      r.w[i] = __ldcs(w + i);
    } else {
      r.w[i] = __ldg(w + i);
    }
  }
  return r;
}

template <typename T, int V>
__device__ __forceinline__ Vec<T, V> zero_vec() {
  Vec<T, V> r;
#pragma unroll
  for (int i = 0; i < Vec<T, V>::kWords; ++i) r.w[i] = typename Vec<T, V>::R{};
  return r;
}

template <typename T, int V, typename A>
__device__ __forceinline__ void to_acc(const Vec<T, V>& x, A (&f)[V]) {
#pragma unroll
  for (int i = 0; i < V; ++i) f[i] = x.template get<A>(i);
}

template <typename T, int V, typename A>
__device__ __forceinline__ Vec<T, V> from_acc(const A (&f)[V]) {
  Vec<T, V> r;
  T* x = reinterpret_cast<T*>(r.w);
#pragma unroll
  for (int i = 0; i < V; ++i) x[i] = static_cast<T>(f[i]);
  return r;
}

template <typename T, int V, Hint H = Hint::kKeep, typename A>
__device__ __forceinline__ void st(T* p, const A (&f)[V]) {
  using X = Vec<T, V>;
  const X r = from_acc<T, V>(f);
  auto* w = reinterpret_cast<typename X::R*>(p);
#pragma unroll
  for (int i = 0; i < X::kWords; ++i) {
    if constexpr (H == Hint::kStream) {
      __stcs(w + i, r.w[i]);
    } else {
      w[i] = r.w[i];
    }
  }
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

__device__ __forceinline__ int64_t ld_index(const int64_t* p) {
  return static_cast<int64_t>(__ldg(reinterpret_cast<const long long*>(p)));
}

// The row this thread's group owns (kThreads / G rows per block).
__device__ __forceinline__ int64_t group_row(int G) {
  return static_cast<int64_t>(blockIdx.x) * (kThreads / G) + threadIdx.x / G;
}

// KC neighbours j0 .. j0+KC-1 of query row n at channels [c0, c0+V): which
// are valid, their key rows, and their k, v, pe vectors, all loads issued
// before any is used.  Absent neighbours (j >= K, -1, out of range) load
// nothing and hold zeros.
template <typename T, int V, int KC>
struct Chunk {
  bool ok[KC];
  int64_t m[KC];
  Vec<T, V> kx[KC], vx[KC], px[KC];

  // The chunk's key rows (the first round trip): raw entries (-1 past K), then which are valid.
  __device__ __forceinline__ static void load_raw(const int64_t* __restrict__ in, int j0, const Dims& d,
                                                  int64_t (&raw)[KC]) {
#pragma unroll
    for (int u = 0; u < KC; ++u) raw[u] = j0 + u < d.K ? ld_index(in + j0 + u) : int64_t(-1);
  }
  __device__ __forceinline__ void set_index(const int64_t (&raw)[KC], const Dims& d) {
#pragma unroll
    for (int u = 0; u < KC; ++u) {
      ok[u] = valid_index(raw[u], d.M);
      m[u] = ok[u] ? raw[u] : 0;
    }
  }
  __device__ __forceinline__ void load_index(const int64_t* __restrict__ in, int j0, const Dims& d) {
    int64_t raw[KC];
    load_raw(in, j0, d, raw);
    set_index(raw, d);
  }

  // Their k, v, pe vectors (the second), all issued before any is used.
  __device__ __forceinline__ void load_data(const T* __restrict__ pn, const T* __restrict__ k,
                                            const T* __restrict__ v, int j0, int c0, const Dims& d) {
#pragma unroll
    for (int u = 0; u < KC; ++u) {
      kx[u] = ok[u] ? ld<T, V>(k + m[u] * d.ldk + c0) : zero_vec<T, V>();
      vx[u] = ok[u] ? ld<T, V>(v + m[u] * d.ldv + c0) : zero_vec<T, V>();
      px[u] = j0 + u < d.K ? ld<T, V, Hint::kStream>(pn + static_cast<int64_t>(j0 + u) * d.C + c0) : zero_vec<T, V>();
    }
  }

  __device__ __forceinline__ void load(const int64_t* __restrict__ in, const T* __restrict__ pn,
                                       const T* __restrict__ k, const T* __restrict__ v, int j0, int c0,
                                       const Dims& d) {
    load_index(in, j0, d);
    load_data(pn, k, v, j0, c0, d);
  }
};

// ----------------------------------------------------------------- forward

template <typename T, int V, int KC, bool SOFTMAX, bool PIV, bool PF = false>
__global__ void __launch_bounds__(kThreads)
    gva_fwd_kernel(const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
                   const T* __restrict__ pe, const int64_t* __restrict__ idx, T* __restrict__ out,
                   acc_t<T>* __restrict__ lse, const Dims d) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % d.G;
  const int64_t n = group_row(d.G);
  if (n >= d.N) return;
  const int64_t* __restrict__ in = idx + n * d.K;
  const T* __restrict__ pn = pe + n * d.K * d.C;
  for (int c0 = lane * V; c0 < d.C; c0 += d.G * V) {
    A qv[V], acc[V], mx[V], s[V];
    to_acc(ld<T, V>(q + n * d.ldq + c0), qv);
#pragma unroll
    for (int i = 0; i < V; ++i) {
      acc[i] = A(0);
      mx[i] = -INFINITY;
      s[i] = A(0);
    }
    // PF: the raw key rows of the next chunk, loaded while the current one is computed, so the
    // index round trip of every chunk but the first overlaps with arithmetic (unused otherwise)
    int64_t next[KC];
    if constexpr (PF) Chunk<T, V, KC>::load_raw(in, 0, d, next);
    for (int j0 = 0; j0 < d.K; j0 += KC) {
      Chunk<T, V, KC> ch;
      if constexpr (PF) {
        ch.set_index(next, d);
        ch.load_data(pn, k, v, j0, c0, d);
        Chunk<T, V, KC>::load_raw(in, j0 + KC, d, next);  // -1 past K: nothing read
      } else {
        ch.load(in, pn, k, v, j0, c0, d);
      }
#pragma unroll
      for (int i = 0; i < V; ++i) {
        A z[KC], val[KC];
#pragma unroll
        for (int u = 0; u < KC; ++u) {
          const A pc = ch.px[u].template get<A>(i);
          z[u] = pair_z(qv[i], ch.kx[u].template get<A>(i), pc);
          val[u] = pair_value<A, PIV>(ch.vx[u].template get<A>(i), pc);
        }
        if (SOFTMAX) {
          // new running max over this chunk's valid z (a NaN z is never the
          // max, but its exp below is NaN and propagates to out and lse)
          A cm = mx[i];
#pragma unroll
          for (int u = 0; u < KC; ++u) cm = ch.ok[u] && z[u] > cm ? z[u] : cm;
          const A sc = cm == A(-INFINITY) ? A(1) : gexp(mx[i] - cm);
          s[i] *= sc;
          acc[i] *= sc;
#pragma unroll
          for (int u = 0; u < KC; ++u) {
            const A e = ch.ok[u] ? gexp(z[u] - cm) : A(0);
            s[i] += e;
            acc[i] += e * val[u];
          }
          mx[i] = cm;
        } else {
#pragma unroll
          for (int u = 0; u < KC; ++u) acc[i] += ch.ok[u] ? gaussian_weight(z[u]) * val[u] : A(0);
        }
      }
    }
    if (SOFTMAX) {
      A l[V];
#pragma unroll
      for (int i = 0; i < V; ++i) softmax_finish(mx[i], s[i], acc[i], l[i]);
      st<A, V>(lse + n * d.C + c0, l);
    }
    st<T, V>(out + n * d.C + c0, acc);
  }
}

// ----------------------------------------------------------------- backward

// go, out, lse of row n at channel c0 (out and lse in softmax mode only, else 0).
template <typename T, int V, bool SOFTMAX>
__device__ __forceinline__ void load_row_grads(const T* __restrict__ go, const T* __restrict__ out,
                                               const acc_t<T>* __restrict__ lse, int64_t n, int c0, int C,
                                               acc_t<T> (&gv)[V], acc_t<T> (&ov)[V], acc_t<T> (&lv)[V]) {
  using A = acc_t<T>;
  to_acc(ld<T, V>(go + n * C + c0), gv);
  if (SOFTMAX) {
    to_acc(ld<T, V>(out + n * C + c0), ov);
    to_acc(ld<A, V>(lse + n * C + c0), lv);
  } else {
#pragma unroll
    for (int i = 0; i < V; ++i) ov[i] = lv[i] = A(0);
  }
}

// Rows kernel: grad_q, grad_pe; with ATOMIC also grad_k/grad_v (zeroed type-A buffers).
template <typename T, int V, int KC, bool SOFTMAX, bool PIV, bool ATOMIC>
__global__ void __launch_bounds__(kThreads)
    gva_bwd_rows_kernel(const T* __restrict__ go, const T* __restrict__ q, const T* __restrict__ k,
                        const T* __restrict__ v, const T* __restrict__ pe, const int64_t* __restrict__ idx,
                        const T* __restrict__ out, const acc_t<T>* __restrict__ lse, T* __restrict__ gq,
                        T* __restrict__ gpe, acc_t<T>* __restrict__ gk, acc_t<T>* __restrict__ gv, const Dims d) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % d.G;
  const int64_t n = group_row(d.G);
  if (n >= d.N) return;
  const int64_t* __restrict__ in = idx + n * d.K;
  const T* __restrict__ pn = pe + n * d.K * d.C;
  T* __restrict__ gpn = gpe + n * d.K * d.C;
  for (int c0 = lane * V; c0 < d.C; c0 += d.G * V) {
    A qv[V], gov[V], ov[V], lv[V], acc[V];
    to_acc(ld<T, V>(q + n * d.ldq + c0), qv);
    load_row_grads<T, V, SOFTMAX>(go, out, lse, n, c0, d.C, gov, ov, lv);
#pragma unroll
    for (int i = 0; i < V; ++i) acc[i] = A(0);
    for (int j0 = 0; j0 < d.K; j0 += KC) {
      Chunk<T, V, KC> ch;
      ch.load(in, pn, k, v, j0, c0, d);
#pragma unroll
      for (int u = 0; u < KC; ++u) {
        A gpv[V], dkv[V], ga[V];
#pragma unroll
        for (int i = 0; i < V; ++i) {
          A dz;
          pair_grad<A, SOFTMAX, PIV>(qv[i], ch.kx[u].template get<A>(i), ch.vx[u].template get<A>(i),
                                     ch.px[u].template get<A>(i), gov[i], ov[i], lv[i], dz, ga[i]);
          dz = ch.ok[u] ? dz : A(0);
          ga[i] = ch.ok[u] ? ga[i] : A(0);
          acc[i] += dz;
          gpv[i] = PIV ? dz + ga[i] : dz;
          dkv[i] = -dz;
        }
        if (j0 + u < d.K) st<T, V, Hint::kStream>(gpn + static_cast<int64_t>(j0 + u) * d.C + c0, gpv);
        if (ATOMIC && ch.ok[u]) {
          atomic_add_vec<V>(gk + ch.m[u] * d.C + c0, dkv);
          atomic_add_vec<V>(gv + ch.m[u] * d.C + c0, ga);
        }
      }
    }
    st<T, V>(gq + n * d.C + c0, acc);
  }
}

// Keys kernel (deterministic path): grad_k[m], grad_v[m] summed over the
// pairs p = n*K + j with idx[p] == m, in increasing p (CSR rowptr/perm),
// KC pairs' loads in flight at a time; the sum order is the CSR order.
template <typename T, int V, int KC, bool SOFTMAX, bool PIV>
__global__ void __launch_bounds__(kThreads)
    gva_bwd_keys_kernel(const T* __restrict__ go, const T* __restrict__ q, const T* __restrict__ k,
                        const T* __restrict__ v, const T* __restrict__ pe, const T* __restrict__ out,
                        const acc_t<T>* __restrict__ lse, const int64_t* __restrict__ rowptr,
                        const int64_t* __restrict__ perm, T* __restrict__ gk, T* __restrict__ gv, const Dims d) {
  using A = acc_t<T>;
  const int lane = threadIdx.x % d.G;
  const int64_t m = group_row(d.G);
  if (m >= d.M) return;
  const int64_t r0 = rowptr[m], r1 = rowptr[m + 1];
  for (int c0 = lane * V; c0 < d.C; c0 += d.G * V) {
    A kv[V], vv[V], ak[V], av[V];
    to_acc(ld<T, V>(k + m * d.ldk + c0), kv);
    to_acc(ld<T, V>(v + m * d.ldv + c0), vv);
#pragma unroll
    for (int i = 0; i < V; ++i) ak[i] = av[i] = A(0);
    for (int64_t r = r0; r < r1; r += KC) {
      bool ok[KC];
      int64_t p[KC], n[KC];
      Vec<T, V> qx[KC], px[KC], gx[KC], ox[KC];
      Vec<A, V> lx[KC];
#pragma unroll
      for (int u = 0; u < KC; ++u) {
        ok[u] = r + u < r1;
        p[u] = ok[u] ? ld_index(perm + r + u) : int64_t(0);
        n[u] = p[u] / d.K;
      }
#pragma unroll
      for (int u = 0; u < KC; ++u) {
        qx[u] = ok[u] ? ld<T, V>(q + n[u] * d.ldq + c0) : zero_vec<T, V>();
        px[u] = ok[u] ? ld<T, V, Hint::kStream>(pe + p[u] * d.C + c0) : zero_vec<T, V>();
        gx[u] = ok[u] ? ld<T, V>(go + n[u] * d.C + c0) : zero_vec<T, V>();
        if (SOFTMAX) {
          ox[u] = ok[u] ? ld<T, V>(out + n[u] * d.C + c0) : zero_vec<T, V>();
          lx[u] = ok[u] ? ld<A, V>(lse + n[u] * d.C + c0) : zero_vec<A, V>();
        } else {
          ox[u] = zero_vec<T, V>();
          lx[u] = zero_vec<A, V>();
        }
      }
#pragma unroll
      for (int u = 0; u < KC; ++u) {
#pragma unroll
        for (int i = 0; i < V; ++i) {
          A dz, ga;
          pair_grad<A, SOFTMAX, PIV>(qx[u].template get<A>(i), kv[i], vv[i], px[u].template get<A>(i),
                                     gx[u].template get<A>(i), ox[u].template get<A>(i), lx[u].template get<A>(i),
                                     dz, ga);
          ak[i] -= ok[u] ? dz : A(0);  // in CSR order: the sum is the same bits every run
          av[i] += ok[u] ? ga : A(0);
        }
      }
    }
    st<T, V>(gk + m * d.C + c0, ak);
    st<T, V>(gv + m * d.C + c0, av);
  }
}

// Sort keys of the CSR: idx[p] where valid, else M (sorted past every key row).
template <typename Key>
__global__ void gva_csr_keys_kernel(const int64_t* __restrict__ idx, Key* __restrict__ keys, int64_t NK, int64_t M) {
  for (int64_t p = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; p < NK;
       p += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t m = idx[p];
    keys[p] = static_cast<Key>(valid_index(m, M) ? m : M);
  }
}

// The float32 grad_k/grad_v scratch (2, M, C) of the half types cast into gk, gv.
template <typename T, typename A>
__global__ void gva_cast_kernel(const A* __restrict__ src, T* __restrict__ gk, T* __restrict__ gv, int64_t MC) {
  for (int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; i < 2 * MC;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    T* dst = i < MC ? gk + i : gv + (i - MC);
    *dst = static_cast<T>(src[i]);
  }
}

// ----------------------------------------------------------------- host side

bool aligned16(const at::Tensor* t) {
  return !t->defined() || t->numel() == 0 || reinterpret_cast<uintptr_t>(t->data_ptr()) % 16 == 0;
}

// Channels per thread: a 16-byte vector where C, the row strides and every pointer allow it.
template <typename T>
int pick_vec(const Dims& d, std::initializer_list<const at::Tensor*> ts) {
  constexpr int VMAX = 16 / sizeof(T);
  if (d.C % VMAX != 0 || d.ldq % VMAX != 0 || d.ldk % VMAX != 0 || d.ldv % VMAX != 0) return 1;
  for (const at::Tensor* t : ts)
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

// Blocks of a grid-stride elementwise kernel over n elements.
unsigned grid_elementwise(int64_t n) {
  const int64_t blocks = (n + kThreads - 1) / kThreads;
  return static_cast<unsigned>(blocks < 65535 ? (blocks > 0 ? blocks : 1) : 65535);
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

// f(integral_constant<int, V>) for the vector width picked by pick_vec.
template <typename T, typename F>
void with_vec(int vec, F&& f) {
  constexpr int VMAX = 16 / sizeof(T);
  if (vec == VMAX) {
    f(std::integral_constant<int, VMAX>{});
  } else {
    f(std::integral_constant<int, 1>{});
  }
}

// Forward schedules under trial (#11; benchmarks/bench_attention.py compares them in one run):
// GRT_ATTENTION_FWD = "chunk8" (the default: 8 neighbours' loads in flight, each chunk's
// indices read first), "chunk4" (4 in flight: fewer registers, more warps per SM),
// "chunk8-prefetch" / "chunk4-prefetch" (the next chunk's indices loaded while the current
// chunk is computed).  Read at every forward (a benchmark switches it between calls); the
// vector path only.
enum class FwdVariant { kChunk8, kChunk4, kChunk8Prefetch, kChunk4Prefetch };

FwdVariant fwd_variant() {
  const char* env = std::getenv("GRT_ATTENTION_FWD");
  if (env == nullptr || env[0] == '\0' || std::strcmp(env, "chunk8") == 0) return FwdVariant::kChunk8;
  if (std::strcmp(env, "chunk4") == 0) return FwdVariant::kChunk4;
  if (std::strcmp(env, "chunk8-prefetch") == 0) return FwdVariant::kChunk8Prefetch;
  if (std::strcmp(env, "chunk4-prefetch") == 0) return FwdVariant::kChunk4Prefetch;
  TORCH_CHECK(false, "GRT_ATTENTION_FWD must be chunk8, chunk4, chunk8-prefetch or chunk4-prefetch, got '", env, "'");
}

Dims make_dims(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t K) {
  return Dims{q.size(0),
              k.size(0),
              attention_row_stride(q),
              attention_row_stride(k),
              attention_row_stride(v),
              static_cast<int>(K),
              static_cast<int>(q.size(1)),
              1};
}

// Device memory that a kernel (or zero_async) then writes completely:
// straight from the caching allocator, without a dispatcher round trip and
// without the NaN fill of at::empty under torch.use_deterministic_algorithms.
at::Tensor uninitialized(at::IntArrayRef sizes, const at::TensorOptions& options) {
  return at::detail::empty_cuda(sizes, options);
}

void zero_async(const at::Tensor& t, cudaStream_t stream) {
  C10_CUDA_CHECK(cudaMemsetAsync(t.data_ptr(), 0, t.numel() * t.element_size(), stream));
}

std::tuple<at::Tensor, at::Tensor> gva_forward_cuda(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
                                                    const at::Tensor& pe_, const at::Tensor& idx_,
                                                    c10::string_view mode, bool pe_in_value) {
  check_cuda_inputs(q_, k_, v_, pe_, idx_, mode);
  const c10::cuda::CUDAGuard guard(q_.device());
  const bool softmax = mode == "softmax";
  auto q = attention_rows(q_), k = attention_rows(k_), v = attention_rows(v_), pe = pe_.contiguous(),
       idx = idx_.contiguous();
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0);
  auto out = uninitialized({N, C}, q.options());
  const auto lse_options = q.options().dtype(accumulation_dtype(q.scalar_type()));
  auto lse = softmax ? uninitialized({N, C}, lse_options) : uninitialized({0}, lse_options);
  if (N == 0 || C == 0) return {out, lse};
  Dims d = make_dims(q, k, v, M == 0 ? 0 : idx.size(1));  // no key rows: every neighbour is absent
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  dispatch_dtype(q.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    const int vec = pick_vec<T>(d, {&q, &k, &v, &pe, &out, &lse});
    d.G = group_size(C, vec);
    with_flags(softmax, pe_in_value, [&](auto sm, auto pv) {
      with_vec<T>(vec, [&](auto vt) {
        constexpr int VV = decltype(vt)::value;
        constexpr bool SM = decltype(sm)::value, PV = decltype(pv)::value;
        const auto args = std::make_tuple(q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(),
                                          idx.data_ptr<int64_t>(), out.data_ptr<T>(),
                                          softmax ? lse.data_ptr<acc_t<T>>() : nullptr, d);
        auto launch = [&](auto kernel) {
          std::apply([&](auto... a) { kernel<<<grid_for(N, d.G), kThreads, 0, stream>>>(a...); }, args);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        };
        if constexpr (VV > 1) {
          switch (fwd_variant()) {
            case FwdVariant::kChunk4: return launch(gva_fwd_kernel<T, VV, 4, SM, PV, false>);
            case FwdVariant::kChunk8Prefetch: return launch(gva_fwd_kernel<T, VV, 8, SM, PV, true>);
            case FwdVariant::kChunk4Prefetch: return launch(gva_fwd_kernel<T, VV, 4, SM, PV, true>);
            default: break;
          }
        }
        launch(gva_fwd_kernel<T, VV, kFwdChunk, SM, PV, false>);
      });
    });
  });
  return {out, lse};
}

// Reverse-neighbour CSR of idx: rowptr (M + 1,) and perm (N*K,), with
// perm[rowptr[m] : rowptr[m + 1]] = the pairs p with idx[p] == m, increasing
// (a stable sort of int32 keys where M allows, which halves the sort's memory).
template <typename Key>
at::Tensor csr_keys(const at::Tensor& idx, int64_t M, cudaStream_t stream) {
  const int64_t NK = idx.numel();
  at::Tensor keys = uninitialized({NK}, idx.options().dtype(c10::CppTypeToScalarType<Key>::value));
  gva_csr_keys_kernel<Key><<<grid_elementwise(NK), kThreads, 0, stream>>>(idx.data_ptr<int64_t>(),
                                                                           keys.data_ptr<Key>(), NK, M);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return keys;
}

std::pair<at::Tensor, at::Tensor> reverse_csr(const at::Tensor& idx, int64_t M, cudaStream_t stream) {
  const at::Tensor keys = M < INT32_MAX ? csr_keys<int32_t>(idx, M, stream) : csr_keys<int64_t>(idx, M, stream);
  auto sorted = at::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  auto perm = std::get<1>(sorted).contiguous();
  auto rowptr = at::searchsorted(std::get<0>(sorted), at::arange(M + 1, keys.options())).contiguous();
  return {rowptr, perm};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> gva_backward_cuda(
    const at::Tensor& go_, const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& pe_,
    const at::Tensor& idx_, const at::Tensor& out_, const at::Tensor& lse_, c10::string_view mode, bool pe_in_value,
    bool deterministic) {
  check_cuda_inputs(q_, k_, v_, pe_, idx_, mode);
  const c10::cuda::CUDAGuard guard(q_.device());
  const bool softmax = mode == "softmax";
  check_attention_backward_inputs(go_, q_, out_, lse_, softmax);
  auto go = go_.contiguous(), q = attention_rows(q_), k = attention_rows(k_), v = attention_rows(v_),
       pe = pe_.contiguous(), idx = idx_.contiguous();
  at::Tensor out = softmax ? out_.contiguous() : at::Tensor(), lse = softmax ? lse_.contiguous() : at::Tensor();
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0), K = idx.size(1);
  auto gq = uninitialized({N, C}, q.options()), gpe = uninitialized({N, K, C}, pe.options());
  if (N == 0 || C == 0 || M == 0 || K == 0) {
    gq.zero_();
    gpe.zero_();
    return {gq, at::zeros({M, C}, k.options()), at::zeros({M, C}, v.options()), gpe};
  }
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const bool acc_is_t = accumulation_dtype(q.scalar_type()) == q.scalar_type();
  at::Tensor gk, gv, scratch, gk_acc, gv_acc, rowptr, perm;
  if (deterministic) {
    gk = uninitialized({M, C}, k.options());
    gv = uninitialized({M, C}, v.options());
    std::tie(rowptr, perm) = reverse_csr(idx, M, stream);
  } else if (acc_is_t) {  // float32 / float64: the atomics sum into the gradients themselves
    gk_acc = gk = uninitialized({M, C}, k.options());
    gv_acc = gv = uninitialized({M, C}, v.options());
    zero_async(gk, stream);
    zero_async(gv, stream);
  } else {  // half types: one float32 scratch (2, M, C), cast afterwards
    scratch = uninitialized({2, M, C}, k.options().dtype(accumulation_dtype(q.scalar_type())));
    zero_async(scratch, stream);
    gk_acc = scratch[0];
    gv_acc = scratch[1];
  }
  Dims d = make_dims(q, k, v, K);
  dispatch_dtype(q.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    using A = acc_t<T>;
    const int vec = pick_vec<T>(d, {&go, &q, &k, &v, &pe, &out, &lse, &gq, &gpe, &gk, &gv, &gk_acc, &gv_acc});
    d.G = group_size(C, vec);
    with_flags(softmax, pe_in_value, [&](auto sm, auto pv) {
      constexpr bool SM = decltype(sm)::value, PV = decltype(pv)::value;
      with_vec<T>(vec, [&](auto vt) {
        constexpr int VV = decltype(vt)::value;
        const T* outp = SM ? out.data_ptr<T>() : nullptr;
        const A* lsep = SM ? lse.data_ptr<A>() : nullptr;
        if (deterministic) {
          gva_bwd_rows_kernel<T, VV, kBwdChunk, SM, PV, false><<<grid_for(N, d.G), kThreads, 0, stream>>>(
              go.data_ptr<T>(), q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(),
              idx.data_ptr<int64_t>(), outp, lsep, gq.data_ptr<T>(), gpe.data_ptr<T>(), nullptr, nullptr, d);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
          gva_bwd_keys_kernel<T, VV, kBwdChunk, SM, PV><<<grid_for(M, d.G), kThreads, 0, stream>>>(
              go.data_ptr<T>(), q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(), outp, lsep,
              rowptr.data_ptr<int64_t>(), perm.data_ptr<int64_t>(), gk.data_ptr<T>(), gv.data_ptr<T>(), d);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        } else {
          gva_bwd_rows_kernel<T, VV, kBwdChunk, SM, PV, true><<<grid_for(N, d.G), kThreads, 0, stream>>>(
              go.data_ptr<T>(), q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), pe.data_ptr<T>(),
              idx.data_ptr<int64_t>(), outp, lsep, gq.data_ptr<T>(), gpe.data_ptr<T>(), gk_acc.data_ptr<A>(),
              gv_acc.data_ptr<A>(), d);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        }
      });
    });
    if constexpr (!std::is_same_v<T, A>) {
      if (!deterministic) {
        gk = uninitialized({M, C}, k.options());
        gv = uninitialized({M, C}, v.options());
        gva_cast_kernel<T, A><<<grid_elementwise(2 * M * C), kThreads, 0, stream>>>(
            scratch.data_ptr<A>(), gk.data_ptr<T>(), gv.data_ptr<T>(), M * C);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      }
    }
  });
  return {gq, gk, gv, gpe};
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CUDA, m) {
  m.impl("gaussian_vector_attention", &grt::gva_forward_cuda);
  m.impl("gaussian_vector_attention_backward", &grt::gva_backward_cuda);
}
