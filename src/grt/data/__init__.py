"""RadarScenes data for GRT: reader, synthetic generator, augmentation, batching.

* :class:`RadarScenes` -- the reader (real or synthetic files), one item per
  GRT input cloud (see :mod:`grt.data.radarscenes` for the cloud-building rule);
* :func:`collate` / :class:`FeatureNormalizer` -- packed batches and feature scaling;
* :mod:`grt.data.transforms` -- train-time augmentation (``train_transform``);
* :mod:`grt.data.synthetic` -- ``generate(out_dir, sequences, seed)``, ``grt synth``;
* :func:`plot_cloud` -- bird's-eye-view PNG of a cloud;
* :func:`spread_indices` -- ``m`` indices spread evenly over ``range(n)`` (subsets of a data set);
* :class:`DataWarning` -- what the reader skipped, printed as one line.
"""

from .labels import (CLASS_NAMES, FEATURE_NAMES, IGNORE_INDEX, OFFICIAL_CLASS_NAMES, OFFICIAL_LABEL_NAMES, RAW_TO_CLASS,
                     map_labels)
from .radarscenes import (DataWarning, RadarScenes, RadarScenesError, build_clouds, default_cache_dir,
                          install_warning_format, split_of)
from .collate import FeatureNormalizer, collate, offset2batch, batch2offset
from .plot import plot_cloud
from . import transforms  # noqa: F401
from .transforms import spread_indices

install_warning_format()  # grt's data warnings print as one line


def __getattr__(name):
    # grt.data.synthetic is imported on first use, so that `python -m grt.data.synthetic`
    # does not find it already imported
    if name == "synthetic":
        import importlib

        return importlib.import_module(".synthetic", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "CLASS_NAMES", "FEATURE_NAMES", "IGNORE_INDEX", "OFFICIAL_CLASS_NAMES", "OFFICIAL_LABEL_NAMES", "RAW_TO_CLASS",
    "map_labels",
    "RadarScenes", "RadarScenesError", "DataWarning", "build_clouds", "default_cache_dir", "split_of",
    "collate", "FeatureNormalizer", "offset2batch", "batch2offset",
    "plot_cloud", "spread_indices", "synthetic", "transforms",
]
