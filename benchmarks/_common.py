"""Shared helpers of the grt benchmark scripts.

Every benchmark warms up, synchronises, takes the median of many repetitions
and prints the device that produced each number.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from typing import Callable, Iterable, Sequence

import torch

_L2_FLUSH: dict[torch.device, torch.Tensor] = {}


def device_name(device: torch.device | str) -> str:
    """Human-readable name of ``device`` (the GPU's name, or the CPU and thread count)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {platform.processor() or platform.machine()} ({torch.get_num_threads()} threads)"


def host_setup(device: torch.device | str) -> bool:
    """On the CPU, :func:`grt.host_memory.tune_cpu_allocator` for the whole process, as ``grt train``
    does; returns whether it took effect.  Every implementation a benchmark times then runs on the
    same tuned heap: with glibc's default, each tensor above 32 MB (the ``(N, k, C)`` tensors of the
    eager baselines most of all) is faulted in afresh on every call, which slowed eager attention
    forward+backward at (20k, 32, 16) on 2 threads by 4x and grt's by 2x (benchmarks/RESULTS.md,
    twentieth session), and so overstated grt's ratio to it."""
    if torch.device(device).type != "cpu":
        return False
    from grt.host_memory import tune_cpu_allocator
    return tune_cpu_allocator()


def radar_batch(num_clouds: int, lo: int, hi: int, device, seed: int = 0, in_channels: int = 4):
    """Packed seeded random clouds of ``lo..hi`` points (x, y within +-60 m; features x, y, v, rcs):
    ``[points (N, 2), features (N, in_channels), offset (B,) int64, labels (N,)]`` on ``device``."""
    g = torch.Generator().manual_seed(seed)
    sizes = torch.randint(lo, hi + 1, (num_clouds,), generator=g)
    n = int(sizes.sum())
    points = torch.rand(n, 2, generator=g) * 120 - 60
    extra = torch.randn(n, in_channels - 2, generator=g)
    features = torch.cat([points / 30, extra], 1)
    labels = torch.randint(0, 6, (n,), generator=g)
    offset = torch.cumsum(sizes, 0)
    return [t.to(device) for t in (points, features, offset, labels)]


def median(xs: Iterable[float]) -> float:
    return statistics.median(list(xs))


def _flush_l2(device: torch.device) -> None:
    # Writing a buffer larger than the L2 cache (50-60 MB on Hopper) evicts
    # whatever the previous repetition left there.
    buf = _L2_FLUSH.get(device)
    if buf is None:
        buf = _L2_FLUSH[device] = torch.empty(256 * 1024 * 1024 // 4, dtype=torch.float32, device=device)
    buf.zero_()


def time_cuda(fn: Callable[[], object], warmup: int = 5, reps: int = 30, flush_l2: bool = True) -> list[float]:
    """Milliseconds of each of ``reps`` calls of ``fn`` on the current CUDA stream (CUDA events)."""
    device = torch.device("cuda", torch.cuda.current_device())
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(reps):
        if flush_l2:
            _flush_l2(device)
        start = torch.cuda.Event(enable_timing=True)
        end = torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return times


def time_cpu(fn: Callable[[], object], warmup: int = 2, reps: int = 10) -> list[float]:
    """Milliseconds of each of ``reps`` calls of ``fn`` (wall clock)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def time_round_robin(fns: list[Callable[[], object]], reps: int = 20) -> list[float]:
    """Median milliseconds of each of ``fns`` on the CPU (wall clock), called in turn, one of each
    per round, ``reps`` rounds, after the caller's warm-up.  On a shared machine whose speed
    swings by a quarter within minutes, timing one function after another lets a slow spell fall
    on one of them only; in turn, every function sees the same spells, so their ratios hold."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(reps):
        for fn, ts in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
    return [median(ts) for ts in times]


def time_many(fns: dict[str, Callable[[], object]], device: torch.device | str, warmup: int = 3,
              reps: int = 20) -> dict[str, float]:
    """Median milliseconds of each of ``fns``: on CUDA each timed on its own (:func:`time_fn`); on
    the CPU all warmed up, then timed in turn (:func:`time_round_robin`)."""
    if torch.device(device).type == "cuda":
        return {name: time_fn(fn, device, warmup=warmup, reps=reps) for name, fn in fns.items()}
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    return dict(zip(fns, time_round_robin(list(fns.values()), reps)))


def time_fn(fn: Callable[[], object], device: torch.device | str, warmup: int = 3, reps: int = 20, flush_l2: bool = True) -> float:
    """Median milliseconds of ``fn`` on ``device`` (CUDA events on a GPU, wall clock on the CPU)."""
    if torch.device(device).type == "cuda":
        return median(time_cuda(fn, warmup, reps, flush_l2))
    return median(time_cpu(fn, warmup, reps))


def copy_bandwidth(device: torch.device | str, nbytes: int = 1 << 30) -> float:
    """Measured device-to-device copy bandwidth in bytes/s, counting bytes read plus written."""
    device = torch.device(device)
    src = torch.empty(nbytes // 4, dtype=torch.float32, device=device).fill_(1.0)
    dst = torch.empty_like(src)
    ms = time_fn(lambda: dst.copy_(src), device, warmup=3, reps=10, flush_l2=False)
    return 2 * nbytes / (ms * 1e-3)


def cpu_gemm_rate(n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of a float32 ``(n, n) x (n, n)`` product on the CPU (median of ``reps``), at torch's
    thread count: the machine's state at the time of a CPU figure.  On a shared or virtual
    machine it moves by a third within an hour, and a CPU step time is read against it."""
    gen = torch.Generator().manual_seed(0)  # its own generator: the caller's random stream is left alone
    a, b = torch.randn(n, n, generator=gen), torch.randn(n, n, generator=gen)
    return 2 * n ** 3 / (median(time_cpu(lambda: a @ b, warmup=1, reps=reps)) * 1e6)


def peak_memory(fn: Callable[[], object], device: torch.device | str) -> int:
    """Peak bytes allocated by ``fn`` on a CUDA device above what was allocated before it
    (0 on the CPU, where torch keeps no allocator statistics)."""
    device = torch.device(device)
    if device.type != "cuda":
        return 0
    torch.cuda.synchronize(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device) - base


def print_table(rows: Sequence[dict], columns: Sequence[str]) -> None:
    """Prints ``rows`` (dicts) as an aligned text table with the given columns."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))


def report_compile_error(compiled, lines: int = 60) -> None:
    """Print the end of the traceback of a failed compilation (``compile_error`` of a
    ``grt.predictor.CompiledForward`` or ``grt.Predictor``), so a GPU log shows where it failed."""
    error = getattr(compiled, "compile_error", None)
    if error:
        tail = error.rstrip().splitlines()[-lines:]
        print(f"  compilation failed; the last {len(tail)} lines of its traceback:", *tail, sep="\n    ", flush=True)


def write_json(path: str, rows: Sequence[dict], meta: dict | None = None) -> None:
    """Writes ``{"meta": meta, "rows": rows}`` to ``path`` (atomically)."""
    from grt._io import atomic_write_text  # here, so scripts that only build torch_cluster need no grt

    meta = dict(meta or {})
    meta.setdefault("torch", torch.__version__)
    atomic_write_text(path, json.dumps({"meta": meta, "rows": list(rows)}, indent=1))


def load_torch_cluster(device: torch.device):
    """torch_cluster's ``(fps, knn)`` as callables, or None where it is unavailable.

    ``torch_cluster`` is no dependency of grt: if it is not installed, only its
    fps and knn sources are JIT-compiled (ninja) from the unpacked source
    distribution named by ``GRT_TORCH_CLUSTER_SRC`` (``pip download --no-deps
    --no-binary :all: torch-cluster``).  ``fps(points, ptr, ratio)`` and
    ``knn(query, qptr, points, ptr, k)`` take torch_cluster's ``ptr`` (offsets
    with a leading 0); knn returns its ``(2, E)`` edge index (query row, ref row).
    """
    try:
        import torch_cluster  # noqa: F401

        ns = torch.ops.torch_cluster
    except Exception:
        src = os.environ.get("GRT_TORCH_CLUSTER_SRC")
        if not src:
            return None
        from torch.utils.cpp_extension import load

        csrc = os.path.join(os.path.abspath(src), "csrc")
        sources = [os.path.join(csrc, f) for f in ("fps.cpp", "knn.cpp", "cpu/fps_cpu.cpp", "cpu/knn_cpu.cpp")]
        cflags = ["-O2", "-fopenmp", "-DAT_PARALLEL_OPENMP", "-Wno-sign-compare"]
        cuda = device.type == "cuda"
        if cuda:
            sources += [os.path.join(csrc, f) for f in ("cuda/fps_cuda.cu", "cuda/knn_cuda.cu")]
            cflags.append("-DWITH_CUDA")
        build = os.path.join(os.path.abspath(src), "build-" + ("cuda" if cuda else "cpu"))
        os.makedirs(build, exist_ok=True)
        load(
            name="tc_fps_knn_" + ("cuda" if cuda else "cpu"),
            sources=sources,
            extra_include_paths=[csrc],
            extra_cflags=cflags,
            extra_cuda_cflags=["-O3", "-DWITH_CUDA", "--expt-relaxed-constexpr"],
            extra_ldflags=["-fopenmp"],
            build_directory=build,
            is_python_module=False,
            verbose=False,
        )
        ns = torch.ops.torch_cluster

    def tc_fps(points, ptr, ratio):
        return ns.fps(points, ptr, torch.tensor([ratio], dtype=points.dtype, device=points.device), False)

    def tc_knn(query, qptr, points, ptr, k):
        return ns.knn(points, query, ptr, qptr, k, False, torch.get_num_threads())

    return tc_fps, tc_knn
