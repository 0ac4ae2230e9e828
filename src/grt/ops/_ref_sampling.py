"""Pure-PyTorch twins of the sampling ops (slow, obviously correct).

Same signatures and semantics as :func:`grt.ops.fps`, :func:`grt.ops.knn` and
:func:`grt.ops.sample_offsets` (docs/ops.md), including the NaN rules and the
coordinate range (a ``ValueError`` where squared distances could overflow):

* FPS: the running min-distance of a point whose distance to a chosen sample is
  NaN becomes ``-1`` (below every real distance, above "already chosen"), so a
  point with NaN coordinates is picked only when no other unchosen point is
  left; rows still never repeat and indices stay in range.
* kNN: a (query, ref) pair whose squared distance is NaN is never returned; its
  slot stays padding (``-1`` / ``+inf``).

Distances are accumulated column by column in the input dtype,
``d = (p0 - c0)**2; d = d + (p1 - c1)**2; ...``, the operation order of the
compiled kernels, so FPS indices agree bit for bit.
"""

from __future__ import annotations

import functools
import math
import numbers
from fractions import Fraction
from typing import Optional, Tuple

import numpy as np
import torch

from ._checks import as_offset, check_int, check_offset, check_offset_values, check_tensor, is_tracing

__all__ = ["fps", "knn", "sample_offsets", "sqdist_rows", "ratio_fraction"]

FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)

MAX_RATIO_DENOMINATOR = (1 << 31) - 1
"""Largest denominator of the fraction a sampling ratio is read as."""


