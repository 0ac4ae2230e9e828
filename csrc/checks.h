// Input validation of every grt op (fps, knn and the fused attention), shared
// by the CPU and CUDA entry points and the attention's Autograd kernel, and the
// packed-cloud helpers the sampling kernels use.
//
// The C++ entry points own validation: the Python wrappers (src/grt/ops/)
// only convert arguments, so torch.ops.grt.* and grt.ops.* refuse the same
// inputs with the same messages.  Every message names the public Python
// argument.  One exception type per kind of fault:
//   wrong dtype                                  TORCH_CHECK_TYPE  -> TypeError
//   wrong rank, shape, device or value           TORCH_CHECK_VALUE -> ValueError
//   out-of-range index                           TORCH_CHECK_INDEX -> IndexError
//
// Offset convention (docs/ops.md): offset (B,) int32/int64, cumulative END row
// of each cloud, no leading zero, offset[-1] == N.
//
// Values (offsets, per-cloud sample counts, coordinate range) are read on the
// host once per call for CPU tensors.  CUDA values are trusted (no hidden
// synchronisation) unless device value checks are on (GRT_CHECK_DEVICE_VALUES=1
// or grt.ops.set_check_device_values(True)); trusted offsets stay
// memory safe because `segment()` clamps every cloud into [0, n].
//
// Host code only, apart from the two GRT_HD helpers at the end; compiles as
// C++17 and C++20 under g++ and nvcc.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>
#include <optional>
#include <sstream>
#include <string>
#include <utility>

#include "hd.h"

