// k nearest neighbours within each cloud, CUDA kernel (grt::knn).
//
// One thread per query row, THREADS queries per block.  The block loads the
// ref rows of the clouds its queries belong to, tile by tile, into shared
// memory (structure of arrays); each thread scans the rows of its own cloud
// in ascending order and keeps a sorted top-K list in registers (K a
// template parameter: the smallest of 4, 8, 16, 32, 64, 128 that holds k;
// fully unrolled insertion, so the lists never leave registers for K <= 64).
// Ties keep the earlier (lower) row; empty slots are (+inf, -1): a ref at
// distance +inf fills an empty slot, a NaN distance never enters.
//
// Distances: __fsub_rn/__fmul_rn/__fadd_rn in the CPU kernel's order, so the
// two devices agree (bit for bit in practice; the tests allow 1e-5).
// Offsets are read on the device only; segments are clamped into range.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <climits>
#include <cstdint>

#include "checks.h"
#include "cuda/sampling_common.cuh"

namespace grt {
namespace cuda {
namespace {

constexpr int kKnnThreads = 64;
constexpr int kKnnTile = 256;  // ref rows per shared-memory tile

// Does distance d go before slot (sd, si)?  Empty slot = (+inf, -1).
template <typename scalar_t>
__device__ __forceinline__ bool goes_before(scalar_t d, scalar_t sd, int si) {
  return d < sd || (si < 0 && d == sd);
}

template <typename scalar_t, int K>
__device__ __forceinline__ void insert(scalar_t (&td)[K], int (&ti)[K], scalar_t d, int j) {
  if (!goes_before(d, td[K - 1], ti[K - 1])) return;
  // every slot decides from the old values of itself and its predecessor
#pragma unroll
  for (int p = K - 1; p > 0; --p) {
    if (goes_before(d, td[p - 1], ti[p - 1])) {
      td[p] = td[p - 1];
      ti[p] = ti[p - 1];
    } else if (goes_before(d, td[p], ti[p])) {
      td[p] = d;
      ti[p] = j;
    }
  }
  if (goes_before(d, td[0], ti[0])) {
    td[0] = d;
    ti[0] = j;
  }
}

template <typename scalar_t, int DIM, int K>
__global__ void __launch_bounds__(kKnnThreads) knn_kernel(const scalar_t* __restrict__ query,
                                                          const int64_t* __restrict__ qoff,
                                                          const scalar_t* __restrict__ ref,
                                                          const int64_t* __restrict__ roff, int64_t M, int64_t N,
                                                          int64_t B, int dims, int k, int64_t* __restrict__ idx_out,
                                                          scalar_t* __restrict__ dist_out) {
  constexpr int CD = DIM > 0 ? DIM : 1;
  __shared__ scalar_t tile[CD][kKnnTile];
  __shared__ int range[2];
  const int tid = threadIdx.x;
  const int64_t q = static_cast<int64_t>(blockIdx.x) * kKnnThreads + tid;
  int64_t rs = 0, re = 0;
  if (q < M) {
    const int64_t b = cloud_of(qoff, B, q);
    if (b < B) segment(roff, b, N, rs, re);
  }
  if (tid == 0) {
    range[0] = INT_MAX;
    range[1] = 0;
  }
  __syncthreads();
  if (re > rs) {
    atomicMin(&range[0], static_cast<int>(rs));
    atomicMax(&range[1], static_cast<int>(re));
  }
  scalar_t qc[DIM > 0 ? DIM : 8];
  if (q < M) {
    if (DIM > 0) {
#pragma unroll
      for (int a = 0; a < CD; ++a) qc[a] = query[q * dims + a];
    }
  }
  scalar_t td[K];
  int ti[K];
#pragma unroll
  for (int p = 0; p < K; ++p) {
    td[p] = inf_of<scalar_t>();
    ti[p] = -1;
  }
  __syncthreads();
  const int lo = range[0], hi = range[1];
  if (DIM > 0) {
    for (int t0 = lo; t0 < hi; t0 += kKnnTile) {
      const int tn = min(kKnnTile, hi - t0);
      __syncthreads();
      for (int r = tid; r < tn; r += kKnnThreads) {
#pragma unroll
        for (int a = 0; a < CD; ++a) tile[a][r] = ref[static_cast<int64_t>(t0 + r) * CD + a];
      }
      __syncthreads();
      const int j0 = max(static_cast<int>(rs) - t0, 0), j1 = min(static_cast<int>(re) - t0, tn);
      for (int j = j0; j < j1; ++j) {
        scalar_t p[CD];
#pragma unroll
        for (int a = 0; a < CD; ++a) p[a] = tile[a][j];
        const scalar_t d = sqdist_fixed<scalar_t, CD>(p, qc);
        insert(td, ti, d, t0 + j);
      }
    }
  } else if (q < M) {
    // any D: straight from global memory (rare; no tiling)
    const scalar_t* qp = query + q * dims;
    for (int64_t j = rs; j < re; ++j) {
      const scalar_t d = sqdist_ptr(ref + j * dims, qp, dims);
      insert(td, ti, d, static_cast<int>(j));
    }
  }
  if (q < M) {
#pragma unroll
    for (int p = 0; p < K; ++p) {
      if (p < k) {
        idx_out[q * k + p] = ti[p];
        dist_out[q * k + p] = td[p];
      }
    }
  }
}

template <typename scalar_t, int DIM, int K>
void launch(const at::Tensor& q, const at::Tensor& qo, const at::Tensor& r, const at::Tensor& ro, int64_t k,
            at::Tensor& idx, at::Tensor& dist) {
  const int64_t M = q.size(0), N = r.size(0), B = qo.numel();
  const auto blocks = static_cast<unsigned int>((M + kKnnThreads - 1) / kKnnThreads);
  knn_kernel<scalar_t, DIM, K><<<blocks, kKnnThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
      q.data_ptr<scalar_t>(), qo.data_ptr<int64_t>(), r.data_ptr<scalar_t>(), ro.data_ptr<int64_t>(), M, N, B,
      static_cast<int>(q.size(1)), static_cast<int>(k), idx.data_ptr<int64_t>(), dist.data_ptr<scalar_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename scalar_t, int DIM>
void dispatch_k(const at::Tensor& q, const at::Tensor& qo, const at::Tensor& r, const at::Tensor& ro, int64_t k,
                at::Tensor& idx, at::Tensor& dist) {
  if (k <= 4) {
    launch<scalar_t, DIM, 4>(q, qo, r, ro, k, idx, dist);
  } else if (k <= 8) {
    launch<scalar_t, DIM, 8>(q, qo, r, ro, k, idx, dist);
  } else if (k <= 16) {
    launch<scalar_t, DIM, 16>(q, qo, r, ro, k, idx, dist);
  } else if (k <= 32) {
    launch<scalar_t, DIM, 32>(q, qo, r, ro, k, idx, dist);
  } else if (k <= 64) {
    launch<scalar_t, DIM, 64>(q, qo, r, ro, k, idx, dist);
  } else {
    launch<scalar_t, DIM, 128>(q, qo, r, ro, k, idx, dist);
  }
}

std::tuple<at::Tensor, at::Tensor> knn_cuda(const at::Tensor& query, const at::Tensor& query_offset,
                                            const at::Tensor& ref, const at::Tensor& ref_offset, int64_t k) {
  check_knn_args(query, query_offset, ref, ref_offset, k);
  check_device_type(query, at::kCUDA, "query");
  TORCH_CHECK_VALUE(ref.size(0) < INT_MAX && query.size(0) < INT_MAX,
                    "the CUDA knn kernel supports fewer than 2^31 rows in query and ref");
  const c10::cuda::CUDAGuard guard(query.device());
  at::Tensor idx = at::empty({query.size(0), k}, query.options().dtype(at::kLong));
  at::Tensor dist = at::empty({query.size(0), k}, query.options());
  if (query.size(0) == 0) return {idx, dist};
  const at::Tensor q = query.contiguous(), r = ref.contiguous();
  const at::Tensor qo = query_offset.to(at::kLong).contiguous(), ro = ref_offset.to(at::kLong).contiguous();
  const int64_t D = q.size(1);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "grt_knn_cuda", [&] {
    if (D == 2) {
      dispatch_k<scalar_t, 2>(q, qo, r, ro, k, idx, dist);
    } else if (D == 3) {
      dispatch_k<scalar_t, 3>(q, qo, r, ro, k, idx, dist);
    } else {
      dispatch_k<scalar_t, 0>(q, qo, r, ro, k, idx, dist);
    }
  });
  return {idx, dist};
}

}  // namespace
}  // namespace cuda
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CUDA, m) { m.impl("knn", &grt::cuda::knn_cuda); }
