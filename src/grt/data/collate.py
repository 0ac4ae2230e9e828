"""Batching of clouds into the packed layout of :mod:`grt.packed`, the batch as one byte
buffer for the trip from a DataLoader worker to the GPU (:class:`PackedBatch`), and feature
scaling.

``offset2batch`` / ``batch2offset`` (Pointcept's names) are
:func:`grt.packed.batch_from_offsets` / :func:`grt.packed.offsets_from_batch`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..packed import batch_from_offsets as offset2batch, offsets_from_batch as batch2offset
from .transforms import spread_indices

__all__ = ["collate", "collate_packed", "PackedBatch", "FeatureNormalizer", "offset2batch", "batch2offset"]

_PACKED = {"points": torch.float32, "features": torch.float32, "labels": torch.int64}


def _as_tensor(x, dtype, key, i):
    t = torch.as_tensor(np.asarray(x)) if not isinstance(x, torch.Tensor) else x
    if key == "points" and (t.dim() != 2 or t.shape[1] < 1):
        raise ValueError(f"collate: items[{i}]['points'] must be (n, D), got shape {tuple(t.shape)}")
    if key == "features" and t.dim() != 2:
        raise ValueError(f"collate: items[{i}]['features'] must be (n, F), got shape {tuple(t.shape)}")
    if key == "labels" and t.dim() != 1:
        raise ValueError(f"collate: items[{i}]['labels'] must be (n,), got shape {tuple(t.shape)}")
    if key == "labels" and (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool):
        # a cast would turn 1.7 into 1 and NaN into the lowest int64, silently
        raise TypeError(f"collate: items[{i}]['labels'] must hold integer class ids, got dtype {t.dtype}")
    if t.dtype == torch.float64 and dtype == torch.float32:
        _check_float32_range(t, key, i)
    return t.to(dtype)


def _check_float32_range(t: torch.Tensor, key: str, i: int) -> None:
    """Refuse finite float64 values that the float32 batch would turn into inf (a silent change of
    the data; NaN and inf themselves pass through, for the reader and the model to deal with)."""
    big = torch.isfinite(t) & (t.abs() > torch.finfo(torch.float32).max)
    if bool(big.any()):
        row = int(big.nonzero()[0, 0])
        raise ValueError(f"collate: items[{i}]['{key}'] holds finite values beyond float32's range "
                         f"(first in row {row}: {float(t[big][0]):.3g}); the batch is float32")


def collate(items: Sequence[dict]) -> dict:
    """Pack a list of cloud items into one batch (the layout of :mod:`grt.packed`).

    Returns ``points`` (N, 2) float32, ``features`` (N, F) float32, ``labels``
    (N,) int64 (only if every item has labels), ``offset`` (B,) int64 with
    ``offset[b]`` the END row of cloud ``b`` (no leading zero, ``offset[-1] ==
    N``; empty clouds repeat the previous value).  Every other key is collected
    into a list of length B (``uuids``, ``track_ids``: list of per-cloud arrays;
    ``sequence``, ``timestamp``: lists).
    """
    if len(items) == 0:
        raise ValueError("collate: items is empty")
    out: dict = {}
    sizes = []
    for i, it in enumerate(items):
        if "points" not in it or "features" not in it:
            raise ValueError(f"collate: items[{i}] lacks 'points' or 'features' (keys {sorted(it)})")
        n = len(it["points"])
        if len(it["features"]) != n or ("labels" in it and len(it["labels"]) != n):
            raise ValueError(f"collate: items[{i}] has {n} points but {len(it['features'])} feature rows"
                             + (f" and {len(it['labels'])} labels" if "labels" in it else ""))
        sizes.append(n)
    for key, what in (("points", "point dimensions"), ("features", "feature widths")):
        for i, it in enumerate(items):
            if len(np.shape(it[key])) != 2:
                raise ValueError(f"collate: items[{i}]['{key}'] must be (n, {'D' if key == 'points' else 'F'}), "
                                 f"got shape {tuple(np.shape(it[key]))}")
        widths = {np.shape(it[key])[1] for it in items}
        if len(widths) != 1:
            raise ValueError(f"collate: items have different {what} {sorted(widths)}")
    for key, dt in _PACKED.items():
        if key == "labels" and not all("labels" in it for it in items):
            continue
        out[key] = torch.cat([_as_tensor(it[key], dt, key, i) for i, it in enumerate(items)], 0)
    out["offset"] = torch.as_tensor(np.cumsum(sizes), dtype=torch.int64)
    keys = []
    for it in items:
        keys += [k for k in it if k not in _PACKED and k not in keys]
    for k in keys:
        out[k] = [it.get(k) for it in items]
    return out


class PackedBatch:
    """The tensors of a batch back to back in one ``uint8`` buffer (each 256-byte aligned).

    A DataLoader worker hands a tensor to the main process through shared memory, one
    file-descriptor exchange with the worker per tensor storage; one buffer makes that one
    exchange per batch, one pinned copy (``pin_memory``, called by the DataLoader's pinning
    thread) and one host-to-device copy (:meth:`to`).  Non-tensor entries (lists) are kept
    as they are.
    """

    ALIGN = 256

    def __init__(self, buffer: torch.Tensor, layout: tuple, rest: dict):
        self.buffer, self.layout, self.rest = buffer, layout, rest

    @classmethod
    def of(cls, batch: dict) -> "PackedBatch":
        tensors = {k: v.contiguous() for k, v in batch.items() if isinstance(v, torch.Tensor)}
        layout, start = [], 0
        for key, t in tensors.items():
            nbytes = t.numel() * t.element_size()
            layout.append((key, t.dtype, tuple(t.shape), start, nbytes))
            start += -(-nbytes // cls.ALIGN) * cls.ALIGN
        buffer = torch.empty(start, dtype=torch.uint8)
        for (key, _, _, a, nbytes), t in zip(layout, tensors.values()):
            if nbytes:
                buffer[a:a + nbytes] = t.reshape(-1).view(torch.uint8)
        return cls(buffer, tuple(layout), {k: v for k, v in batch.items() if k not in tensors})

    def pin_memory(self) -> "PackedBatch":
        return PackedBatch(self.buffer.pin_memory(), self.layout, self.rest)

    def views(self, buffer: torch.Tensor) -> dict:
        """The batch's tensors as views of ``buffer``, a copy of :attr:`buffer` (on any device)."""
        return {key: buffer[a:a + nbytes].view(dtype).view(shape) for key, dtype, shape, a, nbytes in self.layout}

    def to(self, device, non_blocking: bool = False) -> dict:
        """The batch dict on ``device`` (its tensors views of one copy of the buffer)."""
        return {**self.views(self.buffer.to(device, non_blocking=non_blocking)), **self.rest}

    def unpack(self) -> dict:
        """The batch dict on the host (views of the buffer)."""
        return self.to(self.buffer.device)