def sqdist_rows(points: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Squared distances of every row of ``points (n, D)`` to ``centre (D,)`` (or
    of ``points (n, 1, D)`` to ``centre (m, D)``), summed in column order."""
    diff = points - centre
    d = diff[..., 0] * diff[..., 0]
    for c in range(1, points.shape[-1]):
        d = d + diff[..., c] * diff[..., c]
    return d


def _fraction_of(text: str) -> Tuple[int, int]:
    f = Fraction(text).limit_denominator(MAX_RATIO_DENOMINATOR)
    return f.numerator, f.denominator


#: the eager path's cache; dynamo traces :func:`_fraction_of` itself (it would only warn that it
#: skips an ``lru_cache`` wrapper, and the result is a constant of the traced graph either way)
_fraction = functools.lru_cache(maxsize=256)(_fraction_of)


def ratio_fraction(ratio) -> Tuple[int, int]:
    """The fraction ``(p, q)`` that :func:`sample_offsets` reads ``ratio`` as.

    ``ratio`` (a real number in ``(0, 1]``: Python or numpy float or int,
    :class:`fractions.Fraction`; bools refused) is taken as the decimal it
    prints as (``str(ratio)``: ``0.1`` and ``np.float32(0.1)`` are one
    tenth), then as the nearest fraction with denominator ``< 2**31``: exact
    for every ratio of up to nine decimal places; ``1/3`` gives ``(1, 3)``.
    """
    if isinstance(ratio, (bool, torch.Tensor)) or not isinstance(ratio, numbers.Real):
        raise TypeError(f"ratio must be a float, got {type(ratio).__name__}")
    if not 0.0 < float(ratio) <= 1.0:  # NaN fails too
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    return _fraction_of(str(ratio)) if torch.compiler.is_compiling() else _fraction(str(ratio))


def sample_offsets(offset: torch.Tensor, ratio: float) -> torch.Tensor:
    """Offsets of the FPS samples: ``ceil(n_b * ratio)`` per cloud, computed exactly.

    Args:
        offset: ``(B,)`` int32/int64 cumulative end index of each cloud (or a list / numpy array
            of ints, taken as a CPU tensor).
        ratio: fraction in ``(0, 1]``, read as the fraction ``p/q`` of
            :func:`ratio_fraction` (``0.1`` is exactly one tenth, so 30 points
            give 3 samples although ``30 * 0.1 == 3.0000000000000004``).

    Returns:
        ``new_offset (B,)``, same dtype and device: cumulative sample counts
        ``ceil(n_b * p / q)`` in integer arithmetic, at least 1 for a non-empty
        cloud and 0 for an empty one.  Computed on ``offset``'s device (no
        synchronisation).
    """
    p, q = ratio_fraction(ratio)
    if not isinstance(offset, torch.Tensor):  # a list / numpy array: a CPU tensor
        offset = as_offset("offset", offset, torch.empty(0))
    if offset_values := _host_offsets(offset):
        out, start, total = [], 0, 0
        for end in offset_values:
            n, start = end - start, end
            total += min(max(_ceil_ratio(n, p, q), 1), n)
            out.append(total)
        return torch.tensor(out, dtype=offset.dtype)
    ends = offset.long()
    counts = torch.diff(ends, prepend=ends.new_zeros(1))
    return torch.minimum(_ceil_ratio(counts, p, q).clamp_(min=1), counts).cumsum_(0).to(offset.dtype)


def _ceil_ratio(n, p: int, q: int):
    """``ceil(n * p / q)`` exactly, for Python ints and int64 tensors alike: with
    ``n = a q + r`` it is ``a p + ceil(r p / q)``, and ``r p < q p < 2**62``."""
    return (n // q) * p + ((n % q) * p + q - 1) // q


def _host_offsets(offset) -> list:
    """The checked values of a CPU ``offset`` as a list (read once); ``[]`` where
    they stay on the device (CUDA, tracing) or there are none."""
    check_offset("offset", offset, check_values=False)
    if offset.device.type != "cpu" or is_tracing() or offset.shape[0] == 0:
        check_offset("offset", offset)  # device values: only if the user opted in
        return []
    values = offset.tolist()
    check_offset_values("offset", values)
    return values


def coordinate_limit(dtype: torch.dtype, dims: int) -> float:
    """The largest ``|x|`` of the compiled kernels' range rule, ``sqrt(finfo.max / (8 D))``: no
    squared distance of ``D``-dimensional points within it overflows to ``+inf``."""
    return math.sqrt(torch.finfo(dtype).max / (8 * dims))


def check_coordinate_range(name: str, points: torch.Tensor) -> None:
    """The range rule of the compiled kernels: ``|x| <=`` :func:`coordinate_limit` (NaN
    ignored), so that no squared distance overflows to ``+inf``."""
    if points.numel() == 0:
        return
    limit = coordinate_limit(points.dtype, points.shape[1])
    if points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64):
        a = np.abs(points.detach().numpy())  # numpy: no operator of the model's forward on the CPU
        largest = float(a.max(initial=0.0, where=~np.isnan(a)))
    else:
        largest = float(torch.nan_to_num(points.detach().abs(), nan=0.0, posinf=math.inf).max())
    if largest > limit:
        raise ValueError(
            f"{name} has a coordinate of magnitude {largest:g}; {str(points.dtype).replace('torch.', '')} squared "
            f"distances in {points.shape[1]}-D stay finite only for |x| <= {limit:g}"
        )


def _bounds(offset: torch.Tensor):
    ends = offset.detach().to("cpu", torch.int64).tolist()
    starts = [0] + ends[:-1]
    return list(zip(starts, ends))


def fps(points: torch.Tensor, offset: torch.Tensor, new_offset: torch.Tensor, num_samples: Optional[int] = None) -> torch.Tensor:
    """Farthest point sampling, one Python loop step per sample. See :func:`grt.ops.fps`."""
    check_tensor("points", points, ndim=2, dtypes=FLOAT_DTYPES)
    check_offset("offset", offset, points.shape[0], device=points.device, check_values=True)
    check_offset("new_offset", new_offset, num_samples, device=points.device, batch=offset.shape[0], check_values=True)
    check_coordinate_range("points", points)
    out = []
    for (s, e), (ns, ne) in zip(_bounds(offset), _bounds(new_offset)):
        n, m = e - s, ne - ns
        if m > n:
            raise ValueError(f"new_offset asks for {m} samples from a cloud of {n} points")
        if m == 0:
            continue
        p = points[s:e]
        dist = torch.full((n,), math.inf, dtype=p.dtype, device=p.device)
        chosen = torch.empty(m, dtype=torch.int64, device=p.device)
        last = 0
        chosen[0] = 0
        dist[0] = -math.inf
        for i in range(1, m):
            d = sqdist_rows(p, p[last])
            d = torch.where(torch.isnan(d), torch.full_like(d, -1.0), d)
            dist = torch.minimum(dist, d)
            last = int(torch.argmax(dist))  # first maximum: ties to the lowest index
            chosen[i] = last
            dist[last] = -math.inf
        out.append(chosen + s)
    if not out:
        return torch.empty(0, dtype=torch.int64, device=points.device)
    return torch.cat(out)


def knn(
    query: torch.Tensor, query_offset: torch.Tensor, ref: torch.Tensor, ref_offset: torch.Tensor, k: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours by a dense distance matrix per cloud. See :func:`grt.ops.knn`."""
    check_tensor("query", query, ndim=2, dtypes=FLOAT_DTYPES)
    check_tensor("ref", ref, ndim=2, dtypes=(query.dtype,), device=query.device, shape=(None, query.shape[1]))
    check_int("k", k, minimum=1)
    check_offset("query_offset", query_offset, query.shape[0], device=query.device, check_values=True)
    check_offset("ref_offset", ref_offset, ref.shape[0], device=query.device, batch=query_offset.shape[0], check_values=True)
    check_coordinate_range("query", query)
    check_coordinate_range("ref", ref)
    m = query.shape[0]
    idx = torch.full((m, k), -1, dtype=torch.int64, device=query.device)
    dist2 = torch.full((m, k), math.inf, dtype=query.dtype, device=query.device)
    for (qs, qe), (rs, re) in zip(_bounds(query_offset), _bounds(ref_offset)):
        if qe == qs or re == rs:
            continue
        with torch.no_grad():  # the order only; the chosen distances are recomputed below
            d = sqdist_rows(query[qs:qe, None, :], ref[rs:re])  # (mq, nr)
        nan = torch.isnan(d)
        # Order: valid pairs by (distance, column); NaN pairs last (then dropped).
        order = torch.sort(torch.where(nan, torch.full_like(d, math.inf), d), dim=1, stable=True).indices
        order = torch.gather(order, 1, torch.sort(torch.gather(nan, 1, order).to(torch.int8), dim=1, stable=True).indices)
        kk = min(k, re - rs)
        top = order[:, :kk]
        top_nan = torch.gather(nan, 1, top)
        # the chosen pairs' distances, differentiable, NaN pairs zeroed before the square (their
        # gradient would be 0 * NaN); the same formula as d, so the same values
        diff = torch.where(top_nan[..., None], 0.0, query[qs:qe, None, :] - ref[rs + top])
        top_d = sqdist_rows(diff, torch.zeros_like(diff[:1, :1]))
        idx[qs:qe, :kk] = torch.where(top_nan, torch.full_like(top, -1), top + rs)
        dist2[qs:qe, :kk] = torch.where(top_nan, torch.full_like(top_d, math.inf), top_d)
    return idx, dist2