namespace grt {

constexpr int64_t kKnnMaxK = 128;  // keep equal to grt.ops.knn.MAX_K

// Whether CUDA tensor values are checked too (defined in grt.cpp; read from
// GRT_CHECK_DEVICE_VALUES at load, set from Python through grt._C).
bool device_value_checks();
bool set_device_value_checks(bool enabled);  // returns the previous setting

// ---- metadata (never reads tensor data) -------------------------------------

// The kernels' accumulation type, the dtype of the attention's lse, segment_softmax's weights and
// layer_norm_gelu's mean / rstd: float64 for float64 inputs, else float32.
inline at::ScalarType accumulation_dtype(at::ScalarType st) { return st == at::kDouble ? at::kDouble : at::kFloat; }

inline void check_rank(const at::Tensor& t, int64_t ndim, const char* name) {
  TORCH_CHECK_VALUE(t.dim() == ndim, name, " must be a ", ndim, "-D tensor, got shape ", t.sizes());
}

// (N, D) float32/float64 coordinates, D >= 1.
inline void check_coordinates_meta(const at::Tensor& t, const char* name) {
  check_rank(t, 2, name);
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, name,
                   " must be float32 or float64, got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.size(1) >= 1, name, " must have at least one coordinate column, got shape ", t.sizes());
}

inline void check_same_device(const at::Tensor& t, const char* name, const at::Tensor& like, const char* like_name) {
  TORCH_CHECK_VALUE(t.device() == like.device(), like_name, " is on ", like.device(), " but ", name, " is on ",
                    t.device(), "; ", like_name, " and ", name, " must be on one device");
}

inline void check_device_type(const at::Tensor& t, at::DeviceType type, const char* name) {
  TORCH_CHECK_VALUE(t.device().type() == type, name, " must be a ", type, " tensor, got one on ", t.device());
}

// Suffix for a bad offset that has one entry per row of the data it indexes.
inline std::string batch_vector_hint(const char* name, int64_t entries, int64_t rows) {
  if (entries != rows || rows < 1) return "";
  return std::string("; ") + name +
         " has one entry per row, so it looks like a per-point batch vector: convert it with "
         "grt.packed.offsets_from_batch";
}

// Rank, dtype and device of an offset tensor.
inline void check_offset_meta(const at::Tensor& off, const char* name, const at::Tensor& like, const char* like_name) {
  TORCH_CHECK_VALUE(off.dim() == 1, name, " must be a 1-D tensor (B,) of cumulative cloud end rows, got shape ",
                    off.sizes());
  TORCH_CHECK_TYPE(off.scalar_type() == at::kInt || off.scalar_type() == at::kLong, name,
                   " must be int32 or int64, got ", off.scalar_type());
  check_same_device(off, name, like, like_name);
}

// Both offsets describe the same number of clouds.
inline void check_same_batch(const at::Tensor& a, const char* a_name, int64_t a_rows, const at::Tensor& b,
                             const char* b_name, int64_t b_rows) {
  TORCH_CHECK_VALUE(a.numel() == b.numel(), a_name, " has ", a.numel(), " clouds but ", b_name, " has ", b.numel(),
                    batch_vector_hint(a_name, a.numel(), a_rows), batch_vector_hint(b_name, b.numel(), b_rows));
}

// ---- values (read on the host) ----------------------------------------------

// Whether the values of `t` are read here: always on the CPU, on CUDA only
// when the user opted in.
inline bool values_on_host(const at::Tensor& t) { return t.device().is_cpu() || device_value_checks(); }

// A CPU int64 contiguous view of an offset (a copy only for int32 or CUDA).
inline at::Tensor host_offsets(const at::Tensor& off) { return off.to(at::kCPU, at::kLong).contiguous(); }

// Offset values: >= 0, non-decreasing, last == `last` (`what` says what that
// number is).  An empty offset is legal only when `last` == 0.  `op` (e.g.
// "segment_softmax: ") starts each message once; `name` is the argument.
inline void check_offset_values(const at::Tensor& host, const char* name, int64_t last, const char* what,
                                int64_t rows, const char* op = "") {
  const int64_t* p = host.data_ptr<int64_t>();
  const int64_t b = host.numel();
  // a batch vector starts at cloud 0 (the rule of grt.packed's Python check too)
  const std::string hint = b > 1 && p[0] == 0 ? batch_vector_hint(name, b, rows) : std::string();
  if (b == 0) {
    TORCH_CHECK_VALUE(last == 0, op, name, " is empty (no clouds) but ", what, " is ", last);
    return;
  }
  TORCH_CHECK_VALUE(p[0] >= 0, op, name, " must be non-negative, ", name, "[0] = ", p[0], hint);
  for (int64_t i = 1; i < b; ++i) {
    TORCH_CHECK_VALUE(p[i] >= p[i - 1], op, name, " must be non-decreasing (cumulative end row of each cloud), ",
                      name, "[", i, "] = ", p[i], " < ", name, "[", i - 1, "] = ", p[i - 1], hint);
  }
  TORCH_CHECK_VALUE(p[b - 1] == last, op, name, "[-1] must equal ", what, " (", last, "), got ", p[b - 1], hint);
}

// Largest |coordinate| whose squared distances cannot overflow: with
// |x| <= L, d = sum of D squared differences <= 4 D L^2 = max / 2 (a factor-2
// margin for rounding), so a real distance is never +inf, the padding marker.
template <typename scalar_t>
double max_coordinate(int64_t dims) {
  return std::sqrt(static_cast<double>(std::numeric_limits<scalar_t>::max()) / (8.0 * static_cast<double>(dims)));
}

// Largest |x| over the finite-or-infinite entries (NaN is ignored: the NaN
// rules of the kernels handle it).
inline double abs_max(const at::Tensor& t) {
  if (t.numel() == 0) return 0.0;
  if (!t.device().is_cpu()) {
    const double inf = std::numeric_limits<double>::infinity();
    return at::nan_to_num(t.abs(), 0.0, inf, inf).max().item<double>();
  }
  const at::Tensor c = t.contiguous();
  double result = 0.0;
  AT_DISPATCH_FLOATING_TYPES(c.scalar_type(), "grt_abs_max", [&] {
    const scalar_t* p = c.data_ptr<scalar_t>();
    scalar_t m = 0;
    for (int64_t i = 0, n = c.numel(); i < n; ++i) {
      const scalar_t a = std::abs(p[i]);
      m = a > m ? a : m;  // NaN compares false: ignored
    }
    result = static_cast<double>(m);
  });
  return result;
}

inline void check_coordinate_range(const at::Tensor& t, const char* name) {
  const double limit = t.scalar_type() == at::kFloat ? max_coordinate<float>(t.size(1)) : max_coordinate<double>(t.size(1));
  const double m = abs_max(t);
  TORCH_CHECK_VALUE(m <= limit, name, " has a coordinate of magnitude ", m, "; ", t.scalar_type(),
                    " squared distances in ", t.size(1), "-D stay finite only for |x| <= ", limit,
                    " (shift or scale the coordinates, or use float64)");
}

// ---- the ops' argument checks -----------------------------------------------

inline void check_fps_args(const at::Tensor& points, const at::Tensor& offset, const at::Tensor& new_offset,
                           int64_t num_samples) {
  check_coordinates_meta(points, "points");
  const int64_t n = points.size(0);
  check_offset_meta(offset, "offset", points, "points");
  check_offset_meta(new_offset, "new_offset", points, "points");
  TORCH_CHECK_TYPE(new_offset.scalar_type() == offset.scalar_type(), "new_offset must have the dtype of offset (",
                   offset.scalar_type(), "), got ", new_offset.scalar_type());
  check_same_batch(new_offset, "new_offset", num_samples, offset, "offset", n);
  TORCH_CHECK_VALUE(num_samples >= 0, "num_samples must be >= 0, got ", num_samples);
  if (!values_on_host(points)) return;
  const at::Tensor o = host_offsets(offset), no = host_offsets(new_offset);
  check_offset_values(o, "offset", n, "the number of rows of points", n);
  check_offset_values(no, "new_offset", num_samples, "num_samples", num_samples);
  const int64_t *po = o.data_ptr<int64_t>(), *pn = no.data_ptr<int64_t>();
  for (int64_t b = 0; b < o.numel(); ++b) {
    const int64_t size = po[b] - (b ? po[b - 1] : 0), m = pn[b] - (b ? pn[b - 1] : 0);
    TORCH_CHECK_VALUE(m <= size, "new_offset asks for more samples than points: cloud ", b, " has ", size,
                      " points but ", m, " samples requested");
  }
  check_coordinate_range(points, "points");
}

inline void check_knn_args(const at::Tensor& query, const at::Tensor& query_offset, const at::Tensor& ref,
                           const at::Tensor& ref_offset, int64_t k) {
  check_coordinates_meta(query, "query");
  check_rank(ref, 2, "ref");
  TORCH_CHECK_TYPE(ref.scalar_type() == query.scalar_type(), "ref must have the dtype of query (",
                   query.scalar_type(), "), got ", ref.scalar_type());
  check_same_device(ref, "ref", query, "query");
  TORCH_CHECK_VALUE(ref.size(1) == query.size(1), "ref must have ", query.size(1), " columns like query, got shape ",
                    ref.sizes());
  TORCH_CHECK_VALUE(k >= 1, "k must be >= 1, got ", k);
  TORCH_CHECK_VALUE(k <= kKnnMaxK, "k must be <= ", kKnnMaxK, " (the largest k the grt kernels support), got ", k);
  const int64_t m = query.size(0), n = ref.size(0);
  check_offset_meta(query_offset, "query_offset", query, "query");
  check_offset_meta(ref_offset, "ref_offset", ref, "ref");
  check_same_batch(ref_offset, "ref_offset", n, query_offset, "query_offset", m);
  if (!values_on_host(query)) return;
  check_offset_values(host_offsets(query_offset), "query_offset", m, "the number of rows of query", m);
  check_offset_values(host_offsets(ref_offset), "ref_offset", n, "the number of rows of ref", n);
  check_coordinate_range(query, "query");
  check_coordinate_range(ref, "ref");
}

// ---- packed-cloud helpers of the kernels (host and device) ------------------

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

// ------------------------------------------------------------------ the fused attention
//
// The boundary of gaussian_vector_attention(_backward): every input check,
// shared by the CPU and CUDA kernels and the Autograd kernel (the Python
// wrapper src/grt/ops/attention.py checks nothing of its own).  Each message
// names the public argument (q, k, v, pe, idx, mode, grad_out, out, lse) and
// the expected shape; TypeError for a missing tensor or a wrong dtype,
// ValueError for a wrong mode, shape or device, IndexError for idx values.
// Validation policy: docs/ops.md.


#define GRT_ATTN "gaussian_vector_attention: "

using NamedTensor = std::pair<const char*, const at::Tensor*>;


// Each named tensor is defined (Python passes None as an undefined tensor)
// and on the device of the first one.
inline void check_defined_same_device(std::initializer_list<NamedTensor> named) {
  for (const auto& [name, t] : named) TORCH_CHECK_TYPE(t->defined(), GRT_ATTN, name, " must be a torch.Tensor, got None");
  const auto& [first_name, first] = *named.begin();
  for (const auto& [name, t] : named) {
    TORCH_CHECK_VALUE(t->device() == first->device(), GRT_ATTN, name, " is on ", t->device(), " but ", first_name,
                      " is on ", first->device(), "; they must be on the same device");
  }
}

// What decides the kernel the dispatcher picks: run before dispatch (the
// Autograd kernel), so that e.g. a meta k with a CPU q does not reach the
// fake kernel.
inline void check_attention_devices(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                    const at::Tensor& pe, const at::Tensor& idx) {
  check_defined_same_device({{"q", &q}, {"k", &k}, {"v", &v}, {"pe", &pe}, {"idx", &idx}});
}

// mode, shapes, dtypes and devices of the forward's inputs.
inline void check_attention_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                   const at::Tensor& pe, const at::Tensor& idx, c10::string_view mode) {
  TORCH_CHECK_VALUE(mode == "gaussian" || mode == "softmax",
                    GRT_ATTN "mode must be one of ('gaussian', 'softmax'), got '", std::string(mode), "'");
  check_attention_devices(q, k, v, pe, idx);
  TORCH_CHECK_VALUE(q.dim() == 2, GRT_ATTN "q must be (N, C), got shape ", q.sizes());
  const int64_t N = q.size(0), C = q.size(1);
  TORCH_CHECK_VALUE(k.dim() == 2 && k.size(1) == C, GRT_ATTN "k must be (M, C=", C, "), got shape ", k.sizes());
  TORCH_CHECK_VALUE(v.sizes() == k.sizes(), GRT_ATTN "v must have the shape of k ", k.sizes(), ", got ", v.sizes());
  TORCH_CHECK_VALUE(idx.dim() == 2 && idx.size(0) == N, GRT_ATTN "idx must be (N=", N, ", K), got shape ",
                    idx.sizes());
  const int64_t K = idx.size(1);
  TORCH_CHECK_VALUE(pe.dim() == 3 && pe.size(0) == N && pe.size(1) == K && pe.size(2) == C,
                    GRT_ATTN "pe must be (N, K, C) = (", N, ", ", K, ", ", C, "), got ", pe.sizes());
  TORCH_CHECK_TYPE(idx.scalar_type() == at::kLong, GRT_ATTN "idx must be int64, got ", idx.scalar_type());
  for (const auto& [name, t] : {NamedTensor{"k", &k}, NamedTensor{"v", &v}, NamedTensor{"pe", &pe}}) {
    TORCH_CHECK_TYPE(t->scalar_type() == q.scalar_type(), GRT_ATTN, name, " has dtype ", t->scalar_type(),
                     " but q has ", q.scalar_type());
  }
  TORCH_CHECK_VALUE(C <= INT32_MAX && K <= INT32_MAX, GRT_ATTN "C (", C, ") and K (", K, ") must be < 2^31");
}

