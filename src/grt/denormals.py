"""Flush subnormal floats to zero in every CPU thread torch computes on.

Subnormal (denormal) floats, ``0 < |x| < 1.18e-38`` in float32, are slow on
x86: an instruction that reads or writes one takes a microcode assist of about
a hundred cycles.  A training step of the network makes them in ordinary
places -- a Gaussian weight ``exp(-z^2/2)`` of a pair with ``|z|`` of 13-14, an
exponential of the ADS/AUS cloud-wide softmax far below its maximum, and the
products of their gradients.  About 1% of the positional encodings' gradients
are subnormal at the deepest levels of the paper's network, and the backward
GEMMs of the positional-encoding MLP that read them ran 2-3.5x slower than on
the same gradients with those entries zeroed.  On the 2-core development
machine a float32 training step (forward and backward, 32 clouds) took 2.15 s
with subnormals and 1.76 s with them flushed, the two alternated in one
process (``benchmarks/RESULTS.md``).  bf16 autocast and inference are not
affected.

x86 has two MXCSR bits for this: FTZ writes a subnormal result as zero, DAZ
reads a subnormal input as zero.  MXCSR is per thread, and
``torch.set_flush_denormal`` sets it in the calling thread only, while the
GEMMs and elementwise kernels run on the intra-op (OpenMP) threads too.
:func:`flush_denormals` sets (or clears) both bits in the calling thread and
in every intra-op thread (``csrc/cpu/denormals.cpp``).  Values below 1.18e-38
then count as zero: far below anything the network's float32 results depend
on.

``grt train``, ``eval``, ``predict`` and ``demo`` turn it on when they run on the
CPU (:func:`auto_flush_denormals`; :class:`grt.train.Trainer` turns it back
to what it was in ``close()``); ``GRT_FLUSH_DENORMALS=0`` keeps it off.  In
your own CPU training loop, call ``flush_denormals()`` once at start (and
again after ``torch.set_num_threads`` from another thread than the one that
called it).  Elsewhere than x86-64 the functions do nothing and return False.
"""

from __future__ import annotations

import os

import torch

from .ops import _extension  # noqa: F401  (loads grt._C: registers torch.ops.grt)

__all__ = ["flush_denormals", "denormals_flushed", "auto_flush_denormals"]


def flush_denormals(enabled: bool = True) -> bool:
    """Flush subnormal floats to zero (``enabled``) or keep them, in the calling thread and every
    intra-op thread; True where the CPU has the switch (x86-64)."""
    if not isinstance(enabled, bool):
        raise TypeError(f"flush_denormals: enabled must be a bool, got {type(enabled).__name__}")
    return torch.ops.grt.set_flush_denormals(enabled) > 0


def denormals_flushed() -> bool:
    """True when the calling thread and every intra-op thread flush subnormal floats to zero."""
    flushed, seen = torch.ops.grt.flush_denormals_state()
    return seen > 0 and flushed == seen


def auto_flush_denormals() -> bool:
    """What grt's commands call on the CPU: :func:`flush_denormals` unless
    ``GRT_FLUSH_DENORMALS=0``; True when it took effect."""
    text = os.environ.get("GRT_FLUSH_DENORMALS", "1").strip()
    if text not in ("0", "1"):
        raise ValueError(f"GRT_FLUSH_DENORMALS must be 0 or 1, got {text!r}")
    return text == "1" and flush_denormals(True)
