"""Are the bucketed training and eval forwards free of host reads on CUDA?  Checked on a machine WITHOUT a GPU.

A development check, not a benchmark.  ``grt train --cuda-graphs`` records the training step as a
CUDA graph, and ``grt.Predictor`` the eval forward; a recording fails on any read of a device value
by the host (``.item()``, ``.tolist()``, a boolean mask, ``nonzero``, a copy to the CPU) and on
any host tensor copied in.  This script runs the training forward and the loss of one size-bucketed
batch (``grt.data.collate.BucketCollate``: the ``num_samples`` and ``level_offsets`` of a bucket),
and its eval forward, on *fake* CUDA tensors (``FakeTensorMode``, no real tensor allowed once the
model is moved): a value read raises there, and so does a real tensor (a constant made on the host)
entering an op.  What it cannot see: reads inside grt's C++ ops (``csrc/checks.h`` reads offsets
only when they are on the host), the backward (the autograd engine needs a real CUDA device) and
autocast (off without a device).

It needs a CUDA build of torch (e.g. the GPU machine's 2.11.0+cu130, which installs without a GPU)
and grt built against it (``benchmarks/build_site_cpu.sh``):

    PYTHONPATH=SITE python benchmarks/check_sync_free_cuda.py [--widths 8,16,16,16,16] [--clouds 4]
"""

from __future__ import annotations

import argparse
import sys
import traceback

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--widths", default="8,16,16,16,16", help="model widths (default: %(default)s)")
    ap.add_argument("--clouds", type=int, default=4, help="clouds in the batch (default: %(default)s)")
    ap.add_argument("--bucket-points", type=int, default=64, help="bucket granularity (default: %(default)s)")
    args = ap.parse_args(argv)
    if torch.version.cuda is None:
        print("check_sync_free_cuda: needs a CUDA build of torch (this one is CPU-only)", file=sys.stderr)
        return 2
    from torch._subclasses.fake_tensor import FakeTensorMode

    from grt.data.collate import BucketCollate
    from grt.data.labels import CLASS_NAMES, IGNORE_INDEX, STATIC
    from grt.losses import GRTLoss, class_weights
    from grt.nn.model import GaussianRadarTransformer, ModelConfig

    widths = tuple(int(w) for w in args.widths.split(","))
    rng = np.random.default_rng(0)
    items = []
    for _ in range(args.clouds):
        n = int(rng.integers(40, 70))
        items.append({"points": rng.uniform(-30, 30, (n, 2)).astype(np.float32),
                      "features": rng.normal(size=(n, 4)).astype(np.float32),
                      "labels": rng.integers(0, len(CLASS_NAMES), n)})
    batch = BucketCollate(args.bucket_points, 0.5, len(widths) - 1, IGNORE_INDEX)(items).unpack()
    model = GaussianRadarTransformer(ModelConfig(in_channels=4, num_classes=len(CLASS_NAMES), widths=widths))
    crit = GRTLoss(class_weights(len(CLASS_NAMES), static_index=STATIC), ignore_index=IGNORE_INDEX)
    mode = FakeTensorMode(allow_non_fake_inputs=True)
    try:
        with mode:
            model, crit = model.to("cuda").train(), crit.to("cuda")
            t = {k: mode.from_tensor(batch[k]).to("cuda")
                 for k in ("points", "features", "offset", "labels", "level_offsets")}
            mode.allow_non_fake_inputs = False  # from here a host tensor entering an op raises
            logits = model(t["points"], t["features"], t["offset"], num_samples=batch["num_samples"],
                           level_offsets=t["level_offsets"])
            loss, _ = crit(logits, t["labels"])
            with torch.no_grad():  # the eval forward that grt.Predictor records per bucket
                model.eval()
                labels = model(t["points"], t["features"], t["offset"], num_samples=batch["num_samples"],
                               level_offsets=t["level_offsets"]).argmax(1)
    except Exception as exc:  # noqa: BLE001 - the report is the point
        print(f"FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        print("\n".join(traceback.format_exc().splitlines()[-30:]))
        return 1
    print(f"ok: training forward and loss, and eval forward ({tuple(labels.shape)} labels), of a bucketed batch ({batch['points'].shape[0]} points, {args.clouds} clouds + "
          f"the filler, levels {batch['num_samples']}) on fake CUDA tensors read no device value and took no "
          f"host tensor; logits {tuple(logits.shape)}, loss "
          f"{tuple(loss.shape)} on {loss.device}; torch {torch.__version__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
