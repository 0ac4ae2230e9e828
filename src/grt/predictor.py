"""Deployment inference: :class:`Predictor`, labels per detection from raw radar data.

Usage::

    pred = grt.Predictor.from_checkpoint("run/best.pt", device="cuda")
    labels = pred.predict(points, features)            # one cloud -> (n,) class indices
    labels, probs = pred.predict(points, features, return_probs=True)
    labels = pred.predict_batch(points, features, offset)   # packed clouds
    frame = pred.push_scan(sensor_id, x_seq, y_seq, vr_compensated, rcs, pose)  # live stream

Inputs are numpy arrays or torch tensors (any float dtype, any device);
``features`` are RAW, in the checkpoint's order ``pred.feature_names`` (the
feature normaliser of the checkpoint is applied inside).  Outputs follow the
input: numpy in -> numpy out, a tensor in -> a tensor on the input's device.
Labels index ``pred.class_names``.  NaN/inf inputs, wrong shapes and malformed
offsets raise ``ValueError``/``TypeError`` naming the argument.  Finite inputs so large that
the network's output overflows (features beyond about 1e17) raise
:class:`NonFiniteOutputError` (a ``ValueError``) rather than labels read off NaN;
:meth:`Predictor.push_scan` skips such a frame with a warning, as it skips frames with
NaN/inf fields.

How it runs
-----------
* CPU: eager ``torch.inference_mode`` forward, no padding.
* ``tf32=True`` (CUDA, opt-in): the forward's float32 matrix products run as TF32 on the tensor
  cores (``torch.backends.cuda.matmul.allow_tf32`` for the call, restored after it; the graphs
  are captured so).  At the paper's widths most of the forward's arithmetic is the positional
  encodings' second layer, ``(N k, C) x (C, C)`` at every block, which float32 runs on the
  slower SIMT units.  TF32 keeps 10 of float32's 23 mantissa bits in the products (sums stay
  float32), so probabilities move, by an amount not yet measured on a GPU (the CUDA test allows
  2e-2): compare the labels with the float32 ones on your data before you deploy it
  (``docs/model.md`` §9).  No effect on the CPU.
* ``compile=True`` (opt-in, off by default) runs the forward (normalisation,
  network, argmax) compiled by ``torch.compile`` (inductor, fullgraph; a failed
  compilation warns and falls back to the eager forward, see
  :class:`CompiledForward`).  It is off by default because on the GPU it has
  not earned its place yet: on an H200 (2026-12-16, ``bench_predictor.py
  --quick``) a 600-point cloud took 2.65 ms compiled + graph against 2.63 ms
  eager + graph, and its probabilities differed from the CPU's by up to
  5.7e-3 (0.7% of the labels of a random-weight model flipped, against none
  for the eager graph), more than reassociation explains; the cause is open
  (``benchmarks/RESULTS.md``).  It is on the CUDA side: the same padded,
  bucketed forward compiled by inductor for the CPU matches the eager CPU
  forward to about 1.5e-7 (a slow test in ``tests/test_predictor.py``).  Inductor fuses the LayerNorm / GELU / residual / positional-encoding tails,
  so the graph of a 600-point cloud holds far fewer kernels than the eager
  forward.  The first bucket compiles for its exact shapes; the next ones
  recompile a few times with symbolic sizes, sample counts and cloud counts
  (``torch._dynamo``'s automatic dynamic shapes), which then serve every later
  bucket.  On the CPU the compiled logits equal the eager ones up to
  floating-point reassociation (about 1e-6 relative).
* CUDA (``static_shapes=True``, the default there): every batch is padded to a
  *bucket* of rows (the next size of the series 64, 96, 128, 192, 256, 384, ...
  that holds the batch and the filler's minimum, ``model.bucket_padding(B)``:
  32 rows for one cloud) by appending one filler cloud, so the tensors have a
  static shape.  The filler also takes the rest of the bucket's fixed per-level
  totals (``grt.nn.model.bucket_plan``: the real clouds keep ``ceil(n/2)`` per
  level as always), and those totals and the per-level offsets are computed on
  the host from the host offsets, so the forward never reads a device value.
  The first batch of a (bucket, clouds) key runs the forward directly (a key
  seen once, like most batches of a split, is not worth a capture); the second
  is captured as a CUDA graph of the (compiled or eager) forward, after a
  warm-up on a side stream; later batches with that key only copy their rows
  and offsets into the static buffers and replay the graph, whatever their
  clouds' sizes within the bucket.  Clouds never exchange information in the
  network, so the filler does not change any real point's logits (up to
  floating-point reassociation in batched matrix products).
  :meth:`Predictor.warmup` captures graphs ahead of time.  At most :attr:`Predictor.max_graphs`
  graphs are kept (oldest dropped first); graphs share one memory pool, so a
  predictor must be used from one thread (one CUDA stream) at a time.
  ``static_shapes=True`` on the CPU runs the same padding eagerly (what the
  tests use to check the padding).

Streaming (:meth:`Predictor.push_scan`) keeps the accumulation window of
``grt.data.RadarScenes``: scans join a group in arrival order, a scan of a
sensor already in the group replaces the older one, and once the group holds
one scan of each of the four sensors it is emitted as a frame and a new, empty
group starts (the grouping is ``grt.data.build_clouds`` itself).  The frame's
points are moved into the car frame of its newest scan, exactly as the reader
does; a frame with a non-finite value in a used field is skipped, counted in
:attr:`Predictor.num_skipped` and warned about, like the reader's skipped
clouds.  See ``docs/data.md`` for the rule and ``docs/ops.md`` for the packed
layout (``offset`` = cumulative END row of each cloud).
"""

