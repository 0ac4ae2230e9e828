"""The Gaussian Radar Transformer (paper Sec. III and IV) and its Table II ablations."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from .. import ops
from .attention import GaussianTransformerBlock, check_packed
from .sampling import AttentiveDownsampling, AttentiveUpsampling

__all__ = ["GaussianRadarTransformer", "TABLE_II"]

#: Constructor switches of the paper's Table II (component ablation on the
#: RadarScenes validation set; paper mIoU A 61.0, B 64.7, C 65.5, D 66.8, E 68.3).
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


class GaussianRadarTransformer(nn.Module):
    """U-Net of Gaussian transformer blocks for per-point semantic segmentation.

    Layout (paper Sec. IV, widths ``w = (32, 64, 128, 256, 512)``):

    * stem: ``Linear(in_channels, w0)`` + GTB(w0) on all ``N`` points;
    * encoder: 4 x (downsampling to half the points, ``w[l-1] -> w[l]``, + GTB(w[l])),
      reaching ``N/16`` points (per cloud, rounded up, at least 1);
    * decoder: 4 x (upsampling ``w[l] -> w[l-1]`` with the encoder features
      of level ``l-1`` as skip connection, + GTB(w[l-1])), back to ``N`` points;
    * head: ``Linear - LayerNorm - GELU - Linear -> num_classes``.

    Args:
        in_channels: input features per point (radar: x, y, v_r, rcs = 4).
        num_classes: output classes (6).
        widths: channels per level, ``len(widths) - 1`` down/up stages.
        ads: attentive downsampling (``False``: kNN max pooling).
        aus: attentive upsampling (``False``: 3-NN inverse-distance interpolation).
        attention: ``"gaussian"`` (GTL) or ``"softmax"`` vector attention.
        num_neighbors: ``k`` of every GTL (16).
        sampling_neighbors: ``k`` of ADS / AUS (9).
        ratio: fraction of points kept by each downsampling (0.5).
        point_dim: coordinates per point ``D`` (2 for radar; 3 works too).

    ``forward(points (N, D) float, features (N, in_channels), offset (B,) int, *, num_samples=None)
    -> logits (N, num_classes)``, rows in the order of ``points``.  Clouds are
    processed independently (no information crosses clouds).  The per-level
    sample totals are read from the device once per forward (one host sync,
    see :meth:`sample_counts`) unless given as ``num_samples``, a sequence of
    ``len(widths) - 1`` ints, which makes the forward sync-free (CUDA-graph
    capture, ``torch.compile(fullgraph=True)``).  They must equal
    ``model.sample_counts(offset)`` (checked on the CPU; trusted on CUDA,
    where the kernels stay memory safe but the result would be wrong).
    """

    def __init__(
        self,
        in_channels: int = 4,
        num_classes: int = 6,
        widths: Sequence[int] = (32, 64, 128, 256, 512),
        ads: bool = True,
        aus: bool = True,
        attention: str = "gaussian",
        num_neighbors: int = 16,
        *,
        sampling_neighbors: int = 9,
        ratio: float = 0.5,
        point_dim: int = 2,
    ):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) < 1 or any(w <= 0 for w in widths):
            raise ValueError(f"GaussianRadarTransformer: widths must be positive ints, got {widths}")
        if in_channels <= 0 or num_classes <= 0:
            raise ValueError(f"GaussianRadarTransformer: need in_channels > 0 and num_classes > 0, got "
                             f"{in_channels}, {num_classes}")
        self._config = dict(
            in_channels=in_channels, num_classes=num_classes, widths=widths, ads=bool(ads), aus=bool(aus),
            attention=attention, num_neighbors=num_neighbors, sampling_neighbors=sampling_neighbors,
            ratio=ratio, point_dim=point_dim,
        )
        self.in_channels, self.num_classes, self.widths = in_channels, num_classes, widths
        self.ratio, self.point_dim = ratio, point_dim
        block = dict(num_neighbors=num_neighbors, mode=attention, point_dim=point_dim)

        self.stem = nn.Linear(in_channels, widths[0])
        self.stem_block = GaussianTransformerBlock(widths[0], **block)
        self.down = nn.ModuleList(
            AttentiveDownsampling(widths[l - 1], widths[l], sampling_neighbors, ratio,
                                  mode="attentive" if ads else "maxpool", point_dim=point_dim)
            for l in range(1, len(widths))
        )
        self.encoder = nn.ModuleList(GaussianTransformerBlock(widths[l], **block) for l in range(1, len(widths)))
        # decoder stage l (coarse level l -> fine level l-1), stored deepest first
        self.up = nn.ModuleList(
            AttentiveUpsampling(widths[l], widths[l - 1], widths[l - 1], sampling_neighbors,
                                mode="attentive" if aus else "interpolate", point_dim=point_dim)
            for l in range(len(widths) - 1, 0, -1)
        )
        self.decoder = nn.ModuleList(GaussianTransformerBlock(widths[l - 1], **block)
                                     for l in range(len(widths) - 1, 0, -1))
        self.head = nn.Sequential(
            nn.Linear(widths[0], widths[0], bias=False), nn.LayerNorm(widths[0]), nn.GELU(),
            nn.Linear(widths[0], num_classes),
        )

    def config(self) -> dict:
        """Constructor kwargs: ``GaussianRadarTransformer(**model.config())`` rebuilds the architecture."""
        return dict(self._config)

    def level_offsets(self, offset: torch.Tensor) -> list[torch.Tensor]:
        """``offset`` of every level, finest first: ``len(widths)`` tensors ``(B,)`` (no host sync)."""
        offsets = [offset]
        for _ in range(len(self.widths) - 1):
            offsets.append(ops.sample_offsets(offsets[-1], self.ratio))
        return offsets

    def sample_counts(self, offset: torch.Tensor, level_offsets: list[torch.Tensor] | None = None) -> list[int]:
        """Total points ``M_l`` of levels ``1 .. len(widths)-1`` (ints), read from the device in one sync."""
        level_offsets = self.level_offsets(offset) if level_offsets is None else level_offsets
        if len(level_offsets) < 2:
            return []
        if offset.numel() == 0:
            return [0] * (len(level_offsets) - 1)
        return [int(m) for m in torch.stack([o[-1] for o in level_offsets[1:]]).tolist()]

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor, *,
                num_samples: Sequence[int] | None = None) -> torch.Tensor:
        check_packed("GaussianRadarTransformer", points, features, offset, self.point_dim, self.in_channels)
        stages = len(self.widths) - 1
        offsets = self.level_offsets(offset)
        if num_samples is None:
            num_samples = self.sample_counts(offset, offsets)  # the forward's one device->host sync
        elif len(num_samples) != stages:
            raise ValueError(f"GaussianRadarTransformer: num_samples needs {stages} ints, got {len(num_samples)}")
        if points.shape[0] == 0:  # nothing to segment (every cloud empty)
            return self.head(self.stem(features))

        # stem: FC to w0 and a GTB on all points
        x = self.stem(features)
        neighbors = self.stem_block.neighbors(points, offset)
        x = self.stem_block(points, x, offset, neighbors, check_neighbors=False)
        levels = [(points, x, offset, neighbors)]

        # encoder: downsampling (FPS + ADS / max pooling) then a GTB per level
        p, o = points, offset
        for l in range(stages):
            p, x, o = self.down[l](p, x, o, new_offset=offsets[l + 1], num_samples=int(num_samples[l]))
            neighbors = self.encoder[l].neighbors(p, o)
            x = self.encoder[l](p, x, o, neighbors, check_neighbors=False)
            levels.append((p, x, o, neighbors))

        # decoder: upsampling (AUS / interpolation) with skip features then a GTB,
        # reusing the encoder's kNN of the same point set
        for i in range(stages):
            fine_p, fine_x, fine_o, neighbors = levels[stages - 1 - i]
            x = self.up[i](p, x, o, fine_p, fine_x, fine_o)
            p, o = fine_p, fine_o
            x = self.decoder[i](p, x, o, neighbors, check_neighbors=False)

        # head: two fully connected layers -> per-point logits
        return self.head(x)
