"""The Gaussian Radar Transformer and its building blocks (DESIGN.md §3).

Every module works on packed clouds ``(points (N, D), features (N, C), offset (B,))``
(``offset``: cumulative end row of each cloud, no leading zero), for any
``D >= 2`` (``point_dim``), so the blocks drop into Point-Transformer-style
3-D models as well:

* :class:`GaussianTransformerLayer` (GTL) and :class:`GaussianTransformerBlock` (GTB);
* :class:`AttentiveDownsampling` (ADS, or kNN max pooling) and
  :class:`AttentiveUpsampling` (AUS, or inverse-distance interpolation);
* :class:`GaussianRadarTransformer`, with :data:`TABLE_II` the switches of the
  paper's component ablation (``GaussianRadarTransformer(**TABLE_II["A"])``).
"""

from .attention import GaussianTransformerBlock, GaussianTransformerLayer
from .model import TABLE_II, GaussianRadarTransformer
from .sampling import AttentiveDownsampling, AttentiveUpsampling
from .segment import cloud_ids, segment_softmax, segment_sum

__all__ = [
    "GaussianTransformerLayer",
    "GaussianTransformerBlock",
    "AttentiveDownsampling",
    "AttentiveUpsampling",
    "GaussianRadarTransformer",
    "TABLE_II",
    "cloud_ids",
    "segment_softmax",
    "segment_sum",
]
