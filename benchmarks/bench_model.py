"""Benchmark of the full Gaussian Radar Transformer: grt's fused ops vs the same
network on the pure-PyTorch reference ops (``grt.ops.use_reference()``).

Cases (paper configuration E by default, widths 32..512):

* ``train_b32``: forward + cross-entropy + backward of a batch of 32 radar-sized
  clouds (300-900 points each, ~19k points), the training step without the
  optimiser;
* ``forward_b32``: inference forward (``no_grad``, eval mode) of that batch;
* ``infer_1``: inference latency of a single 600-point cloud; on CUDA also
  replayed from a manually captured CUDA graph (the sample totals are passed
  as ``num_samples`` so the forward has no host sync) and through
  ``torch.compile(mode="reduce-overhead")``;
* on CUDA, ``train_b32`` also under ``torch.autocast(dtype=torch.bfloat16)``.

Every row gives the median milliseconds (CUDA events on a GPU, wall clock on
the CPU), the extra peak memory on CUDA and the device; ``meta`` holds the
parameter count and the speedups.

    python benchmarks/bench_model.py --device cpu --json /tmp/model_cpu.json
    python benchmarks/bench_model.py --device cuda --json model_cuda.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import grt  # noqa: E402
from grt import ops  # noqa: E402
from grt.nn import TABLE_II, GaussianRadarTransformer  # noqa: E402

from _common import device_name, median, peak_memory, print_table, radar_batch, time_cpu, time_cuda, write_json  # noqa: E402


def timer(device, warmup, reps):
    if device.type == "cuda":
        return lambda fn: median(time_cuda(fn, warmup, reps, flush_l2=False))
    return lambda fn: median(time_cpu(fn, warmup, reps))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--config", default="E", choices=sorted(TABLE_II))
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--min-points", type=int, default=300)
    ap.add_argument("--max-points", type=int, default=900)
    ap.add_argument("--single-points", type=int, default=600)
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions (default: 30 CUDA, 3 CPU)")
    ap.add_argument("--ref-reps", type=int, default=None, help="repetitions on reference ops (default: 5 CUDA, 1 CPU)")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile(mode='reduce-overhead')")
    ap.add_argument("--no-reference", action="store_true", help="skip the reference-op rows")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--json", default=None, help="write the rows and meta to this file")
    ap.add_argument("--quick", action="store_true", help="10 repetitions, no reference rows")
    args = ap.parse_args(argv)
    if args.quick:
        args.reps, args.no_reference = 10, True
    if args.threads:
        torch.set_num_threads(args.threads)

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    reps = args.reps or (30 if cuda else 3)
    ref_reps = args.ref_reps or (5 if cuda else 1)
    name = device_name(device)
    print(f"device: {name}   torch {torch.__version__}   grt {grt.__version__}   config {args.config}")

    torch.manual_seed(0)
    model = GaussianRadarTransformer(**TABLE_II[args.config]).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    points, features, offset, labels = radar_batch(args.batch, args.min_points, args.max_points, device)
    p1, f1, o1, _ = radar_batch(1, args.single_points, args.single_points, device, seed=1)
    n_points = points.shape[0]
    print(f"parameters: {n_params:,}   batch: {args.batch} clouds, {n_points} points   single: {p1.shape[0]} points")

    rows = []

    def record(case, impl, fn, n_reps, warmup, points_in):
        ms = timer(device, warmup, n_reps)(fn)
        mem = peak_memory(fn, device) if cuda else 0
        row = dict(case=case, impl=impl, ms=ms, peak_mb=mem / 2**20, points=points_in, device=name)
        rows.append(row)
        print(f"  {case:12s} {impl:24s} {ms:10.3f} ms   peak {mem / 2**20:8.1f} MiB", flush=True)
        return ms

    def train_step():
        model.zero_grad(set_to_none=True)
        loss = F.cross_entropy(model(points, features, offset), labels)
        loss.backward()

    def train_step_bf16():
        model.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            logits = model(points, features, offset)
        F.cross_entropy(logits.float(), labels).backward()

    @torch.no_grad()
    def forward_batch():
        return model(points, features, offset)

    @torch.no_grad()
    def forward_single():
        return model(p1, f1, o1)

    def on_reference(fn):
        def run():
            with ops.use_reference():
                return fn()
        return run

    # --- training step (forward + backward), batch of 32
    model.train()
    t_train = record("train_b32", "fused", train_step, reps, 3, n_points)
    t_train_ref = None
    if not args.no_reference:
        t_train_ref = record("train_b32", "reference", on_reference(train_step), ref_reps, 1, n_points)
    if cuda:
        record("train_b32", "fused bf16 autocast", train_step_bf16, reps, 3, n_points)

    # --- inference, batch of 32 and a single cloud
    model.eval()
    t_fwd = record("forward_b32", "fused", forward_batch, reps, 3, n_points)
    t_fwd_ref = None
    if not args.no_reference:
        t_fwd_ref = record("forward_b32", "reference", on_reference(forward_batch), ref_reps, 1, n_points)
    t_one = record("infer_1", "fused", forward_single, reps * 2, 5, p1.shape[0])
    t_one_ref = None
    if not args.no_reference:
        t_one_ref = record("infer_1", "reference", on_reference(forward_single), ref_reps, 1, p1.shape[0])

    meta = dict(device=name, config=args.config, parameters=n_params, batch=args.batch, batch_points=n_points,
                single_points=int(p1.shape[0]), model_config={k: (list(v) if isinstance(v, tuple) else v)
                                                             for k, v in model.config().items()})
    if cuda:
        # --- CUDA graph: capture one sync-free forward (sample totals given), replay
        counts = model.sample_counts(o1)
        with torch.no_grad():
            eager_out = model(p1, f1, o1, num_samples=counts)
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(3):
                    model(p1, f1, o1, num_samples=counts)
            torch.cuda.current_stream().wait_stream(side)
            try:
                graph = torch.cuda.CUDAGraph()
                with torch.cuda.graph(graph):
                    static_out = model(p1, f1, o1, num_samples=counts)
                graph.replay()
                torch.cuda.synchronize()
                meta["cuda_graph_max_abs_diff"] = float((static_out - eager_out).abs().max())
                record("infer_1", "fused CUDA graph", graph.replay, reps * 2, 5, p1.shape[0])
            except Exception as exc:  # report, don't hide, a capture failure
                meta["cuda_graph_error"] = f"{type(exc).__name__}: {exc}"
                print(f"  CUDA graph capture failed: {meta['cuda_graph_error']}")
        if not args.no_compile:
            try:
                compiled = torch.compile(model, mode="reduce-overhead")
                t0 = time.perf_counter()
                with torch.no_grad():
                    for _ in range(3):
                        out = compiled(p1, f1, o1, num_samples=counts)
                torch.cuda.synchronize()
                meta["compile_seconds"] = time.perf_counter() - t0
                meta["compile_max_abs_diff"] = float((out - eager_out).abs().max())

                @torch.no_grad()
                def compiled_single():
                    return compiled(p1, f1, o1, num_samples=counts)

                record("infer_1", "compile reduce-overhead", compiled_single, reps * 2, 5, p1.shape[0])
            except Exception as exc:
                meta["compile_error"] = f"{type(exc).__name__}: {str(exc)[:500]}"
                print(f"  torch.compile(mode='reduce-overhead') failed: {meta['compile_error']}")

    speed = {}
    if t_train_ref:
        speed["train_b32"] = t_train_ref / t_train
    if t_fwd_ref:
        speed["forward_b32"] = t_fwd_ref / t_fwd
    if t_one_ref:
        speed["infer_1"] = t_one_ref / t_one
    meta["speedup_fused_over_reference"] = speed
    print()
    print_table(rows, ["case", "impl", "ms", "peak_mb", "points"])
    print(f"speedup fused / reference: " + ", ".join(f"{k} {v:.1f}x" for k, v in speed.items()))
    print(f"device: {name}")
    if args.json:
        write_json(args.json, rows, meta)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
