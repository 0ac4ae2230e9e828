"""The paper's Tables II and III on synthetic data: every row trained with several
seeds until validation mIoU stops improving, reported as mean +- std.

Rows: Table II configurations A-E (``grt.nn.ModelConfig.table_ii``, input
x, y, v, rcs) and the Table III input-feature rows on configuration E (x,y;
x,y,rcs; x,y,v -- the fourth row, x,y,v,rcs, is row E of Table II and reuses its
runs): 8 rows x 3 seeds = 24 runs by default.  One command runs the whole grid::

    python benchmarks/train_grid.py --out $OUT/grid      # defaults sized for one H100 call < 9.5 min
    python benchmarks/train_grid.py --out /tmp/g --device cpu --sequences 3 --duration 2 \\
        --widths 8,16 --rows A,E --seeds 1 --max-epochs 1 --batch-size 16   # CPU smoke test

Sizing (defaults): the training step of the paper's network on 32 radar clouds
keeps an H100 busy ~19 ms of its ~27 ms wall time (``benchmarks/RESULTS.md``,
profile), so parallel processes only fill the idle gaps and the grid is bound by
GPU time: about 22 ms per step of 32 clouds of ~700 points.  24 sequences of
6 s give ~1,270 training clouds (40 steps, ~1 s of GPU per epoch with
validation), so 24 runs of ~15 epochs (cap 20) take ~6-8 min; more scenes of
shorter drives rather than fewer long ones, for variety.

How it runs: the synthetic data set (``grt.data.synthetic``, ``--data-seed``) is
generated once, decoded once into one pickle of in-memory clouds (in ``--work``,
reused by later calls with the same data flags and generator source), and each
run is a separate process (``--parallel`` at once on the one GPU,
``torch.set_num_threads(--threads)`` each: one process leaves the GPU idle
while it launches kernels, the others fill those gaps).  Runs are ordered seed by seed, so that a cut-short grid still has
every row.  A run drives ``grt.train.Trainer`` epoch by epoch (validation every
epoch) and stops by the plateau rule:

    stop after the first epoch at which the best validation mIoU has not risen
    by more than --min-delta for --patience validations in a row, or at
    --max-epochs.

The learning rate follows the recipe's cosine over ``--max-epochs`` (the cap),
so a run that stops early stops before the rate has annealed.  A run reports
the metrics of its best validation epoch (highest mIoU): the model selection
that "train until validation mIoU stops improving" implies, on the same split.

Each finished run writes ``<out>/runs/<row>_s<seed>.json`` at once (its whole
per-epoch curve), so a killed call keeps what finished and a rerun with the same
settings skips it (resumable).  ``--time-limit-s`` bounds the whole call: no run
is launched once less time is left than a finished run took, and a run that
would overrun stops after its epoch (status ``time-limit``, not counted in the
table, rerun by the next call).  A call on a fresh machine (the GPU machine of
the last call given back, its ``--out`` lost) goes on from the report brought
back: ``--resume-from that/grid.json`` copies its finished runs into ``--out``
after the same settings check.  Outputs: ``<out>/grid.json``, ``<out>/grid.md``
(card and command in the header) and ``<out>/grid.png`` (bar chart with error
bars of both tables).  The spread is over training seeds (initialisation, data
order, augmentation) on one generated data set.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

TABLE_II_ROWS = ("A", "B", "C", "D", "E")
#: Table III rows on configuration E: name -> input features ("E" itself is x,y,v,rcs).
TABLE_III_ROWS = {"xy": ("x", "y"), "xy_rcs": ("x", "y", "rcs"), "xy_v": ("x", "y", "v"),
                  "E": ("x", "y", "v", "rcs")}
#: The paper's validation-set results (F1, mIoU), Tables II and III.
PAPER = {"A": (74.0, 61.0), "B": (77.0, 64.7), "C": (77.3, 65.5), "D": (78.8, 66.8), "E": (79.4, 68.3),
         "xy": (56.0, 43.7), "xy_rcs": (63.7, 50.1), "xy_v": (75.0, 62.0)}
ALL_ROWS = TABLE_II_ROWS + tuple(r for r in TABLE_III_ROWS if r not in TABLE_II_ROWS)
#: How each finished run ended; "time-limit" runs are unfinished.
FINISHED = ("plateau", "max-epochs")
#: Flags that define a run's result: a finished run is reused only while they match.
RUN_DEFINING = ("sequences", "data_seed", "duration", "widths", "batch_size", "lr", "max_epochs", "patience",
                "min_delta", "amp", "tf32", "device", "generator")
#: The value of a run-defining setting that run records written before it existed were trained with.
SETTING_BEFORE_RECORDED = {"tf32": False}


def generator_digest() -> str:
    """12 hex digits of the synthetic generator's source: data (and runs) of another generator are not reused."""
    import hashlib

    from grt.data import synthetic

    return hashlib.sha256(Path(synthetic.__file__).read_bytes()).hexdigest()[:12]


