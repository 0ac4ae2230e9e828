"""Loads the compiled library ``grt._C`` (its import registers torch.ops.grt.*)."""

try:
    from grt import _C  # noqa: F401
except ImportError as exc:  # pragma: no cover - only without a build
    raise ImportError(
        "grt's compiled extension grt._C is missing or does not load "
        f"({exc}). Build it with `pip install --no-build-isolation -e .` "
        "(or `python setup.py build_ext --inplace`) against the installed torch."
    ) from exc

HAS_CUDA_KERNELS = hasattr(__import__("torch"), "cuda")  # refined below


def _has_cuda_kernels() -> bool:
    import torch

    try:
        return torch._C._dispatch_has_kernel_for_dispatch_key("grt::knn", "CUDA")
    except Exception:  # pragma: no cover
        return False


HAS_CUDA_KERNELS = _has_cuda_kernels()
