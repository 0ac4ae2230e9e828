"""Pure-PyTorch twin of ``grt.ops.layer_norm_gelu``: PyTorch's layer_norm, GELU and add."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["layer_norm_gelu"]


def layer_norm_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5,
                    residual: torch.Tensor | None = None) -> torch.Tensor:
    """``GELU(LayerNorm(x))`` over the last dimension (exact GELU), plus ``residual`` if given."""
    y = F.gelu(F.layer_norm(x, (x.shape[-1],), weight, bias, eps))
    return y if residual is None else y + residual