def _setting_name(key: str) -> str:
    return "the generator (grt/data/synthetic.py)" if key == "generator" else f"--{key.replace('_', '-')}"


def row_spec(row: str) -> dict:
    """Model switches (a ``TABLE_II`` entry) and input features of grid row ``row``."""
    from grt.nn import TABLE_II

    config = row if row in TABLE_II_ROWS else "E"
    features = TABLE_III_ROWS.get(row, TABLE_III_ROWS["E"])
    return {"config": config, "switches": dict(TABLE_II[config]), "features": list(features)}


def feature_label(features) -> str:
    return ",".join("σ" if f == "rcs" else f for f in features)


# --------------------------------------------------------------------------- plateau rule


def last_improvement(mious, min_delta: float) -> int:
    """Index of the last validation that beat the best before it by more than ``min_delta``."""
    best, at = -math.inf, -1
    for i, m in enumerate(mious):
        if m > best + min_delta:
            best, at = m, i
    return at


def plateaued(mious, patience: int, min_delta: float) -> bool:
    """Whether the last ``patience`` validations brought no improvement above ``min_delta``."""
    return len(mious) - 1 - last_improvement(mious, min_delta) >= patience


# --------------------------------------------------------------------------- data (generated once, decoded once)


class InMemory(torch.utils.data.Dataset):
    """Decoded clouds held in memory, with the ``features`` names the training code reads."""

    def __init__(self, items, features):
        self.items, self.features = items, tuple(features)

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _compact(item: dict) -> dict:
    """What training reads of a cloud (no uuids; track ids as bytes: a quarter of the memory)."""
    return {"points": item["points"], "features": item["features"], "labels": item["labels"],
            "track_ids": np.asarray(item["track_ids"]).astype("S")}


def prepare_data(args, generator: str) -> Path:
    """Generate the synthetic set and decode its train and val splits into one pickle (reused if present)."""
    from grt._io import atomic_path
    from grt.data import FEATURE_NAMES, synthetic
    from grt.runs import open_split

    work = Path(args.work)
    name = f"n{args.sequences}_s{args.data_seed}_d{args.duration or 'var'}_{generator}"
    clouds = work / f"clouds_{name}.pkl"
    if clouds.is_file():
        print(f"[grid] reusing decoded data {clouds}", flush=True)
        return clouds
    t = time.perf_counter()
    root = work / f"synthetic_{name}"
    shutil.rmtree(root, ignore_errors=True)  # a partial tree of a killed call
    synthetic.generate(root, sequences=args.sequences, seed=args.data_seed, duration=args.duration or None,
                       workers=min(16, os.cpu_count() or 1))
    t_gen = time.perf_counter() - t
    splits = {}
    for split in ("train", "val"):
        ds = open_split(root, split, FEATURE_NAMES, cache_dir=work / "index")
        splits[split] = [_compact(ds[i]) for i in range(len(ds))]
    meta = {"features": list(FEATURE_NAMES), "generate_s": t_gen, "decode_s": time.perf_counter() - t - t_gen}
    with atomic_path(clouds) as tmp:
        with open(tmp, "wb") as f:
            pickle.dump({"meta": meta, **splits}, f, protocol=pickle.HIGHEST_PROTOCOL)
    shutil.rmtree(root, ignore_errors=True)
    print(f"[grid] {args.sequences} sequences: generated in {t_gen:.0f} s, decoded {len(splits['train'])} train / "
          f"{len(splits['val'])} val clouds in {meta['decode_s']:.0f} s -> {clouds}", flush=True)
    return clouds


