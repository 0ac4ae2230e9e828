"""Keep freed host memory in the process, so CPU training does not page-fault every step.

On the CPU the network's largest tensors are the ``(N, k, C)`` positional
encodings: about 10.7 million floats (43 MB) at every level of the paper's
network on a 32-cloud radar batch.  glibc's ``malloc`` serves every block above
its mmap threshold (at most 32 MB) with a fresh ``mmap`` and gives it back with
``munmap`` when the tensor is freed, so each step touches gigabytes of new
pages: on the 2-core CI machine a training step made 0.5-1.1 million minor page
faults and spent about half of its time in them (``benchmarks/RESULTS.md``).

:func:`tune_cpu_allocator` asks glibc (``mallopt``) to serve large blocks from
its heap and not to trim the heap's top, so freed tensors are reused by the
next step.  The process then keeps its peak host memory until it exits (the
same trade a caching allocator makes).  ``grt train``, ``eval``, ``predict`` and ``demo`` call it
when they run on the CPU; a user's own CPU loop may call it once at start, or
set the same options from the shell (``MALLOC_MMAP_MAX_=0
MALLOC_TRIM_THRESHOLD_=68719476736``), or preload jemalloc / tcmalloc.
``GRT_TUNE_CPU_ALLOCATOR=0`` turns the call into a no-op.  It does nothing
outside glibc (macOS, Windows, musl) and when another allocator is preloaded.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

__all__ = ["tune_cpu_allocator"]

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


def tune_cpu_allocator() -> bool:
    """Serve large host blocks from glibc's heap and keep freed memory; True if it took effect.

    Idempotent (the first call decides).  Returns False, changing nothing, when
    ``GRT_TUNE_CPU_ALLOCATOR=0``, outside Linux/glibc, when jemalloc, tcmalloc or
    mimalloc is preloaded, or when ``mallopt`` refuses an option.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get("GRT_TUNE_CPU_ALLOCATOR", "1").strip() == "0":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc" or _preloaded_allocator():
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # no block is served by mmap; a trim threshold of -1 turns trimming of the heap's top off (mallopt(3))
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, -1))
    return _applied
