// GELU(LayerNorm(x)) (+ residual) and its backward from PyTorch's own kernels, one after the
// other: the CPU kernels of grt::layer_norm_gelu(_backward) (csrc/cpu/norm.cpp) and the CUDA
// path for rows wider than the fused kernels take (csrc/cuda/norm.cu).  Inputs are checked by
// the caller (check_norm_inputs); half types compute in float32, as the fused kernels do.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <tuple>

namespace grt {

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_composite(const at::Tensor& x, const at::Tensor& weight,
                                                                         const at::Tensor& bias, double eps,
                                                                         const std::optional<at::Tensor>& residual);

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_backward_composite(
    const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
    const at::Tensor& mean, const at::Tensor& rstd);

}  // namespace grt
