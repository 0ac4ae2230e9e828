// Farthest point sampling, CPU kernel (grt::fps).
//
// One task per cloud (at::parallel_for over clouds).  Per cloud the
// coordinates are copied into a structure-of-arrays buffer so the per-step
// update loop vectorises; the running min-distance buffer doubles as the
// selection key:
//   +inf  not yet compared,  >= 0  squared distance to the chosen set,
//   -1    a NaN distance was seen (picked only when nothing else is left),
//   -inf  already chosen (never picked again).
// Each step takes the first maximum (ties to the lowest index).
//
// Squared distances are accumulated column by column, d = dx0*dx0 + dx1*dx1
// + ..., one rounding per operation: the CUDA kernel uses __fmul_rn /
// __fadd_rn in the same order, so both give identical indices.  FMA
// contraction is switched off below for builds with -mfma / -march=native.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <vector>

#include "checks.h"

// No FMA contraction anywhere: setup.py compiles with -ffp-contract=off.

namespace grt {
namespace {

// GCC/Clang vector types of W bytes: 16 = SSE2 on x86-64 / NEON on Arm (no
// -march needed); 32 = AVX2, used through a target attribute and a run-time
// CPU check (no FMA: the build never contracts, see above).
template <typename T, int W>
struct Vec;
template <>
struct Vec<float, 16> {
  typedef float type __attribute__((vector_size(16)));
  typedef int32_t itype __attribute__((vector_size(16)));
  static constexpr int L = 4;
};
template <>
struct Vec<double, 16> {
  typedef double type __attribute__((vector_size(16)));
  typedef int64_t itype __attribute__((vector_size(16)));
  static constexpr int L = 2;
};
template <>
struct Vec<float, 32> {
  typedef float type __attribute__((vector_size(32)));
  typedef int32_t itype __attribute__((vector_size(32)));
  static constexpr int L = 8;
};
template <>
struct Vec<double, 32> {
  typedef double type __attribute__((vector_size(32)));
  typedef int64_t itype __attribute__((vector_size(32)));
  static constexpr int L = 4;
};

// One FPS step: fold the squared distances to `c` into `dist` (the key rules
// above) and return the first row with the largest key.  The vector body
// keeps a per-lane (max, first row); the scalar tail does the same IEEE
// operations, so every width gives the same result.
template <typename scalar_t, int DIM, int W>
__attribute__((always_inline)) inline int64_t fps_step(const scalar_t* soa, int64_t n, int64_t dims, const scalar_t* c,
                                                       scalar_t* dist) {
  using V = typename Vec<scalar_t, W>::type;
  using VI = typename Vec<scalar_t, W>::itype;
  constexpr int L = Vec<scalar_t, W>::L;
  const int64_t D = DIM > 0 ? DIM : dims;
  const scalar_t ninf = -std::numeric_limits<scalar_t>::infinity();
  const V neg1 = V{} - scalar_t(1);
  V vbest = V{} + ninf;
  VI vrow = VI{}, jv;
  for (int l = 0; l < L; ++l) jv[l] = l;
  int64_t j = 0;
  for (; j + L <= n; j += L) {
    V x, cur;
    std::memcpy(&x, soa + j, sizeof(V));
    V dx = x - c[0];
    V d = dx * dx;
    for (int64_t a = 1; a < D; ++a) {
      std::memcpy(&x, soa + a * n + j, sizeof(V));
      dx = x - c[a];
      d = d + dx * dx;
    }
    d = (d != d) ? neg1 : d;
    std::memcpy(&cur, dist + j, sizeof(V));
    cur = d < cur ? d : cur;
    std::memcpy(dist + j, &cur, sizeof(V));
    const auto up = cur > vbest;  // strict: a lane keeps its first maximum
    vbest = up ? cur : vbest;
    vrow = up ? jv : vrow;
    jv += L;
  }
  scalar_t best = ninf;
  int64_t row = 0;
  for (int l = 0; l < L; ++l) {
    if (vbest[l] > best || (vbest[l] == best && vrow[l] < row)) {
      best = vbest[l];
      row = vrow[l];
    }
  }
  for (; j < n; ++j) {
    scalar_t dx = soa[j] - c[0];
    scalar_t d = dx * dx;
    for (int64_t a = 1; a < D; ++a) {
      dx = soa[a * n + j] - c[a];
      d = d + dx * dx;
    }
    d = (d != d) ? scalar_t(-1) : d;
    const scalar_t old = dist[j];
    const scalar_t nv = d < old ? d : old;
    dist[j] = nv;
    if (nv > best) {
      best = nv;
      row = j;
    }
  }
  return row;
}

template <typename scalar_t, int DIM>
int64_t fps_step_base(const scalar_t* soa, int64_t n, int64_t dims, const scalar_t* c, scalar_t* dist) {
  return fps_step<scalar_t, DIM, 16>(soa, n, dims, c, dist);
}

#if defined(__x86_64__) && defined(__GNUC__)
#define GRT_FPS_AVX2 1
template <typename scalar_t, int DIM>
__attribute__((target("avx2"))) int64_t fps_step_avx2(const scalar_t* soa, int64_t n, int64_t dims,
                                                       const scalar_t* c, scalar_t* dist) {
  return fps_step<scalar_t, DIM, 32>(soa, n, dims, c, dist);
}
#endif

// GRT_NO_AVX2=1 forces the 16-byte path (the tests compare both).
inline bool have_avx2() {
#ifdef GRT_FPS_AVX2
  static const bool yes = __builtin_cpu_supports("avx2") && !(std::getenv("GRT_NO_AVX2") && std::getenv("GRT_NO_AVX2")[0] == '1');
  return yes;
#else
  return false;
#endif
}

template <typename scalar_t, typename index_t, int DIM>
void fps_cloud(const scalar_t* pts, int64_t dims, int64_t s, int64_t n, int64_t take, int64_t* out,
               std::vector<scalar_t>& soa, std::vector<scalar_t>& dist) {
  const int64_t D = DIM > 0 ? DIM : dims;
  soa.resize(static_cast<size_t>(n * D));
  for (int64_t j = 0; j < n; ++j) {
    for (int64_t a = 0; a < D; ++a) soa[a * n + j] = pts[(s + j) * D + a];
  }
  dist.assign(static_cast<size_t>(n), std::numeric_limits<scalar_t>::infinity());
  std::vector<scalar_t> c(static_cast<size_t>(D));
  auto step = &fps_step_base<scalar_t, DIM>;
#ifdef GRT_FPS_AVX2
  if (have_avx2()) step = &fps_step_avx2<scalar_t, DIM>;
#endif
  int64_t last = 0;
  out[0] = s;
  dist[0] = -std::numeric_limits<scalar_t>::infinity();
  for (int64_t i = 1; i < take; ++i) {
    for (int64_t a = 0; a < D; ++a) c[a] = soa[a * n + last];
    last = step(soa.data(), n, D, c.data(), dist.data());
    out[i] = s + last;
    dist[last] = -std::numeric_limits<scalar_t>::infinity();
  }
}

template <typename scalar_t, typename index_t>
void fps_impl(const at::Tensor& points, const at::Tensor& offset, const at::Tensor& new_offset, at::Tensor& out) {
  const scalar_t* pts = points.data_ptr<scalar_t>();
  const index_t* off = offset.data_ptr<index_t>();
  const index_t* noff = new_offset.data_ptr<index_t>();
  int64_t* idx = out.data_ptr<int64_t>();
  const int64_t N = points.size(0), D = points.size(1), B = offset.numel(), M = out.numel();
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<scalar_t> soa, dist;
    for (int64_t b = b0; b < b1; ++b) {
      int64_t s, e, ns, ne;
      segment(off, b, N, s, e);
      segment(noff, b, M, ns, ne);
      const int64_t n = e - s, take = std::min(ne - ns, n);
      std::fill(idx + ns + std::max<int64_t>(take, 0), idx + ne, int64_t(-1));
      if (take <= 0) continue;
      if (D == 2) {
        fps_cloud<scalar_t, index_t, 2>(pts, D, s, n, take, idx + ns, soa, dist);
      } else if (D == 3) {
        fps_cloud<scalar_t, index_t, 3>(pts, D, s, n, take, idx + ns, soa, dist);
      } else {
        fps_cloud<scalar_t, index_t, 0>(pts, D, s, n, take, idx + ns, soa, dist);
      }
    }
  });
}

at::Tensor fps_cpu(const at::Tensor& points, const at::Tensor& offset, const at::Tensor& new_offset,
                   int64_t num_samples) {
  check_fps_args(points, offset, new_offset, num_samples);
  const at::Tensor p = points.contiguous(), o = offset.contiguous(), no = new_offset.contiguous();
  at::Tensor out = at::empty({num_samples}, points.options().dtype(at::kLong));
  if (num_samples == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(p.scalar_type(), "grt_fps_cpu", [&] {
    if (o.scalar_type() == at::kInt) {
      fps_impl<scalar_t, int32_t>(p, o, no, out);
    } else {
      fps_impl<scalar_t, int64_t>(p, o, no, out);
    }
  });
  return out;
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CPU, m) { m.impl("fps", &grt::fps_cpu); }
