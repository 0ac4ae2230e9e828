"""Latency of ``grt.Predictor`` on one radar cloud (what a car's perception loop calls).

Times ``Predictor.predict(points, features)`` for one cloud of ``--points``
detections (numpy in, numpy labels out: host->device copy, forward, argmax,
device->host copy included) after warm-up, as the median of ``--reps`` calls,
next to the eager model called on device tensors with ``num_samples`` given.
The paper's network (configuration E, default widths), random weights::

    python benchmarks/bench_predictor.py --points 600 --reps 200
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import grt  # noqa: E402
from grt.nn import GaussianRadarTransformer  # noqa: E402

from _common import device_name, median, print_table, write_json  # noqa: E402


def wall_ms(fn, reps: int, sync) -> float:
    times = []
    for _ in range(reps):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--points", type=int, nargs="+", default=[600, 300, 900])
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--json", default=None)
    ap.add_argument("--quick", action="store_true", help="50 repetitions")
    args = ap.parse_args()
    reps = 50 if args.quick else args.reps
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    model = GaussianRadarTransformer().eval()
    pred = grt.Predictor(model, device=device)
    rng = np.random.default_rng(0)
    rows = []
    for n in args.points:
        pts = rng.uniform(-60, 60, (n, 2)).astype(np.float32)
        feats = np.concatenate([pts / 30, rng.normal(size=(n, 2))], 1).astype(np.float32)
        for _ in range(5):
            labels = pred.predict(pts, feats)
        p_ms = wall_ms(lambda: pred.predict(pts, feats), reps, sync)
        dev_model = model.to(device)
        p_t, f_t = torch.from_numpy(pts).to(device), torch.from_numpy(feats).to(device)
        off = torch.tensor([n], device=device)
        counts = dev_model.sample_counts(off.cpu())
        with torch.inference_mode():
            ref = dev_model(p_t, f_t, off, num_samples=counts).argmax(1).cpu().numpy()
            e_ms = wall_ms(lambda: dev_model(p_t, f_t, off, num_samples=counts), reps, sync)
        agree = float((ref == labels).mean())
        rows.append(dict(points=n, predictor_ms=p_ms, eager_ms=e_ms, speedup=e_ms / p_ms, label_agreement=agree))
    print(f"device: {device_name(device)}")
    print_table(rows, ["points", "predictor_ms", "eager_ms", "speedup", "label_agreement"])
    if args.json:
        write_json(args.json, rows, dict(device=device_name(device), reps=reps))


if __name__ == "__main__":
    main()
