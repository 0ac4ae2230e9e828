"""Loads the compiled library ``grt._C`` (its import registers torch.ops.grt.*).

A C++ extension only works with the torch it was compiled against, so before
loading it :func:`check_torch_version` compares the version the build recorded
(``grt/_build_info.py``, written by ``setup.py``) with the running torch and
raises a one-line ImportError naming both when they differ.
"""

import importlib

import torch  # noqa: F401  (libc10/libtorch must be loaded before grt._C)

REBUILD = "rebuild grt against the installed torch: `pip install --no-deps --force-reinstall <grt folder>` (in a checkout: `python setup.py build_ext --inplace`)"


def check_torch_version() -> None:
    """Raise ImportError unless grt._C was built against the running torch."""
    try:
        built = importlib.import_module("grt._build_info").TORCH_VERSION
    except ImportError:
        raise ImportError(f"grt's compiled extension is missing or has no build record (grt/_build_info.py); {REBUILD}") from None
    if built != torch.__version__:
        raise ImportError(f"grt was built against torch {built} but torch {torch.__version__} is installed; {REBUILD}")


check_torch_version()

try:
    from grt import _C  # noqa: F401
except ImportError as exc:  # pragma: no cover - only with a damaged build
    raise ImportError(f"grt's compiled extension grt._C does not load ({exc}); {REBUILD}") from exc


def has_kernel(op: str, dispatch_key: str) -> bool:
    """Whether ``torch.ops.grt.<op>`` has a kernel for ``dispatch_key`` ("CPU", "CUDA")."""
    return torch._C._dispatch_has_kernel_for_dispatch_key(f"grt::{op}", dispatch_key)


HAS_CUDA_KERNELS = has_kernel("fps", "CUDA") if hasattr(torch.ops.grt, "fps") else False
