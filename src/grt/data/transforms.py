"""Train-time augmentation of cloud items (dicts as :class:`grt.data.RadarScenes` returns).

Every transform maps an item to a new item (inputs are not modified) and keeps
``points``, the ``x``/``y`` feature columns, ``labels``, ``uuids`` and
``track_ids`` row-aligned.

Doppler semantics.  The feature ``v`` is the ego-motion compensated radial
velocity ``v = v_target . u``, ``u`` the unit line of sight.  The geometric
augmentations act about the car-frame origin (the rear axle, within ~4 m of
every sensor, so lines of sight through it are a close stand-in for the
sensors'):

* rotation by ``theta`` about the origin rotates a target's position and its
  velocity together, so ``v_target . u`` is unchanged: ``v`` is kept as is and
  only the points and the x/y feature columns turn.  (Rotating points while
  also "rotating" ``v`` would be wrong: it is a scalar along the line of
  sight, not a vector in the plane);
* scaling by ``s`` moves a target along its line of sight, so ``u`` and hence
  ``v`` are unchanged (it is a scene with targets slightly nearer/farther);
* jitter moves points by centimetres, far below any change of ``u`` that
  would matter for ``v``;
* instance pasting places an object from another cloud at its own range and
  a random azimuth (a rotation about the origin), so by the same argument its
  points keep their ``v``; ``rcs`` is kept too (same range).

Use :func:`train_transform` to build the default pipeline.
"""

from __future__ import annotations

import math
import os
from typing import Callable, Sequence

import numpy as np

from .labels import FEATURE_NAMES, IGNORE_INDEX, STATIC

__all__ = ["Compose", "RandomGeometry", "RandomScale", "RandomRotation", "RandomJitter", "InstanceBank",
           "InstanceAugmentation", "train_transform", "spread_indices"]

_ROW_KEYS = ("points", "features", "labels", "uuids", "track_ids")
# the ego car's footprint in the car frame (rear axle at the origin): [x_min, y_min], [x_max, y_max]
_EGO_BOX = (np.array([-1.1, -1.0]), np.array([4.0, 1.0]))


def spread_indices(n: int, m: int | None) -> np.ndarray:
    """``min(n, m)`` distinct indices into ``range(n)``, spread evenly (first and last
    included), sorted, int64; all of ``range(n)`` when ``m`` is ``None`` or ``>= n``.

    The one rule for "a subset of ``m`` clouds of a data set" (instance bank,
    feature statistics, limited splits).  ``m < 0`` raises ``ValueError``.
    """
    if m is not None and m < 0:
        raise ValueError(f"m must be >= 0, got {m}")
    if m is None or m >= n:
        return np.arange(n, dtype=np.int64)
    return np.linspace(0, n - 1, m).round().astype(np.int64)


class _Random:
    """Own numpy generator, reseeded in every process (DataLoader workers draw
    different numbers: seeded from ``torch.initial_seed()`` unless ``seed``).

    Every transform's ``__call__(item, rng=None)`` draws from ``rng`` when it is
    given (one generator per item, as :class:`grt.runs.TrainItems` passes it) and
    from this own generator otherwise."""

    def __init__(self, seed=None):
        self.seed = seed
        self._rng = None
        self._pid = None

    @property
    def rng(self) -> np.random.Generator:
        if self._rng is None or self._pid != os.getpid():
            seed = self.seed
            if seed is None:
                import torch

                seed = torch.initial_seed()
            self._rng = np.random.default_rng([int(seed) % 2**63, os.getpid()] if self.seed is None else int(seed))
            self._pid = os.getpid()
        return self._rng

    def __getstate__(self):
        d = self.__dict__.copy()
        d["_rng"] = None
        d["_pid"] = None
        return d


def _xy_cols(features: Sequence[str]):
    features = tuple(features)
    return (features.index("x") if "x" in features else None, features.index("y") if "y" in features else None)


class Compose:
    """Apply ``transforms`` in order (all drawing from ``rng`` when it is given)."""

    def __init__(self, transforms: Sequence[Callable]):
        self.transforms = list(transforms)

    def __call__(self, item: dict, rng: np.random.Generator | None = None) -> dict:
        for t in self.transforms:
            item = t(item, rng)
        return item

    def __repr__(self):
        return "Compose(" + ", ".join(repr(t) for t in self.transforms) + ")"


