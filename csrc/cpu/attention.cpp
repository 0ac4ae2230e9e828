// CPU kernels of the fused Gaussian / softmax vector attention (formula and
// per-pair math: csrc/attention_math.h; op semantics: docs/ops.md).
//
// Forward: at::parallel_for over query rows; per row a C-long accumulator and
// an inner loop over the channels (contiguous, vectorisable).  It also flags
// idx entries outside [-1, M) on the way (no extra pass) and then raises an
// IndexError: CPU indices are always checked.
// Backward, without atomics and bit-identical run to run: one pass over
// query rows gives grad_q[n], grad_pe[n, j] and scatters grad_k/grad_v into
// per-chunk buffers summed in a fixed order (see backward_impl); for very
// large M a second pass over key rows through a reverse-neighbour CSR
// (key m -> the (n, j) that reference it, in increasing n*K+j) recomputes
// the pairs' grads instead.
// q, k, v rows may be strided (attention_rows in checks.h): read in place.
// dtypes: float32 and float64, and float16 / bfloat16 storage computed in
// float32 (acc_t) and rounded once per output element (up / down below).
// Neither a nor k[idx]/v[idx] is ever stored as an (N, K, C) tensor.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "checks.h"

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <string>
#include <limits>
#include <type_traits>
#include <vector>

// Lets GCC if-convert the float min/max/select in the channel loops (and so
// vectorise them); no effect on results, this file raises no FP exceptions.
// Before attention_math.h, so that its functions get the option too.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math")
#endif

#include "attention_math.h"

#include "cpu/cpu_isa.h"

