"""Latency of ``grt.Predictor`` on one radar cloud (what a car's perception loop calls).

Times ``Predictor.predict(points, features)`` for one cloud of ``--points``
detections (numpy in, numpy labels out: host->device copy, forward, argmax,
device->host copy included) after warm-up, as the median of ``--reps`` calls,
for the default predictor (CUDA graphs of the ``torch.compile``'d forward) and
with ``compile=False`` (CUDA graphs of the eager forward), on CUDA also with
``tf32=True`` (the same graphs with TF32 matrix products), next to the eager
model called on device tensors with ``num_samples`` given.  The warm-up time
(compilation and capture) is printed, not timed.  The paper's network
(configuration E, default widths), random weights::

    python benchmarks/bench_predictor.py --points 600 --reps 200
    python benchmarks/bench_predictor.py --quick --no-compile   # only the eager-graph predictor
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

from _common import device_name, host_setup, median, print_table, report_compile_error, write_json  # noqa: E402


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
    ap.add_argument("--no-compile", action="store_true", help="skip the compiled predictor")
    args = ap.parse_args()
    reps = 50 if args.quick else args.reps
    device = torch.device(args.device)
    host_setup(device)  # the CPU: grt train's tuned heap, for every implementation alike
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    model = GaussianRadarTransformer().eval()
    predictors = {"graph": grt.Predictor(model, device=device, compile=False)}
    if device.type == "cuda":  # TF32 matrix products (grt.Predictor(tf32=True), opt-in)
        predictors["graph tf32"] = grt.Predictor(model, device=device, compile=False, tf32=True)
    if not args.no_compile:
        predictors["compiled graph"] = grt.Predictor(model, device=device, compile=True)
    rng = np.random.default_rng(0)
    rows = []
    for n in args.points:
        pts = rng.uniform(-60, 60, (n, 2)).astype(np.float32)
        feats = np.concatenate([pts / 30, rng.normal(size=(n, 2))], 1).astype(np.float32)
        dev_model = model.to(device)
        p_t, f_t = torch.from_numpy(pts).to(device), torch.from_numpy(feats).to(device)
        off = torch.tensor([n], device=device)
        counts = dev_model.sample_counts(off.cpu())
        with torch.inference_mode():
            ref = dev_model(p_t, f_t, off, num_samples=counts).argmax(1).cpu().numpy()
            e_ms = wall_ms(lambda: dev_model(p_t, f_t, off, num_samples=counts), reps, sync)
        row = dict(points=n, eager_ms=e_ms)
        for name, pred in predictors.items():
            t0 = time.perf_counter()
            for _ in range(5):
                labels = pred.predict(pts, feats)
            row[f"{name} warmup_s"] = time.perf_counter() - t0
            row[f"{name} ms"] = wall_ms(lambda: pred.predict(pts, feats), reps, sync)
            row[f"{name} speedup"] = e_ms / row[f"{name} ms"]
            row[f"{name} label_agreement"] = float((ref == labels).mean())
            if name == "compiled graph":
                row["compiled"] = pred.compiled  # False: compilation failed, eager fallback
                report_compile_error(pred)
        rows.append(row)
    print(f"device: {device_name(device)}")
    print_table(rows, list(dict.fromkeys(k for r in rows for k in r)))
    if args.json:
        write_json(args.json, rows, dict(device=device_name(device), reps=reps))


if __name__ == "__main__":
    main()
