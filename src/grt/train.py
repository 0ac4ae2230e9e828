"""Training loop of the Gaussian Radar Transformer (DESIGN.md §5).

Reads top to bottom: config -> process group -> data -> model -> optimiser and
schedule -> (resume) -> epochs of (train, validate, checkpoint) -> summary.

Recipe: SGD (lr 0.05, momentum 0.9), cosine annealing stepped once per
optimiser step over ``epochs * steps_per_epoch`` steps, batch 32 clouds,
50 epochs, loss = Lovász-softmax + cross-entropy weighted 8.0 (moving
classes) / 0.5 (static), ignore index ``grt.data.IGNORE_INDEX``, training
augmentation from ``grt.data.transforms.train_transform``, input features
standardised by a ``grt.data.FeatureNormalizer`` fit on the training split.

Commands::

    grt train --data /data/radarscenes --out runs/grt
    grt train --data ... --out runs/grt --resume          # continue exactly
    torchrun --standalone --nproc_per_node=4 -m grt train --data ... --out runs/grt

Outputs in ``--out``: ``config.json``, ``log.jsonl`` (one JSON object per
epoch: loss, lr, throughput, validation metrics), ``last.pt`` (after every
epoch, and on Ctrl-C / ``--max-steps``) and ``best.pt`` (best validation mIoU).

Determinism / exact resume: the data order of epoch ``e`` comes from
``DistributedSampler(seed=seed).set_epoch(e)`` and every RNG (python, numpy,
torch, and the DataLoader worker seeds) is re-seeded from ``(seed, epoch,
rank)`` at the start of each epoch, so a run resumed from a checkpoint taken
mid-epoch continues with the same remaining batches (the augmentation of a
cloud depends only on ``(seed, epoch, index)``) and ends with the same weights
as an uninterrupted run.

``--batch-size`` is the global batch: under DDP each of the ``W`` ranks loads
``batch_size / W`` clouds per step (it must divide evenly).
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from . import distributed as gdist
from .checkpoint import CheckpointError, check_config_matches, load_checkpoint, save_checkpoint, unwrap_model
from .evaluate import evaluate_model
from .losses import GRTLoss, class_weights

__all__ = ["TrainConfig", "TrainResult", "train", "build_model", "make_loader", "resolve_device", "parse_features", "DataError"]

DEFAULT_WIDTHS = (32, 64, 128, 256, 512)

# Options that define a run: resuming with a different value is refused.
RUN_DEFINING = ("epochs", "batch_size", "lr", "momentum", "weight_decay", "seed", "features", "augment", "limit_train")


class DataError(ValueError):
    """The --data directory does not hold a usable data set."""


@dataclass
class TrainConfig:
    """All options of ``grt train`` (see ``grt train --help`` for each)."""

    data: str = ""
    out: str = "runs/grt"
    epochs: int = 50
    batch_size: int = 32
    lr: float = 0.05
    momentum: float = 0.9
    weight_decay: float = 1e-4
    device: str = "auto"
    resume: bool = False
    overwrite: bool = False
    amp: bool = False
    amp_dtype: str = "bf16"
    compile: bool = False
    workers: int = 2
    seed: int = 0
    ads: bool = True
    aus: bool = True
    attention: str = "gaussian"
    features: Tuple[str, ...] = ("x", "y", "v", "rcs")
    widths: Tuple[int, ...] = DEFAULT_WIDTHS
    num_neighbors: int = 16
    augment: bool = True
    val_split: str = "val"
    val_every: int = 1
    max_steps: Optional[int] = None
    limit_train: Optional[int] = None
    limit_val: Optional[int] = None
    normalizer_items: Optional[int] = 5000
    cache_dir: Optional[str] = None
    progress: bool = True
    quiet: bool = False

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["features"] = list(self.features)
        d["widths"] = list(self.widths)
        return d


@dataclass
class TrainResult:
    model: torch.nn.Module  # unwrapped, on the training device
    epochs_done: int
    global_step: int
    best_miou: float
    last_metrics: Optional[dict]
    interrupted: bool
    stop_reason: Optional[str] = None  # "ctrl-c", "max-steps" or None (all epochs done)
    history: List[dict] = field(default_factory=list)
    out: Optional[Path] = None
    rank: int = 0  # this process's rank (0 when single-process)


# --------------------------------------------------------------------------- helpers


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


def parse_features(spec) -> Tuple[str, ...]:
    """``"x,y,v,rcs"`` (or a sequence) -> validated tuple of feature names."""
    from .data import FEATURE_NAMES

    names = tuple(s.strip() for s in spec.split(",")) if isinstance(spec, str) else tuple(spec)
    if not names or any(n not in FEATURE_NAMES for n in names) or len(set(names)) != len(names):
        raise ValueError(f"--features must be distinct names from {','.join(FEATURE_NAMES)}, got {spec!r}")
    return names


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


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _epoch_seed(seed: int, epoch: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + epoch * 7919 + rank * 104_729) % (2**31 - 1)


def _worker_init(_worker_id: int) -> None:
    # Ctrl-C is handled by the main process (it finishes the step and saves);
    # workers must survive it so the main process can shut them down cleanly.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class _Augmented(torch.utils.data.Dataset):
    """``dataset`` with the training augmentation of ``grt.data.transforms``.

    The augmentation of item ``i`` in epoch ``epoch`` is drawn from its own
    generator seeded by ``(seed, epoch, i)``, so it does not depend on the
    number of DataLoader workers, their pids or the order items are loaded in:
    an interrupted-and-resumed run sees exactly the augmented clouds of an
    uninterrupted one.  The instance bank (moving objects to paste) is built
    once from the un-augmented dataset.  Set ``epoch`` before each epoch's
    DataLoader is created (workers get a copy of the dataset).
    """

    def __init__(self, dataset, features, seed: int):
        from .data import transforms as T

        self.dataset, self.features, self.seed, self.epoch = dataset, tuple(features), int(seed), 0
        self.bank = None
        self._fallback = None
        if hasattr(T, "InstanceBank"):
            try:
                n = len(dataset)
                ids = np.unique(np.linspace(0, n - 1, min(n, 2000)).round().astype(np.int64)) if n else []
                get = getattr(dataset, "load", None) or dataset.__getitem__
                inst = [x for i in ids for x in T.InstanceBank.instances_of(get(int(i)))]
                self.bank = T.InstanceBank(inst, self.features)
            except KeyError as exc:  # items without track ids: no instance pasting
                warnings.warn(f"instance augmentation disabled: {exc}")
                self.bank = None
        else:  # pragma: no cover - older grt.data without InstanceBank: unseeded pipeline
            self._fallback = T.train_transform(dataset)

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        item = self.dataset[i]
        if self._fallback is not None:
            return self._fallback(item)
        from .data.transforms import train_transform

        item_seed = ((self.seed % 100_003) * 1_000_003 + self.epoch * 100_019 + int(i)) * 10
        return train_transform(self.bank, features=self.features, seed=item_seed)(item)


class _Skip(torch.utils.data.Sampler):
    """The indices of ``sampler`` (one epoch) without the first ``n``."""

    def __init__(self, sampler, n: int):
        self.sampler, self.n = sampler, int(n)

    def __iter__(self):
        return iter(list(self.sampler)[self.n:])

    def __len__(self):
        return max(0, len(self.sampler) - self.n)


class _Mapped(torch.utils.data.Dataset):
    """``dataset`` with ``fn`` applied to every item."""

    def __init__(self, dataset, fn):
        self.dataset, self.fn = dataset, fn

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        return self.fn(self.dataset[i])


class _Limited(torch.utils.data.Dataset):
    """The first ``n`` items of ``dataset`` (evenly spread when ``spread``)."""

    def __init__(self, dataset, n: int, spread: bool = True):
        total = len(dataset)
        n = min(int(n), total)
        self.dataset = dataset
        self.index = np.linspace(0, total - 1, n).round().astype(np.int64) if (spread and n > 0) else np.arange(n)
        self.index = np.unique(self.index)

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


def open_split(root, split: str, features, cache_dir=None, limit: Optional[int] = None):
    """``grt.data.RadarScenes`` of ``split`` with a clear error when unusable."""
    from .data import RadarScenes

    check_data_root(root)
    try:
        ds = RadarScenes(root, split=split, features=tuple(features), cache_dir=cache_dir)
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise DataError(f"--data {str(root)!r}: cannot read split {split!r}: {exc}") from None
    if limit is not None:
        ds = _Limited(ds, limit)
    return ds


def make_loader(dataset, batch_size: int, *, shuffle: bool, workers: int, seed: int = 0, sampler=None, pin: bool = False):
    """DataLoader over packed clouds (``grt.data.collate``)."""
    from .data import collate

    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        pin_memory=pin,
        drop_last=False,
        worker_init_fn=_worker_init if workers > 0 else None,
        persistent_workers=False,
        generator=torch.Generator().manual_seed(seed),
    )


def model_config_from(cfg: TrainConfig, num_classes: int) -> Dict[str, Any]:
    return dict(
        in_channels=len(cfg.features),
        num_classes=num_classes,
        widths=tuple(int(w) for w in cfg.widths),
        ads=bool(cfg.ads),
        aus=bool(cfg.aus),
        attention=str(cfg.attention),
        num_neighbors=int(cfg.num_neighbors),
    )


def build_model(model_config: Dict[str, Any]) -> torch.nn.Module:
    """``GaussianRadarTransformer(**model_config)`` (widths as a tuple)."""
    from .nn import GaussianRadarTransformer

    kw = dict(model_config)
    if "widths" in kw and kw["widths"] is not None:
        kw["widths"] = tuple(int(w) for w in kw["widths"])
    return GaussianRadarTransformer(**kw)


def _model_config_of(model: torch.nn.Module, fallback: Dict[str, Any]) -> Dict[str, Any]:
    cfg = getattr(unwrap_model(model), "config", None)
    d = dict(cfg()) if callable(cfg) else dict(fallback)
    if "widths" in d and d["widths"] is not None:
        d["widths"] = [int(w) for w in d["widths"]]
    return d


def _log(msg: str, quiet: bool = False) -> None:
    if not quiet and gdist.is_main():
        print(msg, flush=True)


class _StopFlag:
    """First Ctrl-C (SIGINT) asks the loop to stop after the current step;
    a second one interrupts immediately."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: leave signals alone
            self._previous = None
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if gdist.is_main():
            print("\n[grt] Ctrl-C: finishing the current step, saving last.pt and exiting "
                  "(press again to abort without saving)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def _any_rank(flag: bool, device) -> bool:
    """True on every rank if ``flag`` is true on any rank (keeps ranks in step)."""
    if not (gdist.is_initialized() and gdist.world_size() > 1):
        return flag
    t = torch.tensor([1 if flag else 0], device=device, dtype=torch.int32)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return bool(t.item())


# --------------------------------------------------------------------------- main entry


def train(cfg: TrainConfig, *, train_set=None, val_set=None) -> TrainResult:
    """Train according to ``cfg``; returns the trained (unwrapped) model and a
    summary.  ``train_set``/``val_set`` may be given directly (datasets of
    ``grt.data`` item dicts, *without* augmentation), otherwise they are read
    from ``cfg.data``.  Under torchrun (or inside an initialised process group)
    it trains with DDP.
    """
    from .data import CLASS_NAMES, IGNORE_INDEX, FeatureNormalizer

    cfg = dataclasses.replace(cfg, features=parse_features(cfg.features), widths=tuple(int(w) for w in cfg.widths))
    if cfg.epochs < 1:
        raise ValueError(f"--epochs must be >= 1, got {cfg.epochs}")
    if cfg.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {cfg.batch_size}")
    if cfg.attention not in ("gaussian", "softmax"):
        raise ValueError(f"--attention must be gaussian or softmax, got {cfg.attention!r}")
    if cfg.amp_dtype not in ("bf16", "fp16"):
        raise ValueError(f"--amp-dtype must be bf16 or fp16, got {cfg.amp_dtype!r}")
    device = resolve_device(cfg.device)
    info = gdist.setup(device.type)
    if device.type == "cuda" and info.distributed:
        device = torch.device("cuda", torch.cuda.current_device())
    quiet = cfg.quiet
    out = Path(cfg.out)
    try:
        return _train(cfg, info, device, out, quiet, CLASS_NAMES, IGNORE_INDEX, FeatureNormalizer, train_set, val_set)
    finally:
        gdist.cleanup(info)


def _train(cfg, info, device, out, quiet, CLASS_NAMES, IGNORE_INDEX, FeatureNormalizer, train_set, val_set) -> TrainResult:
    num_classes = len(CLASS_NAMES)
    world, rank = info.world_size, info.rank
    if cfg.batch_size % world != 0:
        raise ValueError(f"--batch-size {cfg.batch_size} must be divisible by the number of processes ({world})")
    per_rank_batch = cfg.batch_size // world

    # ---- run directory / resume state
    last_path, best_path = out / "last.pt", out / "best.pt"
    resume_state = None
    if cfg.resume:
        if not last_path.is_file():
            raise CheckpointError(f"--resume: no checkpoint to resume in {str(out)!r} (expected {last_path.name})")
        resume_state = load_checkpoint(last_path, map_location="cpu")
        check_config_matches(resume_state, cfg.to_dict(), keys=RUN_DEFINING, what="train_config")
    elif last_path.exists() and not cfg.overwrite:
        raise CheckpointError(
            f"--out {str(out)!r} already holds a run (last.pt); pass --resume to continue it or --overwrite to start over"
        )

    # ---- data
    if train_set is None:
        train_set = open_split(cfg.data, "train", cfg.features, cfg.cache_dir, cfg.limit_train)
    elif cfg.limit_train is not None:
        train_set = _Limited(train_set, cfg.limit_train)
    if val_set is None and cfg.data and cfg.val_split:
        val_set = open_split(cfg.data, cfg.val_split, cfg.features, cfg.cache_dir, cfg.limit_val)
    elif val_set is not None and cfg.limit_val is not None:
        val_set = _Limited(val_set, cfg.limit_val)
    if len(train_set) == 0:
        raise DataError(f"--data {cfg.data!r}: the training split is empty")
    if val_set is not None and len(val_set) == 0:
        _log(f"[grt] warning: validation split {cfg.val_split!r} is empty; best.pt follows the last epoch", quiet)
        val_set = None

    # feature normaliser, fit on the (un-augmented) training split; rank 0 fits, all use it
    if resume_state is not None and resume_state.get("normalizer") is not None:
        normalizer = FeatureNormalizer.from_state_dict(resume_state["normalizer"])
    else:
        state = None
        if rank == 0:
            state = FeatureNormalizer().fit(train_set, max_items=cfg.normalizer_items).state_dict()
        normalizer = FeatureNormalizer.from_state_dict(gdist.broadcast_object(state))

    train_data = _Augmented(train_set, cfg.features, cfg.seed) if cfg.augment else train_set
    sampler = torch.utils.data.DistributedSampler(
        train_data, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed, drop_last=False
    )
    steps_per_epoch = math.ceil(len(sampler) / per_rank_batch)
    total_steps = cfg.epochs * steps_per_epoch

    # ---- model, loss, optimiser, schedule
    seed_everything(cfg.seed)
    model_cfg = model_config_from(cfg, num_classes)
    model = build_model(model_cfg).to(device)
    model_cfg = _model_config_of(model, model_cfg)
    if resume_state is not None:
        check_config_matches(resume_state, model_cfg, what="model_config")
        try:
            model.load_state_dict(resume_state["model"])
        except RuntimeError as exc:
            raise CheckpointError(f"checkpoint weights do not fit the model: {str(exc).splitlines()[0]}") from None
    criterion = GRTLoss(class_weights(num_classes, static_index=list(CLASS_NAMES).index("static")),
                        ignore_index=IGNORE_INDEX).to(device)
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.dim() < 2 else decay).append(p)
    optimizer = torch.optim.SGD(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr, momentum=cfg.momentum,
    )
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, total_steps), eta_min=0.0)
    use_amp = bool(cfg.amp) and device.type == "cuda"
    if cfg.amp and not use_amp:
        _log("[grt] --amp ignored on CPU (the fused CPU kernels are float32/float64)", quiet)
    amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bf16" else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)

    start_epoch, skip_steps, global_step, best_miou, last_metrics = 0, 0, 0, -1.0, None
    history: List[dict] = []
    if resume_state is not None:
        optimizer.load_state_dict(resume_state["optimizer"])
        scheduler.load_state_dict(resume_state["scheduler"])
        if resume_state.get("scaler") is not None and scaler.is_enabled():
            scaler.load_state_dict(resume_state["scaler"])
        start_epoch = int(resume_state["epoch"])
        skip_steps = int(resume_state.get("step_in_epoch", 0))
        global_step = int(resume_state.get("global_step", start_epoch * steps_per_epoch + skip_steps))
        best_miou = float(resume_state.get("best_miou", -1.0))
        last_metrics = resume_state.get("metrics")
        _log(f"[grt] resuming {last_path} at epoch {start_epoch + 1}/{cfg.epochs}, step {skip_steps}/{steps_per_epoch}", quiet)

    ddp_model = model
    if info.distributed:
        ddp_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    run_model = torch.compile(ddp_model) if cfg.compile else ddp_model

    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        meta = {"train_config": cfg.to_dict(), "model_config": model_cfg, "world_size": world,
                "device": str(device), "torch": torch.__version__,
                "num_train": len(train_set), "num_val": len(val_set) if val_set is not None else 0,
                "steps_per_epoch": steps_per_epoch,
                "num_parameters": sum(p.numel() for p in model.parameters())}
        (out / "config.json").write_text(json.dumps(meta, indent=2))
        if resume_state is None:
            (out / "log.jsonl").write_text("")
    _log(f"[grt] training on {device} x{world}: {len(train_set)} train clouds, "
         f"{len(val_set) if val_set is not None else 0} val clouds, {steps_per_epoch} steps/epoch, "
         f"{sum(p.numel() for p in model.parameters()):,} parameters -> {out}", quiet)

    val_loader = None
    if val_set is not None:
        val_loader = make_loader(val_set, per_rank_batch, shuffle=False, workers=cfg.workers,
                                 sampler=gdist.ShardSampler(len(val_set), rank, world),
                                 pin=device.type == "cuda")

    def checkpoint_state(epoch_done: int, step_in_epoch: int) -> Dict[str, Any]:
        return {
            "model": unwrap_model(model).state_dict(),
            "model_config": model_cfg,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict() if scaler.is_enabled() else None,
            "epoch": epoch_done,
            "step_in_epoch": step_in_epoch,
            "global_step": global_step,
            "train_config": cfg.to_dict(),
            "normalizer": normalizer.state_dict(),
            "class_names": list(CLASS_NAMES),
            "features": list(cfg.features),
            "best_miou": best_miou,
            "metrics": last_metrics,
        }

    interrupted = False
    stop_reason = None
    epochs_done = start_epoch
    with _StopFlag() as stop:
        for epoch in range(start_epoch, cfg.epochs):
            seed_everything(_epoch_seed(cfg.seed, epoch, rank))
            sampler.set_epoch(epoch)
            if isinstance(train_data, _Augmented):
                train_data.epoch = epoch
            skip = skip_steps if epoch == start_epoch else 0
            # a resumed epoch starts after the batches it already trained on (the augmentation
            # of an item depends only on (seed, epoch, index), so skipping them changes nothing)
            epoch_sampler = _Skip(sampler, skip * per_rank_batch) if skip else sampler
            loader = make_loader(train_data, per_rank_batch, shuffle=False, workers=cfg.workers,
                                 seed=_epoch_seed(cfg.seed, epoch, rank), sampler=epoch_sampler,
                                 pin=device.type == "cuda")
            ddp_model.train()
            sums = torch.zeros(4, dtype=torch.float64, device=device)  # loss, lovasz, ce, batches
            clouds = points = 0
            t0 = time.perf_counter()
            bar = None
            if cfg.progress and rank == 0 and not quiet:
                from tqdm import tqdm

                bar = tqdm(total=steps_per_epoch, initial=skip, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                           dynamic_ncols=True, leave=False)
            step = skip
            for step, batch in enumerate(loader, start=skip + 1):
                feats = normalizer(batch["features"])
                pts = batch["points"].to(device, non_blocking=True)
                feats = feats.to(device, non_blocking=True)
                off = batch["offset"].to(device, non_blocking=True)
                labels = batch["labels"].to(device, non_blocking=True)
                with torch.autocast(device.type, dtype=amp_dtype, enabled=use_amp):
                    logits = run_model(pts, feats, off)
                loss, parts = criterion(logits, labels)
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
                scheduler.step()
                global_step += 1
                sums += torch.stack([loss.detach().double(), parts["lovasz"].double(), parts["ce"].double(),
                                     torch.ones((), dtype=torch.float64, device=device)])
                clouds += int(batch["offset"].numel())
                points += int(batch["points"].shape[0])
                if bar is not None:
                    bar.update(1)
                    if step % 10 == 0 or step == steps_per_epoch:
                        bar.set_postfix(loss=f"{float(loss.detach()):.3f}", lr=f"{scheduler.get_last_lr()[0]:.4f}")
                limit_hit = cfg.max_steps is not None and global_step >= cfg.max_steps
                if _any_rank(stop.requested or limit_hit, device):
                    interrupted = True
                    stop_reason = "ctrl-c" if stop.requested else "max-steps"
                    break
            if bar is not None:
                bar.close()
            del loader
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            dt = time.perf_counter() - t0

            why = "Ctrl-C" if stop.requested else f"--max-steps {cfg.max_steps}"
            if interrupted and step < steps_per_epoch:  # mid-epoch: save the position and stop
                if rank == 0:
                    save_checkpoint(last_path, checkpoint_state(epoch, step))
                _log(f"[grt] stopped by {why} at epoch {epoch + 1}, step {step}/{steps_per_epoch} "
                     f"(global step {global_step}); saved {last_path}; continue with --resume", quiet)
                break
            # (a stop on the last step of an epoch finishes the epoch normally, then stops)

            # ---- epoch summary, validation, checkpoints
            if gdist.is_initialized() and world > 1:
                torch.distributed.all_reduce(sums)
                counts = torch.tensor([clouds, points], dtype=torch.float64, device=device)
                torch.distributed.all_reduce(counts)
                clouds, points = int(counts[0]), int(counts[1])
            s = sums.cpu().tolist()
            nb = max(s[3], 1.0)
            record = {
                "epoch": epoch + 1, "global_step": global_step,
                "loss": s[0] / nb, "lovasz": s[1] / nb, "ce": s[2] / nb,
                "lr": scheduler.get_last_lr()[0],
                "train_clouds_per_s": clouds / dt if dt > 0 else None,
                "train_points_per_s": points / dt if dt > 0 else None,
                "epoch_time_s": dt,
            }
            is_last = epoch + 1 == cfg.epochs
            if val_loader is not None and ((epoch + 1) % max(1, cfg.val_every) == 0 or is_last):
                tv = time.perf_counter()
                cm = evaluate_model(unwrap_model(model), val_loader, num_classes=num_classes, device=device,
                                    normalizer=normalizer, ignore_index=IGNORE_INDEX,
                                    amp_dtype=amp_dtype if use_amp else None)
                vt = time.perf_counter() - tv
                metrics = cm.compute(CLASS_NAMES)
                last_metrics = metrics
                record["val_miou"] = metrics["miou"]
                record["val_f1"] = metrics["f1"]
                record["val_iou"] = {k: v["iou"] for k, v in metrics["per_class"].items()}
                record["val_clouds_per_s"] = len(val_set) / vt if vt > 0 else None
                improved = metrics["miou"] > best_miou
                if improved:
                    best_miou = metrics["miou"]
            else:
                improved = val_loader is None  # no validation: best follows last
            history.append(record)
            if rank == 0:
                state = checkpoint_state(epoch + 1, 0)
                save_checkpoint(last_path, state)
                if improved:
                    save_checkpoint(best_path, state)
                with open(out / "log.jsonl", "a") as f:
                    f.write(json.dumps(record) + "\n")
                msg = (f"[grt] epoch {epoch + 1}/{cfg.epochs}  loss {record['loss']:.4f}  lr {record['lr']:.5f}  "
                       f"{record['train_clouds_per_s']:.1f} clouds/s")
                if "val_miou" in record:
                    msg += f"  val mIoU {100 * record['val_miou']:.1f}  F1 {100 * record['val_f1']:.1f}"
                    msg += "  (best)" if improved else ""
                _log(msg, quiet)
            epochs_done = epoch + 1
            gdist.barrier()
            if not interrupted and epochs_done < cfg.epochs and _any_rank(stop.requested, device):
                interrupted, stop_reason, why = True, "ctrl-c", "Ctrl-C"  # pressed during validation/saving
            if interrupted:
                _log(f"[grt] stopped by {why} after epoch {epoch + 1} (global step {global_step}); "
                     f"saved {last_path}; continue with --resume", quiet)
                break

    return TrainResult(model=unwrap_model(model), epochs_done=epochs_done, global_step=global_step,
                       best_miou=best_miou, last_metrics=last_metrics, interrupted=interrupted,
                       stop_reason=stop_reason, history=history, out=out, rank=rank)
