"""k nearest neighbours within each packed cloud (``torch.ops.grt.knn``).

Semantics (DESIGN.md §2): for every query row, the ``k`` rows of ``ref`` in the
same cloud with the smallest squared distance, ascending, ties to the lower
index; ``idx = -1`` / ``dist2 = +inf`` where the cloud has fewer than ``k``
refs.  Distances are exact differences squared and summed column by column
(no ``|a|^2 + |b|^2 - 2ab`` expansion, which loses all precision hundreds of
metres from the origin).

NaN rule: a (query, ref) pair whose squared distance is NaN is never
returned; it leaves padding (``-1`` / ``+inf``) instead.

Validation: as for :func:`grt.ops.fps` -- offset values are checked on the
host for CPU tensors and trusted (kernel clamps every segment into range) for
CUDA tensors unless ``GRT_CHECK_DEVICE_VALUES=1``.
"""

from __future__ import annotations

from typing import Tuple

import torch

from . import _ref_sampling as _ref
from ._checks import check_int, check_offset, check_tensor
from ._state import reference_enabled

__all__ = ["knn", "MAX_K"]

MAX_K = 128
"""Largest ``k`` the compiled kernels support (register top-k on the GPU)."""

POINT_DTYPES = (torch.float32, torch.float64)


def knn(
    query: torch.Tensor, query_offset: torch.Tensor, ref: torch.Tensor, ref_offset: torch.Tensor, k: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """k nearest ``ref`` rows of the same cloud for each ``query`` row.

    Args:
        query: ``(M, D)`` float32/float64.
        query_offset: ``(B,)`` int32/int64 cumulative end row of each query cloud.
        ref: ``(N, D)`` same dtype and device as ``query``.
        ref_offset: ``(B,)`` int32/int64 cumulative end row of each ref cloud.
        k: ``1 <= k <= MAX_K`` (128).

    Returns:
        ``idx (M, k)`` int64: ``idx[i, j]`` is the global row of ``ref`` that is
        the ``j``-th nearest to query row ``i`` (``-1`` = none);
        ``dist2 (M, k)`` dtype of ``query``: the squared distances (``+inf`` = none).
    """
    check_tensor("query", query, ndim=2, dtypes=POINT_DTYPES)
    if query.shape[1] < 1:
        raise ValueError(f"query must have at least one coordinate column, got shape {tuple(query.shape)}")
    check_tensor("ref", ref, ndim=2, dtypes=(query.dtype,), device=query.device, shape=(None, query.shape[1]))
    check_int("k", k, minimum=1)
    if isinstance(k, int) and k > MAX_K:
        raise ValueError(f"k must be <= {MAX_K} (the largest k the grt kernels support), got {k}")
    check_offset("query_offset", query_offset, query.shape[0], device=query.device)
    check_offset("ref_offset", ref_offset, ref.shape[0], device=query.device, batch=query_offset.shape[0])
    if reference_enabled():
        return _ref.knn(query, query_offset, ref, ref_offset, k)
    return torch.ops.grt.knn(query, query_offset, ref, ref_offset, k)


@torch.library.register_fake("grt::knn")
def _knn_fake(query, query_offset, ref, ref_offset, k):
    torch._check(query.dim() == 2 and ref.dim() == 2, lambda: "query and ref must be 2-D")
    m = query.shape[0]
    return query.new_empty((m, k), dtype=torch.int64), query.new_empty((m, k))
