"""Profile of the Gaussian Radar Transformer at radar batch size (torch.profiler).

Cases, each profiled over ``--steps`` back-to-back calls after a warm-up:

* ``train_b32``: one training step (forward + cross-entropy + backward, and an
  AdamW step with ``--optimizer``) of a seeded batch of 32 random clouds of
  300-900 points (~19k points);
* ``infer_b32``: the eval forward (``no_grad``) of that batch;
* ``train_1`` / ``infer_1``: the same on one 600-point cloud.

Each case runs as a user calls it (``sync``: the model reads its per-level
sample counts from the device) and with ``num_samples=model.sample_counts(offset)``
precomputed (``given``: no host sync needed); ``--num-samples`` picks.
``--compiled`` adds ``compiled`` (training: ``torch.compile(model)``, counts
given; inference: ``grt.predictor.CompiledForward``, the fullgraph-compiled
eval forward of ``grt eval`` and ``grt.Predictor``) and, on CUDA, ``graph``
(inference only: that compiled forward captured in a CUDA graph and replayed,
as ``grt.Predictor`` runs it).  Compilation happens in the warm-up and is
printed, not profiled.  ``--graphs`` adds ``eager-graph`` on CUDA: the eager cases with the
counts given, each captured in a CUDA graph and replayed (the eval forward as ``grt.Predictor``
replays it, the training step as ``grt train --cuda-graphs`` does, without the optimiser);
inside a replay the GPU-busy time is the figure that counts, and the two streams of the eval
forward (``grt.nn.streams``) can overlap, so the summed kernel time may exceed it.

Per case and step it reports: the wall time without the profiler and inside
it, the GPU-busy time (union of kernel / memcpy / memset intervals on the
device), the summed kernel time, the kernel count, host syncs (the runtime's
``cudaStreamSynchronize`` / ``cudaEventSynchronize`` / ``cudaDeviceSynchronize``
/ synchronous ``cudaMemcpy`` calls, less the harness's one closing
``cudaDeviceSynchronize``) and device->host copies, then the top kernels by
device time and the top CPU-side ops by self time.  Works on the CPU too
(wall time and CPU ops only).

    python benchmarks/profile_model.py --json profile.json
    python benchmarks/profile_model.py --device cpu --steps 1 --cases infer_1
    python benchmarks/profile_model.py --quick --compiled --num-samples given
    python benchmarks/profile_model.py --quick --graphs --num-samples given --cases train_b32 infer_b32 infer_1
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
import time
from collections import defaultdict

import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import grt  # noqa: E402
from grt.graphs import capture  # noqa: E402
from grt.nn import TABLE_II, GaussianRadarTransformer  # noqa: E402
from grt.predictor import CompiledForward  # noqa: E402

from _common import device_name, host_setup, print_table, radar_batch, write_json  # noqa: E402

CASES = ("train_b32", "infer_b32", "train_1", "infer_1")
GPU_CATEGORIES = ("kernel", "gpu_memcpy", "gpu_memset")
SYNC_CALLS = ("cudaStreamSynchronize", "cudaEventSynchronize", "cudaDeviceSynchronize", "cudaMemcpy",
              "cuStreamSynchronize", "cuEventSynchronize", "cuCtxSynchronize")
SUMMARY_COLUMNS = ["case", "samples", "wall_ms", "prof_wall_ms", "gpu_busy_ms", "busy_pct", "kernel_ms",
                   "kernels", "syncs", "dtoh"]


def short_name(name: str, width: int = 96) -> str:
    """A kernel or op name without ``void``, argument list and deep template arguments, cut to ``width``."""
    name = re.sub(r"^void ", "", name)
    name = name.split("(", 1)[0] if not name.startswith("(") else name
    while True:  # collapse the innermost template argument lists until it is short enough
        shorter = re.sub(r"<(?:[^<>]|<>)*>", "<>", name)
        if shorter == name or len(name) <= width:
            break
        name = shorter
    return name if len(name) <= width else name[: width - 3] + "..."


def interval_union(spans: list[tuple[float, float]]) -> float:
    """Total length covered by the ``(start, end)`` intervals."""
    total, cur_start, cur_end = 0.0, None, None
    for start, end in sorted(spans):
        if cur_end is None or start > cur_end:
            if cur_end is not None:
                total += cur_end - cur_start
            cur_start, cur_end = start, end
        else:
            cur_end = max(cur_end, end)
    return total + (cur_end - cur_start if cur_end is not None else 0.0)


def trace_events(prof, keep_path: str | None) -> list[dict]:
    """The complete ('X') events of the profiler's Chrome trace (kept gzipped at ``keep_path`` if given)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "trace.json")
        prof.export_chrome_trace(path)
        with open(path) as f:
            events = json.load(f)["traceEvents"]
        if keep_path:
            with open(path, "rb") as src, gzip.open(keep_path, "wb") as dst:
                shutil.copyfileobj(src, dst)
    return [e for e in events if e.get("ph") == "X"]


