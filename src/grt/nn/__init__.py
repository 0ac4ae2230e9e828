"""The Gaussian Radar Transformer and its building blocks (``docs/model.md``).

Every module works on packed clouds ``(points (N, D), features (N, C), offset (B,))``
(``offset``: cumulative end row of each cloud, no leading zero; a tensor, list or
numpy array; :mod:`grt.packed` converts PyG ``batch`` vectors and padded
``(B, P, D)`` tensors), for any ``D >= 2`` (``point_dim``), so the blocks drop
into Point-Transformer-style 3-D models as well:

* :class:`GaussianTransformerLayer` (GTL) and :class:`GaussianTransformerBlock` (GTB);
* :class:`AttentiveDownsampling` (ADS, or kNN max pooling) and
  :class:`AttentiveUpsampling` (AUS, or inverse-distance interpolation);
* :class:`GaussianRadarTransformer`, with :data:`TABLE_II` the switches of the
  paper's component ablation (``GaussianRadarTransformer(**TABLE_II["A"])``).

Choices where the paper leaves room (``docs/model.md`` is followed otherwise):

* A fully connected layer directly before a LayerNorm has no bias (the norm's
  shift replaces it).  In ADS/AUS this makes the output invariant to a
  per-cloud factor of the cloud-normalised attention weights, so they are
  scaled to average 1 over the cloud instead of summing to 1 (the paper's
  softmax times the number of entries): the same output up to LayerNorm's
  ``eps``, but ``sum_j a_j x_j`` stays O(1) instead of shrinking like
  ``k / n`` with the cloud size ``n``.
* The ablation substitutes use the same FC-LayerNorm-GELU blocks as the rest
  of the network instead of Point Transformer's BatchNorm-ReLU: max pooling
  runs over ``GELU(LN(FC([p_j - p_i, x_j])))`` of the kNN, interpolation uses
  ``1 / (|p_i - p_j| + 1e-8)`` over 3 neighbours (as Point Transformer).
* AUS computes ``W [f_j, p_i - p_j]`` as ``W_f f_j + W_r (p_i - p_j)`` (the
  same linear map, the feature part once per coarse point).
* Padding neighbours (``-1`` from :func:`grt.ops.knn`, when a cloud has fewer
  points than ``k``) are excluded from every sum, softmax and maximum.
* Host syncs: the network reads the per-level FPS sample totals from the
  device once per forward (:meth:`GaussianRadarTransformer.sample_counts`);
  passing them as ``num_samples`` makes the forward sync-free (CUDA graphs,
  ``torch.compile(fullgraph=True)``).  Without them ``torch.compile(fullgraph=True)``
  works too: each ``grt.ops.fps`` then reads its own total inside the op (a
  data-dependent output size, no graph break).  No other module syncs: the
  cloud-wide softmax (:func:`grt.ops.segment_softmax`) reads the offsets on
  the device.
* Validation: each module checks its own arguments (widths and ``point_dim``
  as ints >= 1 and >= 2, ``num_neighbors <= grt.ops.knn.MAX_K``) and the
  packed input once per call (:func:`grt.packed.check_packed`: shapes,
  dtypes, devices, features in the parameters' dtype unless autocast casts
  them; offset values where host-readable, i.e. on the CPU), with messages
  naming the user's argument; the ops check the rest.  CUDA values (offsets, a caller's ``neighbors``) are trusted, as by
  the ops (``docs/ops.md``, "Validation").
* Determinism: on the CPU every forward and backward is bitwise repeatable.
  On CUDA the cloud-wide sums use ``index_add`` atomics by default (last-bit
  differences run to run); under ``torch.use_deterministic_algorithms(True)``
  (with ``CUBLAS_WORKSPACE_CONFIG=:4096:8``, as PyTorch requires) forward and
  backward are bitwise repeatable.
"""

from .attention import FCNormGELU, GaussianTransformerBlock, GaussianTransformerLayer
from .model import TABLE_II, GaussianRadarTransformer, InputNormalizer, ModelConfig
from .sampling import AttentiveDownsampling, AttentiveUpsampling
from .segment import segment_softmax, segment_sum

__all__ = [
    "GaussianTransformerLayer",
    "GaussianTransformerBlock",
    "FCNormGELU",
    "AttentiveDownsampling",
    "AttentiveUpsampling",
    "GaussianRadarTransformer",
    "TABLE_II",
    "ModelConfig",
    "InputNormalizer",
    "segment_softmax",
    "segment_sum",
]
