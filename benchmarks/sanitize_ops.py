"""Every grt kernel once on small ragged batches, for ``compute-sanitizer``.

Runs fps (the block-per-cloud kernel at each warp count and the multi-block
kernel), knn (the small-cloud and the general kernel) and the fused attention
forward+backward (both modes, with and without ``pe_in_value``,
float32/float16/bfloat16/float64, atomics and the deterministic path; the
vector and scalar paths, strided q/k/v rows and a neighbour-chunk tail) on
ragged batches with empty, 1-point and fewer-than-k clouds, and segment_softmax forward+backward
(2-D and masked 3-D scores, every dtype, a cloud over several blocks) and layer_norm_gelu
forward+backward (every width class), and checks each
against the CPU kernel.  Meant to be run as::

    compute-sanitizer --tool memcheck  python benchmarks/sanitize_ops.py
    compute-sanitizer --tool racecheck python benchmarks/sanitize_ops.py --fast

and prints ``sanitize_ops: N checks ok`` at the end (any mismatch raises).
"""

from __future__ import annotations

import argparse
import os

import torch

import grt
from grt.ops import fps, gaussian_vector_attention, knn, sample_offsets, segment_softmax

SIZES = (0, 1, 3, 17, 300, 0, 64, 700)


def ragged(sizes, dim, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    points = (torch.rand(n, dim, generator=g, dtype=torch.float64) * 200 - 100).to(dtype)
    return points, torch.tensor(sizes).cumsum(0)


def check_fps(checks: list, warps) -> None:
    os.environ["GRT_FPS_SMALL_WARPS"] = str(warps)
    for dim, dtype in ((2, torch.float32), (3, torch.float64)):
        points, offset = ragged(SIZES, dim, dtype, seed=dim)
        new = sample_offsets(offset, 0.5)
        cpu = fps(points, offset, new)
        gpu = fps(points.cuda(), offset.cuda(), new.cuda(), num_samples=int(new[-1])).cpu()
        assert torch.equal(cpu, gpu), f"fps mismatch (warps {warps}, D {dim}, {dtype})"
        checks.append(f"fps warps={warps} D={dim} {dtype}")
    os.environ.pop("GRT_FPS_SMALL_WARPS")


def check_knn(checks: list, small) -> None:
    """knn with GRT_KNN_SMALL set to ``small`` (None: the automatic choice, the
    small-cloud kernel at these sizes for k <= 32; "0": the general kernel)."""
    if small is not None:
        os.environ["GRT_KNN_SMALL"] = small
    for dim, dtype in ((2, torch.float32), (3, torch.float64)):
        points, offset = ragged(SIZES, dim, dtype, seed=5 + dim)
        for k in (1, 16, 40):
            i_c, d_c = knn(points, offset, points, offset, k)
            i_g, d_g = knn(points.cuda(), offset.cuda(), points.cuda(), offset.cuda(), k)
            assert torch.equal(i_c, i_g.cpu()), f"knn idx GRT_KNN_SMALL={small} k={k} {dtype}"
            assert torch.allclose(d_c, d_g.cpu(), rtol=1e-6, atol=0), f"knn dist GRT_KNN_SMALL={small} k={k} {dtype}"
            checks.append(f"knn GRT_KNN_SMALL={small} k={k} D={dim} {dtype}")
    os.environ.pop("GRT_KNN_SMALL", None)


# (C, K, strided q/k/v): the 16-byte vector path with whole neighbour chunks;
# strided rows with a chunk tail (K = 13) on the vector path (row stride 3C)
# and on the scalar path (C = 5)
ATTENTION_LAYOUTS = ((24, 16, False), (24, 13, True), (5, 13, True))


def attention_inputs(n, c, kk, strided, dev, dt, seed):
    """q, k, v, pe as float64-seeded leaves; q, k, v column chunks of one (n, 3C) tensor if strided."""
    g = torch.Generator().manual_seed(seed)
    qkv = (torch.randn(n, 3 * c, generator=g, dtype=torch.float64) * 0.5).to(dev, dt)
    pe = (torch.randn(n, kk, c, generator=g, dtype=torch.float64) * 0.5).to(dev, dt).requires_grad_()
    if strided:
        qkv.requires_grad_()
        return (*qkv.split(c, 1), pe), (qkv, pe)
    q, k, v = (t.contiguous().requires_grad_() for t in qkv.split(c, 1))
    return (q, k, v, pe), (q, k, v, pe)


def check_attention(checks: list, fast: bool) -> None:
    points, offset = ragged(SIZES, 2, torch.float32, seed=7)
    idx16, _ = knn(points, offset, points, offset, 16)
    n = points.shape[0]
    dtypes = (torch.float32,) if fast else (torch.float32, torch.float16, torch.bfloat16, torch.float64)
    for c, kk, strided in ATTENTION_LAYOUTS:
        idx = idx16[:, :kk].contiguous()
        for dtype in dtypes:
            for mode in ("gaussian", "softmax"):
                for pe_in_value in (True, False):
                    for det in ((False,) if fast else (False, True)):
                        torch.use_deterministic_algorithms(det)
                        outs = []
                        for dev in ("cpu", "cuda"):
                            dt = dtype if dev == "cuda" else torch.float64
                            args, leaves = attention_inputs(n, c, kk, strided, dev, dt, seed=9)
                            out = gaussian_vector_attention(*args, idx.to(dev), mode, pe_in_value)
                            out.float().square().sum().backward()
                            outs.append([out.detach().double().cpu()] + [t.grad.double().cpu() for t in leaves])
                        names = ("out", "qkv", "pe") if strided else ("out", "q", "k", "v", "pe")
                        tol = 1e-4 if dtype in (torch.float32, torch.float64) else 5e-2
                        for name, a, b in zip(names, *outs):
                            if name == "q" and mode == "softmax":
                                continue  # exactly 0: a softmax over j does not change when q shifts every z
                            if name == "qkv" and mode == "softmax":
                                a, b = a[:, c:], b[:, c:]  # the same for the q columns
                            err = (a - b).norm() / b.norm().clamp_min(1.0)
                            what = f"attention C={c} K={kk} strided={strided} {dtype} {mode} pe_in_value={pe_in_value} det={det}"
                            assert err < tol, f"{what}: {name} error {err}"
                        checks.append(f"attention C={c} K={kk} strided={strided} {dtype} {mode} "
                                      f"pe_in_value={pe_in_value} deterministic={det}")
    torch.use_deterministic_algorithms(False)


def check_segment_softmax(checks: list, fast: bool) -> None:
    """segment_softmax forward+backward, 2-D and masked 3-D scores, against the CPU kernel (float64)."""
    # one large cloud too, so a cloud spans several blocks (the partial/combine path)
    sizes = SIZES + ((5000,) if not fast else ())
    offset = torch.tensor(sizes).cumsum(0)
    n = int(offset[-1])
    g = torch.Generator().manual_seed(11)
    dtypes = (torch.float32,) if fast else (torch.float32, torch.float16, torch.bfloat16, torch.float64)
    for shape in ((n, 40), (n, 9, 33)):
        base = torch.randn(*shape, generator=g, dtype=torch.float64) * 3
        mask = torch.rand(n, shape[1], generator=g) > 0.3 if len(shape) == 3 else None
        grad = torch.randn(*shape, generator=g, dtype=torch.float64)
        for dtype in dtypes:
            for mean_one in (False, True):
                res = []
                for dev in ("cpu", "cuda"):
                    # the same rounded scores on both sides; the CPU computes in float64
                    x = base.to(dtype).to(dev, torch.float64 if dev == "cpu" else dtype).requires_grad_()
                    m = None if mask is None else mask.to(dev)
                    w = segment_softmax(x, offset.to(dev), mask=m, mean_one=mean_one)
                    (w.double() * grad.to(dev)).sum().backward()
                    res.append((w.detach().double().cpu(), x.grad.double().cpu()))
                tol = 1e-4 if dtype in (torch.float32, torch.float64) else 2e-2
                what = f"segment_softmax {tuple(shape)} {dtype} mean_one={mean_one}"
                for name, a, b in zip(("weights", "grad"), *res):
                    err = (a - b).norm() / b.norm().clamp_min(1e-12)
                    assert err < tol, f"{what}: {name} error {err}"
                checks.append(what)


def check_layer_norm_gelu(checks: list, fast: bool) -> None:
    """torch.ops.grt.layer_norm_gelu forward+backward (every channels-per-lane class and the wide-row path)
    against the CPU op on the same rounded inputs."""
    op = torch.ops.grt.layer_norm_gelu.default
    g = torch.Generator().manual_seed(13)
    dtypes = (torch.float32,) if fast else (torch.float32, torch.float16, torch.bfloat16, torch.float64)
    for c in ((32, 300) if fast else (1, 32, 33, 100, 256, 512, 600)):
        n = 1000
        base = [torch.randn(n, c, generator=g, dtype=torch.float64) * 2, torch.rand(c, generator=g, dtype=torch.float64) + 0.5,
                torch.randn(c, generator=g, dtype=torch.float64), torch.randn(n, c, generator=g, dtype=torch.float64)]
        grad = torch.randn(n, c, generator=g, dtype=torch.float64)
        for dtype in dtypes:
            res = []
            for dev in ("cpu", "cuda"):
                leaves = [t.to(dtype).to(dev, torch.float64 if dev == "cpu" else dtype).requires_grad_() for t in base]
                y = op(*leaves[:3], 1e-5, leaves[3])[0]
                (y.double() * grad.to(dev)).sum().backward()
                res.append([y.detach().double().cpu()] + [t.grad.double().cpu() for t in leaves])
            tol = 1e-4 if dtype in (torch.float32, torch.float64) else 3e-2
            for name, a, b in zip(("y", "x", "weight", "bias", "residual"), *res):
                err = (a - b).norm() / b.norm().clamp_min(1.0)
                assert err < tol, f"layer_norm_gelu C={c} {dtype}: {name} error {err}"
            checks.append(f"layer_norm_gelu C={c} {dtype}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fast", action="store_true",
                    help="float32 attention only, fewer FPS variants (racecheck is slow)")
    args = ap.parse_args()
    checks: list = []
    for warps in ((0, 4) if args.fast else (0, 1, 2, 4, 8)):
        check_fps(checks, warps)
    for small in (None, "0"):
        check_knn(checks, small)
    check_attention(checks, args.fast)
    check_segment_softmax(checks, args.fast)
    check_layer_norm_gelu(checks, args.fast)
    torch.cuda.synchronize()
    print(f"sanitize_ops: {len(checks)} checks ok on {torch.cuda.get_device_name()} (grt {grt.__version__})")


if __name__ == "__main__":
    main()
