"""Pure-PyTorch twin of ``grt.ops.layer_norm_gelu``: PyTorch's layer_norm, GELU and add."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["layer_norm_gelu", "check_residual"]


def check_residual(x: torch.Tensor, residual) -> None:
    """Refuse a ``residual`` tensor that does not broadcast to ``x``'s shape, or would widen it."""
    if not isinstance(residual, torch.Tensor):
        return
    try:
        shape = torch.broadcast_shapes(residual.shape, x.shape)
    except RuntimeError:
        shape = None
    if shape != x.shape:
        raise ValueError(f"layer_norm_gelu: residual must have the shape of x {list(x.shape)} (or "
                         f"broadcast to it), got {list(residual.shape)}")


def layer_norm_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5,
                    residual: torch.Tensor | None = None) -> torch.Tensor:
    """``GELU(LayerNorm(x))`` over the last dimension (exact GELU), plus ``residual`` if given.

    ``residual`` may broadcast to ``x``'s shape (as a ``+`` would), but not widen it: a residual
    that would give the result another shape than ``x``'s is refused, naming it."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"layer_norm_gelu: x must be a tensor, got {type(x).__name__}")
    if x.dim() == 0:
        raise ValueError("layer_norm_gelu: x must have at least one dimension (..., C), got a 0-d tensor")
    if not x.is_floating_point():
        raise TypeError(f"layer_norm_gelu: x must be a floating tensor, got {x.dtype}")
    check_residual(x, residual)
    y = F.gelu(F.layer_norm(x, (x.shape[-1],), weight, bias, eps))
    return y if residual is None else y + residual
