"""Run helpers shared by ``grt train``, ``grt eval`` and ``grt predict``: the
device, the data set root and its splits, data loaders, the model from its
config, and the dataset views training iterates over.

Training data order and augmentation: :class:`EpochSampler` yields
``(epoch, index)`` keys in the order of a ``DistributedSampler`` for that epoch
(optionally without its first batches, to resume mid-epoch) and
:class:`TrainItems` returns item ``index``, augmented with a generator seeded by
``(seed, epoch, index)``.  The clouds of a batch therefore depend neither on the
number of DataLoader workers nor on their lifetime, which lets one loader with
persistent workers serve every epoch.

Loading speed (docs/model.md, "Training throughput"): training items carry only
:data:`TRAIN_FIELDS`; :class:`InMemory` holds the decoded clouds of a split
(``grt train --cache``, when :func:`cache_fits`); :func:`auto_workers` sizes
``--workers auto``.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import sys
import warnings
import weakref
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .data.transforms import spread_indices

__all__ = ["DataError", "cuda_tf32", "resolve_device", "run_device", "check_data_root", "open_split", "make_loader",
           "build_model", "auto_workers", "cache_fits", "Limited", "TrainItems", "TrainingFields", "InMemory",
           "TRAIN_FIELDS", "training_fields", "EpochSampler"]


class DataError(ValueError):
    """The --data directory does not hold a usable data set."""


@contextlib.contextmanager
def cuda_tf32(enabled: bool = True):
    """CUDA float32 matrix products as TF32 inside the block (``enabled``), as they were after it.

    The one switch of ``grt train --tf32``, ``grt predict --tf32`` and ``grt.Predictor(tf32=True)``:
    ``torch.backends.cuda.matmul.allow_tf32``, and nothing of the CPU (where
    ``torch.set_float32_matmul_precision("high")`` would also change oneDNN's float32 products)."""
    previous = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = previous or bool(enabled)
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA if available else CPU; ``cuda`` without a GPU -> error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but no CUDA device is available (this torch build: "
                         f"{torch.__version__}, cuda={torch.version.cuda})")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {name!r}")
    return dev


def run_device(name: str) -> torch.device:
    """:func:`resolve_device` for a command that runs the network: on the CPU it also keeps freed
    host memory in the process (:func:`grt.host_memory.tune_cpu_allocator`: grt's host cache and
    glibc's ``mallopt``), so steps on batches of varying size do not fault in fresh pages, and
    flushes subnormal floats to zero in every thread (:func:`grt.denormals.auto_flush_denormals`)."""
    dev = resolve_device(name)
    if dev.type == "cpu":
        from .denormals import auto_flush_denormals
        from .host_memory import tune_cpu_allocator

        tune_cpu_allocator()
        auto_flush_denormals()
    return dev


def writable_folder(flag: str, path) -> Path:
    """Create the output folder ``path`` of option ``flag`` and make sure a file can be written
    there, before the work whose results go there (an evaluation of a whole split) starts;
    raises :class:`DataError` in one line naming ``flag``."""
    import tempfile

    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".grt-write-check-"):
            pass
    except OSError as e:
        raise DataError(f"{flag} {str(path)!r}: cannot write there ({type(e).__name__}: "
                        f"{e.strerror or e})") from None
    return path


def check_data_root(path) -> Path:
    """Fail early, in one line, when ``path`` is not a RadarScenes-style root
    (``<path>/data/sequences.json`` or ``<path>/sequences.json``)."""
    p = Path(path)
    if not str(path):
        raise DataError("--data is required (a RadarScenes root holding data/sequences.json)")
    if not p.exists():
        raise DataError(f"--data {str(path)!r} does not exist")
    if not p.is_dir():
        raise DataError(f"--data {str(path)!r} is not a directory")
    if not ((p / "data" / "sequences.json").is_file() or (p / "sequences.json").is_file()):
        raise DataError(f"--data {str(path)!r} holds no RadarScenes data (no data/sequences.json inside)")
    return p