def collate_packed(items: Sequence[dict]) -> PackedBatch:
    """:func:`collate` as a :class:`PackedBatch` (the training loader's ``collate_fn``)."""
    return PackedBatch.of(collate(items))


class BucketCollate:
    """:func:`collate_packed` with every batch padded to a size bucket (``grt train --bucket-points``).

    The batch of ``N`` points in ``B`` clouds gets one filler cloud (zero features, labels
    ``ignore_index``) up to the next multiple of ``granularity`` of at least
    ``N + bucket_padding(B)`` points (:func:`grt.nn.model.pad_to_bucket`), and carries the
    per-level ``level_offsets`` (one ``(L, B + 1)`` tensor) and ``num_samples`` (a list) that make
    every batch of a bucket the same shapes at every level: the static shapes a CUDA graph or a
    compiled step with few graphs needs.  ``real_points`` / ``real_clouds`` are ``N`` and ``B``.
    Picklable (DataLoader workers run it).
    """

    def __init__(self, granularity: int, ratio: float, stages: int, ignore_index: int = -100):
        if isinstance(granularity, bool) or not isinstance(granularity, int) or granularity < 1:
            raise ValueError(f"BucketCollate: granularity must be an int >= 1, got {granularity!r}")
        self.granularity, self.ratio, self.stages, self.ignore_index = granularity, ratio, stages, ignore_index

    def __call__(self, items: Sequence[dict]) -> PackedBatch:
        from ..nn.model import bucket_padding, pad_to_bucket

        batch = collate(items)
        n, b = batch["points"].shape[0], batch["offset"].shape[0]
        g = self.granularity
        bucket = -(-(n + bucket_padding(b, self.ratio, self.stages)) // g) * g
        pad = pad_to_bucket(batch["points"], batch["features"], batch["offset"], bucket, ratio=self.ratio,
                            stages=self.stages, labels=batch.get("labels"), ignore_index=self.ignore_index)
        out = {k: pad[k] for k in ("points", "features", "offset", "labels") if k in pad}
        out["level_offsets"] = pad["level_offsets"]
        out.update(num_samples=pad["num_samples"], real_points=n, real_clouds=b)
        out.update({k: v for k, v in batch.items() if k not in out and k not in _PACKED and k != "offset"})
        return PackedBatch.of(out)


class FeatureNormalizer:
    """Per-column standardisation ``(features - mean) / std`` of the input features.

    Fit on the train split (``fit``), keep with the model (``state_dict`` holds
    plain lists, so it survives ``torch.load(weights_only=True)`` and JSON), and
    rebuild with :meth:`from_state_dict`.  ``__call__`` takes a ``(N, F)``
    tensor (or array) and returns a float tensor on the input's device.
    """

    def __init__(self, mean=None, std=None, names: Sequence[str] | None = None, eps: float = 1e-6):
        self.mean = None if mean is None else torch.as_tensor(mean, dtype=torch.float64).reshape(-1)
        self.std = None if std is None else torch.as_tensor(std, dtype=torch.float64).reshape(-1)
        if self.mean is not None and self.std is not None and self.mean.shape != self.std.shape:
            raise ValueError(f"mean {tuple(self.mean.shape)} and std {tuple(self.std.shape)} differ in shape")
        if self.mean is not None and not bool(torch.isfinite(self.mean).all()):
            raise ValueError(f"FeatureNormalizer: mean must be finite, got {self.mean.tolist()}")
        if self.std is not None and not bool((torch.isfinite(self.std) & (self.std > 0)).all()):
            raise ValueError(f"FeatureNormalizer: std must be finite and > 0, got {self.std.tolist()}")
        self.names = None if names is None else tuple(names)
        self.eps = float(eps)

    def fit(self, dataset, max_items: int | None = None) -> "FeatureNormalizer":
        """Compute mean/std over all points of ``dataset`` (or ``max_items`` clouds
        spread evenly over it).  Uses ``dataset.load(i)`` (no augmentation) when
        the dataset has it, else ``dataset[i]``."""
        n = len(dataset)
        if n == 0:
            raise ValueError("FeatureNormalizer.fit: dataset is empty")
        if max_items is not None and max_items < n:
            if max_items < 1:
                raise ValueError(f"max_items must be >= 1, got {max_items}")
            ids = spread_indices(n, max_items)
        else:
            ids = np.arange(n)
        get = getattr(dataset, "load", None) or dataset.__getitem__
        s = s2 = shift = None
        count = 0
        for i in ids:
            f = np.asarray(get(int(i))["features"], dtype=np.float64)
            if not np.isfinite(f).all():
                raise ValueError(f"FeatureNormalizer.fit: item {int(i)} has NaN or inf features")
            if not len(f):
                continue
            if shift is None:
                # sums about a shift near the mean (the first cloud's): E[x^2] - E[x]^2 about 0 would
                # lose the variance of columns far from 0 (1e9 +- 0.5 gave a std of 1)
                shift, s, s2 = f.mean(0), np.zeros(f.shape[1]), np.zeros(f.shape[1])
            d = f - shift
            s += d.sum(0)
            s2 += (d * d).sum(0)
            count += len(f)
        if count == 0:
            raise ValueError("FeatureNormalizer.fit: the dataset has no points")
        mean = shift + s / count
        var = np.maximum(s2 / count - (s / count) ** 2, 0.0)
        std = np.sqrt(var)
        std[std < self.eps] = 1.0
        self.mean = torch.as_tensor(mean)
        self.std = torch.as_tensor(std)
        names = getattr(dataset, "features", None)
        self.names = tuple(names) if names is not None else None
        return self

    def __call__(self, features):
        if self.mean is None:
            raise RuntimeError("FeatureNormalizer is not fitted (call fit or from_state_dict)")
        t = torch.as_tensor(features)
        if t.dim() != 2 or t.shape[1] != self.mean.numel():
            raise ValueError(f"features must be (N, {self.mean.numel()}), got shape {tuple(t.shape)}")
        if not t.is_floating_point():
            t = t.float()
        mean = self.mean.to(device=t.device, dtype=t.dtype)
        std = self.std.to(device=t.device, dtype=t.dtype)
        return (t - mean) / std

    def state_dict(self) -> dict:
        if self.mean is None:
            raise RuntimeError("FeatureNormalizer is not fitted")
        return {"mean": self.mean.tolist(), "std": self.std.tolist(),
                "names": None if self.names is None else list(self.names), "eps": self.eps}

    @classmethod
    def from_state_dict(cls, d: dict) -> "FeatureNormalizer":
        try:
            return cls(d["mean"], d["std"], d.get("names"), d.get("eps", 1e-6))
        except KeyError as e:
            raise ValueError(f"FeatureNormalizer state dict lacks {e}") from e

    def __repr__(self) -> str:
        if self.mean is None:
            return "FeatureNormalizer(unfitted)"
        return (f"FeatureNormalizer(names={self.names}, mean={[round(x, 3) for x in self.mean.tolist()]}, "
                f"std={[round(x, 3) for x in self.std.tolist()]})")
