// Every schema of the grt operator library, in one place.
//
// Kernels are registered per backend in csrc/cpu/<op>.cpp
// (TORCH_LIBRARY_IMPL(grt, CPU, m)) and csrc/cuda/<op>.cu
// (TORCH_LIBRARY_IMPL(grt, CUDA, m)), their Autograd kernels in C++ too
// (csrc/cpu/attention_autograd.cpp, csrc/cpu/segment.cpp, csrc/cpu/norm.cpp); the fake kernels
// that torch.compile traces with live in src/grt/ops/<op>.py.  Call through
// torch.ops.grt.<name> (or grt.ops).
//
// Conventions (docs/ops.md): packed clouds, `offset` = (B,) int32/int64
// cumulative END index of each cloud, no leading zero, offset[-1] == N.
// Input validation: csrc/checks.h.  The module grt._C also holds the switch
// of the device value checks (set_check_device_values / check_device_values).

#include <Python.h>
#include <torch/library.h>

#include <atomic>
#include <cstdlib>
#include <cstring>

#include <string>

#include "checks.h"

namespace grt {
std::string cpu_attention_isa();  // csrc/cpu/attention.cpp
}  // namespace grt

TORCH_LIBRARY(grt, m) {
  // The x86-64 instruction set of the CPU attention kernels now in use: "avx512", "avx2" or "default"
  // (the widest the CPU has, lowered by the environment variable GRT_CPU_ISA).
  m.def("cpu_isa() -> str", &grt::cpu_attention_isa);

  // Farthest point sampling.
  //   points (N, D) float, offset (B,), new_offset (B,) same dtype as offset,
  //   num_samples = new_offset[-1] (an argument so no kernel reads it back).
  //   -> idx (num_samples,) int64, global rows of `points`.
  m.def("fps(Tensor points, Tensor offset, Tensor new_offset, SymInt num_samples) -> Tensor");

  // k nearest neighbours within each cloud.
  //   query (M, D), query_offset (B,), ref (N, D), ref_offset (B,), k >= 1
  //   -> idx (M, k) int64 (global rows of `ref`, -1 padding),
  //      dist2 (M, k) squared distance, dtype of query (+inf padding),
  //      ascending, ties to the lower index.
  m.def("knn(Tensor query, Tensor query_offset, Tensor ref, Tensor ref_offset, int k) -> (Tensor, Tensor)");

  // Fused Gaussian / softmax vector attention (docs/ops.md).
  //   q (N, C), k (M, C), v (M, C), pe (N, K, C), idx (N, K) int64 (-1 = none)
  //   mode: "gaussian" | "softmax"
  //   -> (out (N, C), lse): lse = per-(n, c) log-sum-exp of z over the valid
  //      neighbours (softmax; (N, C), float32, float64 for float64 inputs) or
  //      an empty (0,) tensor (gaussian); saved for the backward.
  m.def(
      "gaussian_vector_attention(Tensor q, Tensor k, Tensor v, Tensor pe, Tensor idx, str mode, "
      "bool pe_in_value) -> (Tensor, Tensor)");
  //   out, lse: the forward's outputs (read in softmax mode only)
  //   -> (grad_q (N, C), grad_k (M, C), grad_v (M, C), grad_pe (N, K, C))
  m.def(
      "gaussian_vector_attention_backward(Tensor grad_out, Tensor q, Tensor k, Tensor v, Tensor pe, "
      "Tensor idx, Tensor out, Tensor lse, str mode, bool pe_in_value, bool deterministic) "
      "-> (Tensor, Tensor, Tensor, Tensor)");

  // Softmax over all entries of each cloud, per channel (docs/ops.md).
  //   scores (N, C) or (N, K, C) floating, offset (B,) of the N rows,
  //   mask (N, K) bool or None (3-D scores; False entries take no part, weight 0),
  //   mean_one: weights times the cloud's entry count (they average 1)
  //   -> weights, the shape of scores, float32 (float64 for float64 scores).
  m.def("segment_softmax(Tensor scores, Tensor offset, Tensor? mask, bool mean_one) -> Tensor");
  //   grad, weights: float32/float64 like the forward's output
  //   -> grad_scores in the weights' dtype.
  m.def("segment_softmax_backward(Tensor grad, Tensor weights, Tensor offset, Tensor? mask, bool mean_one) -> Tensor");

  // GELU(LayerNorm(x)) (+ residual), over the last dimension (docs/ops.md).
  //   x (N, C) floating, weight and bias (C,) of x's dtype, eps >= 0, residual None or (N, C) like x
  //   -> (y (N, C) like x, mean (N,), rstd (N,)): mean and 1 / sqrt(var + eps) of each row, float32
  //      (float64 for float64 x), saved for the backward.  GELU is the exact (erf) one.
  m.def("layer_norm_gelu(Tensor x, Tensor weight, Tensor bias, float eps, Tensor? residual) -> (Tensor, Tensor, Tensor)");
  //   -> (grad_x like x, grad_weight, grad_bias like weight); the residual's gradient is grad itself.
  m.def(
      "layer_norm_gelu_backward(Tensor grad, Tensor x, Tensor weight, Tensor bias, Tensor mean, Tensor rstd) "
      "-> (Tensor, Tensor, Tensor)");

  // x (M, D) @ weight.t() + bias for few input features D (grt.nn.NarrowLinear), CPU only
  // (csrc/cpu/narrow_linear.cpp); the autograd formula is registered in src/grt/ops/narrow.py.
  m.def("narrow_linear(Tensor x, Tensor weight, Tensor? bias) -> Tensor");
  //   -> (grad_x (M, D) if input_grad else (0, D), grad_weight (C, D), grad_bias (C,) if bias else (0,))
  m.def("narrow_linear_backward(Tensor grad, Tensor x, Tensor weight, bool bias, bool input_grad) "
        "-> (Tensor, Tensor, Tensor)");
}

namespace grt {
namespace {
bool env_flag(const char* name) {
  const char* v = std::getenv(name);
  return v != nullptr && std::strcmp(v, "1") == 0;
}
std::atomic<bool> g_device_value_checks{env_flag("GRT_CHECK_DEVICE_VALUES")};
}  // namespace

bool device_value_checks() { return g_device_value_checks.load(std::memory_order_relaxed); }
bool set_device_value_checks(bool enabled) { return g_device_value_checks.exchange(enabled); }
}  // namespace grt

static PyObject* py_set_check_device_values(PyObject*, PyObject* arg) {
  const int on = PyObject_IsTrue(arg);
  if (on < 0) return nullptr;
  return PyBool_FromLong(grt::set_device_value_checks(on != 0));
}

static PyObject* py_check_device_values(PyObject*, PyObject*) { return PyBool_FromLong(grt::device_value_checks()); }

static PyMethodDef grt_methods[] = {
    {"set_check_device_values", py_set_check_device_values, METH_O,
     "Turn value checks of CUDA tensors on or off; returns the previous setting."},
    {"check_device_values", py_check_device_values, METH_NOARGS, "Whether CUDA tensor values are checked."},
    {nullptr, nullptr, 0, nullptr}};

// `import grt._C` loads this library and with it the registrations above.
static struct PyModuleDef grt_module = {PyModuleDef_HEAD_INIT, "_C", "grt operator library", -1, grt_methods};
PyMODINIT_FUNC PyInit__C(void) { return PyModule_Create(&grt_module); }