def load_splits(path, features):
    """(train, val) :class:`InMemory` sets of the pickle ``path`` with the feature columns ``features``."""
    with open(path, "rb") as f:
        data = pickle.load(f)
    cols = [data["meta"]["features"].index(name) for name in features]

    def view(items):
        return InMemory([{**it, "features": np.ascontiguousarray(it["features"][:, cols])} for it in items],
                        features)

    return view(data["train"]), view(data["val"])


# --------------------------------------------------------------------------- one run (a child process)


def _best_metrics(metrics: dict) -> dict:
    return {"miou": metrics["miou"], "f1": metrics["f1"],
            "per_class": {k: {"iou": v["iou"], "f1": v["f1"]} for k, v in metrics["per_class"].items()}}


def train_run(spec: dict) -> dict | None:
    """Train one grid run by the plateau rule; its result record (None if stopped by a signal)."""
    from grt.distributed import DistInfo
    from grt.nn import ModelConfig
    from grt.runs import resolve_device
    from grt.train import StopSignals, TrainConfig, Trainer

    torch.set_num_threads(spec["threads"])
    s = spec["settings"]
    train_set, val_set = load_splits(spec["clouds"], spec["features"])
    device = resolve_device(s["device"])
    cfg = TrainConfig(out=spec["work"], epochs=s["max_epochs"], batch_size=s["batch_size"], lr=s["lr"],
                      device=str(device), amp=s["amp"], tf32=bool(s.get("tf32")), workers=spec["workers"],
                      seed=spec["seed"], features=tuple(spec["features"]), overwrite=True, progress=False,
                      model=ModelConfig(widths=tuple(s["widths"]), **spec["switches"]))
    trainer = Trainer(cfg, DistInfo(), device, train_set, val_set)
    curve, best, status, t_run = [], None, "max-epochs", time.perf_counter()
    try:
        with StopSignals() as trainer.signals:
            while trainer.state.epoch < cfg.epochs:
                t = time.perf_counter()
                meter = trainer.train_epoch()
                if trainer.stop_reason is not None:
                    return None
                trainer.end_epoch(meter)
                rec = trainer.history[-1]
                curve.append({"epoch": rec["epoch"], "loss": rec["loss"], "val_miou": rec["val_miou"],
                              "val_f1": rec["val_f1"], "train_clouds_per_s": rec["train_clouds_per_s"],
                              "wall_s": time.perf_counter() - t})
                if best is None or rec["val_miou"] > best["miou"]:
                    best = {"epoch": rec["epoch"], **_best_metrics(trainer.state.metrics)}
                if plateaued([c["val_miou"] for c in curve], s["patience"], s["min_delta"]):
                    status = "plateau"
                    break
                if trainer.state.epoch < cfg.epochs and time.time() + curve[-1]["wall_s"] > spec["deadline"]:
                    status = "time-limit"
                    break
    finally:
        trainer.close()
    return {"id": spec["id"], "row": spec["row"], "seed": spec["seed"], "config": spec["config"],
            "features": spec["features"], "settings": s, "status": status, "epochs": len(curve), "best": best,
            "wall_s": time.perf_counter() - t_run, "device": _device_name(device),
            "data": {"num_train": len(train_set), "num_val": len(val_set)},
            "num_parameters": sum(p.numel() for p in trainer.model.parameters()), "curve": curve}


def _device_name(device) -> str:
    from _common import device_name

    return device_name(device)


