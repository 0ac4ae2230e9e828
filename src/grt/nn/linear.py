"""``NarrowLinear``: ``nn.Linear`` for layers with a few input features (the 2-3 coordinates
of relative positions, the radar's 4-5 raw features), whose CPU backward takes the fast GEMM.

PyTorch's ``F.linear`` multiplies by the transposed view ``weight.t()``, and the backward of
that product keeps the view's layout: it forms the weight's gradient as
``grad_out.t() @ input``, a ``(C, M) x (M, D)`` product with ``M`` in the hundreds of
thousands and ``D`` = 2.  MKL runs that shape at a fraction of the memory bandwidth: on a
2-core AMD EPYC (Zen 3) 70-85 ms for ``M`` = 96,592 rows of 128 channels, where
``(input.t() @ grad_out).t()`` takes 12-28 ms for ``D`` from 2 to 8, with the same value
(``benchmarks/RESULTS.md``, sixteenth session).  With a contiguous copy of ``weight.t()``
(``D x C`` floats) autograd takes the second form.  The positional encodings' first layers
are the network's largest tensors, and this was about a fifth of the CPU training step.

Only the CPU, and only where a gradient is wanted, takes the other form; CUDA and inference run
``F.linear`` as before (whether the other form pays with cuBLAS has not been measured yet:
``benchmarks/bench_linear_grad.py --device cuda`` times both).  The parameters and
``state_dict`` keys are ``nn.Linear``'s; under CPU bf16 autocast the same form is taken.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["NarrowLinear", "NARROW_FEATURES"]

#: input widths up to which the contiguous-weight form is taken (measured faster for 2 to 8,
#: slower from 16 on)
NARROW_FEATURES = 8


class NarrowLinear(nn.Linear):
    """``nn.Linear`` whose CPU backward forms the weight's gradient as ``(input.t() @ grad).t()``
    when ``in_features <= NARROW_FEATURES`` (see the module's docstring); the same map, the same
    parameters."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (self.in_features > NARROW_FEATURES or x.device.type != "cpu" or x.dim() < 2
                or not torch.is_grad_enabled() or not self.weight.requires_grad
                or x.shape[-1] != self.in_features or x.dtype != self.weight.dtype):
            return F.linear(x, self.weight, self.bias)
        weight = self.weight.t().contiguous()
        rows = x.reshape(-1, self.in_features)
        y = torch.mm(rows, weight) if self.bias is None else torch.addmm(self.bias, rows, weight)
        return y.view(*x.shape[:-1], self.out_features)