from __future__ import annotations

import math
import traceback
import warnings
from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

import numpy as np
import torch

from .data.labels import CLASS_NAMES, FEATURE_NAMES
from .data.radarscenes import SENSOR_IDS, _implausible, build_clouds, is_whole_number
from .graphs import capture
from .ops._checks import check_offset_values
from .ops._ref_sampling import check_coordinate_range, coordinate_limit
from .nn.model import bucket_plan
from .packed import filler_points
from .runs import cuda_tf32

__all__ = ["Predictor", "Frame", "bucket_size", "CompiledForward", "NonFiniteOutputError"]

#: Smallest bucket (rows) of the static-shape path.
MIN_BUCKET = 64


def bucket_size(n: int) -> int:
    """Rows of the bucket holding ``n`` rows: the smallest of 64, 96, 128, 192, 256, 384, ... that is ``>= n``
    (each size 1.5x or 1.33x the previous, so padding wastes at most a third)."""
    b = MIN_BUCKET
    while b < n:
        b = b * 3 // 2 if b & (b - 1) == 0 else b * 4 // 3
    return b


@dataclass
class Frame:
    """One emitted frame of :meth:`Predictor.push_scan`, rows oldest scan first.

    ``points`` (n, 2) float32 in the car frame of the newest scan, ``features``
    (n, F) float32 the model's raw input (``Predictor.feature_names``),
    ``labels`` (n,) int64, ``probs`` (n, C) float32 or ``None``,
    ``sensor_ids`` / ``scan_sizes``: sensor and detection count of each scan,
    oldest first; ``timestamp``: the newest scan's (as pushed, may be ``None``).
    """

    points: np.ndarray
    features: np.ndarray
    labels: np.ndarray
    probs: Optional[np.ndarray]
    sensor_ids: tuple
    scan_sizes: tuple
    timestamp: Optional[int]


@dataclass
class _Scan:
    sensor_id: int
    x_seq: np.ndarray
    y_seq: np.ndarray
    vr_compensated: np.ndarray
    rcs: np.ndarray
    pose: np.ndarray
    timestamp: Optional[int]