def gpu_summary(events: list[dict], steps: int, top: int) -> dict:
    """Busy time, kernel count and time, syncs and device->host copies per step, and the top kernels."""
    gpu = [e for e in events if e.get("cat") in GPU_CATEGORIES]
    kernels = [e for e in gpu if e["cat"] == "kernel"]
    runtime = [e for e in events if e.get("cat") in ("cuda_runtime", "cuda_driver")]
    sync_counts = defaultdict(int)
    for e in runtime:
        if e["name"] in SYNC_CALLS:
            sync_counts[e["name"]] += 1
    sync_counts["cudaDeviceSynchronize"] -= 1  # the harness's own closing synchronize
    dtoh = sum(1 for e in gpu if e["cat"] == "gpu_memcpy" and "DtoH" in e["name"])
    by_kernel = defaultdict(lambda: [0, 0.0])
    for e in kernels:
        by_kernel[e["name"]][0] += 1
        by_kernel[e["name"]][1] += e["dur"]
    top_kernels = [
        dict(name=short_name(n), calls=c / steps, ms=us / steps / 1e3)
        for n, (c, us) in sorted(by_kernel.items(), key=lambda kv: -kv[1][1])[:top]
    ]
    return dict(
        gpu_busy_ms=interval_union([(e["ts"], e["ts"] + e["dur"]) for e in gpu]) / steps / 1e3,
        kernel_ms=sum(e["dur"] for e in kernels) / steps / 1e3,
        kernels=len(kernels) / steps,
        syncs=sum(max(v, 0) for v in sync_counts.values()) / steps,
        sync_calls={k: v / steps for k, v in sync_counts.items() if v > 0},
        dtoh=dtoh / steps,
        top_kernels=top_kernels,
    )


