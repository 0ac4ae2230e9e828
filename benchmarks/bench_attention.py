"""Micro-benchmark of the fused Gaussian vector attention (grt.ops.gaussian_vector_attention).

For each (N, C, K), dtype and index pattern it times

* ``grt``: the fused kernels,
* ``eager``: the pure-PyTorch reference (grt.ops.reference),
* ``compile``: ``torch.compile`` of the reference,
* ``grt_det`` (optional): grt with ``torch.use_deterministic_algorithms(True)``
  (the CSR backward instead of atomics),

forward (under ``no_grad``) and forward+backward (``autograd.grad`` of all
four inputs), with CUDA events, warm-up, L2 flushed between repetitions and
the median taken.  It reports achieved bandwidth against the minimum bytes

* forward: q, k, v, pe, idx read once, out written once;
* forward+backward: that pass twice (the backward re-reads the inputs, and
  grad_out in place of out) plus writing the four gradients,

as a fraction of the device's measured copy bandwidth, and the peak extra
memory of forward+backward.  Index patterns: ``knn`` = exact K nearest
neighbours of uniformly random 2-D points stored in Morton (Z-curve) order,
what a real model sees; ``random`` = uniform random rows (worst case).

    python benchmarks/bench_attention.py                       # CUDA, full table
    python benchmarks/bench_attention.py --device cpu          # CPU, (20000, 32, 16)
    python benchmarks/bench_attention.py --json out.json
    python benchmarks/bench_attention.py --smoke               # tiny fwd+bwd (compute-sanitizer)
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import copy_bandwidth, device_name, peak_memory, print_table, time_fn, write_json  # noqa: E402

import grt  # noqa: E402
from grt.ops import gaussian_vector_attention as gva  # noqa: E402
from grt.ops.reference import gaussian_vector_attention as ref_gva  # noqa: E402

SIZES = [(20_000, 32, 16), (20_000, 128, 16), (200_000, 64, 16), (1_000_000, 32, 16)]
DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16, "float64": torch.float64}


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
    fwd = es * (n * c + 2 * m * c + n * k * c + n * c) + 8 * n * k
    grads = es * (n * c + 2 * m * c + n * k * c)
    return fwd, 2 * fwd + grads, grads


# --------------------------------------------------------------------------- runs


def bench_case(n, c, kk, dtype, pattern, idx, impls, device, copy_bw, reps, compiled):
    g = torch.Generator(device="cpu").manual_seed(n + c)
    mk = lambda *s: torch.randn(*s, generator=g).to(device=device, dtype=dtype)  # noqa: E731
    q, k, v = mk(n, c), mk(n, c), mk(n, c)
    pe = mk(n, kk, c)
    gout = mk(n, c)
    fbytes, fbbytes, gbytes = min_bytes(n, n, kk, c, torch.finfo(dtype).bits // 8)
    leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
    rows = []
    for impl in impls:
        if impl in ("grt", "grt_det"):
            f = lambda *a: gva(*a, check_idx=False)  # noqa: E731
        elif impl == "eager":
            f = ref_gva
        else:
            f = compiled

        def fwd():
            with torch.no_grad():
                return f(q, k, v, pe, idx)

        def fwdbwd():
            prev = torch.are_deterministic_algorithms_enabled()
            torch.use_deterministic_algorithms(impl == "grt_det" or prev)
            try:
                out = f(*leaves, idx)
                return torch.autograd.grad(out, leaves, gout)
            finally:
                torch.use_deterministic_algorithms(prev)

        row = dict(N=n, C=c, K=kk, dtype=str(dtype).replace("torch.", ""), idx=pattern, impl=impl)
        try:
            tf = time_fn(fwd, device, warmup=3, reps=reps)
            tfb = time_fn(fwdbwd, device, warmup=3, reps=reps)
            mem = peak_memory(fwdbwd, device)
        except torch.OutOfMemoryError:
            torch.cuda.empty_cache()
            rows.append({**row, "fwd_ms": float("nan")})
            continue
        row.update(
            fwd_ms=tf,
            fwd_GBs=fbytes / tf / 1e6,
            fwd_roof=fbytes / tf / 1e-3 / copy_bw if copy_bw else float("nan"),
            fb_ms=tfb,
            fb_GBs=fbbytes / tfb / 1e6,
            fb_roof=fbbytes / tfb / 1e-3 / copy_bw if copy_bw else float("nan"),
            fb_peak_MB=mem / 2**20,
            peak_over_grads=mem / gbytes,
        )
        rows.append(row)
        del fwd, fwdbwd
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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtypes", default=None, help="comma list (default: float32,float16,bfloat16 on CUDA; float32 on CPU)")
    p.add_argument("--sizes", default=None, help="comma list of NxCxK, e.g. 20000x32x16")
    p.add_argument("--patterns", default="knn,random")
    p.add_argument("--impls", default="grt,eager,compile")
    p.add_argument("--baseline-dtypes", default="float32", help="dtypes for which eager/compile are timed too")
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--json", default=None)
    p.add_argument("--smoke", action="store_true")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if args.smoke:
        smoke(device)
        return
    if args.dtypes:
        dtypes = args.dtypes.split(",")
    else:
        dtypes = ["float32", "float16", "bfloat16"] if device.type == "cuda" else ["float32"]
    if args.sizes:
        sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    else:
        sizes = SIZES if device.type == "cuda" else [SIZES[0]]
    impls = args.impls.split(",")
    copy_bw = copy_bandwidth(device) if device.type == "cuda" else 0.0
    compiled = torch.compile(ref_gva, dynamic=True) if "compile" in impls else None
    print(f"device: {device_name(device)}; copy bandwidth {copy_bw / 1e12:.3f} TB/s", flush=True)
    rows = []
    for n, c, kk in sizes:
        patterns = {}
        for pat in args.patterns.split(","):
            patterns[pat] = knn_indices(n, kk, device) if pat == "knn" else random_indices(n, n, kk, device)
        for dname in dtypes:
            dtype = DTYPES[dname]
            use = [i for i in impls if i.startswith("grt") or dname in args.baseline_dtypes.split(",")]
            for pat, idx in patterns.items():
                rows += bench_case(n, c, kk, dtype, pat, idx, use, device, copy_bw, args.reps, compiled)
                print_table(rows[-len(use):], COLUMNS)
                sys.stdout.flush()
        del patterns
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print()
    print(f"== {device_name(device)}, copy bandwidth {copy_bw / 1e12:.3f} TB/s ==")
    print_table(rows, COLUMNS)
    # speed-ups of grt against the baselines
    print()
    for r in rows:
        if r["impl"] != "grt" or "fb_ms" not in r:
            continue
        same = [o for o in rows if not o["impl"].startswith("grt") and all(o[key] == r[key] for key in ("N", "C", "K", "dtype", "idx"))]
        msg = ", ".join(f"{o['impl']}: fwd x{o['fwd_ms'] / r['fwd_ms']:.2f} fb x{o['fb_ms'] / r['fb_ms']:.2f}" for o in same if "fb_ms" in o)
        if msg:
            print(f"grt speed-up at ({r['N']}, {r['C']}, {r['K']}) {r['dtype']} {r['idx']}: {msg}")
    if args.json:
        write_json(args.json, rows, {"device": device_name(device), "copy_bandwidth_Bps": copy_bw, "grt": grt.__version__})


COLUMNS = ["N", "C", "K", "dtype", "idx", "impl", "fwd_ms", "fwd_GBs", "fwd_roof", "fb_ms", "fb_GBs", "fb_roof", "fb_peak_MB", "peak_over_grads"]

if __name__ == "__main__":
    main()
