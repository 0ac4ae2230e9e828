"""The Gaussian Radar Transformer (paper Sec. III and IV, docs/model.md), its one
configuration dataclass :class:`ModelConfig`, the input normaliser it carries,
and the switches of the paper's Table II ablation."""

from __future__ import annotations

import dataclasses
import operator
from dataclasses import dataclass
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from .. import ops
from ..ops.knn import MAX_K
from ..ops._ref_sampling import check_coordinate_range, ratio_fraction
from ..packed import check_packed, cloud_prefix_rows, filler_points, host_readable, relative_positions
from .attention import GaussianTransformerBlock, norm_gelu
from .linear import NarrowLinear
from .sampling import AttentiveDownsampling, AttentiveUpsampling
from .streams import geometry_ahead, geometry_stream_default

__all__ = ["GaussianRadarTransformer", "ModelConfig", "InputNormalizer", "TABLE_II", "bucket_padding", "bucket_totals",
           "pad_to_bucket", "bucket_plan"]

#: ``ModelConfig`` switches of the paper's Table II (component ablation on the
#: RadarScenes validation set; paper mIoU A 61.0, B 64.7, C 65.5, D 66.8, E 68.3):
#: ``ModelConfig(**TABLE_II["A"])`` or :meth:`ModelConfig.table_ii`.
#: A: every module replaced by its common substitute (kNN max pooling, inverse-
#: distance interpolation, softmax vector attention) - Point-Transformer style;
#: B: + attentive downsampling; C: attentive upsampling only; D: ADS + AUS;
#: E: ADS + AUS + Gaussian transformer layer (the full GRT).
TABLE_II = {
    "A": dict(ads=False, aus=False, attention="softmax"),
    "B": dict(ads=True, aus=False, attention="softmax"),
    "C": dict(ads=False, aus=True, attention="softmax"),
    "D": dict(ads=True, aus=True, attention="softmax"),
    "E": dict(ads=True, aus=True, attention="gaussian"),
}

ATTENTIONS = ("gaussian", "softmax")


def _positive_int(name: str, value) -> int:
    try:
        ok = not isinstance(value, (bool, str)) and int(value) == value and int(value) > 0
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"ModelConfig: {name} must be a positive int, got {value!r}")
    return int(value)


