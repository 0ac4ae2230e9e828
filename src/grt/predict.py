"""Inference from a checkpoint: per-detection predictions in the RadarScenes
viewer's prediction-file format, and bird's-eye-view PNGs.

Viewer format (``radar_scenes.evaluation``, schema 1 = semantic segmentation)::

    {"schema": 1,
     "label_mapping": {raw label_id (0..11): training class or null},
     "new_label_names": {training class: NAME},
     "predictions": {detection uuid: predicted training class}}

``NAME`` is the official name of the class in the RadarScenes tools (the
member name of their ``ClassificationLabel``: ``CAR``, ``PEDESTRIAN``,
``PEDESTRIAN_GROUP``, ``TWO_WHEELER``, ``LARGE_VEHICLE``, ``STATIC``), by which
the official viewer picks each class's colour; grt's class names are these in
lower case (``grt.data.CLASS_NAMES``), see ``docs/data.md``.
:func:`read_viewer_predictions` maps the official names back to grt's, so a
file written for ``CLASS_NAMES`` reads back as ``CLASS_NAMES``.  JSON object
keys are strings, so the ints above appear as ``"0"``, ``"1"``...;
:func:`read_viewer_predictions` turns them back into ints.

``grt.data.RadarScenes`` builds disjoint clouds, so each detection is
predicted once; should a uuid ever appear in several clouds, the prediction
kept is the one from the first cloud, in split order, that contains it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence, Tuple

import numpy as np
import torch

from ._io import atomic_write_text
from .data.labels import CLASS_NAMES, FEATURE_NAMES, IGNORE_INDEX, RAW_TO_CLASS

__all__ = [
    "load_model",
    "write_viewer_predictions",
    "read_viewer_predictions",
    "viewer_label_mapping",
    "official_class_name",
    "predict_split",
]

SCHEMA_SEMSEG = 1


def official_class_name(name: str) -> str:
    """The RadarScenes tools' name of a grt class (``"large_vehicle"`` -> ``"LARGE_VEHICLE"``)."""
    return str(name).upper()


def viewer_label_mapping(class_names: Sequence[str]) -> Tuple[Dict[int, Optional[int]], Dict[int, str]]:
    """``(label_mapping, new_label_names)`` for the viewer: raw RadarScenes
    ``label_id`` -> training class (``None`` for ignored raw classes), and
    training class -> official class name."""
    mapping = {int(raw): (None if int(c) == IGNORE_INDEX else int(c)) for raw, c in enumerate(RAW_TO_CLASS)}
    names = {i: official_class_name(n) for i, n in enumerate(class_names)}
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
    return atomic_write_text(path, json.dumps(doc, ensure_ascii=True))


def read_viewer_predictions(path):
    """Read a viewer prediction file -> ``(predictions {uuid: int},
    label_mapping {int: int | None}, new_label_names {int: str})``; official
    class names come back as grt's (``"CAR"`` -> ``"car"``), others unchanged.
    Raises ``ValueError`` if it is not a schema-1 prediction file."""
    with open(path) as f:
        doc = json.load(f)
    if not isinstance(doc, dict) or "schema" not in doc or "predictions" not in doc:
        raise ValueError(f"{str(path)!r} is not a RadarScenes viewer prediction file (needs 'schema' and 'predictions')")
    if int(doc["schema"]) != SCHEMA_SEMSEG:
        raise ValueError(f"{str(path)!r}: schema {doc['schema']} is not semantic segmentation (1)")
    preds = {str(k): int(v) for k, v in doc["predictions"].items()}
    mapping = {int(k): (None if v is None else int(v)) for k, v in doc.get("label_mapping", {}).items()}
    ours = {official_class_name(n): n for n in CLASS_NAMES}
    names = {int(k): ours.get(str(v), str(v)) for k, v in doc.get("new_label_names", {}).items()}
    return preds, mapping, names


def load_model(checkpoint, device):
    """Rebuild the model of a checkpoint -> ``(model in eval mode, None, state dict)``.

    The feature normaliser lives inside the model (``model.input_norm``), so the
    second item is always ``None``; it stays so that a :class:`grt.Predictor`
    can still be built from a model plus an external ``FeatureNormalizer``.
    Raises ``grt.checkpoint.CheckpointError`` on a bad file, including NaN/inf
    weights and a normaliser whose std is not positive (see
    :func:`grt.checkpoint.load_model`, which does the work)."""
    from .checkpoint import load_model as _load

    model, state = _load(checkpoint, device)
    return model, None, state


def _as_predictor(model, normalizer, device, class_names):
    from .predictor import Predictor

    if isinstance(model, Predictor):
        return model
    features = getattr(normalizer, "names", None) or FEATURE_NAMES
    return Predictor(model, normalizer, feature_names=features, class_names=tuple(class_names) or CLASS_NAMES,
                     device=device)


def predict_split(
    model,
    loader: Iterable[dict],
    *,
    device=None,
    normalizer=None,
    num_classes: int = len(CLASS_NAMES),
    ignore_index: int = IGNORE_INDEX,
    plot_dir=None,
    num_plots: int = 4,
    plot_every: int = 1,
    class_names: Sequence[str] = (),
    progress: bool = False,
):
    """Predict every cloud of ``loader`` with a :class:`grt.Predictor` (``model``
    is one, or a network that is wrapped in one with ``normalizer`` and
    ``device``); returns ``(predictions {uuid: class}, ConfusionMatrix over all
    points, list of written PNG paths)``.

    The first ``num_plots`` clouds whose index is a multiple of ``plot_every``
    are drawn with ``grt.data.plot_cloud`` (ground truth beside prediction)
    into ``plot_dir``.
    """
    from .data import plot_cloud
    from .evaluate import ConfusionMatrix

    predictor = _as_predictor(model, normalizer, device, class_names)
    cmat = ConfusionMatrix(num_classes, ignore_index)
    predictions: Dict[str, int] = {}
    pngs = []
    counter = 0
    if progress:
        from tqdm import tqdm

        loader = tqdm(loader, desc="predict", leave=False, dynamic_ncols=True)
    for batch in loader:
        pred = predictor.predict_batch(batch["points"], batch["features"], batch["offset"])
        cmat.update(pred, batch["labels"])
        start = 0
        for b, end in enumerate(batch["offset"].tolist()):
            p = pred[start:end].numpy()
            for u, c in zip(batch["uuids"][b], p):
                predictions.setdefault(_uuid_str(u), int(c))
            if plot_dir is not None and len(pngs) < num_plots and counter % max(1, plot_every) == 0:
                seq = batch["sequence"][b] if "sequence" in batch else "?"
                ts = batch["timestamp"][b] if "timestamp" in batch else "?"
                path = Path(plot_dir) / f"cloud_{counter:05d}_{seq}_{ts}.png"
                plot_cloud(batch["points"][start:end].numpy(), batch["labels"][start:end].numpy(), path,
                           pred=p, title=f"{seq} @ {ts}")
                pngs.append(path)
            counter += 1
            start = end
    return predictions, cmat, pngs
