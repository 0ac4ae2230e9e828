"""Benchmark of the full Gaussian Radar Transformer, three stacks side by side in one run:

* ``grt eager``: the network as a user calls it (one host sync per forward);
* ``grt compiled``: training steps through ``torch.compile(model)`` with the
  per-level sample counts given as ``num_samples`` (sync-free); the eval
  forward through ``grt.predictor.CompiledForward`` (what ``grt eval`` and
  ``grt.Predictor`` run: one fullgraph inductor compile of the normalised
  forward and argmax);
* ``grt compiled + CUDA graph``: that compiled eval forward captured in a CUDA
  graph and replayed (what ``grt.Predictor`` does per size bucket), for the
  batch and the single cloud; ``grt CUDA graph``: the eager forward captured,
  and the eager training steps (forward, cross-entropy and backward, counts
  given: what a graph-captured training loop would replay per size bucket);
* ``anchor``: what a user would assemble from existing parts - the same
  network and weights with ``torch_cluster``'s fps and knn and ``torch.compile``
  of the plain attention formula (``bench_attention.plain``), swapped in for
  ``grt.ops.fps`` / ``knn`` / ``gaussian_vector_attention`` by :func:`anchor_ops`
  without touching grt's sources (the plain formula has no ``-1`` masking, so
  the anchor computes grt's network exactly only while every cloud keeps >= 16
  points at every level: true for 300-900-point clouds, whose deepest level has
  >= 19; the run prints the logit difference).  torch_cluster is loaded as in
  ``bench_sampling.py`` (``GRT_TORCH_CLUSTER_SRC``); without it the anchor rows
  are skipped and the reason printed;
* ``reference`` (``--reference``): grt's pure-PyTorch reference ops.

Cases (paper configuration E by default, widths 32..512): ``train_b32`` (forward
+ cross-entropy + backward, no optimiser) of a batch of 32 radar-sized clouds
(300-900 points, ~19k points) in fp32, the same with TF32 matmuls
(``train_b32_tf32``, ``grt.runs.cuda_tf32``, as ``grt train --tf32``) and under
``torch.autocast(bfloat16)`` (``train_b32_bf16``) on CUDA, ``forward_b32``
(eval, ``no_grad``) and ``infer_1`` (one 600-point cloud, eval), and on CUDA both
with TF32 matmuls (``forward_b32_tf32``, ``infer_1_tf32``: ``grt.Predictor(tf32=True)``;
a graph of them is captured inside the TF32 scope).  Every row
gives the median milliseconds (CUDA events on a GPU, wall clock on the CPU),
the extra peak memory and the first call's seconds (compilation / capture,
not in the timing); the summary gives each stack's time per case, the
anchor's time over grt eager's and over the fastest grt stack's, and
``bf16 / fp32`` and ``tf32 / fp32`` step ratios per stack.

    python benchmarks/bench_model.py --json model.json
    python benchmarks/bench_model.py --quick            # 10 reps, no compiled TF32 cases
    python benchmarks/bench_model.py --device cpu --no-compile
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import grt  # noqa: E402
from grt import ops  # noqa: E402
from grt.graphs import capture  # noqa: E402
from grt.nn import TABLE_II, GaussianRadarTransformer  # noqa: E402
from grt.predictor import CompiledForward  # noqa: E402
from grt.runs import cuda_tf32  # noqa: E402

from _common import (device_name, host_setup, load_torch_cluster, median, peak_memory, print_table,  # noqa: E402
                     radar_batch, report_compile_error, time_cpu, time_cuda, write_json)
from bench_attention import plain as plain_attention  # noqa: E402

CASES = ("train_b32", "train_b32_tf32", "train_b32_bf16", "forward_b32", "infer_1", "forward_b32_tf32",
         "infer_1_tf32")
TF32_CASES = ("train_b32_tf32", "forward_b32_tf32", "infer_1_tf32")
CUDA_ONLY = TF32_CASES + ("train_b32_bf16",)
STACKS = ("grt eager", "grt compiled", "grt compiled + CUDA graph", "grt CUDA graph", "anchor", "reference",
          "grt eager, twin segment_softmax", "grt CUDA graph, twin segment_softmax",
          "grt eager, twin layer_norm_gelu", "grt CUDA graph, twin layer_norm_gelu",
          "grt eager, one stream", "grt CUDA graph, one stream",
          "grt eager, side stream", "grt CUDA graph, side stream")


# --------------------------------------------------------------------------- the anchor stack


def padded_neighbours(edge: torch.Tensor, m: int, k: int) -> torch.Tensor:
    """torch_cluster's ``(2, E)`` kNN edges (query row, ref row; grouped by query, nearest
    first) as grt's ``(m, k)`` index with ``-1`` padding."""
    row, col = edge[0], edge[1]
    if col.numel() == m * k:  # every query has k neighbours (no host sync: a shape)
        return col.view(m, k)
    counts = torch.bincount(row, minlength=m)
    pos = torch.arange(row.numel(), device=row.device) - (counts.cumsum(0) - counts)[row]
    idx = torch.full((m, k), -1, dtype=torch.int64, device=row.device)
    idx[row, pos] = col
    return idx