def _flag(name: str, value) -> bool:
    """``value`` as a bool: ``True``/``False`` (also numpy's, and the ints 0 and 1), else ValueError."""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, int) and value in (0, 1)):
        return bool(value)
    raise ValueError(f"ModelConfig: {name} must be true or false, got {value!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Every architecture option of :class:`GaussianRadarTransformer` (the paper's network by default).

    Args:
        in_channels: input features per point (radar: x, y, v_r, rcs = 4).
        num_classes: output classes (6).
        widths: channels per level, ``len(widths) - 1`` down/up stages.
        ads: attentive downsampling (``False``: kNN max pooling).
        aus: attentive upsampling (``False``: 3-NN inverse-distance interpolation).
        attention: ``"gaussian"`` (GTL) or ``"softmax"`` vector attention.
        num_neighbors: ``k`` of every GTL (16; at most ``grt.ops.knn.MAX_K`` = 128).
        sampling_neighbors: ``k`` of ADS / AUS (9).
        ratio: fraction of points kept by each downsampling (0.5).
        point_dim: coordinates per point ``D`` (2 for radar; 3 works too).

    Invalid values raise ``ValueError`` naming the field when the config is made.
    """

    in_channels: int = 4
    num_classes: int = 6
    widths: Sequence[int] = (32, 64, 128, 256, 512)
    ads: bool = True
    aus: bool = True
    attention: str = "gaussian"
    num_neighbors: int = 16
    sampling_neighbors: int = 9
    ratio: float = 0.5
    point_dim: int = 2

    def __post_init__(self):
        widths = tuple(_positive_int("widths", w) for w in self.widths)
        if not widths:
            raise ValueError("ModelConfig: widths must hold at least one width")
        object.__setattr__(self, "widths", widths)
        for name in ("in_channels", "num_classes", "num_neighbors", "sampling_neighbors", "point_dim"):
            object.__setattr__(self, name, _positive_int(name, getattr(self, name)))
        for name in ("num_neighbors", "sampling_neighbors"):
            if getattr(self, name) > MAX_K:
                raise ValueError(f"ModelConfig: {name}={getattr(self, name)} exceeds the kNN limit "
                                 f"grt.ops.knn.MAX_K = {MAX_K}")
        if self.point_dim < 2:
            raise ValueError(f"ModelConfig: point_dim must be >= 2, got {self.point_dim}")
        if self.attention not in ATTENTIONS:
            raise ValueError(f"ModelConfig: attention must be one of {', '.join(ATTENTIONS)}, got {self.attention!r}")
        if not 0.0 < float(self.ratio) <= 1.0:
            raise ValueError(f"ModelConfig: ratio must be in (0, 1], got {self.ratio!r}")
        object.__setattr__(self, "ratio", float(self.ratio))
        for name in ("ads", "aus"):  # a config file's "false" or "no" is a true string: refused
            object.__setattr__(self, name, _flag(name, getattr(self, name)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """A config from a mapping of its fields (a checkpoint's or config file's ``model`` entry);
        an unknown key raises ``ValueError`` naming it."""
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"ModelConfig: unknown option(s) {', '.join(unknown)}")
        return cls(**d)

    @classmethod
    def table_ii(cls, row: str, **overrides) -> "ModelConfig":
        """The configuration of Table II row ``row`` (``"A"`` .. ``"E"``), other fields from ``overrides``."""
        if row not in TABLE_II:
            raise ValueError(f"ModelConfig.table_ii: row must be one of {', '.join(TABLE_II)}, got {row!r}")
        return cls(**{**TABLE_II[row], **overrides})

    def to_dict(self) -> dict:
        """Plain values (``widths`` as a tuple): ``ModelConfig(**cfg.to_dict()) == cfg``."""
        return dataclasses.asdict(self)


class InputNormalizer(nn.Module):
    """Per-channel standardisation ``(features - mean) / std``, the network's first step.

    ``mean`` and ``std`` are buffers (in the ``state_dict``), so a loaded model is
    right on raw features.  They start as 0 and 1 (identity); training copies the
    statistics of a fitted ``grt.data.FeatureNormalizer`` in with :meth:`set_statistics`.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(channels))
        self.register_buffer("std", torch.ones(channels))

    @torch.no_grad()
    def set_statistics(self, mean, std) -> None:
        """Copy ``mean``/``std`` (``(C,)`` sequences or tensors) in; ``std`` must be finite and > 0."""
        mean = torch.as_tensor(mean, dtype=torch.float64).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float64).reshape(-1)
        if mean.shape != self.mean.shape or std.shape != self.std.shape:
            raise ValueError(f"InputNormalizer: need {self.mean.numel()} mean and std values, got "
                             f"{mean.numel()} and {std.numel()}")
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"InputNormalizer: mean must be finite and std finite and > 0, got "
                             f"mean={mean.tolist()}, std={std.tolist()}")
        self.mean.copy_(mean)
        self.std.copy_(std)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return (features - self.mean.to(features.dtype)) / self.std.to(features.dtype)


def stacked_level_offsets(offset: torch.Tensor, q: int, stages: int) -> torch.Tensor:
    """``(stages, B)``: row ``l - 1`` is ``grt.ops.sample_offsets`` applied ``l`` times with ratio ``1/q``.

    Per cloud of ``n`` points a level keeps ``ceil(n' / q)`` of the ``n'`` points of the level above
    (at least 1 and at most ``n'``, which ``ceil`` gives by itself for ``n' >= 1``), and
    ``ceil(ceil(n / a) / b) == ceil(n / (a b))`` for positive ints, so level ``l`` keeps
    ``ceil(n / q**l)``: all levels at once from the cloud sizes, without a chain of kernels per level.
    """
    ends = offset.long()
    sizes = torch.diff(ends, prepend=ends.new_zeros(1))
    divisors = torch.full((stages,), q, dtype=torch.int64, device=offset.device).cumprod(0)
    kept = (sizes.unsqueeze(0) + divisors.unsqueeze(1) - 1).div(divisors.unsqueeze(1), rounding_mode="floor")
    return kept.cumsum(1).to(offset.dtype)


