// GELU(LayerNorm(x)) (+ residual) over the last dimension: the CPU kernels of
// grt::layer_norm_gelu(_backward), the composite they and the wide-row CUDA path share
// (csrc/norm_composite.h), and the Autograd kernel of both backends.
//
// Forward, per row n of x (N, C), in the accumulation type A (float32; float64 for float64):
//   mean = sum_c x / C,  rstd = 1 / sqrt(sum_c (x - mean)^2 / C + eps)
//   h = (x - mean) * rstd,  a = h * weight + bias,  y = a * Phi(a) (+ residual)
// with Phi the standard normal CDF (the exact, erf GELU of torch.nn.GELU()).  mean and rstd
// are returned and saved for the backward, which with da = grad * (Phi(a) + a * phi(a)) gives
//   grad_weight = sum_n da * h,  grad_bias = sum_n da,  gh = da * weight,
//   grad_x = rstd * (gh - (sum_c gh + h * sum_c gh * h) / C),  grad_residual = grad.
//
// The CPU runs PyTorch's vectorised layer_norm and GELU kernels one after the other (the op
// exists to fuse the two on CUDA, where each kernel launch costs more than its work at radar
// sizes: csrc/cuda/norm.cu).

#include <ATen/ATen.h>
#include <c10/core/impl/LocalDispatchKeySet.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <optional>
#include <tuple>

#include "autograd_common.h"
#include "checks.h"
#include "norm_composite.h"

namespace grt {

namespace {
// x in the accumulation type (half types -> float32), else x itself.
at::Tensor to_acc(const at::Tensor& t) {
  return t.scalar_type() == at::kHalf || t.scalar_type() == at::kBFloat16 ? t.to(at::kFloat) : t;
}
}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_composite(const at::Tensor& x, const at::Tensor& weight,
                                                                         const at::Tensor& bias, double eps,
                                                                         const std::optional<at::Tensor>& residual) {
  const int64_t N = x.size(0), C = x.size(1);
  auto [h, mean, rstd] = at::native_layer_norm(to_acc(x), {C}, to_acc(weight), to_acc(bias), eps);
  at::Tensor y = at::gelu(h);
  if (residual.has_value() && residual->defined()) y.add_(*residual);
  const auto st = accumulation_dtype(x.scalar_type());
  return {y.to(x.scalar_type()), mean.reshape({N}).to(st), rstd.reshape({N}).to(st)};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_backward_composite(
    const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
    const at::Tensor& mean, const at::Tensor& rstd) {
  const int64_t N = x.size(0), C = x.size(1);
  const at::Tensor xa = to_acc(x), wa = to_acc(weight), ba = to_acc(bias);
  const at::Tensor m = mean.reshape({N, 1}), r = rstd.reshape({N, 1});
  const at::Tensor a = at::addcmul(ba, (xa - m) * r, wa);  // a = h * weight + bias
  const at::Tensor da = at::gelu_backward(to_acc(grad), a);
  auto [gx, gw, gb] = at::native_layer_norm_backward(da, xa, {C}, m, r, wa, ba, {true, true, true});
  return {gx.to(x.scalar_type()), gw.to(weight.scalar_type()), gb.to(bias.scalar_type())};
}

namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_cpu(const at::Tensor& x, const at::Tensor& weight,
                                                                   const at::Tensor& bias, double eps,
                                                                   const std::optional<at::Tensor>& residual) {
  check_norm_inputs(x, weight, bias, eps, residual);
  return layer_norm_gelu_composite(x, weight, bias, eps, residual);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> layer_norm_gelu_backward_cpu(const at::Tensor& grad, const at::Tensor& x,
                                                                            const at::Tensor& weight,
                                                                            const at::Tensor& bias,
                                                                            const at::Tensor& mean,
                                                                            const at::Tensor& rstd) {
  check_norm_backward_inputs(grad, x, weight, bias, mean, rstd);
  return layer_norm_gelu_backward_composite(grad, x, weight, bias, mean, rstd);
}

// ---- autograd (every backend) -----------------------------------------------

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;
using Triple = std::tuple<at::Tensor, at::Tensor, at::Tensor>;

const auto& forward_op() {
  static const auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("grt::layer_norm_gelu", "")
          .typed<Triple(const at::Tensor&, const at::Tensor&, const at::Tensor&, double, const std::optional<at::Tensor>&)>();
  return op;
}

const auto& backward_op() {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("grt::layer_norm_gelu_backward", "")
                             .typed<Triple(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                           const at::Tensor&, const at::Tensor&)>();
  return op;
}

class LayerNormGelu : public torch::autograd::Function<LayerNormGelu> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& weight,
                               const at::Tensor& bias, double eps, const std::optional<at::Tensor>& residual) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto [y, mean, rstd] = forward_op().call(x, weight, bias, eps, residual);
    ctx->save_for_backward({x, weight, bias, mean, rstd});
    ctx->saved_data["residual"] = residual.has_value() && residual->defined();
    ctx->mark_non_differentiable({mean, rstd});
    // mean and rstd get no gradient: not materialising theirs saves two (N,) zero fills per call
    ctx->set_materialize_grads(false);
    return {y, mean, rstd};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    if (!grads[0].defined()) return variable_list(5);  // y unused: every gradient is zero
    const variable_list s = ctx->get_saved_variables();
    const at::Tensor& gy = grads[0];
    auto [gx, gw, gb] = backward_op().call(gy, s[0], s[1], s[2], s[3], s[4]);
    return {gx, gw, gb, at::Tensor(), ctx->saved_data["residual"].toBool() ? gy : at::Tensor()};
  }
};

