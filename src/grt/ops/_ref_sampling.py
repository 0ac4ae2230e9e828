"""Pure-PyTorch twins of the sampling ops (slow, obviously correct).

Same signatures and semantics as :func:`grt.ops.fps`, :func:`grt.ops.knn` and
:func:`grt.ops.sample_offsets` (DESIGN.md §2), including the NaN rules:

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

import math
from typing import Optional, Tuple

import torch

from ._checks import check_offset, check_tensor, check_int

__all__ = ["fps", "knn", "sample_offsets", "sqdist_rows"]

FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)


def sqdist_rows(points: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Squared distances of every row of ``points (n, D)`` to ``centre (D,)`` (or
    of ``points (n, 1, D)`` to ``centre (m, D)``), summed in column order."""
    diff = points - centre
    d = diff[..., 0] * diff[..., 0]
    for c in range(1, points.shape[-1]):
        d = d + diff[..., c] * diff[..., c]
    return d


def sample_offsets(offset: torch.Tensor, ratio: float) -> torch.Tensor:
    """``new_offset`` with ``ceil(n_b * ratio)`` samples per cloud (>= 1 if ``n_b > 0``, 0 if empty).

    ``offset (B,)`` int32/int64 -> ``(B,)`` same dtype and device.  The count
    is computed in float64 (``ceil(n_b * ratio - 1e-6)``, so that float64
    rounding of the product does not add a sample), clamped to ``[1, n_b]`` for non-empty clouds.
    """
    check_offset("offset", offset)
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)):
        raise TypeError(f"ratio must be a float, got {type(ratio).__name__}")
    if not (0.0 < float(ratio) <= 1.0) or math.isnan(float(ratio)):
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    counts = torch.diff(offset, prepend=offset.new_zeros(1)).to(torch.float64)
    # the 1e-6 absorbs float64 rounding of the product (700 * 0.1 = 70.00000000000001)
    new = torch.ceil(counts * float(ratio) - 1e-6)
    new = torch.minimum(torch.clamp(new, min=1.0), counts)  # 0 for empty clouds
    return torch.cumsum(new.to(torch.int64), 0).to(offset.dtype)


def _bounds(offset: torch.Tensor):
    ends = offset.detach().to("cpu", torch.int64).tolist()
    starts = [0] + ends[:-1]
    return list(zip(starts, ends))


def fps(points: torch.Tensor, offset: torch.Tensor, new_offset: torch.Tensor, num_samples: Optional[int] = None) -> torch.Tensor:
    """Farthest point sampling, one Python loop step per sample. See :func:`grt.ops.fps`."""
    check_tensor("points", points, ndim=2, dtypes=FLOAT_DTYPES)
    check_offset("offset", offset, points.shape[0], device=points.device, check_values=True)
    check_offset("new_offset", new_offset, num_samples, device=points.device, batch=offset.shape[0], check_values=True)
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
    m = query.shape[0]
    idx = torch.full((m, k), -1, dtype=torch.int64, device=query.device)
    dist2 = torch.full((m, k), math.inf, dtype=query.dtype, device=query.device)
    for (qs, qe), (rs, re) in zip(_bounds(query_offset), _bounds(ref_offset)):
        if qe == qs or re == rs:
            continue
        d = sqdist_rows(query[qs:qe, None, :], ref[rs:re])  # (mq, nr)
        nan = torch.isnan(d)
        # Order: valid pairs by (distance, column); NaN pairs last (then dropped).
        order = torch.sort(torch.where(nan, torch.full_like(d, math.inf), d), dim=1, stable=True).indices
        order = torch.gather(order, 1, torch.sort(torch.gather(nan, 1, order).to(torch.int8), dim=1, stable=True).indices)
        kk = min(k, re - rs)
        top = order[:, :kk]
        top_d = torch.gather(d, 1, top)
        top_nan = torch.gather(nan, 1, top)
        idx[qs:qe, :kk] = torch.where(top_nan, torch.full_like(top, -1), top + rs)
        dist2[qs:qe, :kk] = torch.where(top_nan, torch.full_like(top_d, math.inf), top_d)
    return idx, dist2
