"""Fused Gaussian / softmax vector attention (op semantics: docs/ops.md).

``grt.ops.gaussian_vector_attention`` calls ``torch.ops.grt.gaussian_vector_attention``
(returns ``(out, lse)``).  Everything else lives in C++: the input checks
(``csrc/checks.h``), the kernels, and the one autograd path, an
Autograd-key kernel that calls the fused backward op
``torch.ops.grt.gaussian_vector_attention_backward`` (``csrc/cpu/attention_autograd.cpp``).
Autocast is C++ too (AutocastCUDA / AutocastCPU kernels), so an eager call
costs one ``torch.ops`` call and no other Python.  This module adds what C++
cannot: the switch to the pure-PyTorch twin, the opt-in idx check on CUDA,
and the fake kernels that let ``torch.compile(fullgraph=True)`` trace
forward and backward.
"""

from __future__ import annotations

import contextlib
from typing import Optional

import torch

from grt import _C

from . import _ref_attention
from ._checks import accumulation_dtype, values_checkable
from ._state import reference_enabled

__all__ = ["gaussian_vector_attention"]


# --------------------------------------------------------------------------- fake kernels


@torch.library.register_fake("grt::gaussian_vector_attention")
def _fwd_fake(q, k, v, pe, idx, mode, pe_in_value):
    lse_shape = tuple(q.shape) if mode == "softmax" else (0,)
    return q.new_empty(q.shape), q.new_empty(lse_shape, dtype=accumulation_dtype(q.dtype))


@torch.library.register_fake("grt::gaussian_vector_attention_backward")
def _bwd_fake(grad_out, q, k, v, pe, idx, out, lse, mode, pe_in_value, deterministic):
    return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape), pe.new_empty(pe.shape)


# --------------------------------------------------------------------------- wrapper


_FWD = torch.ops.grt.gaussian_vector_attention.default
_CHECK_IDX = torch.ops.grt.gaussian_vector_attention_check_idx.default


def gaussian_vector_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    pe: torch.Tensor,
    idx: torch.Tensor,
    mode: str = "gaussian",
    pe_in_value: bool = True,
    *,
    check_idx: bool | None = None,
) -> torch.Tensor:
    """Fused vector attention over a neighbour list: the core of the GTL.

    With ``z[n, j, c] = q[n, c] - k[idx[n, j], c] + pe[n, j, c]``:

    * ``mode="gaussian"``: ``a = exp(-z**2 / 2)`` per channel (no
      normalisation across neighbours);
    * ``mode="softmax"``: ``a = softmax of z over the valid neighbours j``
      (max-subtracted, so safe for any finite ``z``);

    and ``out[n, c] = sum_j a[n, j, c] * (v[idx[n, j], c] + (pe[n, j, c] if pe_in_value else 0))``.

    Args:
        q: ``(N, C)`` queries (rows of the query set).
        k: ``(M, C)`` keys; ``M`` may differ from ``N`` (cross attention).
        v: ``(M, C)`` values, rows aligned with ``k``.
        pe: ``(N, K, C)`` positional encoding of each (query ``n``, neighbour ``j``) pair.
        idx: ``(N, K)`` int64: row of ``k``/``v`` that is neighbour ``j`` of
            query ``n``, or ``-1`` for "no neighbour" (excluded from the sum
            and from the softmax; a row without any neighbour gives 0).
        mode: ``"gaussian"`` or ``"softmax"``.
        pe_in_value: whether ``pe`` is added to the value.
        check_idx: the range check ``-1 <= idx < M`` (:class:`IndexError`
            otherwise).  CPU tensors are always checked, inside the forward
            kernel at no extra cost, whatever ``check_idx`` says.  CUDA
            tensors are checked only when asked: ``check_idx=True``, or
            ``None`` (default) under ``GRT_CHECK_DEVICE_VALUES=1`` /
            ``grt.ops._checks.set_check_device_values(True)``; never while
            tracing.  The check costs one device-to-host sync, which is why it
            is off by default.  Unchecked, the CUDA kernels still never read
            out of bounds: an out-of-range entry is treated exactly like
            ``-1`` (that neighbour is skipped), so the answer is wrong for
            those rows but memory stays safe.  ``False`` skips the CUDA check.

    Every other input fault raises before any kernel runs, naming the
    argument: :class:`TypeError` for a missing tensor or a wrong dtype,
    :class:`ValueError` for a wrong ``mode``, shape or device.

    Returns:
        ``out`` ``(N, C)`` in the dtype of the inputs.

    Differentiable once in ``q, k, v, pe`` through a fused backward kernel
    (neither the weights nor ``k[idx]``/``v[idx]`` are ever materialised as
    ``(N, K, C)`` tensors). With ``torch.use_deterministic_algorithms(True)``
    the CUDA backward gathers ``grad_k``/``grad_v`` through a reverse-neighbour
    CSR instead of atomics, giving bit-identical results run to run; the CPU
    backward never uses atomics and is always bit-identical run to run (for
    a fixed ``torch.get_num_threads()``).  Second-order gradients are not
    supported: differentiating the gradients (``create_graph=True`` and a
    backward through them, ``gradgradcheck``) raises
    :class:`NotImplementedError`; the pure-PyTorch twin
    (:func:`grt.ops.use_reference`) is twice differentiable.

    ``q``, ``k`` and ``v`` may have strided rows (``stride(1) == 1``,
    ``stride(0) >= C``, e.g. ``to_qkv(x).split(C, 1)``): the kernels read
    them in place, without a copy; other non-contiguous inputs (and any
    non-contiguous ``pe`` or ``idx``) are copied to contiguous tensors
    first.  Gradients are always contiguous.  Dtypes (CPU and CUDA): float32,
    float16, bfloat16 (float32 arithmetic inside the kernels, one rounding to the
    storage type) and float64 (float64 arithmetic, e.g. for ``gradcheck``).

    Autocast: under ``torch.autocast("cuda")`` the floating inputs are cast
    to the autocast dtype (float16 or bfloat16) and the fused half kernels run,
    so ``out`` has the autocast dtype; the same under ``torch.autocast("cpu")``
    (bfloat16 by default; float64 inputs stay float64 there).
    """
    if reference_enabled():
        autocast_device = _autocast_device(q, k, v, pe)
        if autocast_device is not None:
            q, k, v, pe = _autocast_for_twin(autocast_device, q, k, v, pe)
        _check_for_twin(q, k, v, pe, idx, check_idx)
        # under autocast, the op's own casts only (above), as its C++ autocast kernel does
        with torch.autocast(autocast_device, enabled=False) if autocast_device else contextlib.nullcontext():
            return _ref_attention.gaussian_vector_attention(q, k, v, pe, idx, mode, pe_in_value)
    if _device_check_due(idx, check_idx):
        _CHECK_IDX(idx, k)
    return _FWD(q, k, v, pe, idx, mode, pe_in_value)[0]


