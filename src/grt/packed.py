"""Packed point clouds: the layout every grt module and op takes, and conversions to other layouts.

A packed batch holds ``B`` clouds in ``N`` rows (``docs/ops.md``, "Packed clouds"):
``points (N, D)`` float, ``features (N, C)``, and ``offset (B,)`` int32/int64,
the cumulative END row of each cloud with no leading zero -- cloud ``b`` is rows
``[offset[b-1], offset[b])`` (``offset[-1]`` read as 0), ``offset[-1] == N``;
an empty cloud repeats the previous value.

* per-row cloud ids (PyG's sorted ``batch`` vector): :func:`batch_from_offsets`,
  :func:`offsets_from_batch`; the first rows of every cloud: :func:`cloud_prefix_rows`;
* padded ``(B, P, ...)`` tensors with ``lengths`` (pytorch3d's layout):
  :func:`padded_from_packed`, :func:`packed_from_padded`;
* gathers over a kNN index with ``-1`` padding: :func:`gather_rows`,
  :func:`relative_positions`;
* the check of a packed input at a module boundary: :func:`check_packed`,
  :func:`check_neighbors`.

Torch only (no ``grt.ops`` / ``grt.nn`` import), so ``grt.data`` uses it too.
Values are read on the host only where that is free (CPU tensors, host lists;
never while ``torch.compile`` / ``torch.export`` trace): CUDA inputs are
trusted there, as the ops trust them (``docs/ops.md``, "Validation").
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "batch_from_offsets",
    "cloud_prefix_rows",
    "offsets_from_batch",
    "padded_from_packed",
    "packed_from_padded",
    "gather_rows",
    "relative_positions",
    "check_packed",
    "check_neighbors",
    "host_readable",
]

_INDEX_DTYPES = (torch.int32, torch.int64)


def host_readable(t: torch.Tensor) -> bool:
    """Whether ``t``'s values can be read without a device sync: a CPU tensor, not while tracing."""
    return t.device.type == "cpu" and not torch.compiler.is_compiling()


def _as_index_tensor(name: str, x, device=None) -> torch.Tensor:
    """A tensor, list or numpy array of integers as a tensor (lists and arrays: int64 on ``device``)."""
    if not isinstance(x, torch.Tensor):
        if not isinstance(x, (list, tuple, np.ndarray)):
            raise TypeError(f"{name} must be a torch.Tensor, list or numpy array of ints, got {type(x).__name__}")
        arr = np.asarray(x)
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"{name} must hold integers, got {arr.dtype} values")
        x = torch.as_tensor(arr.astype(np.int64), device=device)
    if x.dtype == torch.bool or x.is_floating_point() or x.is_complex():
        raise TypeError(f"{name} must be an integer tensor, got {x.dtype}")
    return x


# --------------------------------------------------------------------------- ids and offsets


def batch_from_offsets(offset, num_rows: int | None = None) -> torch.Tensor:
    """Cloud index of every row: ``batch (N,)`` int64, ``batch[r] = b`` for ``offset[b-1] <= r < offset[b]``.

    Args:
        offset: ``(B,)`` cumulative end rows (tensor, list or numpy array).
        num_rows: ``N``.  Given, the call costs two kernels and no host sync;
            ``None`` reads ``offset[-1]`` (a sync for CUDA tensors).

    Empty clouds own no row.  The inverse of :func:`offsets_from_batch`.  Host-readable offsets
    (lists, arrays, CPU tensors) are checked: 1-D, non-negative, non-decreasing, and ending at
    ``num_rows`` when it is given (``ValueError`` otherwise, where a row would get a wrong cloud).
    """
    offset = _as_index_tensor("offset", offset)
    if offset.dim() != 1:
        raise ValueError(f"offset must be a 1-D tensor of cumulative end rows, got shape {tuple(offset.shape)}")
    if host_readable(offset):
        vals = offset.tolist()
        _check_offset_values("offset", vals, (vals[-1] if vals else 0) if num_rows is None else num_rows)
    if num_rows is None:
        num_rows = int(offset[-1]) if offset.numel() else 0
    rows = torch.arange(num_rows, device=offset.device, dtype=offset.dtype)
    # the number of cloud ends <= r is the cloud that owns row r
    return torch.searchsorted(offset, rows, right=True)