class RandomGeometry(_Random):
    """Scaling, rotation and jitter about the origin in one pass: ``xy' = s R(theta) xy + noise``
    with ``s ~ U(scale)``, ``theta ~ U(-max_angle, max_angle)`` and ``noise ~ N(0, sigma)``
    clipped to ``+-clip``, applied to the points and to the x/y feature columns alike
    (``v``, ``rcs`` kept; see the module docstring).  ``scale=None``, ``max_angle=0`` or
    ``sigma=0`` leave that part out (and draw nothing for it)."""

    def __init__(self, scale=None, max_angle=0.0, sigma=0.0, clip=0.1, features=FEATURE_NAMES, seed=None):
        if scale is not None and not 0 < scale[0] <= scale[1]:
            raise ValueError(f"RandomScale: need 0 < low <= high, got low={scale[0]}, high={scale[1]}")
        if not 0 <= max_angle < math.inf:
            raise ValueError(f"RandomRotation: max_angle must be finite and >= 0, got {max_angle}")
        if not (0 <= sigma < math.inf and 0 <= clip < math.inf):  # NaN too: it would make every point NaN
            raise ValueError(f"RandomJitter: sigma and clip must be finite and >= 0, got {sigma}, {clip}")
        super().__init__(seed)
        self.scale, self.max_angle, self.sigma, self.clip = scale, float(max_angle), float(sigma), float(clip)
        self.features = tuple(features)
        self.cx, self.cy = _xy_cols(self.features)

    def __call__(self, item, rng=None):
        rng = self.rng if rng is None else rng
        m = np.eye(2)
        if self.scale is not None:
            m *= rng.uniform(*self.scale)
        if self.max_angle:
            th = rng.uniform(-self.max_angle, self.max_angle)
            c, s = np.cos(th), np.sin(th)
            m = np.array([[c, -s], [s, c]]) @ m
        points = np.array(item["points"], dtype=np.float32)
        noise = 0.0
        if self.sigma:
            noise = np.clip(rng.normal(0, self.sigma, (len(points), 2)), -self.clip, self.clip)
        points[:, :2] = points[:, :2] @ m.T + noise
        features = np.array(item["features"], dtype=np.float32)
        if self.cx is not None and self.cy is not None:
            cols = [self.cx, self.cy]
            features[:, cols] = features[:, cols] @ m.T + noise
        elif self.cx is not None or self.cy is not None:  # one coordinate is a feature: take it from the points
            col, axis = (self.cx, 0) if self.cx is not None else (self.cy, 1)
            features[:, col] = points[:, axis]
        return {**item, "points": points, "features": features}

    def __repr__(self):
        return (f"RandomGeometry(scale={self.scale}, max_angle={self.max_angle:.3f}, sigma={self.sigma}, "
                f"clip={self.clip})")


class RandomScale(RandomGeometry):
    """Scale points (and the x/y features) by ``s ~ U(low, high)`` about the origin; ``v``, ``rcs`` kept."""

    def __init__(self, low=0.95, high=1.05, features=FEATURE_NAMES, seed=None):
        super().__init__(scale=(low, high), features=features, seed=seed)


class RandomRotation(RandomGeometry):
    """Rotate points and the x/y features by ``theta ~ U(-max_angle, max_angle)`` (radians) about
    the origin; ``v`` is kept (see the module docstring)."""

    def __init__(self, max_angle=np.pi, features=FEATURE_NAMES, seed=None):
        super().__init__(max_angle=max_angle, features=features, seed=seed)


class RandomJitter(RandomGeometry):
    """Add ``N(0, sigma)`` noise clipped to ``+-clip`` metres to each point (same noise in the x/y features)."""

    def __init__(self, sigma=0.02, clip=0.1, features=FEATURE_NAMES, seed=None):
        super().__init__(sigma=sigma, clip=clip, features=features, seed=seed)