// q, k, v as the kernels read them: rows may be strided (stride(1) == 1,
// stride(0) >= C, e.g. the column chunks of one (N, 3C) Linear output) and are
// then used in place; any other layout is copied to a contiguous tensor.
inline at::Tensor attention_rows(const at::Tensor& t) {
  const int64_t rows = t.size(0), cols = t.size(1);
  const bool ok = (cols <= 1 || t.stride(1) == 1) && (rows <= 1 || t.stride(0) >= cols);
  return ok ? t : t.contiguous();
}

// Elements between consecutive rows of an attention_rows() tensor.
inline int64_t attention_row_stride(const at::Tensor& t) { return t.size(0) <= 1 ? t.size(1) : t.stride(0); }

// The dtypes of q/k/v/pe a backend has kernels for.
inline void check_attention_dtype(const at::Tensor& q, std::initializer_list<at::ScalarType> supported) {
  for (const at::ScalarType st : supported)
    if (q.scalar_type() == st) return;
  std::ostringstream names;
  for (const at::ScalarType st : supported) names << (names.tellp() > 0 ? ", " : "") << st;
  TORCH_CHECK_TYPE(false, GRT_ATTN "q/k/v/pe dtype ", q.scalar_type(), " is not supported on ", q.device().type(),
                   " (supported: ", names.str(), ")");
}

