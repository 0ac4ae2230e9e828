"""``narrow_linear``: ``x @ weight.t() + bias`` for layers with a few input features (op semantics:
docs/ops.md, section 8).

``grt.nn.NarrowLinear`` (the first layer of every positional encoding, ``2-3 -> C`` over all
``(N, k)`` neighbour pairs, and the position term of the upsampling scores) calls it.  On the CPU,
for float32/float64 inputs of up to :data:`MAX_FEATURES` features, it runs
``torch.ops.grt.narrow_linear`` (``csrc/cpu/narrow_linear.cpp``): the forward writes each output
row once, and the backward reads ``grad`` once for the weight's and the bias's gradients,
where PyTorch's ``addmm`` and its backward run a GEMM of inner size 2 behind a copy of the bias
into every row, a GEMM of outer size 2 and a separate sum (on a 2-core AMD EPYC, forward + backward
per layer of the paper's network: 15-20 ms against 5-8 ms; benchmarks/RESULTS.md, twentieth session).
Under CPU autocast the kernel runs in float32 and its output is rounded to autocast's dtype once
(on the 2-core EPYC, which has no bf16 units: 8 ms forward + backward per layer, against 65 ms
for autocast's bf16 ``addmm`` and 190 ms for its ``F.linear``).  Everything else (CUDA, half-type
inputs outside autocast, wider inputs, :func:`grt.ops.use_reference`) runs ``F.linear``, the
twin.  The autograd formula is registered here (once differentiable; under ``create_graph=True``
the backward is computed from differentiable PyTorch ops, so second-order gradients are exact).  The CPU backward's sums are bit-identical run to run for a fixed
``torch.get_num_threads()``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._state import reference_enabled

__all__ = ["narrow_linear", "MAX_FEATURES"]

#: input widths up to which the CPU kernel runs (wider layers are GEMM-shaped: F.linear)
MAX_FEATURES = 8

#: the dtypes CPU autocast takes as a linear's inputs here (float64 keeps F.linear's own handling)
_AUTOCAST_IN = (torch.float32, torch.bfloat16, torch.float16)

_FWD = torch.ops.grt.narrow_linear.default
_BWD = torch.ops.grt.narrow_linear_backward.default


@torch.library.register_fake("grt::narrow_linear")
def _fwd_fake(x, weight, bias):
    return x.new_empty((x.shape[0], weight.shape[0]))


@torch.library.register_fake("grt::narrow_linear_backward")
def _bwd_fake(grad, x, weight, bias, input_grad):
    return (x.new_empty((x.shape[0] if input_grad else 0, x.shape[1])), weight.new_empty(weight.shape),
            weight.new_empty((weight.shape[0] if bias else 0,)))


def _setup_context(ctx, inputs, output):
    x, weight, bias = inputs
    ctx.save_for_backward(x, weight)
    ctx.has_bias = bias is not None


def _backward(ctx, grad):
    x, weight = ctx.saved_tensors
    need_x, need_w, need_b = ctx.needs_input_grad
    if torch.is_grad_enabled():  # create_graph=True: the same gradients from differentiable ops
        gx = grad @ weight if need_x else None
        gw = grad.t() @ x if need_w else None
        gb = grad.sum(0) if need_b and ctx.has_bias else None
        return gx, gw, gb
    gx, gw, gb = _BWD(grad, x, weight, ctx.has_bias, need_x)
    return gx if need_x else None, gw if need_w else None, gb if need_b and ctx.has_bias else None


torch.library.register_autograd("grt::narrow_linear", _backward, setup_context=_setup_context)


def _check_shapes(x, weight, bias) -> None:
    """The shape faults every path would meet, as the kernel words them (``F.linear``'s own message
    names no argument); dtype and device faults keep ``F.linear``'s behaviour off the kernel.
    Past it, tensor ``x`` and ``weight`` (and a tensor ``bias``) have matching shapes."""
    if not (isinstance(x, torch.Tensor) and isinstance(weight, torch.Tensor)):
        return
    if x.dim() < 1:
        raise ValueError("narrow_linear: x must have at least one dimension (..., D), got a 0-d tensor")
    if weight.dim() != 2 or weight.shape[1] != x.shape[-1]:
        raise ValueError(f"narrow_linear: weight must be (C, {x.shape[-1]}) for x of {x.shape[-1]} features, "
                         f"got shape {list(weight.shape)}")
    if isinstance(bias, torch.Tensor) and tuple(bias.shape) != (weight.shape[0],):
        raise ValueError(f"narrow_linear: bias must be ({weight.shape[0]},) like weight's rows, "
                         f"got shape {list(bias.shape)}")


def narrow_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` (``x`` ``(..., D)``, ``weight`` ``(C, D)``, ``bias`` ``(C,)`` or
    None), by the CPU kernel where it applies (see the module's docstring), else by ``F.linear``.
    Under CPU autocast the result has autocast's dtype, as ``F.linear``'s would, computed in
    float32.

    The CPU kernel's forward sums ``bias[c] + x[r, 0] w[c, 0] + x[r, 1] w[c, 1] + ...`` in that
    order in ``x``'s dtype; its backward sums over rows in blocks of 128 rows, the blocks in
    float64.  So results agree with ``F.linear``'s to rounding, not bit for bit."""
    _check_shapes(x, weight, bias)
    if (reference_enabled() or not isinstance(x, torch.Tensor) or not isinstance(weight, torch.Tensor)
            or x.device.type != "cpu" or weight.shape[1] > MAX_FEATURES or weight.device != x.device
            or (bias is not None and (not isinstance(bias, torch.Tensor) or bias.device != x.device))):
        return F.linear(x, weight, bias)
    if torch.is_autocast_enabled("cpu"):
        if x.dtype == torch.float64 or not all(t.dtype in _AUTOCAST_IN for t in (x, weight, bias) if t is not None):
            return F.linear(x, weight, bias)
        # CPU autocast runs linear as a half-type GEMM; here the float32 kernel runs on the float32
        # values and the result is rounded to autocast's dtype once (a few times faster than the
        # emulated bf16 GEMM of a CPU without bf16 units, and no less accurate)
        with torch.autocast("cpu", enabled=False):
            y = narrow_linear(x.float(), weight.float(), None if bias is None else bias.float())
        return y.to(torch.get_autocast_dtype("cpu"))
    if x.dtype not in (torch.float32, torch.float64) or weight.dtype != x.dtype \
            or (bias is not None and bias.dtype != x.dtype):
        return F.linear(x, weight, bias)
    # (rows, D) without a size inference (-1), so data-dependent row counts trace without a guard
    rows = x if x.dim() == 2 else (x.flatten(0, -2) if x.dim() > 2 else x.unsqueeze(0))
    y = _FWD(rows, weight, bias)
    return y if x.dim() == 2 else y.view(*x.shape[:-1], weight.shape[0])
