// The one autograd path of gaussian_vector_attention, and its opt-in idx check
// (device independent; lives in csrc/cpu/ only because every backend builds it).
//
// Autograd kernels (the Autograd dispatch key, so eager calls pay no Python
// and torch.compile traces through them):
// * grt::gaussian_vector_attention: checks that the inputs are tensors on one
//   device (the dispatcher picks the kernel by device), runs the forward op,
//   saves q, k, v, pe, idx and, in softmax mode, out and lse; its backward
//   calls grt::gaussian_vector_attention_backward with deterministic =
//   torch.are_deterministic_algorithms_enabled().
// * grt::gaussian_vector_attention_backward: differentiable once only.  Its
//   outputs get a node that raises NotImplementedError when something
//   differentiates through them (a double backward / gradgradcheck), instead
//   of silently treating the gradients as constants.
// Both call their kernel directly, with no autograd node, when nothing is
// recorded (grad mode off, or no input that requires grad).
//
// Autocast kernels of grt::gaussian_vector_attention (so the Python wrapper
// does no autocast work per call): under torch.autocast("cuda") the floating
// inputs are cast to the autocast dtype; under torch.autocast("cpu") too
// (bfloat16 by default), but kept in float64 when all four are float64.
// grt.ops.gaussian_vector_attention applies the same rule for its twin.
//
// grt::gaussian_vector_attention_check_idx(idx, k): -1 <= idx < k.size(0),
// else IndexError (one host sync on CUDA); the Python wrapper calls it for
// CUDA tensors when the user opts in (CPU kernels always check).

#include <ATen/ATen.h>
#include <ATen/autocast_mode.h>
#include <c10/core/impl/LocalDispatchKeySet.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include "autograd_common.h"
#include "checks.h"

#include <string>
#include <tuple>

namespace grt {
namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

const auto& forward_op() {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("grt::gaussian_vector_attention", "")
                             .typed<std::tuple<at::Tensor, at::Tensor>(
                                 const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                 const at::Tensor&, c10::string_view, bool)>();
  return op;
}

const auto& backward_op() {
  static const auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("grt::gaussian_vector_attention_backward", "")
          .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
              const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
              const at::Tensor&, const at::Tensor&, const at::Tensor&, c10::string_view, bool, bool)>();
  return op;
}

class Attention : public torch::autograd::Function<Attention> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                               const at::Tensor& pe, const at::Tensor& idx, c10::string_view mode,
                               bool pe_in_value) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto [out, lse] = forward_op().call(q, k, v, pe, idx, mode, pe_in_value);
    const bool softmax = mode == "softmax";
    ctx->saved_data["flags"] = static_cast<int64_t>(softmax) | (static_cast<int64_t>(pe_in_value) << 1);
    // the Gaussian backward reads neither out nor lse: pass the empty lse for both
    ctx->save_for_backward({q, k, v, pe, idx, softmax ? out : lse, lse});
    ctx->mark_non_differentiable({lse});
    // lse gets no gradient: not materialising one saves an (N, C) zero fill per call
    ctx->set_materialize_grads(false);
    return {out, lse};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    if (!grads[0].defined()) return variable_list(7);  // out unused: every gradient is zero
    const variable_list s = ctx->get_saved_variables();
    const int64_t flags = ctx->saved_data["flags"].toInt();
    auto [gq, gk, gv, gpe] = backward_op().call(grads[0], s[0], s[1], s[2], s[3], s[4], s[5], s[6],
                                                (flags & 1) ? "softmax" : "gaussian", (flags & 2) != 0,
                                                at::globalContext().deterministicAlgorithms());
    return {gq, gk, gv, gpe, at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

class AttentionBackward : public torch::autograd::Function<AttentionBackward> {
 public:
  static variable_list forward(AutogradContext*, const at::Tensor& grad_out, const at::Tensor& q,
                               const at::Tensor& k, const at::Tensor& v, const at::Tensor& pe, const at::Tensor& idx,
                               const at::Tensor& out, const at::Tensor& lse, c10::string_view mode, bool pe_in_value,
                               bool deterministic) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto [gq, gk, gv, gpe] =
        backward_op().call(grad_out, q, k, v, pe, idx, out, lse, mode, pe_in_value, deterministic);
    return {gq, gk, gv, gpe};
  }

  static variable_list backward(AutogradContext*, variable_list) {
    refuse_double_backward("gaussian_vector_attention");
    return {};
  }
};

