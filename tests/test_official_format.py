"""The official RadarScenes tools can open what grt's synthetic generator writes.

The official ``radar_scenes`` package needs a GUI toolkit, so it is not a test
dependency.  ``OfficialAccess`` below is written for this test and touches the
files exactly as that package's ``Sequence`` / ``Scene`` classes, its
coordinate transform, its ``sensors.get_mounting`` and its viewer do
(``docs/data.md``): ``sequences.json`` -> ``["sequences"][name]["category"]``;
``scenes.json`` -> ``sequence_name``, ``first_timestamp``, ``last_timestamp``,
``scenes``; ``radar_data.h5`` in the same folder, datasets ``radar_data`` and
``odometry`` read whole; a scene is ``radar_data[radar_indices[0]:radar_indices[1]]``,
``odometry[odometry_index]``, ``odometry_timestamp``, ``sensor_id`` and the camera
image ``os.path.join(<folder>, "camera", image_name)``; scenes are walked through
``next_timestamp`` (all) or ``next_timestamp_same_sensor`` (one sensor); the viewer
reads the image with ``matplotlib.pyplot.imread``, moves other scenes'
``x_seq, y_seq`` into the car frame of the shown scene's odometry row, reads
the detection's uuid as field 11 of its row and decodes ``uuid`` / ``track_id``.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from grt.data import synthetic
from grt.data.labels import (DEFAULT_MOUNTINGS, IGNORE_INDEX, OFFICIAL_CLASS_NAMES, OFFICIAL_LABEL_NAMES,
                             RAW_LABEL_NAMES, RAW_TO_CLASS)

# the fields the official viewer shows or computes with, in the real files' order
VIEWER_FIELDS = ("timestamp", "sensor_id", "range_sc", "azimuth_sc", "rcs", "vr", "vr_compensated",
                 "x_cc", "y_cc", "x_seq", "y_seq", "uuid", "track_id", "label_id")


class OfficialAccess:
    """One sequence, opened the way the official package opens it."""

    def __init__(self, scenes_json: str):
        with open(scenes_json, "r") as f:
            meta = json.load(f)
        self.name = meta["sequence_name"]
        self.scenes = meta["scenes"]
        self.first_timestamp = meta["first_timestamp"]
        self.last_timestamp = meta["last_timestamp"]
        self.folder = os.path.dirname(scenes_json)
        import h5py

        with h5py.File(os.path.join(self.folder, "radar_data.h5"), "r") as f:
            self.radar_data = f["radar_data"][:]
            self.odometry = f["odometry"][:]

    def scene(self, timestamp) -> dict:
        entry = self.scenes[str(timestamp)]
        start, end = entry["radar_indices"][0], entry["radar_indices"][1]
        return {"timestamp": int(timestamp), "radar_data": self.radar_data[start:end],
                "odometry": self.odometry[entry["odometry_index"]],
                "odometry_timestamp": entry["odometry_timestamp"], "sensor_id": entry["sensor_id"],
                "camera_image_name": os.path.join(self.folder, "camera", entry["image_name"])}

    def walk(self, key="next_timestamp", start=None):
        """Timestamps from ``start`` (default the first) along ``key`` until it is null."""
        t = self.first_timestamp if start is None else start
        while t is not None:
            yield t
            t = self.scenes[str(t)][key]


def seq_to_car(x_seq, y_seq, odometry):
    """The official transform: the odometry pose's car frame."""
    c, s = np.cos(odometry["yaw_seq"]), np.sin(odometry["yaw_seq"])
    dx, dy = x_seq - odometry["x_seq"], y_seq - odometry["y_seq"]
    return c * dx + s * dy, -s * dx + c * dy


# the official package's enums, written out here: Label (raw id -> name), ClassificationLabel
# (class id -> name) and its translation of raw labels to classes (None: no class)
OFFICIAL_LABEL = {0: "CAR", 1: "LARGE_VEHICLE", 2: "TRUCK", 3: "BUS", 4: "TRAIN", 5: "BICYCLE",
                  6: "MOTORIZED_TWO_WHEELER", 7: "PEDESTRIAN", 8: "PEDESTRIAN_GROUP", 9: "ANIMAL", 10: "OTHER",
                  11: "STATIC"}
