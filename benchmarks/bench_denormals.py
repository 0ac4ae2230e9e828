"""What subnormal floats cost the CPU training step, and what flushing them (grt.denormals) gains.

Two measurements on the paper's network (config E) and a seeded batch of 32 random clouds of
300-900 points, in one process:

* ``step``: forward + cross-entropy + backward of the batch (no optimiser step, so every call
  does the same work), with subnormals flushed to zero in every thread
  (``grt.denormals.flush_denormals(True)``) and kept, the two alternated call by call (the order
  swapped every round) so both see the same machine; median of ``--rounds`` calls each, for fp32
  and (``--amp``) bf16 autocast;
* ``gemm``: the backward's largest GEMMs (every ``aten::mm`` of at least ``--min-gflop`` GFLOP,
  caught as the step runs), timed on their real operands -- which hold the step's subnormal
  gradients -- against the same operands with the subnormal entries replaced by zeros, and on
  the real operands with flushing on: GFLOP/s of each, and the operands' subnormal share;
* ``trainer`` (with ``--data ROOT``): :meth:`grt.train.Trainer.train_step` -- augmentation, the
  loss, AdamW -- on ``--batches`` real batches of 32 clouds (after a warm-up step on each), each
  batch stepped with flushing on and off in turn, the order swapped every step, ``--rounds`` times
  over; the median of each and of the per-batch ratio.

The CPU model and thread count are printed.  Example::

    OMP_NUM_THREADS=2 python benchmarks/bench_denormals.py --rounds 8 --amp
    OMP_NUM_THREADS=2 python benchmarks/bench_denormals.py --data SYN --no-gemm --rounds 3
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import device_name, median, radar_batch, write_json  # noqa: E402
from bench_loader import cpu_name  # noqa: E402
from profile_model import TABLE_II, case_fns  # noqa: E402

import grt.host_memory as host_memory  # noqa: E402
from grt.denormals import flush_denormals  # noqa: E402
from grt.nn import GaussianRadarTransformer  # noqa: E402

TINY = torch.finfo(torch.float32).tiny


def subnormal_share(t: torch.Tensor) -> float:
    return float(((t != 0) & (t.abs() < TINY)).float().mean())


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def step_ab(fn, rounds: int) -> dict:
    """Median seconds of ``fn`` with subnormals flushed and kept, alternated."""
    fn()
    times = {True: [], False: []}
    for r in range(rounds):
        for on in (True, False) if r % 2 == 0 else (False, True):
            flush_denormals(on)
            times[on].append(timed(fn))
    flush_denormals(False)
    return dict(flushed_s=median(times[True]), kept_s=median(times[False]),
                flushed_all=times[True], kept_all=times[False])


class _CatchGemms(TorchDispatchMode):
    def __init__(self, min_flop: float):
        super().__init__()
        self.min_flop, self.caught = min_flop, []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.mm.default:
            a, b = args[0], args[1]
            if 2.0 * a.shape[0] * a.shape[1] * b.shape[1] >= self.min_flop:
                self.caught.append((a, b))
        return func(*args, **(kwargs or {}))


def gemm_rows(fn, min_gflop: float, reps: int) -> list[dict]:
    flush_denormals(False)
    with _CatchGemms(min_gflop * 1e9) as catch:
        fn()
    rows = []
    for a, b in catch.caught:
        flush_denormals(False)  # the shares and the zeroed copy read the subnormals as they are
        gflop = 2.0 * a.shape[0] * a.shape[1] * b.shape[1] / 1e9
        zeroed = torch.where(a.abs() < TINY, torch.zeros_like(a), a)
        zeroed = zeroed if zeroed.stride() == a.stride() else zeroed.t().contiguous().t()  # a's layout

        def rate(x, flush):
            flush_denormals(flush)
            x.mm(b)
            return gflop / median([timed(lambda: x.mm(b)) for _ in range(reps)])

        rows.append(dict(a=list(a.shape), a_transposed=not a.is_contiguous(), b=list(b.shape), gflop=gflop,
                         subnormal_a=subnormal_share(a), subnormal_b=subnormal_share(b),
                         real_gflops=rate(a, False), zeroed_gflops=rate(zeroed, False),
                         real_flushed_gflops=rate(a, True)))
    flush_denormals(False)
    return rows


def trainer_ab(data: str, limit: int, nbatch: int, rounds: int) -> dict:
    """Median seconds of the Trainer's step on real batches, flushed and kept, alternated per step."""
    import tempfile
    from pathlib import Path

    from bench_train import _EpochMeter, make_trainer

    opts = argparse.Namespace(batch_size=32, device="cpu", workers=0, cache=False, compile=False, tf32=False,
                              amp=False, log_every=50, widths=(32, 64, 128, 256, 512), data=data, limit=limit)
    with tempfile.TemporaryDirectory(prefix="grt_bench_denormals_") as tmp:
        tr = make_trainer(opts, Path(tmp) / "run")
        try:
            tr.sampler.set_epoch(1)
            batches = [b for _, b in zip(range(nbatch), tr.train_loader)]
            tr.ddp.train()
            meter = _EpochMeter(tr.device, 0)

            def step(b):
                tr.train_step(b, meter)
                meter.flush()

            for b in batches:
                step(b)
            times, order = {True: [], False: []}, (True, False)
            for _ in range(rounds):
                for b in batches:
                    for on in order:
                        flush_denormals(on)
                        times[on].append(timed(lambda: step(b)))
                    order = order[::-1]
        finally:
            flush_denormals(False)
            tr.close()
    ratio = median([k / f for f, k in zip(times[True], times[False])])
    return dict(flushed_s=median(times[True]), kept_s=median(times[False]), ratio=ratio, steps=len(times[True]))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=8, help="calls per setting of the step (default: %(default)s)")
    ap.add_argument("--amp", action="store_true", help="also the bf16 autocast step")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--min-gflop", type=float, default=2.0, help="GEMMs caught, at least this many GFLOP")
    ap.add_argument("--reps", type=int, default=5, help="timed calls of each GEMM (default: %(default)s)")
    ap.add_argument("--no-gemm", action="store_true", help="no GEMM measurement")
    ap.add_argument("--data", default=None, help="also the Trainer's step on this synthetic (or RadarScenes) root")
    ap.add_argument("--limit", type=int, default=192, help="training clouds opened with --data (default: %(default)s)")
    ap.add_argument("--batches", type=int, default=6, help="batches of the Trainer measurement (default: %(default)s)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.reps < 1:
        ap.error("--rounds and --reps must be >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    host_memory.tune_cpu_allocator()  # as grt train does on the CPU: no page faults in the timings
    device = torch.device("cpu")
    torch.manual_seed(0)
    model = GaussianRadarTransformer(**TABLE_II["E"])
    batch = radar_batch(32, 300, 900, device)
    print(f"device: {device_name(device)}; CPU {cpu_name()}; threads {torch.get_num_threads()}; torch "
          f"{torch.__version__}; batch 32 clouds / {batch[0].shape[0]} points; config E", flush=True)
    rows = []
    for amp in [None] + ([torch.bfloat16] if args.amp else []):
        fn = case_fns(model, batch, batch, None, amp, device, given=True)["train_b32"]
        r = step_ab(fn, args.rounds)
        label = "bf16" if amp else "fp32"
        rows.append(dict(kind="step", dtype=label, **r))
        print(f"step {label}: flushed {r['flushed_s']:.3f} s, kept {r['kept_s']:.3f} s "
              f"(x{r['kept_s'] / r['flushed_s']:.2f}); median of {args.rounds} alternated calls each", flush=True)
    if args.data:
        r = trainer_ab(args.data, args.limit, args.batches, args.rounds)
        rows.append(dict(kind="trainer", dtype="fp32", **r))
        print(f"Trainer.train_step fp32 on {args.data}: flushed {r['flushed_s']:.3f} s, kept {r['kept_s']:.3f} s; "
              f"per-batch ratio kept/flushed {r['ratio']:.3f} (median of {r['steps']} steps each)", flush=True)
    if not args.no_gemm:
        fn = case_fns(model, batch, batch, None, None, device, given=True)["train_b32"]
        print("backward GEMMs of the fp32 step (GFLOP/s): real operands, subnormals zeroed, real with flushing")
        for g in gemm_rows(fn, args.min_gflop, args.reps):
            rows.append(dict(kind="gemm", **g))
            a = f"{tuple(g['a'])}{'^T' if g['a_transposed'] else ''}"
            print(f"  {a:>20s} @ {tuple(g['b'])!s:14s} subnormal {100 * g['subnormal_a']:.2f}% of a: "
                  f"{g['real_gflops']:6.0f}  {g['zeroed_gflops']:6.0f}  {g['real_flushed_gflops']:6.0f}", flush=True)
    print(f"device: {device_name(device)}; CPU {cpu_name()}")
    if args.json:
        write_json(args.json, rows, dict(cpu=cpu_name(), threads=torch.get_num_threads()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
