"""Class names, the RadarScenes label mapping and the sensor mountings.

RadarScenes stores a raw ``label_id`` in ``0..11`` per detection; GRT trains on
six classes.  ``RAW_TO_CLASS[label_id]`` gives the training class index
(``0..5``, the position in :data:`CLASS_NAMES`) or :data:`IGNORE_INDEX` for
animals and "other" objects, which stay in the input but are ignored by the
loss and the metrics.  :data:`OFFICIAL_CLASS_NAMES` / :data:`OFFICIAL_LABEL_NAMES`
are the same classes / raw labels as the official ``radar_scenes`` package
names them (``ClassificationLabel`` / ``Label`` members), which its viewer uses
to colour predictions (``docs/data.md``).
"""

from __future__ import annotations

import numpy as np

#: The six training classes; a label ``c`` means ``CLASS_NAMES[c]``.
CLASS_NAMES = ("car", "pedestrian", "pedestrian_group", "two_wheeler", "large_vehicle", "static")
#: Label of points without a class (raw animal / other); use as ``ignore_index``.
IGNORE_INDEX = -100
#: Per-point feature names a reader can return, in any subset / order.
#: ``v`` is ``vr_compensated`` (ego-motion compensated radial velocity, m/s),
#: ``rcs`` in dBsm, ``x``/``y`` in metres in the car frame of the cloud.
FEATURE_NAMES = ("x", "y", "v", "rcs")
#: Index of the static class.
STATIC = CLASS_NAMES.index("static")

#: Raw RadarScenes ``label_id`` names (index = raw id).
RAW_LABEL_NAMES = (
    "car", "large_vehicle", "truck", "bus", "train", "bicycle",
    "motorized_two_wheeler", "pedestrian", "pedestrian_group", "animal", "other", "static",
)
#: The training classes as the official package's ``ClassificationLabel`` names them
#: (same order: ``OFFICIAL_CLASS_NAMES[c]`` is class ``c``); the viewer colours by these names.
OFFICIAL_CLASS_NAMES = tuple(name.upper() for name in CLASS_NAMES)
#: The raw labels as the official package's ``Label`` names them (index = raw id).
OFFICIAL_LABEL_NAMES = tuple(name.upper() for name in RAW_LABEL_NAMES)
#: ``RAW_TO_CLASS[raw_label_id] -> training class`` (or IGNORE_INDEX).
RAW_TO_CLASS = np.array(
    [0, 4, 4, 4, 4, 3, 3, 1, 2, IGNORE_INDEX, IGNORE_INDEX, 5], dtype=np.int64
)

#: Default sensor mountings in the car frame (rear-axle centre, x forward,
#: y left): ``sensor_id -> (x, y, yaw)`` in metres / radians.
DEFAULT_MOUNTINGS = {
    1: (3.663, -0.873, -1.484),  # right
    2: (3.86, -0.70, -0.436),  # front right
    3: (3.86, 0.70, 0.436),  # front left
    4: (3.663, 0.873, 1.484),  # left
}

#: Validation sequences of the paper (the rest of the data set's
#: ``validation`` category is the test split).
VAL_SEQUENCES = (6, 42, 58, 85, 99, 122)
SPLITS = ("train", "val", "test", "all")


def map_labels(label_id: np.ndarray) -> np.ndarray:
    """Map raw ``label_id`` values ``(n,)`` to training labels ``(n,)`` int64.

    Raises ``ValueError`` for ids outside ``0..11`` and for float ids that are not whole numbers
    (a cast would truncate 10.6 to "other" and -0.5 to "car"), ``TypeError`` for other dtypes.
    """
    label_id = np.asarray(label_id)
    if label_id.dtype.kind == "f":
        whole = np.isfinite(label_id) & (label_id == np.round(label_id))
        if not whole.all():
            raise ValueError(f"label_id must hold whole numbers, got {np.unique(label_id[~whole])[:5].tolist()}")
    elif label_id.dtype.kind not in "iu":
        raise TypeError(f"label_id must be an integer array, got dtype {label_id.dtype}")
    label_id = label_id.astype(np.int64, copy=False)
    bad = (label_id < 0) | (label_id >= len(RAW_TO_CLASS))
    if bad.any():
        raise ValueError(f"label_id must be in 0..11, got {np.unique(label_id[bad])[:5].tolist()}")
    return RAW_TO_CLASS[label_id]