OFFICIAL_CLASS = {0: "CAR", 1: "PEDESTRIAN", 2: "PEDESTRIAN_GROUP", 3: "TWO_WHEELER", 4: "LARGE_VEHICLE", 5: "STATIC"}
OFFICIAL_TRANSLATION = {"CAR": "CAR", "LARGE_VEHICLE": "LARGE_VEHICLE", "TRUCK": "LARGE_VEHICLE",
                        "BUS": "LARGE_VEHICLE", "TRAIN": "LARGE_VEHICLE", "BICYCLE": "TWO_WHEELER",
                        "MOTORIZED_TWO_WHEELER": "TWO_WHEELER", "PEDESTRIAN": "PEDESTRIAN",
                        "PEDESTRIAN_GROUP": "PEDESTRIAN_GROUP", "ANIMAL": None, "OTHER": None, "STATIC": "STATIC"}


def test_official_names_and_mapping():
    assert OFFICIAL_LABEL_NAMES == tuple(OFFICIAL_LABEL[k] for k in range(12))
    assert OFFICIAL_CLASS_NAMES == tuple(OFFICIAL_CLASS[k] for k in range(6))
    for raw, name in OFFICIAL_LABEL.items():
        want = OFFICIAL_TRANSLATION[name]
        got = int(RAW_TO_CLASS[raw])
        assert (got == IGNORE_INDEX) if want is None else (OFFICIAL_CLASS_NAMES[got] == want)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    synthetic.generate(root, sequences=3, seed=2, duration=4.0, workers=1)
    return root / "data"


def test_sequences_and_sensors_json(synth):
    with open(synth / "sequences.json") as f:
        seqs = json.load(f)["sequences"]
    assert {m["category"] for m in seqs.values()} <= {"train", "validation"}
    train = [n for n, m in seqs.items() if m["category"] == "train"]
    assert train and all((synth / n / "scenes.json").is_file() for n in seqs)
    with open(synth / "sensors.json") as f:
        sensors = json.load(f)
    for sid, (x, y, yaw) in DEFAULT_MOUNTINGS.items():  # get_mounting(sid, json_path) reads radar_<id>
        m = sensors[f"radar_{sid}"]
        assert (m["x"], m["y"], m["yaw"]) == (x, y, yaw)


def test_every_scene_opens_as_in_the_official_package(synth):
    import matplotlib.pyplot as plt

    for seq_dir in sorted(synth.glob("sequence_*")):
        seq = OfficialAccess(str(seq_dir / "scenes.json"))
        assert seq.name == seq_dir.name
        assert seq.radar_data.dtype.names[:len(VIEWER_FIELDS)] == VIEWER_FIELDS  # the viewer reads row[11] as uuid
        timestamps = list(seq.walk())
        assert timestamps == sorted(int(t) for t in seq.scenes) and timestamps[-1] == seq.last_timestamp
        images = {}
        for t in timestamps:
            sc = seq.scene(t)
            rd = sc["radar_data"]
            assert (rd["timestamp"] == t).all() and (rd["sensor_id"] == sc["sensor_id"]).all()
            assert sc["odometry"]["timestamp"] == sc["odometry_timestamp"]
            assert set(rd["label_id"].tolist()) <= set(range(len(RAW_LABEL_NAMES)))
            assert all(len(r[11]) == 36 for r in rd) and all(isinstance(r["track_id"].decode(), str) for r in rd)
            images.setdefault(sc["camera_image_name"], plt.imread(sc["camera_image_name"]))
        for name, img in images.items():  # the viewer shows each image it names
            assert os.path.exists(name) and img.ndim == 3 and img.shape[2] == 3 and img.size > 0
        assert len(images) == len(os.listdir(seq_dir / "camera"))  # every written image is used


def test_same_sensor_walk_and_viewer_frames(synth):
    seq = OfficialAccess(str(synth / "sequence_1" / "scenes.json"))
    for sid in (1, 2, 3, 4):
        first = next(t for t in seq.walk() if seq.scene(t)["sensor_id"] == sid)
        same = list(seq.walk("next_timestamp_same_sensor", first))
        assert same == [int(t) for t, e in seq.scenes.items() if e["sensor_id"] == sid]
    # the viewer draws other scenes in the car frame of the shown one through x_seq, y_seq
    timestamps = list(seq.walk())
    shown = seq.scene(timestamps[len(timestamps) // 2])
    x, y = seq_to_car(shown["radar_data"]["x_seq"].astype(np.float64),
                      shown["radar_data"]["y_seq"].astype(np.float64), shown["odometry"])
    ok = np.isfinite(x)
    assert ok.all()
    # the odometry row is the nearest 100 Hz one: within 5 ms of the scan (< 0.5 m at these speeds)
    np.testing.assert_allclose(x, shown["radar_data"]["x_cc"], atol=0.5)
    np.testing.assert_allclose(y, shown["radar_data"]["y_cc"], atol=0.5)
