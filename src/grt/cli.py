"""The ``grt`` command line (also ``python -m grt``).

Subcommands::

    grt demo    [--out DIR]                       synthetic data -> train -> eval -> plots (CPU, minutes)
    grt synth   --out DIR [...]                   write a synthetic RadarScenes-format data set
    grt train   --data DIR --out RUN [...]        train (single process, or DDP under torchrun)
    grt train   --config run.yaml [...]           options from a YAML/TOML/JSON file, flags override it
    grt train   --resume RUN [--epochs N]         continue (or extend) the run in RUN
    grt eval    --data DIR --checkpoint CKPT      Table-I metrics, metrics.json, confusion-matrix PNG
    grt predict --data DIR --checkpoint CKPT --out DIR   viewer prediction JSON + BEV PNGs

Multi-GPU: ``torchrun --standalone --nproc_per_node=G -m grt train --data DIR --out RUN``.

User errors (bad ``--data``, missing/corrupt/mismatched checkpoint, bad option
values) print one line ``grt <command>: error: ...`` and exit with status 2;
set ``GRT_DEBUG=1`` to see the traceback instead.  Ctrl-C during training
saves ``last.pt`` and exits with status 130, SIGTERM likewise with status 143.
Options are never abbreviated (``--epoch`` is an error, not ``--epochs``).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import List, Optional

from ._args import int_in as _int_in

__all__ = ["main", "build_parser", "train_config_from_args"]

# grt train flags that set fields of the model config (TrainConfig.model)
_MODEL_FLAGS = ("ads", "aus", "attention", "widths", "num_neighbors")
_CACHE_HELP = ("folder of the data reader's index cache (default: $XDG_CACHE_HOME/grt/index/..., "
               "i.e. ~/.cache/grt; never inside the data set)")
_STOP_EXIT = {"ctrl-c": 130, "sigterm": 143}


def _int_list(text: str):
    try:
        vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return vals


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def _workers(text: str):
    """argparse type of ``--workers``: ``auto`` or an int >= 0."""
    if text == "auto":
        return text
    try:
        return _int_in(0)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected auto or an integer >= 0, got {text!r}") from None


def _features(text: str):
    from .config import parse_features

    try:
        return parse_features(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("--features must be", "expected")) from None


def _add_model_args(p: argparse.ArgumentParser, d) -> None:
    from .ops.knn import MAX_K

    S = argparse.SUPPRESS
    g = p.add_argument_group("model (Table II switches)")
    g.add_argument("--no-ads", dest="ads", action="store_false", default=S,
                   help="replace attentive downsampling by kNN max pooling (default: ADS on)")
    g.add_argument("--no-aus", dest="aus", action="store_false", default=S,
                   help="replace attentive upsampling by inverse-distance interpolation (default: AUS on)")
    g.add_argument("--attention", choices=("gaussian", "softmax"), default=S,
                   help=f"attention of the transformer layers: the paper's Gaussian, or softmax "
                        f"(default: {d.attention})")
    g.add_argument("--widths", type=_int_list, default=S,
                   help=f"channel widths of the stem and the 4 encoder stages (default: {','.join(map(str, d.widths))})")
    g.add_argument("--num-neighbors", type=_int_in(1, MAX_K), default=S,
                   help=f"kNN size of the Gaussian transformer layers, at most {MAX_K} (default: {d.num_neighbors})")


def _add_train_args(p: argparse.ArgumentParser) -> None:
    """Every option defaults to 'not given' (SUPPRESS), so the config file and the resumed run's
    options are overridden only by flags that are on the command line."""
    from .config import COMPILE_MODES, ON_NONFINITE, TrainConfig
    from .data.labels import SPLITS

    d, S = TrainConfig(), argparse.SUPPRESS
    p.add_argument("--config", default=None, metavar="FILE",
                   help="YAML, TOML or JSON file of options (a run's config.json is one); flags override it")
    p.add_argument("--data", default=S, help="RadarScenes root (the folder holding data/sequences.json)")
    p.add_argument("--out", default=S, help=f"run directory for checkpoints and logs (default: {d.out})")
    p.add_argument("--resume", dest="resume_run", nargs="?", const="", default=None, metavar="RUN",
                   help="continue the run in RUN (default: --out) from its last.pt, exactly, with its own options; "
                        "a larger --epochs extends it (the cosine schedule is rebuilt for the new length)")
    p.add_argument("--overwrite", action="store_true", default=S, help="start over even if --out already holds a run")
    p.add_argument("--epochs", type=_int_in(1), default=S, help=f"training epochs (default: {d.epochs})")
    p.add_argument("--batch-size", type=_int_in(1), default=S,
                   help=f"clouds per optimiser step, over all processes (default: {d.batch_size})")
    p.add_argument("--lr", type=_positive_float, default=S, help=f"initial SGD learning rate (default: {d.lr})")
    p.add_argument("--momentum", type=float, default=S, help=f"SGD momentum, in [0, 1) (default: {d.momentum})")
    p.add_argument("--weight-decay", type=float, default=S,
                   help=f"SGD weight decay of the weight matrices, not biases/norms; the paper gives none, "
                        f"Point Transformer uses 1e-4 (default: {d.weight_decay})")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=S,
                   help=f"auto = CUDA if available, else CPU (default: {d.device})")
    p.add_argument("--amp", action="store_true", default=S,
                   help="mixed precision (autocast; see --amp-dtype): CUDA bf16 or fp16, CPU bf16 only")
    p.add_argument("--amp-dtype", choices=("bf16", "fp16"), default=S,
                   help=f"autocast dtype for --amp; fp16 adds a gradient scaler (default: {d.amp_dtype})")
    p.add_argument("--compile", action="store_true", default=S,
                   help="wrap the model in torch.compile (point dimension dynamic: no recompile per batch)")
    p.add_argument("--compile-mode", choices=COMPILE_MODES, default=S,
                   help=f"torch.compile mode of --compile; reduce-overhead replays CUDA graphs (one per batch "
                        f"shape: use it with --bucket-points) (default: {d.compile_mode})")
    p.add_argument("--bucket-points", type=int, default=S,
                   help="pad every training batch with one filler cloud (ignored by the loss) to a multiple of "
                        "this many points, so that batches of a bucket have the same shapes at every level "
                        "(static shapes: few compiled graphs or CUDA graphs); costs >= 16 (B + 1) filler points "
                        f"at the paper's ratio and depth; 0 = off (default: {d.bucket_points})")
    p.add_argument("--cuda-graphs", action="store_true", default=S,
                   help="CUDA: record each size bucket's forward, loss and backward as one CUDA graph and replay "
                        "it (the step costs about its GPU time instead of its Python and launch time); needs "
                        "--bucket-points, one process, no --compile, and bf16 for --amp; the first batch of "
                        "each bucket costs about three steps")
    p.add_argument("--tf32", action="store_true", default=S,
                   help="TF32 matmuls on CUDA (torch.backends.cuda.matmul.allow_tf32; the CPU's stay fp32): faster "
                        "GEMMs with a 10-bit mantissa, about 1e-3 relative error per product (default: off, full fp32)")
    p.add_argument("--workers", type=_workers, default=S,
                   help=f"DataLoader worker processes, kept between epochs; auto = this process's share of the "
                        f"cores less 2, from 1 to 8 (default: {d.workers})")
    p.add_argument("--cache", action="store_true", default=S,
                   help="decode the training clouds once and keep them in memory, if they take at most half of "
                        "the memory available (else read from disk as without it)")
    p.add_argument("--seed", type=int, default=S,
                   help=f"random seed of init, data order and augmentation (default: {d.seed})")
    p.add_argument("--features", type=_features, default=S,
                   help=f"input features, a subset of x,y,v,rcs as in Table III (default: {','.join(d.features)})")
    p.add_argument("--no-augment", dest="augment", action="store_false", default=S,
                   help="disable training augmentation (scaling, rotation, jitter, instance augmentation)")
    p.add_argument("--val-split", choices=SPLITS, default=S,
                   help=f"split validated on after epochs (default: {d.val_split})")
    p.add_argument("--val-every", type=_int_in(1), default=S,
                   help=f"validate every N epochs, and after the last (default: {d.val_every})")
    p.add_argument("--patience", type=_int_in(0), default=S,
                   help=f"stop when val mIoU has not improved for N validations; 0 = off (default: {d.patience})")
    p.add_argument("--log-every", type=_int_in(1), default=S,
                   help=f"read the losses from the device every N steps (the loop's only host sync; progress "
                        f"bar loss and non-finite checks follow it) (default: {d.log_every})")
    p.add_argument("--max-steps", type=_int_in(0), default=S,
                   help="stop after this many optimiser steps in all (saves a resumable last.pt; the LR schedule "
                        "still spans --epochs; not carried over by --resume)")
    p.add_argument("--limit-train", type=_int_in(1), default=S,
                   help="use only N training clouds, evenly spread (default: all)")
    p.add_argument("--limit-val", type=_int_in(1), default=S,
                   help="validate on only N clouds, evenly spread (default: all)")
    p.add_argument("--normalizer-items", type=_int_in(1), default=S,
                   help=f"clouds used to fit the feature normaliser (default: {d.normalizer_items})")
    p.add_argument("--on-nonfinite", choices=ON_NONFINITE, default=S,
                   help=f"on a NaN/inf loss: stop with an error naming the step, or skip the batch and count it "
                        f"(default: {d.on_nonfinite})")
    p.add_argument("--tensorboard", action="store_true", default=S,
                   help="also log to RUN/tensorboard (needs the tensorboard package: pip install 'grt[tensorboard]')")
    p.add_argument("--cache-dir", default=S, help=_CACHE_HELP)
    p.add_argument("--no-progress", dest="progress", action="store_false", default=S, help="no tqdm progress bars")
    _add_model_args(p, d.model)


def _add_eval_args(p: argparse.ArgumentParser, out_required: bool = False, default_split: str = "test") -> None:
    from .data.labels import SPLITS

    p.add_argument("--data", required=True, help="RadarScenes root (the folder holding data/sequences.json)")
    p.add_argument("--checkpoint", required=True, help="checkpoint written by grt train (best.pt or last.pt)")
    p.add_argument("--split", choices=SPLITS, default=default_split, help="split to run on (default: %(default)s)")
    p.add_argument("--out", required=out_required, default=None,
                   help="output folder" + ("" if out_required else " (default: <checkpoint dir>/eval_<split>)"))
    p.add_argument("--batch-size", type=_int_in(1), default=16, help="clouds per forward pass (default: %(default)s)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto = CUDA if available, else CPU (default: %(default)s)")
    p.add_argument("--workers", type=_int_in(0), default=2, help="DataLoader worker processes (default: %(default)s)")
    p.add_argument("--limit", type=_int_in(1), default=None, help="only N clouds of the split, evenly spread (default: all)")
    p.add_argument("--cache-dir", default=None, help=_CACHE_HELP)


def build_parser() -> argparse.ArgumentParser:
    import torch

    from . import __version__

    parser = argparse.ArgumentParser(
        prog="grt", allow_abbrev=False,
        description="Gaussian Radar Transformer: semantic segmentation of moving objects in radar point clouds.",
        epilog="multi-GPU: torchrun --standalone --nproc_per_node=G -m grt train --data DIR --out RUN",
    )
    parser.add_argument("--version", action="version", version=f"grt {__version__} (torch {torch.__version__})")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("train", help="train a model", allow_abbrev=False,
                       description="Train GRT with the paper's recipe (docs/model.md). Options come from the "
                                   "defaults, then --config FILE (or the run being resumed), then the flags given.")
    _add_train_args(p)

    p = sub.add_parser("eval", help="metrics of a checkpoint on a split (Table I layout)", allow_abbrev=False,
                       description="Evaluate over all points of a split: per-class IoU/F1, mIoU, macro F1, "
                                   "confusion matrix; writes metrics.json and confusion_matrix.png.")
    _add_eval_args(p)
    p.add_argument("--compile", action="store_true",
                   help="run the forward through torch.compile (fused kernels; pays a one-off compile, "
                        "worth it on large splits)")

    p = sub.add_parser("predict", help="viewer prediction JSON and BEV plots of a checkpoint", allow_abbrev=False,
                       description="Per-detection predictions in the RadarScenes viewer format, plus "
                                   "bird's-eye-view PNGs (ground truth beside prediction).")
    _add_eval_args(p, out_required=True, default_split="val")
    p.add_argument("--num-plots", type=_int_in(0), default=6, help="number of BEV PNGs to draw (default: %(default)s)")
    p.add_argument("--tf32", action="store_true",
                   help="CUDA: the forward's float32 matrix products as TF32 (grt.Predictor(tf32=True): faster "
                        "GEMMs, slightly different probabilities); no effect on the CPU")

    p = sub.add_parser("demo", help="synthetic data -> train -> eval -> plots, in minutes on a CPU", allow_abbrev=False,
                       description="Generate a small synthetic set, train a small GRT briefly, evaluate it "
                                   "against the majority-class baseline and plot predictions.")
    p.add_argument("--out", default="grt-demo", help="output folder (default: %(default)s)")
    p.add_argument("--sequences", type=_int_in(1), default=12, help="synthetic sequences to generate (default: %(default)s)")
    p.add_argument("--epochs", type=_int_in(1), default=8, help="training epochs (default: %(default)s)")
    p.add_argument("--batch-size", type=_int_in(1), default=8, help="clouds per step (default: %(default)s)")
    p.add_argument("--lr", type=_positive_float, default=0.05, help="initial learning rate (default: %(default)s)")
    p.add_argument("--widths", type=_int_list, default="16,32,48,64,96",
                   help="model widths, smaller than the paper's for speed (default: %(default)s)")
    p.add_argument("--num-neighbors", type=_int_in(1, 128), default=8,
                   help="kNN size of the transformer layers, half the paper's 16 for speed (default: %(default)s)")
    p.add_argument("--limit-train", type=_int_in(1), default=1000,
                   help="use only N training clouds, evenly spread (default: %(default)s)")
    p.add_argument("--limit-val", type=_int_in(1), default=160,
                   help="validate on only N clouds, evenly spread (default: %(default)s)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto = CUDA if available, else CPU (default: %(default)s)")
    p.add_argument("--workers", type=_int_in(0), default=0, help="DataLoader worker processes (default: %(default)s)")
    p.add_argument("--seed", type=_int_in(0), default=0, help="seed of data generation and training (default: %(default)s)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no tqdm progress bars")

    p = sub.add_parser("export", help="export a checkpoint as a .pt2 program (torch.export / AOTInductor)",
                       allow_abbrev=False, description="Export the network of a checkpoint for deployment.")
    from .export import add_export_arguments

    add_export_arguments(p)

    p = sub.add_parser("synth", help="write a synthetic RadarScenes-format data set", allow_abbrev=False,
                       description="Generate synthetic sequences in the RadarScenes file layout.")
    try:
        from .data import synthetic

        synthetic.add_arguments(p)
    except ImportError as exc:  # data package not importable: keep the rest of the CLI usable
        p.set_defaults(_synth_error=str(exc))
    return parser


# --------------------------------------------------------------------------- commands


def train_config_from_args(args):
    """The ``TrainConfig`` of parsed ``grt train`` arguments: defaults, then ``--config`` or the
    resumed run's options (without its ``max_steps``), then the flags given."""
    from dataclasses import fields

    from .checkpoint import load_checkpoint
    from .config import TrainConfig, merge_options, read_config_file

    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if hasattr(args, f.name)}
    flags = {**given, "model": {k: getattr(args, k) for k in _MODEL_FLAGS if hasattr(args, k)}}
    base, source = {}, "command line"
    if args.resume_run is not None:
        if args.config:
            raise ValueError("--config and --resume cannot be combined: a resumed run keeps its own options "
                             "(override single ones with flags)")
        run = Path(args.resume_run or given.get("out") or TrainConfig.out)
        base = dict(load_checkpoint(run / "last.pt")["train_config"], max_steps=None)
        flags.update(out=str(run), resume=True)
        source = f"the run in {str(run)!r}"
    elif args.config:
        base, source = read_config_file(args.config), f"--config {args.config!r}"
    return TrainConfig.from_dict(merge_options(base, flags), source=source)


