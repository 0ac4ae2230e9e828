"""Reductions over the clouds of a packed batch by per-row segment id (``grt.nn.segment_softmax``,
``grt.nn.segment_sum``).

These take any ``(N,)`` segment ids (sorted or not; ``grt.packed.batch_from_offsets``
gives them for packed clouds) and run on scatter / index-add kernels.  The
network itself calls the fused op :func:`grt.ops.segment_softmax`, which takes
the packed ``offset`` instead of ids and runs in a few kernels; its
pure-PyTorch twin is built on the function here, so both give the same
weights up to rounding.
"""

from ..ops._ref_segment import segment_softmax_ids as segment_softmax
from ..ops._ref_segment import segment_sum

__all__ = ["segment_softmax", "segment_sum"]