def child_main(spec_path: str) -> int:
    from grt._io import atomic_write_text

    spec = json.loads(Path(spec_path).read_text())
    result = train_run(spec)
    if result is None:
        print(f"[grid] {spec['id']}: stopped by a signal; nothing written", flush=True)
        return 1
    atomic_write_text(spec["result"], json.dumps(result, indent=1) + "\n")
    shutil.rmtree(spec["work"], ignore_errors=True)  # checkpoints: the JSON holds everything reported
    print(f"[grid] {spec['id']}: {result['status']} after {result['epochs']} epochs, best val mIoU "
          f"{100 * result['best']['miou']:.1f} (epoch {result['best']['epoch']})", flush=True)
    return 0


# --------------------------------------------------------------------------- the grid (parent process)


def plan_runs(rows, seeds) -> list:
    """``(row, seed)`` of every run, seed by seed (a cut-short grid still has every row)."""
    return [(row, seed) for seed in seeds for row in rows]


def run_path(out: Path, row: str, seed: int) -> Path:
    return out / "runs" / f"{row}_s{seed}.json"


def settings_diff(rec: dict, settings: dict) -> list:
    """The run-defining settings in which run record ``rec`` differs from ``settings``, as
    ``"--flag old (now new)"`` (empty: the run may be reused)."""
    trained = rec.get("settings") or {}
    was = {k: trained.get(k, SETTING_BEFORE_RECORDED.get(k)) for k in RUN_DEFINING}
    return [f"{_setting_name(k)} {was[k]!r} (now {settings[k]!r})" for k in RUN_DEFINING if was[k] != settings[k]]


def read_run(path: Path, settings: dict):
    """The record of a run file, or None if absent; a record of other settings is refused."""
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"--out: {path} is unreadable ({exc}); delete it to rerun that run") from None
    diff = settings_diff(rec, settings)
    if diff:
        raise SystemExit(f"--out: {path} was trained with other settings: {'; '.join(diff)}; use another --out "
                         f"or delete {path.parent}")
    return rec


