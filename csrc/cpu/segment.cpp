// Softmax over all entries of each cloud, per channel: CPU kernels of
// grt::segment_softmax(_backward), and the Autograd kernel of both backends.
//
// Layout: scores (N, K, C) (a 2-D (N, C) input is K = 1), rows of cloud b are
// [offset[b-1], offset[b]); an "entry" is one (row, k) pair, so cloud b owns
// the entries [start * K, end * K) of the (N * K, C) matrix.  Masked entries
// (mask False) take no part and get weight 0.
//
// Forward, per (cloud, channel), exactly the formula of the pure-PyTorch twin
// (src/grt/ops/_ref_segment.py):
//   m = max(lowest finite value, max of the valid entries)
//   S = max(tiny, sum of exp(x - m) over the valid entries)
//   w = exp(x - m) / S                (plain softmax: sums to 1)
//   w = exp(x - m) * (n / S)          (mean_one: n = the cloud's valid entries, averages 1)
// An all-masked cloud gets all-zero weights.  Backward, with g = dL/dw:
//   dL/dx = w * (g - t),  t = sum of g * w over the cloud's valid entries / (mean_one ? n : 1)
// (0 for masked entries and for an all-masked cloud).
//
// CPU (csrc/cpu/segment_kernels.inc, one copy per instruction set as for the
// attention, csrc/cpu/cpu_isa.h): at::parallel_for over (cloud, 16-channel
// chunk) tasks; three passes over the cloud's entries (max; the exps, written
// to the output, and their sum; the scaling), the channel loop innermost and
// contiguous so the compiler vectorises it (gexp_nonpos, attention_math.h, is
// the branch-free host exp; one per entry).  No atomics: bitwise
// repeatable.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/core/impl/LocalDispatchKeySet.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <optional>

// Lets GCC if-convert the float max/select of the channel loops (and so vectorise them); this
// file raises no FP exceptions.  Before attention_math.h, so that gexp gets the option too.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math")
#endif

#include "attention_math.h"
#include "autograd_common.h"
#include "checks.h"
#include "cpu/cpu_isa.h"

namespace grt {
namespace {

#define GRT_ISA_KERNELS "cpu/segment_kernels.inc"
#include "cpu/isa_copies.inc"

template <typename scalar_t, typename acc_t>
void forward_cpu(const scalar_t* x, const bool* mask, const int64_t* off, acc_t* w, int64_t B, int64_t N, int64_t K,
                 int64_t C, bool mean_one) {
  GRT_CALL_ISA_COPY(forward, x, mask, off, w, B, N, K, C, mean_one);
}

template <typename acc_t>
void backward_cpu(const acc_t* g, const acc_t* w, const bool* mask, const int64_t* off, acc_t* gx, int64_t B,
                  int64_t N, int64_t K, int64_t C, bool mean_one) {
  GRT_CALL_ISA_COPY(backward, g, w, mask, off, gx, B, N, K, C, mean_one);
}

// (N, K, C) geometry of scores of rank 2 or 3.
void geometry(const at::Tensor& t, int64_t& N, int64_t& K, int64_t& C) {
  N = t.size(0);
  K = t.dim() == 3 ? t.size(1) : 1;
  C = t.size(-1);
}

at::Tensor segment_softmax_cpu(const at::Tensor& scores, const at::Tensor& offset, const std::optional<at::Tensor>& mask,
                               bool mean_one) {
  check_segment_inputs(scores, offset, mask);
  int64_t N, K, C;
  geometry(scores, N, K, C);
  const at::Tensor x = scores.contiguous();
  at::Tensor w = at::empty(scores.sizes(), scores.options().dtype(accumulation_dtype(scores.scalar_type())));
  if (w.numel() == 0) return w;
  const at::Tensor off = host_offsets(offset);
  at::Tensor keep;
  const bool* mp = segment_mask_data(mask, keep);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "grt_segment_softmax_cpu", [&] {
    using acc_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;
    forward_cpu<scalar_t, acc_t>(x.data_ptr<scalar_t>(), mp, off.data_ptr<int64_t>(), w.data_ptr<acc_t>(),
                                 off.numel(), N, K, C, mean_one);
  });
  return w;
}

at::Tensor segment_softmax_backward_cpu(const at::Tensor& grad, const at::Tensor& weights, const at::Tensor& offset,
                                        const std::optional<at::Tensor>& mask, bool mean_one) {
  check_segment_backward_inputs(grad, weights, offset, mask);
  int64_t N, K, C;
  geometry(weights, N, K, C);
  const at::Tensor g = grad.contiguous(), w = weights.contiguous();
  at::Tensor gx = at::empty(weights.sizes(), weights.options());
  if (gx.numel() == 0) return gx;
  const at::Tensor off = host_offsets(offset);
  at::Tensor keep;
  const bool* mp = segment_mask_data(mask, keep);
  AT_DISPATCH_FLOATING_TYPES(w.scalar_type(), "grt_segment_softmax_backward_cpu", [&] {
    backward_cpu<scalar_t>(g.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(), mp, off.data_ptr<int64_t>(),
                           gx.data_ptr<scalar_t>(), off.numel(), N, K, C, mean_one);
  });
  return gx;
}

// ---- autograd (every backend) -----------------------------------------------

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

const auto& forward_op() {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("grt::segment_softmax", "")
                             .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const std::optional<at::Tensor>&,
                                               bool)>();
  return op;
}

