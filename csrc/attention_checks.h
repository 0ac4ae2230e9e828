// Input checks of gaussian_vector_attention(_backward) shared by the CPU and
// CUDA entry points (each backend adds the dtypes it supports).  The Python
// wrapper (src/grt/ops/attention.py) validates first with messages that name
// the argument; these guard direct calls of torch.ops.grt.*.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cstdint>
#include <string>

namespace grt {

inline void check_attention_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                   const at::Tensor& pe, const at::Tensor& idx, c10::string_view mode) {
  TORCH_CHECK(mode == "gaussian" || mode == "softmax",
              "gaussian_vector_attention: mode must be 'gaussian' or 'softmax', got '", std::string(mode), "'");
  TORCH_CHECK(q.dim() == 2, "gaussian_vector_attention: q must be (N, C)");
  TORCH_CHECK(k.dim() == 2 && k.size(1) == q.size(1), "gaussian_vector_attention: k must be (M, C)");
  TORCH_CHECK(v.sizes() == k.sizes(), "gaussian_vector_attention: v must have the shape of k");
  TORCH_CHECK(idx.dim() == 2 && idx.size(0) == q.size(0), "gaussian_vector_attention: idx must be (N, K)");
  TORCH_CHECK(pe.dim() == 3 && pe.size(0) == q.size(0) && pe.size(1) == idx.size(1) && pe.size(2) == q.size(1),
              "gaussian_vector_attention: pe must be (N, K, C)");
  TORCH_CHECK(idx.scalar_type() == at::kLong, "gaussian_vector_attention: idx must be int64");
  TORCH_CHECK(k.scalar_type() == q.scalar_type() && v.scalar_type() == q.scalar_type() &&
                  pe.scalar_type() == q.scalar_type(),
              "gaussian_vector_attention: q, k, v, pe must share one dtype");
  for (const at::Tensor* t : {&k, &v, &pe, &idx})
    TORCH_CHECK(t->device() == q.device(), "gaussian_vector_attention: all tensors must be on ", q.device());
  TORCH_CHECK(q.size(1) <= INT32_MAX && idx.size(1) <= INT32_MAX, "gaussian_vector_attention: C or K too large");
}

}  // namespace grt