class InstanceBank:
    """Moving objects cut out of clouds, for pasting into others.

    ``instances`` is a list of dicts ``{points (k, 2), features (k, F), labels (k,),
    uuids (k,), track_ids (k,), label int}``: the points of one track (one object)
    in one cloud, with a moving class label (``0..4``).
    """

    def __init__(self, instances: list, features: Sequence[str] = FEATURE_NAMES):
        self.instances = list(instances)
        self.features = tuple(features)
        self.class_of = np.array([inst["label"] for inst in self.instances], dtype=np.int64)
        # the instances of each class present, for class-balanced draws
        self.members = [np.flatnonzero(self.class_of == c) for c in np.unique(self.class_of)]

    @classmethod
    def from_dataset(cls, dataset, max_items: int | None = 2000, min_points: int = 1) -> "InstanceBank":
        """Collect instances from up to ``max_items`` clouds spread evenly over
        ``dataset`` (uses ``dataset.load`` if present, i.e. without augmentation)."""
        ids = spread_indices(len(dataset), max_items)
        get = getattr(dataset, "load", None) or dataset.__getitem__
        out = []
        for i in ids:
            out += cls.instances_of(get(int(i)), min_points)
        return cls(out, getattr(dataset, "features", FEATURE_NAMES))

    @staticmethod
    def instances_of(item: dict, min_points: int = 1) -> list:
        """The moving objects of one item, grouped by ``track_ids``."""
        lab = np.asarray(item["labels"])
        if "track_ids" not in item:
            raise KeyError("instance augmentation needs item['track_ids']")
        trk = np.asarray(item["track_ids"])
        moving = (lab != STATIC) & (lab != IGNORE_INDEX)
        out = []
        for t in np.unique(trk[moving]):
            if t == "" or t == b"":
                continue
            m = moving & (trk == t)
            if m.sum() < min_points:
                continue
            cls_ = np.bincount(lab[m]).argmax()
            m &= lab == cls_
            out.append({k: np.asarray(item[k])[m].copy() for k in _ROW_KEYS if k in item} | {"label": int(cls_)})
        return out

    def __len__(self):
        return len(self.instances)


class InstanceAugmentation(_Random):
    """Paste up to ``max_instances`` objects from ``bank`` into a cloud with probability ``prob``.

    Each pasted object keeps its range and is rotated about the origin to a
    random azimuth (``v``/``rcs`` kept, see the module docstring).  Objects are
    drawn class-balanced (``balance=True``: uniform over classes, then over the
    bank's instances of that class).  Existing static points inside the
    object's footprint (its bounding box + ``margin``) are removed -- the object
    now hides them; an object whose footprint holds a non-static point of the
    cloud or the ego car is not pasted.
    """

    def __init__(self, bank: InstanceBank, prob=0.5, max_instances=3, balance=True, margin=0.3, seed=None):
        if not 0 <= prob <= 1:
            raise ValueError(f"InstanceAugmentation: prob must be in [0, 1], got {prob}")
        if max_instances < 1:
            raise ValueError(f"InstanceAugmentation: max_instances must be >= 1, got {max_instances}")
        super().__init__(seed)
        self.bank = bank
        self.prob, self.max_instances, self.balance, self.margin = prob, max_instances, balance, margin
        self.cx, self.cy = _xy_cols(bank.features)

    def _pick(self, rng):
        if self.balance:
            members = self.bank.members[int(rng.integers(len(self.bank.members)))]
            return int(members[rng.integers(len(members))])
        return int(rng.integers(len(self.bank)))

    def __call__(self, item, rng=None):
        rng = self.rng if rng is None else rng
        if len(self.bank) == 0 or rng.random() >= self.prob:
            return item
        pts = np.asarray(item["points"])[:, :2]
        moving = np.asarray(item["labels"]) != STATIC
        keep = np.ones(len(pts), dtype=bool)
        pasted = []  # (rotated points, instance): pasted objects, non-static, never removed again
        for _ in range(int(rng.integers(1, self.max_instances + 1))):
            inst = self.bank.instances[self._pick(rng)]
            th = rng.uniform(-np.pi, np.pi)
            c, s = np.cos(th), np.sin(th)
            p = inst["points"].astype(np.float64) @ np.array([[c, -s], [s, c]]).T
            lo, hi = p.min(0) - self.margin, p.max(0) + self.margin
            if (lo < _EGO_BOX[1]).all() and (hi > _EGO_BOX[0]).all():
                continue  # would overlap the ego car
            inside = ((pts >= lo) & (pts <= hi)).all(1) & keep
            if (inside & moving).any() or any(((q >= lo) & (q <= hi)).all(1).any() for q, _ in pasted):
                continue  # would overlap another object
            keep &= ~inside
            pasted.append((p, inst))
        return self._paste(item, keep, pasted) if pasted else item

    def _paste(self, item: dict, keep: np.ndarray, pasted: list) -> dict:
        """``item``'s kept rows followed by the pasted objects, one concatenation per row key
        (a key the bank's objects lack is dropped: its rows could not be aligned)."""
        width = np.shape(item["features"])[1]
        feats = []
        for p, inst in pasted:
            f = inst["features"].astype(np.float32)  # a copy
            if f.shape[1] != width:
                raise ValueError(f"InstanceAugmentation: bank has {f.shape[1]} feature columns, item {width}")
            if self.cx is not None:
                f[:, self.cx] = p[:, 0]
            if self.cy is not None:
                f[:, self.cy] = p[:, 1]
            feats.append(f)
        add = {"points": [p.astype(np.float32) for p, _ in pasted], "features": feats}
        out = dict(item)
        for k in _ROW_KEYS:
            if k not in item:
                continue
            parts = add.get(k) or [inst.get(k) for _, inst in pasted]
            if any(a is None for a in parts):
                del out[k]
                continue
            base = np.asarray(item[k])[keep]
            if k in ("points", "features"):
                base = base.astype(np.float32, copy=False)
            out[k] = np.concatenate([base, *parts])
        return out

    def __repr__(self):
        return (f"InstanceAugmentation(bank={len(self.bank)} objects, prob={self.prob}, "
                f"max_instances={self.max_instances}, balance={self.balance})")


