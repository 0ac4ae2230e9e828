"""Training loop of the Gaussian Radar Transformer (recipe: docs/model.md).

Reads top to bottom: :func:`train` joins the process group and runs a
:class:`Trainer`, whose steps are: set up (run directory, data, model,
optimiser and schedule, resume), then per epoch :meth:`Trainer.train_epoch`
(optimiser steps over the training split) and :meth:`Trainer.end_epoch`
(summary, validation, checkpoints, log).  The counters a checkpoint carries
live in one :class:`RunState`.

Recipe: SGD (lr 0.05, momentum 0.9), cosine annealing stepped once per batch
over ``epochs * steps_per_epoch`` steps, batch 32 clouds, 50 epochs, loss =
Lovász-softmax + cross-entropy weighted 8.0 (moving classes) / 0.5 (static),
ignore index ``grt.data.labels.IGNORE_INDEX``, training augmentation from
``grt.data.transforms.train_transform``, input features standardised by the
model's ``input_norm`` buffers, filled from a ``grt.data.FeatureNormalizer``
fit on the training split.

Commands::

    grt train --data /data/radarscenes --out runs/grt
    grt train --config run.yaml --epochs 10       # a config file, flags override it
    grt train --resume runs/grt                   # continue exactly (Ctrl-C, SIGTERM, --max-steps)
    grt train --resume runs/grt --epochs 80       # extend a run: the cosine schedule is rebuilt
    torchrun --standalone --nproc_per_node=4 -m grt train --data ... --out runs/grt

Outputs in ``--out``: ``config.json`` (the run's options, a valid ``--config``),
``run.json`` (world size, device, data sizes), ``log.jsonl`` (one JSON object per
epoch: loss, lr, throughput, validation metrics), ``last.pt`` (after every epoch,
and on Ctrl-C / SIGTERM / ``--max-steps``), ``best.pt`` (best validation mIoU) and,
with ``--tensorboard``, ``tensorboard/``.

Determinism / exact resume: the data order of epoch ``e`` comes from
``DistributedSampler(seed=seed).set_epoch(e)``, the augmentation of a cloud from
``(seed, e, index)`` (:mod:`grt.runs`), and every global RNG is re-seeded from
``(seed, e, rank)`` at the start of each epoch, so a run resumed mid-epoch ends
with the same weights as an uninterrupted one.

Non-finite losses: the loss's finiteness is a device flag (all-reduced under
DDP, asynchronously, so all ranks decide alike) handed to the fused SGD step as
``found_inf``: a non-finite step makes no update, on the device (the schedule
still advances).  The host reads the flags with the losses once per
``log_every`` steps; then ``on_nonfinite="stop"`` raises :class:`NonFiniteError`
naming the first such step (nothing of the epoch is saved) and ``"skip"``
counts them in the log.  Weights are checked before every save: NaN/inf
weights are never written.

Speed (docs/model.md, "Training throughput"): the training step makes no host
sync of its own; the one read of the device per ``log_every`` steps is the
loop's.  Offsets come from the loader on the CPU, so the per-level sample counts
are computed there (``model.sample_counts``) and passed as ``num_samples``;
``compile`` wraps the model in ``torch.compile`` with the point dimension
marked dynamic (one graph for every batch size instead of one per batch) and
``compile_mode`` (``torch.compile``'s ``mode``); ``tf32`` allows TF32
matmuls on CUDA for the run (:func:`grt.runs.cuda_tf32`; the CPU's stay float32).
``bucket_points`` pads each batch with one filler cloud (labels ignored by
the loss) to a multiple of that many points, with per-level totals that depend on the bucket only
(:func:`grt.nn.model.pad_to_bucket`): the real clouds' logits and the loss are those of the unpadded
batch, and batches repeat a few shapes, which ``compile_mode="reduce-overhead"`` (CUDA graphs of the
compiled step) needs.  ``cuda_graphs`` (CUDA, with ``bucket_points``) records each bucket's
forward, loss and backward as one CUDA graph and replays it (:class:`grt.graphs.GraphedTrainStep`;
the optimiser step runs after the replay, outside the graph).  On the CPU, subnormal floats are
flushed to zero for the run (:mod:`grt.denormals`; ``GRT_FLUSH_DENORMALS=0`` keeps them).  The
loader's workers (``workers="auto"``: a share of the cores) return only the
fields a step uses, each batch as one :class:`grt.data.collate.PackedBatch`
(one shared-memory hand-over, one pinned buffer, one host-to-device copy);
they persist between epochs and prefetch.
``cache`` decodes the training clouds once into memory (:class:`grt.runs.InMemory`).
``patience`` stops a run whose validation mIoU has not improved for that many
validations (``stop_reason`` ``"patience"``; every log line records
``best_epoch`` and ``stopped_early``).

``batch_size`` is the global batch: under DDP each of the ``W`` ranks loads
``batch_size / W`` clouds per step (it must divide evenly).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from . import distributed as gdist
from ._io import atomic_write_text, remove_stale_temporaries
from .checkpoint import CheckpointError, check_config_matches, load_checkpoint, nonfinite_entry, save_checkpoint
from .config import RUN_DEFINING, TrainConfig
from .data.collate import BucketCollate, PackedBatch, collate_packed
from .data.labels import CLASS_NAMES, IGNORE_INDEX, STATIC
from .denormals import auto_flush_denormals, denormals_flushed, flush_denormals
from .evaluate import amp_context, amp_enabled, cpu_has_native_bf16, evaluate_model, json_clean
from .graphs import GraphedTrainStep
from .losses import GRTLoss, class_weights
from .nn.model import GaussianRadarTransformer
from .host_memory import tune_cpu_allocator
from .runs import DataError, EpochSampler, InMemory, Limited, TrainingFields, TrainItems, auto_workers, cache_fits, \
    cuda_tf32, make_loader, open_split, resolve_device

__all__ = ["TrainConfig", "TrainResult", "RunState", "Trainer", "NonFiniteError", "train"]


#: the files whose presence (non-empty) makes a folder a run: a new run there needs --overwrite
_RUN_FILES = ("last.pt", "best.pt", "log.jsonl")


class NonFiniteError(RuntimeError):
    """Training produced a non-finite loss or non-finite weights."""


@dataclass
class RunState:
    """The position of a run, saved in every checkpoint."""

    epoch: int = 0  # completed epochs
    step_in_epoch: int = 0  # batches done in the current epoch
    global_step: int = 0
    best_miou: float = -1.0
    best_epoch: int = 0  # the epoch of best_miou (0: none yet)
    stale_validations: int = 0  # validations since the best one (--patience counts them)
    metrics: Optional[dict] = None  # last validation metrics
    skipped_nonfinite: int = 0


@dataclass
class TrainResult:
    model: torch.nn.Module  # unwrapped, on the training device
    epochs_done: int
    global_step: int
    best_miou: float
    last_metrics: Optional[dict]
    interrupted: bool
    stop_reason: Optional[str] = None  # "ctrl-c", "sigterm", "max-steps", "patience" or None (all epochs done)
    history: List[dict] = field(default_factory=list)
    out: Optional[Path] = None
    rank: int = 0  # this process's rank (0 when single-process)
    skipped_nonfinite: int = 0
    best_epoch: int = 0

    @property
    def stopped_early(self) -> bool:
        """Stopped by ``--patience`` before its last epoch."""
        return self.stop_reason == "patience"


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _epoch_seed(seed: int, epoch: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + epoch * 7919 + rank * 104_729) % (2**31 - 1)


def _log(msg: str, quiet: bool = False) -> None:
    if not quiet and gdist.is_main():
        print(msg, flush=True)


def _any_rank(flag: bool, device) -> bool:
    """True on every rank if ``flag`` is true on any rank (keeps ranks in step)."""
    if not (gdist.is_initialized() and gdist.world_size() > 1):
        return flag
    t = torch.tensor([1 if flag else 0], device=device, dtype=torch.int32)
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return bool(t.item())


def _cosine_lr(base: float, step: int, total: int) -> float:
    """``CosineAnnealingLR`` (eta_min 0) at ``step`` of ``total``, in closed form."""
    return base * (1 + math.cos(math.pi * step / total)) / 2


class StopSignals:
    """The first Ctrl-C (SIGINT) or SIGTERM asks the loop to stop after the current step
    (and save last.pt); a second one interrupts immediately."""

    NAMES = {signal.SIGINT: "ctrl-c", signal.SIGTERM: "sigterm"}

    def __init__(self):
        self.reason: Optional[str] = None
        self._previous = {}

    def __enter__(self):
        for sig in self.NAMES:
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave signals alone
                pass
        return self

    def _handle(self, signum, frame):
        if self.reason is not None:
            raise KeyboardInterrupt
        self.reason = self.NAMES[signum]
        if gdist.is_main():
            what = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
            print(f"\n[grt] {what}: finishing the current step, saving last.pt and exiting "
                  "(signal again to abort without saving)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        return False


def _mark_dynamic(*tensors: torch.Tensor, dim: int = 0) -> None:
    """Mark ``dim`` dynamic for torch.compile (sizes 0/1 stay specialised, as dynamo requires)."""
    for t in tensors:
        if t.shape[dim] >= 2:
            torch._dynamo.mark_dynamic(t, dim)


# --------------------------------------------------------------------------- entry point


def train(cfg: TrainConfig, *, train_set=None, val_set=None) -> TrainResult:
    """Train according to ``cfg``; returns the trained (unwrapped) model and a
    summary.  ``train_set``/``val_set`` may be given directly (datasets of
    ``grt.data`` item dicts, *without* augmentation), otherwise they are read
    from ``cfg.data``.  Under torchrun (or inside an initialised process group)
    it trains with DDP.
    """
    device = resolve_device(cfg.device)
    info = gdist.setup(device.type)
    if device.type == "cuda" and info.distributed:
        device = torch.device("cuda", torch.cuda.current_device())
    trainer = None
    try:
        trainer = Trainer(cfg, info, device, train_set, val_set)
        return trainer.run()
    finally:
        if trainer is not None:
            trainer.close()
        gdist.cleanup(info)


def _start_workers(loader) -> None:
    """Fork ``loader``'s persistent workers now, while this process is small.

    A worker forked later, at the first validation, shares the gigabytes of host memory that the
    training steps have grown by then copy-on-write: every page the next steps write is copied
    once, about 1 million page faults in the next epoch's steps on a CPU run of the paper's network
    (``benchmarks/RESULTS.md``).  The batches the early iterator prefetches are dropped when the
    first validation iterates the loader again (a persistent loader resets its iterator)."""
    if loader is not None and loader.num_workers > 0 and loader.persistent_workers:
        iter(loader)


class Trainer:
    """One training run over a :class:`RunState`: ``Trainer(...)`` sets up, :meth:`run` trains."""

    def __init__(self, cfg: TrainConfig, info: gdist.DistInfo, device: torch.device, train_set=None, val_set=None):
        self.cfg, self.info, self.device = cfg, info, device
        if cfg.cuda_graphs and device.type != "cuda":
            raise ValueError(f"--cuda-graphs needs a CUDA device, got --device {cfg.device} ({device})")
        if cfg.cuda_graphs and info.distributed:
            raise ValueError("--cuda-graphs runs in one process; it is not supported under DDP (torchrun)")
        if device.type == "cpu":  # keep freed host memory: CPU steps otherwise page-fault ~1 GB/s
            tune_cpu_allocator()
        self.rank, self.world = info.rank, info.world_size
        if cfg.batch_size % self.world != 0:
            raise ValueError(f"--batch-size {cfg.batch_size} must be divisible by the number of processes "
                             f"({self.world})")
        self.per_rank_batch = cfg.batch_size // self.world
        self.out = Path(cfg.out)
        self.last_path, self.best_path = self.out / "last.pt", self.out / "best.pt"
        self.tensorboard = self._open_tensorboard_module()
        self.state, self.history, self.stop_reason, self.signals = RunState(), [], None, StopSignals()
        self.ddp = self.train_loader = self.val_loader = self.writer = None
        self._warned_unlabelled = False  # a validation split without a labelled point: said once
        self._resume_sums: Optional[List[float]] = None  # an interrupted epoch's loss sums (last.pt)
        self._scoped, self.denormals_flushed = contextlib.ExitStack(), None
        try:  # a set-up that fails still gives back the process-wide switches below (close())
            # TF32 matmuls on CUDA for the run (restored by close()); the CPU's products stay float32
            self._scoped.enter_context(cuda_tf32(cfg.tf32 and device.type == "cuda"))
            # CPU: subnormal gradients slow the GEMMs 2-3x (grt.denormals); the state found is restored by close()
            self.denormals_flushed = denormals_flushed() if device.type == "cpu" else None
            if self.denormals_flushed is not None:
                auto_flush_denormals()
            resume = self._read_resume()
            self._setup_data(train_set, val_set)
            self._setup_model(resume)
            self._setup_optimizer()
            if resume is not None:
                self._restore(resume)
            self._write_run_files(fresh=resume is None)
        except BaseException:
            self.close()
            raise

    # ---- set up

    def _open_tensorboard_module(self):
        if not self.cfg.tensorboard:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ValueError("--tensorboard needs the tensorboard package: pip install 'grt[tensorboard]' "
                             "(or tensorboard)") from None
        return SummaryWriter

    def _read_resume(self) -> Optional[Dict[str, Any]]:
        cfg = self.cfg
        if not cfg.resume:
            held = [name for name in _RUN_FILES if (self.out / name).is_file() and (self.out / name).stat().st_size]
            if held and not cfg.overwrite:  # best.pt alone, or a log, is a run too
                raise CheckpointError(f"--out {str(self.out)!r} already holds a run ({', '.join(held)}); pass "
                                      f"--resume to continue it (needs last.pt) or --overwrite to start over")
            return None
        if not self.last_path.is_file():
            raise CheckpointError(f"--resume: no checkpoint to resume in {str(self.out)!r} "
                                  f"(expected {self.last_path.name})")
        ck = load_checkpoint(self.last_path, map_location="cpu")
        check_config_matches(ck, cfg.to_dict(), keys=RUN_DEFINING, what="train_config")
        for key in ("optimizer", "scheduler"):
            if not isinstance(ck.get(key), dict):
                raise CheckpointError(f"{str(self.last_path)!r} holds no {key} state, so it cannot be resumed "
                                      f"(it can still be evaluated); start a new run with --overwrite")
        done = int(ck["epoch"]) + (1 if int(ck.get("step_in_epoch", 0)) else 0)
        if cfg.epochs < done:
            raise CheckpointError(f"--epochs {cfg.epochs} is below the {done} epochs this run has begun")
        return ck

    def _setup_data(self, train_set, val_set) -> None:
        cfg = self.cfg
        if train_set is None:
            train_set = open_split(cfg.data, "train", cfg.features, cfg.cache_dir, cfg.limit_train)
        elif cfg.limit_train is not None:
            train_set = Limited(train_set, cfg.limit_train)
        if val_set is None and cfg.data and cfg.val_split:
            val_set = open_split(cfg.data, cfg.val_split, cfg.features, cfg.cache_dir, cfg.limit_val)
        elif val_set is not None and cfg.limit_val is not None:
            val_set = Limited(val_set, cfg.limit_val)
        if len(train_set) == 0:
            raise DataError(f"--data {cfg.data!r}: the training split is empty")
        if val_set is not None and len(val_set) == 0:
            _log(f"[grt] warning: validation split {cfg.val_split!r} is empty; best.pt follows the last epoch",
                 cfg.quiet)
            val_set = None
        self.workers = auto_workers(self._processes_per_host()) if cfg.workers == "auto" else cfg.workers
        self.train_set, self.val_set = train_set, val_set
        self.fit_set = items = self._cached(train_set) if cfg.cache else train_set  # (fit_set: the normaliser's)
        self.sampler = EpochSampler(torch.utils.data.DistributedSampler(
            train_set, num_replicas=self.world, rank=self.rank, shuffle=True, seed=cfg.seed, drop_last=False))
        self.steps_per_epoch = math.ceil(len(self.sampler.sampler) / self.per_rank_batch)
        self.total_steps = max(1, cfg.epochs * self.steps_per_epoch)
        pin = self.device.type == "cuda"
        self.train_loader = make_loader(TrainItems(items, cfg.features, cfg.seed, cfg.augment, bank_from=train_set),
                                        self.per_rank_batch, workers=self.workers, seed=cfg.seed + self.rank,
                                        sampler=self.sampler, pin=pin, persistent=True,
                                        collate_fn=self._train_collate())
        if val_set is not None:
            self.val_loader = make_loader(TrainingFields(val_set), self.per_rank_batch, workers=self.workers,
                                          pin=pin, sampler=gdist.ShardSampler(len(val_set), self.rank, self.world),
                                          persistent=True)
            _start_workers(self.val_loader)

    def _processes_per_host(self) -> int:
        return int(os.environ.get("LOCAL_WORLD_SIZE", self.world))

    def _cached(self, dataset):
        """``--cache``: the decoded training clouds in memory when they fit, else ``dataset``."""
        cfg = self.cfg
        fits, need, avail = cache_fits(dataset)
        if not fits:
            _log(f"[grt] warning: --cache skipped: the training clouds need about {need / 2**30:.1f} GiB, more than "
                 f"half of the {avail / 2**30:.1f} GiB available; reading them from disk", cfg.quiet)
            return dataset
        t = time.perf_counter()
        cached = InMemory(dataset, workers=self.workers, progress=cfg.progress and not cfg.quiet and self.rank == 0)
        _log(f"[grt] cached {len(cached)} training clouds in memory ({cached.nbytes / 2**20:.0f} MiB, "
             f"{time.perf_counter() - t:.1f} s)", cfg.quiet)
        return cached

    def _setup_model(self, resume: Optional[Dict[str, Any]]) -> None:
        cfg = self.cfg
        seed_everything(cfg.seed)
        self.model = GaussianRadarTransformer(cfg.model)
        if resume is not None:
            try:
                self.model.load_state_dict(resume["model"])
            except RuntimeError as exc:
                raise CheckpointError(f"checkpoint weights do not fit the model: {str(exc).splitlines()[0]}") from None
        else:  # statistics of the (un-augmented) training split; rank 0 fits, every rank uses them
            from .data import FeatureNormalizer

            stats = None
            if self.rank == 0:
                norm = FeatureNormalizer().fit(self.fit_set, max_items=cfg.normalizer_items)
                stats = (norm.mean.tolist(), norm.std.tolist())
            self.model.input_norm.set_statistics(*gdist.broadcast_object(stats))
        self.model.to(self.device)
        self.ddp = self.model
        if self.info.distributed:
            self.ddp = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.run_model = torch.compile(self.ddp, mode=cfg.compile_mode) if cfg.compile else self.ddp
        self.criterion = GRTLoss(class_weights(len(CLASS_NAMES), static_index=STATIC),
                                 ignore_index=IGNORE_INDEX).to(self.device)

    def _setup_optimizer(self) -> None:
        cfg = self.cfg
        decay = [p for p in self.model.parameters() if p.dim() >= 2]
        no_decay = [p for p in self.model.parameters() if p.dim() < 2]
        # fused: one kernel per step, and it skips the update on the device when ``found_inf`` is
        # set (a non-finite loss), so the step needs no host sync (see train_step)
        self.optimizer = torch.optim.SGD(
            [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=cfg.lr, momentum=cfg.momentum, fused=True)
        for p in self.model.parameters():  # zero momentum: the first step may be skipped (torch's fused
            self.optimizer.state[p]["momentum_buffer"] = torch.zeros_like(p)  # step leaves a new buffer unset)
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=self.total_steps,
                                                                    eta_min=0.0)
        self.amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bf16" else torch.float16
        # CPU: bf16 autocast only (oneDNN runs the GEMMs in bf16, AMX where the CPU has it); fp16 is refused
        self.use_amp = bool(cfg.amp) and amp_enabled(self.device, self.amp_dtype)
        if cfg.amp and not self.use_amp:
            _log("[grt] --amp --amp-dtype fp16 ignored on CPU (fp16 has no fast CPU path; --amp-dtype bf16 has): "
                 "training in float32", cfg.quiet)
        if self.use_amp and self.device.type == "cpu" and not cpu_has_native_bf16():
            _log("[grt] warning: --amp on a CPU without AVX-512 BF16 or AMX: oneDNN emulates the bf16 products, "
                 "which made a training step about 16x slower than float32 on an AVX2 CPU (docs/model.md); "
                 "leave out --amp here", cfg.quiet)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and self.amp_dtype == torch.float16)
        self.graphed = None
        if cfg.cuda_graphs:  # (the device and process count were checked first thing)
            amp = (lambda: amp_context(self.device, self.amp_dtype, cache_enabled=False)) if self.use_amp else None
            self.graphed = GraphedTrainStep(self.model, self.criterion, autocast=amp)

    def _restore(self, ck: Dict[str, Any]) -> None:
        st = self.state = RunState(
            epoch=int(ck["epoch"]), step_in_epoch=int(ck.get("step_in_epoch", 0)),
            global_step=int(ck.get("global_step", 0)), best_miou=float(ck.get("best_miou", -1.0)),
            best_epoch=int(ck.get("best_epoch", 0)), stale_validations=int(ck.get("stale_validations", 0)),
            metrics=ck.get("metrics"), skipped_nonfinite=int(ck.get("skipped_nonfinite", 0)))
        sums = ck.get("epoch_sums")
        self._resume_sums = [float(x) for x in sums] if st.step_in_epoch and isinstance(sums, list) \
            and len(sums) == 4 else None
        if st.global_step != st.epoch * self.steps_per_epoch + st.step_in_epoch:
            raise CheckpointError(
                f"{str(self.last_path)!r} is at epoch {st.epoch}, step {st.step_in_epoch} (global step "
                f"{st.global_step}), which does not fit {self.steps_per_epoch} steps per epoch: the training "
                f"split has changed since it was written")
        try:
            self.optimizer.load_state_dict(ck["optimizer"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(f"{str(self.last_path)!r}: its optimizer state does not fit the model "
                                  f"({exc})") from None
        for group in self.optimizer.param_groups:  # checkpoints of unfused runs: fused from here on
            group.update(fused=True, foreach=None)
        self._restore_schedule(ck["scheduler"], int(ck["train_config"]["epochs"]))
        if ck.get("scaler") is not None and self.scaler.is_enabled():
            self.scaler.load_state_dict(ck["scaler"])

    def _restore_schedule(self, sd: Dict[str, Any], old_epochs: int) -> None:
        """Load the scheduler state after checking it against the run; rebuild the cosine for a
        new ``epochs``."""
        old_total = max(1, old_epochs * self.steps_per_epoch)
        expect = {"T_max": old_total, "eta_min": 0.0, "last_epoch": self.state.global_step,
                  "base_lrs": [self.cfg.lr] * len(self.optimizer.param_groups)}
        bad = [f"{k} {sd.get(k, '<absent>')!r}, expected {v!r}" for k, v in expect.items() if sd.get(k) != v]
        if bad:
            raise CheckpointError(f"{str(self.last_path)!r}: its scheduler state does not fit the run "
                                  f"({'; '.join(bad)})")
        self.scheduler.load_state_dict(sd)
        if old_total != self.total_steps:
            self.scheduler.T_max = self.total_steps
            for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
                group["lr"] = _cosine_lr(base, self.state.global_step, self.total_steps)
            self.scheduler._last_lr = [g["lr"] for g in self.optimizer.param_groups]
            _log(f"[grt] --epochs {old_epochs} -> {self.cfg.epochs}: cosine schedule rebuilt over "
                 f"{self.total_steps} steps; lr at step {self.state.global_step} is now "
                 f"{self.scheduler.get_last_lr()[0]:.5f}", self.cfg.quiet)

    def _write_run_files(self, fresh: bool) -> None:
        cfg, st = self.cfg, self.state
        n_val = len(self.val_set) if self.val_set is not None else 0
        n_params = sum(p.numel() for p in self.model.parameters())
        if self.rank == 0:
            saved = dataclasses.replace(cfg, resume=False, overwrite=False)
            atomic_write_text(self.out / "config.json", json.dumps(saved.to_dict(), indent=2) + "\n")
            run = {"world_size": self.world, "device": str(self.device), "torch": torch.__version__,
                   "num_train": len(self.train_set), "num_val": n_val, "steps_per_epoch": self.steps_per_epoch,
                   "num_parameters": n_params}
            atomic_write_text(self.out / "run.json", json.dumps(run, indent=2) + "\n")
            for path in (self.last_path, self.best_path):
                remove_stale_temporaries(path)
            if fresh:
                atomic_write_text(self.out / "log.jsonl", "")
                for path in (self.last_path, self.best_path):  # --overwrite: no checkpoint of the old run
                    path.unlink(missing_ok=True)               # stays beside the new one
            if self.tensorboard is not None:
                self.writer = self.tensorboard(log_dir=str(self.out / "tensorboard"))
        _log(f"[grt] training on {self.device} x{self.world}: {len(self.train_set)} train clouds, {n_val} val "
             f"clouds, {self.steps_per_epoch} steps/epoch, {n_params:,} parameters -> {self.out}", cfg.quiet)
        if st.epoch >= cfg.epochs:
            _log(f"[grt] {str(self.out)!r} has finished its {cfg.epochs} epochs; nothing to do (raise --epochs "
                 f"to extend it)", cfg.quiet)
        elif not fresh:
            _log(f"[grt] resuming {self.last_path} at epoch {st.epoch + 1}/{cfg.epochs}, step "
                 f"{st.step_in_epoch}/{self.steps_per_epoch}", cfg.quiet)

    # ---- the loop

    def run(self) -> TrainResult:
        cfg, st = self.cfg, self.state
        if self._patience_exhausted() and st.epoch < cfg.epochs:
            self.stop_reason = "patience"
            _log(f"[grt] this run stopped early (--patience {cfg.patience}); raise --patience or pass 0 to "
                 f"continue it", cfg.quiet)
        with StopSignals() as self.signals:
            while st.epoch < cfg.epochs and self.stop_reason is None:
                meter = None
                if self._limit_reached():
                    self.stop_reason = "max-steps"
                else:
                    meter = self.train_epoch()
                if self.stop_reason is not None and st.step_in_epoch < self.steps_per_epoch:
                    self._save_position(meter)  # mid-epoch (or before its first step): stop here
                    break
                self.end_epoch(meter)  # (a stop on an epoch's last step finishes the epoch, then stops)
                if self.stop_reason is None and st.epoch < cfg.epochs and _any_rank(self.signals.reason is not None,
                                                                                   self.device):
                    self.stop_reason = self.signals.reason or "ctrl-c"  # signalled during validation/saving
                if self.stop_reason == "patience":
                    _log(f"[grt] stopped early after epoch {st.epoch}: val mIoU has not improved for "
                         f"{cfg.patience} validations (best {100 * st.best_miou:.1f} at epoch {st.best_epoch})",
                         cfg.quiet)
                elif self.stop_reason is not None:
                    _log(f"[grt] stopped by {self._why()} after epoch {st.epoch} (global step {st.global_step}); "
                         f"saved {self.last_path}; continue with grt train --resume {self.out}", cfg.quiet)
        return TrainResult(model=self.model, epochs_done=st.epoch, global_step=st.global_step,
                           best_miou=st.best_miou, last_metrics=st.metrics,
                           interrupted=self.stop_reason not in (None, "patience"), stop_reason=self.stop_reason,
                           history=self.history, out=self.out, rank=self.rank, skipped_nonfinite=st.skipped_nonfinite,
                           best_epoch=st.best_epoch)

    def _limit_reached(self) -> bool:
        return self.cfg.max_steps is not None and self.state.global_step >= self.cfg.max_steps

    def _patience_exhausted(self) -> bool:
        return self.cfg.patience > 0 and self.val_loader is not None and \
            self.state.stale_validations >= self.cfg.patience

    def _why(self) -> str:
        return {"ctrl-c": "Ctrl-C", "sigterm": "SIGTERM"}.get(self.stop_reason, f"--max-steps {self.cfg.max_steps}")

    def train_epoch(self) -> "_EpochMeter":
        """Optimiser steps over the rest of the current epoch, until it ends or a stop is asked for.

        The host reads the device once per ``log_every`` steps (:meth:`_log_interval`): the
        losses and non-finite flags of those steps, and under DDP whether any rank was signalled."""
        cfg, st = self.cfg, self.state
        seed_everything(_epoch_seed(cfg.seed, st.epoch, self.rank))
        self.sampler.set_epoch(st.epoch, st.step_in_epoch * self.per_rank_batch)
        self.ddp.train()
        meter = _EpochMeter(self.device, st.global_step)
        if self._resume_sums is not None:  # the steps of this epoch before a mid-epoch stop
            if self.rank == 0:  # (global sums: the other ranks add nothing to them)
                meter.sums = [float(x) for x in self._resume_sums]
            self._resume_sums = None
        bar = None
        if cfg.progress and self.rank == 0 and not cfg.quiet:
            from tqdm import tqdm

            bar = tqdm(total=self.steps_per_epoch, initial=st.step_in_epoch, leave=False, dynamic_ncols=True,
                       desc=f"epoch {st.epoch + 1}/{cfg.epochs}")
        for batch in self.train_loader:
            self.train_step(batch, meter)
            st.step_in_epoch += 1
            st.global_step += 1
            if bar is not None:
                bar.update(1)
            last = st.step_in_epoch == self.steps_per_epoch
            if last or len(meter.pending) >= cfg.log_every or self._limit_reached():
                self._log_interval(meter, bar)
                if _any_rank(self.signals.reason is not None, self.device):
                    self.stop_reason = self.signals.reason or "ctrl-c"
            elif not (gdist.is_initialized() and gdist.world_size() > 1) and self.signals.reason is not None:
                self._log_interval(meter, bar)  # single process: stop at once, no ranks to agree with
                self.stop_reason = self.signals.reason
            if self.stop_reason is None and self._limit_reached():
                self.stop_reason = "max-steps"
            if self.stop_reason is not None:
                break
        if bar is not None:
            bar.close()
        self._log_interval(meter, None)
        meter.stop()
        return meter

    def _train_collate(self):
        """The training loader's collate: packed batches, padded to size buckets with ``bucket_points``."""
        if not self.cfg.bucket_points:
            return collate_packed
        m = self.cfg.model
        return BucketCollate(self.cfg.bucket_points, m.ratio, len(m.widths) - 1, IGNORE_INDEX)

    def train_step(self, packed: PackedBatch, meter: "_EpochMeter") -> None:
        """One optimiser step on ``batch``, without a host sync: a non-finite loss sets the fused
        optimiser's ``found_inf``, so the update is skipped on the device (the schedule still
        advances), and the loss and flag wait in ``meter`` for the next :meth:`_log_interval`."""
        dev = self.device
        batch = packed.unpack()  # host views
        if self.graphed is not None:  # the batch copied into its bucket's static buffer, the graph replayed
            loss, parts = self.graphed(packed, batch["num_samples"])
            self._optimizer_step(loss, parts, batch, meter)
            return
        on_device = packed.to(dev, non_blocking=True)  # one copy of one buffer
        points, feats, offset, labels = (on_device[k] for k in ("points", "features", "offset", "labels"))
        # from the CPU offsets (no device sync), or a size bucket's fixed totals and level offsets
        levels = {}
        if "level_offsets" in on_device:
            num_samples = batch["num_samples"]
            levels = dict(level_offsets=on_device["level_offsets"])
        else:
            num_samples = self.model.sample_counts(batch["offset"])
        if self.cfg.compile:
            _mark_dynamic(points, feats, offset)
            if levels:  # (L, B + 1): the cloud count is dim 1
                _mark_dynamic(levels["level_offsets"], dim=1)
        with amp_context(dev, self.amp_dtype if self.use_amp else None):
            logits = self.run_model(points, feats, offset, num_samples=num_samples, **levels)
        loss, parts = self.criterion(logits, labels)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self._optimizer_step(loss.detach(), parts, batch, meter)

    def _optimizer_step(self, loss: torch.Tensor, parts: dict, batch: dict, meter: "_EpochMeter") -> None:
        """The update from the gradients in ``.grad``, skipped on the device if ``loss`` is not finite."""
        bad = (~torch.isfinite(loss)).float()
        if gdist.is_initialized() and gdist.world_size() > 1:
            torch.distributed.all_reduce(bad, op=torch.distributed.ReduceOp.MAX)  # all ranks skip alike
        if self.scaler.is_enabled():  # fp16: the scaler finds the non-finite gradients itself and skips
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.found_inf = bad
            try:
                self.optimizer.step()
            finally:
                del self.optimizer.found_inf
        self.scheduler.step()
        meter.add(loss, parts, bad, batch)

    def _log_interval(self, meter: "_EpochMeter", bar) -> None:
        """Read the pending steps' losses from the device (the interval's one host sync), count
        or refuse their non-finite losses, and show the interval's mean loss on ``bar``."""
        first_bad = meter.flush()
        if first_bad is not None:
            self._nonfinite_loss(*first_bad, meter.bad_in_flush)
        if bar is not None and meter.interval_loss is not None:
            bar.set_postfix(loss=f"{meter.interval_loss:.3f}", lr=f"{self.scheduler.get_last_lr()[0]:.4f}")

    def _nonfinite_loss(self, global_step: int, loss: float, count: int) -> None:
        """``global_step`` (0-based) is the first of ``count`` steps with a non-finite loss in an interval."""
        cfg, st = self.cfg, self.state
        step_in_epoch = global_step - st.epoch * self.steps_per_epoch
        where = (f"epoch {st.epoch + 1}, step {step_in_epoch + 1}/{self.steps_per_epoch} "
                 f"(global step {global_step + 1})")
        if cfg.on_nonfinite == "skip":
            st.skipped_nonfinite += count
            _log(f"[grt] warning: non-finite loss ({loss}) at {where}"
                 f"{f' and {count - 1} more steps' if count > 1 else ''}: batch skipped "
                 f"({st.skipped_nonfinite} so far)", cfg.quiet)
            return
        raise NonFiniteError(
            f"non-finite loss ({loss}) at {where}: training stopped and nothing of this epoch was saved "
            f"({self._saved_state()}). Likely causes: a learning rate too high "
            f"(--lr {cfg.lr}), non-finite or huge input features in the data, or fp16 overflow (--amp-dtype "
            f"fp16); --on-nonfinite skip skips such batches instead")

    def end_epoch(self, meter: "_EpochMeter") -> None:
        """Epoch summary, validation, last.pt / best.pt, log line."""
        cfg, st = self.cfg, self.state
        record = {"epoch": st.epoch + 1, "global_step": st.global_step, **meter.summary(),
                  "lr": self.scheduler.get_last_lr()[0], "skipped_nonfinite": st.skipped_nonfinite}
        if self.graphed is not None:  # graphs recorded so far (one per batch layout; the first batches' cost)
            record["cuda_graphs"] = self.graphed.captures
        self._check_weights(f"after epoch {st.epoch + 1}")
        improved = self._validate(record)
        st.epoch, st.step_in_epoch = st.epoch + 1, 0
        if self._patience_exhausted() and st.epoch < cfg.epochs:
            self.stop_reason = "patience"
        record.update(best_epoch=st.best_epoch, stopped_early=self.stop_reason == "patience")
        self.history.append(record)
        if self.rank == 0:
            # best.pt and the log line before last.pt: a stop between them (a kill, a full disk) resumes
            # from the older last.pt, which runs the epoch again and rewrites both
            state = self._checkpoint()
            if improved:
                save_checkpoint(self.best_path, state)
            self._write_log(record)
            save_checkpoint(self.last_path, state)
            self._tensorboard(record)
            msg = (f"[grt] epoch {st.epoch}/{cfg.epochs}  loss {record['loss']:.4f}  lr {record['lr']:.5f}  "
                   f"{record['train_clouds_per_s']:.1f} clouds/s")
            if "val_miou" in record:
                msg += f"  val mIoU {100 * record['val_miou']:.1f}  F1 {100 * record['val_f1']:.1f}"
                msg += "  (best)" if improved else ""
            _log(msg, cfg.quiet)
        gdist.barrier()

    def _write_log(self, record: dict) -> None:
        """``log.jsonl`` rewritten whole (atomically): its lines of earlier epochs, then ``record``.
        An epoch run again after a resume replaces its line, and a line cut short by a full disk
        or a kill is dropped, so the log always parses and matches the checkpoints."""
        path = self.out / "log.jsonl"
        lines = []
        if path.is_file():
            for line in path.read_text().splitlines():
                try:
                    old = json.loads(line)
                except ValueError:
                    continue
                if isinstance(old, dict) and isinstance(old.get("epoch"), int) and old["epoch"] < record["epoch"]:
                    lines.append(line)
        # NaN (a metric of nothing) as null: strict JSON readers refuse a bare NaN
        atomic_write_text(path, "".join(f"{line}\n" for line in lines + [json.dumps(json_clean(record))]))

    def _validate(self, record: dict) -> bool:
        """Validation metrics into ``record`` when due; whether best.pt should follow this epoch."""
        cfg, st = self.cfg, self.state
        due = (st.epoch + 1) % cfg.val_every == 0 or st.epoch + 1 == cfg.epochs
        if self.val_loader is None:  # no validation: best follows last, unless an earlier epoch validated
            if st.metrics is not None:
                return False  # a resume without the validation split keeps the validated best.pt
            st.best_epoch = st.epoch + 1
            return True
        if not due:
            return False
        t = time.perf_counter()
        # float32 also under --amp: the metrics grt eval gives for the same checkpoint (it has no
        # autocast), and the ones best.pt and --patience are decided on
        cm = evaluate_model(self.model, self.val_loader, num_classes=len(CLASS_NAMES), device=self.device,
                            ignore_index=IGNORE_INDEX)
        dt = time.perf_counter() - t
        st.metrics = metrics = cm.compute(CLASS_NAMES)
        record.update(val_miou=metrics["miou"], val_f1=metrics["f1"],
                      val_iou={k: v["iou"] for k, v in metrics["per_class"].items()},
                      val_clouds_per_s=len(self.val_set) / dt if dt > 0 else None)
        if not math.isfinite(metrics["miou"]):  # no labelled point in the split: no metric to choose by
            if not self._warned_unlabelled:
                self._warned_unlabelled = True
                _log(f"[grt] warning: validation split {cfg.val_split!r} has no labelled point (val mIoU is "
                     f"undefined); best.pt follows the last epoch", cfg.quiet)
            st.best_epoch = st.epoch + 1
            return True
        if metrics["miou"] > st.best_miou:
            st.best_miou, st.best_epoch, st.stale_validations = metrics["miou"], st.epoch + 1, 0
            return True
        st.stale_validations += 1
        return False

    def _check_weights(self, when: str) -> None:
        bad = nonfinite_entry(self.model.state_dict())
        if bad is not None:
            raise NonFiniteError(f"the weights became non-finite ({bad}) {when}, though every loss was finite; "
                                 f"they were not saved ({self._saved_state()}). Lower --lr")

    def _saved_state(self) -> str:
        """What the run folder keeps after a stop: the epoch in last.pt, or that there is none."""
        if self.last_path.is_file():
            return f"{self.last_path} holds the state after epoch {self.state.epoch}"
        return f"no checkpoint was written yet: {self.out} holds no last.pt"

    def _save_position(self, meter: Optional["_EpochMeter"]) -> None:
        """last.pt at the current (mid-epoch) position, after a stop request; it keeps the epoch's
        loss sums so far (over all ranks), so that the resumed epoch's logged means cover all its steps."""
        st = self.state
        self._check_weights(f"at epoch {st.epoch + 1}, step {st.step_in_epoch}")
        sums = meter.global_sums() if meter is not None else self._resume_sums
        if self.rank == 0:
            save_checkpoint(self.last_path, {**self._checkpoint(), "epoch_sums": sums})
        _log(f"[grt] stopped by {self._why()} at epoch {st.epoch + 1}, step {st.step_in_epoch}/"
             f"{self.steps_per_epoch} (global step {st.global_step}); saved {self.last_path}; continue with "
             f"grt train --resume {self.out}", self.cfg.quiet)

    def _checkpoint(self) -> Dict[str, Any]:
        st = self.state
        return {
            "model": self.model.state_dict(),
            "model_config": self.cfg.model.to_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "epoch": st.epoch,
            "step_in_epoch": st.step_in_epoch,
            "global_step": st.global_step,
            "skipped_nonfinite": st.skipped_nonfinite,
            "train_config": self.cfg.to_dict(),
            "class_names": list(CLASS_NAMES),
            "features": list(self.cfg.features),
            "best_miou": st.best_miou,
            "best_epoch": st.best_epoch,
            "stale_validations": st.stale_validations,
            "metrics": st.metrics,
        }

    def _tensorboard(self, record: dict) -> None:
        if self.writer is None:
            return
        step = record["global_step"]
        for key, value in record.items():
            if isinstance(value, (int, float)) and key not in ("epoch", "global_step"):
                self.writer.add_scalar(key.replace("val_", "val/", 1), value, step)
        for name, iou in (record.get("val_iou") or {}).items():
            if iou is not None:
                self.writer.add_scalar(f"val/iou_{name}", iou, step)
        self.writer.flush()

    def close(self) -> None:
        """Release the loaders' workers, the DDP wrapper (it holds the process group) and the log writer,
        and give back the process-wide switches of the run (TF32 on CUDA, the subnormal-float mode)."""
        self.train_loader = self.val_loader = None
        self.ddp = self.run_model = self.graphed = None
        self._scoped.close()
        if self.denormals_flushed is not None:
            flush_denormals(self.denormals_flushed)
        if self.writer is not None:
            self.writer.close()


