// k nearest neighbours within each cloud, CPU kernel (grt::knn).
//
// Exact sweep over x-sorted refs.  Per call, the ref rows of every cloud are
// sorted by their first coordinate (at::parallel_for over clouds).  Each
// query (at::parallel_for over query rows) first visits the k refs on either
// side of its own x in that order, then walks outwards on each side; a side stops once
// (x_ref - x_query)^2 alone exceeds the current k-th squared distance.  That
// bound is exact in floating point: rounding is monotone, so the computed
// distance d = ((dx0*dx0 + dx1*dx1) + ...) is never below the computed dx0*dx0.
// A sorted top-k list holds (distance code, row) pairs compared
// lexicographically, so ties go to the lower row whatever the visiting order.
// Distance codes: the IEEE bits of a squared distance d >= +0 are monotone in
// d (+inf included); NaN and the empty slot get the all-ones code, so a NaN
// distance never enters and +inf still fills an empty slot.  Refs whose first
// coordinate is NaN have only NaN distances and are left out of the sweep.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <limits>
#include <vector>

#include "checks.h"

// No FMA contraction anywhere: setup.py compiles with -ffp-contract=off.

namespace grt {
namespace {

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

template <typename scalar_t>
struct Entry {
  typename Code<scalar_t>::type code;
  int64_t row;
  bool operator<(const Entry& o) const { return code < o.code || (code == o.code && row < o.row); }
};

// Sorted insertion into a full-length list (the caller checked e < top[k-1]).
template <typename scalar_t>
inline void insert(Entry<scalar_t>* top, int64_t k, const Entry<scalar_t>& e) {
  int64_t p = k - 1;
  while (p > 0 && e < top[p - 1]) {
    top[p] = top[p - 1];
    --p;
  }
  top[p] = e;
}

template <typename scalar_t, typename index_t, int DIM>
void knn_impl(const at::Tensor& query, const at::Tensor& qoff_t, const at::Tensor& ref, const at::Tensor& roff_t,
              int64_t k, at::Tensor& idx_t, at::Tensor& dist_t) {
  using E = Entry<scalar_t>;
  const scalar_t* qp = query.data_ptr<scalar_t>();
  const scalar_t* rp = ref.data_ptr<scalar_t>();
  const index_t* qoff = qoff_t.data_ptr<index_t>();
  const index_t* roff = roff_t.data_ptr<index_t>();
  int64_t* idx = idx_t.data_ptr<int64_t>();
  scalar_t* dist = dist_t.data_ptr<scalar_t>();
  const int64_t M = query.size(0), N = ref.size(0), B = qoff_t.numel();
  const int64_t D = DIM > 0 ? DIM : query.size(1);

  // 1. refs of each cloud sorted by x (NaN x left out): coordinates copied in
  //    that order (row-major, D per row) with their global rows.
  std::vector<scalar_t> sp(static_cast<size_t>(N * D));
  std::vector<int64_t> srow(static_cast<size_t>(N));
  std::vector<int64_t> send(static_cast<size_t>(B));  // end of the sorted, non-NaN part
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      int64_t rs, re;
      segment(roff, b, N, rs, re);
      int64_t* rows = srow.data() + rs;
      int64_t nv = 0;
      for (int64_t r = rs; r < re; ++r) {
        if (!(rp[r * D] != rp[r * D])) rows[nv++] = r;
      }
      std::sort(rows, rows + nv, [&](int64_t a, int64_t c) {
        return rp[a * D] < rp[c * D] || (rp[a * D] == rp[c * D] && a < c);
      });
      for (int64_t i = 0; i < nv; ++i) {
        for (int64_t a = 0; a < D; ++a) sp[(rs + i) * D + a] = rp[rows[i] * D + a];
      }
      send[b] = rs + nv;
    }
  });

  // 2. per query: sweep outwards from its x
  at::parallel_for(0, M, 16, [&](int64_t q0, int64_t q1) {
    E top[kKnnMaxK];
    for (int64_t q = q0; q < q1; ++q) {
      for (int64_t p = 0; p < k; ++p) top[p] = E{Code<scalar_t>::empty, std::numeric_limits<int64_t>::max()};
      const int64_t b = cloud_of(qoff, B, q);
      int64_t rs = 0, re = 0;
      if (b < B) segment(roff, b, N, rs, re);
      const scalar_t* qc = qp + q * D;
      const scalar_t qx = qc[0];
      if (re > rs && !(qx != qx)) {
        const int64_t end = send[b];
        // first sorted ref with x >= qx
        int64_t lo = rs, hi = end;
        while (lo < hi) {
          const int64_t mid = (lo + hi) >> 1;
          if (sp[mid * D] < qx) {
            lo = mid + 1;
          } else {
            hi = mid;
          }
        }
        // visit(i): false once ref i (and so every ref further out on its
        // side) is farther in x alone than the current k-th distance
        auto visit = [&](int64_t i) -> bool {
          const scalar_t* pc = sp.data() + i * D;
          scalar_t dx = pc[0] - qc[0];
          scalar_t d = dx * dx;
          if (code_of(d) > top[k - 1].code) return false;
          for (int64_t a = 1; a < D; ++a) {
            dx = pc[a] - qc[a];
            d = d + dx * dx;
          }
          const E e{code_of(d), srow[i]};
          if (e.code != Code<scalar_t>::empty && e < top[k - 1]) insert(top, k, e);
          return true;
        };
        // seed with the k nearest in x order on each side, then sweep each side
        const int64_t s0 = std::max(rs, lo - k), s1 = std::min(end, lo + k);
        for (int64_t i = s0; i < s1; ++i) visit(i);
        for (int64_t i = s1; i < end && visit(i); ++i) {
        }
        for (int64_t i = s0 - 1; i >= rs && visit(i); --i) {
        }
      }
      for (int64_t p = 0; p < k; ++p) {
        const bool none = top[p].code == Code<scalar_t>::empty;
        idx[q * k + p] = none ? -1 : top[p].row;
        dist[q * k + p] = value_of<scalar_t>(top[p].code);
      }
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