def train_transform(dataset_or_bank=None, *, scale=(0.95, 1.05), rotation=np.pi, jitter=0.02, jitter_clip=0.1,
                    instance_prob=0.5, max_instances=3, balance=True, bank_items=2000, features=None,
                    seed=None) -> Compose:
    """The training augmentation: instance pasting (if a dataset or an
    :class:`InstanceBank` is given), then scaling, rotation and jitter (one
    :class:`RandomGeometry`).  Build it once and call it as ``t(item, rng)`` with a
    generator per item (no per-item construction: it costs more than the work).

    Args:
        dataset_or_bank: a dataset (its moving objects form the bank, from up to
            ``bank_items`` clouds) or an ``InstanceBank``; ``None`` = no pasting.
        scale: ``(low, high)`` of the scale factor, or ``None`` to skip.
        rotation: maximum rotation angle in radians (``None``/0 to skip).
        jitter: sigma of the coordinate jitter in metres (``None``/0 to skip);
            clipped at ``jitter_clip``.
        instance_prob / max_instances / balance: see :class:`InstanceAugmentation`.
        features: feature names of the items (default: the dataset's, else
            ``FEATURE_NAMES``) -- to find the x/y columns.
        seed: fixed seed (tests); default: from ``torch.initial_seed()`` per process.
    """
    if not 0 <= instance_prob <= 1:  # NaN too: "NaN > 0" is False, and pasting went off unsaid
        raise ValueError(f"train_transform: instance_prob must be in [0, 1], got {instance_prob}")
    ts = []
    bank = None
    if isinstance(dataset_or_bank, InstanceBank):
        bank = dataset_or_bank
    elif dataset_or_bank is not None:
        bank = InstanceBank.from_dataset(dataset_or_bank, max_items=bank_items)
    if features is None:
        features = bank.features if bank is not None else getattr(dataset_or_bank, "features", FEATURE_NAMES)
    sub = (lambda k: None) if seed is None else (lambda k: seed * 7 + k)  # noqa: E731
    if bank is not None and instance_prob > 0:
        ts.append(InstanceAugmentation(bank, instance_prob, max_instances, balance, seed=sub(1)))
    if scale is not None or rotation or jitter:  # scaling, rotation, jitter: one pass over the points
        ts.append(RandomGeometry(scale, rotation or 0.0, jitter or 0.0, jitter_clip, features, seed=sub(2)))
    return Compose(ts)
