"""Fused Gaussian / softmax vector attention (DESIGN.md §2).

``grt.ops.gaussian_vector_attention`` wraps ``torch.ops.grt.gaussian_vector_attention``
(forward, returns ``(out, lse)``) and
``torch.ops.grt.gaussian_vector_attention_backward`` (the fused backward),
connected through :func:`torch.library.register_autograd`.  Both ops have fake
kernels, so ``torch.compile(fullgraph=True)`` traces forward and backward.
"""

from __future__ import annotations

import torch

from . import _ref_attention
from ._checks import check_same_device, values_checkable
from ._extension import has_kernel
from ._state import reference_enabled

__all__ = ["gaussian_vector_attention"]

_MODES = ("gaussian", "softmax")
_OP = "gaussian_vector_attention"
_KERNELS = {
    dev: (has_kernel(_OP, key), has_kernel(_OP + "_backward", key))
    for dev, key in (("cpu", "CPU"), ("cuda", "CUDA"))
}
_DTYPES = {
    "cpu": (torch.float32, torch.float64),
    "cuda": (torch.float32, torch.float16, torch.bfloat16),
}


def _lse_shape_dtype(q: torch.Tensor, mode: str):
    dtype = torch.float64 if q.dtype == torch.float64 else torch.float32
    shape = tuple(q.shape) if mode == "softmax" else (0,)
    return shape, dtype


# --------------------------------------------------------------------------- fake kernels


@torch.library.register_fake("grt::gaussian_vector_attention")
def _fwd_fake(q, k, v, pe, idx, mode, pe_in_value):
    shape, dtype = _lse_shape_dtype(q, mode)
    return q.new_empty(q.shape), q.new_empty(shape, dtype=dtype)


@torch.library.register_fake("grt::gaussian_vector_attention_backward")
def _bwd_fake(grad_out, q, k, v, pe, idx, out, lse, mode, pe_in_value, deterministic):
    return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape), pe.new_empty(pe.shape)


# --------------------------------------------------------------------------- autograd


def _setup_context(ctx, inputs, output):
    q, k, v, pe, idx, mode, pe_in_value = inputs
    out, lse = output
    ctx.mode = mode
    ctx.pe_in_value = pe_in_value
    ctx.mark_non_differentiable(lse)
    if mode == "softmax":
        ctx.save_for_backward(q, k, v, pe, idx, out, lse)
    else:  # the Gaussian backward needs neither out nor lse
        ctx.save_for_backward(q, k, v, pe, idx, lse, lse)


def _backward(ctx, grad_out, grad_lse):
    q, k, v, pe, idx, out, lse = ctx.saved_tensors
    if grad_out is None:
        grad_out = torch.zeros_like(q)
    grads = torch.ops.grt.gaussian_vector_attention_backward(
        grad_out.contiguous(),
        q,
        k,
        v,
        pe,
        idx,
        out,
        lse,
        ctx.mode,
        ctx.pe_in_value,
        torch.are_deterministic_algorithms_enabled(),
    )
    return grads[0], grads[1], grads[2], grads[3], None, None, None


torch.library.register_autograd("grt::gaussian_vector_attention", _backward, setup_context=_setup_context)


# --------------------------------------------------------------------------- validation


def _check_inputs(q, k, v, pe, idx, mode, pe_in_value) -> None:
    name = "gaussian_vector_attention"
    for arg, t in (("q", q), ("k", k), ("v", v), ("pe", pe), ("idx", idx)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name}: {arg} must be a torch.Tensor, got {type(t).__name__}")
    if not isinstance(mode, str) or mode not in _MODES:
        raise ValueError(f"{name}: mode must be one of {_MODES}, got {mode!r}")
    if not isinstance(pe_in_value, bool):
        raise TypeError(f"{name}: pe_in_value must be a bool, got {type(pe_in_value).__name__}")
    if q.dim() != 2:
        raise ValueError(f"{name}: q must be (N, C), got shape {tuple(q.shape)}")
    n, c = q.shape
    if k.dim() != 2 or k.shape[1] != c:
        raise ValueError(f"{name}: k must be (M, C={c}), got shape {tuple(k.shape)}")
    if v.shape != k.shape:
        raise ValueError(f"{name}: v must have the shape of k {tuple(k.shape)}, got {tuple(v.shape)}")
    if idx.dim() != 2 or idx.shape[0] != n:
        raise ValueError(f"{name}: idx must be (N={n}, K), got shape {tuple(idx.shape)}")
    kk = idx.shape[1]
    if pe.shape != (n, kk, c):
        raise ValueError(f"{name}: pe must be (N, K, C) = {(n, kk, c)}, got {tuple(pe.shape)}")
    if idx.dtype != torch.int64:
        raise TypeError(f"{name}: idx must be int64, got {idx.dtype}")
    check_same_device(("q", q), ("k", k), ("v", v), ("pe", pe), ("idx", idx))
    for arg, t in (("k", k), ("v", v), ("pe", pe)):
        if t.dtype != q.dtype:
            raise TypeError(f"{name}: {arg} has dtype {t.dtype} but q has {q.dtype}")
    dev = q.device.type
    if dev not in _DTYPES:
        raise ValueError(f"{name}: unsupported device {q.device} (CPU and CUDA only)")
    if q.dtype not in _DTYPES[dev]:
        raise TypeError(
            f"{name}: q/k/v/pe dtype {q.dtype} is not supported on {dev} "
            f"(supported: {', '.join(str(d) for d in _DTYPES[dev])})"
        )


