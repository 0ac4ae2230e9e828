"""grt: the Gaussian Radar Transformer and its fused point-cloud operators.

``import grt`` loads the compiled operator library (``torch.ops.grt.*``) and
the op wrappers in :mod:`grt.ops`.  The network lives in :mod:`grt.nn`, the
RadarScenes reader and synthetic generator in :mod:`grt.data`.
"""

__version__ = "0.1.0"

from . import ops  # noqa: E402,F401  (registers torch.ops.grt.*)
