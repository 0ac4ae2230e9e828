"""Pure-PyTorch twin of :func:`grt.ops.segment_softmax`, and reductions over the clouds of a packed batch.

A packed batch holds ``B`` clouds in ``N`` rows (:mod:`grt.packed`).
:func:`segment_softmax_ids` and :func:`segment_sum` work on a per-row segment
id (``grt.packed.batch_from_offsets(offset, N)``, or any ids, sorted or not)
with scatter / index-add kernels, so they cost a fixed number of kernel
launches whatever ``B`` is and never read a device tensor back to the host.
:func:`segment_softmax` is the twin of the fused op: the same arguments
(``offset`` instead of ids), built on :func:`segment_softmax_ids`.  Both are
twice differentiable through ordinary autograd.

Determinism: the per-cloud maximum (``scatter_reduce`` ``"amax"``) is exact
in any order.  The sums use ``index_add``: on CUDA it accumulates with
atomics by default, so sums (and the network's forward) may differ in the last
bits run to run; under ``torch.use_deterministic_algorithms(True)`` PyTorch
runs a sorted, atomic-free ``index_add`` and the results are bitwise
repeatable.  On the CPU they always are.
"""

from __future__ import annotations

import torch

__all__ = ["segment_softmax", "segment_softmax_ids", "segment_sum"]


def segment_sum(src: torch.Tensor, ids: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Sum of the rows of ``src`` ``(N, ...)`` per segment: ``(num_segments, ...)``.

    One segment (a single cloud) is a plain sum: no scatter, and torch.compile's
    inductor (torch 2.13, CPU) fails to generate code for an atomic scatter
    into a one-row output."""
    if num_segments == 1:
        return src.sum(0, keepdim=True)
    out = src.new_zeros((num_segments,) + tuple(src.shape[1:]))
    return out.index_add(0, ids, src)


def segment_softmax_ids(
    scores: torch.Tensor,
    ids: torch.Tensor | None,
    num_segments: int,
    mask: torch.Tensor | None = None,
    mean_one: bool = False,
) -> torch.Tensor:
    """Softmax over all entries of the same segment (cloud), per channel.

    Args:
        scores: ``(N, C)`` (one score per row) or ``(N, K, C)`` (``K`` scores per
            row, e.g. one per neighbour pair); the softmax runs over every
            entry of rows ``r`` with ``ids[r] == b`` (all ``K`` of each row),
            separately for each channel ``c``.
        ids: ``(N,)`` int64 segment of each row (see :func:`grt.packed.batch_from_offsets`);
            may be ``None`` when ``num_segments == 1``.
        num_segments: ``B``.  One segment (a single cloud run on its own) takes
            plain reductions over all entries, without the ids: the same weights
            up to rounding, in about half the kernels.
        mask: optional ``(N, K)`` bool for 3-D ``scores``: ``False`` entries
            (padding neighbours) take no part and get weight 0.
        mean_one: scale each segment's weights by its number of (unmasked)
            entries, so they average 1 instead of summing to 1.

    Returns:
        Weights of the shape of ``scores``, float32 (or float64 for float64
        input): they sum to 1 (``mean_one``: to the entry count) over each
        non-empty segment and channel.  A segment whose entries are all
        masked gets all-zero weights.
    """
    if scores.dim() not in (2, 3):
        raise ValueError(f"segment_softmax: scores must be (N, C) or (N, K, C), got shape {tuple(scores.shape)}")
    if ids is None and num_segments != 1:
        raise ValueError(f"segment_softmax: ids may be None only for one segment, got num_segments={num_segments}")
    if ids is not None and ids.shape != scores.shape[:1]:
        raise ValueError(f"segment_softmax: ids must be ({scores.shape[0]},), got {tuple(ids.shape)}")
    if ids is not None and ids.numel() and ids.device.type == "cpu" and not torch.compiler.is_compiling():
        # where the values are readable without a device sync: one segment takes no ids at all, so
        # ids naming others would otherwise be ignored, not refused
        lo, hi = int(ids.min()), int(ids.max())
        if lo < 0 or hi >= num_segments:
            raise ValueError(f"segment_softmax: ids must be in [0, num_segments={num_segments}), got values "
                             f"in [{lo}, {hi}]")
    if mask is not None and scores.dim() != 3:
        raise ValueError("segment_softmax: mask is only for (N, K, C) scores")
    # Accumulate in at least float32 (sums run over whole clouds).
    x = scores.float() if scores.dtype in (torch.float16, torch.bfloat16) else scores
    if mask is not None:
        x = torch.where(mask.unsqueeze(-1), x, float("-inf"))
    one = num_segments == 1  # a single cloud: plain reductions over all entries, no ids
    if one and x.shape[0] == 0:
        return x * 0  # empty; still part of the autograd graph
    channels = x.shape[-1]
    entry_dims = tuple(range(x.dim() - 1))  # every dim but the channels

    def per_segment_sum(t: torch.Tensor) -> torch.Tensor:  # like x -> (B, C); one segment: (C,)
        if one:
            return t.sum(dim=entry_dims)
        return segment_sum(t.sum(dim=1) if t.dim() == 3 else t, ids, num_segments)

    def per_row(t: torch.Tensor) -> torch.Tensor:  # per segment -> broadcast against x
        if one:
            return t
        t = t.index_select(0, ids)
        return t.unsqueeze(1) if x.dim() == 3 else t

    # 1. per-segment maximum (for a stable exp; the softmax is shift invariant,
    #    so no gradient needs to flow through it).
    #    The max is at least the lowest finite value, not -inf, so an
    #    all-masked segment gives exp(-inf - lowest) = 0 rather than NaN.
    lowest = torch.finfo(x.dtype).min
    with torch.no_grad():
        if one:
            seg_max = x.amax(dim=entry_dims).clamp_min(lowest)
        else:
            row_max = x.amax(dim=1) if x.dim() == 3 else x
            seg_max = x.new_full((num_segments, channels), lowest).scatter_reduce(
                0, ids.unsqueeze(-1).expand(-1, channels), row_max, "amax", include_self=True)

    # 2. exponentials (masked entries: exp(-inf) = 0) and per-segment sums.
    e = torch.exp(x - per_row(seg_max))
    seg_sum = per_segment_sum(e).clamp_min(torch.finfo(x.dtype).tiny)
    if not mean_one:
        return e / per_row(seg_sum)
    # 3. weights that average 1: e * (entries / sum) per segment, 0 for an all-masked segment
    if one:
        entries = mask.sum() if mask is not None else x.shape[0] * (x.shape[1] if x.dim() == 3 else 1)
    else:
        if mask is not None:
            rows = mask.sum(dim=1).to(x.dtype)
        else:
            rows = x.new_full((x.shape[0],), x.shape[1] if x.dim() == 3 else 1)
        entries = segment_sum(rows, ids, num_segments).unsqueeze(-1)
    return e * per_row(entries / seg_sum)


def segment_softmax(scores: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor | None = None,
                    mean_one: bool = False) -> torch.Tensor:
    """Twin of :func:`grt.ops.segment_softmax`: segments from ``offset`` (the packed layout of the rows)."""
    from ..packed import batch_from_offsets, host_readable  # grt.packed imports grt.ops

    B = offset.shape[0]
    # batch_from_offsets checks host-readable offsets (one cloud too: its end must be N)
    ids = batch_from_offsets(offset, scores.shape[0]) if B > 1 or host_readable(offset) else None
    return segment_softmax_ids(scores, None if B == 1 else ids, B, mask=mask, mean_one=mean_one)
