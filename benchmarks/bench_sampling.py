"""Benchmark of the sampling ops: grt.ops.fps / grt.ops.knn against the
pure-PyTorch reference, ``cdist + topk`` (kNN, per cloud) and ``torch_cluster``
where it is importable.

Run::

    python benchmarks/bench_sampling.py                 # every size, on CUDA if present
    python benchmarks/bench_sampling.py --device cpu --sizes radar
    GRT_TORCH_CLUSTER_SRC=.tc/torch_cluster-1.6.3 python benchmarks/bench_sampling.py

``torch_cluster`` is not a dependency.  If it is not installed, the script
JIT-compiles only its fps and knn sources from an unpacked source
distribution named by ``GRT_TORCH_CLUSTER_SRC`` (see ``_common.load_torch_cluster``).

``cdist+topk`` loops over the clouds (one ``cdist`` and one ``topk`` each);
``cdist+topk batched`` (equal-size clouds only) does all clouds in one call.
FPS samples ``ratio`` of every cloud (on CUDA also with each ``--fps-warps``
setting of the block-per-cloud kernel, ``GRT_FPS_SMALL_WARPS``); kNN takes the
FPS samples as queries and all points of the same cloud as refs (on CUDA also
with grt's general kernel, ``GRT_KNN_SMALL=0``).  Prints the device, the median
time of every method and its ratio to grt (``x`` = how many times slower than grt).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (copy_bandwidth, device_name, host_setup, load_torch_cluster, median, print_table,  # noqa: E402
                     time_cpu, time_cuda, write_json)

grt = reference = None  # imported in run(), so --build-torch-cluster-only works before grt is built

COLUMNS = ["op", "size", "k", "method", "ms", "x", "ms_b2b"]
"""ms: median of single calls (CUDA events / wall clock); x: ms / grt's ms;
ms_b2b (CUDA, small sizes): per call, timing ten back-to-back calls."""

SIZES = {
    # name: (clouds, points per cloud, FPS ratio)
    "radar": (32, 700, 0.5),
    "32x1000": (32, 1000, 0.25),
    "8x16384": (8, 16384, 0.25),
    "1x100000": (1, 100_000, 0.25),
}


# ----------------------------------------------------------------- baselines


def cdist_topk(query, qoff, points, off, k):
    """Per cloud: dense ``torch.cdist`` then ``topk`` (padding like grt)."""
    m = query.shape[0]
    idx = torch.full((m, k), -1, dtype=torch.int64, device=query.device)
    dist = torch.full((m, k), math.inf, dtype=query.dtype, device=query.device)
    qe, pe = qoff.tolist(), off.tolist()
    qs = ps = 0
    for q1, p1 in zip(qe, pe):
        if q1 > qs and p1 > ps:
            kk = min(k, p1 - ps)
            d = torch.cdist(query[qs:q1], points[ps:p1])
            val, j = torch.topk(d, kk, dim=1, largest=False)
            idx[qs:q1, :kk] = j + ps
            dist[qs:q1, :kk] = val * val
        qs, ps = q1, p1
    return idx, dist


def cdist_topk_batched(query, points, clouds, k):
    """Equal-size clouds only: one batched ``torch.cdist`` + ``topk`` over (B, m, n)."""
    q = query.view(clouds, -1, query.shape[1])
    p = points.view(clouds, -1, points.shape[1])
    val, j = torch.topk(torch.cdist(q, p), k, dim=2, largest=False)
    base = torch.arange(clouds, device=points.device).view(-1, 1, 1) * p.shape[1]
    return (j + base).view(-1, k), (val * val).view(-1, k)


# ----------------------------------------------------------------- FPS kernel variants


@contextlib.contextmanager
def env_var(name: str, value: str):
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            del os.environ[name]
        else:
            os.environ[name] = old


def fps_kernel_variants(points, off, new, m, warps, timer):
    """ms of grt's CUDA FPS with ``GRT_FPS_SMALL_WARPS`` set to each of ``warps``
    (0: the multi-block kernel; 1-8 warps per cloud in the block-per-cloud
    kernel), each checked to pick the default's indices."""
    expect = grt.ops.fps(points, off, new, num_samples=m)
    res = {}
    for w in warps:
        with env_var("GRT_FPS_SMALL_WARPS", str(w)):
            fn = lambda: grt.ops.fps(points, off, new, num_samples=m)  # noqa: E731
            if not torch.equal(fn(), expect):
                raise AssertionError(f"fps with GRT_FPS_SMALL_WARPS={w} picks other rows than the default")
            res["grt multi-block" if w == 0 else f"grt {w} warps/cloud"] = timer(fn)
    return res


