"""Tests of grt.export: a small checkpoint round-trips through torch.export (.pt2)
and gives the eager model's logits for clouds of other sizes; the program loads
in a fresh interpreter with only grt's operator library; ``grt export``'s
argument handling."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import pytest
import torch

from conftest import make_offset
from grt.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from grt.data import CLASS_NAMES, FEATURE_NAMES, FeatureNormalizer
from grt.export import add_export_arguments, export_model, run_export
from grt.nn import GaussianRadarTransformer

@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = GaussianRadarTransformer(widths=(8, 16, 16), num_neighbors=4, sampling_neighbors=3).eval()
    norm = FeatureNormalizer([1.0, -2.0, 0.5, -10.0], [20.0, 15.0, 2.0, 8.0], FEATURE_NAMES)
    path = tmp_path_factory.mktemp("export") / "best.pt"
    # the checkpoint's network normalises raw features itself; `model` keeps the
    # identity normaliser, so `model(points, norm(features), offset)` is the reference
    weights = {**model.state_dict(), "input_norm.mean": norm.mean.clone(), "input_norm.std": norm.std.clone()}
    save_checkpoint(path, {"model": weights, "model_config": model.config(), "epoch": 1,
                           "class_names": list(CLASS_NAMES), "features": list(FEATURE_NAMES)})
    return path, model, norm


def _batch(sizes, seed):
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    return torch.rand(n, 2, generator=g) * 80 - 40, torch.randn(n, 4, generator=g) * 5, make_offset(sizes)


def test_export_round_trip_matches_eager(checkpoint, tmp_path):
    path, model, norm = checkpoint
    out = export_model(path, tmp_path / "sub" / "model.pt2")
    assert out.is_file() and [p.name for p in out.parent.iterdir()] == ["model.pt2"]  # no temporaries left
    program = torch.export.load(out).module()
    with pytest.raises(CheckpointError, match=r"is a \.pt2 package \(grt export's output"):
        load_checkpoint(out)  # the program where a checkpoint is expected: said so, not "corrupt"
    for sizes in ((300,), (5, 0, 77, 1), (16, 16, 16, 16, 16)):  # other N and B than the traced example
        points, features, offset = _batch(sizes, seed=len(sizes))
        with torch.no_grad():
            want = model(points, norm(features), offset)
            got = program(points, features, offset)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)

    # a fresh interpreter that loads only grt's operator library, never grt's Python code
    points, features, offset = _batch((40, 60), seed=3)
    torch.save({"points": points, "features": features, "offset": offset}, tmp_path / "x.pt")
    import grt

    here = os.path.dirname(grt.__file__)
    library = os.path.join(here, next(p for p in os.listdir(here) if p.startswith("_C") and p.endswith(".so")))
    script = ("import sys, torch\n"
              f"torch.ops.load_library({library!r})\n"
              f"x = torch.load({str(tmp_path / 'x.pt')!r})\n"
              f"y = torch.export.load({str(out)!r}).module()(x['points'], x['features'], x['offset'])\n"
              f"torch.save(y, {str(tmp_path / 'y.pt')!r})\n"
              "assert 'grt' not in sys.modules\n")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": "", "OMP_NUM_THREADS": "1"}, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    with torch.no_grad():
        torch.testing.assert_close(torch.load(tmp_path / "y.pt"), model(points, norm(features), offset),
                                   rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not os.environ.get("GRT_SLOW_TESTS"), reason="AOTInductor compiles for minutes; set GRT_SLOW_TESTS=1")
def test_aoti_package_matches_eager(checkpoint, tmp_path):
    path, model, norm = checkpoint
    out = export_model(path, tmp_path / "model_aoti.pt2", aoti=True)
    run = torch._inductor.aoti_load_package(str(out))
    points, features, offset = _batch((120, 33), seed=4)
    with torch.no_grad():
        torch.testing.assert_close(run(points, features, offset), model(points, norm(features), offset),
                                   rtol=1e-4, atol=1e-4)


def test_export_arguments_and_bad_checkpoint(tmp_path):
    parser = argparse.ArgumentParser()
    add_export_arguments(parser)
    args = parser.parse_args(["--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "m.pt2")])
    assert args.device == "cpu" and not args.aoti
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "m.pt2"])  # --checkpoint is required
    with pytest.raises(CheckpointError, match="does not exist"):
        run_export(args)
    assert not (tmp_path / "m.pt2").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_export_for_cuda_without_a_gpu_is_one_error_line(checkpoint, tmp_path, capsys):
    from grt.cli import main

    path, _, _ = checkpoint
    rc = main(["export", "--checkpoint", str(path), "--out", str(tmp_path / "m.pt2"), "--device", "cuda"])
    err = capsys.readouterr().err
    assert rc == 2 and "grt export: error: --device cuda requested but no CUDA device is available" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "m.pt2").exists()


def test_export_refuses_to_write_over_its_checkpoint(checkpoint, tmp_path):
    path, _, _ = checkpoint
    copy = tmp_path / "best.pt"
    copy.write_bytes(path.read_bytes())
    link = tmp_path / "link.pt2"
    link.symlink_to(copy)
    for out in (copy, tmp_path / "." / "best.pt", link):
        with pytest.raises(ValueError, match="is the checkpoint itself"):
            export_model(copy, out)
    assert copy.read_bytes() == path.read_bytes() and load_checkpoint(copy)["epoch"] == 1
