"""CUDA graphs of grt's sync-free steps: capture once per static shape, replay on static buffers.

A CUDA graph records the kernels of one call and replays them with one launch, so a step bound by
its host side (Python, dispatch, hundreds of kernel launches: the paper's network on a radar
batch) costs about its GPU time.  It needs a call that makes no host sync and whose tensors keep
their shapes and addresses: inputs are copied into *static* buffers before each replay, and the
outputs are the same tensors every time, overwritten by the next replay.

grt's forward is sync-free when the per-level sample counts are given (``num_samples``), and its
shapes are static per size bucket (:func:`grt.nn.model.bucket_plan`), so two users capture it:

* :class:`grt.Predictor` (inference): one graph per (bucket, cloud count);
* :class:`GraphedTrainStep` (``grt train --cuda-graphs``): the training step's forward, loss and
  backward, one graph per batch layout of ``grt train --bucket-points``; the optimiser step runs
  after the replay, outside the graph (the fused SGD is one launch, and the learning-rate schedule
  stays a host value).

:func:`capture` is the one place where grt records a graph.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Optional, Sequence, Tuple

import torch

__all__ = ["capture", "GraphedTrainStep"]


def capture(fn: Callable[[], object], *, pool=None, warmup: int = 2, device=None) -> Tuple[object, object]:
    """Record one call of ``fn`` in a CUDA graph; returns ``(graph, outputs of the recorded call)``.

    ``fn`` first runs ``warmup`` times on a side stream, so that lazy initialisation (cuBLAS
    handles and workspaces, autograd's gradient accumulators, the caching allocator's first blocks
    of each size) happens outside the graph.  The recorded call itself computes nothing: replay
    the graph to run it.  ``pool`` (``torch.cuda.graph_pool_handle()``) lets graphs share memory;
    that is safe when they never run at the same time and each one's outputs are read before
    another graph of the pool is replayed.  Work of other host threads (a DataLoader's pinning
    thread) may go on during the capture (``capture_error_mode="thread_local"``).
    """
    device = torch.device(device) if device is not None else torch.device("cuda", torch.cuda.current_device())
    side = torch.cuda.Stream(device)
    side.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(side):
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream(device).wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, pool=pool, capture_error_mode="thread_local"):
        outputs = fn()
    return graph, outputs


class _Entry:
    """The static device buffer of one batch layout, its tensor views and the recorded step."""

    def __init__(self, packed, device: torch.device):
        self.buffer = torch.zeros_like(packed.buffer, device=device)
        self.views = packed.views(self.buffer)
        self.graph = None
        self.outputs = None


class GraphedTrainStep:
    """Forward, loss and backward of a training step as one CUDA graph per batch layout.

    ``step = GraphedTrainStep(model, loss_fn)``; ``loss, parts = step(packed, num_samples)`` with
    ``packed`` a :class:`grt.data.collate.PackedBatch` on the host (pinned for an asynchronous
    copy) holding ``points``, ``features``, ``offset``, ``labels`` and ``level_offsets`` (the
    batches of ``grt train --bucket-points``), and ``num_samples`` its per-level totals.  The
    batch is copied into the static buffer of its layout (one host-to-device copy); the first
    batch of a layout records its graph (:func:`capture`: two warm-up steps and the recording,
    about three steps' time), every later one replays it.  After the call the parameters'
    ``.grad`` hold this batch's gradients and ``loss`` / ``parts`` (``loss_fn``'s outputs) its
    losses: static tensors, read or copied before the next call.  Run the optimiser step after it.

    The gradients are the same tensors for every graph: each replay zeroes them first and its
    backward accumulates into them (so ``.grad`` must not be replaced: a ``zero_grad`` elsewhere is
    undone at the next call).  Every graph shares one memory pool; at most ``max_graphs`` are kept
    (the least recently used is dropped, and recorded again if its layout comes back).

    ``autocast``: a context manager factory for the forward (e.g. bf16 autocast; its weight cache
    must be off inside a graph, ``cache_enabled=False``), or ``None``.  ``capture_fn`` is
    :func:`capture` (a test may pass another).  CUDA only; the caller checks that the forward and
    loss make no host sync (grt's do, with ``num_samples`` and ``level_offsets`` given).
    """

    def __init__(self, model: torch.nn.Module, loss_fn: Callable, *, autocast: Optional[Callable] = None,
                 max_graphs: int = 32, capture_fn: Callable = capture):
        self.model, self.loss_fn, self.autocast = model, loss_fn, autocast
        self.max_graphs, self._capture = int(max_graphs), capture_fn
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.grads = [torch.zeros_like(p) for p in self.params]
        self._set_grads()
        device = self.params[0].device if self.params else torch.device("cpu")
        self.device = device
        self.pool = torch.cuda.graph_pool_handle() if device.type == "cuda" else None
        self.entries: "OrderedDict[tuple, _Entry]" = OrderedDict()
        self.captures = 0

    def _set_grads(self) -> None:
        for p, g in zip(self.params, self.grads):
            p.grad = g

    def _body(self, views: dict, num_samples: Sequence[int]):
        torch._foreach_zero_(self.grads)
        args = (views["points"], views["features"], views["offset"])
        if self.autocast is not None:
            with self.autocast():
                logits = self.model(*args, num_samples=num_samples, level_offsets=views["level_offsets"])
        else:
            logits = self.model(*args, num_samples=num_samples, level_offsets=views["level_offsets"])
        loss, parts = self.loss_fn(logits, views["labels"])
        loss.backward()
        return loss.detach(), parts

    def __call__(self, packed, num_samples: Sequence[int]):
        num_samples = [int(s) for s in num_samples]
        key = (packed.layout, tuple(num_samples))
        entry = self.entries.get(key)
        if entry is None:
            missing = [k for k in ("points", "features", "offset", "labels", "level_offsets")
                       if k not in {row[0] for row in packed.layout}]
            if missing:
                raise ValueError(f"GraphedTrainStep: the batch lacks {missing} (graphed training needs the size "
                                 f"buckets of --bucket-points)")
            while len(self.entries) >= self.max_graphs:
                self.entries.popitem(last=False)
            entry = self.entries[key] = _Entry(packed, self.device)
        else:
            self.entries.move_to_end(key)
        entry.buffer.copy_(packed.buffer, non_blocking=True)
        if self.params and self.params[0].grad is not self.grads[0]:
            self._set_grads()
        if entry.graph is None:
            try:
                entry.graph, entry.outputs = self._capture(lambda: self._body(entry.views, num_samples),
                                                           pool=self.pool, device=self.device)
            except RuntimeError as exc:
                del self.entries[key]
                raise RuntimeError(f"--cuda-graphs: recording the training step as a CUDA graph failed "
                                   f"({str(exc).splitlines()[0]}); the step must make no host sync and keep "
                                   f"its shapes. Train without --cuda-graphs") from exc
            self.captures += 1
        entry.graph.replay()
        return entry.outputs
