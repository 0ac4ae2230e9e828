"""Attentive downsampling (ADS) and upsampling (AUS), paper Sec. III-D/E, with
their ablation substitutes (Point Transformer's kNN max pooling and
inverse-distance interpolation).

All modules work on packed clouds: ``points (N, D)`` float, ``features (N, C)``,
``offset (B,)`` int32/int64 cumulative end rows, or a list / numpy array of
them (``docs/ops.md``, "Packed clouds"; :mod:`grt.packed`).  Padding
neighbours (knn's ``-1``, when a cloud has fewer points than ``k``) take no
part in any sum, softmax or maximum.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from .. import ops
from ..ops._ref_sampling import ratio_fraction
from ..packed import (check_feature_dtype, check_neighbors as check_neighbors_index, check_packed, flat_rows,
                      gather_rows, host_readable)
from .attention import FCNormGELU, check_dims, check_neighbor_count
from .linear import NarrowLinear

__all__ = ["AttentiveDownsampling", "AttentiveUpsampling", "LocalAreas", "UpAreas"]


class LocalAreas(NamedTuple):
    """What :meth:`AttentiveDownsampling.local_areas` computes from positions alone: the ``(M, D)``
    centres, their ``(M, k)`` kNN rows among the input points (``-1`` padding), the ``(B,)``
    offset of the centres, and for the gathers: ``rows``, the index flattened with padding at row
    0 ``(M k,)``, and ``valid``, ``idx >= 0`` ``(M, k)``."""

    centres: torch.Tensor
    idx: torch.Tensor
    new_offset: torch.Tensor
    rows: torch.Tensor
    valid: torch.Tensor


class UpAreas(NamedTuple):
    """What :meth:`AttentiveUpsampling.local_areas` computes from positions alone: the ``(N, k)`` kNN
    rows of the fine points among the coarse ones (``-1`` padding), their squared distances, in
    ``"attentive"`` mode the scores' position term ``(N, k, out_dim)`` (else ``None``), and
    ``rows`` and ``valid`` as :class:`LocalAreas` has them."""

    idx: torch.Tensor
    dist2: torch.Tensor
    pos: torch.Tensor | None
    rows: torch.Tensor
    valid: torch.Tensor


def _fc_norm_gelu(in_dim: int, out_dim: int) -> FCNormGELU:
    # The FC before a LayerNorm carries no bias (the norm's shift replaces it);
    # this also makes the block invariant to the scale of its input, which
    # matters after sums of cloud-normalised attention weights.
    return FCNormGELU(in_dim, out_dim)


class AttentiveDownsampling(nn.Module):
    """Attentive downsampling: FPS centres, each gathering its kNN with cloud-normalised attention.

    ``mode="attentive"`` (the paper's ADS):
        ``s_j = W_f [x_j, p_j]`` per input point (``W_f: (C + D) -> C``);
        ``a_j = n_b * softmax`` of ``s_j`` over all ``n_b`` points of ``j``'s cloud, per channel
        (see the note below on the factor ``n_b``);
        ``y_i = sum_{j in kNN(i)} a_j * x_j`` for every FPS centre ``i``;
        output ``GELU(LN(FC(y_i)))`` with ``FC: C -> out_dim``.
    ``mode="maxpool"`` (Point Transformer's TransitionDown, the ablation):
        ``y_i = max_{j in kNN(i)} GELU(LN(FC([p_j - p_i, x_j])))``.

    Note on ``n_b``: the paper normalises the weights over the whole cloud
    (a softmax, summing to 1).  The following bias-free FC + LayerNorm is
    invariant to a per-cloud positive factor, so weights that *average* 1
    (softmax times the cloud's point count) give the same output up to
    LayerNorm's ``eps``, but keep ``y`` O(1) whatever the cloud size (with a
    plain softmax ``y`` shrinks like ``k / n_b`` and falls below ``eps`` for
    large clouds).

    Args:
        in_dim: input channels ``C``.
        out_dim: output channels.
        num_neighbors: ``k`` of the kNN around each centre (paper: ``N_d = 9``).
        ratio: fraction of each cloud's points kept (``ceil(n * ratio)``, at
            least 1 for a non-empty cloud; see ``grt.ops.sample_offsets``).
        mode: ``"attentive"`` or ``"maxpool"``.
        point_dim: ``D``.

    ``forward(points (N, D), features (N, in_dim), offset (B,), *, new_offset=None, num_samples=None,
    sample_idx=None, neighbors=None, check_neighbors=True, areas=None) -> (points (M, D), features (M, out_dim),
    offset (B,))`` of the sampled centres, ``M = new_offset[-1]``.  ``areas``: :meth:`local_areas` of the
    same arguments, computed ahead (the positions-only part: centres and their kNN); given, the
    sampling arguments are not used.  ``new_offset`` (from
    ``grt.ops.sample_offsets``) and the int ``num_samples`` may be passed in
    when known; otherwise ``M`` is read back from the device once (the one host
    sync of this module).

    ``sample_idx``: the ``(M,)`` int64 rows of the centres, cloud by cloud, as
    ``grt.ops.fps(points, offset, new_offset)`` would return them; given, FPS
    is skipped.  The network passes ``grt.packed.cloud_prefix_rows`` from the
    second ADS on: the points of an FPS sample are their own FPS, so this is
    the FPS result bit for bit.  Its shape, dtype and device are checked, its
    values are not.

    ``neighbors``: the self-kNN of the input points as ``grt.ops.knn(points,
    offset, points, offset, k2)`` returns it, with ``k2 >= num_neighbors``
    (the index a GTB on the same points has computed).  The centres are input
    points, and kNN rows are sorted by (distance, row), so the first
    ``num_neighbors`` entries of a centre's row are exactly its kNN among the
    input points: the module takes them instead of running its own kNN
    (the network does this at every level; the result is the same, bit for
    bit).  Its shape, dtype and device are always checked; with
    ``check_neighbors`` (and CPU tensors) the rows' clouds too, but not the
    order: an index not made by ``grt.ops.knn`` gives other neighbourhoods.
    """

    def __init__(self, in_dim: int, out_dim: int, num_neighbors: int = 9, ratio: float = 0.5,
                 mode: str = "attentive", *, point_dim: int = 2):
        super().__init__()
        if mode not in ("attentive", "maxpool"):
            raise ValueError(f"AttentiveDownsampling: mode must be 'attentive' or 'maxpool', got {mode!r}")
        try:  # the rule sample_offsets reads the ratio by: a real number in (0, 1], bools refused
            ratio_fraction(ratio)
        except (TypeError, ValueError) as e:
            raise type(e)(f"AttentiveDownsampling: {e}") from None
        num_neighbors = check_neighbor_count("AttentiveDownsampling", num_neighbors)
        in_dim, out_dim = check_dims("AttentiveDownsampling", in_dim=in_dim, out_dim=out_dim)
        (point_dim,) = check_dims("AttentiveDownsampling", minimum=2, point_dim=point_dim)
        self.in_dim, self.out_dim, self.num_neighbors = in_dim, out_dim, num_neighbors
        self.ratio, self.mode, self.point_dim = ratio, mode, point_dim
        if mode == "attentive":
            self.score = nn.Linear(in_dim + point_dim, in_dim)
            self.proj = _fc_norm_gelu(in_dim, out_dim)
        else:
            self.proj = _fc_norm_gelu(point_dim + in_dim, out_dim)

    def extra_repr(self) -> str:
        return (f"in_dim={self.in_dim}, out_dim={self.out_dim}, num_neighbors={self.num_neighbors}, "
                f"ratio={self.ratio}, mode={self.mode!r}, point_dim={self.point_dim}")

    def local_areas(self, points: torch.Tensor, offset: torch.Tensor, *, new_offset: torch.Tensor | None = None,
                    num_samples: int | None = None, sample_idx: torch.Tensor | None = None,
                    neighbors: torch.Tensor | None = None, check_neighbors: bool = True) -> LocalAreas:
        """The geometry of :meth:`forward` (arguments as there, no features): the FPS centres and
        their kNN among ``points``, as a :class:`LocalAreas` to pass to ``forward(..., areas=)``.
        It reads positions only, so the network computes it ahead, beside the features' work."""
        offset = check_packed("AttentiveDownsampling", points, None, offset, self.point_dim, None)
        return self._areas(points, offset, new_offset, num_samples, sample_idx, neighbors, check_neighbors)

    def _areas(self, points, offset, new_offset, num_samples, sample_idx, neighbors, check_neighbors) -> LocalAreas:
        name = "AttentiveDownsampling"
        if neighbors is not None:
            check_neighbors_index(name, neighbors, offset, points.shape[0], check_values=check_neighbors)
            if neighbors.shape[1] < self.num_neighbors:
                raise ValueError(f"{name}: neighbors has {neighbors.shape[1]} columns, fewer than "
                                 f"num_neighbors={self.num_neighbors}")
        # farthest point sampling picks the centres of each cloud
        if new_offset is None:
            new_offset = ops.sample_offsets(offset, self.ratio)
        if sample_idx is None:
            centre_idx = ops.fps(points, offset, new_offset, num_samples)
        elif not isinstance(sample_idx, torch.Tensor) or sample_idx.dim() != 1 or sample_idx.dtype != torch.int64 \
                or sample_idx.device != points.device \
                or (isinstance(num_samples, int) and sample_idx.shape[0] != num_samples):
            got = (f"shape {tuple(sample_idx.shape)}, {sample_idx.dtype} on {sample_idx.device}"
                   if isinstance(sample_idx, torch.Tensor) else type(sample_idx).__name__)
            raise ValueError(f"{name}: sample_idx must be the (M={num_samples},) int64 rows of the centres "
                             f"on {points.device}, got {got}")
        else:
            centre_idx = sample_idx
        centres = points.index_select(0, centre_idx)
        # local areas: the k nearest input points of every centre, same cloud; a centre is an input
        # point, so these are the first k of its row in the points' own kNN index when one is given
        if neighbors is None:
            idx, _ = ops.knn(centres, new_offset, points, offset, self.num_neighbors)
        else:
            idx = neighbors.index_select(0, centre_idx)[:, :self.num_neighbors]
        return LocalAreas(centres, idx, new_offset, flat_rows(idx), idx >= 0)

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor, *,
                new_offset: torch.Tensor | None = None, num_samples: int | None = None,
                sample_idx: torch.Tensor | None = None, neighbors: torch.Tensor | None = None,
                check_neighbors: bool = True, areas: LocalAreas | None = None):
        name = "AttentiveDownsampling"
        offset = check_packed(name, points, features, offset, self.point_dim, self.in_dim,
                              dtype=self.proj[0].weight.dtype)
        if areas is None:
            areas = self._areas(points, offset, new_offset, num_samples, sample_idx, neighbors, check_neighbors)
        elif not isinstance(areas, LocalAreas) or areas.idx.shape[1:] != (self.num_neighbors,):
            raise ValueError(f"{name}: areas must be this module's local_areas(...) of the same points "
                             f"(a LocalAreas with {self.num_neighbors} neighbours), got {type(areas).__name__}")
        centres, idx, new_offset, rows, valid = areas
        valid = valid.unsqueeze(-1)

        if self.mode == "attentive":
            # attention weights from [x_j, p_j], one FC layer, normalised over the whole cloud
            scores = self.score(torch.cat([features, points.to(features.dtype)], dim=-1))
            weights = ops.segment_softmax(scores, offset, mean_one=True)
            weighted = (weights * features).to(features.dtype)
            # y_i = sum over the centre's kNN of a_j * x_j (padding neighbours: 0)
            y = torch.where(valid, gather_rows(weighted, idx, rows), 0.0).sum(dim=1)
            out = self.proj(y)
        else:
            # grouped [p_j - p_i, x_j] -> FC - Norm - GELU, max over the kNN (padding neighbours: -inf)
            rel = gather_rows(points, idx, rows) - centres.unsqueeze(1)
            grouped = torch.cat([rel.to(features.dtype), gather_rows(features, idx, rows)], dim=-1)
            out = torch.where(valid, self.proj(grouped), float("-inf")).amax(dim=1)
        return centres, out, new_offset