def _car_frame(x_seq: np.ndarray, y_seq: np.ndarray, pose: np.ndarray):
    # Same arithmetic as grt.data.RadarScenes.load (float64, then float32);
    # to be replaced by the reader's public function (see the report).
    px, py, yaw = pose
    dx, dy = x_seq - px, y_seq - py
    c, s = np.cos(yaw), np.sin(yaw)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite frames are skipped by the caller
        return (c * dx + s * dy).astype(np.float32), (-s * dx + c * dy).astype(np.float32)


def _float_rows(name: str, x, cols: int, rows: Optional[int] = None, coordinates: bool = False) -> torch.Tensor:
    """``x`` as a float32 ``(n, cols)`` tensor (on its own device), finite (``coordinates``: also within
    the kernels' range, :func:`grt.ops._ref_sampling.check_coordinate_range`), or a clear error; one
    device->host read of the largest magnitude on CUDA."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
    elif isinstance(x, (np.ndarray, list, tuple)):
        a = np.asarray(x)
        if a.dtype.kind not in "iuf":
            raise TypeError(f"{name} must hold real numbers, got dtype {a.dtype}")
        with np.errstate(over="ignore"):  # values beyond float32 become inf and are refused below
            t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    else:
        raise TypeError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")
    if t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{name} must be a real-valued array, got dtype {t.dtype}")
    if t.dim() != 2 or t.shape[1] != cols:
        raise ValueError(f"{name} must have shape (n, {cols}), got {tuple(t.shape)}")
    if rows is not None and t.shape[0] != rows:
        raise ValueError(f"{name} has {t.shape[0]} rows but points has {rows}")
    t = t.to(torch.float32)
    largest = float(t.abs().max()) if t.numel() else 0.0  # NaN and inf propagate
    if not math.isfinite(largest):
        row = int((~torch.isfinite(t).all(dim=1)).nonzero()[0])
        raise ValueError(f"{name} holds NaN or inf values (first in row {row}); predictions need finite inputs")
    if coordinates and largest > coordinate_limit(torch.float32, cols):
        check_coordinate_range(name, t)  # raises, with the rule in its message
    return t


def _host_offset(offset, n: int) -> torch.Tensor:
    """``offset`` (list, numpy or tensor of ints) as a checked CPU int64 tensor."""
    t = torch.as_tensor(offset.detach().cpu() if isinstance(offset, torch.Tensor) else np.asarray(offset))
    if t.numel() == 0:  # np.asarray([]) is float64
        t = t.to(torch.int64)
    if t.dim() != 1 or t.is_floating_point() or t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"offset must be a 1-D sequence of ints (cumulative end row of each cloud), "
                         f"got shape {tuple(t.shape)} and dtype {t.dtype}")
    if t.numel() == 0 and n:
        raise ValueError(f"offset is empty (no clouds) but points has {n} rows")
    t = t.to(torch.int64)
    check_offset_values("offset", t, n)
    return t


class NonFiniteOutputError(ValueError):
    """Finite inputs gave a NaN or inf output of the network (values far outside the range it
    was trained on overflow float32 inside it): :meth:`Predictor.predict` refuses to label them."""


class CompiledForward:
    """The eval forward ``(points, features, offset, num_samples) -> (logits, labels)`` of a model,
    the features normalised by ``mean``/``std`` first (when given).

    ``compile=True``: ``torch.compile(fullgraph=True)`` of the whole step (the normalisation, the
    network and the argmax: inductor fuses the LayerNorm / GELU / residual / positional-encoding
    tails into far fewer kernels).  The first call compiles for its sizes; a call of other sizes
    recompiles once with the point and sample counts as symbols (torch's automatic dynamic
    shapes), and one cloud against several is a separate compilation.  If compiling fails (no
    working inductor / Triton here), it warns once, keeps the traceback in :attr:`compile_error`
    and runs eagerly from then on.  ``compile=False``: eager.
    ``num_samples`` (the per-level totals, from host offsets) keep the call free of host syncs, so
    either way the call can be captured in a CUDA graph.  ``mark_non_finite=True``: rows whose
    logits hold NaN or inf get the label ``-1`` (the :class:`Predictor` refuses them).
    """

    def __init__(self, model: torch.nn.Module, mean=None, std=None, *, compile: bool = False,
                 mark_non_finite: bool = False):
        self.model, self._mean, self._std = model, mean, std
        self._mark_non_finite = mark_non_finite
        self._compiled = torch.compile(self._eager, fullgraph=True) if compile else None
        #: The formatted traceback of a failed compilation (``None`` while none failed).
        self.compile_error: str | None = None

    @property
    def compiled(self) -> bool:
        """Whether calls run the compiled step (``False`` after a failed compilation)."""
        return self._compiled is not None

    def _eager(self, points, features, offset, num_samples, level_offsets=None):
        if self._mean is not None:
            features = (features - self._mean) / self._std
        logits = self.model(points, features, offset, num_samples=num_samples, level_offsets=level_offsets)
        labels = logits.argmax(dim=1)
        if self._mark_non_finite:  # in the same graph: the caller reads the labels anyway
            labels = torch.where(torch.isfinite(logits).all(dim=1), labels, -1)
        return logits, labels

    def __call__(self, points, features, offset, num_samples, level_offsets=None):
        """``(logits, labels)``; ``level_offsets`` (optional) is an ``(L, B)`` tensor of the
        network's per-level offsets (``GaussianRadarTransformer.forward``'s, stacked)."""
        if self._compiled is not None:
            try:
                return self._compiled(points, features, offset, num_samples, level_offsets)
            except torch._dynamo.exc.TorchDynamoException as exc:
                self.compile_error = "".join(traceback.format_exception(exc))
                warnings.warn(f"torch.compile of the forward failed, running it eagerly: "
                              f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} "
                              f"(the traceback is in CompiledForward.compile_error)",
                              RuntimeWarning, stacklevel=2)
                self._compiled = None
        return self._eager(points, features, offset, num_samples, level_offsets)


class _StaticBatch:
    """Fixed-size input buffers of one bucket key and, on CUDA, the CUDA graph of the forward."""

    def __init__(self, infer, size: int, batch: int, num_samples: list, point_dim: int, channels: int,
                 device: torch.device, pool):
        self._infer, self._num_samples, self._pool = infer, num_samples, pool
        self._pad = filler_points(size, point_dim, device=device)
        self.points = self._pad.clone()
        self.features = torch.zeros(size, channels, device=device)
        self.offset = torch.zeros(batch, dtype=torch.int64, device=device)
        self.level_offsets = torch.zeros(len(num_samples), batch, dtype=torch.int64, device=device)
        self._graph = None
        self._calls = 0
        self._outputs = None

    def _load(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor,
              level_offsets: torch.Tensor) -> None:
        n = points.shape[0]
        self.points[:n].copy_(points)
        self.points[n:].copy_(self._pad[n:])
        self.features[:n].copy_(features)
        self.features[n:].zero_()
        self.offset.copy_(offset)
        self.level_offsets.copy_(level_offsets)

    def _forward(self):
        return self._infer(self.points, self.features, self.offset, self._num_samples, self.level_offsets)

    def _capture(self) -> None:
        self._graph, self._outputs = capture(self._forward, pool=self._pool, device=self.points.device)

    def __call__(self, points, features, offset, level_offsets):
        """``(logits, labels)`` of all ``size`` rows (static buffers on CUDA: read before the next call)."""
        self._load(points, features, offset, level_offsets)
        if self.points.device.type != "cuda":
            return self._forward()
        if self._graph is None:
            self._calls += 1
            if self._calls < 2:  # a key seen once (most batches of a split) is not worth a capture
                return self._forward()
            self._capture()
        self._graph.replay()
        return self._outputs


def _resolve_device(device) -> torch.device:
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={str(device)!r} but CUDA is not available")
    return device


def first_non_finite(named_tensors) -> Optional[str]:
    """Name of the first floating-point tensor of ``(name, tensor)`` pairs holding NaN/inf, else ``None``."""
    for name, t in named_tensors:
        if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            return name
    return None


def _implausible_fields(scans: list, feature_names) -> list:
    """The fields of a frame's scans that the data reader's rule refuses: NaN, inf or beyond
    ``PLAUSIBLE_LIMITS`` in the positions, the newest scan's pose, or a used feature's column."""
    cols = {"x_seq": [s.x_seq for s in scans], "y_seq": [s.y_seq for s in scans]}
    if "v" in feature_names:
        cols["vr_compensated"] = [s.vr_compensated for s in scans]
    if "rcs" in feature_names:
        cols["rcs"] = [s.rcs for s in scans]
    bad = [name for name, parts in cols.items() if _implausible(np.concatenate(parts), name).any()]
    pose = scans[-1].pose
    bad += [f"pose {name}" for name, value in zip(("x_seq", "y_seq", "yaw_seq"), pose)
            if _implausible(np.asarray([value]), name).any()]
    return bad


class Predictor:
    """Labels per detection from a trained GRT (see the module docstring).

    Args:
        model: a ``grt.nn.GaussianRadarTransformer`` (moved to ``device``, put in eval mode).
        normalizer: the checkpoint's ``grt.data.FeatureNormalizer`` or ``None``.
        feature_names: the model's input columns, in order (default: ``x, y, v, rcs``).
        class_names: names of the output classes (default: ``grt.data.CLASS_NAMES``).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``None``/``"auto"`` (CUDA if available).
        static_shapes: pad to buckets (CUDA graphs on CUDA); default: on for CUDA, off for CPU.
        compile: run the forward compiled by ``torch.compile`` (inductor; inside the CUDA graphs on
            CUDA, see :class:`CompiledForward`); default ``False``, the eager forward (see "How it
            runs" for why the compiled one is opt-in).
        tf32: TF32 matrix products on CUDA (see "How it runs"); default ``False``, float32.
    """

    #: CUDA graphs kept at most (the oldest is dropped first).
    max_graphs = 64

    def __init__(self, model: torch.nn.Module, normalizer=None, *, feature_names: Sequence[str] = FEATURE_NAMES,
                 class_names: Sequence[str] = CLASS_NAMES, device=None, static_shapes: Optional[bool] = None,
                 compile: bool = False, tf32: bool = False):
        self.device = _resolve_device(device)
        if not isinstance(tf32, bool):
            raise TypeError(f"tf32 must be True or False, got {tf32!r}")
        #: whether CUDA forwards run their float32 matrix products as TF32 (fixed at construction:
        #: the captured graphs keep the kernels chosen at capture)
        self.tf32 = tf32 and self.device.type == "cuda"
        bad = first_non_finite(model.state_dict().items())
        if bad is not None:
            raise ValueError(f"model: {bad} holds NaN or inf values; a non-finite model cannot predict")
        dtypes = sorted({str(p.dtype) for p in model.parameters()} - {str(torch.float32)})
        if dtypes:  # the inputs are made float32 (see _as_rows); the network's layers need the same
            raise TypeError(f"model: the Predictor runs float32 models, this one has {', '.join(dtypes)} "
                            f"parameters (model.float())")
        self.model = model.to(self.device).eval()
        self.feature_names = tuple(feature_names)
        self.class_names = tuple(class_names)
        self.point_dim = int(model.point_dim)
        channels = int(model.in_channels)
        if len(self.feature_names) != channels or len(set(self.feature_names)) != channels:
            raise ValueError(f"feature_names has {len(self.feature_names)} names "
                             f"({len(set(self.feature_names))} distinct) but the model takes {channels} input features")
        if len(self.class_names) != int(model.num_classes):
            raise ValueError(f"class_names has {len(self.class_names)} names but the model has "
                             f"{int(model.num_classes)} output classes")
        self._mean = self._std = None
        if normalizer is not None:
            self._mean = normalizer.mean.to(self.device, torch.float32)
            self._std = normalizer.std.to(self.device, torch.float32)
            if self._mean.numel() != channels or not bool((self._std > 0).all()):
                raise ValueError("normalizer must have one mean/std per input feature and std > 0")
        self.static_shapes = self.device.type == "cuda" if static_shapes is None else bool(static_shapes)
        self._forward = CompiledForward(self.model, self._mean, self._std, compile=bool(compile),
                                        mark_non_finite=True)
        self._static: dict = {}
        self._pool = torch.cuda.graph_pool_handle() if self.device.type == "cuda" and self.static_shapes else None
        self._window: list = []
        self._last_timestamp: Optional[int] = None
        #: frames of :meth:`push_scan` dropped for non-finite values
        self.num_skipped = 0

    @classmethod
    def from_checkpoint(cls, path, device=None, *, static_shapes: Optional[bool] = None,
                        compile: bool = False, tf32: bool = False) -> "Predictor":
        """A predictor for a checkpoint written by ``grt train`` (``best.pt`` / ``last.pt``).

        Raises ``grt.checkpoint.CheckpointError`` for a missing, corrupt or
        non-finite checkpoint."""
        from .predict import load_model

        device = _resolve_device(device)
        model, normalizer, state = load_model(path, device)
        features = state.get("features") or state["train_config"]["features"]
        return cls(model, normalizer, feature_names=features, class_names=state["class_names"], device=device,
                   static_shapes=static_shapes, compile=compile, tf32=tf32)

    # ------------------------------------------------------------------ forward
    @property
    def compiled(self) -> bool:
        """Whether the forward runs compiled (see the ``compile`` argument)."""
        return self._forward.compiled

    @property
    def compile_error(self) -> Optional[str]:
        """The traceback of a failed compilation (``compile=True``), else ``None``."""
        return self._forward.compile_error

    def _static_batch(self, size: int, offset: torch.Tensor, counts: list) -> _StaticBatch:
        key = (size, offset.numel())
        runner = self._static.pop(key, None)
        if runner is None:
            while len(self._static) >= self.max_graphs:
                self._static.pop(next(iter(self._static)))
            runner = _StaticBatch(self._forward, size, offset.numel(), counts, self.point_dim,
                                  len(self.feature_names), self.device, self._pool)
        self._static[key] = runner  # (re)inserted as the most recently used
        return runner

    def _run(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor):
        """``(logits, labels)`` of the real rows on the predictor's device; on CUDA views of the
        graph's static outputs, valid until the next call."""
        n = points.shape[0]
        if n == 0:
            return torch.zeros(0, len(self.class_names), device=self.device), torch.zeros(
                0, dtype=torch.int64, device=self.device)
        if not self.static_shapes:
            counts = self.model.sample_counts(offset)
            return self._forward(points.to(self.device), features.to(self.device), offset.to(self.device), counts)
        # the filler cloud takes the rest of the bucket's fixed per-level totals (host offsets: no
        # device read), so every batch of a bucket and cloud count replays one graph
        size = bucket_size(n + self.model.bucket_padding(offset.numel()))
        padded, levels, totals = bucket_plan(offset, size, ratio=self.model.ratio,
                                             stages=len(self.model.widths) - 1)
        runner = self._static_batch(size, padded, totals)
        logits, labels = runner(points, features, padded, levels)
        return logits[:n], labels[:n]

    @staticmethod
    def _like(t: torch.Tensor, ref):
        """A copy of ``t`` as the user's input came: a tensor on its device, or a numpy array."""
        return t.to(ref.device, copy=True) if isinstance(ref, torch.Tensor) else t.cpu().numpy()

    @torch.inference_mode()
    def _predict(self, points, features, offset, return_probs: bool):
        pts = _float_rows("points", points, self.point_dim, coordinates=True)
        feats = _float_rows("features", features, len(self.feature_names), rows=pts.shape[0])
        offset = _host_offset([pts.shape[0]] if offset is None else offset, pts.shape[0])
        with cuda_tf32(self.tf32):
            logits, labels = self._run(pts, feats, offset)
        out = self._like(labels, points)
        bad = out < 0
        if bool(bad.any()):
            raise NonFiniteOutputError(
                f"the network's output is NaN or inf for {int(bad.sum())} of {len(out)} detections (first in "
                f"row {int(bad.nonzero()[0][0])}), although points and features are finite: values far beyond "
                f"the training data's range (largest |feature| {float(feats.abs().max()):g}, largest |point| "
                f"{float(pts.abs().max()):g}) overflow float32 inside the network")
        if not return_probs:
            return out
        return out, self._like(torch.softmax(logits, dim=1), points)

    def predict_batch(self, points, features, offset, *, return_probs: bool = False):
        """Labels of packed clouds: ``points (N, D)``, raw ``features (N, F)``, ``offset (B,)``
        (cumulative end rows, as ``grt.data.collate`` gives) -> ``labels (N,)`` int64
        (and ``probs (N, C)`` float32 with ``return_probs=True``)."""
        return self._predict(points, features, offset, return_probs)

    def predict(self, points, features, *, return_probs: bool = False):
        """Labels of one cloud: ``points (n, D)``, raw ``features (n, F)`` -> ``labels (n,)``
        (and ``probs (n, C)`` with ``return_probs=True``)."""
        return self._predict(points, features, None, return_probs)

    def predict_proba(self, points, features):
        """Class probabilities ``(n, C)`` of one cloud."""
        return self.predict(points, features, return_probs=True)[1]

    def warmup(self, sizes: Iterable[int], clouds: int = 1) -> None:
        """Run (and on CUDA compile and capture) the forward for batches of ``clouds`` clouds of
        each total size in ``sizes``, so later calls of those shapes only replay."""
        g = torch.Generator().manual_seed(0)
        for n in sizes:
            n = int(n)
            ends = torch.linspace(0, n, clouds + 1)[1:].round().to(torch.int64)
            points = torch.rand(n, self.point_dim, generator=g) * 50
            features = torch.randn(n, len(self.feature_names), generator=g)
            for _ in range(2):  # the second call of a key captures its graph
                self.predict_batch(points, features, ends)

    # ------------------------------------------------------------------ streaming
    def reset(self) -> None:
        """Forget the scans of the open accumulation window (and the last timestamp seen)."""
        self._window = []
        self._last_timestamp = None

    def push_scan(self, sensor_id: int, x_seq, y_seq, vr_compensated, rcs, pose, *,
                  timestamp: Optional[int] = None, return_probs: bool = False) -> Optional[Frame]:
        """Add one radar scan; returns a :class:`Frame` when it completes the window, else ``None``.

        Args:
            sensor_id: 1..4 (RadarScenes' ``sensor_id``).
            x_seq, y_seq: ``(n,)`` detection positions in the sequence frame (m).
            vr_compensated: ``(n,)`` ego-motion compensated radial velocity (m/s).
            rcs: ``(n,)`` radar cross section (dBsm).
            pose: ``(x_seq, y_seq, yaw_seq)`` of the car at this scan (odometry).
            timestamp: optional int; must not decrease from scan to scan, across frames too
                (:meth:`reset` starts over).
            return_probs: also fill ``Frame.probs``.
        """
        unknown = [f for f in self.feature_names if f not in FEATURE_NAMES]
        if unknown:
            raise ValueError(f"push_scan builds the features {', '.join(FEATURE_NAMES)} of a scan; this "
                             f"predictor's feature_names also hold {unknown} (use predict for those)")
        scan = self._make_scan(sensor_id, x_seq, y_seq, vr_compensated, rcs, pose, timestamp)
        if scan.timestamp is not None:
            self._last_timestamp = scan.timestamp
        self._window.append(scan)
        groups = build_clouds([s.sensor_id for s in self._window])
        if len(groups) == 0:
            latest = {s.sensor_id: s for s in self._window}  # what the open group holds
            self._window = [s for s in self._window if latest[s.sensor_id] is s]
            return None
        scans = [self._window[j] for j in sorted(groups[0])]
        self._window = []
        return self._frame(scans, return_probs)

    def _make_scan(self, sensor_id, x_seq, y_seq, vr_compensated, rcs, pose, timestamp) -> _Scan:
        if isinstance(sensor_id, bool) or not isinstance(sensor_id, (int, np.integer)) or \
                int(sensor_id) not in SENSOR_IDS:
            raise ValueError(f"sensor_id must be one of {SENSOR_IDS}, got {sensor_id!r}")
        cols = {}
        for name, a in (("x_seq", x_seq), ("y_seq", y_seq), ("vr_compensated", vr_compensated), ("rcs", rcs)):
            a = np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a)
            if a.ndim != 1 or a.dtype.kind not in "iuf":
                raise ValueError(f"{name} must be a 1-D array of numbers, got shape {a.shape} and dtype {a.dtype}")
            cols[name] = a
        if len({len(a) for a in cols.values()}) != 1:
            raise ValueError("x_seq, y_seq, vr_compensated and rcs must have one value per detection, got lengths "
                             f"{[len(a) for a in cols.values()]}")
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape != (3,):
            raise ValueError(f"pose must be (x_seq, y_seq, yaw_seq), got {pose.shape[0]} values")
        if timestamp is not None and not is_whole_number(timestamp):
            raise ValueError(f"timestamp must be an int (microseconds, as in RadarScenes), got {timestamp!r}")
        if timestamp is not None and self._last_timestamp is not None and int(timestamp) < self._last_timestamp:
            raise ValueError(f"timestamp {timestamp} is older than the previous scan's "
                             f"({self._last_timestamp}); scans must be pushed in time order (reset() starts over)")
        return _Scan(int(sensor_id), cols["x_seq"].astype(np.float64), cols["y_seq"].astype(np.float64),
                     cols["vr_compensated"].astype(np.float32), cols["rcs"].astype(np.float32), pose,
                     None if timestamp is None else int(timestamp))

    def _frame(self, scans: list, return_probs: bool) -> Optional[Frame]:
        newest = scans[-1]
        bad = _implausible_fields(scans, self.feature_names)
        if bad:
            self.num_skipped += 1
            warnings.warn(f"Predictor.push_scan: skipped a frame with NaN, inf or implausible values in "
                          f"{', '.join(bad)} (beyond grt.data.radarscenes.PLAUSIBLE_LIMITS, as the data reader "
                          f"skips them; {self.num_skipped} skipped so far)", stacklevel=3)
            return None
        x, y = _car_frame(np.concatenate([s.x_seq for s in scans]), np.concatenate([s.y_seq for s in scans]),
                          newest.pose)
        cols = {"x": x, "y": y, "v": np.concatenate([s.vr_compensated for s in scans]),
                "rcs": np.concatenate([s.rcs for s in scans])}
        points = np.stack([x, y], axis=1)
        features = np.stack([cols[f] for f in self.feature_names], axis=1).astype(np.float32, copy=False)
        try:  # (every used field passed the screen above, so points and features are finite)
            out = self.predict(points, features, return_probs=return_probs)
        except NonFiniteOutputError as exc:
            self.num_skipped += 1
            warnings.warn(f"Predictor.push_scan: skipped a frame: {exc} ({self.num_skipped} skipped so far)",
                          stacklevel=3)
            return None
        labels, probs = out if return_probs else (out, None)
        return Frame(points=points, features=features, labels=labels, probs=probs,
                     sensor_ids=tuple(s.sensor_id for s in scans), scan_sizes=tuple(len(s.x_seq) for s in scans),
                     timestamp=newest.timestamp)