def cmd_train(args) -> int:
    from .runs import check_data_root
    from .train import train

    cfg = train_config_from_args(args)
    check_data_root(cfg.data)
    res = train(cfg)
    if res.stop_reason in _STOP_EXIT:
        return _STOP_EXIT[res.stop_reason]
    if res.rank == 0:
        best = f"{100 * res.best_miou:.1f}" if res.best_miou >= 0 else "n/a"
        skipped = f", {res.skipped_nonfinite} batches skipped (non-finite loss)" if res.skipped_nonfinite else ""
        early = " (stopped early by --patience)" if res.stopped_early else ""
        print(f"[grt] done: {res.epochs_done} epochs{early}, {res.global_step} steps{skipped}, best val mIoU {best} "
              f"(epoch {res.best_epoch}); checkpoints in {res.out}")
    return 0


def _open_eval_data(args, features):
    from .runs import DataError, open_split

    ds = open_split(args.data, args.split, features, args.cache_dir, args.limit)
    if len(ds) == 0:  # metrics of nothing would be all null, with exit status 0
        raise DataError(f"--data {str(args.data)!r}: split {args.split!r} holds no usable clouds (no sequences "
                        f"of that split in sequences.json, or every cloud skipped); nothing to {args.command}")
    return ds


def cmd_eval(args) -> int:
    from . import distributed as gdist
    from .checkpoint import load_model
    from .data import IGNORE_INDEX
    from .evaluate import evaluate_model, format_table, majority_baseline, plot_confusion_matrix, write_metrics
    from .runs import check_data_root, make_loader, run_device, writable_folder

    check_data_root(args.data)
    out = Path(args.out) if args.out else Path(args.checkpoint).resolve().parent / f"eval_{args.split}"
    writable_folder("--out", out)  # before the split is evaluated, not after
    device = run_device(args.device)
    info = gdist.setup(device.type)
    try:
        if device.type == "cuda" and info.distributed:
            import torch

            device = torch.device("cuda", torch.cuda.current_device())
        model, state = load_model(args.checkpoint, device)
        names = list(state["class_names"])
        ds = _open_eval_data(args, state["features"])
        loader = make_loader(ds, args.batch_size, workers=args.workers, sampler=gdist.ShardSampler(len(ds)),
                             pin=device.type == "cuda")
        t0 = time.perf_counter()
        cm = evaluate_model(model, loader, num_classes=len(names), device=device, ignore_index=IGNORE_INDEX,
                            progress=gdist.is_main(), compile=args.compile)
        dt = time.perf_counter() - t0
        if not gdist.is_main():
            return 0
        metrics = cm.compute(names)
        base = majority_baseline(cm.matrix, names)
        metrics.update({"split": args.split, "checkpoint": str(args.checkpoint), "num_clouds": len(ds),
                        "clouds_per_s": len(ds) / dt if dt > 0 else None,
                        "majority_baseline": {"miou": base["miou"], "f1": base["f1"]}})
        write_metrics(metrics, out / "metrics.json")
        png = plot_confusion_matrix(cm.matrix, names, out / "confusion_matrix.png",
                                    title=f"{Path(args.checkpoint).name} on {args.split}")
        print(f"{len(ds)} clouds, {metrics['num_points']} labelled points of split {args.split!r}\n")
        print(format_table({"GRT (this checkpoint)": metrics, "majority class": base}))
        print(f"\nwrote {out / 'metrics.json'} and {png}")
        return 0
    finally:
        gdist.cleanup(info)