def _check_idx_range(idx: torch.Tensor, m: int) -> None:
    if idx.numel() == 0:
        return
    bad = ((idx < -1) | (idx >= m)).any()
    if bool(bad):
        lo, hi = int(idx.min()), int(idx.max())
        raise IndexError(
            f"gaussian_vector_attention: idx must be -1 or in [0, M={m}), got values in [{lo}, {hi}]"
        )


def _autocast(q, k, v, pe):
    dev = q.device.type
    if dev == "cuda" and torch.is_autocast_enabled("cuda"):
        dt = torch.get_autocast_dtype("cuda")
    elif dev == "cpu" and torch.is_autocast_enabled("cpu"):
        dt = torch.float64 if all(t.dtype == torch.float64 for t in (q, k, v, pe)) else torch.float32
    else:
        return q, k, v, pe
    return tuple(t.to(dt) if t.is_floating_point() else t for t in (q, k, v, pe))


# --------------------------------------------------------------------------- public op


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
        check_idx: verify ``-1 <= idx < M`` and raise :class:`IndexError`
            otherwise.  ``None`` (default) follows the project policy of
            :mod:`grt.ops._checks`: always for CPU tensors; for CUDA tensors
            only under ``GRT_CHECK_DEVICE_VALUES=1`` /
            ``set_check_device_values(True)`` (it costs one host sync);
            never while tracing.  ``True`` forces, ``False`` skips it.  The
            kernels never read out of bounds: an out-of-range index is
            skipped like ``-1`` (the answer is then meaningless, not a crash).

    Returns:
        ``out`` ``(N, C)`` in the dtype of the inputs.

    Differentiable in ``q, k, v, pe`` through a fused backward kernel
    (neither the weights nor ``k[idx]``/``v[idx]`` are ever materialised as
    ``(N, K, C)`` tensors). With ``torch.use_deterministic_algorithms(True)``
    the CUDA backward gathers ``grad_k``/``grad_v`` through a reverse-neighbour
    CSR instead of atomics, giving bit-identical results run to run; the CPU
    backward never uses atomics and is always bit-identical run to run (for
    a fixed ``torch.get_num_threads()``).

    Non-contiguous inputs (e.g. slices of one ``Linear`` output) are copied
    to contiguous tensors first.  Dtypes: CPU float32/float64; CUDA float32,
    float16, bfloat16 (float32 accumulation inside the kernels).

    Autocast: under ``torch.autocast("cuda")`` the floating inputs are cast
    to the autocast dtype (float16 or bfloat16) and the fused half kernels run,
    so ``out`` has the autocast dtype; under ``torch.autocast("cpu")`` inputs
    are computed in float32 (float64 inputs stay float64), as the CPU kernels
    have no reduced-precision path.
    """
    if reference_enabled():
        return _ref_attention.gaussian_vector_attention(q, k, v, pe, idx, mode, pe_in_value)
    if isinstance(q, torch.Tensor) and isinstance(k, torch.Tensor) and isinstance(v, torch.Tensor) and isinstance(pe, torch.Tensor):
        q, k, v, pe = _autocast(q, k, v, pe)
    _check_inputs(q, k, v, pe, idx, mode, pe_in_value)
    dev = q.device.type
    if not all(_KERNELS[dev]):
        raise NotImplementedError(
            f"gaussian_vector_attention: grt._C was built without the {dev.upper()} kernel "
            "of this op; rebuild the extension, or use grt.ops.use_reference()"
        )
    if values_checkable(idx, check_idx):
        _check_idx_range(idx, k.shape[0])
    args = (q.contiguous(), k.contiguous(), v.contiguous(), pe.contiguous(), idx.contiguous(), mode, pe_in_value)
    if not torch.compiler.is_compiling() and torch.is_grad_enabled() and (
        q.requires_grad or k.requires_grad or v.requires_grad or pe.requires_grad
    ):
        # eager autograd: a plain autograd.Function over the same two ops has
        # less Python overhead per call than the custom-op autograd wrapper
        # (which torch.compile uses, through register_autograd above).
        return _EagerFunction.apply(*args)
    return _FWD(*args)[0]


_FWD = torch.ops.grt.gaussian_vector_attention.default
_BWD = torch.ops.grt.gaussian_vector_attention_backward.default


class _EagerFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, k, v, pe, idx, mode, pe_in_value):
        out, lse = _FWD(q, k, v, pe, idx, mode, pe_in_value)
        ctx.mode = mode
        ctx.pe_in_value = pe_in_value
        ctx.save_for_backward(q, k, v, pe, idx, out if mode == "softmax" else lse, lse)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        q, k, v, pe, idx, out, lse = ctx.saved_tensors
        gq, gk, gv, gpe = _BWD(
            grad_out.contiguous(), q, k, v, pe, idx, out, lse, ctx.mode, ctx.pe_in_value,
            torch.are_deterministic_algorithms_enabled(),
        )
        return gq, gk, gv, gpe, None, None, None
