"""Keep freed host memory in the process, so CPU training does not page-fault every step.

On the CPU the network's largest tensors are the ``(N, k, C)`` positional
encodings: about 10.7 million floats (43 MB) at every level of the paper's
network on a 32-cloud radar batch.  glibc's ``malloc`` serves every block above
its mmap threshold (at most 32 MB) with a fresh ``mmap`` and gives it back with
``munmap`` when the tensor is freed, so each step touches gigabytes of new
pages: on the 2-core development machine a training step made 0.4-0.6 million
minor page faults and spent seconds in the kernel (``benchmarks/RESULTS.md``).

:func:`tune_cpu_allocator` does two things:

* it puts grt's **host cache** in front of torch's CPU allocator
  (``csrc/cpu/host_cache.cpp``): blocks of 1 MiB and more are rounded up to one
  of four size classes per power of two (at most 25% larger), and freed blocks
  are kept per class and handed out again.  Every batch has its own point
  count, so its tensors differ slightly in size from the last step's; rounded
  to a class they still reuse the last step's pages.  At most
  ``GRT_HOST_CACHE_MB`` (default: a quarter of the physical memory) of freed
  blocks are kept; beyond that a freed block goes back to the system.
* on glibc it asks ``malloc`` (``mallopt``) to serve the remaining blocks from
  its heap and not to trim the heap's top.

The process then keeps about its peak host memory until it exits (the trade any
caching allocator makes).  ``grt train``, ``eval``, ``predict`` and ``demo`` call it
when they run on the CPU; a user's own CPU loop may call it once at start.
``GRT_TUNE_CPU_ALLOCATOR=0`` turns the call into a no-op.  The ``mallopt`` part
is skipped outside glibc and both are skipped when jemalloc, tcmalloc or
mimalloc is preloaded (they cache on their own).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

__all__ = ["tune_cpu_allocator", "host_cache_stats"]

# mallopt parameters of glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

_applied: bool | None = None


def _preloaded_allocator() -> str | None:
    for name in os.environ.get("LD_PRELOAD", "").replace(":", " ").split():
        base = os.path.basename(name)
        if any(lib in base for lib in ("jemalloc", "tcmalloc", "mimalloc")):
            return base
    return None


def _cache_limit() -> int:
    """Bytes of freed blocks the host cache keeps: ``GRT_HOST_CACHE_MB``, else a quarter of the RAM."""
    text = os.environ.get("GRT_HOST_CACHE_MB", "").strip()
    if text:
        try:
            mb = float(text)
        except ValueError:
            mb = -1.0
        if not 0 <= mb < 2.0 ** 40:  # also NaN and inf
            raise ValueError(f"GRT_HOST_CACHE_MB must be a finite number of MiB >= 0, got {text!r}")
        return int(mb * (1 << 20))
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 4
    except (ValueError, OSError, AttributeError):
        return 4 << 30


def _install_host_cache(limit: int) -> bool:
    import torch

    from .ops import _extension  # noqa: F401  (loads grt._C: registers torch.ops.grt)

    return bool(torch.ops.grt.host_cache_install(limit))


def host_cache_stats() -> dict:
    """The host cache's counters: ``cached_bytes`` (freed blocks kept), ``blocks_in_use``, ``hits``,
    ``misses`` and ``released`` (blocks given back to the system); all 0 before it is installed."""
    import torch

    from .ops import _extension  # noqa: F401

    keys = ("cached_bytes", "blocks_in_use", "hits", "misses", "released")
    return dict(zip(keys, (int(v) for v in torch.ops.grt.host_cache_stats())))


def tune_cpu_allocator() -> bool:
    """Install the host cache and tune glibc to keep freed memory; True if either took effect.

    Idempotent (the first call decides).  Returns False, changing nothing, when
    ``GRT_TUNE_CPU_ALLOCATOR=0`` or when jemalloc, tcmalloc or mimalloc is
    preloaded; outside Linux/glibc only the host cache is installed.
    """
    global _applied
    if _applied is not None:
        return _applied
    if os.environ.get("GRT_TUNE_CPU_ALLOCATOR", "1").strip() == "0" or _preloaded_allocator():
        _applied = False
        return False
    limit = _cache_limit()  # a bad GRT_HOST_CACHE_MB raises here, before anything is decided
    _applied = _install_host_cache(limit)
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return _applied
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return _applied
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # no block is served by mmap; a trim threshold of -1 turns trimming of the heap's top off (mallopt(3))
    tuned = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, -1))
    _applied = _applied or tuned
    return _applied
