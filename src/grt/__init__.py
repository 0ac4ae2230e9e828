"""grt: the Gaussian Radar Transformer and its fused point-cloud operators.

``import grt`` loads the compiled operator library (``torch.ops.grt.*``) and
the op wrappers in :mod:`grt.ops`, after checking that the running torch is
the one the library was compiled against (a one-line ImportError otherwise).
The network lives in :mod:`grt.nn`, the RadarScenes reader and synthetic
generator in :mod:`grt.data`; docs/ops.md, docs/model.md and docs/data.md
describe them.
"""

__version__ = "0.1.0"

from . import ops  # noqa: E402,F401  (registers torch.ops.grt.*)
from . import packed  # noqa: E402,F401
from .predictor import Predictor  # noqa: E402,F401