def cloud_level_offsets(offset: torch.Tensor, ratio: float, stages: int) -> list[torch.Tensor]:
    """``offset`` of every level, finest first: ``stages + 1`` tensors ``(B,)``, each cloud keeping
    ``ceil(n * ratio)`` of the level above (``grt.ops.sample_offsets``), with no host sync.

    Host offsets are computed on the host; device offsets with a ratio ``1/q`` in one broadcast
    over all levels (a handful of kernels instead of a dozen per level), others level by level."""
    p, q = ratio_fraction(ratio)
    if stages and p == 1 and q ** stages < 2 ** 62 and offset.numel() and not host_readable(offset):
        return [offset, *stacked_level_offsets(offset, q, stages).unbind(0)]
    offsets = [offset]
    for _ in range(stages):
        offsets.append(ops.sample_offsets(offsets[-1], ratio))
    return offsets


def _check_level_offsets(level_offsets, offset: torch.Tensor, stages: int) -> list[torch.Tensor]:
    """The caller's ``level_offsets`` as ``stages`` int tensors ``(B,)`` on ``offset``'s device (from
    a ``(stages, B)`` tensor or a sequence of rows), each level's clouds keeping ``1 <= m_b <= n_b``
    points of the level above (0 of an empty cloud); values checked where host-readable, trusted
    on CUDA (like ``num_samples``)."""
    name = "GaussianRadarTransformer: level_offsets"
    if isinstance(level_offsets, torch.Tensor) and level_offsets.dim() == 2:
        level_offsets = level_offsets.unbind(0)
    if isinstance(level_offsets, torch.Tensor) or not hasattr(level_offsets, "__len__") \
            or len(level_offsets) != stages:
        got = len(level_offsets) if hasattr(level_offsets, "__len__") and not isinstance(
            level_offsets, torch.Tensor) else type(level_offsets).__name__
        raise ValueError(f"{name} must be a sequence of {stages} offset tensors (levels 1..{stages}) or one "
                         f"({stages}, B) tensor, got {got}")
    out = []
    sizes_above = torch.diff(offset.long(), prepend=offset.new_zeros(1, dtype=torch.long)) \
        if host_readable(offset) else None
    for l, o in enumerate(level_offsets, start=1):
        if not isinstance(o, torch.Tensor) or o.dim() != 1 or o.shape != offset.shape \
                or o.dtype not in (torch.int32, torch.int64) or o.device != offset.device:
            got = (f"shape {tuple(o.shape)}, {o.dtype} on {o.device}" if isinstance(o, torch.Tensor)
                   else type(o).__name__)
            raise ValueError(f"{name}[{l - 1}] (level {l}) must be a 1-D int32/int64 tensor of shape "
                             f"{tuple(offset.shape)} on {offset.device}, like offset; got {got}")
        if sizes_above is not None and host_readable(o):
            sizes = torch.diff(o.long(), prepend=o.new_zeros(1, dtype=torch.long))
            bad = (sizes < 0) | (sizes > sizes_above) | ((sizes == 0) & (sizes_above > 0))
            if bool(bad.any()):
                b = int(bad.nonzero()[0, 0])
                raise ValueError(f"{name}[{l - 1}] (level {l}) gives cloud {b} {int(sizes[b])} points of the "
                                 f"{int(sizes_above[b])} of the level above; each cloud keeps between 1 and all "
                                 f"of them (0 only of an empty cloud)")
            sizes_above = sizes
        else:
            sizes_above = None
        out.append(o)
    return out