const auto& backward_op() {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("grt::segment_softmax_backward", "")
                             .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                               const std::optional<at::Tensor>&, bool)>();
  return op;
}

class SegmentSoftmax : public torch::autograd::Function<SegmentSoftmax> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& scores, const at::Tensor& offset,
                               const std::optional<at::Tensor>& mask, bool mean_one) {
    at::AutoDispatchBelowADInplaceOrView below;
    at::Tensor w = forward_op().call(scores, offset, mask, mean_one);
    ctx->saved_data["mean_one"] = mean_one;
    ctx->saved_data["dtype"] = scores.scalar_type();
    ctx->save_for_backward({w, offset, mask.has_value() ? *mask : at::Tensor()});
    return {w};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list s = ctx->get_saved_variables();
    const std::optional<at::Tensor> mask = s[2].defined() ? std::optional<at::Tensor>(s[2]) : std::nullopt;
    const at::ScalarType dtype = ctx->saved_data["dtype"].toScalarType();
    at::Tensor g = backward_op().call(grads[0].to(s[0].scalar_type()), s[0], s[1], mask,
                                      ctx->saved_data["mean_one"].toBool());
    return {g.to(dtype), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

class SegmentSoftmaxBackward : public torch::autograd::Function<SegmentSoftmaxBackward> {
 public:
  static variable_list forward(AutogradContext*, const at::Tensor& grad, const at::Tensor& weights,
                               const at::Tensor& offset, const std::optional<at::Tensor>& mask, bool mean_one) {
    at::AutoDispatchBelowADInplaceOrView below;
    return {backward_op().call(grad, weights, offset, mask, mean_one)};
  }

  static variable_list backward(AutogradContext*, variable_list) {
    refuse_double_backward("segment_softmax");
    return {};
  }
};

at::Tensor segment_softmax_autograd(const at::Tensor& scores, const at::Tensor& offset,
                                    const std::optional<at::Tensor>& mask, bool mean_one) {
  check_segment_devices(scores, offset, mask);
  if (!records({&scores})) {
    at::AutoDispatchBelowADInplaceOrView below;
    return forward_op().call(scores, offset, mask, mean_one);
  }
  return SegmentSoftmax::apply(scores, offset, mask, mean_one)[0];
}

at::Tensor segment_softmax_backward_autograd(const at::Tensor& grad, const at::Tensor& weights,
                                             const at::Tensor& offset, const std::optional<at::Tensor>& mask,
                                             bool mean_one) {
  check_segment_devices(weights, offset, mask);
  TORCH_CHECK_TYPE(grad.defined(), GRT_SEGSM "grad must be a torch.Tensor, got None");
  if (!records({&grad, &weights})) {
    at::AutoDispatchBelowADInplaceOrView below;
    return backward_op().call(grad, weights, offset, mask, mean_one);
  }
  return SegmentSoftmaxBackward::apply(grad, weights, offset, mask, mean_one)[0];
}

}  // namespace
}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CPU, m) {
  m.impl("segment_softmax", &grt::segment_softmax_cpu);
  m.impl("segment_softmax_backward", &grt::segment_softmax_backward_cpu);
}

TORCH_LIBRARY_IMPL(grt, Autograd, m) {
  m.impl("segment_softmax", &grt::segment_softmax_autograd);
  m.impl("segment_softmax_backward", &grt::segment_softmax_backward_autograd);
}
