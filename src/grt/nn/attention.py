"""Gaussian transformer layer (GTL) and block (GTB), paper Sec. III-B/C.

Both work on packed clouds: ``points (N, D)`` float, ``features (N, C)``,
``offset (B,)`` int32/int64 cumulative end rows, or a list / numpy array of
them (``docs/ops.md``, "Packed clouds"; :mod:`grt.packed`).
"""

from __future__ import annotations

import operator

import torch
from torch import nn

from .. import ops, packed
from ..ops._checks import check_int
from ..ops.knn import MAX_K
from ..packed import check_packed, relative_positions
from .linear import NarrowLinear

__all__ = ["GaussianTransformerLayer", "GaussianTransformerBlock", "FCNormGELU"]

_MODES = ("gaussian", "softmax")


def norm_gelu(norm: nn.LayerNorm, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
    """``GELU(norm(x)) (+ residual)`` through ``grt.ops.layer_norm_gelu`` with ``norm``'s parameters."""
    return ops.layer_norm_gelu(x, norm.weight, norm.bias, norm.eps, residual)


class FCNormGELU(nn.Sequential):
    """``GELU(LayerNorm(Linear(x))) (+ residual)``: a ``Sequential`` of the three modules (so
    ``state_dict`` keys and printing are those of ``nn.Sequential(Linear, LayerNorm, GELU)``)
    whose forward runs the norm and GELU as one op (``grt.ops.layer_norm_gelu``).

    The Linear carries no bias: the norm's shift replaces it.
    """

    def __init__(self, in_dim: int, out_dim: int):
        in_dim, out_dim = check_dims(type(self).__name__, in_dim=in_dim, out_dim=out_dim)
        super().__init__(nn.Linear(in_dim, out_dim, bias=False), nn.LayerNorm(out_dim), nn.GELU())

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        return norm_gelu(self[1], self[0](x), residual)


def check_dims(name: str, *, minimum: int = 1, **dims) -> tuple:
    """Each keyword (a width, or ``point_dim`` with ``minimum=2``) as an int ``>= minimum``
    (:func:`grt.ops._checks.check_int`: bools, floats and tensors raise TypeError, smaller values
    ValueError, naming it)."""
    return tuple(check_int(f"{name}: {arg}", value, minimum) for arg, value in dims.items())


def check_neighbor_count(name: str, num_neighbors) -> int:
    """``num_neighbors`` as an int in ``[1, MAX_K]`` (the largest k of ``grt.ops.knn``), else ValueError."""
    try:
        k = operator.index(num_neighbors)
    except TypeError:
        raise TypeError(f"{name}: num_neighbors must be an int, got {type(num_neighbors).__name__}") from None
    if not 1 <= k <= MAX_K:
        raise ValueError(f"{name}: num_neighbors must be in [1, {MAX_K}] (the largest k grt.ops.knn supports), "
                         f"got {k}")
    return k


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

    ``forward(points (N, D), features (N, C), offset (B,), neighbors=None, *, check_neighbors=True,
    relative=None, pe=None) -> (N, C)``; ``neighbors`` is an optional precomputed ``(N, k')`` int64 kNN
    index of the same clouds (see :meth:`neighbors`) so blocks on one point
    set share it, and ``relative`` the ``(N, k', D)`` relative positions
    ``grt.packed.relative_positions(points, points, neighbors)`` of that index
    (shared the same way; its shape is checked, its values are trusted).
    ``pe``: the layer's own positional encoding of that index,
    :meth:`position_encoding` ``(relative, dtype)`` with the dtype of the layer's weights, computed ahead (the network
    does, on a side stream, see ``docs/model.md``); needs ``neighbors``, replaces
    ``relative``; its shape, float dtype and device are checked, its values trusted.  On the CPU it is checked (``-1`` or a row of the query's
    own cloud) unless ``check_neighbors=False`` (for indices straight from
    ``grt.ops.knn``); on CUDA it is trusted, like every device index
    (``docs/ops.md``, "Validation"): the kernel skips an out-of-range row, a
    row of another cloud is used as given.
    """

    def __init__(self, dim: int, num_neighbors: int = 16, mode: str = "gaussian", *, point_dim: int = 2):
        super().__init__()
        name = type(self).__name__
        if mode not in _MODES:
            raise ValueError(f"{name}: mode must be one of {_MODES}, got {mode!r}")
        num_neighbors = check_neighbor_count(name, num_neighbors)
        (dim,), (point_dim,) = check_dims(name, dim=dim), check_dims(name, minimum=2, point_dim=point_dim)
        self.dim, self.num_neighbors, self.mode, self.point_dim = dim, num_neighbors, mode, point_dim
        self.to_qkv = nn.Linear(dim, 3 * dim)
        self.pos_enc = nn.Sequential(NarrowLinear(point_dim, dim), nn.GELU(), nn.Linear(dim, dim))

    def extra_repr(self) -> str:
        return f"dim={self.dim}, num_neighbors={self.num_neighbors}, mode={self.mode!r}, point_dim={self.point_dim}"

    def neighbors(self, points: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """``(N, num_neighbors)`` int64 kNN rows of each point within its cloud (itself first), ``-1`` padding."""
        idx, _ = ops.knn(points, offset, points, offset, self.num_neighbors)
        return idx

    def position_encoding(self, relative: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """``pe = FC(GELU(FC(relative)))`` ``(N, k, C)`` of relative positions ``(N, k, D)`` cast to ``dtype``
        first: :meth:`forward` casts to its queries' dtype (the weights', or autocast's, whose Linear
        casts its input anyway), to be passed back as ``pe``."""
        return self.pos_enc(relative.to(dtype))

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
                neighbors: torch.Tensor | None = None, *, check_neighbors: bool = True,
                relative: torch.Tensor | None = None, pe: torch.Tensor | None = None) -> torch.Tensor:
        name = type(self).__name__
        offset = check_packed(name, points, features, offset, self.point_dim, self.dim,
                              dtype=self.to_qkv.weight.dtype)
        if pe is not None:
            _check_per_neighbour(name, "pe", pe, neighbors, features,
                                 "positional encoding of neighbors (position_encoding)")
        elif relative is not None:
            _check_per_neighbour(name, "relative", relative, neighbors, points,
                                 "relative positions of neighbors (grt.packed.relative_positions)")
        # local areas: kNN within each cloud (N_l = k), or the caller's index of the same clouds
        if neighbors is None:
            idx = self.neighbors(points, offset)
        else:
            packed.check_neighbors(name, neighbors, offset, points.shape[0], check_values=check_neighbors)
            idx = neighbors
        # queries, keys, values from one fully connected layer W_qkv: one GEMM, three row-strided views
        q, k, v = self.to_qkv(features).split(self.dim, dim=1)
        # relative positional encoding of r_ij = p_i - p_j (at padding neighbours finite and unused:
        # the attention skips idx = -1 entries and gives their pe a zero gradient)
        if pe is None:
            rel = relative_positions(points, points, idx) if relative is None else relative
            pe = self.position_encoding(rel, q.dtype)
        # Gaussian (or softmax) vector attention, aggregated over the neighbours; indices from knn or
        # checked above are not checked again, a caller's CUDA index follows the ops' policy
        checked = neighbors is None or not check_neighbors or packed.host_readable(neighbors)
        return ops.gaussian_vector_attention(q, k, v, pe, idx, mode=self.mode, check_idx=False if checked else None)


def _check_per_neighbour(name: str, arg: str, value, neighbors, like: torch.Tensor, what: str) -> None:
    """``value`` (the argument ``arg``) given with ``neighbors``: a float ``(N, k, X)`` tensor, ``X``
    and the device those of ``like`` (the points or the features), else ValueError naming ``what``."""
    want = None if neighbors is None else (*neighbors.shape, like.shape[1])
    if want is None or not isinstance(value, torch.Tensor) or tuple(value.shape) != want \
            or not value.is_floating_point() or value.device != like.device:
        got = (f"shape {tuple(value.shape)}, dtype {value.dtype} on {value.device}"
               if isinstance(value, torch.Tensor) else type(value).__name__)
        raise ValueError(f"{name}: {arg} must be the float (N, k, {like.shape[1]}) = {want} {what} on "
                         f"{like.device}, and needs neighbors; got {got}")


class GaussianTransformerBlock(nn.Module):
    """Gaussian transformer block: ``x + GELU(LN(FC(GTL(GELU(LN(FC(x)))))))``.

    The residual block of Point Transformer with GELU activations and
    LayerNorm; the coordinates are only used by the GTL's positional encoding.
    The fully connected layers before a LayerNorm carry no bias (the norm's
    shift plays that role).

    Args: as :class:`GaussianTransformerLayer` (``dim``, ``num_neighbors``,
    ``mode``, ``point_dim``).

    ``forward(points (N, D), features (N, C), offset (B,), neighbors=None, *, check_neighbors=True,
    relative=None, pe=None) -> (N, C)`` (``pe``: the layer's, ``block.attn.position_encoding``).
    """

    def __init__(self, dim: int, num_neighbors: int = 16, mode: str = "gaussian", *, point_dim: int = 2):
        super().__init__()
        (dim,) = check_dims(type(self).__name__, dim=dim)
        self.fc_in = nn.Linear(dim, dim, bias=False)
        self.norm_in = nn.LayerNorm(dim)
        self.attn = GaussianTransformerLayer(dim, num_neighbors, mode, point_dim=point_dim)
        self.fc_out = nn.Linear(dim, dim, bias=False)
        self.norm_out = nn.LayerNorm(dim)

    def neighbors(self, points: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """The kNN index the block's layer would compute (to share between blocks on one point set)."""
        return self.attn.neighbors(points, offset)

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
                neighbors: torch.Tensor | None = None, *, check_neighbors: bool = True,
                relative: torch.Tensor | None = None, pe: torch.Tensor | None = None) -> torch.Tensor:
        if isinstance(features, torch.Tensor):  # the rest is checked by the layer
            packed.check_feature_dtype(type(self).__name__, features, self.fc_in.weight.dtype)
        # FC - Norm - GELU on the way in (the norm and GELU as one op: grt.ops.layer_norm_gelu)
        h = norm_gelu(self.norm_in, self.fc_in(features))
        # Gaussian transformer layer
        h = self.attn(points, h, offset, neighbors, check_neighbors=check_neighbors, relative=relative, pe=pe)
        # FC - Norm - GELU on the way out, and the residual connection, in the same op
        return norm_gelu(self.norm_out, self.fc_out(h), residual=features)
