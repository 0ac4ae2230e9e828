"""``NarrowLinear``: ``nn.Linear`` for layers with a few input features (the 2-3 coordinates
of relative positions, the radar's 4-5 raw features), whose CPU forward and backward take grt's
own kernel.

The positional encodings' first layers map every ``(N, k)`` neighbour pair's relative position
to ``C`` channels: the network's largest tensors (``(334,736, 32)`` floats at the first level of
the paper's network on a 32-cloud batch), made by a product of inner size 2.  PyTorch's
``F.linear`` runs it as a GEMM behind a copy of the bias into every row, and its backward as a
``(2, M) x (M, C)`` GEMM and a separate sum for the bias: at a fraction of the memory bandwidth.
:func:`grt.ops.narrow_linear` writes each output row once and reads the gradient once (on a
2-core AMD EPYC, forward + backward 5-8 ms per layer against 15-20 ms; the network has 14 such
layers; benchmarks/RESULTS.md, twentieth session).  It takes float32/float64 CPU tensors with
up to ``grt.ops.narrow.MAX_FEATURES`` input features, under CPU autocast too (in float32, the
result rounded to autocast's dtype); everything else, CUDA included, runs ``F.linear`` as before.  The parameters and ``state_dict`` keys are
``nn.Linear``'s.
"""

from __future__ import annotations

import torch
from torch import nn

from .. import ops

__all__ = ["NarrowLinear"]


class NarrowLinear(nn.Linear):
    """``nn.Linear`` computed by :func:`grt.ops.narrow_linear` (see the module's docstring): the
    same map, the same parameters."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ops.narrow_linear(x, self.weight, self.bias)
