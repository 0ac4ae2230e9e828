// k nearest neighbours within each cloud, CPU kernel (grt::knn).
//
// at::parallel_for over query rows.  For each query the squared distances to
// every ref row of its cloud are computed into a scratch buffer (vectorised,
// ref in structure-of-arrays layout), then scanned against the current k-th
// distance and inserted into a sorted top-k list (insertion sort on unsigned
// distance codes; ties keep the earlier, i.e. lower, ref index).  Empty slots
// are (+inf, -1): a ref at distance +inf still fills an empty slot, a NaN
// distance never enters.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <limits>
#include <vector>

#include "checks.h"

namespace grt {
namespace {

template <typename T>
struct Vec;
template <>
struct Vec<float> {
  typedef float type __attribute__((vector_size(16)));
  static constexpr int L = 4;
};
template <>
struct Vec<double> {
  typedef double type __attribute__((vector_size(16)));
  static constexpr int L = 2;
};

// Top-k entries as unsigned codes: the IEEE bits of a squared distance
// d >= +0 are monotone in d (+inf included); NaN and the empty slot get the
// all-ones code, so a NaN never enters and +inf still fills an empty slot.
template <typename T>
struct Code;
template <>
struct Code<float> {
  using type = uint32_t;
  static constexpr type empty = 0xffffffffu;
};
template <>
struct Code<double> {
  using type = uint64_t;
  static constexpr type empty = 0xffffffffffffffffull;
};

template <typename scalar_t>
inline typename Code<scalar_t>::type code_of(scalar_t d) {
  typename Code<scalar_t>::type c;
  std::memcpy(&c, &d, sizeof(c));
  return d != d ? Code<scalar_t>::empty : c;
}

template <typename scalar_t>
inline scalar_t value_of(typename Code<scalar_t>::type c) {
  if (c == Code<scalar_t>::empty) return std::numeric_limits<scalar_t>::infinity();
  scalar_t d;
  std::memcpy(&d, &c, sizeof(d));
  return d;
}

// k smallest of buf[0, n) as sorted (code, rs + j) lists; ties keep the lower j.
// Once k entries are in, blocks of 2 vectors whose distances all fail the
// current k-th distance are skipped with one vector compare.
template <typename scalar_t>
void select_k(const scalar_t* buf, int64_t n, int64_t k, int64_t rs, typename Code<scalar_t>::type* tc, int64_t* ti) {
  using code_t = typename Code<scalar_t>::type;
  using V = typename Vec<scalar_t>::type;
  constexpr int L = Vec<scalar_t>::L;
  code_t thr = Code<scalar_t>::empty;
  auto one = [&](int64_t j) {
    const code_t c = code_of(buf[j]);
    if (c < thr) {
      int64_t p = k - 1;
      while (p > 0 && c < tc[p - 1]) {
        tc[p] = tc[p - 1];
        ti[p] = ti[p - 1];
        --p;
      }
      tc[p] = c;
      ti[p] = rs + j;
      thr = tc[k - 1];
    }
  };
  int64_t j = 0;
  for (; j < n && j < k; ++j) one(j);
  for (; j + 2 * L <= n; j += 2 * L) {
    if (thr != Code<scalar_t>::empty) {
      const V tv = V{} + value_of<scalar_t>(thr);
      V a, b;
      std::memcpy(&a, buf + j, sizeof(V));
      std::memcpy(&b, buf + j + L, sizeof(V));
      const auto m = (a < tv) | (b < tv);
      bool any = false;
      for (int l = 0; l < L; ++l) any |= m[l] != 0;
      if (!any) continue;  // NaN compares false: skipped too, as it must be
    }
    for (int l = 0; l < 2 * L; ++l) one(j + l);
  }
  for (; j < n; ++j) one(j);
}

// d[j] = |ref_j - q|^2 for the n refs of one cloud, ref in structure-of-arrays
// layout (column a at soa + a * ld), summed column by column.
template <typename scalar_t, int DIM>
void sqdist(const scalar_t* soa, int64_t ld, int64_t n, int64_t dims, const scalar_t* q, scalar_t* d) {
  using V = typename Vec<scalar_t>::type;
  constexpr int L = Vec<scalar_t>::L;
  const int64_t D = DIM > 0 ? DIM : dims;
  int64_t j = 0;
  for (; j + L <= n; j += L) {
    V x;
    std::memcpy(&x, soa + j, sizeof(V));
    V dx = x - q[0];
    V acc = dx * dx;
    for (int64_t a = 1; a < D; ++a) {
      std::memcpy(&x, soa + a * ld + j, sizeof(V));
      dx = x - q[a];
      acc = acc + dx * dx;
    }
    std::memcpy(d + j, &acc, sizeof(V));
  }
  for (; j < n; ++j) {
    scalar_t dx = soa[j] - q[0];
    scalar_t acc = dx * dx;
    for (int64_t a = 1; a < D; ++a) {
      dx = soa[a * ld + j] - q[a];
      acc = acc + dx * dx;
    }
    d[j] = acc;
  }
}

template <typename scalar_t, typename index_t, int DIM>
void knn_impl(const at::Tensor& query, const at::Tensor& qoff_t, const at::Tensor& ref, const at::Tensor& roff_t,
              int64_t k, at::Tensor& idx_t, at::Tensor& dist_t) {
  const scalar_t* qp = query.data_ptr<scalar_t>();
  const scalar_t* rp = ref.data_ptr<scalar_t>();
  const index_t* qoff = qoff_t.data_ptr<index_t>();
  const index_t* roff = roff_t.data_ptr<index_t>();
  int64_t* idx = idx_t.data_ptr<int64_t>();
  scalar_t* dist = dist_t.data_ptr<scalar_t>();
  const int64_t M = query.size(0), N = ref.size(0), D = query.size(1), B = qoff_t.numel();
  // ref in structure-of-arrays layout, so the distance loop vectorises
  std::vector<scalar_t> soa(static_cast<size_t>(N * D));
  at::parallel_for(0, N, 4096, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t a = 0; a < D; ++a) soa[a * N + r] = rp[r * D + a];
  });
  at::parallel_for(0, M, 16, [&](int64_t q0, int64_t q1) {
    std::vector<scalar_t> buf;
    typename Code<scalar_t>::type tc[kKnnMaxK];
    int64_t ti[kKnnMaxK];
    for (int64_t q = q0; q < q1; ++q) {
      std::fill(tc, tc + k, Code<scalar_t>::empty);
      std::fill(ti, ti + k, int64_t(-1));
      const int64_t b = cloud_of(qoff, B, q);
      int64_t rs = 0, re = 0;
      if (b < B) segment(roff, b, N, rs, re);
      const int64_t n = re - rs;
      if (n > 0) {
        buf.resize(static_cast<size_t>(n));
        sqdist<scalar_t, DIM>(soa.data() + rs, N, n, D, qp + q * D, buf.data());
        select_k<scalar_t>(buf.data(), n, k, rs, tc, ti);
      }
      for (int64_t p = 0; p < k; ++p) dist[q * k + p] = value_of<scalar_t>(tc[p]);
      std::copy(ti, ti + k, idx + q * k);
    }
  });
}