def open_split(root, split: str, features, cache_dir=None, limit: Optional[int] = None):
    """``grt.data.RadarScenes`` of ``split`` (its first ``limit`` clouds, evenly spread) with a
    clear error when unusable."""
    from .data import RadarScenes
    from .data.labels import SPLITS

    if split not in SPLITS:
        raise ValueError(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
    check_data_root(root)
    try:
        ds = RadarScenes(root, split=split, features=tuple(features), cache_dir=cache_dir)
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise DataError(f"--data {str(root)!r}: cannot read split {split!r}: {exc}") from None
    return ds if limit is None else Limited(ds, limit)


def _worker_init(_worker_id: int) -> None:
    # Ctrl-C and SIGTERM are handled by the main process (it finishes the step and
    # saves); workers must survive them so the main process can shut them down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # A batch's shared memory reaches the main process through a thread of this worker
    # (multiprocessing's resource sharer), which needs the GIL that the worker's own Python
    # holds while it augments: a short switch interval lets that thread in within ~0.5 ms
    # instead of 5 ms (the default), which the training loop would otherwise wait per batch.
    sys.setswitchinterval(5e-4)


#: the multi-process iterators of :func:`make_loader`'s loaders still alive (see :class:`_Loader`)
_LIVE_ITERATORS: "weakref.WeakSet" = weakref.WeakSet()


def _shut_down_live_workers() -> None:
    """At exit, shut down the workers of every loader iterator still alive, as its own ``__del__``
    would have.  An exception raised out of a loop over a loader (a worker's read error, re-raised
    in the main process) keeps the iterator in a reference cycle with its traceback, so that
    ``__del__`` never runs; multiprocessing's own exit hook then sends the workers SIGTERM, which
    :func:`_worker_init` makes them ignore, and waits for them without end.  Registered after
    multiprocessing's hook, so it runs before it."""
    for it in list(_LIVE_ITERATORS):
        shutdown = getattr(it, "_shutdown_workers", None)
        if shutdown is not None:
            try:
                shutdown()
            except Exception:  # noqa: BLE001  (exiting: nothing left to tell the user)
                pass


atexit.register(_shut_down_live_workers)


class _Loader(torch.utils.data.DataLoader):
    """A ``DataLoader`` whose worker iterators are known to :func:`_shut_down_live_workers`."""

    def _get_iterator(self):
        it = super()._get_iterator()
        if self.num_workers > 0:
            _LIVE_ITERATORS.add(it)
        return it


def make_loader(dataset, batch_size: int, *, shuffle: bool = False, workers: int = 0, seed: int = 0, sampler=None,
                pin: bool = False, persistent: bool = False, prefetch: int = 4, collate_fn=None):
    """DataLoader of packed batches (``collate_fn``, default ``grt.data.collate``); ``pin`` for
    CUDA (pinned host memory, so ``.to(device, non_blocking=True)`` overlaps), ``persistent``
    keeps the ``workers`` alive between epochs, each holding ``prefetch`` batches in flight.
    Workers run torch single-threaded (the DataLoader sets it), so they spawn no thread pools."""
    from .data import collate

    return _Loader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate if collate_fn is None else collate_fn,
        pin_memory=pin,
        drop_last=False,
        worker_init_fn=_worker_init if workers > 0 else None,
        persistent_workers=persistent and workers > 0,
        prefetch_factor=prefetch if workers > 0 else None,
        generator=torch.Generator().manual_seed(seed),
    )


def build_model(model_config) -> torch.nn.Module:
    """``GaussianRadarTransformer`` of a ``ModelConfig`` or a mapping of its fields."""
    from .nn.model import GaussianRadarTransformer, ModelConfig

    cfg = model_config if isinstance(model_config, ModelConfig) else ModelConfig.from_dict(model_config)
    return GaussianRadarTransformer(cfg)


class Limited(torch.utils.data.Dataset):
    """``n`` items of ``dataset``, evenly spread over it."""

    def __init__(self, dataset, n: int):
        self.dataset = dataset
        self.index = spread_indices(len(dataset), int(n))

    @property
    def features(self):
        return getattr(self.dataset, "features", None)

    def load(self, i):
        get = getattr(self.dataset, "load", None) or self.dataset.__getitem__
        return get(int(self.index[i]))

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i):
        return self.dataset[int(self.index[i])]


#: the item fields a training step uses; nothing else crosses from the loader's workers
TRAIN_FIELDS = ("points", "features", "labels")


def training_fields(item: dict) -> dict:
    """``item`` restricted to :data:`TRAIN_FIELDS` (uuid/track-id strings are most of a cloud's
    bytes and would cost the main process more to unpickle than the whole step's data)."""
    return {k: item[k] for k in TRAIN_FIELDS if k in item}


class TrainItems(torch.utils.data.Dataset):
    """``dataset`` keyed by ``(epoch, index)``, with the training augmentation of
    ``grt.data.transforms`` when ``augment``; items hold only :data:`TRAIN_FIELDS`.

    The augmentation of item ``index`` in ``epoch`` is drawn from its own generator
    seeded by ``(seed, epoch, index)``, so it does not depend on the DataLoader
    workers, their pids or the order items are loaded in: an interrupted-and-resumed
    run sees exactly the augmented clouds of an uninterrupted one.  The instance
    bank (moving objects to paste) is built once from ``bank_from`` (default
    ``dataset``; un-augmented items with ``track_ids``), the pipeline once here.
    """

    def __init__(self, dataset, features, seed: int, augment: bool = True, bank_from=None):
        from .data.transforms import InstanceBank, train_transform

        self.dataset, self.features, self.seed = dataset, tuple(features), int(seed)
        self.augment, bank = bool(augment), None
        source = dataset if bank_from is None else bank_from
        if self.augment and len(source):
            try:
                bank = InstanceBank.from_dataset(source)
            except KeyError as exc:  # items without track ids: no instance pasting
                warnings.warn(f"instance augmentation disabled: {exc}")
        self.transform = train_transform(bank, features=self.features) if self.augment else None

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, i = key
        item = training_fields(self.dataset[i])
        if self.transform is None:
            return item
        item_seed = ((self.seed % 100_003) * 1_000_003 + epoch * 100_019 + int(i)) * 10
        return self.transform(item, np.random.default_rng(item_seed))