def cpu_summary(prof, steps: int, top: int) -> list[dict]:
    """The ``top`` CPU-side ops (ATen ops, runtime calls, Python-level functions) by self time per step."""
    averages = sorted(prof.key_averages(), key=lambda a: -a.self_cpu_time_total)[:top]
    return [dict(name=short_name(a.key), calls=a.count / steps, self_ms=a.self_cpu_time_total / steps / 1e3,
                 total_ms=a.cpu_time_total / steps / 1e3) for a in averages]


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def wall_ms(fn, device: torch.device, steps: int) -> float:
    """Milliseconds per call of ``steps`` back-to-back calls of ``fn``, one synchronize at the end."""
    synchronize(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    synchronize(device)
    return (time.perf_counter() - t0) * 1e3 / steps


def profile_case(fn, device: torch.device, steps: int, warmup: int, top: int, trace_path: str | None) -> dict:
    """Warms ``fn`` up, times it, profiles ``steps`` calls and summarises the trace."""
    for _ in range(warmup):
        fn()
    row = dict(wall_ms=min(wall_ms(fn, device, steps) for _ in range(3)))
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    synchronize(device)
    with profile(activities=activities) as prof:
        row["prof_wall_ms"] = wall_ms(fn, device, steps)
    if device.type == "cuda":
        row.update(gpu_summary(trace_events(prof, trace_path), steps, top))
        row["busy_pct"] = 100.0 * row["gpu_busy_ms"] / row["prof_wall_ms"]
    row["top_cpu_ops"] = cpu_summary(prof, steps, top)
    return row


def case_fns(model, batch, single, optimizer, amp: torch.dtype | None, device: torch.device, given: bool,
             net=None, infer=None) -> dict:
    """The callables of every case; ``given`` passes the precomputed sample counts as ``num_samples``;
    training runs ``net`` (default: the model), inference ``infer(points, features, offset, kwargs)``
    (default: ``net``)."""
    autocast = (lambda: torch.autocast(device.type, dtype=amp)) if amp else contextlib.nullcontext
    net = model if net is None else net
    if infer is None:
        def infer(points, features, offset, kwargs):
            return net(points, features, offset, **kwargs)

    def make(data, train: bool):
        points, features, offset, labels = data
        kwargs = dict(num_samples=model.sample_counts(offset)) if given else {}

        def train_step():
            model.train()
            model.zero_grad(set_to_none=True)
            with autocast():
                logits = net(points, features, offset, **kwargs)
            F.cross_entropy(logits.float(), labels).backward()
            if optimizer is not None:
                optimizer.step()

        @torch.no_grad()
        def forward():
            model.eval()
            with autocast():
                return infer(points, features, offset, kwargs)

        return train_step if train else forward

    return {"train_b32": make(batch, True), "infer_b32": make(batch, False),
            "train_1": make(single, True), "infer_1": make(single, False)}


def compiled_fns(model, batch, single, optimizer, amp, device) -> dict:
    """The ``compiled`` variant: ``torch.compile(model)`` steps, ``CompiledForward`` inference."""
    forward = CompiledForward(model, compile=True)
    return case_fns(model, batch, single, optimizer, amp, device, given=True, net=torch.compile(model),
                    infer=lambda p, f, o, kwargs: forward(p, f, o, kwargs["num_samples"]))


def graphed_fns(fns: dict, cases: list[str]) -> dict:
    """A ``graph`` variant: each of the ``cases`` of ``fns`` captured in a CUDA graph
    (``grt.graphs.capture``: a warm-up on a side stream, then the recording), replayed per call."""
    return {case: capture(fns[case], warmup=3)[0].replay for case in cases}


def print_details(row: dict) -> None:
    label = f"{row['case']} ({row['samples']})"
    if "top_kernels" in row:
        sync_calls = ", ".join(f"{k} {v:g}" for k, v in row["sync_calls"].items()) or "none"
        print(f"\n{label}: top kernels per step (host syncs per step: {sync_calls})")
        print_table(row["top_kernels"], ["ms", "calls", "name"])
    print(f"\n{label}: top CPU-side ops per step (self time)")
    print_table(row["top_cpu_ops"], ["self_ms", "total_ms", "calls", "name"])


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--config", default="E", choices=sorted(TABLE_II), help="Table II configuration (E: the GRT)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--min-points", type=int, default=300)
    ap.add_argument("--max-points", type=int, default=900)
    ap.add_argument("--single-points", type=int, default=600)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--num-samples", default="both", choices=("sync", "given", "both"),
                    help="sync: the model reads its sample counts; given: passed as num_samples")
    ap.add_argument("--compiled", action="store_true",
                    help="add the compiled variant (and, on CUDA, the CUDA graph of the compiled inference)")
    ap.add_argument("--graphs", action="store_true",
                    help="on CUDA, add eager-graph: the eager cases (counts given) captured in CUDA graphs and "
                         "replayed, as grt.Predictor and grt train --cuda-graphs run them")
    ap.add_argument("--steps", type=int, default=5, help="profiled calls per case")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--top", type=int, default=12, help="kernels and CPU ops listed per case")
    ap.add_argument("--optimizer", action="store_true", help="include an AdamW step in the training step")
    ap.add_argument("--amp", default=None, choices=("bf16", "fp16"), help="autocast dtype")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--quick", action="store_true", help="2 profiled steps, 2 warm-up calls")
    ap.add_argument("--trace-dir", default=None, help="keep each case's Chrome trace here (gzipped)")
    ap.add_argument("--json", default=None, help="write the rows and meta to this file")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.warmup = 2, 2
    if args.steps < 1 or args.warmup < 0 or args.top < 1:
        ap.error("--steps and --top must be >= 1, --warmup >= 0")
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    host_setup(device)  # the CPU: grt train's tuned heap, for every implementation alike
    name = device_name(device)
    amp = {"bf16": torch.bfloat16, "fp16": torch.float16, None: None}[args.amp]
    torch.manual_seed(0)
    model = GaussianRadarTransformer(**TABLE_II[args.config]).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4) if args.optimizer else None
    batch = radar_batch(args.batch, args.min_points, args.max_points, device)
    single = radar_batch(1, args.single_points, args.single_points, device, seed=1)
    print(f"device: {name}   torch {torch.__version__}   grt {grt.__version__}   config {args.config}   "
          f"batch {args.batch} clouds / {batch[0].shape[0]} points   single {single[0].shape[0]} points   "
          f"amp {args.amp or 'off'}   optimizer {'AdamW' if optimizer else 'none'}", flush=True)
    if args.trace_dir:
        os.makedirs(args.trace_dir, exist_ok=True)

    rows = []
    variants = ["sync", "given"] if args.num_samples == "both" else [args.num_samples]
    if args.compiled:
        variants += ["compiled", "graph"] if device.type == "cuda" else ["compiled"]
    if args.graphs and device.type == "cuda":
        variants.append("eager-graph")
    for variant in variants:
        t0 = time.perf_counter()
        if variant == "compiled":
            fns = compiled = compiled_fns(model, batch, single, optimizer, amp, device)
        elif variant == "graph":  # after "compiled", whose first calls compiled the forward
            fns = graphed_fns(compiled, [c for c in args.cases if c.startswith("infer")])
            print(f"  graph capture {time.perf_counter() - t0:.1f} s", flush=True)
        elif variant == "eager-graph":
            given = case_fns(model, batch, single, optimizer, amp, device, given=True)
            fns = graphed_fns(given, [c for c in args.cases if optimizer is None or c.startswith("infer")])
            print(f"  eager graph capture {time.perf_counter() - t0:.1f} s", flush=True)
        else:
            fns = case_fns(model, batch, single, optimizer, amp, device, given=variant == "given")
        for case in (c for c in args.cases if c in fns):
            t0 = time.perf_counter()
            fns[case]()  # the first call (compilation in the compiled variant), outside the profile
            if variant == "compiled":
                print(f"  {case:10s} {variant:8s} first call (compile) {time.perf_counter() - t0:.1f} s", flush=True)
            trace = os.path.join(args.trace_dir, f"{case}_{variant}.json.gz") if args.trace_dir else None
            row = dict(case=case, samples=variant, device=name,
                       **profile_case(fns[case], device, args.steps, args.warmup, args.top, trace))
            rows.append(row)
            print(f"  {case:10s} {variant:8s} wall {row['wall_ms']:8.3f} ms" +
                  (f"   busy {row['gpu_busy_ms']:7.3f} ms   {row['kernels']:6.0f} kernels   "
                   f"{row['syncs']:g} syncs" if "kernels" in row else ""), flush=True)

    print()
    print_table(rows, SUMMARY_COLUMNS)
    for row in rows:
        print_details(row)
    print(f"\ndevice: {name}")
    if args.json:
        meta = dict(device=name, config=args.config, batch=args.batch, batch_points=int(batch[0].shape[0]),
                    single_points=int(single[0].shape[0]), steps=args.steps, amp=args.amp,
                    optimizer=bool(optimizer), grt=grt.__version__)
        write_json(args.json, rows, meta)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