std::tuple<at::Tensor, at::Tensor> knn_cpu(const at::Tensor& query, const at::Tensor& query_offset,
                                           const at::Tensor& ref, const at::Tensor& ref_offset, int64_t k) {
  check_knn_args(query, query_offset, ref, ref_offset, k);
  const at::Tensor q = query.contiguous(), r = ref.contiguous();
  const at::Tensor qo = query_offset.contiguous(), ro = ref_offset.contiguous().to(query_offset.scalar_type());
  at::Tensor idx = at::empty({query.size(0), k}, query.options().dtype(at::kLong));
  at::Tensor dist = at::empty({query.size(0), k}, query.options());
  if (query.size(0) == 0) return {idx, dist};
  const int64_t D = query.size(1);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "grt_knn_cpu", [&] {
    auto run = [&](auto tag) {
      using index_t = decltype(tag);
      if (D == 2) {
        knn_impl<scalar_t, index_t, 2>(q, qo, r, ro, k, idx, dist);
      } else if (D == 3) {
        knn_impl<scalar_t, index_t, 3>(q, qo, r, ro, k, idx, dist);
      } else {
        knn_impl<scalar_t, index_t, 0>(q, qo, r, ro, k, idx, dist);
      }
    };
    if (qo.scalar_type() == at::kInt) {
      run(int32_t{});
    } else {
      run(int64_t{});
    }
  });
  return {idx, dist};
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CPU, m) { m.impl("knn", &grt::knn_cpu); }
