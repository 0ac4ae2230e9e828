"""Benchmark of the fused Gaussian vector attention (grt.ops.gaussian_vector_attention)
against what a user could write instead, all in one run on one device.

Implementations (``--impls``):

* ``grt``: the fused kernels (``grt_det``: with ``torch.use_deterministic_algorithms(True)``,
  the CSR backward instead of atomics);
* ``grt:VARIANT``: the fused kernels with the forward schedule ``VARIANT`` under trial
  (``chunk4``, ``chunk8-prefetch``, ``chunk4-prefetch``; ``GRT_ATTENTION_FWD`` in
  ``csrc/cuda/attention.cu``; ``grt`` is ``chunk8``), set for that row's calls only;
* ``grt_f32``: for float16/bfloat16 inputs, the same kernels on the inputs cast to float32,
  the output cast back (gradients through the casts): what CPU autocast ran before grt had
  half-type CPU kernels;
* ``compile``: ``torch.compile`` of the PLAIN formula
  ``(torch.exp(-0.5 * (q[:, None] - k[idx] + pe) ** 2) * (v[idx] + pe)).sum(1)``;
* ``compile_masked``: the same with ``-1`` neighbours masked out (what grt computes);
* ``eager``: the plain formula in eager PyTorch;
* ``triton``: a small Triton forward written here (``BLOCK_N`` rows x ``BLOCK_C``
  channels per program, unrolled over K; the best of a few block shapes), forward
  only, as a reference point.  Triton is imported lazily; it is no grt dependency.

For each (N, C, K), dtype and index pattern it times the forward (under
``no_grad``) and the forward+backward (``autograd.grad`` of q, k, v, pe), with
CUDA events, warm-up, L2 flushed between repetitions and the median taken (on
the CPU: wall clock, every implementation warmed up and then all called in
turn, one call of each per round, so that a slow spell of a shared machine
falls on all of them alike), and
reports each with the fraction of the roofline: the minimal bytes

* forward: q, k, v, pe, idx read once, out written once;
* forward+backward: that pass twice (the backward re-reads the inputs, and
  grad_out in place of out) plus writing the four gradients,

divided by the device's measured copy bandwidth (on the CPU: a 256 MiB copy
at torch's thread count); ``x`` = the
time over grt's (how many times slower than grt).  Index patterns: ``knn`` =
exact K nearest neighbours of uniformly random 2-D points stored in Morton
(Z-curve) order, what a real model sees; ``random`` = uniform random rows.

Host overhead (CUDA): eager forward+backward at (20k, 32, 16) fp32 as the wall
time per call of many back-to-back calls with one synchronize at the end, grt
against ``torch.compile`` of the plain formula (``--no-overhead`` skips it).

Extra memory (CUDA): the peak memory of grt's forward+backward over what was
allocated before, divided by the bytes of the four gradients, for every dtype,
with the atomic and the deterministic backward, at the largest size.

    python benchmarks/bench_attention.py                       # CUDA, full table
    python benchmarks/bench_attention.py --quick               # 2 sizes, fp32/fp16/bf16, baselines fp32
    python benchmarks/bench_attention.py --device cpu          # CPU, (20000, 32, 16)
    python benchmarks/bench_attention.py --device cpu --dtypes float32,bfloat16 --impls grt,grt_f32 \
        --sizes 20921x32x16,10469x64x16,5240x128x16,2628x256x16,1324x512x16 --patterns knn --no-memory
    python benchmarks/bench_attention.py --json out.json
    python benchmarks/bench_attention.py --smoke               # tiny fwd+bwd (compute-sanitizer)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (copy_bandwidth, device_name, host_setup, peak_memory, print_table, time_fn,  # noqa: E402
                     time_round_robin, write_json)

import grt  # noqa: E402
from grt.ops import gaussian_vector_attention as gva  # noqa: E402

SIZES = [(20_000, 32, 16), (200_000, 64, 16), (1_000_000, 32, 16)]
QUICK_SIZES = [(20_000, 32, 16), (200_000, 64, 16)]
DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16, "float64": torch.float64}
COLUMNS = ["N", "C", "K", "dtype", "idx", "impl", "fwd_ms", "fwd_roof", "fwd_x", "fb_ms", "fb_roof", "fb_x",
           "peak_over_grads"]


# --------------------------------------------------------------------------- index patterns


def _morton(ix: torch.Tensor, iy: torch.Tensor) -> torch.Tensor:
    def spread(x):
        x = x & 0xFFFF
        x = (x | (x << 8)) & 0x00FF00FF
        x = (x | (x << 4)) & 0x0F0F0F0F
        x = (x | (x << 2)) & 0x33333333
        x = (x | (x << 1)) & 0x55555555
        return x

    return spread(ix) | (spread(iy) << 1)


def knn_indices(n: int, k: int, device, seed: int = 0) -> torch.Tensor:
    """Exact k nearest neighbours (self included) of n uniform random 2-D points,
    the points renumbered in Morton order of their grid cell.

    Grid search: cells of side h hold ~4 points; candidates are the 7x7 cells
    around a query's cell, so every point within 3h is seen; the result is
    checked to be exact (k-th distance <= 3h) for every query."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    side = math.sqrt(n)  # density 1
    pts = (torch.rand(n, 2, generator=g, dtype=torch.float64) * side).to(device)
    h = 2.0
    ncell = max(1, int(math.ceil(side / h)))
    cell = (pts / h).floor().long().clamp_(0, ncell - 1)
    code = _morton(cell[:, 0], cell[:, 1])
    order = torch.argsort(code * n + torch.arange(n, device=device))
    pts, cell = pts[order], cell[order]
    cid = cell[:, 0] * ncell + cell[:, 1]
    sorted_cid, by_cell = torch.sort(cid, stable=True)
    counts = torch.bincount(sorted_cid, minlength=ncell * ncell)
    start = torch.cumsum(counts, 0) - counts
    maxc = int(counts.max())
    r = 3
    offs = torch.arange(-r, r + 1, device=device)
    out = torch.empty(n, k, dtype=torch.int64, device=device)
    chunk = max(1, (1 << 26) // ((2 * r + 1) ** 2 * maxc))
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        cx = cell[s:e, 0, None, None] + offs[None, :, None]  # (b, 7, 1)
        cy = cell[s:e, 1, None, None] + offs[None, None, :]  # (b, 1, 7)
        inside = (cx >= 0) & (cx < ncell) & (cy >= 0) & (cy < ncell)
        c = (cx.clamp(0, ncell - 1) * ncell + cy.clamp(0, ncell - 1)).reshape(e - s, -1)  # (b, 49)
        inside = inside.reshape(e - s, -1)
        slot = torch.arange(maxc, device=device)
        cnt = torch.where(inside, counts[c], 0)
        valid = slot[None, None, :] < cnt[..., None]  # (b, 49, maxc)
        cand = by_cell[(start[c][..., None] + slot).clamp_max(n - 1)]  # (b, 49, maxc)
        cand = cand.reshape(e - s, -1)
        d2 = ((pts[cand] - pts[s:e, None, :]) ** 2).sum(-1)
        d2 = torch.where(valid.reshape(e - s, -1), d2, torch.inf)
        # ties to the lower row: stable sort on (d2, row)
        d2s, j = torch.sort(d2, dim=1, stable=True)
        out[s:e] = torch.gather(cand, 1, j[:, :k])
        if not bool((d2s[:, k - 1] <= (r * h) ** 2).all()):
            raise RuntimeError("knn_indices: grid search not exact; increase r")
    return out


def random_indices(n: int, m: int, k: int, device, seed: int = 0) -> torch.Tensor:
    g = torch.Generator(device="cpu").manual_seed(seed + 1)
    return torch.randint(0, m, (n, k), generator=g).to(device)


# --------------------------------------------------------------------------- byte model


def min_bytes(n, m, k, c, es):
    """Minimal bytes of the forward, the forward+backward, and of the four gradients."""
    fwd = es * (n * c + 2 * m * c + n * k * c + n * c) + 8 * n * k
    grads = es * (n * c + 2 * m * c + n * k * c)
    return fwd, 2 * fwd + grads, grads


# --------------------------------------------------------------------------- baselines


def plain(q, k, v, pe, idx):
    """The plain formula a user would write (every neighbour index valid)."""
    return (torch.exp(-0.5 * (q[:, None] - k[idx] + pe) ** 2) * (v[idx] + pe)).sum(1)


def plain_masked(q, k, v, pe, idx):
    """The plain formula with ``-1`` neighbours excluded, as grt defines it."""
    valid = (idx >= 0)[..., None]
    j = idx.clamp_min(0)
    return torch.where(valid, torch.exp(-0.5 * (q[:, None] - k[j] + pe) ** 2) * (v[j] + pe), 0).sum(1)


def compiled_baselines() -> dict:
    """torch.compile of both formulas, allowed to specialise on every size and dtype."""
    cfg = torch._dynamo.config
    cfg.recompile_limit = max(cfg.recompile_limit, 64)
    return {"compile": torch.compile(plain, dynamic=False), "compile_masked": torch.compile(plain_masked, dynamic=False)}


_TRITON_KERNEL = None


def triton_kernel():
    """The Triton forward (compiled on first use), or None without Triton."""
    global _TRITON_KERNEL
    if _TRITON_KERNEL is not None:
        return _TRITON_KERNEL
    try:
        import triton
        import triton.language as tl
    except ImportError:
        return None

    @triton.jit
    def fwd(q, k, v, pe, idx, out, n, C: tl.constexpr, K: tl.constexpr, BLOCK_N: tl.constexpr,
            BLOCK_C: tl.constexpr):
        rows = (tl.program_id(0) * BLOCK_N + tl.arange(0, BLOCK_N)).to(tl.int64)
        cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
        rmask = rows < n
        mask = rmask[:, None] & (cols < C)[None, :]
        qv = tl.load(q + rows[:, None] * C + cols[None, :], mask=mask, other=0.0).to(tl.float32)
        acc = tl.zeros((BLOCK_N, BLOCK_C), dtype=tl.float32)
        for j in tl.static_range(K):
            nb = tl.load(idx + rows * K + j, mask=rmask, other=0)
            kv = tl.load(k + nb[:, None] * C + cols[None, :], mask=mask, other=0.0).to(tl.float32)
            vv = tl.load(v + nb[:, None] * C + cols[None, :], mask=mask, other=0.0).to(tl.float32)
            pv = tl.load(pe + (rows[:, None] * K + j) * C + cols[None, :], mask=mask, other=0.0).to(tl.float32)
            z = qv - kv + pv
            acc += tl.exp(-0.5 * z * z) * (vv + pv)
        tl.store(out + rows[:, None] * C + cols[None, :], acc.to(out.dtype.element_ty), mask=mask)

    def launch(q, k, v, pe, idx, block_n, block_c, warps):
        n, c = q.shape
        out = torch.empty_like(q)
        grid = (triton.cdiv(n, block_n), triton.cdiv(c, block_c))
        fwd[grid](q, k, v, pe, idx, out, n, C=c, K=idx.shape[1], BLOCK_N=block_n, BLOCK_C=block_c, num_warps=warps)
        return out

    _TRITON_KERNEL = launch
    return launch


def triton_forward(q, k, v, pe, idx, device):
    """(forward callable, its block shape): the fastest of a few (BLOCK_N, BLOCK_C), 4 warps."""
    launch = triton_kernel()
    if launch is None:
        return None, "triton not importable"
    c = q.shape[1]
    block_cs = sorted({min(triton_next_pow2(c), b) for b in (32, 64)})
    best = None
    for block_n in (16, 32, 64):
        for block_c in block_cs:
            fn = lambda bn=block_n, bc=block_c: launch(q, k, v, pe, idx, bn, bc, 4)  # noqa: E731
            ms = time_fn(fn, device, warmup=2, reps=5)
            if best is None or ms < best[0]:
                best = (ms, fn, f"BLOCK_N={block_n} BLOCK_C={block_c} warps=4")
    return best[1], best[2]


def triton_next_pow2(x: int) -> int:
    return 1 << max(0, (x - 1).bit_length())


# --------------------------------------------------------------------------- runs


def inputs(n, c, kk, dtype, device):
    g = torch.Generator(device="cpu").manual_seed(n + c)
    mk = lambda *s: torch.randn(*s, generator=g).to(device=device, dtype=dtype)  # noqa: E731
    return mk(n, c), mk(n, c), mk(n, c), mk(n, kk, c), mk(n, c)


FWD_VARIANTS = ("chunk8", "chunk4", "chunk8-prefetch", "chunk4-prefetch")


class fwd_variant:
    """``with fwd_variant(impl):`` sets ``GRT_ATTENTION_FWD`` for a ``grt:VARIANT`` row, else nothing."""

    def __init__(self, impl: str):
        self.value = impl.split(":", 1)[1] if impl.startswith("grt:") else None
        if self.value is not None and self.value not in FWD_VARIANTS:
            raise SystemExit(f"bench_attention: unknown forward variant {self.value!r} (one of {FWD_VARIANTS})")

    def __enter__(self):
        self.saved = os.environ.get("GRT_ATTENTION_FWD")
        if self.value is not None:
            os.environ["GRT_ATTENTION_FWD"] = self.value
        return self

    def __exit__(self, *exc):
        if self.saved is None:
            os.environ.pop("GRT_ATTENTION_FWD", None)
        else:
            os.environ["GRT_ATTENTION_FWD"] = self.saved


def impl_fn(impl, baselines):
    if impl in ("grt", "grt_det") or impl.startswith("grt:"):
        return lambda *a: gva(*a, check_idx=False)
    if impl == "grt_f32":
        return lambda q, k, v, pe, idx: gva(q.float(), k.float(), v.float(), pe.float(), idx,
                                            check_idx=False).to(q.dtype)
    if impl == "eager":
        return plain
    return baselines[impl]


def impl_calls(impl, f, tensors, idx):
    """The forward (under ``no_grad``) and forward+backward (``autograd.grad`` of q, k, v, pe) calls
    of one implementation.  A ``grt:VARIANT`` schedule is set around the timing (``fwd_variant``),
    not inside the timed calls (CUDA only reads it; the CPU kernels have no schedules)."""
    q, k, v, pe, gout = tensors
    leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]

    def fwd():
        with torch.no_grad():
            return f(q, k, v, pe, idx)

    def fwdbwd():
        prev = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(impl == "grt_det" or prev)
        try:
            return torch.autograd.grad(f(*leaves, idx), leaves, gout)
        finally:
            torch.use_deterministic_algorithms(prev)

    return fwd, fwdbwd


