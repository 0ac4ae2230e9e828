"""Our version of the paper's Table II on synthetic data: configuration E (GRT:
ADS + AUS + Gaussian attention) against configuration A (Point-Transformer-style
substitutes) after the same number of epochs, plus training and inference
throughput (clouds/s).

Self-contained: generates a synthetic RadarScenes-format set (~40 sequences),
loads it into memory, picks an epoch count that fits the time budget (from a
timed calibration of configuration E), trains E then A with the same recipe,
seed and epochs, and writes ``<out>/train_table2.json`` and ``<out>/train_table2.md``.

    python benchmarks/train_table2.py                      # GPU, <= ~6 min on one H100
    python benchmarks/train_table2.py --budget-s 120 --sequences 12 --device cpu   # smoke test

Throughput numbers: ``train_clouds_per_s`` = clouds per second of whole
training epochs (data loading, forward, backward, optimiser; mean over epochs
after the first); ``step_clouds_per_s`` = forward+backward+step alone on
pre-loaded device batches of ``--batch-size`` clouds (median of timed steps,
after warm-up, synchronised); ``infer_clouds_per_s`` = no-grad forward over
the validation split on pre-loaded device batches (median of 3 passes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _device_name(device) -> str:
    try:
        from _common import device_name

        return device_name(device)
    except Exception:  # noqa: BLE001 - helper optional
        return torch.cuda.get_device_name(device) if torch.device(device).type == "cuda" else "CPU"


class _InMemory(torch.utils.data.Dataset):
    def __init__(self, items):
        self.items = items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _load(ds, desc):
    t = time.perf_counter()
    items = [ds[i] for i in range(len(ds))]
    print(f"  loaded {len(items)} {desc} clouds in {time.perf_counter() - t:.1f} s "
          f"({sum(len(it['points']) for it in items) / max(1, len(items)):.0f} points/cloud)", flush=True)
    return _InMemory(items)


def _device_batches(dataset, batch_size, normalizer, device, limit=None):
    from grt.data import collate

    out = []
    n = len(dataset) if limit is None else min(limit * batch_size, len(dataset))
    for s in range(0, n, batch_size):
        b = collate([dataset[i] for i in range(s, min(n, s + batch_size))])
        out.append((b["points"].to(device), normalizer(b["features"]).to(device), b["offset"].to(device),
                    b["labels"].to(device)))
    return out


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_train_steps(model_cfg, batches, device, amp_dtype, lr, warmup=5, reps=20):
    """Median seconds of one optimiser step (forward, loss, backward, SGD) on pre-loaded batches."""
    from grt.data import CLASS_NAMES, IGNORE_INDEX
    from grt.losses import GRTLoss, class_weights
    from grt.runs import build_model

    torch.manual_seed(0)
    model = build_model(model_cfg).to(device).train()
    crit = GRTLoss(class_weights(len(CLASS_NAMES), CLASS_NAMES.index("static")), IGNORE_INDEX).to(device)
    opt = torch.optim.SGD(model.parameters(), lr=lr, momentum=0.9)
    times = []
    for i in range(warmup + reps):
        p, f, o, y = batches[i % len(batches)]
        _sync(device)
        t = time.perf_counter()
        with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            logits = model(p, f, o)
        loss, _ = crit(logits, y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]


@torch.no_grad()
def time_inference(model, batches, device, amp_dtype, passes=3):
    model.eval()
    for p, f, o, _ in batches[:3]:  # warm-up
        with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            model(p, f, o)
    clouds = sum(int(o.numel()) for _, _, o, _ in batches)
    rates = []
    for _ in range(passes):
        _sync(device)
        t = time.perf_counter()
        for p, f, o, _ in batches:
            with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
                model(p, f, o)
        _sync(device)
        rates.append(clouds / (time.perf_counter() - t))
    rates.sort()
    return rates[len(rates) // 2]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="existing RadarScenes-format root (default: generate one)")
    ap.add_argument("--sequences", type=int, default=40, help="synthetic sequences to generate (default: %(default)s)")
    ap.add_argument("--epochs", type=int, default=None, help="epochs per configuration (default: fit --budget-s)")
    ap.add_argument("--max-epochs", type=int, default=30, help="cap of the automatic epoch count (default: %(default)s)")
    ap.add_argument("--budget-s", type=float, default=300.0,
                    help="wall-clock budget of the whole script, data generation included (default: %(default)s)")
    ap.add_argument("--batch-size", type=int, default=32, help="clouds per step (default: %(default)s)")
    ap.add_argument("--lr", type=float, default=0.05, help="initial learning rate (default: %(default)s)")
    ap.add_argument("--widths", default="32,64,128,256,512", help="model widths (default: the paper's)")
    ap.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA")
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=4, help="DataLoader workers (default: %(default)s)")
    ap.add_argument("--configs", default="E,A", help="Table II configurations to train (default: %(default)s)")
    ap.add_argument("--out", default="benchmarks/results", help="output folder (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    import grt  # noqa: F401
    from grt.data import CLASS_NAMES, IGNORE_INDEX, FeatureNormalizer, synthetic
    from grt.evaluate import majority_baseline
    from grt.nn import TABLE_II, ModelConfig
    from grt.runs import open_split, resolve_device
    from grt.train import TrainConfig, train

    device = resolve_device(args.device)
    amp_dtype = torch.bfloat16 if (args.amp and device.type == "cuda") else None
    widths = tuple(int(w) for w in args.widths.split(","))
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="grt_table2_"))
    print(f"[table2] device: {_device_name(device)}; torch {torch.__version__}; work dir {work}", flush=True)

    # ---- data
    if args.data:
        root = Path(args.data)
        t_gen = 0.0
    else:
        t = time.perf_counter()
        try:  # the generator parallelises over sequences when it takes a worker count
            root = synthetic.generate(work / "synthetic", sequences=args.sequences, seed=args.seed,
                                      workers=min(16, os.cpu_count() or 1))
        except TypeError:
            root = synthetic.generate(work / "synthetic", sequences=args.sequences, seed=args.seed)
        t_gen = time.perf_counter() - t
        print(f"[table2] generated {args.sequences} synthetic sequences in {t_gen:.1f} s", flush=True)
    features = ("x", "y", "v", "rcs")
    train_set = _load(open_split(root, "train", features), "train")
    val_set = _load(open_split(root, "val", features), "val")
    normalizer = FeatureNormalizer().fit(train_set)
    n_train, n_val = len(train_set), len(val_set)

    # ---- calibration: step time of configuration E, and the epoch count that fits the budget
    base_cfg = dict(in_channels=4, num_classes=len(CLASS_NAMES), widths=widths, num_neighbors=16)
    train_batches = _device_batches(train_set, args.batch_size, normalizer, device, limit=8)
    val_batches = _device_batches(val_set, args.batch_size, normalizer, device)
    step_s = {}
    for c in configs:
        step_s[c] = time_train_steps({**base_cfg, **TABLE_II[c]}, train_batches, device, amp_dtype, args.lr)
        print(f"[table2] config {c}: {step_s[c] * 1e3:.1f} ms/step of {args.batch_size} clouds "
              f"-> {args.batch_size / step_s[c]:.1f} clouds/s (forward+backward+step)", flush=True)
    steps_per_epoch = math.ceil(n_train / args.batch_size)
    val_s = sum(step_s.values()) / len(step_s) / 3 * math.ceil(n_val / args.batch_size)  # rough eval cost
    epoch_s = {c: step_s[c] * steps_per_epoch * 1.25 + val_s for c in configs}  # 25% for data loading etc.
    elapsed = time.perf_counter() - t_start
    remaining = 0.92 * (args.budget_s - elapsed) - 15.0  # reserve: inference timing, writing, slack
    if args.epochs is not None:
        epochs = args.epochs
    else:
        epochs = int(max(1, min(args.max_epochs, remaining // max(1e-6, sum(epoch_s.values())))))
    print(f"[table2] {n_train} train / {n_val} val clouds, {steps_per_epoch} steps/epoch; "
          f"{remaining:.0f} s left -> {epochs} epochs per configuration", flush=True)

    # ---- train each configuration with the same recipe and epochs
    results = {}
    for c in configs:
        t = time.perf_counter()
        cfg = TrainConfig(data=str(root), out=str(work / f"run_{c}"), epochs=epochs, batch_size=args.batch_size,
                          lr=args.lr, device=str(device.type), amp=amp_dtype is not None, workers=args.workers,
                          seed=args.seed, model=ModelConfig(widths=widths, **TABLE_II[c]), overwrite=True,
                          progress=False)
        res = train(cfg, train_set=train_set, val_set=val_set)
        wall = time.perf_counter() - t
        hist = res.history
        rates = [h["train_clouds_per_s"] for h in hist[1:]] or [hist[0]["train_clouds_per_s"]]
        infer = time_inference(res.model, val_batches, device, amp_dtype)
        m = res.last_metrics
        results[c] = {
            "switches": TABLE_II[c],
            "epochs": epochs,
            "val_miou": m["miou"], "val_f1": m["f1"],
            "best_val_miou": res.best_miou,
            "val_iou": {k: v["iou"] for k, v in m["per_class"].items()},
            "train_clouds_per_s": sum(rates) / len(rates),
            "step_clouds_per_s": args.batch_size / step_s[c],
            "infer_clouds_per_s": infer,
            "train_wall_s": wall,
            "num_parameters": sum(p.numel() for p in res.model.parameters()),
            "miou_curve": [h.get("val_miou") for h in hist],
        }
        print(f"[table2] config {c}: val mIoU {100 * m['miou']:.1f} F1 {100 * m['f1']:.1f} after {epochs} epochs "
              f"({wall:.0f} s); train {results[c]['train_clouds_per_s']:.0f} clouds/s, "
              f"inference {infer:.0f} clouds/s", flush=True)
        cm = m["confusion_matrix"]
    base = majority_baseline(torch.tensor(cm), list(CLASS_NAMES))

    meta = {"device": _device_name(device), "torch": torch.__version__, "amp": "bf16" if amp_dtype else "fp32",
            "sequences": args.sequences if not args.data else None, "num_train_clouds": n_train,
            "num_val_clouds": n_val, "batch_size": args.batch_size, "lr": args.lr, "widths": list(widths),
            "epochs": epochs, "seed": args.seed, "generate_s": t_gen,
            "total_s": time.perf_counter() - t_start,
            "majority_baseline_val_miou": base["miou"],
            "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:]))}
    (out / "train_table2.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))

    names = list(CLASS_NAMES)
    lines = [
        f"Device: {meta['device']} (torch {meta['torch']}, {meta['amp']}); synthetic data: "
        f"{n_train} train / {n_val} val clouds; {epochs} epochs, batch {args.batch_size}, lr {args.lr}, "
        f"widths {','.join(map(str, widths))}, seed {args.seed}; total {meta['total_s']:.0f} s.",
        "",
        "| config | ADS | AUS | attention | val mIoU | val F1 | " + " | ".join(names) + " | train clouds/s | step clouds/s | inference clouds/s |",
        "|---|---|---|---|---|---|" + "---|" * len(names) + "---|---|---|",
    ]
    for c, r in results.items():
        sw = r["switches"]
        ious = " | ".join("-" if r["val_iou"][n] is None else f"{100 * r['val_iou'][n]:.1f}" for n in names)
        lines.append(f"| {c} | {'x' if sw['ads'] else ''} | {'x' if sw['aus'] else ''} | {sw['attention']} | "
                     f"{100 * r['val_miou']:.1f} | {100 * r['val_f1']:.1f} | {ious} | "
                     f"{r['train_clouds_per_s']:.0f} | {r['step_clouds_per_s']:.0f} | {r['infer_clouds_per_s']:.0f} |")
    lines.append(f"| majority class | | | | {100 * base['miou']:.1f} | {100 * base['f1']:.1f} | "
                 + " | ".join("-" if base['per_class'][n]['iou'] is None else f"{100 * base['per_class'][n]['iou']:.1f}" for n in names)
                 + " | | | |")
    md = "\n".join(lines)
    (out / "train_table2.md").write_text(md + "\n")
    print("\n" + md)
    print(f"\n[table2] wrote {out / 'train_table2.json'} and {out / 'train_table2.md'} "
          f"in {meta['total_s']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