class InMemory(torch.utils.data.Dataset):
    """The :data:`TRAIN_FIELDS` of every cloud of ``dataset``, decoded once and held packed in
    three arrays (``points``, ``features``, ``labels`` as int8) plus row offsets.

    Filled by a DataLoader with ``workers`` processes; forked DataLoader workers share the
    arrays copy-on-write (numpy buffers are not touched by reference counting), so the
    memory is held once per process group that forks, not once per worker.  ``load`` and
    ``__getitem__`` return the same (un-augmented) item; ``features`` is the dataset's.
    """

    def __init__(self, dataset, workers: int = 0, progress: bool = False):
        self.features = getattr(dataset, "features", None)
        points, features, labels, ends = [], [], [], [np.zeros(1, np.int64)]
        loader = make_loader(TrainingFields(dataset), 64, workers=workers)
        total = 0
        for batch in _progress(loader, progress, "caching clouds"):
            points.append(batch["points"].numpy())
            features.append(batch["features"].numpy())
            labels.append(batch["labels"].numpy())
            ends.append(batch["offset"].numpy() + total)
            total += len(points[-1])
        self.points, self.feats = np.concatenate(points), np.concatenate(features)
        self.labels, self.rows = _small_ints(np.concatenate(labels)), np.concatenate(ends)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.points, self.feats, self.labels, self.rows))

    def __len__(self):
        return len(self.rows) - 1

    def load(self, i):
        a, b = self.rows[i], self.rows[i + 1]
        return {"points": self.points[a:b], "features": self.feats[a:b], "labels": self.labels[a:b].astype(np.int64)}

    __getitem__ = load


def _small_ints(a: np.ndarray) -> np.ndarray:
    """``a`` as int8 when its values fit (class indices and ``IGNORE_INDEX`` do)."""
    return a.astype(np.int8) if len(a) == 0 or (a.min() >= -128 and a.max() <= 127) else a


def cache_fits(dataset, fraction: float = 0.5) -> tuple[bool, int, int]:
    """Whether :class:`InMemory` of ``dataset`` would take at most ``fraction`` of the memory
    available now: ``(fits, estimated bytes, available bytes)``, from the sizes of 16 clouds
    spread over it (available memory unknown, e.g. not Linux: assumed to fit)."""
    ids = spread_indices(len(dataset), 16)
    get = getattr(dataset, "load", None) or dataset.__getitem__
    sample = [get(int(i)) for i in ids]
    per_cloud = np.mean([len(it["points"]) * (np.shape(it["features"])[1] * 4 + 2 * 4 + 1) for it in sample])
    need = int(per_cloud * len(dataset)) + 8 * (len(dataset) + 1)
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return True, need, -1
    return need <= fraction * avail, need, avail


def auto_workers(processes_per_host: int = 1) -> int:
    """``--workers auto``: this process's share of the usable cores, less two (the training
    loop and the pin-memory thread), at least 1 and at most 8 (each worker augments and
    batches several hundred clouds per second, see benchmarks/bench_loader.py)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(8, cores // max(1, processes_per_host) - 2))


class TrainingFields(torch.utils.data.Dataset):
    """:func:`training_fields` of ``dataset``'s items (what the training and validation loops read)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        return training_fields(self.dataset[i])


def _progress(iterable, enabled: bool, desc: str):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, leave=False, dynamic_ncols=True)


class EpochSampler(torch.utils.data.Sampler):
    """``(epoch, index)`` keys of one epoch of ``sampler`` (a ``DistributedSampler``), after the
    first ``skip`` of them; :meth:`set_epoch` chooses both before each pass."""

    def __init__(self, sampler: torch.utils.data.DistributedSampler):
        self.sampler, self.epoch, self.skip = sampler, 0, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.sampler.set_epoch(epoch)
        self.epoch, self.skip = int(epoch), int(skip)

    def __iter__(self):
        return iter([(self.epoch, int(i)) for i in list(self.sampler)[self.skip:]])

    def __len__(self):
        return max(0, len(self.sampler) - self.skip)