@contextlib.contextmanager
def anchor_ops(torch_cluster, ratio: float):
    """Within the block, grt.nn runs on torch_cluster's fps / knn and the compiled plain attention."""
    tc_fps, tc_knn = torch_cluster
    attention = torch.compile(plain_attention)
    ptr = lambda offset: torch.cat([offset.new_zeros(1), offset])  # noqa: E731

    def fps(points, offset, new_offset, num_samples=None):
        return tc_fps(points, ptr(offset), ratio)  # ceil(n * ratio) per cloud, like sample_offsets

    def knn(query, query_offset, ref, ref_offset, k):
        idx = padded_neighbours(tc_knn(query, ptr(query_offset), ref, ptr(ref_offset), k), query.shape[0], k)
        dist2 = ((query[:, None] - ref[idx.clamp_min(0)]) ** 2).sum(-1).masked_fill(idx < 0, float("inf"))
        return idx, dist2

    def gaussian_vector_attention(q, k, v, pe, idx, mode="gaussian", pe_in_value=True, *, check_idx=None):
        if mode != "gaussian" or not pe_in_value:
            raise NotImplementedError("the anchor stack has the Gaussian attention with pe in the value only")
        return attention(q, k, v, pe, idx)

    saved = {name: getattr(ops, name) for name in ("fps", "knn", "gaussian_vector_attention")}
    ops.fps, ops.knn, ops.gaussian_vector_attention = fps, knn, gaussian_vector_attention
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(ops, name, fn)


# --------------------------------------------------------------------------- cases


def case_fns(model, net, batch, single, given: bool, infer=None) -> dict:
    """The callables of every case: training steps through ``net`` (the model or a compiled wrapper
    of it), eval forwards through ``infer(points, features, offset, num_samples)`` (default: ``net``);
    ``given`` passes the per-level sample counts as ``num_samples``."""
    def kwargs(offset):
        return dict(num_samples=model.sample_counts(offset)) if given else {}

    points, features, offset, labels = batch
    kb, k1 = kwargs(offset), kwargs(single[2])
    if infer is None:
        def infer(p, f, o, num_samples):
            return net(p, f, o, **({} if num_samples is None else dict(num_samples=num_samples)))

    def train_step():
        model.train()
        model.zero_grad(set_to_none=True)
        F.cross_entropy(net(points, features, offset, **kb), labels).backward()

    def train_step_bf16():
        model.train()
        model.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            logits = net(points, features, offset, **kb)
        F.cross_entropy(logits.float(), labels).backward()

    @torch.no_grad()
    def forward_batch():
        model.eval()
        return infer(points, features, offset, kb.get("num_samples"))

    @torch.no_grad()
    def forward_single():
        model.eval()
        return infer(*single[:3], k1.get("num_samples"))

    def tf32(fn):  # the case under grt train --tf32 / grt.Predictor(tf32=True)
        def run():
            with cuda_tf32():
                return fn()
        return run

    return {"train_b32": train_step, "train_b32_tf32": tf32(train_step), "train_b32_bf16": train_step_bf16,
            "forward_b32": forward_batch, "infer_1": forward_single, "forward_b32_tf32": tf32(forward_batch),
            "infer_1_tf32": tf32(forward_single)}


def cuda_graph(fn):
    """Replay of a CUDA graph of ``fn`` (a sync-free eval forward or training step), captured after a
    warm-up on a side stream.  A training step's ``zero_grad(set_to_none=True)`` runs at capture, so
    its backward allocates the gradients in the graph's pool and every replay overwrites them."""
    graph, _ = capture(fn, warmup=3)
    return graph.replay


class Bench:
    """Times the cases and collects the rows; a failing stack is reported and skipped."""

    def __init__(self, device, reps, name):
        self.device, self.reps, self.name = device, reps, name
        self.rows, self.errors = [], {}

    def time(self, fn, reps, warmup):
        if self.device.type == "cuda":
            return median(time_cuda(fn, warmup, reps, flush_l2=False))
        return median(time_cpu(fn, warmup, reps))

    def record(self, case, stack, fn, points, reps=None, warmup=3):
        try:
            t0 = time.perf_counter()
            fn()  # first call: compilation / capture, timed separately
            first_s = time.perf_counter() - t0
            ms = self.time(fn, reps or self.reps, warmup)
            mem = peak_memory(fn, self.device)
        except Exception as exc:  # report, don't hide, a stack that fails
            self.errors[f"{case} / {stack}"] = f"{type(exc).__name__}: {str(exc)[:400]}"
            print(f"  {case:15s} {stack:22s} FAILED: {self.errors[f'{case} / {stack}']}", flush=True)
            return
        self.rows.append(dict(case=case, stack=stack, ms=ms, peak_mb=mem / 2**20, first_call_s=first_s,
                              points=points, device=self.name))
        print(f"  {case:15s} {stack:22s} {ms:10.3f} ms   peak {mem / 2**20:8.1f} MiB   first call {first_s:6.1f} s",
              flush=True)