def bucket_padding(num_clouds: int, ratio: float, stages: int) -> int:
    """The fewest filler points :func:`pad_to_bucket` needs for a batch of ``num_clouds`` clouds.

    With ratio ``r = p/q`` and ``L`` stages a bucket of ``T_0`` points has the totals
    ``T_l = ceil(r T_(l-1)) + B`` (:func:`bucket_totals`); the real clouds keep ``S_l`` with
    ``r S_(l-1) <= S_l < r S_(l-1) + B`` (each ``ceil`` adds less than one point per cloud), and
    the filler the rest, ``d_l = T_l - S_l``.  Then ``d_l > r d_(l-1) > 0``, and ``d_l <= d_(l-1)``
    (a level never keeps more filler than the level above) holds once ``d_(l-1) (1 - r) >= B + 1``,
    which ``d_0 >= (B + 1) / ((1 - r) r^(L-1))`` guarantees: 528 points for 32 clouds at the
    paper's ``r = 1/2``, ``L = 4`` (2.5 % of a 21k-point batch).  Ratio 1 keeps every point: 1.
    """
    p, q = ratio_fraction(ratio)
    if stages == 0 or p == q:
        return 1
    need = (operator.index(num_clouds) + 1) * q ** stages
    return max(1, -(-need // ((q - p) * p ** (stages - 1))))


def bucket_totals(bucket_points: int, num_clouds: int, ratio: float, stages: int) -> list[int]:
    """``num_samples`` of every batch of ``num_clouds`` clouds padded to ``bucket_points`` points by
    :func:`pad_to_bucket`: ``T_l = ceil(r T_(l-1)) + B``, which depends on the bucket only."""
    p, q = ratio_fraction(ratio)
    totals, t = [], operator.index(bucket_points)
    for _ in range(stages):
        t = t if p == q else (p * t + q - 1) // q + operator.index(num_clouds)
        totals.append(t)
    return totals


def bucket_plan(offset: torch.Tensor, bucket_points: int, *, ratio: float, stages: int, n: int | None = None):
    """The offsets of a batch padded to ``bucket_points`` rows by one filler cloud (see
    :func:`pad_to_bucket`, which also makes the rows): ``(offset with the filler's end appended,
    level_offsets (stages, B + 1) of levels 1..stages, num_samples)``.  ``offset`` (host-readable) ends at
    ``n = offset[-1]`` real points (0 for no clouds)."""
    name = "pad_to_bucket"
    if not host_readable(offset):
        raise ValueError(f"{name}: offset must be on the CPU (the padding is planned on the host), "
                         f"got {offset.device}")
    b = offset.shape[0]
    n = (int(offset[-1]) if b else 0) if n is None else n
    bucket_points = operator.index(bucket_points)
    need = n + bucket_padding(b, ratio, stages)
    if bucket_points < need:
        raise ValueError(f"{name}: bucket_points={bucket_points} is too small for {n} points in {b} clouds: "
                         f"the filler cloud needs at least {need - n} points (bucket_points >= {need})")
    real = cloud_level_offsets(offset, ratio, stages)
    totals = bucket_totals(bucket_points, b, ratio, stages)
    filler = [bucket_points - n] + [t - (int(o[-1]) if b else 0) for o, t in zip(real[1:], totals)]
    for l in range(1, len(filler)):  # guaranteed by bucket_padding; checked all the same
        if not 1 <= filler[l] <= filler[l - 1]:
            raise AssertionError(f"{name}: filler sizes {filler} are not non-increasing")
    levels = [torch.cat([o, o.new_tensor([t])]) for o, t in zip(real[1:], totals)]
    levels = torch.stack(levels) if levels else offset.new_zeros(0, b + 1)
    return torch.cat([offset, offset.new_tensor([bucket_points])]), levels, totals


def pad_to_bucket(points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor, bucket_points: int, *,
                  ratio: float, stages: int, labels: torch.Tensor | None = None, ignore_index: int = -100) -> dict:
    """A packed batch of host tensors padded to ``bucket_points`` rows with one filler cloud, so that
    every batch of the same bucket and cloud count has the same shapes at every level.

    Returns a dict with ``points``, ``features``, ``offset`` (``B + 1`` clouds), ``labels``
    (filler rows ``ignore_index``; only if ``labels`` is given), ``level_offsets`` (``(stages, B + 1)``: the real clouds
    keep what the network's rule gives them, ``ceil(n r)`` per level; the filler the rest of
    :func:`bucket_totals`) and ``num_samples`` (those totals).  Passed to
    :meth:`GaussianRadarTransformer.forward`, the real clouds' logits are those of the unpadded
    batch (clouds never exchange information), and a loss that ignores ``ignore_index`` sees only
    them.  The filler is :func:`grt.packed.filler_points` with zero features.  ``offset`` must be on the CPU
    and ``bucket_points`` at least ``N +`` :func:`bucket_padding` ``(B)``, else :class:`ValueError`.
    """
    n = points.shape[0]
    if labels is not None and (not isinstance(labels, torch.Tensor) or labels.shape != (n,)):
        raise ValueError(f"pad_to_bucket: labels must be a (N,) = ({n},) tensor, got "
                         f"{tuple(labels.shape) if isinstance(labels, torch.Tensor) else type(labels).__name__}")
    padded, levels, totals = bucket_plan(offset, bucket_points, ratio=ratio, stages=stages, n=n)
    d0 = operator.index(bucket_points) - n
    fill_points = filler_points(d0, points.shape[1], dtype=points.dtype, device=points.device)
    out = {
        "points": torch.cat([points, fill_points]),
        "features": torch.cat([features, features.new_zeros(d0, features.shape[1])]),
        "offset": padded,
        "level_offsets": levels,
        "num_samples": totals,
    }
    if labels is not None:
        out["labels"] = torch.cat([labels, labels.new_full((d0,), ignore_index)])
    return out


class _Head(nn.Sequential):
    """``Linear - LayerNorm - GELU - Linear``, the norm and GELU as one op (keys and printing of
    the plain ``nn.Sequential``)."""

    def __init__(self, width: int, num_classes: int):
        super().__init__(nn.Linear(width, width, bias=False), nn.LayerNorm(width), nn.GELU(),
                         nn.Linear(width, num_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self[3](norm_gelu(self[1], self[0](x)))


class GaussianRadarTransformer(nn.Module):
    """U-Net of Gaussian transformer blocks for per-point semantic segmentation.

    Layout (paper Sec. IV, widths ``w = (32, 64, 128, 256, 512)``; docs/model.md):

    * input: :class:`InputNormalizer` (``(features - mean) / std``, buffers);
    * stem: ``Linear(in_channels, w0)`` + GTB(w0) on all ``N`` points;
    * encoder: 4 x (downsampling to half the points, ``w[l-1] -> w[l]``, + GTB(w[l])),
      reaching ``N/16`` points (per cloud, rounded up, at least 1);
    * decoder: 4 x (upsampling ``w[l] -> w[l-1]`` with the encoder features
      of level ``l-1`` as skip connection, + GTB(w[l-1])), back to ``N`` points;
    * head: ``Linear - LayerNorm - GELU - Linear -> num_classes``.

    Built from a :class:`ModelConfig` (``GaussianRadarTransformer(cfg)``) or from its
    fields as keywords (``GaussianRadarTransformer(widths=(16, 32), ads=False)``);
    keywords given with a config override its fields.  ``model.model_config`` is the
    config, ``model.config()`` its fields as a dict.

    ``forward(points (N, D) float, features (N, in_channels), offset (B,) int, *, num_samples=None)
    -> logits (N, num_classes)``, rows in the order of ``points``; ``features`` are raw
    (the model normalises them).  Clouds are processed independently (no information
    crosses clouds).  The per-level sample totals are read from the device once per
    forward (one host sync, see :meth:`sample_counts`) unless given as ``num_samples``,
    a sequence of ``len(widths) - 1`` ints, which makes the forward sync-free (CUDA-graph
    capture, ``torch.compile(fullgraph=True)``; a data loader computes them from its CPU
    offsets with ``model.sample_counts(offset_cpu)``, which does not sync).  Under
    ``torch.compile`` without them, each downsampling's fps reads its own total inside the
    op (a data-dependent size), so ``fullgraph=True`` traces either way.  They must
    equal ``model.sample_counts(offset)`` (checked on the CPU; trusted on CUDA, where
    the kernels stay memory safe but the result would be wrong).

    ``level_offsets`` (optional) replaces the rule ``ceil(n * ratio)`` per cloud and level: a
    ``(len(widths) - 1, B)`` int tensor (or a sequence of its ``(B,)`` rows) like ``offset``, the cumulative points
    each cloud keeps at levels ``1, 2, ...`` (between 1 and all of the level above; 0 only of an
    empty cloud), checked where host-readable, trusted on CUDA.  ``num_samples`` are then their
    totals.  A filler cloud appended to a batch takes the points the real clouds leave, so every
    batch of a size bucket has the same per-level totals (:func:`pad_to_bucket`:
    static shapes for CUDA graphs); the real clouds' logits do not depend on it.
    """

    def __init__(self, config: ModelConfig | None = None, /, **fields):
        super().__init__()
        if config is not None and not isinstance(config, ModelConfig):
            raise TypeError(f"GaussianRadarTransformer: config must be a grt.nn.ModelConfig, got "
                            f"{type(config).__name__} (pass the other options as keywords)")
        cfg = ModelConfig(**fields) if config is None else dataclasses.replace(config, **fields)
        self.model_config = cfg
        self.in_channels, self.num_classes, self.widths = cfg.in_channels, cfg.num_classes, cfg.widths
        self.ratio, self.point_dim = cfg.ratio, cfg.point_dim
        widths = cfg.widths
        block = dict(num_neighbors=cfg.num_neighbors, mode=cfg.attention, point_dim=cfg.point_dim)

        self.input_norm = InputNormalizer(cfg.in_channels)
        self.stem = NarrowLinear(cfg.in_channels, widths[0])
        self.stem_block = GaussianTransformerBlock(widths[0], **block)
        self.down = nn.ModuleList(
            AttentiveDownsampling(widths[l - 1], widths[l], cfg.sampling_neighbors, cfg.ratio,
                                  mode="attentive" if cfg.ads else "maxpool", point_dim=cfg.point_dim)
            for l in range(1, len(widths))
        )
        self.encoder = nn.ModuleList(GaussianTransformerBlock(widths[l], **block) for l in range(1, len(widths)))
        # decoder stage l (coarse level l -> fine level l-1), stored deepest first
        self.up = nn.ModuleList(
            AttentiveUpsampling(widths[l], widths[l - 1], widths[l - 1], cfg.sampling_neighbors,
                                mode="attentive" if cfg.aus else "interpolate", point_dim=cfg.point_dim)
            for l in range(len(widths) - 1, 0, -1)
        )
        self.decoder = nn.ModuleList(GaussianTransformerBlock(widths[l - 1], **block)
                                     for l in range(len(widths) - 1, 0, -1))
        self.head = _Head(widths[0], cfg.num_classes)
        #: run the positions-only work ahead on a side CUDA stream in inference (grt.nn.streams;
        #: off unless GRT_GEOMETRY_STREAM=1 until its CUDA tests have run on a GPU)
        self.geometry_stream = geometry_stream_default()

    def config(self) -> dict:
        """The config's fields: ``GaussianRadarTransformer(**model.config())`` rebuilds the architecture."""
        return self.model_config.to_dict()

    def level_offsets(self, offset: torch.Tensor) -> list[torch.Tensor]:
        """``offset`` of every level, finest first: ``len(widths)`` tensors ``(B,)`` (no host sync);
        :func:`cloud_level_offsets` with this model's ratio and number of stages."""
        return cloud_level_offsets(offset, self.ratio, len(self.widths) - 1)

    def bucket_padding(self, num_clouds: int) -> int:
        """:func:`bucket_padding` with this model's ratio and number of stages."""
        return bucket_padding(num_clouds, self.ratio, len(self.widths) - 1)

    def bucket_totals(self, bucket_points: int, num_clouds: int) -> list[int]:
        """:func:`bucket_totals` with this model's ratio and number of stages."""
        return bucket_totals(bucket_points, num_clouds, self.ratio, len(self.widths) - 1)

    def pad_to_bucket(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
                      bucket_points: int, labels: torch.Tensor | None = None, ignore_index: int = -100) -> dict:
        """:func:`pad_to_bucket` with this model's ratio and stages, the inputs checked as by :meth:`forward`."""
        offset = check_packed("GaussianRadarTransformer.pad_to_bucket", points, features, offset, self.point_dim,
                              self.in_channels)
        return pad_to_bucket(points, features, offset, bucket_points, ratio=self.ratio,
                             stages=len(self.widths) - 1, labels=labels, ignore_index=ignore_index)

    def sample_counts(self, offset: torch.Tensor, level_offsets: list[torch.Tensor] | None = None) -> list[int]:
        """Total points ``M_l`` of levels ``1 .. len(widths)-1`` (ints); one device->host copy
        when ``offset`` is on the GPU, none when it is on the CPU."""
        level_offsets = self.level_offsets(offset) if level_offsets is None else level_offsets
        if len(level_offsets) < 2:
            return []
        if offset.numel() == 0:
            return [0] * (len(level_offsets) - 1)
        return [int(m) for m in torch.stack([o[-1] for o in level_offsets[1:]]).tolist()]

    def _geometry(self, points: torch.Tensor, offset: torch.Tensor, offsets: list[torch.Tensor],
                  num_samples: Sequence[int | None]) -> Iterator[tuple]:
        """Everything of the forward that reads positions only, level by level in the order the
        feature pass takes it: ``(neighbors, pe)`` of the stem; per encoder stage the ADS's
        ``areas``, then the block's ``(neighbors, pe)``; per decoder stage ``(points, offset,
        areas)`` of the AUS, then the block's ``(neighbors, pe)`` (``pe``: each block's own
        positional encoding, in the weights' dtype: autocast's Linear casts it anyway).  An item
        is handed over as soon as it is ready (a side stream records an event after each), so
        a downsampling need not wait for the next level's kNN."""
        dtype = self.stem.weight.dtype
        stages = len(self.widths) - 1
        neighbors = self.stem_block.neighbors(points, offset)
        rel = relative_positions(points, points, neighbors)
        yield neighbors, self.stem_block.attn.position_encoding(rel, dtype)
        levels = [(points, offset, neighbors, rel)]
        p, o = points, offset
        for l in range(stages):
            # the centres' kNN among the level's points: the first rows of that level's own kNN
            # (sorted by distance, so exact) when it has at least as many neighbours; else a kNN
            reuse = neighbors if neighbors.shape[1] >= self.down[l].num_neighbors else None
            # from the second level on the points are an FPS sample in FPS order, which is its own
            # FPS: the centres are the first rows of every cloud (grt.packed.cloud_prefix_rows)
            rows = None
            if l > 0 and num_samples[l] is not None:
                rows = cloud_prefix_rows(o, offsets[l + 1], num_samples[l])
            areas = self.down[l]._areas(p, o, offsets[l + 1], num_samples[l], rows, reuse, False)
            yield areas
            p, o = areas.centres, areas.new_offset
            neighbors = self.encoder[l].neighbors(p, o)
            rel = relative_positions(p, p, neighbors)
            yield neighbors, self.encoder[l].attn.position_encoding(rel, dtype)
            levels.append((p, o, neighbors, rel))
        # decoder stage i: coarse level stages - i to fine level stages - 1 - i, whose kNN and
        # relative positions the encoder computed
        for i in range(stages):
            fine_p, fine_o, neighbors, rel = levels[stages - 1 - i]
            yield fine_p, fine_o, self.up[i]._areas(p, o, fine_p, fine_o, dtype)
            yield neighbors, self.decoder[i].attn.position_encoding(rel, dtype)
            p, o = fine_p, fine_o

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor, *,
                num_samples: Sequence[int] | None = None,
                level_offsets: torch.Tensor | Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        offset = check_packed("GaussianRadarTransformer", points, features, offset, self.point_dim, self.in_channels,
                              dtype=self.stem.weight.dtype)
        if host_readable(points):  # the kernels' range rule, named for this argument (inside, knn says "query")
            check_coordinate_range("GaussianRadarTransformer: points", points)
        stages = len(self.widths) - 1
        if level_offsets is None:
            offsets = self.level_offsets(offset)
        else:
            offsets = [offset, *_check_level_offsets(level_offsets, offset, stages)]
        if num_samples is None and torch.compiler.is_compiling():
            num_samples = [None] * stages  # each fps reads its total: data-dependent sizes, no graph break
        elif num_samples is None:
            num_samples = self.sample_counts(offset, offsets)  # the forward's one device->host sync
        elif isinstance(num_samples, (str, bytes, torch.Tensor)) or not hasattr(num_samples, "__len__"):
            raise TypeError(f"GaussianRadarTransformer: num_samples must be a sequence of {stages} ints "
                            f"(model.sample_counts(offset)), got {type(num_samples).__name__}")
        elif len(num_samples) != stages:
            raise ValueError(f"GaussianRadarTransformer: num_samples needs {stages} ints, got {len(num_samples)}")
        elif host_readable(offsets[-1]):
            ends = [o.tolist()[-1] if o.numel() else 0 for o in offsets[1:]]
            if list(num_samples) != ends:
                raise ValueError(f"GaussianRadarTransformer: num_samples {list(num_samples)} must be the totals "
                                 f"of {'level_offsets' if level_offsets is not None else 'the levels'}, {ends} "
                                 f"(model.sample_counts(offset))")
        x = self.stem(self.input_norm(features))
        if points.shape[0] == 0:  # nothing to segment (every cloud empty)
            return self.head(x)
        # the positions-only work (kNN, FPS, relative positions, positional encodings), in the order the
        # feature pass below takes it: on CUDA without autograd it runs ahead on a side stream
        with geometry_ahead(self._geometry(points, offset, offsets, num_samples), points.device,
                            self.geometry_stream) as geometry:
            # stem: FC to w0 and a GTB on all points
            neighbors, pe = next(geometry)
            x = self.stem_block(points, x, offset, neighbors, check_neighbors=False, pe=pe)
            skips = [x]
            # encoder: downsampling (FPS + ADS / max pooling) then a GTB per level
            p, o = points, offset
            for l in range(stages):
                p, x, o = self.down[l](p, x, o, areas=next(geometry))
                neighbors, pe = next(geometry)
                x = self.encoder[l](p, x, o, neighbors, check_neighbors=False, pe=pe)
                skips.append(x)
            # decoder: upsampling (AUS / interpolation) with skip features then a GTB, on the encoder's
            # kNN of the same point set
            for i in range(stages):
                fine_p, fine_o, areas = next(geometry)
                x = self.up[i](p, x, o, fine_p, skips[stages - 1 - i], fine_o, areas=areas)
                p, o = fine_p, fine_o
                neighbors, pe = next(geometry)
                x = self.decoder[i](p, x, o, neighbors, check_neighbors=False, pe=pe)

        # head: two fully connected layers -> per-point logits
        return self.head(x)
