"""Gaussian transformer layer (GTL) and block (GTB), paper Sec. III-B/C.

Both work on packed clouds: ``points (N, D)`` float, ``features (N, C)``,
``offset (B,)`` int32/int64 cumulative end rows (DESIGN.md §1).
"""

from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

from .. import ops

__all__ = ["GaussianTransformerLayer", "GaussianTransformerBlock", "check_packed"]

_MODES = ("gaussian", "softmax")


def check_packed(name: str, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
                 point_dim: int | None = None, channels: int | None = None) -> None:
    """Shape/dtype checks of a packed cloud at a module boundary (no device->host sync).

    Value checks of ``offset`` (monotonic, ``offset[-1] == N``) are left to the
    ``grt.ops`` functions, which check them once.
    """
    if points.dim() != 2 or points.shape[1] < 2:
        raise ValueError(f"{name}: points must be (N, D) with D >= 2, got shape {tuple(points.shape)}")
    if point_dim is not None and points.shape[1] != point_dim:
        raise ValueError(f"{name}: points has D={points.shape[1]} coordinates but the module was built "
                         f"with point_dim={point_dim}")
    if not points.is_floating_point():
        raise TypeError(f"{name}: points must be a float tensor, got {points.dtype}")
    if features.dim() != 2 or features.shape[0] != points.shape[0]:
        raise ValueError(f"{name}: features must be (N, C) with N={points.shape[0]} rows like points, "
                         f"got shape {tuple(features.shape)}")
    if channels is not None and features.shape[1] != channels:
        raise ValueError(f"{name}: features has C={features.shape[1]} channels, expected {channels}")
    if offset.dim() != 1 or offset.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"{name}: offset must be a 1-D int32/int64 tensor, got shape {tuple(offset.shape)} "
                         f"and dtype {offset.dtype}")
    if offset.device != points.device or features.device != points.device:
        raise ValueError(f"{name}: points ({points.device}), features ({features.device}) and offset "
                         f"({offset.device}) must be on one device")


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for an ``(M, K)`` index with ``-1`` padding: ``(M, K, C)``, padded rows hold ``x[0]``
    (callers mask them).  ``x`` must have at least one row when ``idx`` is non-empty."""
    return x.index_select(0, idx.clamp_min(0).reshape(-1)).view(idx.shape + x.shape[1:])


def relative_positions(query_points: torch.Tensor, ref_points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``r[i, j] = p_i - p_idx[i,j]`` ``(M, K, D)``; 0 where ``idx[i, j] == -1``."""
    rel = query_points.unsqueeze(1) - gather_rows(ref_points, idx)
    return rel.masked_fill((idx < 0).unsqueeze(-1), 0.0)