class AttentiveUpsampling(nn.Module):
    """Attentive upsampling: coarse features spread to the fine points with cloud-normalised attention.

    Skip (fine) and coarse features each pass ``GELU(LN(FC(.)))`` to ``out_dim``
    (``s`` and ``f``).  ``mode="attentive"`` (the paper's AUS): for every fine
    point ``i`` and each of its ``k`` nearest coarse points ``j``,
    ``s_ij = W [f_j, p_i - p_j]``; ``a_ij`` = softmax of ``s_ij`` over all
    pairs of the cloud, per channel, times the number of (valid) pairs of the
    cloud (weights average 1; as for :class:`AttentiveDownsampling` the factor
    only keeps the sum O(1): the bias-free FC + LayerNorm after it removes any
    per-cloud factor up to LayerNorm's ``eps``); output
    ``s_i + GELU(LN(FC(sum_j a_ij * f_j)))``.
    ``mode="interpolate"`` (Point Transformer's TransitionUp, the ablation):
    output ``s_i + sum_j w_ij f_j`` over the 3 nearest coarse points with
    normalised inverse-distance weights ``w_ij ~ 1 / (|p_i - p_j| + 1e-8)``.

    Args:
        coarse_dim: channels of the coarse features.
        skip_dim: channels of the fine (skip-connection) features.
        out_dim: output channels.
        num_neighbors: ``k`` coarse neighbours per fine point (paper: 9;
            ``mode="interpolate"`` always uses 3).
        mode: ``"attentive"`` or ``"interpolate"``.
        point_dim: ``D``.

    ``forward(coarse_points (M, D), coarse_features (M, coarse_dim), coarse_offset (B,),
    fine_points (N, D), fine_features (N, skip_dim), fine_offset (B,), *, areas=None) -> (N, out_dim)``;
    ``areas``: :meth:`local_areas` of the same point sets, computed ahead.  Both sets hold the same ``B`` clouds; a non-empty fine cloud needs a
    non-empty coarse cloud (:class:`ValueError` where the offsets are
    host-readable, i.e. on the CPU; on CUDA, trusted: such a fine cloud gets no
    coarse information, ``s_i + GELU(LN(FC(0)))`` or ``s_i``).
    """

    def __init__(self, coarse_dim: int, skip_dim: int, out_dim: int, num_neighbors: int = 9,
                 mode: str = "attentive", *, point_dim: int = 2):
        super().__init__()
        if mode not in ("attentive", "interpolate"):
            raise ValueError(f"AttentiveUpsampling: mode must be 'attentive' or 'interpolate', got {mode!r}")
        num_neighbors = check_neighbor_count("AttentiveUpsampling", num_neighbors)
        coarse_dim, skip_dim, out_dim = check_dims("AttentiveUpsampling", coarse_dim=coarse_dim, skip_dim=skip_dim,
                                                   out_dim=out_dim)
        (point_dim,) = check_dims("AttentiveUpsampling", minimum=2, point_dim=point_dim)
        self.coarse_dim, self.skip_dim, self.out_dim = coarse_dim, skip_dim, out_dim
        self.mode, self.point_dim = mode, point_dim
        self.num_neighbors = num_neighbors if mode == "attentive" else 3
        self.skip_proj = _fc_norm_gelu(skip_dim, out_dim)
        self.coarse_proj = _fc_norm_gelu(coarse_dim, out_dim)
        if mode == "attentive":
            # W [f_j, r_ij] = W_f f_j + W_r r_ij: the feature part is computed once per coarse point.
            self.score_feat = nn.Linear(out_dim, out_dim)
            self.score_pos = NarrowLinear(point_dim, out_dim, bias=False)
            self.out_proj = _fc_norm_gelu(out_dim, out_dim)

    def extra_repr(self) -> str:
        return (f"coarse_dim={self.coarse_dim}, skip_dim={self.skip_dim}, out_dim={self.out_dim}, "
                f"num_neighbors={self.num_neighbors}, mode={self.mode!r}, point_dim={self.point_dim}")

    def _check_sets(self, coarse_points, coarse_features, coarse_offset, fine_points, fine_features, fine_offset):
        name = type(self).__name__
        if np.shape(coarse_offset)[:1] != np.shape(fine_offset)[:1]:
            raise ValueError(f"{name}: coarse_offset {tuple(np.shape(coarse_offset))} and fine_offset "
                             f"{tuple(np.shape(fine_offset))} must describe the same number of clouds")
        coarse_offset = check_packed(name, coarse_points, coarse_features, coarse_offset, self.point_dim,
                                     self.coarse_dim, offset_name="coarse_offset")
        fine_offset = check_packed(name, fine_points, fine_features, fine_offset, self.point_dim,
                                   self.skip_dim, offset_name="fine_offset")
        for arg, feats in (("coarse_features", coarse_features), ("fine_features", fine_features)):
            if feats is not None:
                check_feature_dtype(name, feats, self.skip_proj[0].weight.dtype, arg)
        _check_coarse_covers_fine(name, coarse_offset, fine_offset)
        return coarse_offset, fine_offset

    def local_areas(self, coarse_points: torch.Tensor, coarse_offset: torch.Tensor, fine_points: torch.Tensor,
                    fine_offset: torch.Tensor, dtype: torch.dtype | None = None) -> UpAreas:
        """The geometry of :meth:`forward` (no features): every fine point's ``k`` nearest coarse
        points and, in ``"attentive"`` mode, the position term ``W_r (p_i - p_j)`` of their scores,
        computed in ``dtype`` (the features' dtype; default the module's weights'), as an
        :class:`UpAreas` to pass to ``forward(..., areas=)``.  The network computes it ahead."""
        coarse_offset, fine_offset = self._check_sets(coarse_points, None, coarse_offset, fine_points, None,
                                                      fine_offset)
        return self._areas(coarse_points, coarse_offset, fine_points, fine_offset, dtype)

    def _areas(self, coarse_points, coarse_offset, fine_points, fine_offset, dtype) -> UpAreas:
        idx, dist2 = ops.knn(fine_points, fine_offset, coarse_points, coarse_offset, self.num_neighbors)
        rows, pos = flat_rows(idx), None
        if self.mode == "attentive":
            dtype = self.score_pos.weight.dtype if dtype is None else dtype
            # p_i - p_j in the wider of the point and feature dtypes, as the scores' other term
            wide = dtype if dtype == coarse_points.dtype else torch.promote_types(dtype, coarse_points.dtype)
            rel = fine_points.to(wide).unsqueeze(1) - gather_rows(coarse_points.to(wide), idx, rows)
            pos = self.score_pos(rel.to(dtype))
        return UpAreas(idx, dist2, pos, rows, idx >= 0)

    def forward(self, coarse_points: torch.Tensor, coarse_features: torch.Tensor, coarse_offset: torch.Tensor,
                fine_points: torch.Tensor, fine_features: torch.Tensor, fine_offset: torch.Tensor, *,
                areas: UpAreas | None = None) -> torch.Tensor:
        name = type(self).__name__
        coarse_offset, fine_offset = self._check_sets(coarse_points, coarse_features, coarse_offset, fine_points,
                                                      fine_features, fine_offset)
        # separate FC - Norm - GELU for the skip connection and the coarse features
        skip = self.skip_proj(fine_features)
        f = self.coarse_proj(coarse_features)
        # the k nearest coarse points of every fine point, same cloud (and the scores' position term)
        if areas is None:
            areas = self._areas(coarse_points, coarse_offset, fine_points, fine_offset, f.dtype)
        elif not isinstance(areas, UpAreas) or areas.idx.shape != (fine_points.shape[0], self.num_neighbors) \
                or (self.mode == "attentive") != (areas.pos is not None):
            raise ValueError(f"{name}: areas must be this module's local_areas(...) of the same points, got "
                             f"{type(areas).__name__}")
        idx, dist2, pos, rows, valid = areas

        if self.mode == "attentive":
            # f_j and its score term W_f f_j for all pairs, in the wider of the feature and point dtypes
            # (padding neighbours are masked below); two gathers rather than one of [f, W_f f] split
            # in two: contiguous pair tensors for the products below, and no cat in the backward
            # (7-13 ms less per level on a 2-core CPU; benchmarks/RESULTS.md, twentieth session)
            wide = f.dtype if f.dtype == coarse_points.dtype else torch.promote_types(f.dtype, coarse_points.dtype)
            f_j = gather_rows(f.to(wide), idx, rows)
            score_j = gather_rows(self.score_feat(f).to(wide), idx, rows)
            # attention weights from W [f_j, p_i - p_j], normalised over all pairs of the cloud
            scores = score_j + pos
            weights = ops.segment_softmax(scores, fine_offset, mask=valid, mean_one=True)
            # y_i = sum_j a_ij * f_j, then FC - Norm - GELU, added to the skip features
            y = (weights * f_j).sum(dim=1).to(f.dtype)
            return self.out_proj(y, residual=skip)

        # inverse-distance weighted average of the 3 nearest coarse features
        # (padding neighbours: dist2 = +inf, so their weight 1 / (inf + 1e-8) is 0); the clamp keeps the
        # gradient of a coincident pair (dist2 = 0, where sqrt's is infinite) at 0, not 0 * inf = NaN,
        # and changes no weight: sqrt(tiny) is far below the 1e-8 it is added to
        inv = (dist2.clamp_min(torch.finfo(dist2.dtype).tiny).sqrt() + 1e-8).reciprocal()
        w = inv / inv.sum(dim=1, keepdim=True).clamp_min(torch.finfo(inv.dtype).tiny)
        return skip + (w.unsqueeze(-1).to(f.dtype) * gather_rows(f, idx, rows)).sum(dim=1)


def _check_coarse_covers_fine(name: str, coarse_offset: torch.Tensor, fine_offset: torch.Tensor) -> None:
    """Where the offsets are host-readable: no non-empty fine cloud lies over an empty coarse cloud."""
    if not (host_readable(coarse_offset) and host_readable(fine_offset)):
        return
    coarse, fine = coarse_offset.tolist(), fine_offset.tolist()
    for b in range(len(fine)):
        n_fine = fine[b] - (fine[b - 1] if b else 0)
        if n_fine and coarse[b] == (coarse[b - 1] if b else 0):
            raise ValueError(f"{name}: cloud {b} has {n_fine} fine points but no coarse point (see "
                             f"coarse_offset): every non-empty fine cloud needs a coarse point to take features from")
