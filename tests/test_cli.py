"""Tests of the ``grt`` command line: option parsing (no abbreviations, values refused at
parse time), config files and resume, SIGTERM, TensorBoard, messages."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import types

import pytest
import torch

from grt.checkpoint import load_checkpoint
from grt.cli import build_parser, main, train_config_from_args

_ENV1 = {**os.environ, "OMP_NUM_THREADS": "1"}
_TINY = ["--widths", "8,16,16,16,16", "--num-neighbors", "8", "--workers", "0", "--batch-size", "4",
         "--no-progress", "--limit-train", "12", "--limit-val", "8"]


# tiny models: one intra-op thread is faster (conftest.one_thread)
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from grt.data import synthetic

    return synthetic.generate(tmp_path_factory.mktemp("syn"), sequences=2, seed=1)


def _main(capsys, *args):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _parse_error(capsys, *args) -> str:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([str(a) for a in args])
    assert exc.value.code == 2
    return capsys.readouterr().err


# --------------------------------------------------------------------------- parsing


def test_version(capsys):
    import grt

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith(f"grt {grt.__version__} (torch ")


def test_no_abbreviations_and_values_refused_at_parse_time(capsys):
    err = _parse_error(capsys, "train", "--data", "d", "--epoch", "1")
    assert "unrecognized arguments: --epoch" in err
    err = _parse_error(capsys, "eval", "--data", "d", "--check", "c.pt")  # not --checkpoint
    assert "required: --checkpoint" in err
    for lr in ("nan", "inf", "-inf", "0", "-0.1", "x"):
        assert "argument --lr" in _parse_error(capsys, "train", "--data", "d", "--lr", lr), lr
    err = _parse_error(capsys, "train", "--data", "d", "--num-neighbors", "200")
    assert "argument --num-neighbors" in err and "[1, 128]" in err
    assert "argument --max-steps" in _parse_error(capsys, "train", "--data", "d", "--max-steps", "-1")
    assert "argument --on-nonfinite" in _parse_error(capsys, "train", "--data", "d", "--on-nonfinite", "ignore")
    err = _parse_error(capsys, "eval", "--data", "d", "--checkpoint", "c.pt", "--split", "testing")
    assert "argument --split: invalid choice: 'testing'" in err and "--data" not in err.split("error:")[1]


def test_loader_and_speed_flags_reach_the_config():
    args = build_parser().parse_args(["train", "--data", "d", "--workers", "auto", "--cache", "--tf32",
                                      "--patience", "3", "--log-every", "20"])
    cfg = train_config_from_args(args)
    assert (cfg.workers, cfg.cache, cfg.tf32, cfg.patience, cfg.log_every) == ("auto", True, True, 3, 20)
    assert train_config_from_args(build_parser().parse_args(["train", "--workers", "5"])).workers == 5
    cfg = train_config_from_args(build_parser().parse_args(["train", "--cuda-graphs", "--bucket-points", "1024"]))
    assert (cfg.cuda_graphs, cfg.bucket_points, cfg.compile) == (True, 1024, False)
    with pytest.raises(ValueError, match="--bucket-points must be > 0 with --cuda-graphs"):
        train_config_from_args(build_parser().parse_args(["train", "--cuda-graphs"]))


def test_bad_workers_value_names_the_flag(capsys):
    err = _parse_error(capsys, "train", "--workers", "lots")
    assert "--workers" in err and "expected auto or an integer >= 0, got 'lots'" in err


def test_flags_override_config_file(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"data": "/d", "epochs": 9, "lr": 0.01,
                                                   "model": {"widths": [8, 16], "aus": False}}))
    args = build_parser().parse_args(["train", "--config", str(tmp_path / "run.json"), "--epochs", "3",
                                      "--num-neighbors", "4"])
    cfg = train_config_from_args(args)
    assert (cfg.data, cfg.epochs, cfg.lr) == ("/d", 3, 0.01)
    assert (cfg.model.widths, cfg.model.aus, cfg.model.num_neighbors) == ((8, 16), False, 4)
    (tmp_path / "bad.json").write_text(json.dumps({"epochz": 3}))
    args = build_parser().parse_args(["train", "--config", str(tmp_path / "bad.json")])
    with pytest.raises(ValueError, match="bad.json.*unknown option.*epochz"):
        train_config_from_args(args)


def test_eval_of_a_non_checkpoint_says_so(tiny_data, tmp_path, capsys):
    (tmp_path / "config.json").write_text(json.dumps({"epochs": 2}))
    rc, out, err = _main(capsys, "eval", "--data", tiny_data, "--checkpoint", tmp_path / "config.json")
    assert rc == 2 and "not a grt checkpoint" in err and "weights_only" not in err
    assert len(err.strip().splitlines()) == 1


def test_an_out_path_that_is_a_file_is_one_error_line(tiny_data, tmp_path, capsys):
    from grt.checkpoint import save_checkpoint
    from grt.data import CLASS_NAMES, FEATURE_NAMES
    from grt.nn import GaussianRadarTransformer

    torch.manual_seed(0)
    model = GaussianRadarTransformer(widths=(8, 16), num_neighbors=4, sampling_neighbors=3)
    ckpt = save_checkpoint(tmp_path / "best.pt", {"model": model.state_dict(), "model_config": model.config(),
                                                  "epoch": 1, "class_names": list(CLASS_NAMES),
                                                  "features": list(FEATURE_NAMES)})
    (tmp_path / "taken").write_text("not a folder")
    rc, out, err = _main(capsys, "eval", "--data", tiny_data, "--checkpoint", ckpt, "--split", "val",
                         "--out", tmp_path / "taken", "--device", "cpu", "--workers", "0")
    assert rc == 2 and "grt eval: error:" in err and "File exists" in err and "Traceback" not in err
    assert (tmp_path / "taken").read_text() == "not a folder"
    # a split without clouds gave all-null metrics and exit status 0
    empty = tmp_path / "empty" / "data"
    empty.mkdir(parents=True)
    (empty / "sequences.json").write_text(json.dumps({"sequences": {}}))
    for cmd in ("eval", "predict"):
        rc, out, err = _main(capsys, cmd, "--data", empty.parent, "--checkpoint", ckpt, "--split", "val",
                             "--out", tmp_path / f"out_{cmd}", "--device", "cpu", "--workers", "0")
        assert rc == 2 and f"split 'val' holds no usable clouds" in err and f"nothing to {cmd}" in err, err


# --------------------------------------------------------------------------- config file, resume, extend


def test_config_resume_and_extend(tiny_data, tmp_path, capsys):
    run = tmp_path / "run"
    (tmp_path / "run.toml").write_text(f'data = "{tiny_data}"\nepochs = 5\nseed = 4\n[model]\nattention = "softmax"\n')
    rc, out, err = _main(capsys, "train", "--config", tmp_path / "run.toml", "--out", run, "--epochs", "1", *_TINY)
    assert rc == 0, err[-2000:]
    saved = json.loads((run / "config.json").read_text())
    assert saved["epochs"] == 1 and saved["seed"] == 4 and saved["model"]["attention"] == "softmax"
    # the saved config is a valid --config, giving the run's options back
    cfg = train_config_from_args(build_parser().parse_args(["train", "--config", str(run / "config.json")]))
    assert cfg.to_dict() == saved and cfg.to_dict() == load_checkpoint(run / "last.pt")["train_config"]

    # --resume RUN needs no other flag; a larger --epochs extends the finished run
    rc, out, err = _main(capsys, "train", "--resume", run, "--epochs", "2")
    assert rc == 0, err[-2000:]
    assert "cosine schedule rebuilt over" in out and "epoch 2/2" in out
    ck = load_checkpoint(run / "last.pt")
    assert ck["epoch"] == 2 and ck["train_config"]["epochs"] == 2 and ck["scheduler"]["T_max"] == ck["global_step"]
    assert ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.0, abs=1e-12)  # annealed to the new end
    assert [json.loads(x)["epoch"] for x in (run / "log.jsonl").read_text().splitlines()] == [1, 2]

    rc, out, err = _main(capsys, "train", "--resume", run)  # finished: nothing to do, no "epoch 3/2"
    assert rc == 0 and "finished its 2 epochs" in out and "3/2" not in out + err
    rc, out, err = _main(capsys, "train", "--resume", run, "--epochs", "3", "--lr", "0.5")
    assert rc == 2 and "another configuration" in err and "lr" in err
    rc, out, err = _main(capsys, "train", "--resume", run, "--epochs", "1")
    assert rc == 2 and "below the 2 epochs" in err
    rc, out, err = _main(capsys, "train", "--resume", tmp_path / "nothing")
    assert rc == 2 and "does not exist" in err


def test_max_steps_zero_takes_no_step(tiny_data, tmp_path, capsys):
    run = tmp_path / "run"
    rc, out, err = _main(capsys, "train", "--data", tiny_data, "--out", run, "--max-steps", "0", *_TINY)
    assert rc == 0, err[-2000:]
    ck = load_checkpoint(run / "last.pt")
    assert (ck["epoch"], ck["step_in_epoch"], ck["global_step"]) == (0, 0, 0)
    assert "stopped by --max-steps 0" in out and not (run / "best.pt").exists()
    assert (run / "log.jsonl").read_text() == ""


@pytest.mark.parametrize("sig, rc, name", [(signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")])
def test_signal_saves_a_resumable_checkpoint(tiny_data, tmp_path, sig, rc, name):
    run = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "grt", "train", "--data", str(tiny_data), "--out", str(run),
                          "--epochs", "200", *_TINY], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_ENV1)
    try:
        deadline = time.time() + 600  # an epoch takes seconds; generous for a loaded machine
        log = run / "log.jsonl"
        while not (log.is_file() and log.read_text().strip()):  # wait for the first finished epoch
            assert p.poll() is None, p.communicate()[1][-2000:]
            assert time.time() < deadline
            time.sleep(0.2)
        p.send_signal(sig)
        out, err = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == rc, err[-2000:]
    assert name in err and "Traceback" not in err
    ck = load_checkpoint(run / "last.pt")
    assert 1 <= ck["epoch"] < 200 and ck["train_config"]["epochs"] == 200 and ck["optimizer"] is not None


# --------------------------------------------------------------------------- TensorBoard


def test_tensorboard_missing_is_one_clear_line(tiny_data, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    rc, out, err = _main(capsys, "train", "--data", tiny_data, "--out", tmp_path / "run", "--tensorboard", *_TINY)
    assert rc == 2 and "--tensorboard needs the tensorboard package" in err and "pip install" in err


def test_tensorboard_gets_the_epoch_scalars(tiny_data, tmp_path, capsys, monkeypatch):
    logged = []

    class Writer:
        def __init__(self, log_dir):
            logged.append(("dir", log_dir))

        def add_scalar(self, tag, value, step):
            logged.append((tag, value, step))

        def flush(self):
            pass

        def close(self):
            logged.append(("closed",))

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=Writer))
    rc, out, err = _main(capsys, "train", "--data", tiny_data, "--out", tmp_path / "run", "--tensorboard",
                         "--epochs", "1", *_TINY)
    assert rc == 0, err[-2000:]
    tags = {e[0] for e in logged}
    assert ("dir", str(tmp_path / "run" / "tensorboard")) in logged and ("closed",) in logged
    assert {"loss", "lr", "val/miou", "val/f1", "val/iou_static"} <= tags


_FAILING_WORKERS = '''
import torch
from grt.cli import _first_line
from grt.runs import make_loader

class Failing(torch.utils.data.Dataset):
    def __len__(self):
        return 8

    def __getitem__(self, i):
        raise OSError(5, f"simulated read failure of item {i}")

def run():
    for _ in make_loader(Failing(), 2, workers=2):
        pass

try:
    run()
except OSError as e:
    kept = e  # its traceback holds run()'s frame, and so the loader's iterator, until exit
    print(_first_line(e))
'''


def test_a_worker_error_neither_hangs_the_exit_nor_loses_its_message():
    """A read error in a DataLoader worker, re-raised in the main process, left the loader's
    iterator alive (its traceback holds it) and its workers, which ignore SIGTERM, running:
    multiprocessing's exit hook then waited for them without end.  The process must exit, and the
    one line grt prints must be the worker's message, not torch's "Caught ... in worker"."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    try:
        proc = subprocess.run([sys.executable, "-c", _FAILING_WORKERS], capture_output=True, text=True,
                              timeout=120, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("the process did not exit after its DataLoader workers failed (hang at exit)")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ("OSError: [Errno 5] simulated read failure of item 0 "
                                   "(in DataLoader worker process 0)"), proc.stdout
