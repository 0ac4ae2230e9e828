"""Loads the compiled library ``grt._C`` (its import registers torch.ops.grt.*)."""

import torch  # noqa: F401  (libc10/libtorch must be loaded before grt._C)

try:
    from grt import _C  # noqa: F401
except ImportError as exc:  # pragma: no cover - only without a build
    raise ImportError(
        "grt's compiled extension grt._C is missing or does not load "
        f"({exc}). Build it with `pip install --no-build-isolation -e .` "
        "(or `python setup.py build_ext --inplace`) against the installed torch."
    ) from exc


def has_kernel(op: str, dispatch_key: str) -> bool:
    """Whether ``torch.ops.grt.<op>`` has a kernel for ``dispatch_key`` ("CPU", "CUDA")."""
    return torch._C._dispatch_has_kernel_for_dispatch_key(f"grt::{op}", dispatch_key)


HAS_CUDA_KERNELS = has_kernel("fps", "CUDA") if hasattr(torch.ops.grt, "fps") else False
