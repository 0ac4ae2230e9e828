"""Dispatched operator counts of the Gaussian Radar Transformer: a launch budget that any machine can check.

On a GPU at radar size the network is bound by launches and host work, not by the device's
arithmetic (``benchmarks/RESULTS.md``), so the number of operators a forward or backward
dispatches is the figure that changes when work is fused or removed.  This script counts them
with a ``TorchDispatchMode`` on the CPU (or any device), by operator name:

* ``infer_1``: the eval forward (``inference_mode``) of one 600-point cloud;
* ``infer_b4``: the eval forward of 4 clouds of 300, 500, 700 and 900 points;
* ``train_b4_forward`` / ``train_b4_backward``: the forward with cross-entropy, and the backward,
  of a training step on that batch (``num_samples`` given, as ``grt train`` does).

For the eval forwards it also counts the operators of the positions-only chain
(``geometry``: kNN, FPS, relative positions, positional encodings, the AUS position terms,
``GaussianRadarTransformer._geometry``), which ``grt.nn.streams`` can run on a side stream
beside the rest, the feature chain.

Counted: every operator that reaches the dispatcher below autograd, except views and other
metadata-only operators (``view``, ``slice``, ``expand``, ``detach``, ``resolve_conj`` ...,
and a ``to`` that returns its input), which launch nothing on a GPU.  An operator is not a kernel (a GEMM with bias is one operator
and one or two kernels, ``index_add`` of a backward comes with a zero fill, and a grt op of
three CUDA kernels counts once), so the counts compare trees, not devices.  Counts depend on
neither the timing nor the machine's load: the same tree gives the same counts anywhere.

    python benchmarks/count_ops.py                      # every case, the top operators of each
    python benchmarks/count_ops.py --cases infer_1 --top 40 --json ops.json
    python benchmarks/count_ops.py --twin-ops layer_norm_gelu,segment_softmax   # the twins' counts
"""

from __future__ import annotations

import argparse
import collections
import os
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import write_json  # noqa: E402

import grt  # noqa: E402
from grt import ops  # noqa: E402
from grt.nn import GaussianRadarTransformer  # noqa: E402

CASES = ("infer_1", "infer_b4", "train_b4_forward", "train_b4_backward")
#: Operators that only make a new view or read metadata: no kernel on any device.
METADATA = frozenset("""view _unsafe_view alias as_strided expand slice select unsqueeze squeeze t transpose
    permute detach unbind split split_with_sizes chunk narrow reshape flatten resolve_conj resolve_neg
    lift_fresh view_as_real view_as_complex""".split())
TWINS = ("segment_softmax", "layer_norm_gelu")


class _Counter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.counts = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        out = func(*args, **(kwargs or {}))
        # under inference_mode a conversion reaches the mode as "to", also when it returns its input
        if name not in METADATA and not (name == "to" and out is args[0]):
            self.counts[name] += 1
        return out


def _batch(sizes, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    points = torch.rand(n, 2, generator=g) * 120 - 60
    features = torch.cat([points / 30, torch.randn(n, 2, generator=g)], 1)
    labels = torch.randint(0, 6, (n,), generator=g)
    offset = torch.tensor(sizes).cumsum(0)
    return [t.to(device) for t in (points, features, offset, labels)]


def count_geometry(model, device) -> dict:
    """Operators of the positions-only chain of the eval forward of each inference case."""
    out = {}
    for case in ("infer_1", "infer_b4"):
        points, _, offset, _ = _batch([600] if case == "infer_1" else [300, 500, 700, 900], device)
        with torch.inference_mode():
            with _Counter() as c:
                list(model._geometry(points, offset, model.level_offsets(offset), model.sample_counts(offset.cpu())))
        out[case] = sum(c.counts.values())
    return out


def count_case(model, case: str, device) -> collections.Counter:
    sizes = [600] if case == "infer_1" else [300, 500, 700, 900]
    points, features, offset, labels = _batch(sizes, device)
    counts = model.sample_counts(offset.cpu())
    if case.startswith("infer"):
        model.eval()
        with torch.inference_mode():
            model(points, features, offset, num_samples=counts)  # warm-up: lazy initialisation uncounted
            with _Counter() as c:
                model(points, features, offset, num_samples=counts)
        return c.counts
    model.train()
    loss = torch.nn.functional.cross_entropy(model(points, features, offset, num_samples=counts), labels)
    loss.backward()
    model.zero_grad(set_to_none=True)
    with _Counter() as c:
        loss = torch.nn.functional.cross_entropy(model(points, features, offset, num_samples=counts), labels)
    if case == "train_b4_forward":
        return c.counts
    with _Counter() as c:
        loss.backward()
    model.zero_grad(set_to_none=True)
    return c.counts


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--config", default="E", choices=sorted(grt.nn.TABLE_II))
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    p.add_argument("--twin-ops", default="", help="comma list of " + ", ".join(TWINS) +
                   ": count with these ops on their pure-PyTorch twins")
    p.add_argument("--top", type=int, default=12, help="operators listed per case")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    args.twin_ops = [t for t in args.twin_ops.split(",") if t]
    bad = sorted(set(args.twin_ops) - set(TWINS))
    if bad:
        p.error(f"--twin-ops: unknown op(s) {', '.join(bad)}; choose from {', '.join(TWINS)}")
    return args


def main(argv=None):
    args = parse_args(argv)
    fused = {name: getattr(ops, name) for name in args.twin_ops}
    torch.manual_seed(0)
    model = GaussianRadarTransformer(**grt.nn.TABLE_II[args.config]).to(args.device)
    rows = []
    try:
        for name in args.twin_ops:  # the network calls grt.ops.NAME at every use
            setattr(ops, name, getattr(ops.reference, name))
        geometry = count_geometry(model, args.device)
        for case in args.cases:
            counts = count_case(model, case, args.device)
            row = {"case": case, "ops": sum(counts.values()), "by_op": dict(counts.most_common())}
            if case in geometry:
                row["geometry_ops"] = geometry[case]
            rows.append(row)
            split = f" ({geometry[case]} geometry)" if case in geometry else ""
            print(f"{case:18s} {sum(counts.values()):5d} ops{split}   " +
                  ", ".join(f"{k} {v}" for k, v in counts.most_common(args.top)))
    finally:
        for name, op in fused.items():
            setattr(ops, name, op)
    print(f"device: {args.device}   torch {torch.__version__}   grt {grt.__version__}   config {args.config}"
          + (f"   twins: {', '.join(args.twin_ops)}" if args.twin_ops else ""))
    if args.json:
        write_json(args.json, rows, {"device": args.device, "config": args.config, "twin_ops": args.twin_ops})
    return rows


if __name__ == "__main__":
    main()
