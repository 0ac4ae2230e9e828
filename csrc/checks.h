// Input checks shared by the grt kernels (CPU and CUDA entry points).
//
// The Python wrappers in src/grt/ops/ validate first and raise Python
// exceptions that name the argument; these checks guard direct calls of
// torch.ops.grt.* so that no input reaches a kernel that could make it read
// or write out of range.  Every message names the argument.
//
// Offset convention (DESIGN.md §1): offset (B,) int32/int64, cumulative END
// row of each cloud, no leading zero.  `segment()` turns an offset entry into
// a [start, end) row range CLAMPED into [0, n], so any offset values
// (unchecked device tensors) stay memory safe.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cstdint>

#if defined(__CUDACC__)
#define GRT_HD __host__ __device__ __forceinline__
#else
#define GRT_HD inline
#endif

namespace grt {

// TORCH_CHECK raising c10::ValueError (-> Python ValueError) / TypeError.
#define GRT_CHECK_VALUE(cond, ...) TORCH_CHECK_VALUE(cond, __VA_ARGS__)
#define GRT_CHECK_TYPE(cond, ...) TORCH_CHECK_TYPE(cond, __VA_ARGS__)

inline void check_rank(const at::Tensor& t, int64_t ndim, const char* name) {
  GRT_CHECK_VALUE(t.dim() == ndim, name, " must be a ", ndim, "-D tensor, got shape ", t.sizes());
}

inline void check_dtype(const at::Tensor& t, at::ScalarType a, const char* name) {
  GRT_CHECK_TYPE(t.scalar_type() == a, name, " must have dtype ", a, ", got ", t.scalar_type());
}

inline void check_floating(const at::Tensor& t, const char* name) {
  GRT_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, name,
                 " must be float32 or float64, got ", t.scalar_type());
}

inline void check_index_dtype(const at::Tensor& t, const char* name) {
  GRT_CHECK_TYPE(t.scalar_type() == at::kInt || t.scalar_type() == at::kLong, name,
                 " must be int32 or int64, got ", t.scalar_type());
}

inline void check_same_device(const at::Tensor& t, const char* name, const at::Tensor& like, const char* like_name) {
  GRT_CHECK_VALUE(t.device() == like.device(), name, " is on ", t.device(), " but ", like_name, " is on ",
                  like.device(), "; they must be on the same device");
}

inline void check_device_type(const at::Tensor& t, at::DeviceType type, const char* name) {
  GRT_CHECK_VALUE(t.device().type() == type, name, " must be a ", type, " tensor, got one on ", t.device());
}

// Rank, dtype and device of an offset tensor (values: check_offset_values).
inline void check_offset_meta(const at::Tensor& off, const char* name, const at::Tensor& like, const char* like_name) {
  check_rank(off, 1, name);
  check_index_dtype(off, name);
  check_same_device(off, name, like, like_name);
}

// Value check of a CPU offset tensor: non-negative, non-decreasing, last == n
// (n < 0: skip the last-entry test).  O(B), no allocation.
inline void check_offset_values(const at::Tensor& off, int64_t n, const char* name) {
  TORCH_INTERNAL_ASSERT(off.device().is_cpu());
  const at::Tensor o = off.to(at::kLong).contiguous();
  const int64_t* p = o.data_ptr<int64_t>();
  const int64_t b = o.numel();
  if (b == 0) {
    GRT_CHECK_VALUE(n <= 0, name, " is empty (no clouds) but the data has ", n, " rows");
    return;
  }
  GRT_CHECK_VALUE(p[0] >= 0, name, " must be non-negative, ", name, "[0] = ", p[0]);
  for (int64_t i = 1; i < b; ++i) {
    GRT_CHECK_VALUE(p[i] >= p[i - 1], name, " must be non-decreasing, ", name, "[", i, "] = ", p[i], " < ", name, "[",
                    i - 1, "] = ", p[i - 1]);
  }
  if (n >= 0) {
    GRT_CHECK_VALUE(p[b - 1] == n, name, "[-1] must equal the number of rows (", n, "), got ", p[b - 1]);
  }
}