// The backward's extra inputs are tensors on q's device.
inline void check_attention_backward_devices(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& out,
                                             const at::Tensor& lse) {
  check_defined_same_device({{"q", &q}, {"grad_out", &grad_out}, {"out", &out}, {"lse", &lse}});
}

// The backward's extra inputs: grad_out (N, C) like q; in softmax mode the
// forward's out (N, C) like q and lse (N, C) in accumulation_dtype.
inline void check_attention_backward_inputs(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& out,
                                            const at::Tensor& lse, bool softmax) {
  check_attention_backward_devices(grad_out, q, out, lse);
  TORCH_CHECK_VALUE(grad_out.sizes() == q.sizes(), GRT_ATTN "grad_out must be (N, C) = ", q.sizes(), ", got ",
                    grad_out.sizes());
  TORCH_CHECK_TYPE(grad_out.scalar_type() == q.scalar_type(), GRT_ATTN "grad_out has dtype ",
                   grad_out.scalar_type(), " but q has ", q.scalar_type());
  if (!softmax) return;
  const at::ScalarType lse_dtype = accumulation_dtype(q.scalar_type());
  TORCH_CHECK_VALUE(out.sizes() == q.sizes() && lse.sizes() == q.sizes(),
                    GRT_ATTN "softmax mode needs the forward's out and lse, both (N, C) = ", q.sizes(), ", got ",
                    out.sizes(), " and ", lse.sizes());
  TORCH_CHECK_TYPE(out.scalar_type() == q.scalar_type() && lse.scalar_type() == lse_dtype,
                   GRT_ATTN "out must have dtype ", q.scalar_type(), " and lse ", lse_dtype, ", got ",
                   out.scalar_type(), " and ", lse.scalar_type());
}