class GaussianTransformerLayer(nn.Module):
    """Gaussian transformer layer: vector self-attention within each point's kNN.

    ``q, k, v = W_qkv x``; ``pe_ij = FC(GELU(FC(p_i - p_j)))``;
    ``out_i = sum_j G(q_i - k_j + pe_ij) * (v_j + pe_ij)`` with
    ``G(z) = exp(-z^2/2)`` per channel (``mode="gaussian"``) or a softmax over
    the neighbours (``mode="softmax"``, Point Transformer's vector attention
    without its weight MLP).  No output projection (the paper drops ``W_y``).

    Args:
        dim: feature channels ``C`` (input = output).
        num_neighbors: ``k`` of the kNN local area (paper: ``N_l = 16``).  A
            cloud with fewer than ``k`` points uses all of its points; the
            missing neighbours (knn's ``-1`` padding) take no part.
        mode: ``"gaussian"`` or ``"softmax"``.
        point_dim: ``D``, coordinates per point (2 for radar, 3 for 3-D clouds).

    ``forward(points (N, D), features (N, C), offset (B,), neighbors=None) -> (N, C)``;
    ``neighbors`` is an optional precomputed ``(N, k')`` kNN index of the
    same cloud (see :meth:`neighbors`) so blocks on one point set share it;
    its range is checked (one host sync) unless ``check_neighbors=False``
    (for indices straight from ``grt.ops.knn``).
    """

    def __init__(self, dim: int, num_neighbors: int = 16, mode: str = "gaussian", *, point_dim: int = 2):
        super().__init__()
        if mode not in _MODES:
            raise ValueError(f"GaussianTransformerLayer: mode must be one of {_MODES}, got {mode!r}")
        if dim <= 0 or num_neighbors <= 0 or point_dim < 2:
            raise ValueError(f"GaussianTransformerLayer: need dim > 0, num_neighbors > 0, point_dim >= 2, "
                             f"got dim={dim}, num_neighbors={num_neighbors}, point_dim={point_dim}")
        self.dim, self.num_neighbors, self.mode, self.point_dim = dim, num_neighbors, mode, point_dim
        self.to_qkv = nn.Linear(dim, 3 * dim)
        self.pos_enc = nn.Sequential(nn.Linear(point_dim, dim), nn.GELU(), nn.Linear(dim, dim))

    def extra_repr(self) -> str:
        return f"dim={self.dim}, num_neighbors={self.num_neighbors}, mode={self.mode!r}, point_dim={self.point_dim}"

    def neighbors(self, points: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """``(N, num_neighbors)`` int64 kNN rows of each point within its cloud (itself first), ``-1`` padding."""
        idx, _ = ops.knn(points, offset, points, offset, self.num_neighbors)
        return idx

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
                neighbors: torch.Tensor | None = None, *, check_neighbors: bool = True) -> torch.Tensor:
        check_packed("GaussianTransformerLayer", points, features, offset, self.point_dim, self.dim)
        # local areas: kNN within each cloud (N_l = k)
        if neighbors is None:
            idx, check = self.neighbors(points, offset), False
        else:
            if neighbors.dim() != 2 or neighbors.shape[0] != points.shape[0] or neighbors.dtype != torch.int64:
                raise ValueError(f"GaussianTransformerLayer: neighbors must be (N={points.shape[0]}, k) int64, "
                                 f"got shape {tuple(neighbors.shape)} and dtype {neighbors.dtype}")
            idx, check = neighbors, check_neighbors
        # queries, keys, values from one fully connected layer W_qkv
        q, k, v = self.to_qkv(features).chunk(3, dim=-1)
        # relative positional encoding of r_ij = p_i - p_j (padding: r = 0, unused)
        pe = self.pos_enc(relative_positions(points, points, idx).to(q.dtype))
        # Gaussian (or softmax) vector attention, aggregated over the neighbours
        return ops.gaussian_vector_attention(
            q, k, v, pe, idx, mode=self.mode, check_idx=check
        )


class GaussianTransformerBlock(nn.Module):
    """Gaussian transformer block: ``x + GELU(LN(FC(GTL(GELU(LN(FC(x)))))))``.

    The residual block of Point Transformer with GELU activations and
    LayerNorm; the coordinates are only used by the GTL's positional encoding.
    The fully connected layers before a LayerNorm carry no bias (the norm's
    shift plays that role).

    Args: as :class:`GaussianTransformerLayer` (``dim``, ``num_neighbors``,
    ``mode``, ``point_dim``).

    ``forward(points (N, D), features (N, C), offset (B,), neighbors=None, *, check_neighbors=True)
    -> (N, C)``.
    """

    def __init__(self, dim: int, num_neighbors: int = 16, mode: str = "gaussian", *, point_dim: int = 2):
        super().__init__()
        self.fc_in = nn.Linear(dim, dim, bias=False)
        self.norm_in = nn.LayerNorm(dim)
        self.attn = GaussianTransformerLayer(dim, num_neighbors, mode, point_dim=point_dim)
        self.fc_out = nn.Linear(dim, dim, bias=False)
        self.norm_out = nn.LayerNorm(dim)

    def neighbors(self, points: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """The kNN index the block's layer would compute (to share between blocks on one point set)."""
        return self.attn.neighbors(points, offset)

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
                neighbors: torch.Tensor | None = None, *, check_neighbors: bool = True) -> torch.Tensor:
        # FC - Norm - GELU on the way in
        h = F.gelu(self.norm_in(self.fc_in(features)))
        # Gaussian transformer layer
        h = self.attn(points, h, offset, neighbors, check_neighbors=check_neighbors)
        # FC - Norm - GELU on the way out, then the residual connection
        h = F.gelu(self.norm_out(self.fc_out(h)))
        return features + h