std::tuple<at::Tensor, at::Tensor> attention_autograd(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                      const at::Tensor& pe, const at::Tensor& idx,
                                                      c10::string_view mode, bool pe_in_value) {
  check_attention_devices(q, k, v, pe, idx);
  if (!records({&q, &k, &v, &pe})) {
    at::AutoDispatchBelowADInplaceOrView below;
    return forward_op().call(q, k, v, pe, idx, mode, pe_in_value);
  }
  const variable_list r = Attention::apply(q, k, v, pe, idx, mode, pe_in_value);
  return {r[0], r[1]};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> attention_backward_autograd(
    const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pe,
    const at::Tensor& idx, const at::Tensor& out, const at::Tensor& lse, c10::string_view mode, bool pe_in_value,
    bool deterministic) {
  check_attention_devices(q, k, v, pe, idx);
  check_attention_backward_devices(grad_out, q, out, lse);
  if (!records({&grad_out, &q, &k, &v, &pe, &out, &lse})) {
    at::AutoDispatchBelowADInplaceOrView below;
    return backward_op().call(grad_out, q, k, v, pe, idx, out, lse, mode, pe_in_value, deterministic);
  }
  const variable_list r =
      AttentionBackward::apply(grad_out, q, k, v, pe, idx, out, lse, mode, pe_in_value, deterministic);
  return {r[0], r[1], r[2], r[3]};
}

// Autocast kernel for device type D (AutocastCUDA / AutocastCPU).
template <c10::DeviceType D, c10::DispatchKey AUTOCAST>
std::tuple<at::Tensor, at::Tensor> attention_autocast(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                      const at::Tensor& pe, const at::Tensor& idx,
                                                      c10::string_view mode, bool pe_in_value) {
  const c10::impl::ExcludeDispatchKeyGuard no_autocast(AUTOCAST);
  at::ScalarType dt = at::kFloat;
  if (D == c10::DeviceType::CUDA) {
    dt = at::autocast::get_autocast_dtype(D);
  } else {
    bool all_double = true;
    for (const at::Tensor* t : {&q, &k, &v, &pe}) all_double &= t->defined() && t->scalar_type() == at::kDouble;
    dt = all_double ? at::kDouble : at::autocast::get_autocast_dtype(D);
  }
  const auto cast = [dt](const at::Tensor& t) { return t.defined() && t.is_floating_point() ? t.to(dt) : t; };
  return forward_op().call(cast(q), cast(k), cast(v), cast(pe), idx, mode, pe_in_value);
}

void check_idx(const at::Tensor& idx, const at::Tensor& k) {
  check_defined_same_device({{"idx", &idx}, {"k", &k}});
  TORCH_CHECK_TYPE(idx.scalar_type() == at::kLong, GRT_ATTN "idx must be int64, got ", idx.scalar_type());
  TORCH_CHECK_VALUE(k.dim() == 2, GRT_ATTN "k must be (M, C), got shape ", k.sizes());
  check_attention_idx(idx, k.size(0));
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_FRAGMENT(grt, m) {
  // -1 <= idx < M = k.size(0), else IndexError (a host sync for device tensors).
  m.def("gaussian_vector_attention_check_idx(Tensor idx, Tensor k) -> ()");
}

TORCH_LIBRARY_IMPL(grt, CompositeExplicitAutograd, m) {
  m.impl("gaussian_vector_attention_check_idx", &grt::check_idx);
}

TORCH_LIBRARY_IMPL(grt, Autograd, m) {
  m.impl("gaussian_vector_attention", &grt::attention_autograd);
  m.impl("gaussian_vector_attention_backward", &grt::attention_backward_autograd);
}

TORCH_LIBRARY_IMPL(grt, AutocastCUDA, m) {
  m.impl("gaussian_vector_attention",
         &grt::attention_autocast<c10::DeviceType::CUDA, c10::DispatchKey::AutocastCUDA>);
}

TORCH_LIBRARY_IMPL(grt, AutocastCPU, m) {
  m.impl("gaussian_vector_attention", &grt::attention_autocast<c10::DeviceType::CPU, c10::DispatchKey::AutocastCPU>);
}
