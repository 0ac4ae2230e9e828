"""Shared pytest fixtures and factories for the grt tests.

* ``DEVICES``: ``pytest.param("cpu")`` and ``pytest.param("cuda")`` (the CUDA
  case skips without a GPU or without grt's CUDA kernels); the ``device``
  fixture is parametrised over them.
* ``make_offset(sizes, dtype, device)``: end offsets of clouds of the given sizes.
* ``make_ragged(sizes, dim, ...)``: random packed clouds ``(points, offset)``.
* ``RAGGED_SIZES``: a batch with empty, 1-point, tiny and radar-sized clouds.
* ``slow_test(why)``: marks a test ``slow`` and skips it unless ``GRT_SLOW_TESTS=1``.
* every test starts with subnormal floats kept (an in-process ``grt`` command on the
  CPU turns flushing on for the process, ``grt.denormals``; it must not reach the next test).

The factories are also fixtures (``ragged``, ``offset_of``) so test modules
need not import this file.
"""

from __future__ import annotations

import os
from typing import Sequence, Tuple

import pytest
import torch


def _cuda_ready() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        from grt.ops._extension import has_kernel

        return has_kernel("fps", "CUDA")
    except Exception:
        return False


CUDA_READY = _cuda_ready()
requires_cuda = pytest.mark.skipif(not CUDA_READY, reason="needs a CUDA GPU and grt built with CUDA kernels")

def slow_test(why: str):
    """Decorator: a ``slow`` test that runs only with ``GRT_SLOW_TESTS=1`` (``why`` says what is slow)."""

    def mark(test):
        skip = pytest.mark.skipif(os.environ.get("GRT_SLOW_TESTS") != "1", reason=f"{why}; set GRT_SLOW_TESTS=1")
        return pytest.mark.slow(skip(test))

    return mark


@pytest.fixture(autouse=True)
def _subnormals_kept():
    from grt.denormals import denormals_flushed, flush_denormals

    if denormals_flushed():
        flush_denormals(False)
    yield


DEVICES = [pytest.param("cpu", id="cpu"), pytest.param("cuda", id="cuda", marks=requires_cuda)]
"""Parametrise with ``@pytest.mark.parametrize("device", DEVICES)``."""

RAGGED_SIZES = (0, 1, 2, 3, 7, 300, 0, 64)
"""Empty, 1-point, tiny and radar-sized clouds in one batch."""


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """Every available device: ``"cpu"`` and, with a GPU, ``"cuda"``."""
    return request.param


def same_up_to_summation_order(got: torch.Tensor, want: torch.Tensor, rel: float = 1e-5,
                               atol: float = 1e-7) -> bool:
    """Equal up to the rounding of sums taken in another order (CUDA atomics, other block splits).

    Such differences scale with the magnitude of the summed terms, not with each element's own
    value, so the bound is relative to the largest entry of ``want`` (an element-wise ``rtol``
    fails on entries near zero of a tensor whose other entries are large), plus ``atol`` for
    tensors that are zero up to rounding (a softmax is blind to a constant shift, so the bias of
    its scores gets a gradient of pure rounding noise)."""
    if got.shape != want.shape:
        return False
    scale = want.detach().abs().max().item() if want.numel() else 0.0
    return bool(((got.detach() - want.detach()).abs() <= rel * scale + atol).all())


def make_offset(sizes: Sequence[int], dtype: torch.dtype = torch.int64, device="cpu") -> torch.Tensor:
    """``(B,)`` cumulative end index of clouds with ``sizes`` points (no leading zero)."""
    return torch.tensor(list(sizes), dtype=torch.int64).cumsum(0).to(dtype=dtype, device=device)


def make_ragged(
    sizes: Sequence[int] = RAGGED_SIZES,
    dim: int = 2,
    dtype: torch.dtype = torch.float32,
    device="cpu",
    scale: float = 300.0,
    seed: int = 0,
    offset_dtype: torch.dtype = torch.int64,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Random packed clouds: ``points (sum(sizes), dim)`` uniform in ``[-scale, scale]``
    (generated in float64 on the CPU, then cast, so every device sees the same
    values) and their ``offset``."""
    g = torch.Generator().manual_seed(seed)
    n = int(sum(sizes))
    points = (torch.rand(n, dim, generator=g, dtype=torch.float64) * 2 - 1) * scale
    return points.to(dtype=dtype, device=device), make_offset(sizes, offset_dtype, device)


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of tiny-model tests (faster than two, far
    faster on a busy machine); restored afterwards for the other test files.
    Use with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def ragged():
    """The :func:`make_ragged` factory."""
    return make_ragged


@pytest.fixture
def offset_of():
    """The :func:`make_offset` factory."""
    return make_offset