namespace grt {
namespace {

// The type values are computed and summed in: float for float16 / bfloat16 storage.
template <typename T>
struct Acc {
  using type = T;
};
template <>
struct Acc<c10::Half> {
  using type = float;
};
template <>
struct Acc<c10::BFloat16> {
  using type = float;
};
template <typename T>
using acc_t = typename Acc<T>::type;

// A stored value in the compute type (up) and a computed value rounded to storage (down); for
// bfloat16 on the raw bits (round to nearest even, NaN kept), which the compiler vectorises.
template <typename T>
inline acc_t<T> up(T x) {
  return static_cast<acc_t<T>>(x);
}
inline float up(c10::BFloat16 x) {
  const uint32_t u = static_cast<uint32_t>(x.x) << 16;
  float f;
  std::memcpy(&f, &u, sizeof f);
  return f;
}
template <typename T>
inline T down(acc_t<T> a) {
  return static_cast<T>(a);
}
template <>
inline c10::BFloat16 down<c10::BFloat16>(float a) {
  uint32_t u;
  std::memcpy(&u, &a, sizeof u);
  const uint32_t rounded = (u + 0x7FFFu + ((u >> 16) & 1u)) >> 16;
  return c10::BFloat16(static_cast<uint16_t>(a != a ? 0x7FC0u : rounded), c10::BFloat16::from_bits());
}

// Elements between consecutive rows of q, k and v (strided rows: docs/ops.md).
struct RowStrides {
  int64_t q, k, v;
};

RowStrides row_strides(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v) {
  return {attention_row_stride(q), attention_row_stride(k), attention_row_stride(v)};
}

// ----------------------------------------------------------------- kernels, one copy per instruction set

// GRT_ATTENTION_CPU_SCRATCH: see backward_impl in attention_kernels.inc.
int64_t max_scratch() {
  const char* env = std::getenv("GRT_ATTENTION_CPU_SCRATCH");
  return env ? std::atoll(env) : (int64_t(256) << 20);
}

#define GRT_ISA_KERNELS "cpu/attention_kernels.inc"
#include "cpu/isa_copies.inc"

template <typename T>
bool forward_kernel(bool softmax, bool piv, const T* q, const T* k, const T* v, const T* pe, const int64_t* idx,
                    T* out, acc_t<T>* lse, int64_t N, int64_t M, int64_t K, int64_t C, const RowStrides& ld) {
  GRT_CALL_ISA_COPY(forward<T>, softmax, piv, q, k, v, pe, idx, out, lse, N, M, K, C, ld);
}

template <typename T>
void backward_kernel(bool softmax, bool piv, const T* go, const T* q, const T* k, const T* v, const T* pe,
                     const int64_t* idx, const T* out, const acc_t<T>* lse, T* gq, T* gk, T* gv, T* gpe, int64_t N,
                     int64_t M, int64_t K, int64_t C, const RowStrides& ld) {
  GRT_CALL_ISA_COPY(backward<T>, softmax, piv, go, q, k, v, pe, idx, out, lse, gq, gk, gv, gpe, N, M, K, C, ld);
}

// ----------------------------------------------------------------- op entry points

void check_cpu_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pe,
                      const at::Tensor& idx, c10::string_view mode) {
  check_attention_inputs(q, k, v, pe, idx, mode);
  check_attention_dtype(q, {at::kFloat, at::kDouble, at::kHalf, at::kBFloat16});
}

std::tuple<at::Tensor, at::Tensor> gva_forward_cpu(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
                                                   const at::Tensor& pe_, const at::Tensor& idx_,
                                                   c10::string_view mode, bool pe_in_value) {
  check_cpu_inputs(q_, k_, v_, pe_, idx_, mode);
  const bool softmax = mode == "softmax";
  auto q = attention_rows(q_), k = attention_rows(k_), v = attention_rows(v_), pe = pe_.contiguous(),
       idx = idx_.contiguous();
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0), K = idx.size(1);
  const RowStrides ld = row_strides(q, k, v);
  auto out = at::empty({N, C}, q.options());
  const auto lse_options = q.options().dtype(accumulation_dtype(q.scalar_type()));
  auto lse = softmax ? at::empty({N, C}, lse_options) : at::empty({0}, lse_options);
  if (N == 0 || C == 0) {
    check_attention_idx(idx, M);
    return {out, lse};
  }
  bool bad_index = false;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, q.scalar_type(), "gva_forward_cpu", [&] {
    const auto* qp = q.data_ptr<scalar_t>();
    const auto* kp = k.data_ptr<scalar_t>();
    const auto* vp = v.data_ptr<scalar_t>();
    const auto* pp = pe.data_ptr<scalar_t>();
    const auto* ip = idx.data_ptr<int64_t>();
    auto* op = out.data_ptr<scalar_t>();
    auto* lp = softmax ? lse.data_ptr<acc_t<scalar_t>>() : nullptr;
    bad_index = forward_kernel<scalar_t>(softmax, pe_in_value, qp, kp, vp, pp, ip, op, lp, N, M, K, C, ld);
  });
  if (bad_index) check_attention_idx(idx, M);  // raises, naming the range found
  return {out, lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> gva_backward_cpu(
    const at::Tensor& go_, const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& pe_,
    const at::Tensor& idx_, const at::Tensor& out_, const at::Tensor& lse_, c10::string_view mode, bool pe_in_value,
    bool /*deterministic: the CPU backward always is*/) {
  // idx values were checked by the forward; here entries outside [0, M) are skipped.
  check_cpu_inputs(q_, k_, v_, pe_, idx_, mode);
  const bool softmax = mode == "softmax";
  check_attention_backward_inputs(go_, q_, out_, lse_, softmax);
  auto go = go_.contiguous(), q = attention_rows(q_), k = attention_rows(k_), v = attention_rows(v_),
       pe = pe_.contiguous(), idx = idx_.contiguous();
  at::Tensor out = softmax ? out_.contiguous() : out_, lse = softmax ? lse_.contiguous() : lse_;
  const int64_t N = q.size(0), C = q.size(1), M = k.size(0), K = idx.size(1);
  const RowStrides ld = row_strides(q, k, v);
  auto gq = at::empty({N, C}, q.options()), gpe = at::empty_like(pe);
  auto gk = at::zeros({M, C}, k.options()), gv = at::zeros({M, C}, v.options());
  if (N == 0 || C == 0) {
    gq.zero_();
    gpe.zero_();
    return {gq, gk, gv, gpe};
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, q.scalar_type(), "gva_backward_cpu", [&] {
    const auto* gop = go.data_ptr<scalar_t>();
    const auto* qp = q.data_ptr<scalar_t>();
    const auto* kp = k.data_ptr<scalar_t>();
    const auto* vp = v.data_ptr<scalar_t>();
    const auto* pp = pe.data_ptr<scalar_t>();
    const auto* ip = idx.data_ptr<int64_t>();
    const scalar_t* op = softmax ? out.data_ptr<scalar_t>() : nullptr;
    const acc_t<scalar_t>* lp = softmax ? lse.data_ptr<acc_t<scalar_t>>() : nullptr;
    auto* gqp = gq.data_ptr<scalar_t>();
    auto* gkp = gk.data_ptr<scalar_t>();
    auto* gvp = gv.data_ptr<scalar_t>();
    auto* gpp = gpe.data_ptr<scalar_t>();
    backward_kernel<scalar_t>(softmax, pe_in_value, gop, qp, kp, vp, pp, ip, op, lp, gqp, gkp, gvp, gpp, N, M, K, C,
                              ld);
  });
  return {gq, gk, gv, gpe};
}

}  // namespace

// The instruction set the CPU attention kernels use now (op grt::cpu_isa).
std::string cpu_attention_isa() { return isa_name(current_isa()); }

}  // namespace grt

TORCH_LIBRARY_IMPL(grt, CPU, m) {
  m.impl("gaussian_vector_attention", &grt::gva_forward_cpu);
  m.impl("gaussian_vector_attention_backward", &grt::gva_backward_cpu);
}
