"""The network's positions-only work, run ahead of its feature work on a second CUDA stream.

At radar size (a 600-point cloud, or 32 clouds of ~21k points) the network's GPU time is a
chain of a few hundred small kernels, most of which use a fraction of the device.  About a
third of them read positions only: the kNN of every level, farthest point sampling, relative
positions and every block's positional-encoding MLP.  None of them waits for a feature, so
they can run beside the feature chain rather than in it.

:func:`geometry_ahead` takes the network's geometry as a generator of items in the order the
feature pass consumes them.  Where it applies (CUDA tensors, autograd off: ``no_grad`` or
``inference_mode``, not while ``torch.compile`` / ``torch.export`` trace, and the switch on)
it launches the whole generator on a side stream at once, records an event after each item,
and hands the items to the feature pass on the caller's stream, each behind a wait on its
event.  Inside a CUDA graph capture the waits become the graph's edges, so a replay runs the
two chains side by side.  Elsewhere (the CPU, training, tracing) the generator is consumed
lazily, in the order the single-stream forward always had.  Either way the same operators
run on the same inputs: the results are the same bit for bit.

Memory: tensors made on the side stream are marked used on the caller's stream
(``Tensor.record_stream``) before the feature pass sees them, so the caching allocator does
not hand their blocks out again before that stream is done with them; the caller's stream
waits for the side stream before the forward returns.  Run ahead, every block's positional
encoding ``(N, k, C)`` is alive from the start of the forward to its block (the eval forward's
peak grows by about those tensors: ~0.4 GB for 21k points at the paper's widths).

Training keeps one stream (autograd runs each backward on its forward's stream, and the
graphed training step records forward and backward on one).  The side stream is off by default
until its CUDA tests have run on a GPU: ``GRT_GEOMETRY_STREAM=1`` or ``model.geometry_stream =
True`` turns it on.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

import torch

__all__ = ["geometry_ahead", "geometry_stream_default", "runs_ahead"]

_SIDE_STREAMS: dict[int, "torch.cuda.Stream"] = {}


def geometry_stream_default() -> bool:
    """The default of ``GaussianRadarTransformer.geometry_stream``: ``GRT_GEOMETRY_STREAM=1`` turns it on.

    Off by default until its CUDA tests (``tests/test_nn.py``, the ``geometry`` cases) have run on
    a GPU: a missing wait between two streams would give wrong logits silently, which the CPU
    tests cannot see."""
    return os.environ.get("GRT_GEOMETRY_STREAM", "0") == "1"


def runs_ahead(device: torch.device, enabled: bool) -> bool:
    """Whether :func:`geometry_ahead` uses a side stream for tensors on ``device`` right now."""
    if not enabled or device.type != "cuda" or torch.is_grad_enabled():
        return False
    if torch.compiler.is_compiling() or torch.compiler.is_exporting():
        return False
    return torch.cuda.is_available()  # False for fake CUDA tensors on a machine without a GPU


def _side_stream(device: torch.device) -> "torch.cuda.Stream":
    index = device.index if device.index is not None else torch.cuda.current_device()
    stream = _SIDE_STREAMS.get(index)
    if stream is None:
        # high priority: the geometry chain holds farthest point sampling, the longest serial
        # kernel of the forward, which the feature chain waits for at the first downsampling
        # (lower numbers are higher priorities; torch maps -1 into the device's range)
        stream = _SIDE_STREAMS[index] = torch.cuda.Stream(device=index, priority=-1)
    return stream


def _tensors(item) -> Iterator[torch.Tensor]:
    """The tensors of an item: a tensor, or a tuple (named tuples too) of items or ``None``."""
    if isinstance(item, torch.Tensor):
        yield item
    elif isinstance(item, tuple):
        for x in item:
            yield from _tensors(x)


class _Ahead:
    """The geometry's items, launched on ``side``; each handed out behind a wait on its event.
    With no streams (``main = side = None``, the tests' CPU stand-in) the items are all computed
    first, then handed out: the schedule of the side stream without the concurrency."""

    def __init__(self, geometry: Iterator[tuple], main, side):
        self.main, self.side = main, side
        self.items = []
        if side is None:
            self.items = [(item, None) for item in geometry]
            self.items.reverse()
            return
        side.wait_stream(main)  # the inputs were made on the caller's stream
        try:
            with torch.cuda.stream(side):
                for item in geometry:
                    event = torch.cuda.Event()
                    event.record(side)
                    self.items.append((item, event))
        except BaseException:
            main.wait_stream(side)  # a bad input raised on the way: still joined
            raise
        self.items.reverse()

    def __iter__(self):
        return self

    def __next__(self):
        if not self.items:
            raise StopIteration
        item, event = self.items.pop()
        if event is None:
            return item
        self.main.wait_event(event)
        for t in _tensors(item):
            t.record_stream(self.main)
        return item


@contextlib.contextmanager
def geometry_ahead(geometry: Iterator[tuple], device: torch.device, enabled: bool = True):
    """Context manager giving an iterator over ``geometry``'s items: run ahead on a side stream
    where :func:`runs_ahead` says so (the caller's stream waits for it on exit), else lazily."""
    if not runs_ahead(device, enabled):
        try:
            yield geometry
        finally:
            geometry.close()
        return
    cuda = device.type == "cuda"
    main = torch.cuda.current_stream(device) if cuda else None
    ahead = _Ahead(geometry, main, _side_stream(device) if cuda else None)
    try:
        yield ahead
    finally:
        if cuda:
            main.wait_stream(ahead.side)  # joined before the forward returns (a graph capture needs it)
