"""Farthest point sampling over packed clouds (``torch.ops.grt.fps``).

Semantics (DESIGN.md §2): per cloud, the first sample is the cloud's first
point; each next sample is the unchosen point with the largest squared
distance to the chosen set (min-distance buffer starts at ``+inf``; distances
in the input dtype, accumulated column by column without FMA contraction so
CPU and CUDA agree bit for bit); ties go to the lowest index; a row is never
chosen twice.

NaN rule: once a point's distance to some sample is NaN (its own or the
sample's coordinates are NaN), its running distance is ``-1``: it is picked
only after every point with a real distance, and then in index order.  Rows
never repeat and all indices stay in range.

Validation (see :mod:`grt.ops._checks`): ranks, dtypes, devices and batch
sizes always; offset *values* and per-cloud sample counts on the host for CPU
tensors.  For CUDA tensors they are trusted (no hidden synchronisation) unless
``GRT_CHECK_DEVICE_VALUES=1``; the CUDA kernel clamps every segment into range,
and a cloud asked for more samples than it has points gets ``-1`` in the
surplus slots, so bad CUDA offsets never cause an out-of-range access.
"""

from __future__ import annotations

from typing import Optional

import torch

from . import _ref_sampling as _ref
from ._checks import check_int, check_offset, check_offset_values, check_tensor, offset_values, values_checkable
from ._state import reference_enabled

__all__ = ["fps", "sample_offsets"]

POINT_DTYPES = (torch.float32, torch.float64)


def sample_offsets(offset: torch.Tensor, ratio: float) -> torch.Tensor:
    """Offsets of the FPS samples: ``ceil(n_b * ratio)`` per cloud.

    Args:
        offset: ``(B,)`` int32/int64 cumulative end index of each cloud.
        ratio: fraction in ``(0, 1]``.

    Returns:
        ``new_offset (B,)``, same dtype and device: cumulative sample counts,
        with at least 1 sample for a non-empty cloud and 0 for an empty one.
        Computed on ``offset``'s device (no synchronisation).
    """
    return _ref.sample_offsets(offset, ratio)


def fps(
    points: torch.Tensor, offset: torch.Tensor, new_offset: torch.Tensor, num_samples: Optional[int] = None
) -> torch.Tensor:
    """Farthest point sampling within each cloud.

    Args:
        points: ``(N, D)`` float32/float64 (float64: CPU and CUDA), any ``D >= 1``.
        offset: ``(B,)`` int32/int64 cumulative end row of each cloud of ``points``.
        new_offset: ``(B,)`` same dtype: cumulative number of samples per cloud
            (e.g. from :func:`sample_offsets`); cloud ``b`` yields
            ``new_offset[b] - new_offset[b-1] <= n_b`` samples.
        num_samples: ``new_offset[-1]``.  If ``None`` it is read once on the
            host (a synchronisation for CUDA tensors); pass it to avoid that
            and inside ``torch.compile``.

    Returns:
        ``idx (num_samples,)`` int64: global rows of ``points``, cloud by cloud,
        in the order chosen (``idx[new_offset[b-1]] == offset[b-1]``).
    """
    check_tensor("points", points, ndim=2, dtypes=POINT_DTYPES)
    if points.shape[1] < 1:
        raise ValueError(f"points must have at least one coordinate column, got shape {tuple(points.shape)}")
    n = points.shape[0]
    check_offset("offset", offset, n, device=points.device)
    check_offset("new_offset", new_offset, device=points.device, batch=offset.shape[0])
    if new_offset.dtype != offset.dtype:
        raise TypeError(f"new_offset must have the dtype of offset ({offset.dtype}), got {new_offset.dtype}")
    if num_samples is None:
        num_samples = int(new_offset[-1]) if new_offset.shape[0] > 0 else 0
    check_int("num_samples", num_samples, minimum=0)
    if values_checkable(new_offset):
        new_vals = check_offset_values("new_offset", new_offset, num_samples)
        if values_checkable(offset):
            vals = offset_values(offset)
            for b in range(len(vals)):
                n_b = vals[b] - (vals[b - 1] if b else 0)
                m_b = new_vals[b] - (new_vals[b - 1] if b else 0)
                if m_b > n_b:
                    raise ValueError(
                        f"new_offset asks for more samples than points: cloud {b} has {n_b} points "
                        f"but {m_b} samples requested"
                    )
    if reference_enabled():
        return _ref.fps(points, offset, new_offset, num_samples)
    return torch.ops.grt.fps(points, offset, new_offset, num_samples)


@torch.library.register_fake("grt::fps")
def _fps_fake(points, offset, new_offset, num_samples):
    torch._check(points.dim() == 2, lambda: "points must be 2-D")
    torch._check(offset.dim() == 1 and new_offset.dim() == 1, lambda: "offsets must be 1-D")
    return points.new_empty((num_samples,), dtype=torch.int64)
