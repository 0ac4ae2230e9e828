"""Fused softmax over the entries of each cloud of a packed batch (op semantics: docs/ops.md).

``grt.ops.segment_softmax`` calls ``torch.ops.grt.segment_softmax``.  The input
checks, the kernels (CPU: ``csrc/cpu/segment.cpp``, CUDA: ``csrc/cuda/segment.cu``)
and the autograd path (an Autograd-key kernel calling the fused backward op
``torch.ops.grt.segment_softmax_backward``) are C++; this module adds the
switch to the pure-PyTorch twin and the fake kernels ``torch.compile`` traces
with.
"""

from __future__ import annotations

import os

import torch

from grt import _C  # noqa: F401  (loads the kernels)

from . import _ref_segment
from ._checks import accumulation_dtype, as_offset
from ._state import reference_enabled

__all__ = ["segment_softmax"]


@torch.library.register_fake("grt::segment_softmax")
def _fwd_fake(scores, offset, mask, mean_one):
    return scores.new_empty(scores.shape, dtype=accumulation_dtype(scores.dtype))


@torch.library.register_fake("grt::segment_softmax_backward")
def _bwd_fake(grad, weights, offset, mask, mean_one):
    return weights.new_empty(weights.shape)


_FWD = torch.ops.grt.segment_softmax.default

#: Whether CUDA tensors run the CUDA kernels: yes, unless ``GRT_SEGMENT_SOFTMAX_CUDA=0`` (read at
#: import), which sends them to the twin.  The kernels passed their CUDA tests on an H100
#: (``benchmarks/RESULTS.md``, thirteenth session); the switch stays as a way back.
CUDA_KERNELS = os.environ.get("GRT_SEGMENT_SOFTMAX_CUDA", "1") != "0"


def segment_softmax(scores: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor | None = None,
                    mean_one: bool = False) -> torch.Tensor:
    """Softmax over all entries of each cloud, separately per channel: the cloud-wide normalisation of ADS / AUS.

    Args:
        scores: ``(N, C)`` (one entry per row) or ``(N, K, C)`` (``K`` entries
            per row, e.g. one per neighbour pair), any floating dtype.
        offset: ``(B,)`` int32/int64 cumulative end row of each cloud
            (``docs/ops.md``, "Packed clouds"), on the device of ``scores`` (a list or numpy
            array of ints is converted to a tensor there).
            Checked on the CPU (and on CUDA under
            :func:`grt.ops.set_check_device_values`); trusted on CUDA otherwise,
            but never read out of range.
        mask: optional ``(N, K)`` bool for 3-D scores: ``False`` entries
            (padding neighbours) take no part and get weight 0.
        mean_one: scale each cloud's weights by its number of (unmasked)
            entries, so that they average 1 instead of summing to 1.

    Returns:
        Weights of the shape of ``scores``, float32 (float64 for float64
        scores): per cloud and channel they sum to 1 (``mean_one``: to the
        entry count); a cloud whose entries are all masked gets zeros.  A NaN
        score makes its cloud's channel NaN.

    One kernel pass per step on CUDA (three kernels forward, three backward,
    whatever ``B``), no atomics (bitwise repeatable on both devices), no host
    sync.  ``GRT_SEGMENT_SOFTMAX_CUDA=0`` (:data:`CUDA_KERNELS`) sends CUDA
    tensors to the twin instead.  Differentiable once in ``scores`` through a fused backward; the
    twin (:func:`grt.ops.use_reference`) is twice differentiable.
    """
    if isinstance(scores, torch.Tensor):  # a list / numpy array of offsets: a tensor on scores' device
        offset = as_offset("offset", offset, scores)
    if reference_enabled() or (scores.is_cuda and not CUDA_KERNELS):
        return _ref_segment.segment_softmax(scores, offset, mask, mean_one)
    return _FWD(scores, offset, mask, mean_one)