class LayerNormGeluBackward : public torch::autograd::Function<LayerNormGeluBackward> {
 public:
  static variable_list forward(AutogradContext*, const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight,
                               const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& rstd) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto [gx, gw, gb] = backward_op().call(grad, x, weight, bias, mean, rstd);
    return {gx, gw, gb};
  }

  static variable_list backward(AutogradContext*, variable_list) {
    refuse_double_backward("layer_norm_gelu");
    return {};
  }
};

Triple layer_norm_gelu_autograd(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias, double eps,
                                const std::optional<at::Tensor>& residual) {
  TORCH_CHECK_TYPE(x.defined(), GRT_LNG "x must be a torch.Tensor, got None");
  check_norm_devices({{&x, "x"}, {&weight, "weight"}, {&bias, "bias"}});
  const at::Tensor none;
  const at::Tensor& res = residual.has_value() ? *residual : none;
  if (res.defined()) check_norm_devices({{&x, "x"}, {&res, "residual"}});
  if (!records({&x, &weight, &bias, &res})) {
    at::AutoDispatchBelowADInplaceOrView below;
    return forward_op().call(x, weight, bias, eps, residual);
  }
  const variable_list out = LayerNormGelu::apply(x, weight, bias, eps, residual);
  return {out[0], out[1], out[2]};
}

Triple layer_norm_gelu_backward_autograd(const at::Tensor& grad, const at::Tensor& x, const at::Tensor& weight,
                                         const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& rstd) {
  TORCH_CHECK_TYPE(x.defined(), GRT_LNG "x must be a torch.Tensor, got None");
  check_norm_devices({{&x, "x"}, {&grad, "grad"}, {&weight, "weight"}, {&bias, "bias"}, {&mean, "mean"},
                      {&rstd, "rstd"}});
  if (!records({&grad, &x, &weight, &bias})) {
    at::AutoDispatchBelowADInplaceOrView below;
    return backward_op().call(grad, x, weight, bias, mean, rstd);
  }
  const variable_list out = LayerNormGeluBackward::apply(grad, x, weight, bias, mean, rstd);
  return {out[0], out[1], out[2]};
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CPU, m) {
  m.impl("layer_norm_gelu", &grt::layer_norm_gelu_cpu);
  m.impl("layer_norm_gelu_backward", &grt::layer_norm_gelu_backward_cpu);
}

TORCH_LIBRARY_IMPL(grt, Autograd, m) {
  m.impl("layer_norm_gelu", &grt::layer_norm_gelu_autograd);
  m.impl("layer_norm_gelu_backward", &grt::layer_norm_gelu_backward_autograd);
}