def cmd_predict(args) -> int:
    from .data import IGNORE_INDEX
    from .evaluate import format_table
    from .predict import predict_split, write_viewer_predictions
    from .predictor import Predictor
    from .runs import check_data_root, make_loader, run_device, writable_folder

    check_data_root(args.data)
    out = writable_folder("--out", args.out)  # before the split is predicted, not after
    device = run_device(args.device)
    predictor = Predictor.from_checkpoint(args.checkpoint, device, tf32=args.tf32)
    names = list(predictor.class_names)
    ds = _open_eval_data(args, list(predictor.feature_names))
    loader = make_loader(ds, args.batch_size, workers=args.workers, pin=device.type == "cuda")
    every = max(1, len(ds) // max(1, args.num_plots))
    preds, cm, pngs = predict_split(predictor, loader, device=device, num_classes=len(names),
                                    ignore_index=IGNORE_INDEX, plot_dir=out / "bev", num_plots=args.num_plots,
                                    plot_every=every, class_names=names, progress=True)
    path = write_viewer_predictions(out / f"predictions_{args.split}.json", preds, names)
    print(format_table({"GRT (this checkpoint)": cm.compute(names)}))
    print(f"\nwrote {len(preds)} detection predictions to {path}")
    print(f"wrote {len(pngs)} bird's-eye views to {out / 'bev'}")
    return 0


def cmd_synth(args) -> int:
    if getattr(args, "_synth_error", None):
        raise RuntimeError(f"grt.data.synthetic is not available: {args._synth_error}")
    from .data import synthetic

    res = synthetic.run(args)
    return int(res) if isinstance(res, int) else 0


def cmd_demo(args) -> int:
    """Synthetic data -> train -> evaluate (vs majority baseline) -> plots."""
    import torch

    from .checkpoint import load_model
    from .config import TrainConfig
    from .data import CLASS_NAMES, IGNORE_INDEX, synthetic
    from .evaluate import format_table, majority_baseline, plot_confusion_matrix, write_metrics
    from .nn.model import ModelConfig
    from .predict import predict_split, write_viewer_predictions
    from .runs import make_loader, open_split, run_device
    from .train import train

    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data_root = out / "synthetic"
    wanted = synthetic.generation_settings(args.sequences, args.seed)
    found = synthetic.read_generation_settings(data_root)
    if found == wanted and (data_root / "data" / "sequences.json").is_file():
        print(f"[demo] 1/4 reusing synthetic data in {data_root} ({args.sequences} sequences, seed {args.seed})")
    else:
        if found is not None or (data_root / "data").exists():
            made = ("unrecorded settings" if found is None else
                    f"{found.get('sequences')} sequences, seed {found.get('seed')}")
            print(f"[demo] 1/4 the synthetic data in {data_root} was made with {made}; "
                  f"--sequences {args.sequences} --seed {args.seed} asks for other data: writing it over")
        print(f"[demo] 1/4 generating {args.sequences} synthetic sequences in {data_root} ...", flush=True)
        synthetic.generate(data_root, sequences=args.sequences, seed=args.seed, overwrite=True)  # its own folder
    t_data = time.perf_counter() - t_start

    print(f"[demo] 2/4 training a small GRT (widths {','.join(map(str, args.widths))}) for {args.epochs} epochs ...",
          flush=True)
    cfg = TrainConfig(data=str(data_root), out=str(out / "run"), epochs=args.epochs, batch_size=args.batch_size,
                      lr=args.lr, device=args.device, workers=args.workers, seed=args.seed,
                      model=ModelConfig(widths=args.widths, num_neighbors=args.num_neighbors),
                      limit_train=args.limit_train, limit_val=args.limit_val, overwrite=True,
                      progress=args.progress)
    res = train(cfg)
    if res.stop_reason in _STOP_EXIT:
        return _STOP_EXIT[res.stop_reason]
    t_train = time.perf_counter() - t_start - t_data

    print("[demo] 3/4 evaluating the best checkpoint on the validation split ...", flush=True)
    device = run_device(args.device)
    model, _ = load_model(out / "run" / "best.pt", device)
    val = open_split(str(data_root), "val", cfg.features, None, args.limit_val)
    loader = make_loader(val, args.batch_size, workers=args.workers)
    every = max(1, len(val) // 4)
    preds, cm, pngs = predict_split(model, loader, device=device,
                                    num_classes=len(CLASS_NAMES), ignore_index=IGNORE_INDEX,
                                    plot_dir=out / "bev", num_plots=4, plot_every=every,
                                    class_names=CLASS_NAMES)
    names = list(CLASS_NAMES)
    metrics = cm.compute(names)
    base = majority_baseline(cm.matrix, names)
    metrics["majority_baseline"] = {"miou": base["miou"], "f1": base["f1"]}
    write_metrics(metrics, out / "metrics.json")
    cm_png = plot_confusion_matrix(cm.matrix, names, out / "confusion_matrix.png", title="demo: validation split")
    pred_json = write_viewer_predictions(out / "predictions_val.json", preds, names)

    print("[demo] 4/4 results on the synthetic validation split\n")
    print(format_table({"GRT (demo)": metrics, "majority class": base}))
    total = time.perf_counter() - t_start
    print(f"\n[demo] val mIoU {100 * metrics['miou']:.1f} vs majority-class baseline {100 * base['miou']:.1f} "
          f"(F1 {100 * metrics['f1']:.1f} vs {100 * base['f1']:.1f}); "
          f"{'LEARNED: well above the baseline' if metrics['miou'] > base['miou'] + 0.15 else 'below the expected margin'}")
    print(f"[demo] time: data {t_data:.0f} s, training {t_train:.0f} s, total {total:.0f} s "
          f"(torch threads: {torch.get_num_threads()})")
    print(f"[demo] outputs in {out}/:")
    listing = [("run/best.pt, run/last.pt", "checkpoints (best by val mIoU, last)"),
               ("run/log.jsonl", "per-epoch loss, lr, throughput, val metrics"),
               ("metrics.json", "validation metrics of best.pt"),
               (cm_png.name, "confusion matrix"),
               (pred_json.name, "per-detection predictions, RadarScenes viewer format")]
    listing += [(str(p.relative_to(out)), "ground truth | prediction") for p in pngs]
    width = max(len(a) for a, _ in listing)
    for a, b in listing:
        print(f"  {a:<{width}}  {b}")
    print(f"next: grt eval --data {data_root} --checkpoint {out / 'run' / 'best.pt'} --split val")
    return 0


def cmd_export(args) -> int:
    from .export import run_export

    return run_export(args)


_COMMANDS = {"export": cmd_export, "train": cmd_train, "eval": cmd_eval, "predict": cmd_predict, "demo": cmd_demo, "synth": cmd_synth}


def _first_line(exc: BaseException) -> str:
    """The line of ``exc``'s message to print.  An error of a DataLoader worker reaches the main
    process as "Caught X in DataLoader worker process N." followed by the worker's traceback,
    whose last line holds the message that names the file: that line is kept, with the worker."""
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    if lines[0].startswith("Caught ") and "DataLoader worker" in lines[0] and len(lines) > 1:
        last = re.sub(r"^(?:\w+\.)+(?=\w+: )", "", lines[-1].strip())  # the class without its module path
        return f"{last} (in {lines[0].split(' in ', 1)[1].rstrip('.')})"
    return lines[0]


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .checkpoint import CheckpointError
    from .runs import DataError

    try:
        return _COMMANDS[args.command](args)
    except (DataError, CheckpointError, OSError, ValueError, RuntimeError) as exc:  # OSError: a path that
        # exists as a file, a missing or read-only folder, a full disk
        if os.environ.get("GRT_DEBUG"):
            raise
        msg = _first_line(exc)
        hint = "" if isinstance(exc, (DataError, CheckpointError)) else " (GRT_DEBUG=1 shows the traceback)"
        print(f"grt {args.command}: error: {msg}{hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"grt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