class _EpochMeter:
    """Losses of one epoch's steps, held on the device until :meth:`flush` reads the pending ones
    in one copy; cloud/point counts and wall time (host values)."""

    def __init__(self, device, global_step: int):
        self.device = device
        self.pending: List[torch.Tensor] = []  # per step: (loss, lovasz, ce, non-finite flag) on the device
        self.next_step = global_step  # global step of pending[0]
        self.sums = [0.0, 0.0, 0.0, 0.0]  # loss, lovasz, ce, finite batches (this rank)
        self.interval_loss: Optional[float] = None
        self.bad_in_flush = 0
        self.clouds = self.points = 0
        self.t0, self.seconds = time.perf_counter(), None

    def add(self, loss: torch.Tensor, parts: dict, bad: torch.Tensor, batch: dict) -> None:
        self.pending.append(torch.stack([loss.float(), parts["lovasz"].detach().float(),
                                         parts["ce"].detach().float(), bad]))
        clouds, points = self.real_counts(batch)
        self.clouds += clouds
        self.points += points

    @staticmethod
    def real_counts(batch: dict) -> tuple:
        """``(clouds, points)`` of a host batch dict, a size bucket's filler cloud not counted."""
        return (int(batch.get("real_clouds", batch["offset"].numel())),
                int(batch.get("real_points", batch["points"].shape[0])))

    def flush(self) -> Optional[tuple]:
        """Sum the pending steps with a finite loss; ``(global step, loss)`` of the first one
        whose loss was not finite (their number in ``bad_in_flush``), else ``None``."""
        if not self.pending:
            return None
        rows = torch.stack(self.pending).cpu().tolist()  # the one device->host copy
        first, self.pending = self.next_step, []
        self.next_step += len(rows)
        good = [r for r in rows if not r[3]]
        for r in good:
            for k in range(3):
                self.sums[k] += r[k]
        self.sums[3] += len(good)
        self.interval_loss = sum(r[0] for r in good) / len(good) if good else None
        bad = [k for k, r in enumerate(rows) if r[3]]
        self.bad_in_flush = len(bad)
        return (first + bad[0], rows[bad[0]][0]) if bad else None

    def stop(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.seconds = time.perf_counter() - self.t0

    def global_sums(self) -> List[float]:
        """The loss sums and finite-batch count so far, summed over all ranks."""
        sums = torch.tensor(self.sums, dtype=torch.float64, device=self.device)
        if gdist.is_initialized() and gdist.world_size() > 1:
            torch.distributed.all_reduce(sums)
        return sums.cpu().tolist()

    def summary(self) -> dict:
        """Mean losses and throughput over all ranks."""
        sums = torch.tensor(self.sums + [self.clouds, self.points], dtype=torch.float64, device=self.device)
        if gdist.is_initialized() and gdist.world_size() > 1:
            torch.distributed.all_reduce(sums)
        s = sums.cpu().tolist()
        nb, dt, (clouds, points) = max(s[3], 1.0), self.seconds, s[4:]
        return {"loss": s[0] / nb, "lovasz": s[1] / nb, "ce": s[2] / nb,
                "train_clouds_per_s": clouds / dt if dt > 0 else None,
                "train_points_per_s": points / dt if dt > 0 else None, "epoch_time_s": dt}
