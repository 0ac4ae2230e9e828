"""k nearest neighbours within each packed cloud (``torch.ops.grt.knn``).

Semantics (docs/ops.md): for every query row, the ``k`` rows of ``ref`` in the
same cloud with the smallest squared distance, ascending, ties to the lower
index; ``idx = -1`` / ``dist2 = +inf`` where the cloud has fewer than ``k``
refs.  Distances are exact differences squared and summed column by column
(no ``|a|^2 + |b|^2 - 2ab`` expansion, which loses all precision hundreds of
metres from the origin).

NaN rule: a (query, ref) pair whose squared distance is NaN is never
returned; it leaves padding (``-1`` / ``+inf``) instead.

Validation: as for :func:`grt.ops.fps`, in the C++ entry point
(``csrc/checks.h``) -- offset values and the coordinate range of ``query``
and ``ref`` are checked on the host for CPU tensors and trusted (the kernel
clamps every segment into range) for CUDA tensors unless
``GRT_CHECK_DEVICE_VALUES=1``.  A real neighbour therefore never has
``dist2 = +inf``, the padding marker (on CUDA: given coordinates in range).
"""

from __future__ import annotations

from typing import Tuple

import torch

from . import _ref_sampling as _ref
from ._checks import as_offset, check_int, check_same_device, check_tensor
from ._state import reference_enabled

__all__ = ["knn", "MAX_K"]

MAX_K = 128
"""Largest ``k`` the compiled kernels support (register top-k on the GPU)."""

_OP = torch.ops.grt.knn.default


def knn(
    query: torch.Tensor, query_offset: torch.Tensor, ref: torch.Tensor, ref_offset: torch.Tensor, k: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """k nearest ``ref`` rows of the same cloud for each ``query`` row.

    Args:
        query: ``(M, D)`` float32/float64.
        query_offset: ``(B,)`` int32/int64 cumulative end row of each query cloud
            (a list or numpy array is converted to a tensor on ``query``'s device).
        ref: ``(N, D)`` same dtype and device as ``query``.
        ref_offset: ``(B,)`` int32/int64 cumulative end row of each ref cloud (ditto).
        k: ``1 <= k <= MAX_K`` (128), an int or numpy integer.

    Returns:
        ``idx (M, k)`` int64: ``idx[i, j]`` is the global row of ``ref`` that is
        the ``j``-th nearest to query row ``i`` (``-1`` = none);
        ``dist2 (M, k)`` dtype of ``query``: the squared distances (``+inf`` = none).  Where
        ``query`` or ``ref`` requires grad (and grad mode is on), ``dist2`` is recomputed from
        ``idx`` with PyTorch ops and carries the gradient of the distances (equal to the kernel's
        values up to the last bit of rounding); padding entries get a zero gradient.
    """
    check_tensor("query", query)
    check_tensor("ref", ref)
    query_offset = as_offset("query_offset", query_offset, query)
    ref_offset = as_offset("ref_offset", ref_offset, query)
    k = check_int("k", k)
    if reference_enabled():
        return _ref.knn(query, query_offset, ref, ref_offset, k)
    idx, dist2 = _OP(query, query_offset, ref, ref_offset, k)
    if torch.is_grad_enabled() and (query.requires_grad or ref.requires_grad):
        dist2 = _differentiable_dist2(query, ref, idx, dist2)
    return idx, dist2


def _differentiable_dist2(query: torch.Tensor, ref: torch.Tensor, idx: torch.Tensor,
                          dist2: torch.Tensor) -> torch.Tensor:
    """``dist2`` recomputed from ``idx`` with PyTorch ops, so that it carries the gradient of the
    squared distances in ``query`` and ``ref`` (the kernel's output has none); padding keeps
    ``+inf`` and a zero gradient.  The indices are not differentiable."""
    from ..packed import relative_positions  # grt.packed imports grt.ops

    if ref.shape[0] == 0 or idx.numel() == 0:
        return dist2.detach()
    valid = idx >= 0
    # padding gathers ref[0] (of any cloud, maybe NaN): zero its vector before squaring, so that no
    # 0 * NaN of square's backward reaches ref[0] or the query (the where after it would not stop it)
    rel = torch.where(valid[..., None], relative_positions(query, ref, idx), 0.0)
    return torch.where(valid, rel.square().sum(-1), dist2.detach())


@torch.library.register_fake("grt::knn")
def _knn_fake(query, query_offset, ref, ref_offset, k):
    check_same_device(("query", query), ("query_offset", query_offset), ("ref", ref), ("ref_offset", ref_offset))
    m = query.shape[0]
    return query.new_empty((m, k), dtype=torch.int64), query.new_empty((m, k))
