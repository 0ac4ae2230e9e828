"""Fused point-cloud operators of grt, over ``torch.ops.grt.*``.

Every op is validated once, at its C++ entry point (messages name the
argument; TypeError / ValueError / IndexError by kind of fault), dispatches
to the CPU or CUDA kernel, has a fake kernel for ``torch.compile`` and
autograd where differentiable, and a pure-PyTorch twin in
:mod:`grt.ops.reference` (selected for all ops by :func:`use_reference`).
Conventions, semantics and the validation policy: docs/ops.md.
"""

from . import _extension  # noqa: F401  (must come first: loads the kernels)
from ._checks import set_check_device_values
from ._state import reference_enabled, use_reference
from .fps import fps, sample_offsets
from .knn import knn
from .attention import gaussian_vector_attention
from .segment import segment_softmax
from .norm import layer_norm_gelu
from .narrow import narrow_linear
from . import reference

__all__ = [
    "fps",
    "sample_offsets",
    "knn",
    "gaussian_vector_attention",
    "segment_softmax",
    "layer_norm_gelu",
    "narrow_linear",
    "use_reference",
    "reference_enabled",
    "set_check_device_values",
    "reference",
]
