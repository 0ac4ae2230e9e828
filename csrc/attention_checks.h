// The boundary of gaussian_vector_attention(_backward): every input check,
// shared by the CPU and CUDA kernels and the Autograd kernel (the Python
// wrapper src/grt/ops/attention.py checks nothing of its own).  Each message
// names the public argument (q, k, v, pe, idx, mode, grad_out, out, lse) and
// the expected shape; TypeError for a missing tensor or a wrong dtype,
// ValueError for a wrong mode, shape or device, IndexError for idx values.
// Validation policy: docs/ops.md.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cstdint>
#include <initializer_list>
#include <sstream>
#include <string>
#include <utility>

namespace grt {

#define GRT_ATTN "gaussian_vector_attention: "

using NamedTensor = std::pair<const char*, const at::Tensor*>;

// dtype of lse, the kernels' accumulation type: float64 for float64 inputs, else float32.
inline at::ScalarType attention_lse_dtype(at::ScalarType st) { return st == at::kDouble ? at::kDouble : at::kFloat; }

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
// forward's out (N, C) like q and lse (N, C) in attention_lse_dtype.
inline void check_attention_backward_inputs(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& out,
                                            const at::Tensor& lse, bool softmax) {
  check_attention_backward_devices(grad_out, q, out, lse);
  TORCH_CHECK_VALUE(grad_out.sizes() == q.sizes(), GRT_ATTN "grad_out must be (N, C) = ", q.sizes(), ", got ",
                    grad_out.sizes());
  TORCH_CHECK_TYPE(grad_out.scalar_type() == q.scalar_type(), GRT_ATTN "grad_out has dtype ",
                   grad_out.scalar_type(), " but q has ", q.scalar_type());
  if (!softmax) return;
  const at::ScalarType lse_dtype = attention_lse_dtype(q.scalar_type());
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

}  // namespace grt
