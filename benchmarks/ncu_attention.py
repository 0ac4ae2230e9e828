"""One launch of each attention kernel under trial, for Nsight Compute (``ncu``) to read.

``bench_attention.py`` times the kernels; this script only launches them, once each (ncu replays
each launch for its counters), so that ``ncu`` can report where each forward's time goes: DRAM and L2 throughput
against the card's peak, achieved occupancy, and the warp stall reasons (long scoreboard =
waiting on a global load).  Issue #11 asks why grt's forward reaches 56-66% of the copy
bandwidth roofline where a plain Triton forward reaches 86-100%; the counters say whether the
CUDA forward is short of loads in flight, of occupancy, or of something else.

Launched, in this order, at each ``--sizes`` entry and dtype, with kNN-ordered indices: the
CUDA forward in every schedule of ``GRT_ATTENTION_FWD`` (chunk8, the default, chunk4,
chunk8-prefetch, chunk4-prefetch), the Triton reference forward of ``bench_attention.py``
(BLOCK_N=32, BLOCK_C=min(64, C), 4 warps), and one forward+backward of the default schedule.
A marker line before each launch names it, so the kernels in ncu's report can be matched to
the schedules in order.  On the GPU machine (``gpu_session.sh`` stage ``ncu``)::

    ncu --clock-control none -k regex:'gva_|fwd' --section SpeedOfLight --section Occupancy \\
        --section WarpStateStats --section MemoryWorkloadAnalysis \\
        python3 benchmarks/ncu_attention.py --sizes 200000x64x16 --dtypes float32,bfloat16
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import device_name  # noqa: E402
from bench_attention import DTYPES, FWD_VARIANTS, fwd_variant, inputs, knn_indices, triton_kernel  # noqa: E402

from grt.ops import gaussian_vector_attention as gva  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="200000x64x16", help="comma list of NxCxK (default: %(default)s)")
    ap.add_argument("--dtypes", default="float32,bfloat16", help="comma list (default: %(default)s)")
    ap.add_argument("--no-backward", action="store_true", help="skip the forward+backward launch")
    args = ap.parse_args(argv)
    text = args.sizes
    try:
        args.sizes = [tuple(int(x) for x in s.split("x")) for s in text.split(",")]
        if any(len(s) != 3 or min(s) < 1 for s in args.sizes):
            raise ValueError
    except ValueError:
        ap.error(f"--sizes takes NxCxK entries of positive integers, got {text!r}")
    bad = [d for d in args.dtypes.split(",") if d not in DTYPES]
    if bad:
        ap.error(f"--dtypes: unknown {bad} (one of {sorted(DTYPES)})")
    args.dtypes = [DTYPES[d] for d in args.dtypes.split(",")]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    device = torch.device("cuda")
    print(f"device: {device_name(device)}", flush=True)
    launch = triton_kernel()
    for n, c, kk in args.sizes:
        idx = knn_indices(n, kk, device)
        for dtype in args.dtypes:
            q, k, v, pe, gout = inputs(n, c, kk, dtype, device)
            for variant in FWD_VARIANTS:
                with fwd_variant(f"grt:{variant}"), torch.no_grad():
                    print(f"launch: ({n}, {c}, {kk}) {dtype} grt forward {variant}", flush=True)
                    gva(q, k, v, pe, idx, check_idx=False)
                    torch.cuda.synchronize()
            if launch is not None:  # (its first call compiles on the host: the one launch is profiled)
                print(f"launch: ({n}, {c}, {kk}) {dtype} triton forward BLOCK_N=32", flush=True)
                launch(q, k, v, pe, idx, 32, min(64, c), 4)
                torch.cuda.synchronize()
            if not args.no_backward:
                leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
                print(f"launch: ({n}, {c}, {kk}) {dtype} grt forward+backward chunk8", flush=True)
                torch.autograd.grad(gva(*leaves, idx, check_idx=False), leaves, gout)
                torch.cuda.synchronize()
    print("ncu_attention: done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