def bench_case(n, c, kk, dtype, pattern, idx, impls, device, copy_bw, reps, baselines):
    """One row per implementation.  CUDA: each timed on its own (events, L2 flushed).  CPU: all
    warmed up first, then timed in turn (``_common.time_round_robin``), so that a slow spell of
    a shared machine falls on every implementation alike and the ratios to grt hold."""
    cuda = torch.device(device).type == "cuda"
    tensors = inputs(n, c, kk, dtype, device)
    fbytes, fbbytes, gbytes = min_bytes(n, n, kk, c, torch.finfo(dtype).bits // 8)
    roof = lambda nbytes, ms: nbytes / (ms * 1e-3) / copy_bw if copy_bw else float("nan")  # noqa: E731
    rows, deferred = [], []  # deferred: (row, forward, forward+backward or None), timed at the end on the CPU

    def fill(row, tf, tfb, mem):
        row.update(fwd_ms=tf, fwd_roof=roof(fbytes, tf))
        if tfb is not None:
            row.update(fb_ms=tfb, fb_roof=roof(fbbytes, tfb), fb_peak_MB=mem / 2**20, peak_over_grads=mem / gbytes)

    with torch.no_grad():
        expect = gva(*tensors[:4], idx, check_idx=False)
    for impl in impls:
        row = dict(N=n, C=c, K=kk, dtype=str(dtype).replace("torch.", ""), idx=pattern, impl=impl)
        try:
            if impl == "triton":
                fwd, row["config"] = triton_forward(*tensors[:4], idx, device)
                if fwd is None:
                    rows.append({**row, "fwd_ms": float("nan"), "note": row.pop("config")})
                    continue
                fwdbwd = None
            else:
                fwd, fwdbwd = impl_calls(impl, impl_fn(impl, baselines), tensors, idx)
            with fwd_variant(impl):
                if cuda:
                    tf = time_fn(fwd, device, warmup=3, reps=reps)
                    tfb = time_fn(fwdbwd, device, warmup=3, reps=reps) if fwdbwd else None
                    mem = peak_memory(fwdbwd, device) if fwdbwd else 0
                else:
                    for _ in range(3):  # warm-up (and compilation) here, where a failing baseline is caught
                        fwd()
                        if fwdbwd:
                            fwdbwd()
                    deferred.append((row, fwd, fwdbwd))
                row["max_abs_err_vs_grt"] = float((fwd() - expect).abs().max())
        except torch.OutOfMemoryError:
            torch.cuda.empty_cache()
            rows.append({**row, "fwd_ms": float("nan"), "note": "out of memory"})
            continue
        except Exception as exc:  # a baseline that fails (compiler, Triton) is reported, not fatal
            if impl.startswith("grt"):
                raise
            rows.append({**row, "fwd_ms": float("nan"), "note": f"{type(exc).__name__}: {str(exc)[:200]}"})
            print(f"  {impl} failed: {rows[-1]['note']}", flush=True)
            continue
        if cuda:
            fill(row, tf, tfb, mem)
        rows.append(row)
    if deferred:
        ms = iter(time_round_robin([f for _, fwd, fb in deferred for f in (fwd, fb) if f is not None], reps))
        for row, _, fb in deferred:
            fill(row, next(ms), next(ms) if fb is not None else None, 0)  # no allocator statistics on the CPU
    grt_row = next((r for r in rows if r["impl"] == "grt" and "fwd_ms" in r), None)
    for r in rows:
        if grt_row:
            r["fwd_x"] = r["fwd_ms"] / grt_row["fwd_ms"]
            if "fb_ms" in r and "fb_ms" in grt_row:
                r["fb_x"] = r["fb_ms"] / grt_row["fb_ms"]
    return rows


def back_to_back_ms(fn, device, calls: int) -> float:
    """Wall milliseconds per call of ``calls`` back-to-back calls, one synchronize at the end."""
    for _ in range(10):
        fn()
    torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    torch.cuda.synchronize(device)
    return (time.perf_counter() - t0) * 1e3 / calls


def memory_rows(n, c, kk, dtypes, device) -> list[dict]:
    """grt's forward+backward peak extra memory over the four grads, atomic and deterministic, per dtype."""
    idx = knn_indices(n, kk, device)
    rows = []
    for dname in dtypes:
        dtype = DTYPES[dname]
        q, k, v, pe, gout = inputs(n, c, kk, dtype, device)
        leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
        grads = min_bytes(n, n, kk, c, torch.finfo(dtype).bits // 8)[2]
        for det in (False, True):

            def fb():
                torch.use_deterministic_algorithms(det)
                try:
                    return torch.autograd.grad(gva(*leaves, idx, check_idx=False), leaves, gout)
                finally:
                    torch.use_deterministic_algorithms(False)

            mem = peak_memory(fb, device)
            rows.append(dict(case=f"fwd+bwd ({n}, {c}, {kk}) knn", dtype=dname,
                             backward="deterministic" if det else "atomic", peak_MB=mem / 2**20,
                             peak_over_grads=mem / grads))
        del q, k, v, pe, gout, leaves
    return rows


def host_overhead(device, baselines, calls: int) -> list[dict]:
    """Eager grt vs compiled plain formula at (20k, 32, 16) fp32, forward+backward back to back."""
    n, c, kk = 20_000, 32, 16
    q, k, v, pe, gout = inputs(n, c, kk, torch.float32, device)
    idx = knn_indices(n, kk, device)
    leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
    rows = []
    for impl, f in (("grt", gva), ("compile", baselines["compile"]), ("eager", plain)):
        fb = lambda f=f: torch.autograd.grad(f(*leaves, idx), leaves, gout)  # noqa: E731
        rows.append(dict(case="fwd+bwd (20000, 32, 16) float32 knn", impl=impl, b2b_ms=back_to_back_ms(fb, device, calls),
                         event_ms=time_fn(fb, device, warmup=3, reps=20, flush_l2=False)))
    for r in rows:
        r["x"] = r["b2b_ms"] / rows[0]["b2b_ms"]
    return rows


def smoke(device):
    """A tiny forward+backward through every kernel variant (for compute-sanitizer)."""
    dtypes = [torch.float32, torch.float16, torch.bfloat16] if device.type == "cuda" else [torch.float32]
    for dtype in dtypes:
        for c in (5, 32, 40):
            for mode in ("gaussian", "softmax"):
                for piv in (True, False):
                    for det in (False, True):
                        q, k, v = (torch.randn(37, c, device=device, dtype=dtype, requires_grad=True) for _ in range(3))
                        pe = torch.randn(37, 9, c, device=device, dtype=dtype, requires_grad=True)
                        idx = torch.randint(-1, 37, (37, 9), device=device)
                        idx[3] = -1
                        torch.use_deterministic_algorithms(det)
                        out = gva(q, k, v, pe, idx, mode, piv)
                        out.backward(torch.randn_like(out))
                        torch.use_deterministic_algorithms(False)
                        assert torch.isfinite(out).all() and torch.isfinite(pe.grad).all()
    if device.type == "cuda":
        torch.cuda.synchronize()
    print("smoke: ok")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtypes", default=None, help="comma list (default: float32,float16,bfloat16 on CUDA; float32 on CPU)")
    p.add_argument("--sizes", default=None, help="comma list of NxCxK, e.g. 20000x32x16")
    p.add_argument("--patterns", default="knn,random")
    p.add_argument("--impls", default=None,
                   help="comma list of grt,grt_det,grt:VARIANT,grt_f32,compile,compile_masked,eager,triton "
                        "(VARIANT: a CUDA forward schedule under trial, " + ", ".join(FWD_VARIANTS[1:]) + "; "
                        "default: all but grt_det and the variants on CUDA; grt,eager on the CPU)")
    p.add_argument("--baseline-dtypes", default=None,
                   help="dtypes for which compile/compile_masked/eager run (default: every dtype; float32 with --quick)")
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--calls", type=int, default=200, help="back-to-back calls of the host-overhead case")
    p.add_argument("--no-overhead", action="store_true", help="skip the host-overhead case")
    p.add_argument("--no-memory", action="store_true", help="skip the extra-memory rows")
    p.add_argument("--quick", action="store_true", help="(20k, 32, 16) and (200k, 64, 16), fp32, fp16 and bf16, "
                   "compile and eager for fp32 only, no masked compile, 10 repetitions")
    p.add_argument("--json", default=None)
    p.add_argument("--smoke", action="store_true")
    args = p.parse_args(argv)
    cuda = args.device.startswith("cuda")
    if args.impls is None:
        args.impls = ("grt,compile,eager,triton" if args.quick else "grt,compile,compile_masked,eager,triton") \
            if cuda else "grt,eager"
    if args.dtypes is None:
        args.dtypes = "float32,float16,bfloat16" if cuda else "float32"
    if args.baseline_dtypes is None:
        args.baseline_dtypes = "float32" if args.quick else args.dtypes
    if args.sizes is None:
        sizes = (QUICK_SIZES if args.quick else SIZES) if cuda else SIZES[:1]
        args.sizes = ",".join("x".join(map(str, s)) for s in sizes)
    if args.quick:
        args.reps = min(args.reps, 10)
    return args


def main(argv=None):
    args = parse_args(argv)
    device = torch.device(args.device)
    host_setup(device)  # the CPU: grt train's tuned heap, for every implementation alike
    if args.smoke:
        smoke(device)
        return
    cuda = device.type == "cuda"
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    impls = args.impls.split(",")
    # the CPU too: 256 MiB (2 x 256 MiB moved) is well past its caches and quick on 2 cores
    copy_bw = copy_bandwidth(device, nbytes=(1 << 30) if cuda else (1 << 28))
    baselines = compiled_baselines()
    name = device_name(device)
    print(f"device: {name}; copy bandwidth {copy_bw / 1e12:.3f} TB/s; torch {torch.__version__}", flush=True)
    meta = {"device": name, "copy_bandwidth_Bps": copy_bw, "grt": grt.__version__}
    if cuda and not args.no_overhead:
        overhead = host_overhead(device, baselines, args.calls)
        print_table(overhead, ["case", "impl", "b2b_ms", "event_ms", "x"])
        meta["host_overhead"] = overhead
    rows = []
    for n, c, kk in sizes:
        patterns = {pat: knn_indices(n, kk, device) if pat == "knn" else random_indices(n, n, kk, device)
                    for pat in args.patterns.split(",")}
        for dname in args.dtypes.split(","):
            dimpls = [i for i in impls if i.startswith("grt") or i == "triton" or dname in args.baseline_dtypes.split(",")]
            for pat, idx in patterns.items():
                case = bench_case(n, c, kk, DTYPES[dname], pat, idx, dimpls, device, copy_bw, args.reps, baselines)
                print_table(case, COLUMNS)
                rows += case
                sys.stdout.flush()
        del patterns
        if cuda:
            torch.cuda.empty_cache()
    print(f"\n== {name}, copy bandwidth {copy_bw / 1e12:.3f} TB/s; roof = fraction of the copy-bandwidth "
          f"roofline, x = time / grt's time ==")
    print_table(rows, COLUMNS)
    print("\nforward max |out - grt| per case, Triton block shapes, failures:")
    for r in rows:
        what = r.get("note") or f"max |out - grt| {r.get('max_abs_err_vs_grt', float('nan')):.3g}" + (
            f", {r['config']}" if "config" in r else "")
        print(f"  ({r['N']}, {r['C']}, {r['K']}) {r['dtype']} {r['idx']} {r['impl']}: {what}")
    if "host_overhead" in meta:
        print("\nhost overhead, back-to-back wall ms per call:")
        print_table(meta["host_overhead"], ["case", "impl", "b2b_ms", "event_ms", "x"])
    if cuda and not args.no_memory:
        n, c, kk = max(sizes, key=lambda s: s[0] * s[1] * s[2])
        meta["memory"] = memory_rows(n, c, kk, args.dtypes.split(","), device)
        print("\nextra memory of grt forward+backward (peak over the bytes of the four gradients):")
        print_table(meta["memory"], ["case", "dtype", "backward", "peak_MB", "peak_over_grads"])
    print(f"device: {name}")
    if args.json:
        write_json(args.json, rows, meta)


if __name__ == "__main__":
    main()