// -1 <= idx < M, else IndexError with the range found.  CPU: one pass over
// idx; other devices: one reduction and one device-to-host copy (a sync).
inline void check_attention_idx(const at::Tensor& idx, int64_t M) {
  if (idx.numel() == 0) return;
  int64_t lo, hi;
  if (idx.is_cpu()) {
    const at::Tensor c = idx.contiguous();
    const int64_t* p = c.data_ptr<int64_t>();
    lo = hi = p[0];
    for (int64_t i = 1; i < c.numel(); ++i) {
      lo = p[i] < lo ? p[i] : lo;
      hi = p[i] > hi ? p[i] : hi;
    }
  } else {
    const auto mm = at::aminmax(idx);
    const at::Tensor both = at::stack({std::get<0>(mm), std::get<1>(mm)}).cpu();
    lo = both[0].item<int64_t>();
    hi = both[1].item<int64_t>();
  }
  TORCH_CHECK_INDEX(lo >= -1 && hi < M, GRT_ATTN "idx must be -1 or in [0, M=", M, "), got values in [", lo, ", ",
                    hi, "]");
}

// ------------------------------------------------------------------ segment_softmax
//
// The boundary of segment_softmax(_backward) (docs/ops.md): scores (N, C) or
// (N, K, C) floating, offset (B,) the packed layout of the N rows, mask an
// optional (N, K) bool for 3-D scores; the backward's grad and weights have
// the shape of the scores and the weights' dtype (float32, or float64).

#define GRT_SEGSM "segment_softmax: "


inline void segment_same_device(const at::Tensor& t, const char* name, const at::Tensor& like, const char* like_name) {
  TORCH_CHECK_VALUE(t.device() == like.device(), GRT_SEGSM, name, " is on ", t.device(), " but ", like_name, " is on ",
                    like.device(), "; they must be on the same device");
}