def filler_points(count: int, dim: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """``(count, dim)`` distinct points on a 1 m grid, 32 to a row (z and higher coordinates 0): the
    rows of a filler cloud that pads a batch to a fixed size (``grt.Predictor``'s buckets,
    :func:`grt.nn.model.pad_to_bucket`).  Distinct, so its kNN and FPS have no degenerate ties."""
    i = torch.arange(count, dtype=torch.float32, device=device)
    pts = torch.zeros(count, dim, dtype=dtype, device=device)
    pts[:, 0] = i % 32
    pts[:, 1] = torch.div(i, 32, rounding_mode="floor")
    return pts


def cloud_prefix_rows(offset: torch.Tensor, new_offset: torch.Tensor, num_rows: int) -> torch.Tensor:
    """Rows of the first ``m_b = new_offset[b] - new_offset[b-1]`` points of every cloud: ``(M,)`` int64.

    ``offset`` and ``new_offset`` are the ``(B,)`` end rows of the same clouds before and after a
    sampling with ``m_b <= n_b``; ``num_rows`` is ``M = new_offset[-1]``.  Cloud by cloud, in row
    order: ``offset[b-1] + 0, 1, ..., m_b - 1``.  One cloud: ``arange(M)`` (eager); otherwise a
    handful of kernels, no host sync.  Nothing is checked (the network's levels call it).

    Why the network needs it: the points of an FPS sample, in the order FPS chose them, are their
    own farthest point sampling.  FPS starts at a cloud's first row and takes each next row as the
    farthest from those chosen (ties to the lower row); on the sample, the first ``t`` rows are
    the ``t`` rows chosen first, the next row chosen from all points was among the sample's
    remaining rows and beats them with the same distances, and it is the lowest of them.  So
    ``grt.ops.fps`` of a level made by ``grt.ops.fps`` returns this prefix, bit for bit (NaN rows
    too: they come last, in row order, on both).
    """
    device = offset.device
    if offset.shape[0] <= 1 and not torch.compiler.is_compiling():  # no guard on B while tracing
        return torch.arange(num_rows, device=device, dtype=torch.int64)
    rows = torch.arange(num_rows, device=device, dtype=new_offset.dtype)
    cloud = torch.searchsorted(new_offset, rows, right=True)
    # start of cloud b before minus start after: (offset - new_offset)[b - 1], 0 for the first cloud
    # (entry b of the difference with a 0 in front: no slice of B - 1 entries, so no guard on B)
    shift = torch.nn.functional.pad(offset.to(torch.int64) - new_offset.to(torch.int64), (1, 0))
    return rows.to(torch.int64) + shift.index_select(0, cloud)


def offsets_from_batch(batch, num_clouds: int | None = None) -> torch.Tensor:
    """``offset (B,)`` int64 from a sorted per-row cloud index ``batch (N,)`` (PyG's layout).

    Args:
        batch: ``(N,)`` non-negative, non-decreasing ints (tensor, list or numpy array).
        num_clouds: ``B``; ``None`` takes ``batch.max() + 1`` (0 for an empty
            ``batch``).  Trailing empty clouds need ``num_clouds``.

    ``batch`` is checked (sorted, non-negative, ``< num_clouds``) with one host
    read: free for CPU tensors, one sync for CUDA tensors.  Raises
    :class:`ValueError` naming ``batch`` otherwise.
    """
    batch = _as_index_tensor("batch", batch)
    if batch.dim() != 1:
        raise ValueError(f"batch must be a 1-D tensor of per-row cloud ids, got shape {tuple(batch.shape)}")
    if num_clouds is not None and (isinstance(num_clouds, bool) or int(num_clouds) != num_clouds or num_clouds < 0):
        raise ValueError(f"num_clouds must be a non-negative int, got {num_clouds!r}")
    if batch.numel():
        unsorted, lo, hi = torch.stack([(batch[1:] < batch[:-1]).any().to(batch.dtype), batch.min(),
                                        batch.max()]).tolist()
        if unsorted:
            raise ValueError("batch must be sorted (non-decreasing cloud ids: the rows of each cloud "
                             "contiguous); sort the rows first, e.g. order = batch.argsort(stable=True)")
        if lo < 0:
            raise ValueError(f"batch must hold non-negative cloud ids, got {lo}")
        if num_clouds is not None and hi >= num_clouds:
            raise ValueError(f"batch holds cloud id {hi} but num_clouds={num_clouds}")
        num_clouds = hi + 1 if num_clouds is None else num_clouds
    num_clouds = 0 if num_clouds is None else int(num_clouds)
    clouds = torch.arange(num_clouds, device=batch.device, dtype=batch.dtype)
    # offset[b] = number of rows whose cloud id is <= b
    return torch.searchsorted(batch, clouds, right=True)


# --------------------------------------------------------------------------- padded layout


def padded_from_packed(x: torch.Tensor, offset, max_len: int | None = None, fill: float = 0.0):
    """Packed rows ``x (N, ...)`` -> ``(padded (B, P, ...), lengths (B,) int64)`` (pytorch3d's layout).

    ``padded[b, :lengths[b]]`` are cloud ``b``'s rows in order; the rest holds
    ``fill``.  ``P = max_len``, or the longest cloud when ``None`` (one host
    read of the lengths, a sync for CUDA tensors).  ``max_len`` must be at
    least the longest cloud (checked where the offsets are host-readable).
    Differentiable in ``x``.  The inverse of :func:`packed_from_padded`.
    """
    if not isinstance(x, torch.Tensor) or x.dim() < 1:
        raise ValueError(f"x must be a tensor with rows (N, ...), got {type(x).__name__}")
    offset = _check_offset_arg("offset", offset, x.shape[0], x.device)
    lengths = torch.diff(offset.long(), prepend=offset.new_zeros(1, dtype=torch.int64))
    longest = max(lengths.tolist(), default=0) if host_readable(lengths) else None
    if max_len is None:
        max_len = longest if longest is not None else (int(lengths.max()) if lengths.numel() else 0)
    elif longest is not None and max_len < longest:
        raise ValueError(f"max_len={max_len} is shorter than the longest cloud ({longest} rows)")
    ids = batch_from_offsets(offset, x.shape[0])
    pos = torch.arange(x.shape[0], device=x.device) - (offset.long() - lengths).index_select(0, ids)
    padded = x.new_full((offset.shape[0], max_len) + tuple(x.shape[1:]), fill)
    return padded.index_put((ids, pos), x), lengths


def packed_from_padded(x: torch.Tensor, lengths):
    """Padded ``x (B, P, ...)`` with ``lengths (B,)`` -> ``(packed (N, ...), offset (B,) int64)``.

    Row ``j < lengths[b]`` of cloud ``b`` becomes a packed row; the padding is
    dropped.  ``lengths`` (tensor, list or numpy array) is read on the host
    (a sync for CUDA tensors) and checked: ``0 <= lengths[b] <= P``.
    Differentiable in ``x``.  The inverse of :func:`padded_from_packed`.
    """
    if not isinstance(x, torch.Tensor) or x.dim() < 2:
        raise ValueError(f"x must be a padded (B, P, ...) tensor, got "
                         f"{tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}")
    lengths = _as_index_tensor("lengths", lengths, x.device)
    b, p = x.shape[:2]
    if lengths.shape != (b,):
        raise ValueError(f"lengths must be ({b},), one length per cloud of x {tuple(x.shape)}, "
                         f"got shape {tuple(lengths.shape)}")
    vals = lengths.tolist()
    bad = [n for n in vals if not 0 <= n <= p]
    if bad:
        raise ValueError(f"lengths must lie in [0, P={p}], got {bad[0]}")
    lengths = lengths.to(device=x.device, dtype=torch.int64)
    keep = torch.arange(p, device=x.device) < lengths.unsqueeze(1)
    return x[keep], torch.cumsum(lengths, 0)


# --------------------------------------------------------------------------- gathers


def flat_rows(idx: torch.Tensor) -> torch.Tensor:
    """An ``(M, K)`` index with ``-1`` padding as the flat ``(M K,)`` rows that :func:`gather_rows`
    reads (padding at row 0)."""
    return idx.clamp_min(0).reshape(-1)


def gather_rows(x: torch.Tensor, idx: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """``x[idx]`` for an ``(M, K)`` index with ``-1`` padding: ``(M, K, ...)``; padded entries hold ``x[0]``
    (callers mask them or pass them to an op that skips them).  ``x`` needs a row when ``idx`` is non-empty.
    ``rows``: ``flat_rows(idx)``, when computed once for several gathers."""
    return x.index_select(0, flat_rows(idx) if rows is None else rows).view(idx.shape + x.shape[1:])


def relative_positions(query_points: torch.Tensor, ref_points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``r[i, j] = p_i - p_idx[i,j]`` ``(M, K, D)``; where ``idx[i, j] == -1``, ``p_i - ref_points[0]``
    (finite, to be masked or skipped by the caller)."""
    return query_points.unsqueeze(1) - gather_rows(ref_points, idx)


# --------------------------------------------------------------------------- checks


def _check_offset_arg(name: str, offset, n: int, device) -> torch.Tensor:
    """``offset`` as a 1-D int32/int64 tensor on ``device`` (lists and numpy arrays converted to int64);
    its values checked where host-readable."""
    host = None
    if not isinstance(offset, torch.Tensor):
        host = list(np.asarray(offset).reshape(-1))
        offset = _as_index_tensor(name, offset, device)
    if offset.dim() != 1 or offset.dtype not in _INDEX_DTYPES:
        raise ValueError(f"{name} must be a 1-D int32/int64 tensor of cumulative end rows, got shape "
                         f"{tuple(offset.shape)} and dtype {offset.dtype}")
    if offset.device != device:
        raise ValueError(f"{name} is on {offset.device} but the points are on {device}")
    vals = [int(v) for v in host] if host is not None else offset.tolist() if host_readable(offset) else None
    if vals is not None:
        _check_offset_values(name, vals, n)
    return offset


def _check_offset_values(name: str, vals: list, n: int) -> None:
    if not vals:
        if n:
            raise ValueError(f"{name} is empty (no clouds) but there are {n} points")
        return
    hint = (f"; {name} looks like a per-point batch vector: convert it with grt.packed.offsets_from_batch"
            if len(vals) == n > 1 and vals[0] == 0 else "")
    if vals[0] < 0:
        raise ValueError(f"{name} must be non-negative cumulative end rows, got {name}[0] = {vals[0]}{hint}")
    for i in range(1, len(vals)):
        if vals[i] < vals[i - 1]:
            raise ValueError(f"{name} must be non-decreasing (cumulative end row of each cloud), got "
                             f"{name}[{i}] = {vals[i]} < {name}[{i - 1}] = {vals[i - 1]}{hint}")
    if vals[-1] != n:
        raise ValueError(f"{name}[-1] must equal the number of points N={n}, got {vals[-1]}{hint}")


def check_packed(name: str, points: torch.Tensor, features: torch.Tensor | None, offset,
                 point_dim: int | None = None, channels: int | None = None, *,
                 offset_name: str = "offset", dtype: torch.dtype | None = None) -> torch.Tensor:
    """Check a packed input at a module boundary; returns ``offset`` as a tensor on the points' device.
    ``features=None``: the points and offset only (a module's geometry step).  ``dtype``: the
    module's parameters' dtype, which ``features`` must have (:func:`check_feature_dtype`; the
    points may have either float dtype: the modules cast the geometry they feed to a layer).

    Shapes, dtypes and devices always; the offset values (non-negative,
    non-decreasing, ``offset[-1] == N``) where host-readable (CPU tensors,
    lists, numpy arrays; never a CUDA sync).  Messages start with ``name``
    (the module) and name the user's argument (``offset_name``).
    """
    if not isinstance(points, torch.Tensor) or not isinstance(features, (torch.Tensor, type(None))):
        raise TypeError(f"{name}: points and features must be torch.Tensors, got "
                        f"{type(points).__name__} and {type(features).__name__}")
    if points.dim() != 2 or points.shape[1] < 2:
        raise ValueError(f"{name}: points must be (N, D) with D >= 2, got shape {tuple(points.shape)}")
    if point_dim is not None and points.shape[1] != point_dim:
        raise ValueError(f"{name}: points has D={points.shape[1]} coordinates but the module was built "
                         f"with point_dim={point_dim}")
    if points.dtype not in (torch.float32, torch.float64):  # what fps and knn take (also under autocast)
        raise TypeError(f"{name}: points must be float32 or float64, got {points.dtype}")
    if features is not None:
        _check_packed_features(name, points, features, channels, dtype)
    try:
        return _check_offset_arg(offset_name, offset, points.shape[0], points.device)
    except (TypeError, ValueError) as e:
        raise type(e)(f"{name}: {e}") from None


def _check_packed_features(name: str, points: torch.Tensor, features: torch.Tensor, channels: int | None,
                           dtype: torch.dtype | None) -> None:
    if features.dim() != 2 or features.shape[0] != points.shape[0]:
        raise ValueError(f"{name}: features must be (N, C) with N={points.shape[0]} rows like points, "
                         f"got shape {tuple(features.shape)}")
    if channels is not None and features.shape[1] != channels:
        raise ValueError(f"{name}: features has C={features.shape[1]} channels, expected {channels}")
    if not features.is_floating_point():
        raise TypeError(f"{name}: features must be a float tensor, got {features.dtype}")
    if features.device != points.device:
        raise ValueError(f"{name}: points ({points.device}) and features ({features.device}) must be on one device")
    check_feature_dtype(name, features, dtype)


def check_feature_dtype(name: str, features: torch.Tensor, dtype: torch.dtype | None, arg: str = "features") -> None:
    """``features`` must have the module's parameter ``dtype`` (if given), unless autocast is on for its
    device and neither is float64 (autocast casts every other float dtype, but leaves float64 as it is)."""
    if dtype is not None and features.dtype != dtype and (
            not torch.is_autocast_enabled(features.device.type) or torch.float64 in (features.dtype, dtype)):
        raise TypeError(f"{name}: {arg} has dtype {features.dtype} but the module's parameters are {dtype} "
                        f"(convert one to the other, e.g. {arg}.to({dtype}); autocast casts any other "
                        f"float dtype but float64)")


def check_neighbors(name: str, neighbors, offset: torch.Tensor, num_rows: int, *, check_values: bool = True) -> None:
    """A user-supplied ``(N, K)`` int64 kNN index: every entry ``-1`` or a row of the query's own cloud.

    Shape, dtype and device always; with ``check_values`` the values too, where
    host-readable (CPU, not tracing).  On CUDA they are trusted like the ops'
    indices: the attention kernel skips an out-of-range row like ``-1``, and a
    row of another cloud is used as given.
    """
    if not isinstance(neighbors, torch.Tensor) or neighbors.dim() != 2 or neighbors.shape[0] != num_rows \
            or neighbors.dtype != torch.int64:
        desc = (f"shape {tuple(neighbors.shape)} and dtype {neighbors.dtype}" if isinstance(neighbors, torch.Tensor)
                else type(neighbors).__name__)
        raise ValueError(f"{name}: neighbors must be an (N={num_rows}, k) int64 tensor, got {desc}")
    if neighbors.device != offset.device:
        raise ValueError(f"{name}: neighbors is on {neighbors.device} but the points are on {offset.device}")
    if not check_values or not host_readable(neighbors) or neighbors.numel() == 0:
        return
    if bool(((neighbors < -1) | (neighbors >= num_rows)).any()):
        raise ValueError(f"{name}: neighbors must be -1 or a row in [0, N={num_rows}), got values in "
                         f"[{int(neighbors.min())}, {int(neighbors.max())}]")
    ids = batch_from_offsets(offset, num_rows)
    foreign = (neighbors >= 0) & (gather_rows(ids, neighbors) != ids.unsqueeze(1))
    if bool(foreign.any()):
        row, col = foreign.nonzero()[0].tolist()
        j = int(neighbors[row, col])
        raise ValueError(f"{name}: neighbors[{row}, {col}] = {j} is a row of cloud {int(ids[j])}, "
                         f"not of the query's cloud {int(ids[row])}")
