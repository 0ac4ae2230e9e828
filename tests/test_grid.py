"""Tests of benchmarks/train_grid.py (the Table II/III grid): the plateau rule, the
mean/std aggregation, and a tiny CPU grid of two runs in two processes that writes
its table and chart, resumes without retraining, refuses changed settings and
honours the time limit."""

from __future__ import annotations

import importlib.util
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np
import pytest

from grt.data import CLASS_NAMES

ROOT = Path(__file__).resolve().parents[1]


def _load_grid():
    spec = importlib.util.spec_from_file_location("train_grid", ROOT / "benchmarks" / "train_grid.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


grid = _load_grid()


def test_plateau_rule():
    # improvements: 0.30 (i=0), 0.40 (i=1); 0.401 is within min_delta, so the last gain stays at i=1
    mious = [0.30, 0.40, 0.401, 0.39, 0.40]
    assert grid.last_improvement(mious, 0.002) == 1
    assert not grid.plateaued(mious[:3], patience=2, min_delta=0.002)
    assert grid.plateaued(mious[:4], patience=2, min_delta=0.002)
    assert not grid.plateaued(mious, patience=4, min_delta=0.002)
    assert grid.last_improvement(mious, 0.0) == 2  # without min_delta 0.401 counts
    assert not grid.plateaued([0.1, 0.2, 0.3], patience=1, min_delta=0.0)


def _record(row, seed, miou, f1, status="plateau", epochs=5, ious=None):
    ious = ious or {c: miou for c in CLASS_NAMES}
    return {"row": row, "seed": seed, "status": status, "epochs": epochs, "wall_s": 10.0 * epochs,
            "best": {"epoch": epochs - 1, "miou": miou, "f1": f1,
                     "per_class": {c: {"iou": ious[c], "f1": None if ious[c] is None else f1} for c in CLASS_NAMES}}}


def test_aggregate_mean_and_sample_std():
    rng = np.random.default_rng(3)
    mious, f1s = rng.uniform(0.3, 0.7, 3), rng.uniform(0.4, 0.8, 3)
    car = [0.5, None, 0.7]  # a class with no score in one run is left out of its mean
    recs = [_record("E", s, mious[s], f1s[s], epochs=4 + s, ious={**{c: 0.9 for c in CLASS_NAMES}, "car": car[s]})
            for s in range(3)]
    recs += [_record("E", 3, 0.99, 0.99, status="time-limit"),  # unfinished: not in the statistics
             _record("A", 0, 0.25, 0.35)]
    stats = grid.aggregate(recs)
    e = stats["E"]
    assert e["seeds"] == [0, 1, 2] and e["unfinished_seeds"] == [3]
    assert e["miou"]["mean"] == pytest.approx(float(np.mean(mious)))
    assert e["miou"]["std"] == pytest.approx(float(np.std(mious, ddof=1)))
    assert e["f1"]["std"] == pytest.approx(statistics.stdev(f1s))
    assert e["per_class"]["car"]["iou"]["mean"] == pytest.approx(0.6)
    assert e["per_class"]["car"]["iou"]["std"] == pytest.approx(math.sqrt(0.02))
    assert e["per_class"]["car"]["iou"]["n"] == 2
    assert e["epochs"]["mean"] == pytest.approx(5.0)
    assert e["stops"] == {"plateau": 3, "max-epochs": 0}
    a = stats["A"]
    assert a["miou"] == {"mean": 0.25, "std": None, "n": 1}  # one seed: no spread
    assert grid.mean_std([None, None]) is None


def test_markdown_names_capped_runs_and_unfinished_ones():
    recs = [_record("E", 0, 0.5, 0.6, status="max-epochs", epochs=20), _record("E", 1, 0.7, 0.8),
            _record("xy", 0, 0.3, 0.4)]
    settings = {"amp": False, "data_seed": 0, "sequences": 24, "batch_size": 32, "lr": 0.05, "max_epochs": 20,
                "widths": [8, 16], "min_delta": 0.002, "patience": 4}
    meta = {"settings": settings, "device": "GPU X", "torch": "2.x", "command": "python benchmarks/train_grid.py",
            "num_train": 10, "num_val": 5, "seeds": [0, 1], "total_s": 1.0, "data_s": 0.5, "not_finished": ["xy_s1"]}
    md = grid.markdown(grid.aggregate(recs), meta)
    assert "| E | ✓ | ✓ | gaussian | 2 | 60.0 ± 14.1 | 70.0 ± 14.1 | 68.3 / 79.4 | 12.5 (best 11.5; 1 at cap) |" in md
    assert "| x,y | 1 | 30.0 | 40.0 |" in md and "| E (x,y) |" in md
    assert "Card: GPU X" in md and "Not finished (not in the statistics): xy_s1." in md


def test_row_specs_follow_the_paper():
    assert grid.row_spec("B")["switches"] == {"ads": True, "aus": False, "attention": "softmax"}
    assert grid.row_spec("B")["features"] == ["x", "y", "v", "rcs"]
    xy_v = grid.row_spec("xy_v")
    assert xy_v["config"] == "E" and xy_v["features"] == ["x", "y", "v"]
    assert len(grid.plan_runs(grid.ALL_ROWS, range(3))) == 24
    assert [r for r, _ in grid.plan_runs(["A", "E"], range(2))] == ["A", "E", "A", "E"]  # seed by seed


@pytest.mark.parametrize("flag, value", [("--seeds", "0"), ("--rows", "A,F"), ("--widths", "8,x"),
                                         ("--min-delta", "-0.1"), ("--parallel", "-1"), ("--duration", "0.5")])
def test_bad_flags_are_refused(flag, value, capsys):
    with pytest.raises(SystemExit):
        grid.parse_args([flag, value])
    assert flag in capsys.readouterr().err


def test_runs_of_another_generator_are_not_reused(tmp_path):
    settings = {k: 1 for k in grid.RUN_DEFINING}
    path = tmp_path / "E_s0.json"
    path.write_text(json.dumps({"settings": {**settings, "generator": "0123456789ab"}, "status": "plateau"}))
    assert grid.read_run(tmp_path / "absent.json", settings) is None
    with pytest.raises(SystemExit, match=r"generator \(grt/data/synthetic.py\)"):
        grid.read_run(path, settings)
    assert grid.read_run(path, {**settings, "generator": "0123456789ab"})["status"] == "plateau"


def test_runs_recorded_before_tf32_count_as_float32_runs(tmp_path):
    settings = {k: 1 for k in grid.RUN_DEFINING} | {"tf32": False}
    old = {k: v for k, v in settings.items() if k != "tf32"}  # a record from before --tf32
    path = tmp_path / "E_s0.json"
    path.write_text(json.dumps({"settings": old, "status": "plateau"}))
    assert grid.read_run(path, settings)["status"] == "plateau"
    assert grid.settings_diff({"settings": old}, {**settings, "tf32": True}) == ["--tf32 False (now True)"]
    assert grid.parse_args(["--tf32"]).tf32 and not grid.parse_args([]).tf32


TINY = ["--device", "cpu", "--sequences", "3", "--duration", "2", "--widths", "8,16", "--seeds", "1",
        "--max-epochs", "1", "--parallel", "2", "--threads", "1", "--workers", "0", "--batch-size", "16"]


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A work folder holding the tiny grid's decoded clouds (generated once for this module)."""
    work = tmp_path_factory.mktemp("grid_work")
    args = grid.parse_args(["--work", str(work), *TINY])
    grid.prepare_data(args, grid.generator_digest())
    return work


def _spec(work, tmp_path, **settings):
    clouds = next(work.glob("clouds_*.pkl"))
    base = {k: None for k in grid.RUN_DEFINING} | {"device": "cpu", "widths": [8, 16], "batch_size": 16, "lr": 0.05,
                                                   "amp": False, "max_epochs": 5, "patience": 1, "min_delta": 0.0}
    return {"id": "E_s0", "row": "E", "seed": 0, **grid.row_spec("E"), "settings": base | settings,
            "clouds": str(clouds), "work": str(tmp_path / "run"), "threads": 1, "workers": 0,
            "deadline": time.time() + 600}


def test_a_run_stops_on_the_plateau_rule_and_at_the_deadline(work, tmp_path):
    # min_delta 1.0: no epoch after the first counts as a gain, so patience 1 stops after epoch 2
    rec = grid.train_run(_spec(work, tmp_path, min_delta=1.0))
    assert rec["status"] == "plateau" and rec["epochs"] == 2 and len(rec["curve"]) == 2
    mious = [c["val_miou"] for c in rec["curve"]]
    assert rec["best"]["miou"] == max(mious) and rec["best"]["epoch"] == 1 + mious.index(max(mious))
    assert set(rec["best"]["per_class"]) == set(CLASS_NAMES)
    # a deadline already passed: the run stops after its first epoch, marked unfinished
    spec = _spec(work, tmp_path)
    spec["deadline"] = time.time()
    rec = grid.train_run(spec)
    assert rec["status"] == "time-limit" and rec["epochs"] == 1


def test_tiny_grid_two_processes_resume_and_time_limit(work, tmp_path, capsys):
    out, rep = tmp_path / "out", tmp_path / "report"
    args = ["--out", str(out), "--work", str(work), "--rows", "A,xy", *TINY]
    # --report: the report is rewritten after each finished run, in its own folder
    writes = []
    real_write = grid.write_report
    grid_write = lambda folder, records, meta, **kw: writes.append(len(records)) or real_write(  # noqa: E731
        folder, records, meta, **kw)
    grid.write_report = grid_write
    try:
        assert grid.main([*args, "--report", str(rep)]) == 0
    finally:
        grid.write_report = real_write
    assert writes[-1] == 2 and len(writes) == 3  # after each of the 2 runs, then the final one
    in_report = json.loads((rep / "grid.json").read_text())["runs"]
    assert sorted(r["id"] for r in in_report) == ["A_s0", "xy_s0"] and not (out / "grid.json").exists()
    assert (rep / "grid.png").exists() and (rep / "grid.md").exists()
    runs = {p.stem: json.loads(p.read_text()) for p in (out / "runs").glob("*_s0.json")}
    assert set(runs) == {"A_s0", "xy_s0"}
    for rec in runs.values():
        assert rec["status"] == "max-epochs" and rec["epochs"] == 1 and len(rec["curve"]) == 1
        assert 0.0 <= rec["best"]["miou"] <= 1.0
        assert rec["data"]["num_train"] > 0
    assert runs["xy_s0"]["features"] == ["x", "y"] and runs["A_s0"]["config"] == "A"
    assert not (work / "runs" / "A_s0" / "last.pt").exists()  # checkpoints removed once reported
    report = json.loads((rep / "grid.json").read_text())
    assert report["rows"]["A"]["miou"]["mean"] == pytest.approx(runs["A_s0"]["best"]["miou"])
    md = (rep / "grid.md").read_text()
    assert "Card: CPU" in md and "--rows A,xy" in md and "| x,y | 1 |" in md
    assert (rep / "grid.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # resume: both runs are finished, so nothing is trained again
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*_s0.json")}
    capsys.readouterr()
    assert grid.main(args) == 0
    assert "2 already finished" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*_s0.json")} == stamps

    # changed settings are refused, naming the flag
    with pytest.raises(SystemExit, match="--max-epochs"):
        grid.main([*args, "--max-epochs", "2"])

    # past the time limit no run starts; the finished ones are still reported
    assert grid.main(["--out", str(out), "--work", str(work), "--rows", "A,xy,B", *TINY, "--time-limit-s", "1e-3"]) == 0
    assert not (out / "runs" / "B_s0.json").exists()
    report = json.loads((out / "grid.json").read_text())
    assert report["meta"]["not_finished"] == ["B_s0"] and set(report["rows"]) == {"A", "xy"}

    # --resume-from: a grid.json brought back from another machine seeds a fresh --out
    fresh = tmp_path / "fresh"
    capsys.readouterr()
    assert grid.main(["--out", str(fresh), "--work", str(work), "--rows", "A,xy", *TINY,
                      "--resume-from", str(rep / "grid.json")]) == 0
    printed = capsys.readouterr().out
    assert "2 finished runs taken from" in printed and "2 already finished" in printed
    assert json.loads((fresh / "runs" / "A_s0.json").read_text()) == runs["A_s0"]
    with pytest.raises(SystemExit, match=r"--resume-from: run A_s0 .*--max-epochs"):
        grid.main(["--out", str(tmp_path / "other"), "--work", str(work), "--rows", "A", *TINY, "--max-epochs", "2",
                   "--resume-from", str(rep / "grid.json")])
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(SystemExit, match="--resume-from: .*broken.json"):
        grid.main(["--out", str(tmp_path / "other2"), "--work", str(work), *TINY,
                   "--resume-from", str(tmp_path / "broken.json")])
