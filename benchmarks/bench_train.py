"""End-to-end throughput of the ``grt train`` path on synthetic data.

Builds the real :class:`grt.train.Trainer` (its loader, augmentation, model,
fused optimiser and step) and measures on one device:

* ``train``: clouds/s of :meth:`Trainer.train_epoch`, loading included (the
  figure ``grt train`` logs as ``train_clouds_per_s``), after a warm-up epoch;
* ``step``: clouds/s of :meth:`Trainer.train_step` alone, on batches already
  loaded (and pinned), the device synchronised at the end;
* ``loader``: clouds/s of the training DataLoader alone (workers, augmentation,
  collate, pinning), no step;
* ``wait``: the fraction of an epoch's wall time the loop spends blocked on
  the next batch (the loading cost a step sees; target <= 15% at batch 32).

With ``--profile`` it prints torch.profiler's top operators of a few steps.
The device name is printed; on the CPU also the rate of a float32 ``2048^3``
product before and after the step measurement (a shared or virtual machine's
throughput moves by a third within an hour: read the step time against it).  Examples::

    python benchmarks/bench_train.py --quick                         # GPU: under ~2 min on an H100
    python benchmarks/bench_train.py --quick --compile --tf32 --cache
    python benchmarks/bench_train.py --quick --compile --compile-mode reduce-overhead --bucket-points 1024
    python benchmarks/bench_train.py --device cpu --quick --widths 16,32,48,64,96 --batch-size 8
    python benchmarks/bench_train.py --device cpu --step-only --steps 3 --profile   # the CPU step, batch 32
    python benchmarks/bench_train.py --device cpu --data SYN --limit 320 --run-epochs 3   # steps inside real epochs
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import cpu_gemm_rate, device_name, write_json  # noqa: E402
from bench_loader import cpu_name, load_avg, synthetic_set  # noqa: E402

from grt import distributed as gdist  # noqa: E402
from grt.config import TrainConfig  # noqa: E402
from grt.nn.model import ModelConfig  # noqa: E402
from grt.runs import open_split, resolve_device  # noqa: E402
from grt.train import Trainer, _EpochMeter  # noqa: E402


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_trainer(args, out: Path, epochs: int = 1000, val_limit: int | None = None) -> Trainer:
    cfg = TrainConfig(data="", out=str(out), epochs=epochs, batch_size=args.batch_size, device=args.device,
                      workers=args.workers, cache=args.cache, compile=args.compile, tf32=args.tf32,
                      compile_mode=args.compile_mode, bucket_points=args.bucket_points,
                      cuda_graphs=args.cuda_graphs, amp=args.amp, overwrite=True, progress=False, quiet=True,
                      log_every=args.log_every,
                      model=ModelConfig(widths=args.widths))
    device = resolve_device(cfg.device)
    train_set = open_split(args.data, "train", cfg.features, limit=args.limit)
    val_set = open_split(args.data, "val", cfg.features, limit=val_limit) if val_limit else None
    return Trainer(cfg, gdist.DistInfo(), device, train_set, val_set)


def run_epochs(args, out: Path) -> list[dict]:
    """``--run-epochs E``: ``Trainer.run`` for E epochs with validation after each (what
    ``grt train`` does), every ``train_step`` timed on its own with its page faults and CPU
    seconds (``getrusage`` of this process: the loader's workers are not counted).  The figures
    a replayed step hides: each batch has its own point count, and validation runs between the
    epochs."""
    import resource

    tr = make_trainer(args, out, epochs=args.run_epochs, val_limit=args.limit_val)
    steps = []
    plain = tr.train_step

    def timed(packed, meter):
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        plain(packed, meter)
        sync(tr.device)
        t1, r1 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
        steps.append((t1 - t0, r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime, r1.ru_minflt - r0.ru_minflt))

    tr.train_step = timed
    print(f"device: {device_name(tr.device)}; CPU {cpu_name()}, {os.cpu_count()} cores; torch {torch.__version__}; "
          f"threads {torch.get_num_threads()}; load average {load_avg()}")
    print(f"{args.run_epochs} epochs of {len(tr.train_set)} training clouds ({tr.steps_per_epoch} steps), "
          f"validation on {len(tr.val_set) if tr.val_set is not None else 0} clouds after each; batch "
          f"{args.batch_size}, widths {args.widths}, workers {tr.workers}, amp {args.amp}")
    try:
        tr.run()
    finally:
        tr.close()
    rows, n = [], tr.steps_per_epoch
    for e in range(0, len(steps), n):
        ep = steps[e:e + n]
        row = {"epoch": e // n + 1, "steps": len(ep), "step_ms_median": 1e3 * statistics.median(s[0] for s in ep),
               "user_s": sum(s[1] for s in ep), "sys_s": sum(s[2] for s in ep),
               "faults_per_step": sum(s[3] for s in ep) / len(ep)}
        rows.append(row)
        print(f"epoch {row['epoch']}: median step {row['step_ms_median']:.0f} ms; per epoch's steps: user "
              f"{row['user_s']:.1f} s, kernel {row['sys_s']:.1f} s, {row['faults_per_step']:,.0f} page faults "
              f"per step")
    return rows


def loader_alone(tr: Trainer) -> float:
    tr.sampler.set_epoch(1)
    t, clouds = time.perf_counter(), 0
    for packed in tr.train_loader:
        clouds += _EpochMeter.real_counts(packed.unpack())[0]
    return clouds / (time.perf_counter() - t)


def step_alone(tr: Trainer, steps: int) -> tuple[float, float]:
    """(clouds/s over ``steps`` steps, median ms of one step) on batches already loaded.

    On the GPU the per-step time is the total over the steps divided by their number (steps are
    queued without a sync); on the CPU each step is timed on its own and the median is the
    figure to read on a shared machine."""
    tr.sampler.set_epoch(2)
    batches = []
    for packed in tr.train_loader:
        batches.append(packed)
        if len(batches) == min(8, steps):
            break
    tr.ddp.train()
    meter = _EpochMeter(tr.device, 0)
    # warm-up (and compilation) on every batch: each size is seen once (the CPU allocator's heap
    # then holds them), and the loader's workers finish their prefetch before the timing starts
    for b in batches:
        tr.train_step(b, meter)
    meter.flush()
    sync(tr.device)
    t, clouds0, each = time.perf_counter(), meter.clouds, []
    for k in range(steps):
        b = batches[k % len(batches)]
        t_step = time.perf_counter()
        tr.train_step(b, meter)
        if len(meter.pending) >= tr.cfg.log_every:
            meter.flush()
        if tr.device.type != "cuda":
            each.append(time.perf_counter() - t_step)
    meter.flush()
    sync(tr.device)
    total = time.perf_counter() - t
    clouds = meter.clouds - clouds0  # the real clouds (a size bucket's filler is not counted)
    return clouds / total, 1e3 * (statistics.median(each) if each else total / steps)


def real_epoch(tr: Trainer) -> float:
    """Clouds/s of one :meth:`Trainer.train_epoch` (then the position moves to the next epoch)."""
    meter = tr.train_epoch()
    tr.state.epoch, tr.state.step_in_epoch = tr.state.epoch + 1, 0
    return meter.clouds / meter.seconds


def waiting_fraction(tr: Trainer) -> tuple[float, float]:
    """(share of the epoch's wall time blocked on the loader, clouds/s) of one instrumented epoch."""
    tr.sampler.set_epoch(3)
    tr.ddp.train()
    meter = _EpochMeter(tr.device, 0)
    it = iter(tr.train_loader)
    t0 = time.perf_counter()
    wait = 0.0
    while True:
        t = time.perf_counter()
        try:
            packed = next(it)
        except StopIteration:
            break
        wait += time.perf_counter() - t
        tr.train_step(packed, meter)
        if len(meter.pending) >= tr.cfg.log_every:
            meter.flush()
    meter.flush()
    sync(tr.device)
    total = time.perf_counter() - t0
    return wait / total, meter.clouds / total


def profile_steps(tr: Trainer, steps: int) -> None:
    from torch.profiler import ProfilerActivity, profile

    tr.sampler.set_epoch(4)
    batches = [b for _, b in zip(range(steps), tr.train_loader)]
    meter = _EpochMeter(tr.device, 0)
    for b in batches:  # warm-up on every batch: no first-call work (CUDA graph recording) profiled
        tr.train_step(b, meter)
    meter.flush()
    sync(tr.device)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if tr.device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        for b in batches:
            tr.train_step(b, meter)
        meter.flush()
        sync(tr.device)
    keys = ["self_cuda_time_total", "self_cpu_time_total"] if tr.device.type == "cuda" else ["self_cpu_time_total"]
    for key in keys:  # on the GPU also the host side, where a graph-replayed step spends its time
        print(f"top operators of {len(batches)} steps by {key}:")
        print(prof.key_averages().table(sort_by=key, row_limit=20))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="synthetic (or RadarScenes) root; default: generate one")
    ap.add_argument("--sequences", type=int, default=16, help="sequences to generate (default: %(default)s)")
    ap.add_argument("--quick", action="store_true", help="8 sequences, fewer steps (GPU: under ~2 min)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--widths", default="32,64,128,256,512", help="model widths (default: the paper's)")
    ap.add_argument("--workers", default="auto")
    ap.add_argument("--cache", action="store_true")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode of --compile (grt train's)")
    ap.add_argument("--bucket-points", type=int, default=0,
                    help="grt train --bucket-points: pad batches to size buckets (0: off)")
    ap.add_argument("--cuda-graphs", action="store_true",
                    help="grt train --cuda-graphs: each bucket's step replayed as a CUDA graph (needs --bucket-points)")
    ap.add_argument("--tf32", action="store_true")
    ap.add_argument("--amp", action="store_true", help="bf16 autocast")
    ap.add_argument("--log-every", type=int, default=50)
    ap.add_argument("--limit", type=int, default=None, help="training clouds used (default: all)")
    ap.add_argument("--steps", type=int, default=None, help="steps of the step-alone measurement")
    ap.add_argument("--step-only", action="store_true", help="only the step-alone measurement")
    ap.add_argument("--profile", action="store_true", help="torch.profiler top operators of a few steps")
    ap.add_argument("--run-epochs", type=int, default=None, metavar="E",
                    help="only: E real epochs (Trainer.run, validation after each), each step timed with its "
                         "page faults and kernel time")
    ap.add_argument("--limit-val", type=int, default=32, help="validation clouds of --run-epochs (default: %(default)s)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    args.widths = tuple(int(w) for w in args.widths.split(","))
    args.workers = args.workers if args.workers == "auto" else int(args.workers)
    if args.quick:
        args.sequences = min(args.sequences, 8)
    tmp = tempfile.TemporaryDirectory(prefix="grt_bench_train_")
    if args.data is None:
        args.data = str(synthetic_set(Path(tmp.name) / "data", args.sequences))
    if args.run_epochs:
        rows = run_epochs(args, Path(tmp.name) / "run")
        if args.json:
            write_json(args.json, rows, {"cpu": cpu_name(), "cores": os.cpu_count(), "load_average": load_avg()})
        return 0
    tr = make_trainer(args, Path(tmp.name) / "run")
    dev = tr.device
    steps = args.steps or (30 if args.quick else 100) if dev.type == "cuda" else (args.steps or 5)
    print(f"device: {device_name(dev)}; CPU {cpu_name()}, {os.cpu_count()} cores; torch {torch.__version__}; "
          f"threads {torch.get_num_threads()}; load average {load_avg()}")
    print(f"data: {len(tr.train_set)} training clouds, batch {args.batch_size}, widths {args.widths}; workers "
          f"{tr.workers}, cache {args.cache}, compile {args.compile} ({args.compile_mode}), buckets "
          f"{args.bucket_points}, CUDA graphs {args.cuda_graphs}, tf32 {args.tf32}, amp {args.amp}")
    row = {"device": device_name(dev), "batch_size": args.batch_size, "workers": tr.workers, "cache": args.cache,
           "compile": args.compile, "compile_mode": args.compile_mode, "bucket_points": args.bucket_points,
           "cuda_graphs": args.cuda_graphs, "tf32": args.tf32, "amp": args.amp, "num_train": len(tr.train_set)}
    try:
        if dev.type == "cpu":  # the machine's state: a step time on a shared CPU is read against it
            row["gemm_gflops_before"] = cpu_gemm_rate()
        rate, step_ms = step_alone(tr, steps)
        row["step_clouds_per_s"], row["step_ms_median"] = rate, step_ms
        median = f", median step {step_ms:.1f} ms" if dev.type != "cuda" else ""
        print(f"step alone: {rate:,.0f} clouds/s ({1e3 * args.batch_size / rate:.1f} ms per step of "
              f"{args.batch_size} clouds, {steps} steps{median})")
        if dev.type == "cpu":
            row["gemm_gflops_after"] = cpu_gemm_rate()
            print(f"float32 GEMM 2048^3 on this CPU: {row['gemm_gflops_before']:.0f} GFLOP/s before the steps, "
                  f"{row['gemm_gflops_after']:.0f} after")
        if not args.step_only:
            row["loader_clouds_per_s"] = loader_alone(tr)
            print(f"loader alone: {row['loader_clouds_per_s']:,.0f} clouds/s")
            real_epoch(tr)  # warm-up epoch of the real loop
            row["train_clouds_per_s"] = real_epoch(tr)
            print(f"grt train (train_epoch, loading included): {row['train_clouds_per_s']:,.0f} clouds/s")
            row["wait_fraction"], e2e = waiting_fraction(tr)
            print(f"instrumented epoch: {e2e:,.0f} clouds/s, {100 * row['wait_fraction']:.1f}% of the wall time "
                  f"waiting on data")
        if args.profile:
            profile_steps(tr, 3)
    finally:
        tr.close()
    if args.json:
        write_json(args.json, [row], {"cpu": cpu_name(), "cores": os.cpu_count(), "load_average": load_avg()})
    print(f"load average after: {load_avg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