def _autocast_device(*tensors) -> Optional[str]:
    """``"cpu"`` or ``"cuda"`` when all are tensors of that device type and autocast is on for
    it, else ``None``."""
    if not all(isinstance(t, torch.Tensor) for t in tensors):
        return None
    device = tensors[0].device.type
    return device if device in ("cpu", "cuda") and torch.is_autocast_enabled(device) else None


def _autocast_for_twin(device: str, q, k, v, pe):
    """The op's autocast rule (its C++ autocast kernel, csrc/cpu/attention_autograd.cpp), applied
    for the twin: the floating inputs cast to autocast's dtype, except four float64 CPU inputs.
    So the twin returns the op's dtype and takes the mixed dtypes the op takes there."""
    ts = (q, k, v, pe)
    if device == "cpu" and all(t.dtype == torch.float64 for t in ts):
        return ts
    dtype = torch.get_autocast_dtype(device)
    return tuple(t.to(dtype) if t.is_floating_point() else t for t in ts)


def _check_for_twin(q, k, v, pe, idx, check_idx) -> None:
    """Under :func:`grt.ops.use_reference`, the faults the twin would read silently: mixed dtypes
    (the twin would promote) and an index out of ``[-1, M)`` (it would read ``-2`` as padding),
    with the range check's rule for CPU and CUDA indices."""
    tensors = (("q", q), ("k", k), ("v", v), ("pe", pe))
    if all(isinstance(t, torch.Tensor) for _, t in tensors) and len({t.dtype for _, t in tensors}) > 1:
        raise TypeError("gaussian_vector_attention: q, k, v and pe must share one dtype, got "
                        + ", ".join(f"{name} {t.dtype}" for name, t in tensors))
    if isinstance(idx, torch.Tensor) and isinstance(k, torch.Tensor) and (
            (idx.is_cpu and not torch.compiler.is_compiling()) or _device_check_due(idx, check_idx)):
        _CHECK_IDX(idx, k)


def _device_check_due(idx, check_idx) -> bool:
    """Whether a CUDA index gets the opt-in range check (see ``check_idx``); CPU indices are
    checked inside the forward kernel."""
    return (check_idx is not False and not torch.compiler.is_compiling()
            and bool(check_idx or _C.check_device_values()) and _device_idx_checkable(idx, check_idx))


def _device_idx_checkable(idx, check_idx) -> bool:
    """Whether the opt-in check runs: CUDA (non-CPU) idx, values readable (not tracing)."""
    return isinstance(idx, torch.Tensor) and not idx.is_cpu and values_checkable(idx, check_idx)