// What picks the kernel (run before dispatch, by the Autograd kernel too).
inline void check_segment_devices(const at::Tensor& scores, const at::Tensor& offset,
                                  const std::optional<at::Tensor>& mask) {
  TORCH_CHECK_TYPE(scores.defined(), GRT_SEGSM "scores must be a torch.Tensor, got None");
  TORCH_CHECK_TYPE(offset.defined(), GRT_SEGSM "offset must be a torch.Tensor, got None");
  segment_same_device(offset, "offset", scores, "scores");
  if (mask.has_value() && mask->defined()) segment_same_device(*mask, "mask", scores, "scores");
}

// Shapes, dtypes and (CPU, or opted-in device) offset values.
inline void check_segment_inputs(const at::Tensor& scores, const at::Tensor& offset,
                                 const std::optional<at::Tensor>& mask) {
  check_segment_devices(scores, offset, mask);
  TORCH_CHECK_VALUE(scores.dim() == 2 || scores.dim() == 3,
                    GRT_SEGSM "scores must be (N, C) or (N, K, C), got shape ", scores.sizes());
  TORCH_CHECK_TYPE(at::isFloatingType(scores.scalar_type()), GRT_SEGSM "scores must be a floating tensor, got ",
                   scores.scalar_type());
  const int64_t n = scores.size(0);
  TORCH_CHECK_VALUE(offset.dim() == 1,
                    GRT_SEGSM "offset must be a 1-D tensor (B,) of cumulative cloud end rows, got shape ",
                    offset.sizes());
  TORCH_CHECK_TYPE(offset.scalar_type() == at::kInt || offset.scalar_type() == at::kLong,
                   GRT_SEGSM "offset must be int32 or int64, got ", offset.scalar_type());
  if (mask.has_value() && mask->defined()) {
    TORCH_CHECK_VALUE(scores.dim() == 3, GRT_SEGSM "mask is only for (N, K, C) scores, got scores of shape ",
                      scores.sizes());
    TORCH_CHECK_TYPE(mask->scalar_type() == at::kBool, GRT_SEGSM "mask must be bool, got ", mask->scalar_type());
    TORCH_CHECK_VALUE(mask->dim() == 2 && mask->size(0) == n && mask->size(1) == scores.size(1),
                      GRT_SEGSM "mask must be (N, K) = (", n, ", ", scores.size(1), "), got shape ", mask->sizes());
  }
  const int64_t k = scores.dim() == 3 ? scores.size(1) : 1;
  TORCH_CHECK_VALUE(k <= INT32_MAX && scores.size(-1) <= INT32_MAX, GRT_SEGSM "K and C must be < 2^31, got ",
                    scores.sizes());
  if (values_on_host(offset))
    check_offset_values(host_offsets(offset), "offset", n, "the number of rows of scores", n, GRT_SEGSM);
}

// The mask's data for the kernels (a contiguous copy kept alive in `keep` if needed), or nullptr
// for no mask.
inline const bool* segment_mask_data(const std::optional<at::Tensor>& mask, at::Tensor& keep) {
  if (!mask.has_value() || !mask->defined()) return nullptr;
  keep = mask->contiguous();
  return keep.data_ptr<bool>();
}

// The backward's grad and weights: the shape of the scores, the weights' dtype.
inline void check_segment_backward_inputs(const at::Tensor& grad, const at::Tensor& weights, const at::Tensor& offset,
                                          const std::optional<at::Tensor>& mask) {
  TORCH_CHECK_TYPE(grad.defined(), GRT_SEGSM "grad must be a torch.Tensor, got None");
  check_segment_inputs(weights, offset, mask);
  segment_same_device(grad, "grad", weights, "weights");
  TORCH_CHECK_VALUE(grad.sizes() == weights.sizes(), GRT_SEGSM "grad must have the shape of weights ",
                    weights.sizes(), ", got ", grad.sizes());
  TORCH_CHECK_TYPE(grad.scalar_type() == weights.scalar_type() &&
                       (weights.scalar_type() == at::kFloat || weights.scalar_type() == at::kDouble),
                   GRT_SEGSM "grad and weights must both be float32 or both float64, got ", grad.scalar_type(),
                   " and ", weights.scalar_type());
}

