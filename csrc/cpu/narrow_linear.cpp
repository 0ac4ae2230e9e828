// grt::narrow_linear(_backward): y = x @ weight.t() + bias for a layer with few input features
// (D <= 8: the 2-3 coordinates of relative positions), on the CPU.  The Python side
// (src/grt/ops/narrow.py) registers the autograd formula and the fake kernels; grt.nn.NarrowLinear
// calls it (op semantics: docs/ops.md, section 8).
//
// Why: PyTorch's addmm runs the (M, D) x (D, C) product with M ~ 10^5 and D = 2 as a GEMM of
// inner size 2 after copying the bias into every row, and its weight gradient as a (D, M) x (M, C)
// product followed by a separate sum for the bias: a fraction of the memory bandwidth (on a 2-core
// AMD EPYC 5-7 ms forward and 10-13 ms backward for 43 MB outputs).  Here the forward writes each
// output row once, and the backward reads grad once for the weight's and the bias's gradients.
//
// Arithmetic: forward y[r, c] = ((bias[c] + x[r, 0] w[c, 0]) + x[r, 1] w[c, 1]) + ... in x's dtype;
// backward sums over rows in blocks of 128 rows in x's dtype, the blocks added into float64 per
// thread chunk, the chunks in order: bit-identical run to run for a fixed torch.get_num_threads(),
// and in every instruction-set copy.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <tuple>
#include <vector>

#include "checks.h"
#include "cpu/cpu_isa.h"

namespace grt {
namespace {

#define GRT_ISA_KERNELS "cpu/narrow_linear_kernels.inc"
#include "cpu/isa_copies.inc"

#define GRT_NL "narrow_linear: "

void check_linear_inputs(const at::Tensor& x, const at::Tensor& weight, const std::optional<at::Tensor>& bias) {
  TORCH_CHECK_VALUE(x.dim() == 2, GRT_NL "x must be (M, D), got shape ", x.sizes());
  TORCH_CHECK_VALUE(weight.dim() == 2 && weight.size(1) == x.size(1), GRT_NL "weight must be (C, ", x.size(1),
                    ") for x of shape ", x.sizes(), ", got shape ", weight.sizes());
  TORCH_CHECK_TYPE(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble,
                   GRT_NL "x must be float32 or float64, got ", x.scalar_type());
  TORCH_CHECK_TYPE(weight.scalar_type() == x.scalar_type(), GRT_NL "weight must have x's dtype (", x.scalar_type(),
                   "), got ", weight.scalar_type());
  check_device_type(x, at::kCPU, GRT_NL "x");
  check_device_type(weight, at::kCPU, GRT_NL "weight");
  if (bias.has_value() && bias->defined()) {
    TORCH_CHECK_VALUE(bias->dim() == 1 && bias->size(0) == weight.size(0), GRT_NL "bias must be (",
                      weight.size(0), ",), got shape ", bias->sizes());
    TORCH_CHECK_TYPE(bias->scalar_type() == x.scalar_type(), GRT_NL "bias must have x's dtype (", x.scalar_type(),
                     "), got ", bias->scalar_type());
    check_device_type(*bias, at::kCPU, GRT_NL "bias");
  }
}

at::Tensor narrow_linear_cpu(const at::Tensor& x_, const at::Tensor& weight_, const std::optional<at::Tensor>& bias_) {
  check_linear_inputs(x_, weight_, bias_);
  const at::Tensor x = x_.contiguous(), wt = weight_.t().contiguous();
  const bool has_bias = bias_.has_value() && bias_->defined();
  const at::Tensor bias = has_bias ? bias_->contiguous() : at::Tensor();
  const int64_t M = x.size(0), D = x.size(1), C = weight_.size(0);
  at::Tensor y = at::empty({M, C}, x.options());
  if (M == 0 || C == 0) return y;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "narrow_linear", [&] {
    const scalar_t* b = has_bias ? bias.data_ptr<scalar_t>() : nullptr;
    GRT_CALL_ISA_COPY(linear_forward<scalar_t>, x.data_ptr<scalar_t>(), wt.data_ptr<scalar_t>(), b,
                      y.data_ptr<scalar_t>(), M, D, C);
  });
  return y;
}

// -> (grad_x (M, D), or (0, D) unless input_grad; grad_weight (C, D); grad_bias (C,), or (0,) unless bias)
std::tuple<at::Tensor, at::Tensor, at::Tensor> narrow_linear_backward_cpu(const at::Tensor& grad_,
                                                                          const at::Tensor& x_,
                                                                          const at::Tensor& weight_, bool bias,
                                                                          bool input_grad) {
  check_linear_inputs(x_, weight_, std::nullopt);
  TORCH_CHECK_VALUE(grad_.dim() == 2 && grad_.size(0) == x_.size(0) && grad_.size(1) == weight_.size(0),
                    GRT_NL "grad must be (", x_.size(0), ", ", weight_.size(0), "), got shape ", grad_.sizes());
  TORCH_CHECK_TYPE(grad_.scalar_type() == x_.scalar_type(), GRT_NL "grad must have x's dtype (", x_.scalar_type(),
                   "), got ", grad_.scalar_type());
  check_device_type(grad_, at::kCPU, GRT_NL "grad");
  const at::Tensor g = grad_.contiguous(), x = x_.contiguous(), w = weight_.contiguous();
  const int64_t M = x.size(0), D = x.size(1), C = w.size(0);
  at::Tensor gx = at::empty({input_grad ? M : 0, D}, x.options());
  at::Tensor gw = at::empty({C, D}, x.options());
  at::Tensor gb = at::empty({bias ? C : 0}, x.options());
  if (C == 0 || M == 0) {  // empty sums
    gx.zero_();
    gw.zero_();
    gb.zero_();
    return {gx, gw, gb};
  }
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "narrow_linear_backward", [&] {
    GRT_CALL_ISA_COPY(linear_backward<scalar_t>, g.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(),
                      w.data_ptr<scalar_t>(), gw.data_ptr<scalar_t>(), bias ? gb.data_ptr<scalar_t>() : nullptr,
                      input_grad ? gx.data_ptr<scalar_t>() : nullptr, M, D, C);
  });
  return {gx, gw, gb};
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CPU, m) {
  m.impl("narrow_linear", &grt::narrow_linear_cpu);
  m.impl("narrow_linear_backward", &grt::narrow_linear_backward_cpu);
}
