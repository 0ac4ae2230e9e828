"""Farthest point sampling over packed clouds (``torch.ops.grt.fps``).

Semantics (docs/ops.md): per cloud, the first sample is the cloud's first
point; each next sample is the unchosen point with the largest squared
distance to the chosen set (min-distance buffer starts at ``+inf``; distances
in the input dtype, accumulated column by column without FMA contraction so
CPU and CUDA agree bit for bit); ties go to the lowest index; a row is never
chosen twice.

NaN rule: once a point's distance to some sample is NaN (its own or the
sample's coordinates are NaN), its running distance is ``-1``: it is picked
only after every point with a real distance, and then in index order.  Rows
never repeat and all indices stay in range.

Validation lives in the C++ entry point (``csrc/checks.h``): ranks, dtypes,
devices and batch sizes always; offset values, per-cloud sample counts and the
coordinate range (``|x| <= sqrt(finfo.max / (8 D))``, so that no squared
distance overflows) on the host for CPU tensors.  For CUDA tensors the values
are trusted (no hidden synchronisation) unless ``GRT_CHECK_DEVICE_VALUES=1``
or :func:`grt.ops.set_check_device_values`; the CUDA kernel clamps
every segment into range and a cloud asked for more samples than it has
points gets ``-1`` in the surplus slots, so bad CUDA offsets never cause an
out-of-range access (too large CUDA coordinates give arbitrary, in-range rows).
"""

from __future__ import annotations

from typing import Optional

import torch

from . import _ref_sampling as _ref
from ._checks import as_offset, check_int, check_same_device, check_tensor
from ._state import reference_enabled

__all__ = ["fps", "sample_offsets"]

sample_offsets = _ref.sample_offsets
_OP = torch.ops.grt.fps.default


def _total_samples(new_offset: torch.Tensor) -> int:
    """``new_offset[-1]`` read on the host (a sync for CUDA); 0 for a malformed ``new_offset``
    (the op then reports it)."""
    if new_offset.dim() != 1 or new_offset.shape[0] == 0:
        return 0
    return int(new_offset[-1])


@torch.library.custom_op("grt::fps_read_total", mutates_args=())
def _fps_read_total(points: torch.Tensor, offset: torch.Tensor, new_offset: torch.Tensor) -> torch.Tensor:
    """``fps`` with ``num_samples = new_offset[-1]`` read inside the op: under ``torch.compile`` an op
    with a data-dependent output size (no graph break, no ``capture_scalar_outputs`` needed)."""
    return _OP(points, offset, new_offset, _total_samples(new_offset))


@_fps_read_total.register_fake
def _fps_read_total_fake(points, offset, new_offset):
    check_same_device(("points", points), ("offset", offset), ("new_offset", new_offset))
    return points.new_empty((torch.library.get_ctx().new_dynamic_size(),), dtype=torch.int64)


def fps(
    points: torch.Tensor, offset: torch.Tensor, new_offset: torch.Tensor, num_samples: Optional[int] = None
) -> torch.Tensor:
    """Farthest point sampling within each cloud.

    Args:
        points: ``(N, D)`` float32/float64 (float64: CPU and CUDA), any ``D >= 1``.
        offset: ``(B,)`` int32/int64 cumulative end row of each cloud of ``points``
            (a list or numpy array is converted to a tensor on ``points``' device).
        new_offset: ``(B,)`` same dtype: cumulative number of samples per cloud
            (e.g. from :func:`sample_offsets`); cloud ``b`` yields
            ``new_offset[b] - new_offset[b-1] <= n_b`` samples.
        num_samples: ``new_offset[-1]`` (an int or numpy integer).  If ``None``
            it is read once on the host (a synchronisation for CUDA tensors);
            under ``torch.compile(fullgraph=True)`` the output then has a
            data-dependent size (an unbacked SymInt, no graph break).  Pass it
            to avoid the read.

    Returns:
        ``idx (num_samples,)`` int64: global rows of ``points``, cloud by cloud,
        in the order chosen (``idx[new_offset[b-1]] == offset[b-1]``).
    """
    check_tensor("points", points)
    offset = as_offset("offset", offset, points)
    new_offset = as_offset("new_offset", new_offset, points, dtype=offset.dtype)  # a list takes its dtype
    if reference_enabled():
        total = _total_samples(new_offset) if num_samples is None else check_int("num_samples", num_samples)
        return _ref.fps(points, offset, new_offset, total)
    if num_samples is None:
        return _fps_read_total(points, offset, new_offset)
    return _OP(points, offset, new_offset, check_int("num_samples", num_samples))


@torch.library.register_fake("grt::fps")
def _fps_fake(points, offset, new_offset, num_samples):
    check_same_device(("points", points), ("offset", offset), ("new_offset", new_offset))
    return points.new_empty((num_samples,), dtype=torch.int64)