def summary(rows) -> list[dict]:
    """One row per case: each stack's ms and the anchor's time over grt's."""
    out = []
    for case in dict.fromkeys(r["case"] for r in rows):
        ms = {r["stack"]: r["ms"] for r in rows if r["case"] == case}
        row = dict(case=case, **{s: ms[s] for s in STACKS if s in ms})
        fastest = min((ms[s] for s in STACKS[:4] if s in ms), default=None)
        if "anchor" in ms and fastest:
            row["anchor / grt eager"] = ms["anchor"] / ms["grt eager"] if "grt eager" in ms else ""
            row["anchor / fastest grt"] = ms["anchor"] / fastest
        out.append(row)
    return out


def precision_ratios(rows) -> list[dict]:
    """Per stack: fp32 step time over the TF32 and the bf16 step time (> 1: the lower precision is faster)."""
    ms = {(r["case"], r["stack"]): r["ms"] for r in rows}
    out = []
    for stack in STACKS:
        fp32 = ms.get(("train_b32", stack))
        if fp32 is None:
            continue
        row = dict(stack=stack, fp32_ms=fp32)
        for case, key in (("train_b32_tf32", "fp32 / tf32"), ("train_b32_bf16", "fp32 / bf16")):
            if (case, stack) in ms:
                row[key] = fp32 / ms[(case, stack)]
        out.append(row)
    return out


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--config", default="E", choices=sorted(TABLE_II))
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--min-points", type=int, default=300)
    ap.add_argument("--max-points", type=int, default=900)
    ap.add_argument("--single-points", type=int, default=600)
    ap.add_argument("--cases", nargs="+", default=None, choices=CASES,
                    help="cases to run (default: all; the TF32 and bf16 steps only on CUDA)")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions (default: 30 CUDA, 3 CPU)")
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode of the 'grt compiled' rows")
    ap.add_argument("--no-compile", action="store_true", help="skip every torch.compile row of grt")
    ap.add_argument("--no-anchor", action="store_true", help="skip the anchor stack")
    ap.add_argument("--reference", action="store_true", help="also time grt's pure-PyTorch reference ops")
    ap.add_argument("--twin-ops", default="",
                    help="comma list of fused ops (segment_softmax, layer_norm_gelu): also time grt eager (and its "
                         "CUDA graphs) with that one op on its pure-PyTorch twin (the network before the op: scatters "
                         "for segment_softmax, PyTorch's layer_norm, GELU and add for layer_norm_gelu)")
    ap.add_argument("--scatter-softmax", action="store_true", help="the same as --twin-ops segment_softmax")
    ap.add_argument("--both-streams", action="store_true",
                    help="also time the CUDA eval forwards (eager and graphed) with model.geometry_stream flipped "
                         "from its default (GRT_GEOMETRY_STREAM): the positions-only work on a side stream "
                         "(grt.nn.streams) or on the caller's stream")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--quick", action="store_true", help="10 repetitions; no compiled TF32 cases")
    ap.add_argument("--json", default=None, help="write the rows and meta to this file")
    args = ap.parse_args(argv)
    if args.quick:
        args.reps = args.reps or 10
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    host_setup(device)  # the CPU: grt train's tuned heap, for every implementation alike
    cuda = device.type == "cuda"
    reps = args.reps or (30 if cuda else 3)
    name = device_name(device)
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    print(f"device: {name}   torch {torch.__version__}   grt {grt.__version__}   config {args.config}", flush=True)

    torch.manual_seed(0)
    model = GaussianRadarTransformer(**TABLE_II[args.config]).to(device)
    batch = radar_batch(args.batch, args.min_points, args.max_points, device)
    single = radar_batch(1, args.single_points, args.single_points, device, seed=1)
    n_points, n_single = int(batch[0].shape[0]), int(single[0].shape[0])
    print(f"parameters: {sum(p.numel() for p in model.parameters()):,}   batch: {args.batch} clouds, {n_points} "
          f"points   single: {n_single} points", flush=True)
    cases = [c for c in (args.cases or CASES) if cuda or c not in CUDA_ONLY]
    size = {"infer_1": n_single, "infer_1_tf32": n_single}
    bench = Bench(device, reps, name)

    eager = case_fns(model, model, batch, single, given=False)
    for case in cases:
        bench.record(case, "grt eager", eager[case], size.get(case, n_points))
    if not args.no_compile:
        forward = CompiledForward(model, compile=True)
        compiled = case_fns(model, torch.compile(model, mode=args.compile_mode), batch, single, given=True,
                            infer=forward)
        for case in cases:
            if not (args.quick and case in TF32_CASES):
                bench.record(case, "grt compiled", compiled[case], size.get(case, n_points))
        if cuda:
            for case in ("forward_b32", "infer_1"):
                bench.record(case, "grt compiled + CUDA graph", cuda_graph(compiled[case]), size.get(case, n_points))
        print(f"  compiled eval forward ran compiled: {forward.compiled}", flush=True)
        report_compile_error(forward)
    if cuda:
        given = case_fns(model, model, batch, single, given=True)
        for case in (c for c in CASES if c in cases or c in ("forward_b32", "infer_1")):
            # (a TF32 case is captured inside its TF32 scope: the graph keeps the TF32 GEMMs)
            bench.record(case, "grt CUDA graph", cuda_graph(given[case]), size.get(case, n_points))

    anchor_state = "skipped (--no-anchor)"
    if not args.no_anchor:
        tc = load_torch_cluster(device)
        anchor_state = "torch_cluster not available (set GRT_TORCH_CLUSTER_SRC)" if tc is None else "ok"
        if tc is not None:
            with anchor_ops(tc, model.ratio):
                for case in cases:
                    bench.record(case, "anchor", eager[case], size.get(case, n_points))
                with torch.no_grad():
                    anchor_logits = eager["forward_b32"]()
            anchor_diff = float((anchor_logits - eager["forward_b32"]()).abs().max())
            print(f"  anchor vs grt logits, forward_b32: max |diff| {anchor_diff:.3g}")
    print(f"  anchor stack: {anchor_state}")
    twins = [t for t in args.twin_ops.split(",") if t] + (["segment_softmax"] if args.scatter_softmax else [])
    for op_name in dict.fromkeys(twins):
        if op_name not in ("segment_softmax", "layer_norm_gelu"):
            raise SystemExit(f"bench_model: --twin-ops takes segment_softmax and layer_norm_gelu, got {op_name!r}")
        # the network as it was before the fused op: that op on its pure-PyTorch twin
        fused = getattr(ops, op_name)
        setattr(ops, op_name, getattr(ops.reference, op_name))
        try:
            for case in cases:
                bench.record(case, f"grt eager, twin {op_name}", eager[case], size.get(case, n_points))
            if cuda:
                for case in ("forward_b32", "infer_1"):
                    bench.record(case, f"grt CUDA graph, twin {op_name}", cuda_graph(given[case]),
                                 size.get(case, n_points))
        finally:
            setattr(ops, op_name, fused)
    if args.both_streams and cuda:
        # the eval forward with its positions-only work on the other schedule (grt.nn.streams)
        default = model.geometry_stream
        label = "one stream" if default else "side stream"
        print(f"  geometry stream by default: {default}; also timed: {label}", flush=True)
        model.geometry_stream = not default
        try:
            for case in ("forward_b32", "infer_1"):
                bench.record(case, f"grt eager, {label}", eager[case], size.get(case, n_points))
                bench.record(case, f"grt CUDA graph, {label}", cuda_graph(given[case]), size.get(case, n_points))
        finally:
            model.geometry_stream = default
    if args.reference:
        with ops.use_reference():
            for case in cases:
                bench.record(case, "reference", eager[case], size.get(case, n_points), reps=max(1, reps // 6), warmup=1)

    table = summary(bench.rows)
    print()
    print_table(bench.rows, ["case", "stack", "ms", "peak_mb", "first_call_s", "points"])
    print()
    print_table(table, ["case", *[s for s in STACKS if any(s in r for r in table)], "anchor / grt eager",
                        "anchor / fastest grt"])
    ratios = precision_ratios(bench.rows)
    if ratios:
        print()
        print_table(ratios, ["stack", "fp32_ms", "fp32 / tf32", "fp32 / bf16"])
    for key, err in bench.errors.items():
        print(f"failed: {key}: {err}")
    print(f"device: {name}")
    if args.json:
        meta = dict(device=name, config=args.config, batch=args.batch, batch_points=n_points,
                    single_points=n_single, compile_mode=args.compile_mode, anchor=anchor_state,
                    errors=bench.errors, summary=table, precision_ratios=ratios,
                    model_config={k: (list(v) if isinstance(v, tuple) else v) for k, v in model.config().items()})
        if anchor_state == "ok":
            meta["anchor_max_abs_logit_diff"] = anchor_diff
        write_json(args.json, bench.rows, meta)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