def knn_kernel_variants(query, qoff, points, off, k, timer):
    """ms of grt's CUDA kNN forced to its general kernel (``GRT_KNN_SMALL=0``; the
    default picks the small-cloud kernel at radar sizes), checked to return the
    default's indices and distances."""
    expect = grt.ops.knn(query, qoff, points, off, k)
    with env_var("GRT_KNN_SMALL", "0"):
        fn = lambda: grt.ops.knn(query, qoff, points, off, k)  # noqa: E731
        got = fn()
        if not (torch.equal(got[0], expect[0]) and torch.equal(got[1], expect[1])):
            raise AssertionError("knn with GRT_KNN_SMALL=0 differs from the default")
        return {"grt general kernel": timer(fn)}


# ----------------------------------------------------------------- main

GOALS = [  # (op, size, k, method grt is compared with, goal for its time / grt's)
    ("fps", "radar", "", "torch_cluster", 10.0),
    ("fps", "32x1000", "", "torch_cluster", 10.0),
    ("knn", "32x1000", 16, "cdist+topk batched", 3.0),
    ("knn", "32x1000", 9, "cdist+topk batched", 3.0),
]


def print_goals(rows):
    """One line per speed goal that this run measured: the ratio and whether it is met."""
    for op, size, k, method, goal in GOALS:
        hit = [r for r in rows if (r["op"], r["size"], r["k"], r["method"]) == (op, size, k, method)]
        if hit:
            x = hit[0]["x"]
            print(f"# goal {op} {size}{f' k={k}' if k else ''}: {method} / grt = {x:.2f} "
                  f"(goal >= {goal:g}: {'met' if x >= goal else 'NOT met'})")



