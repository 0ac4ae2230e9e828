"""``GELU(LayerNorm(x))`` (+ a residual) as one op (op semantics: docs/ops.md).

``grt.ops.layer_norm_gelu`` calls ``torch.ops.grt.layer_norm_gelu``.  The input checks, the
kernels (CPU: ``csrc/cpu/norm.cpp``, PyTorch's own layer_norm and GELU kernels in sequence;
CUDA: ``csrc/cuda/norm.cu``, one fused kernel forward and two backward) and the autograd path
(an Autograd-key kernel calling the fused backward op ``torch.ops.grt.layer_norm_gelu_backward``)
are C++; this module adds the autocast rule, the switch to the pure-PyTorch twin and the fake
kernels ``torch.compile`` traces with.
"""

from __future__ import annotations

import numbers
import os

import torch

from grt import _C  # noqa: F401  (loads the kernels)

from . import _ref_norm
from ._checks import accumulation_dtype
from ._state import reference_enabled

__all__ = ["layer_norm_gelu"]


@torch.library.register_fake("grt::layer_norm_gelu")
def _fwd_fake(x, weight, bias, eps, residual):
    stats = (x.shape[0],)
    return x.new_empty(x.shape), x.new_empty(stats, dtype=accumulation_dtype(x.dtype)), \
        x.new_empty(stats, dtype=accumulation_dtype(x.dtype))


@torch.library.register_fake("grt::layer_norm_gelu_backward")
def _bwd_fake(grad, x, weight, bias, mean, rstd):
    return x.new_empty(x.shape), weight.new_empty(weight.shape), bias.new_empty(bias.shape)


_FWD = torch.ops.grt.layer_norm_gelu.default

#: Whether CUDA tensors run the fused CUDA kernels: yes, unless ``GRT_LAYER_NORM_GELU_CUDA=0``
#: (read at import), which sends them to the twin.  The kernels passed their CUDA tests on an
#: H100 (``benchmarks/RESULTS.md``, thirteenth session); the switch stays as a way back.
CUDA_KERNELS = os.environ.get("GRT_LAYER_NORM_GELU_CUDA", "1") != "0"


def layer_norm_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5,
                    residual: torch.Tensor | None = None) -> torch.Tensor:
    """``GELU(LayerNorm(x)) + residual``: the "norm, GELU" tail after every fully connected layer of the network.

    Args:
        x: ``(..., C)`` floating; normalised over its last dimension.
        weight, bias: ``(C,)`` affine parameters of the norm (``torch.nn.LayerNorm``'s),
            of ``x``'s dtype.
        eps: added to the variance (``LayerNorm.eps``).
        residual: optional tensor of ``x``'s shape (or one that broadcasts to it) added to the
            result; one that would change the result's shape raises a ValueError naming it.

    Returns:
        ``F.gelu(F.layer_norm(x, (C,), weight, bias, eps)) (+ residual)``, in ``x``'s dtype
        (the GELU is the exact, erf one).  Under CUDA autocast the norm runs in float32, as
        ``F.layer_norm`` does there, and the result is float32; under CPU autocast the twin
        runs (as PyTorch would).

    On CUDA, rows of up to 512 channels take one fused kernel forward and two backward
    (no atomics: bitwise repeatable), instead of PyTorch's layer_norm, GELU and add kernels
    and their backwards; wider rows, and the CPU, run PyTorch's kernels in sequence.
    ``GRT_LAYER_NORM_GELU_CUDA=0`` (:data:`CUDA_KERNELS`) sends CUDA tensors to the twin
    instead.  Differentiable once (in ``x``, ``weight``, ``bias`` and ``residual``); the twin
    (:func:`grt.ops.use_reference`) is twice differentiable.  Inputs the op does not take
    (mixed dtypes, ``eps`` not a number) follow the twin, which behaves as PyTorch does.
    """
    if isinstance(eps, numbers.Real) and not isinstance(eps, bool):  # numpy scalars too: checked by the op
        eps = float(eps)
    if not isinstance(x, torch.Tensor) or x.dim() == 0 or reference_enabled() or (x.is_cuda and not CUDA_KERNELS):
        return _ref_norm.layer_norm_gelu(x, weight, bias, eps, residual)
    if torch.is_autocast_enabled(x.device.type):
        if not x.is_cuda:  # CPU autocast runs layer_norm in the input's dtype: the twin does just that
            return _ref_norm.layer_norm_gelu(x, weight, bias, eps, residual)
        # CUDA autocast runs F.layer_norm in float32; so does the op here
        x, weight, bias = x.float(), weight.float(), bias.float()
    if not (isinstance(weight, torch.Tensor) and isinstance(bias, torch.Tensor)) or \
            weight.dtype != x.dtype or bias.dtype != x.dtype or not isinstance(eps, (int, float)):
        return _ref_norm.layer_norm_gelu(x, weight, bias, eps, residual)
    fuse_residual = isinstance(residual, torch.Tensor) and residual.dtype == x.dtype and residual.shape == x.shape
    if not fuse_residual:
        _ref_norm.check_residual(x, residual)
    # (rows, C) without a size inference (-1), so data-dependent row counts trace without a guard
    flat = (lambda t: t) if x.dim() == 2 else (lambda t: t.flatten(0, -2) if t.dim() > 2 else t.unsqueeze(0))
    y, _, _ = _FWD(flat(x), weight, bias, float(eps), flat(residual) if fuse_residual else None)
    y = y if x.dim() == 2 else y.view(x.shape)
    return y if residual is None or fuse_residual else y + residual