def seed_runs(grid_json: Path, out: Path, plan, settings: dict) -> int:
    """Copy the finished runs of ``plan`` recorded in an earlier ``grid_json`` into ``out/runs``.

    A run file already in ``out`` is kept; a record trained with other settings is refused
    (the same check as for run files).  Returns how many runs were copied."""
    from grt._io import atomic_write_text

    try:
        records = json.loads(grid_json.read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SystemExit(f"--resume-from: {grid_json} is not a readable grid.json ({exc})") from None
    wanted, copied = set(plan), 0
    for rec in records:
        key = (rec.get("row"), rec.get("seed"))
        if key not in wanted or rec.get("status") not in FINISHED or run_path(out, *key).exists():
            continue
        diff = settings_diff(rec, settings)
        if diff:
            raise SystemExit(f"--resume-from: run {key[0]}_s{key[1]} of {grid_json} was trained with other "
                             f"settings: {'; '.join(diff)}")
        atomic_write_text(run_path(out, *key), json.dumps(rec, indent=1) + "\n")
        copied += 1
    return copied


#: Failed runs, with none finished, after which no further run is started (a broken setup).
MAX_FAILURES = 3


class Pool:
    """Up to ``parallel`` child processes, one per run; each writes its own JSON."""

    def __init__(self, args, clouds: Path, settings: dict, deadline: float, on_finish=lambda: None):
        self.args, self.clouds, self.settings, self.deadline = args, clouds, settings, deadline
        self.on_finish = on_finish  # called after each finished run (rewrites the report)
        self.running = {}  # (row, seed) -> (Popen, log file, start time)
        self.walls, self.failed = [], []  # wall seconds of the finished runs; names of the failed ones

    def launch(self, row: str, seed: int) -> None:
        out, run_id = Path(self.args.out), f"{row}_s{seed}"
        spec = {"id": run_id, "row": row, "seed": seed, **row_spec(row), "settings": self.settings,
                "clouds": str(self.clouds), "work": str(Path(self.args.work) / "runs" / run_id),
                "result": str(run_path(out, row, seed)), "threads": self.args.threads,
                "workers": self.args.workers, "deadline": self.deadline - 10.0}
        spec_path = out / "runs" / f"{run_id}.spec.json"
        spec_path.write_text(json.dumps(spec, indent=1))
        log = open(out / "runs" / f"{run_id}.log", "w")
        env = {**os.environ, "OMP_NUM_THREADS": str(self.args.threads)}
        proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--child", str(spec_path)],
                                stdout=log, stderr=subprocess.STDOUT, env=env)
        self.running[(row, seed)] = (proc, log, time.time())

    def may_launch(self) -> bool:
        """Not once less time is left than the median finished run took."""
        left = self.deadline - time.time()
        return left > (statistics.median(self.walls) if self.walls else 0.0)

    def reap(self, bar) -> None:
        for key, (proc, log, t0) in list(self.running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del self.running[key]
            name = f"{key[0]}_s{key[1]}"
            if proc.returncode == 0:
                self.walls.append(time.time() - t0)
                self.on_finish()
            else:
                self.failed.append(name)
                tail = Path(log.name).read_text()[-2000:]
                bar.write(f"[grid] {name} FAILED (exit {proc.returncode}); end of {log.name}:\n{tail}")
            bar.update(1)

    def stop_all(self, grace: float = 10.0) -> None:
        """SIGTERM to the runs still going (they stop at the step), SIGKILL after ``grace`` seconds."""
        for proc, _, _ in self.running.values():
            proc.send_signal(signal.SIGTERM)
        t = time.time()
        for proc, log, _ in self.running.values():
            try:
                proc.wait(timeout=max(0.1, grace - (time.time() - t)))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()
        self.running.clear()

    def run(self, todo) -> None:
        from tqdm import tqdm

        queue = list(todo)
        with tqdm(total=len(queue), desc="grid runs", unit="run", dynamic_ncols=True) as bar:
            while queue or self.running:
                while queue and len(self.running) < self.args.parallel and self.may_launch():
                    self.launch(*queue.pop(0))
                if queue and not self.may_launch():
                    bar.write(f"[grid] time limit: {len(queue)} runs not started")
                    queue = []
                if queue and len(self.failed) >= MAX_FAILURES and not self.walls:
                    bar.write(f"[grid] {len(self.failed)} runs failed and none finished: {len(queue)} runs not "
                              f"started (see the logs above)")
                    queue = []
                self.reap(bar)
                if time.time() > self.deadline:
                    bar.write(f"[grid] time limit passed: stopping {len(self.running)} runs")
                    self.stop_all()
                time.sleep(0.5)


# --------------------------------------------------------------------------- aggregation and report


def mean_std(values) -> dict | None:
    """Mean and sample standard deviation (``ddof=1``; None for one value) of the non-None ``values``."""
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return None
    return {"mean": statistics.fmean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else None,
            "n": len(vals)}


def aggregate(records) -> dict:
    """Per-row statistics over the finished runs among ``records`` (run records of one row each)."""
    from grt.data import CLASS_NAMES

    rows = {}
    for row in dict.fromkeys(r["row"] for r in records):
        mine = [r for r in records if r["row"] == row]
        done = [r for r in mine if r["status"] in FINISHED]
        rows[row] = {
            "seeds": [r["seed"] for r in done],
            "unfinished_seeds": [r["seed"] for r in mine if r["status"] not in FINISHED],
            "miou": mean_std(r["best"]["miou"] for r in done),
            "f1": mean_std(r["best"]["f1"] for r in done),
            "per_class": {c: {m: mean_std(r["best"]["per_class"][c][m] for r in done) for m in ("iou", "f1")}
                          for c in CLASS_NAMES},
            "epochs": mean_std(r["epochs"] for r in done),
            "best_epoch": mean_std(r["best"]["epoch"] for r in done),
            "stops": {s: sum(r["status"] == s for r in done) for s in FINISHED},
            "wall_s": mean_std(r["wall_s"] for r in done),
        }
    return rows


def _pm(stat, scale: float = 100.0, digits: int = 1) -> str:
    if stat is None:
        return "-"
    if stat["std"] is None:
        return f"{scale * stat['mean']:.{digits}f}"
    return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['std']:.{digits}f}"