def make_batch(clouds, n, ratio, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    points = ((torch.rand(clouds * n, 2, generator=g) * 2 - 1) * 150).to(device)
    off = torch.full((clouds,), n, dtype=torch.int64).cumsum(0)
    new = grt.ops.sample_offsets(off, ratio)
    return points, off.to(device), new.to(device), off, new


def run(args):
    global grt, reference
    device = torch.device(args.device)
    host_setup(device)  # the CPU: grt train's tuned heap, for every implementation alike
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.build_torch_cluster_only:
        print("torch_cluster:", "loaded" if load_torch_cluster(device) else "not available")
        return
    import grt as _grt
    from grt.ops import reference as _reference

    grt, reference = _grt, _reference
    def timer(fn, reps):
        warmup = 1 if reps <= 3 else 2
        if device.type == "cuda":
            return median(time_cuda(fn, warmup=warmup, reps=reps))
        return median(time_cpu(fn, warmup=1, reps=reps))

    def measure(fns, reps):
        """Median ms of each callable.  On the CPU the calls are interleaved (one
        of each per round), so a shared, busy machine slows all methods alike."""
        if device.type == "cuda" or args.no_interleave:
            return {name: timer(fn, reps) for name, fn in fns.items()}
        for fn in fns.values():
            fn()
        times = {name: [] for name in fns}
        for _ in range(reps):
            for name, fn in fns.items():
                times[name].extend(time_cpu(fn, warmup=0, reps=1))
        return {name: median(t) for name, t in times.items()}

    tc = load_torch_cluster(device) if not args.no_torch_cluster else None
    meta = {"device": device_name(device), "torch": torch.__version__, "torch_cluster": tc is not None}
    if device.type == "cuda":
        meta["copy_bandwidth_TBps"] = round(copy_bandwidth(device) / 1e12, 2)
    print(f"# device: {meta['device']}" + (f", copy bandwidth {meta['copy_bandwidth_TBps']} TB/s" if "copy_bandwidth_TBps" in meta else ""))
    print(f"# torch {torch.__version__}; torch_cluster: {'yes' if tc else 'not available'}")
    rows = []
    for name in args.sizes:
        clouds, n, ratio = SIZES[name]
        big = clouds * n > 50_000
        reps = 3 if big else args.reps
        points, off, new, off_cpu, new_cpu = make_batch(clouds, n, ratio, device)
        m = int(new_cpu[-1])
        ptr = torch.cat([off.new_zeros(1), off])

        # ---- FPS
        fns = {"grt": lambda: grt.ops.fps(points, off, new, num_samples=m)}
        if tc is not None:
            fns["torch_cluster"] = lambda: tc[0](points, ptr, ratio)
        res = measure(fns, reps)
        if device.type == "cuda" and not big:
            res.update(fps_kernel_variants(points, off, new, m, args.fps_warps, lambda fn: timer(fn, reps)))
        if (not big or args.slow) and not args.skip_reference:
            res["reference"] = timer(lambda: reference.fps(points, off, new, m), 1 if big else 3)
        b2b = {}
        if device.type == "cuda" and not big:
            # ten back-to-back calls per timed region: host overhead overlaps the GPU work
            b2b["grt"] = timer(lambda: [grt.ops.fps(points, off, new, num_samples=m) for _ in range(10)], reps) / 10
            if tc is not None:
                b2b["torch_cluster"] = timer(lambda: [tc[0](points, ptr, ratio) for _ in range(10)], reps) / 10
        for method, ms in res.items():
            rows.append(dict(op="fps", size=name, k="", method=method, ms=ms, x=ms / res["grt"], ms_b2b=b2b.get(method, "")))

        # ---- kNN with the FPS samples as queries
        sample = grt.ops.fps(points, off, new, num_samples=m)
        query = points[sample]
        qptr = torch.cat([new.new_zeros(1), new])
        if device.type == "cuda":
            # check against the CPU kernel once (distances to 1e-5)
            cd = grt.ops.knn(query.cpu(), new_cpu, points.cpu(), off_cpu, 16)[1] if not big else None
        for k in args.k:
            if device.type == "cuda" and cd is not None and k == 16:
                gd = grt.ops.knn(query, new, points, off, k)[1].cpu()
                torch.testing.assert_close(gd, cd, rtol=1e-5, atol=0)
            fns = {"grt": lambda: grt.ops.knn(query, new, points, off, k)}
            if not (device.type == "cpu" and big):
                fns["cdist+topk"] = lambda: cdist_topk(query, new, points, off, k)
                if clouds > 1 and m % clouds == 0:
                    fns["cdist+topk batched"] = lambda: cdist_topk_batched(query, points, clouds, k)
            if tc is not None:
                fns["torch_cluster"] = lambda: tc[1](query, qptr, points, ptr, k)
            res = measure(fns, reps)
            if device.type == "cuda" and not big:
                res.update(knn_kernel_variants(query, new, points, off, k, lambda fn: timer(fn, reps)))
            if not big and not args.skip_reference:
                res["reference"] = timer(lambda: reference.knn(query, new, points, off, k), 3)
            b2b = {}
            if device.type == "cuda" and not big:
                b2b["grt"] = timer(lambda: [grt.ops.knn(query, new, points, off, k) for _ in range(10)], reps) / 10
                b2b["cdist+topk batched"] = timer(lambda: [cdist_topk_batched(query, points, clouds, k) for _ in range(10)], reps) / 10
                if tc is not None:
                    b2b["torch_cluster"] = timer(lambda: [tc[1](query, qptr, points, ptr, k) for _ in range(10)], reps) / 10
            for method, ms in res.items():
                rows.append(dict(op="knn", size=name, k=k, method=method, ms=ms, x=ms / res["grt"], ms_b2b=b2b.get(method, "")))
        print_table([r for r in rows if r["size"] == name], COLUMNS)
        sys.stdout.flush()
    print("\n# summary (x = time / grt time)")
    print_table(rows, COLUMNS)
    print_goals(rows)
    if args.json:
        write_json(args.json, rows, meta)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    p.add_argument("--k", nargs="+", type=int, default=[9, 16])
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads for the CPU runs")
    p.add_argument(
        "--no-interleave",
        action="store_true",
        help="CPU: time each method in its own loop (interleaving lets torch_cluster's spinning OpenMP "
        "threads slow down the next multi-threaded call)",
    )
    p.add_argument("--slow", action="store_true", help="also time the reference FPS on the large sizes")
    p.add_argument("--no-torch-cluster", action="store_true")
    p.add_argument("--skip-reference", action="store_true", help="do not time the pure-PyTorch reference")
    p.add_argument("--json", default=None, help="write the rows to this JSON file")
    p.add_argument("--fps-warps", nargs="*", type=int, default=[0, 1, 2, 4, 8],
                   help="CUDA, small sizes: also time grt's FPS forced to these warps per cloud (0: multi-block)")
    p.add_argument("--quick", action="store_true", help="radar sizes only, 10 repetitions, no reference")
    p.add_argument("--build-torch-cluster-only", action="store_true", help="only JIT-build torch_cluster's fps/knn")
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.reps, args.skip_reference = ["radar", "32x1000"], 10, True
    run(args)


if __name__ == "__main__":
    main()
