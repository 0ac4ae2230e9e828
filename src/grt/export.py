"""Export a trained GRT as a program that runs without grt's Python code: ``grt export``.

:func:`export_model` turns a checkpoint into a ``torch.export`` program saved
as ``.pt2`` (or, with ``aoti=True``, an AOTInductor package, also ``.pt2``).
An ``out_path`` that is the checkpoint itself (a symbolic link to it too) is
refused, and a ``.pt2`` given where a checkpoint is expected (``grt eval
--checkpoint model.pt2``) is named as such, not as a corrupt checkpoint.

The exported program
--------------------
``forward(points (N, D) float32, features (N, F) float32, offset (B,) int64) -> logits (N, C) float32``

* ``features`` are RAW, in the checkpoint's feature order (``x, y, v, rcs`` by
  default): the checkpoint's feature normaliser is part of the program.
* ``offset`` is the cumulative END row of each cloud (``docs/ops.md``);
  labels are ``logits.argmax(1)``, indices into the checkpoint's class names
  (``grt.data.CLASS_NAMES``).
* Dynamic shapes: ``N >= 1`` points and ``B >= 1`` clouds are free dimensions
  (``torch.export.Dim``).  The per-level sample counts (``num_samples`` of the
  model's forward) are derived inside the graph from ``offset``
  (data-dependent sizes), so the caller passes nothing but the cloud.  The
  program is not checked for bad input: give finite values, ``N >= 1`` and
  well-formed offsets (``grt.Predictor`` does these checks).
* The program is traced on ``device`` (CPU by default) and runs there.

What the loading side needs
---------------------------
* the same torch version as the export, and grt's compiled operator library,
  which holds ``torch.ops.grt.fps / knn / gaussian_vector_attention``: either
  ``import grt`` or, without grt's Python package,
  ``torch.ops.load_library("<site-packages>/grt/_C....so")``;
* ``.pt2`` from ``torch.export``::

      ep = torch.export.load("model.pt2"); logits = ep.module()(points, features, offset)

* AOTInductor package (``aoti=True``; compiled C++/CUDA code, no Python
  tracing at load time; a C++ compiler at export time)::

      run = torch._inductor.aoti_load_package("model.pt2"); logits = run(points, features, offset)

  (or ``torch::inductor::AOTIModelPackageLoader`` from C++, with the library loaded).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

import torch
from torch import nn

__all__ = ["ExportableGRT", "export_model", "add_export_arguments", "run_export"]

#: Clouds of the example input the program is traced with (sizes above every kNN ``k``).
EXAMPLE_SIZES = (150, 97)


class ExportableGRT(nn.Module):
    """The network with its feature normaliser, sample counts derived from ``offset``:
    ``forward(points, features, offset) -> logits``."""

    def __init__(self, model: nn.Module, normalizer=None):
        super().__init__()
        self.model = model
        c = model.in_channels
        mean = torch.zeros(c) if normalizer is None else normalizer.mean
        std = torch.ones(c) if normalizer is None else normalizer.std
        self.register_buffer("mean", mean.to(torch.float32).reshape(c))
        self.register_buffer("std", std.to(torch.float32).reshape(c))

    def forward(self, points: torch.Tensor, features: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        counts = []
        for level in self.model.level_offsets(offset)[1:]:
            m = level[-1].item()
            torch._check(m >= 0)
            torch._check(m <= points.shape[0])
            counts.append(m)
        return self.model(points, (features - self.mean) / self.std, offset, num_samples=counts)


def _example(model: nn.Module, device) -> tuple:
    g = torch.Generator().manual_seed(0)
    n = sum(EXAMPLE_SIZES)
    points = torch.rand(n, model.point_dim, generator=g) * 100 - 50
    features = torch.randn(n, model.in_channels, generator=g)
    offset = torch.tensor(EXAMPLE_SIZES).cumsum(0)
    return points.to(device), features.to(device), offset.to(device)


def export_program(module: ExportableGRT, device="cpu") -> torch.export.ExportedProgram:
    """``torch.export`` of ``module`` with dynamic ``N`` and ``B``; checked against eager on the example."""
    device = torch.device(device)
    module = module.to(device).eval()
    example = _example(module.model, device)
    n, b = torch.export.Dim("num_points", min=1), torch.export.Dim("num_clouds", min=1)
    with torch.inference_mode(False), torch.no_grad():
        program = torch.export.export(module, example, dynamic_shapes=({0: n}, {0: n}, {0: b}))
        want, got = module(*example), program.module()(*example)
    if not torch.allclose(got, want, rtol=1e-4, atol=1e-4):
        raise RuntimeError(f"exported program differs from the eager model by {(got - want).abs().max():.3g}")
    return program


def export_model(checkpoint, out_path, *, aoti: bool = False, device="cpu") -> Path:
    """Export the network of ``checkpoint`` (``grt train``'s ``best.pt``) to ``out_path``.

    Args:
        checkpoint: path of a grt checkpoint.
        out_path: the ``.pt2`` file to write (atomically; parent folders are created).
        aoti: write an AOTInductor package instead of the ``torch.export`` program.
        device: device the program is traced and compiled for (``"cpu"`` or ``"cuda"``).

    Returns the written path.  Raises ``grt.checkpoint.CheckpointError`` for a
    bad checkpoint, ``RuntimeError`` if the exported program disagrees with the model.
    """
    from ._io import atomic_path
    from .predict import load_model

    out_path = Path(out_path)
    if out_path.resolve() == Path(checkpoint).resolve() or (
            out_path.exists() and Path(checkpoint).exists() and os.path.samefile(out_path, checkpoint)):
        raise ValueError(f"out_path {str(out_path)!r} is the checkpoint itself: writing there would destroy it")
    model, normalizer, _ = load_model(checkpoint, "cpu")
    program = export_program(ExportableGRT(model, normalizer), device)
    with atomic_path(out_path) as tmp:
        if aoti:
            with tempfile.TemporaryDirectory() as build:  # the package path must end in .pt2
                package = torch._inductor.aoti_compile_and_package(program, package_path=str(Path(build) / "m.pt2"))
                shutil.move(package, tmp)
        else:
            with open(tmp, "wb") as f:
                torch.export.save(program, f)
    return out_path


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``grt export``."""
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by grt train (best.pt or last.pt)")
    parser.add_argument("--out", required=True, help="the .pt2 file to write")
    parser.add_argument("--aoti", action="store_true",
                        help="write an AOTInductor package (compiled; needs a C++ compiler) instead of the "
                             "torch.export program")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                        help="device the program runs on (default: %(default)s)")


def run_export(args: argparse.Namespace) -> int:
    """``grt export``: write the program and say how to load it; returns the exit code."""
    from .runs import resolve_device

    resolve_device(args.device)  # --device cuda without a GPU: a clear error before any work
    path = export_model(args.checkpoint, args.out, aoti=args.aoti, device=args.device)
    kind = "AOTInductor package" if args.aoti else "torch.export program"
    load = "torch._inductor.aoti_load_package(path)" if args.aoti else "torch.export.load(path).module()"
    print(f"wrote {kind} {path}\nload it with: import torch, grt; run = {load}; "
          "logits = run(points, raw_features, offset)")
    return 0
