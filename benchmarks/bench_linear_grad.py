"""The weight gradient of ``Linear(D -> C)`` on the positional encodings' rows, in both orientations.

``nn.Linear`` multiplies by the view ``weight.t()``, so autograd forms the weight's gradient as
``grad_out.t() @ input``, a ``(C, M) x (M, D)`` product; ``grt.nn.linear.NarrowLinear``
multiplies by a contiguous copy instead, and the gradient becomes ``(input.t() @ grad_out).t()``
(``docs/model.md``).  For each ``(M, C)`` of the paper's network (``M`` = points x 16 neighbours
at each level of a 32-cloud batch) this times, on one device:

* ``gemm t(g)@x`` / ``gemm t(t(x)@g)``: the two products alone;
* ``linear`` / ``contiguous``: forward + backward of the layer written as ``F.linear`` and as
  ``addmm(bias, x, weight.t().contiguous())`` (what NarrowLinear ran on the CPU until the
  twentieth session; on CUDA it runs ``F.linear``, and this row says what the other form would
  give there);
* ``grt`` (CPU): forward + backward of :func:`grt.ops.narrow_linear`, what NarrowLinear runs on
  the CPU now (``grt ratio``: the faster of ``linear`` and ``contiguous`` over it).

Medians of ``--reps`` calls after a warm-up (CUDA events on a GPU; on the CPU the forms called
in turn, one call of each per round, so a slow spell of the machine falls on all alike), the
device's name printed::

    OMP_NUM_THREADS=2 python benchmarks/bench_linear_grad.py --device cpu
    python benchmarks/bench_linear_grad.py --device cuda --dims 2,3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import device_name, host_setup, print_table, time_many, write_json  # noqa: E402

import grt.ops  # noqa: E402

#: (rows M = points x 16, channels C) of the positional encodings at the five levels of the
#: paper's network on a 32-cloud batch of about 24k points
SHAPES = ((385504, 32), (192896, 64), (96592, 128), (48416, 256), (24320, 512))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dims", default="2", help="input widths D, comma-separated (default: %(default)s)")
    ap.add_argument("--reps", type=int, default=None, help="timed calls per case (default: 5 on the CPU, 30 on CUDA)")
    ap.add_argument("--quick", action="store_true", help="the three widest levels only")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    host_setup(device)  # the CPU: grt train's tuned heap, for every implementation alike
    reps = args.reps or (30 if device.type == "cuda" else 5)
    print(f"device: {device_name(device)}; torch {torch.__version__}")
    g = torch.Generator().manual_seed(0)
    rows = []
    for d in (int(x) for x in args.dims.split(",")):
        for m, c in SHAPES[2:] if args.quick else SHAPES:
            x = torch.randn(m, d, generator=g).to(device)
            grad = torch.randn(m, c, generator=g).to(device)
            weight = torch.randn(c, d, generator=g).to(device).requires_grad_()
            bias = torch.randn(c, generator=g).to(device).requires_grad_()

            def step(form):
                weight.grad = bias.grad = None
                if form == "grt":
                    y = grt.ops.narrow_linear(x, weight, bias)
                elif form == "linear":
                    y = F.linear(x, weight, bias)
                else:
                    y = torch.addmm(bias, x, weight.t().contiguous())
                y.backward(grad)

            calls = {
                "gemm t(g)@x": lambda: grad.t() @ x,
                "gemm t(t(x)@g)": lambda: (x.t() @ grad).t(),
                "linear": lambda: step("linear"),
                "contiguous": lambda: step("contiguous"),
            }
            if device.type == "cpu":
                calls["grt"] = lambda: step("grt")
            t = time_many(calls, device, reps=reps)  # the CPU: in turn, so the ratios see the same spells
            rows.append({"D": d, "M": m, "C": c, **{k: round(v, 4) for k, v in t.items()},
                         "gemm ratio": round(t["gemm t(g)@x"] / t["gemm t(t(x)@g)"], 2),
                         "layer ratio": round(t["linear"] / t["contiguous"], 2),
                         **({"grt ratio": round(min(t["linear"], t["contiguous"]) / t["grt"], 2)} if "grt" in t else {})})
    print("milliseconds (ratio: the nn.Linear form's time over the other's)")
    print_table(rows, list(rows[0]))
    if args.json:
        write_json(args.json, rows, {"device": device_name(device)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