def _epochs(row: dict) -> str:
    """Mean epochs trained, mean best epoch, and how many runs reached the cap instead of a plateau."""
    e = row["epochs"]
    if e is None:
        return "-"
    capped = row["stops"]["max-epochs"]
    return f"{e['mean']:.1f} (best {row['best_epoch']['mean']:.1f}" + (f"; {capped} at cap)" if capped else ")")


def row_label(row: str) -> str:
    return row if row in TABLE_II_ROWS else f"E ({feature_label(TABLE_III_ROWS[row])})"


def markdown(stats: dict, meta: dict) -> str:
    """The report: header (card, command, data, recipe, rule), Table II, Table III, per-class F1."""
    from grt.data import CLASS_NAMES

    s = meta["settings"]
    lines = [
        f"Card: {meta['device']}; torch {meta['torch']}, "
        f"{'bf16 autocast' if s['amp'] else 'fp32'}{' with TF32 matmuls' if s.get('tf32') else ''}. "
        f"Command: `{meta['command']}`.",
        "",
        f"Synthetic data (data seed {s['data_seed']}, {s['sequences']} sequences): {meta['num_train']} train / "
        f"{meta['num_val']} val clouds. Recipe of docs/model.md (batch {s['batch_size']}, lr {s['lr']}, cosine over "
        f"{s['max_epochs']} epochs), widths {','.join(map(str, s['widths']))}. Stop: no val mIoU gain above "
        f"{100 * s['min_delta']:.2f} points for {s['patience']} validations, or {s['max_epochs']} epochs; metrics of "
        f"the best val epoch. Mean ± sample std over seeds {meta['seeds']}; grid wall time {meta['total_s']:.0f} s "
        f"({meta['data_s']:.0f} s of it preparing the data).",
        "",
        "Table II (input x, y, v, σ):",
        "",
        "| config | ADS | AUS | attention | runs | val mIoU | val F1 | paper mIoU / F1 | epochs (best) | "
        + " | ".join(f"IoU {c}" for c in CLASS_NAMES) + " |",
        "|---|---|---|---|---|---|---|---|---|" + "---|" * len(CLASS_NAMES),
    ]
    for row in TABLE_II_ROWS:
        if row not in stats:
            continue
        r, sw = stats[row], row_spec(row)["switches"]
        lines.append(f"| {row} | {'✓' if sw['ads'] else 'max pool'} | {'✓' if sw['aus'] else 'interp.'} | "
                     f"{sw['attention']} | {len(r['seeds'])} | {_pm(r['miou'])} | {_pm(r['f1'])} | "
                     f"{PAPER[row][1]} / {PAPER[row][0]} | {_epochs(r)} | "
                     + " | ".join(_pm(r["per_class"][c]["iou"]) for c in CLASS_NAMES) + " |")
    lines += ["", "Table III (configuration E):", "",
              "| features | runs | val mIoU | val F1 | paper mIoU / F1 | epochs (best) | "
              + " | ".join(f"IoU {c}" for c in CLASS_NAMES) + " |",
              "|---|---|---|---|---|---|" + "---|" * len(CLASS_NAMES)]
    for row, feats in TABLE_III_ROWS.items():
        if row not in stats:
            continue
        r = stats[row]
        lines.append(f"| {feature_label(feats)} | {len(r['seeds'])} | {_pm(r['miou'])} | {_pm(r['f1'])} | "
                     f"{PAPER[row][1]} / {PAPER[row][0]} | {_epochs(r)} | "
                     + " | ".join(_pm(r["per_class"][c]["iou"]) for c in CLASS_NAMES) + " |")
    lines += ["", "Per-class F1:", "", "| row | " + " | ".join(CLASS_NAMES) + " |",
              "|---|" + "---|" * len(CLASS_NAMES)]
    for row, r in stats.items():
        lines.append(f"| {row_label(row)} | " + " | ".join(_pm(r["per_class"][c]["f1"]) for c in CLASS_NAMES) + " |")
    missing = meta["not_finished"]
    if missing:
        lines += ["", f"Not finished (not in the statistics): {', '.join(missing)}."]
    return "\n".join(lines) + "\n"


