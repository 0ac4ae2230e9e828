"""Inference from a checkpoint: per-detection predictions in the RadarScenes
viewer's prediction-file format, and bird's-eye-view PNGs.

Viewer format (``radar_scenes.evaluation``, schema 1 = semantic segmentation)::

    {"schema": 1,
     "label_mapping": {raw label_id (0..11): training class or null},
     "new_label_names": {training class: name},
     "predictions": {detection uuid: predicted training class}}

JSON object keys are strings, so the ints above appear as ``"0"``, ``"1"``...;
:func:`read_viewer_predictions` turns them back into ints.

``grt.data.RadarScenes`` builds disjoint clouds, so each detection is
predicted once; should a uuid ever appear in several clouds, the prediction
kept is the one from the first cloud, in split order, that contains it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence, Tuple

import numpy as np
import torch

__all__ = [
    "load_model",
    "write_viewer_predictions",
    "read_viewer_predictions",
    "viewer_label_mapping",
    "predict_split",
]

SCHEMA_SEMSEG = 1


def viewer_label_mapping(class_names: Sequence[str]) -> Tuple[Dict[int, Optional[int]], Dict[int, str]]:
    """``(label_mapping, new_label_names)`` for the viewer: raw RadarScenes
    ``label_id`` -> training class (``None`` for ignored raw classes), and
    training class -> name."""
    from .data.labels import IGNORE_INDEX, RAW_TO_CLASS

    mapping = {int(raw): (None if int(c) == IGNORE_INDEX else int(c)) for raw, c in enumerate(RAW_TO_CLASS)}
    names = {i: str(n) for i, n in enumerate(class_names)}
    return mapping, names


def _uuid_str(u) -> str:
    if isinstance(u, (bytes, np.bytes_)):
        return bytes(u).decode("ascii", errors="replace").rstrip("\x00")
    return str(u)


def write_viewer_predictions(path, predictions: Dict[str, int], class_names: Sequence[str]) -> Path:
    """Write ``predictions`` (uuid -> class index) as a viewer prediction file
    (atomically).  Returns the path."""
    mapping, names = viewer_label_mapping(class_names)
    doc = {
        "schema": SCHEMA_SEMSEG,
        "label_mapping": {str(k): v for k, v in mapping.items()},
        "new_label_names": {str(k): v for k, v in names.items()},
        "predictions": {_uuid_str(k): int(v) for k, v in predictions.items()},
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(doc, f, ensure_ascii=True)
    os.replace(tmp, path)
    return path


def read_viewer_predictions(path):
    """Read a viewer prediction file -> ``(predictions {uuid: int},
    label_mapping {int: int | None}, new_label_names {int: str})``.
    Raises ``ValueError`` if it is not a schema-1 prediction file."""
    with open(path) as f:
        doc = json.load(f)
    if not isinstance(doc, dict) or "schema" not in doc or "predictions" not in doc:
        raise ValueError(f"{str(path)!r} is not a RadarScenes viewer prediction file (needs 'schema' and 'predictions')")
    if int(doc["schema"]) != SCHEMA_SEMSEG:
        raise ValueError(f"{str(path)!r}: schema {doc['schema']} is not semantic segmentation (1)")
    preds = {str(k): int(v) for k, v in doc["predictions"].items()}
    mapping = {int(k): (None if v is None else int(v)) for k, v in doc.get("label_mapping", {}).items()}
    names = {int(k): str(v) for k, v in doc.get("new_label_names", {}).items()}
    return preds, mapping, names


def load_model(checkpoint, device):
    """Rebuild the model of a checkpoint -> ``(model in eval mode, normalizer,
    state dict)``.  Raises ``grt.checkpoint.CheckpointError`` on a bad file."""
    from .checkpoint import CheckpointError, load_checkpoint
    from .data import FeatureNormalizer
    from .train import build_model

    state = load_checkpoint(checkpoint, map_location="cpu")
    try:
        model = build_model(state["model_config"])
    except TypeError as exc:
        raise CheckpointError(f"checkpoint {str(checkpoint)!r} has a model config this grt cannot build: {exc}") from None
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise CheckpointError(
            f"checkpoint {str(checkpoint)!r}: weights do not fit its model config ({str(exc).splitlines()[0]})"
        ) from None
    model.to(device).eval()
    normalizer = FeatureNormalizer.from_state_dict(state["normalizer"]) if state.get("normalizer") is not None else None
    return model, normalizer, state


@torch.no_grad()
def predict_split(
    model,
    loader: Iterable[dict],
    *,
    device,
    normalizer=None,
    num_classes: int = 6,
    ignore_index: int = -100,
    plot_dir=None,
    num_plots: int = 4,
    plot_every: int = 1,
    class_names: Sequence[str] = (),
    progress: bool = False,
):
    """Predict every cloud of ``loader``; returns ``(predictions {uuid: class},
    ConfusionMatrix over all points, list of written PNG paths)``.

    The first ``num_plots`` clouds whose index is a multiple of ``plot_every``
    are drawn with ``grt.data.plot_cloud`` (ground truth beside prediction)
    into ``plot_dir``.
    """
    from .data import plot_cloud
    from .evaluate import evaluate_model

    predictions: Dict[str, int] = {}
    pngs = []
    counter = [0]

    def on_batch(batch, pred):
        offsets = batch["offset"].tolist()
        start = 0
        for b, end in enumerate(offsets):
            p = pred[start:end].numpy()
            for u, c in zip(batch["uuids"][b], p):
                key = _uuid_str(u)
                if key not in predictions:
                    predictions[key] = int(c)
            i = counter[0]
            if plot_dir is not None and len(pngs) < num_plots and i % max(1, plot_every) == 0:
                seq = batch["sequence"][b] if "sequence" in batch else "?"
                ts = batch["timestamp"][b] if "timestamp" in batch else "?"
                path = Path(plot_dir) / f"cloud_{i:05d}_{seq}_{ts}.png"
                plot_cloud(batch["points"][start:end].numpy(), batch["labels"][start:end].numpy(), path,
                           pred=p, title=f"{seq} @ {ts}")
                pngs.append(path)
            counter[0] += 1
            start = end

    cm = evaluate_model(model, loader, num_classes=num_classes, device=device, normalizer=normalizer,
                        ignore_index=ignore_index, on_batch=on_batch, progress=progress)
    return predictions, cm, pngs
