// What the Autograd kernels of grt's fused ops share (csrc/cpu/attention_autograd.cpp,
// norm.cpp, segment.cpp): when a call is recorded, and the refusal of a double backward.
#pragma once

#include <ATen/ATen.h>

#include <initializer_list>

namespace grt {

// Whether autograd records the call: grad mode on and a defined input that requires grad.
// Otherwise (inference, and a backward op inside a backward pass) the kernel is called
// directly, without building an autograd node.
inline bool records(std::initializer_list<const at::Tensor*> inputs) {
  if (!at::GradMode::is_enabled()) return false;
  for (const at::Tensor* t : inputs)
    if (t->defined() && t->requires_grad()) return true;
  return false;
}

// The backward of a fused backward op: raises NotImplementedError naming the op, instead of
// silently treating its gradients as constants.
inline void refuse_double_backward(const char* op) {
  TORCH_CHECK_NOT_IMPLEMENTED(false, op,
                              " does not support double backward (second-order gradients): its fused backward "
                              "is differentiable once only. Differentiate twice through the pure-PyTorch twin "
                              "instead (with grt.ops.use_reference(): ...).");
}

}  // namespace grt