def plot(stats: dict, meta: dict, path: Path) -> Path:
    """Bar chart of both tables: mean val mIoU and F1 per row, error bars = std over seeds, paper as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from grt._io import atomic_path

    tables = [("Table II", [r for r in TABLE_II_ROWS if r in stats], lambda r: r),
              ("Table III (config E)", [r for r in TABLE_III_ROWS if r in stats],
               lambda r: feature_label(TABLE_III_ROWS[r]))]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), squeeze=False)
    for ax, (title, rows, label) in zip(axes[0], tables):
        x = np.arange(len(rows))
        for k, (metric, name, color, paper_i) in enumerate((("miou", "mIoU", "tab:blue", 1),
                                                           ("f1", "F1", "tab:orange", 0))):
            means = [100 * stats[r][metric]["mean"] if stats[r][metric] else np.nan for r in rows]
            stds = [100 * (stats[r][metric]["std"] or 0.0) if stats[r][metric] else 0.0 for r in rows]
            pos = x + (k - 0.5) * 0.38
            ax.bar(pos, means, 0.36, yerr=stds, capsize=4, color=color, label=f"val {name} (ours, ± std)")
            ax.plot(pos, [PAPER[r][paper_i] for r in rows], "D", color="crimson", markersize=6,
                    label="paper (RadarScenes val)" if k == 0 else None)
        ax.set_xticks(x, [label(r) for r in rows])
        ax.set_ylim(0, 100)
        ax.set_title(title)
        ax.set_ylabel("%")
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"GRT ablations on synthetic data, mean ± std over seeds {meta['seeds']} ({meta['device']})",
                 fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def write_report(out: Path, records: list, meta: dict, *, quiet: bool = False) -> dict:
    """grid.json (the statistics and every run's record), grid.md and grid.png in ``out``."""
    from grt._io import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    stats = aggregate(records)
    report = {"meta": meta, "rows": stats, "runs": records}
    atomic_write_text(out / "grid.json", json.dumps(report, indent=1) + "\n")
    md = markdown(stats, meta)
    atomic_write_text(out / "grid.md", md)
    plot(stats, meta, out / "grid.png")
    if not quiet:
        print("\n" + md, flush=True)
        print(f"[grid] wrote {out / 'grid.md'}, {out / 'grid.json'} and {out / 'grid.png'}", flush=True)
    return report


# --------------------------------------------------------------------------- command line


def _positive(kind):
    def parse(text):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def _rows(text):
    rows = [r.strip() for r in text.split(",") if r.strip()]
    bad = [r for r in rows if r not in ALL_ROWS]
    if bad or not rows:
        raise argparse.ArgumentTypeError(f"rows must be among {','.join(ALL_ROWS)}, got {text!r}")
    return list(dict.fromkeys(rows))


def _widths(text):
    try:
        widths = [int(w) for w in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"widths must be comma-separated ints, got {text!r}") from None
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"widths must be ints >= 1, got {text!r}")
    return widths


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="benchmarks/results/grid", help="output folder (default: %(default)s)")
    ap.add_argument("--report", default=None,
                    help="folder of grid.json/grid.md/grid.png, rewritten after every finished run so a killed "
                         "call keeps them (default: --out)")
    ap.add_argument("--resume-from", default=None, metavar="GRID_JSON",
                    help="a grid.json of an earlier call (e.g. brought back from a GPU machine that is gone): "
                         "its finished runs of the same settings are copied into --out and not trained again")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "grt_grid"),
                    help="data and checkpoints of running runs (default: %(default)s)")
    ap.add_argument("--rows", type=_rows, default=list(ALL_ROWS),
                    help=f"grid rows (default: all: {','.join(ALL_ROWS)}; xy* are Table III on config E)")
    ap.add_argument("--seeds", type=_positive(int), default=3, help="seeds per row, 0..N-1 (default: %(default)s)")
    ap.add_argument("--parallel", type=_positive(int), default=8, help="runs at once (default: %(default)s)")
    ap.add_argument("--threads", type=_positive(int), default=2, help="torch threads per run (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=1, help="DataLoader workers per run (default: %(default)s)")
    ap.add_argument("--max-epochs", type=_positive(int), default=20,
                    help="epoch cap, also the cosine schedule's length (default: %(default)s)")
    ap.add_argument("--patience", type=_positive(int), default=4,
                    help="validations without gain before a run stops (default: %(default)s)")
    ap.add_argument("--min-delta", type=float, default=0.002,
                    help="smallest val mIoU gain that counts, as a fraction (default: %(default)s = 0.2 points)")
    ap.add_argument("--time-limit-s", type=_positive(float), default=540.0,
                    help="wall-clock budget of the call, data generation included (default: %(default)s)")
    ap.add_argument("--sequences", type=_positive(int), default=24,
                    help="synthetic sequences to generate (default: %(default)s)")
    ap.add_argument("--duration", type=float, default=6.0,
                    help="seconds per synthetic sequence, 0 = the generator's 20-30 s (default: %(default)s)")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic data (default: %(default)s)")
    ap.add_argument("--widths", type=_widths, default=[32, 64, 128, 256, 512], help="model widths (default: the paper's)")
    ap.add_argument("--batch-size", type=_positive(int), default=32, help="clouds per step (default: %(default)s)")
    ap.add_argument("--lr", type=_positive(float), default=0.05, help="initial learning rate (default: %(default)s)")
    ap.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA (default: fp32)")
    ap.add_argument("--tf32", action="store_true",
                    help="TF32 matmuls on CUDA (grt train --tf32), to check that the mIoU holds with them "
                         "(default: fp32)")
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.workers < 0:
        ap.error(f"--workers must be >= 0, got {args.workers}")
    if args.duration != 0 and not 1 <= args.duration <= 3600:
        ap.error(f"--duration must be 0 (the generator's 20-30 s) or in [1, 3600] seconds, got {args.duration}")
    if not 0 <= args.min_delta < 1:
        ap.error(f"--min-delta must be in [0, 1) (a fraction of mIoU), got {args.min_delta}")
    return args


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child"]:
        return child_main(argv[1])
    args = parse_args(argv)
    t_start, deadline = time.perf_counter(), time.time() + args.time_limit_s
    from grt.runs import resolve_device

    settings = {k: getattr(args, k, None) for k in RUN_DEFINING}
    settings.update(device=resolve_device(args.device).type, generator=generator_digest())
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    plan = plan_runs(args.rows, range(args.seeds))
    if args.resume_from:
        print(f"[grid] {seed_runs(Path(args.resume_from), out, plan, settings)} finished runs taken from "
              f"{args.resume_from}", flush=True)
    todo = [(r, s) for r, s in plan if (read_run(run_path(out, r, s), settings) or {}).get("status") not in FINISHED]
    print(f"[grid] {len(plan)} runs, {len(plan) - len(todo)} already finished in {out}; {len(todo)} to train, "
          f"{args.parallel} at once", flush=True)
    report_dir = Path(args.report) if args.report else out
    t = time.perf_counter()
    data_s, failed = None, []

    def report(quiet: bool) -> None:
        records = [rec for r, s in plan if (rec := read_run(run_path(out, r, s), settings)) is not None]
        finished = {(x["row"], x["seed"]) for x in records if x["status"] in FINISHED}
        meta = {"settings": settings, "seeds": list(range(args.seeds)),
                "command": " ".join(["python", "benchmarks/train_grid.py", *argv]),
                "device": ", ".join(sorted({r["device"] for r in records})) or "-", "torch": torch.__version__,
                **(records[0]["data"] if records else {"num_train": None, "num_val": None}),
                "data_s": data_s, "total_s": time.perf_counter() - t_start,
                "not_finished": [f"{r}_s{s}" for r, s in plan if (r, s) not in finished], "failed": failed}
        write_report(report_dir, records, meta, quiet=quiet)

    pool = Pool(args, prepare_data(args, settings["generator"]) if todo else None, settings, deadline,
                on_finish=lambda: report(quiet=True))
    data_s, failed = time.perf_counter() - t, pool.failed
    if todo:
        pool.run(todo)
    report(quiet=False)
    return 1 if pool.failed else 0


if __name__ == "__main__":
    sys.exit(main())