// [start, end) rows of cloud b, clamped into [0, n] (start <= end).
template <typename index_t>
GRT_HD void segment(const index_t* off, int64_t b, int64_t n, int64_t& start, int64_t& end) {
  int64_t s = b > 0 ? static_cast<int64_t>(off[b - 1]) : 0;
  int64_t e = static_cast<int64_t>(off[b]);
  s = s < 0 ? 0 : (s > n ? n : s);
  e = e < s ? s : (e > n ? n : e);
  start = s;
  end = e;
}

// Cloud of global row `row`: the first b with off[b] > row (B if none).
template <typename index_t>
GRT_HD int64_t cloud_of(const index_t* off, int64_t B, int64_t row) {
  int64_t lo = 0, hi = B;
  while (lo < hi) {
    const int64_t mid = (lo + hi) >> 1;
    if (static_cast<int64_t>(off[mid]) > row) {
      hi = mid;
    } else {
      lo = mid + 1;
    }
  }
  return lo;
}

// ---- argument checks of the sampling ops (both backends) -------------------

constexpr int64_t kKnnMaxK = 128;  // keep equal to grt.ops.knn.MAX_K

inline void check_fps_args(const at::Tensor& points, const at::Tensor& offset, const at::Tensor& new_offset,
                           int64_t num_samples) {
  check_rank(points, 2, "points");
  check_floating(points, "points");
  GRT_CHECK_VALUE(points.size(1) >= 1, "points must have at least one coordinate column, got shape ", points.sizes());
  check_offset_meta(offset, "offset", points, "points");
  check_offset_meta(new_offset, "new_offset", points, "points");
  GRT_CHECK_TYPE(new_offset.scalar_type() == offset.scalar_type(), "new_offset must have the dtype of offset (",
                 offset.scalar_type(), "), got ", new_offset.scalar_type());
  GRT_CHECK_VALUE(new_offset.numel() == offset.numel(), "new_offset has ", new_offset.numel(),
                  " clouds but offset has ", offset.numel());
  GRT_CHECK_VALUE(num_samples >= 0, "num_samples must be >= 0, got ", num_samples);
  if (points.device().is_cpu()) {
    check_offset_values(offset, points.size(0), "offset");
    check_offset_values(new_offset, num_samples, "new_offset");
    const at::Tensor o = offset.to(at::kLong).contiguous(), no = new_offset.to(at::kLong).contiguous();
    const int64_t *po = o.data_ptr<int64_t>(), *pn = no.data_ptr<int64_t>();
    for (int64_t b = 0; b < o.numel(); ++b) {
      const int64_t n = po[b] - (b ? po[b - 1] : 0), m = pn[b] - (b ? pn[b - 1] : 0);
      GRT_CHECK_VALUE(m <= n, "new_offset asks for more samples than points: cloud ", b, " has ", n,
                      " points but ", m, " samples requested");
    }
  }
}

inline void check_knn_args(const at::Tensor& query, const at::Tensor& query_offset, const at::Tensor& ref,
                           const at::Tensor& ref_offset, int64_t k) {
  check_rank(query, 2, "query");
  check_floating(query, "query");
  GRT_CHECK_VALUE(query.size(1) >= 1, "query must have at least one coordinate column, got shape ", query.sizes());
  check_rank(ref, 2, "ref");
  check_dtype(ref, query.scalar_type(), "ref");
  check_same_device(ref, "ref", query, "query");
  GRT_CHECK_VALUE(ref.size(1) == query.size(1), "ref must have ", query.size(1), " columns like query, got shape ",
                  ref.sizes());
  GRT_CHECK_VALUE(k >= 1, "k must be >= 1, got ", k);
  GRT_CHECK_VALUE(k <= kKnnMaxK, "k must be <= ", kKnnMaxK, " (the largest k the grt kernels support), got ", k);
  check_offset_meta(query_offset, "query_offset", query, "query");
  check_offset_meta(ref_offset, "ref_offset", query, "query");
  GRT_CHECK_VALUE(ref_offset.numel() == query_offset.numel(), "ref_offset has ", ref_offset.numel(),
                  " clouds but query_offset has ", query_offset.numel());
  if (query.device().is_cpu()) {
    check_offset_values(query_offset, query.size(0), "query_offset");
    check_offset_values(ref_offset, ref.size(0), "ref_offset");
  }
}

}  // namespace grt