// ---- layer_norm_gelu --------------------------------------------------------
// x (N, C) floating, weight and bias (C,) of x's dtype and device, eps >= 0
// finite, residual None or x's shape, dtype and device; the backward's grad has
// x's shape and dtype, mean and rstd are (N,) float32 (float64 for float64 x).

#define GRT_LNG "layer_norm_gelu: "


inline void norm_like(const at::Tensor& t, const char* name, const at::Tensor& x, bool same_shape) {
  TORCH_CHECK_TYPE(t.defined(), GRT_LNG, name, " must be a torch.Tensor, got None");
  TORCH_CHECK_VALUE(t.device() == x.device(), GRT_LNG, name, " is on ", t.device(), " but x is on ", x.device(),
                    "; they must be on the same device");
  TORCH_CHECK_TYPE(t.scalar_type() == x.scalar_type(), GRT_LNG, name, " must have the dtype of x (", x.scalar_type(),
                   "), got ", t.scalar_type());
  if (same_shape) {
    TORCH_CHECK_VALUE(t.sizes() == x.sizes(), GRT_LNG, name, " must have the shape of x ", x.sizes(), ", got ",
                      t.sizes());
  } else {
    TORCH_CHECK_VALUE(t.dim() == 1 && t.size(0) == x.size(1), GRT_LNG, name, " must be (C,) = (", x.size(1),
                      ",), got shape ", t.sizes());
  }
}

// What picks the kernel (run before dispatch by the Autograd kernel too, so no sizes: under
// torch.compile / torch.export they may be symbolic there).
inline void check_norm_devices(std::initializer_list<std::pair<const at::Tensor*, const char*>> ts) {
  const at::Tensor* x = ts.begin()->first;
  for (const auto& [t, name] : ts) {
    TORCH_CHECK_TYPE(t->defined(), GRT_LNG, name, " must be a torch.Tensor, got None");
    TORCH_CHECK_VALUE(t->device() == x->device(), GRT_LNG, name, " is on ", t->device(), " but x is on ",
                      x->device(), "; they must be on the same device");
  }
}

inline void check_norm_inputs(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias, double eps,
                              const std::optional<at::Tensor>& residual) {
  TORCH_CHECK_TYPE(x.defined(), GRT_LNG "x must be a torch.Tensor, got None");
  TORCH_CHECK_VALUE(x.dim() == 2, GRT_LNG "x must be a 2-D tensor (N, C), got shape ", x.sizes());
  TORCH_CHECK_TYPE(at::isFloatingType(x.scalar_type()), GRT_LNG "x must be a floating tensor, got ", x.scalar_type());
  TORCH_CHECK_VALUE(x.size(1) >= 1 && x.size(1) <= INT32_MAX, GRT_LNG "x must have 1 to 2^31 - 1 channels, got shape ",
                    x.sizes());
  TORCH_CHECK_VALUE(std::isfinite(eps) && eps >= 0, GRT_LNG "eps must be finite and >= 0, got ", eps);
  norm_like(weight, "weight", x, false);
  norm_like(bias, "bias", x, false);
  if (residual.has_value() && residual->defined()) norm_like(*residual, "residual", x, true);
}

inline void check_norm_backward_inputs(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight,
                                       const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& rstd) {
  check_norm_inputs(x, weight, bias, 0.0, std::nullopt);
  norm_like(grad, "grad", x, true);
  for (const auto& [t, name] : {std::pair<const at::Tensor&, const char*>{mean, "mean"}, {rstd, "rstd"}}) {
    TORCH_CHECK_TYPE(t.defined(), GRT_LNG, name, " must be a torch.Tensor, got None");
    TORCH_CHECK_VALUE(t.device() == x.device() && t.dim() == 1 && t.size(0) == x.size(0), GRT_LNG, name,
                      " must be (N,) = (", x.size(0), ",) on ", x.device(), ", got shape ", t.sizes(), " on ",
                      t.device());
    TORCH_CHECK_TYPE(t.scalar_type() == accumulation_dtype(x.scalar_type()), GRT_LNG, name, " must be ",
                     accumulation_dtype(x.scalar_type()), " for ", x.scalar_type(), " x, got ", t.scalar_type());
  }
}

}  // namespace grt
