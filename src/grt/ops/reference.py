"""Slow, obviously correct pure-PyTorch twins of every grt op.

Used by the tests and, through :func:`grt.ops.use_reference`, to run whole
networks without the compiled kernels.  Same signatures and semantics as the
functions in :mod:`grt.ops`.
"""

from ._ref_sampling import fps, knn, sample_offsets  # noqa: F401
from ._ref_attention import gaussian_vector_attention  # noqa: F401
from ._ref_segment import segment_softmax  # noqa: F401
from ._ref_norm import layer_norm_gelu  # noqa: F401
from torch.nn.functional import linear as narrow_linear  # noqa: F401,E402
