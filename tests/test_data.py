"""Tests of grt.data: reader, synthetic generator, augmentation, batching, plots."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import warnings

import h5py
import numpy as np
import pytest
import torch

from grt.data import (CLASS_NAMES, FEATURE_NAMES, IGNORE_INDEX, DataWarning, FeatureNormalizer, RadarScenes,
                      RadarScenesError, build_clouds, collate, default_cache_dir, map_labels, plot_cloud, split_of,
                      spread_indices, synthetic, transforms)

STATIC = CLASS_NAMES.index("static")
# the generated sequences' first scans precede the odometry (NaN x_seq): the reader warns about them
pytestmark = pytest.mark.filterwarnings(r"ignore:RadarScenes\(.*skipped:UserWarning")
# the label mapping of docs/data.md, written out independently of grt.data.labels
EXPECTED_LABEL = {0: 0, 1: 4, 2: 4, 3: 4, 4: 4, 5: 3, 6: 3, 7: 1, 8: 2, 9: IGNORE_INDEX, 10: IGNORE_INDEX, 11: 5}


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A tiny generated set: 3 sequences (train 1, val 6, test 13) of 5 s."""
    root = tmp_path_factory.mktemp("synth")
    out = synthetic.generate(root, sequences=3, seed=1, duration=5.0, workers=1)
    assert out == root
    return root


def _cache(tmp_path):
    d = tmp_path / "cache"
    d.mkdir(exist_ok=True)
    return d


# a hand-built sequence: 14 scans whose sensor order exercises the grouping rule
HB_SENSORS = [1, 2, 1, 3, 4, 2, 3, 4, 1, 4, 1, 2, 3, 1]
HB_CLOUDS = [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]]  # scan 0 replaced by scan 2; scan 13 left over
HB_EMPTY_SCAN = 7


def write_handbuilt(data_dir, number=1, category="train", nan_field=None, nan_scan=6, seed=0, bad_value=np.nan):
    """Write ``sequence_<number>`` by hand (not through the generator), with field
    widths and order unlike the generator's; ``bad_value`` in the first row of
    ``nan_scan`` of ``nan_field`` if given.  Returns the ground truth."""
    rng = np.random.default_rng(seed)
    name = f"sequence_{number}"
    d = data_dir / name
    d.mkdir(parents=True)
    dtype = np.dtype([("uuid", "S40"), ("label_id", "<i4"), ("x_seq", "<f8"), ("y_seq", "<f8"),
                      ("timestamp", "<i8"), ("sensor_id", "<i2"), ("rcs", "<f8"), ("vr_compensated", "<f4"),
                      ("track_id", "S20"), ("vr", "<f4"), ("range_sc", "<f4"), ("azimuth_sc", "<f4"),
                      ("x_cc", "<f4"), ("y_cc", "<f4")])
    counts = [0 if j == HB_EMPTY_SCAN else 3 + j % 3 for j in range(len(HB_SENSORS))]
    n = sum(counts)
    rows = np.zeros(n, dtype)
    ts = [1000 + 18_000 * j for j in range(len(HB_SENSORS))]
    starts = np.concatenate([[0], np.cumsum(counts)])
    rows["timestamp"] = np.repeat(ts, counts)
    rows["sensor_id"] = np.repeat(HB_SENSORS, counts)
    rows["x_seq"] = rng.uniform(-50, 50, n) + 1000.0
    rows["y_seq"] = rng.uniform(-50, 50, n) - 2000.0
    rows["rcs"] = rng.normal(0, 5, n)
    rows["vr_compensated"] = rng.normal(0, 3, n)
    rows["label_id"] = np.arange(n) % 12
    rows["uuid"] = [f"det-{k:04d}".encode() for k in range(n)]
    rows["track_id"] = [b"" if k % 12 == 11 else f"trk-{k % 12}".encode() for k in range(n)]
    if nan_field is not None:
        rows[nan_field][starts[nan_scan]] = bad_value
    odo = np.zeros(len(ts), [("timestamp", "<u8"), ("x_seq", "<f4"), ("y_seq", "<f8"), ("yaw_seq", "<f8"),
                             ("vx", "<f8"), ("yaw_rate", "<f8")])
    odo["timestamp"] = ts
    odo["x_seq"] = 1000.0 + rng.uniform(-5, 5, len(ts))
    odo["y_seq"] = -2000.0 + rng.uniform(-5, 5, len(ts))
    odo["yaw_seq"] = rng.uniform(-np.pi, np.pi, len(ts))
    with h5py.File(d / "radar_data.h5", "w") as f:
        f["radar_data"] = rows
        f["odometry"] = odo
    scenes = {str(ts[j]): {"sensor_id": HB_SENSORS[j], "radar_indices": [int(starts[j]), int(starts[j + 1])],
                           "odometry_index": j, "odometry_timestamp": ts[j], "image_name": None,
                           "prev_timestamp": None, "next_timestamp": None,
                           "prev_timestamp_same_sensor": None, "next_timestamp_same_sensor": None}
              for j in range(len(ts))}
    # keys deliberately not in time order: the reader must sort them
    scenes = dict(reversed(list(scenes.items())))
    with open(d / "scenes.json", "w") as f:
        json.dump({"sequence_name": name, "category": category, "first_timestamp": ts[0],
                   "last_timestamp": ts[-1], "scenes": scenes}, f)
    return {"rows": rows, "odo": odo, "starts": starts, "ts": ts, "name": name}


def write_sequences_json(data_dir, cats):
    with open(data_dir / "sequences.json", "w") as f:
        json.dump({"n_sequences": len(cats), "sequences": {k: {"category": c, "n_scenes": 0, "length": 1.0}
                                                          for k, c in cats.items()}}, f)


@pytest.fixture()
def handbuilt(tmp_path):
    data = tmp_path / "rs" / "data"
    data.mkdir(parents=True)
    gt = write_handbuilt(data)
    write_sequences_json(data, {gt["name"]: "train"})
    return tmp_path / "rs", gt


# ----------------------------------------------------------------------------- cloud building
@pytest.mark.parametrize("sensors,expected", [
    ([1, 2, 3, 4], [[0, 1, 2, 3]]),
    ([1, 2, 3], []),
    ([1, 1, 2, 3, 4], [[1, 2, 3, 4]]),
    ([4, 3, 2, 1, 1, 2, 3, 4], [[3, 2, 1, 0], [4, 5, 6, 7]]),
    ([1, 2, 2, 3, 1, 4, 2], [[4, 2, 3, 5]]),
    (HB_SENSORS, [[2, 1, 3, 4], [8, 5, 6, 7], [10, 11, 12, 9]]),
])
def test_build_clouds(sensors, expected):
    out = build_clouds(sensors)
    assert out.shape == (len(expected), 4)
    assert out.tolist() == expected  # column k = scan of sensor k + 1


def test_build_clouds_unknown_sensor():
    with pytest.raises(ValueError, match="sensor_id 7"):
        build_clouds([1, 2, 7])


def test_handbuilt_clouds_geometry_labels(handbuilt, tmp_path):
    root, gt = handbuilt
    ds = RadarScenes(root, "train", features=("rcs", "x", "v"), cache_dir=_cache(tmp_path), progress=False)
    assert len(ds) == len(HB_CLOUDS) and ds.num_skipped == 0
    rows, starts, odo = gt["rows"], gt["starts"], gt["odo"]
    seen = []
    for c, scans in enumerate(HB_CLOUDS):
        it = ds[c]
        sel = np.concatenate([np.arange(starts[j], starts[j + 1]) for j in scans])  # oldest scan first
        newest = max(scans)
        assert it["sequence"] == gt["name"] and it["timestamp"] == gt["ts"][newest]
        assert it["uuids"].tolist() == [u.decode() for u in rows["uuid"][sel]]
        # car frame of the newest scan's odometry row, computed here independently
        px, py, yaw = float(odo["x_seq"][newest]), odo["y_seq"][newest], odo["yaw_seq"][newest]
        dx, dy = rows["x_seq"][sel] - px, rows["y_seq"][sel] - py
        x = np.cos(yaw) * dx + np.sin(yaw) * dy
        y = -np.sin(yaw) * dx + np.cos(yaw) * dy
        assert it["points"].dtype == np.float32 and it["points"].shape == (len(sel), 2)
        np.testing.assert_allclose(it["points"][:, 0], x, atol=2e-4)
        np.testing.assert_allclose(it["points"][:, 1], y, atol=2e-4)
        # pose distances are preserved
        np.testing.assert_allclose(np.hypot(*it["points"].T), np.hypot(dx, dy), atol=2e-4)
        # feature columns follow the requested order
        assert it["features"].dtype == np.float32 and it["features"].shape == (len(sel), 3)
        np.testing.assert_allclose(it["features"][:, 0], rows["rcs"][sel], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(it["features"][:, 1], it["points"][:, 0])
        np.testing.assert_allclose(it["features"][:, 2], rows["vr_compensated"][sel], rtol=1e-6)
        # label mapping and ignore index
        assert it["labels"].dtype == np.int64
        assert it["labels"].tolist() == [EXPECTED_LABEL[int(k)] for k in rows["label_id"][sel]]
        assert it["track_ids"].tolist() == [t.decode() for t in rows["track_id"][sel]]
        seen += sel.tolist()
    # clouds are disjoint; scan 0 (replaced) and scan 13 (incomplete group) are in none
    assert len(seen) == len(set(seen))
    assert not set(range(starts[0], starts[1])) & set(seen)
    assert not set(range(starts[13], starts[14])) & set(seen)
    assert {EXPECTED_LABEL[k] for k in range(12)} >= set(np.concatenate([ds[i]["labels"] for i in range(3)]))
    with pytest.raises(IndexError):
        ds[3]


@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf, 3e38, -2e6], ids=str)
@pytest.mark.parametrize("nan_field,features,skipped", [
    ("vr_compensated", FEATURE_NAMES, 1),
    ("vr_compensated", ("x", "y", "rcs"), 0),  # v not used: nothing to skip
    ("rcs", ("x", "y", "rcs"), 1),
    ("x_seq", ("v",), 1),  # coordinates are always used
    ("y_seq", FEATURE_NAMES, 1),
])
def test_nan_clouds_skipped_with_warning(tmp_path, nan_field, features, skipped, bad_value):
    data = tmp_path / "data"
    data.mkdir()
    gt = write_handbuilt(data, nan_field=nan_field, nan_scan=6, bad_value=bad_value)  # scan 6 is in cloud 1
    write_sequences_json(data, {gt["name"]: "train"})
    if skipped:
        with pytest.warns(DataWarning, match="skipped 1 of 3 clouds") as rec:
            ds = RadarScenes(tmp_path, "train", features=features, cache_dir=_cache(tmp_path), progress=False)
        assert len(rec) == 1 and issubclass(rec[0].category, UserWarning)
        field = "x_seq/y_seq/pose" if nan_field in ("x_seq", "y_seq") else nan_field
        assert ds.skipped_by_field == {field: 1} and f"1 for {field}" in str(rec[0].message)
    else:
        ds = RadarScenes(tmp_path, "train", features=features, cache_dir=_cache(tmp_path), progress=False)
        assert ds.skipped_by_field == {}
    assert ds.num_skipped == skipped and len(ds) == 3 - skipped
    ts = [ds[i]["timestamp"] for i in range(len(ds))]
    if skipped:
        assert gt["ts"][8] not in ts and ts == [gt["ts"][4], gt["ts"][12]]
    for i in range(len(ds)):
        assert np.isfinite(ds[i]["features"]).all() and np.isfinite(ds[i]["points"]).all()


def test_index_cache_reused_and_invalidated(handbuilt, tmp_path, monkeypatch):
    from grt.data import radarscenes

    root, gt = handbuilt
    cache = _cache(tmp_path)
    a = RadarScenes(root, "train", cache_dir=cache, progress=False)
    assert list(cache.glob("*.npz"))
    calls = []
    real = radarscenes._index_sequence
    monkeypatch.setattr(radarscenes, "_index_sequence", lambda *x: calls.append(x) or real(*x))
    b = RadarScenes(root, "train", cache_dir=cache, progress=False)
    assert calls == [] and len(b) == len(a)
    np.testing.assert_array_equal(a[1]["points"], b[1]["points"])
    # rewriting the file (new size/mtime) invalidates the cache
    with open(root / "data" / gt["name"] / "scenes.json", "a") as f:
        f.write("\n ")
    RadarScenes(root, "train", cache_dir=cache, progress=False)
    assert len(calls) == 1


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "bad crc"])
def test_a_damaged_index_cache_is_rebuilt(handbuilt, tmp_path, damage):
    root, gt = handbuilt
    cache = _cache(tmp_path)
    a = RadarScenes(root, "train", cache_dir=cache, progress=False)
    (npz,) = cache.glob("*.npz")
    data = npz.read_bytes()
    if damage == "bad crc":  # flip a byte inside the first stored array: the zip's CRC check fails
        i = data.index(b"NUMPY") + 200
        data = data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]
    npz.write_bytes({"empty": b"", "truncated": data[:300], "garbage": b"not a zip file" * 20,
                     "bad crc": data}[damage])
    b = RadarScenes(root, "train", cache_dir=cache, progress=False)
    assert len(b) == len(a)
    np.testing.assert_array_equal(a[1]["points"], b[1]["points"])
    with np.load(npz) as z:  # rewritten whole
        assert "key" in z.files


@pytest.mark.parametrize("field,value", [("yaw_seq", np.inf), ("x_seq", 5e7), ("y_seq", np.nan)])
def test_implausible_pose_skips_the_cloud(tmp_path, field, value):
    data = tmp_path / "data"
    data.mkdir()
    gt = write_handbuilt(data)
    with h5py.File(data / gt["name"] / "radar_data.h5", "r+") as f:
        odo = f["odometry"][...]
        odo[field][8] = value  # the odometry row of cloud 1's newest scan
        f["odometry"][...] = odo
    write_sequences_json(data, {gt["name"]: "train"})
    with pytest.warns(DataWarning, match="skipped 1 of 3 clouds"):
        ds = RadarScenes(tmp_path, "train", cache_dir=_cache(tmp_path), progress=False)
    assert [ds[i]["timestamp"] for i in range(len(ds))] == [gt["ts"][4], gt["ts"][12]]


def test_bad_label_id_names_sequence_and_file(handbuilt, tmp_path):
    root, gt = handbuilt
    h5 = root / "data" / gt["name"] / "radar_data.h5"
    with h5py.File(h5, "r+") as f:
        rows = f["radar_data"][...]
        rows["label_id"][5] = 12
        f["radar_data"][...] = rows
    with pytest.raises(RadarScenesError, match=r"label_id must be in 0\.\.11, got \[12\]") as e:
        RadarScenes(root, "train", cache_dir=_cache(tmp_path), progress=False)
    assert gt["name"] in str(e.value) and str(h5) in str(e.value)


def test_index_cache_sees_an_in_place_rewrite(handbuilt, tmp_path):
    """Same size, mtime set back: the ctime / digest in the key still catch the change."""
    root, gt = handbuilt
    cache = _cache(tmp_path)
    assert RadarScenes(root, "train", cache_dir=cache, progress=False).num_skipped == 0
    h5 = root / "data" / gt["name"] / "radar_data.h5"
    st = h5.stat()
    with h5py.File(h5, "r+") as f:
        rows = f["radar_data"][...]
        rows["x_seq"][gt["starts"][6]] = np.inf  # scan 6 is in cloud 1
        f["radar_data"][...] = rows
    os.utime(h5, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert h5.stat().st_size == st.st_size and h5.stat().st_mtime_ns == st.st_mtime_ns
    with pytest.warns(DataWarning, match="skipped 1 of 3"):
        assert len(RadarScenes(root, "train", cache_dir=cache, progress=False)) == 2


def test_default_cache_is_outside_the_data_set(handbuilt, tmp_path, monkeypatch):
    root, _ = handbuilt
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    RadarScenes(root, "train", progress=False)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before  # nothing written into the data set
    where = default_cache_dir(root / "data")
    assert where.parent == tmp_path / "xdg" / "grt" / "index" and list(where.glob("*.index.npz"))
    assert default_cache_dir(tmp_path) != where  # one folder per data set


def test_unwritable_cache_warns_once(tmp_path):
    data = tmp_path / "rs" / "data"
    data.mkdir(parents=True)
    names = [write_handbuilt(data, number=k)["name"] for k in (1, 2)]
    write_sequences_json(data, {n: "train" for n in names})
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    with pytest.warns(DataWarning, match="index cache off") as rec:
        ds = RadarScenes(tmp_path / "rs", "train", cache_dir=blocker / "cache", progress=False)
    assert len(rec) == 1 and len(ds) == 6


def test_data_warning_prints_as_one_line():
    line = warnings.formatwarning("skipped 2 clouds", DataWarning, "/x/radarscenes.py", 12, "warnings.warn(...)")
    assert line == "DataWarning: skipped 2 clouds\n"
    other = warnings.formatwarning("plain", UserWarning, "/x/y.py", 12, "warnings.warn(...)")
    assert "/x/y.py:12" in other and "warnings.warn(...)" in other  # other warnings keep their format
    code = "import warnings, grt.data; warnings.warn('skipped 1 of 3 clouds', grt.data.DataWarning)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stderr == "DataWarning: skipped 1 of 3 clouds\n"


def test_root_or_data_dir_and_bad_arguments(handbuilt, tmp_path):
    root, _ = handbuilt
    a = RadarScenes(root, "train", cache_dir=_cache(tmp_path), progress=False)
    b = RadarScenes(root / "data", "train", cache_dir=_cache(tmp_path), progress=False)
    assert len(a) == len(b) == 3
    with pytest.raises(ValueError, match="split"):
        RadarScenes(root, "validation")
    with pytest.raises(ValueError, match="features"):
        RadarScenes(root, "train", features=("x", "vr"))
    with pytest.raises(FileNotFoundError, match="sequences.json"):
        RadarScenes(tmp_path / "nowhere")


# ----------------------------------------------------------------------------- broken files
def test_truncated_h5_names_the_file(synth, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(synth / "data", data)
    h5 = data / "sequence_6" / "radar_data.h5"
    size = h5.stat().st_size
    with open(h5, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(RadarScenesError) as e:
        RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)
    assert str(h5) in str(e.value) and "sequence_6" in str(e.value)
    # the other splits do not touch the broken file
    assert len(RadarScenes(tmp_path, "train", cache_dir=_cache(tmp_path), progress=False)) > 0


def test_missing_and_malformed_files(synth, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(synth / "data", data)
    (data / "sequence_13" / "scenes.json").unlink()
    with pytest.raises(FileNotFoundError) as e:
        RadarScenes(tmp_path, "test", cache_dir=_cache(tmp_path), progress=False)
    assert "sequence_13" in str(e.value) and "scenes.json" in str(e.value)
    # radar_indices pointing past the end of radar_data
    p = data / "sequence_6" / "scenes.json"
    sc = json.loads(p.read_text())
    last = list(sc["scenes"])[-1]
    sc["scenes"][last]["radar_indices"][1] += 1000
    p.write_text(json.dumps(sc))
    with pytest.raises(RadarScenesError, match="sequence_6.*radar_indices"):
        RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)
    # two scans claiming the same rows (the later scan's sensor would take the earlier one's rows)
    sc["scenes"][last]["radar_indices"][1] -= 1000
    keys = list(sc["scenes"])
    sc["scenes"][keys[5]]["radar_indices"] = list(sc["scenes"][keys[6]]["radar_indices"])
    p.write_text(json.dumps(sc))
    with pytest.raises(RadarScenesError, match=f"sequence_6.*scans {keys[5]} and {keys[6]} share rows"):
        RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)
    # a radar_data without a needed field
    d = data / "sequence_1" / "radar_data.h5"
    with h5py.File(d, "r") as f:
        rd, odo = f["radar_data"][...], f["odometry"][...]
    names = [n for n in rd.dtype.names if n != "vr_compensated"]
    with h5py.File(d, "w") as f:
        f["radar_data"] = rd[names]
        f["odometry"] = odo
    with pytest.raises(RadarScenesError, match="vr_compensated") as e:
        RadarScenes(tmp_path, "train", cache_dir=_cache(tmp_path), progress=False)
    assert str(d) in str(e.value)


def test_rows_no_scan_lists_are_reported(synth, tmp_path):
    """radar_data rows outside every scan's radar_indices are never read: the loader says how many
    (also when the index comes from the cache), instead of dropping them silently."""
    data = tmp_path / "data"
    shutil.copytree(synth / "data", data)
    full = RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)
    assert full.uncovered_rows == {}
    p = data / "sequence_6" / "scenes.json"
    sc = json.loads(p.read_text())
    keys = list(sc["scenes"])
    a, b = sc["scenes"][keys[3]]["radar_indices"]
    del sc["scenes"][keys[3]]
    p.write_text(json.dumps(sc))
    for _ in range(2):  # built, then read from the cache
        with pytest.warns(DataWarning, match=f"{b - a} rows of radar_data in 1 sequences belong to no scan"):
            ds = RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)
        assert ds.uncovered_rows == {"sequence_6": b - a}


@pytest.mark.parametrize("field, value", [("odometry_index", 3.7), ("sensor_id", True), ("radar_indices", [0.5, 9])])
def test_scenes_json_entries_must_be_whole_numbers(synth, tmp_path, field, value):
    data = tmp_path / "data"
    shutil.copytree(synth / "data", data)
    p = data / "sequence_6" / "scenes.json"
    sc = json.loads(p.read_text())
    key = list(sc["scenes"])[2]
    sc["scenes"][key][field] = value
    p.write_text(json.dumps(sc))
    with pytest.raises(RadarScenesError, match=f"sequence_6.*scan {key}: {field} must hold whole numbers"):
        RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)
    sc["scenes"][key][field] = float(3) if field == "odometry_index" else sc["scenes"][key][field]
    if field == "odometry_index":  # a whole float is that number
        p.write_text(json.dumps(sc))
        assert len(RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)) > 0


def test_float_label_ids_must_be_whole(synth, tmp_path):
    """A float label_id column is read only where every value is a whole number: a cast made 10.6
    "other" (ignored) and -0.5 "car"."""
    assert map_labels(np.array([11.0, 0.0, 5.0])).tolist() == map_labels(np.array([11, 0, 5])).tolist()
    for bad in ([10.6, 7.0], [-0.5], [float("nan")]):
        with pytest.raises(ValueError, match="whole numbers"):
            map_labels(np.array(bad))
    with pytest.raises(TypeError, match="integer array"):
        map_labels(np.array([b"1"]))
    data = tmp_path / "data"
    shutil.copytree(synth / "data", data)
    d = data / "sequence_6" / "radar_data.h5"
    with h5py.File(d, "r") as f:
        rd, odo = f["radar_data"][...], f["odometry"][...]
    dt = [(n, "<f4" if n == "label_id" else rd.dtype[n]) for n in rd.dtype.names]
    new = np.empty(rd.shape, dtype=dt)
    for n in rd.dtype.names:
        new[n] = rd[n]
    new["label_id"][new["label_id"] == 11] = 10.6
    with h5py.File(d, "w") as f:
        f["radar_data"] = new
        f["odometry"] = odo
    with pytest.raises(RadarScenesError, match="sequence_6.*label_id must hold whole numbers"):
        RadarScenes(tmp_path, "val", cache_dir=_cache(tmp_path), progress=False)


# ----------------------------------------------------------------------------- splits
@pytest.mark.parametrize("name,category,split", [
    ("sequence_6", "validation", "val"), ("sequence_42", "validation", "val"),
    ("sequence_122", "validation", "val"), ("sequence_43", "validation", "test"),
    ("sequence_13", "validation", "test"), ("sequence_6", "train", "train"), ("sequence_7", "train", "train"),
])
def test_split_of(name, category, split):
    assert split_of(name, category) == split


def test_split_of_bad():
    with pytest.raises(ValueError, match="category"):
        split_of("sequence_1", "test")
    with pytest.raises(ValueError, match="sequence_<N>"):
        split_of("seq1", "train")


def test_splits_of_generated_set(synth, tmp_path):
    meta = json.loads((synth / "data" / "sequences.json").read_text())["sequences"]
    assert {k: v["category"] for k, v in meta.items()} == {
        "sequence_1": "train", "sequence_6": "validation", "sequence_13": "validation"}
    got = {s: RadarScenes(synth, s, cache_dir=_cache(tmp_path), progress=False)
           for s in ("train", "val", "test", "all")}
    assert got["train"].sequence_names == ["sequence_1"]
    assert got["val"].sequence_names == ["sequence_6"]
    assert got["test"].sequence_names == ["sequence_13"]
    assert got["all"].sequence_names == ["sequence_1", "sequence_6", "sequence_13"]
    assert len(got["all"]) == len(got["train"]) + len(got["val"]) + len(got["test"])
    assert {got["val"][i]["sequence"] for i in range(len(got["val"]))} == {"sequence_6"}


@pytest.mark.parametrize("n", [1, 2, 3, 12, 40])
def test_sequence_plan(n):
    plan = synthetic.sequence_plan(n)
    assert len(plan) == n and len({k for k, _ in plan}) == n
    splits = [split_of(f"sequence_{k}", c) for k, c in plan]
    assert "train" in splits
    if n >= 3:
        assert {"val", "test"} <= set(splits)
    if n >= 12:
        assert splits.count("train") >= n // 2


# ----------------------------------------------------------------------------- generated data
def test_generated_frames_consistent(synth):
    """Car frame from range/azimuth and the mounting; vr_compensated from vr and
    the odometry row; sequence frame from the pose."""
    sensors = json.loads((synth / "data" / "sensors.json").read_text())
    mount = {v["id"]: (v["x"], v["y"], v["yaw"]) for v in sensors.values()}
    assert mount[1] == (3.663, -0.873, -1.484) and mount[3] == (3.86, 0.70, 0.436)
    d = synth / "data" / "sequence_1"
    with h5py.File(d / "radar_data.h5", "r") as f:
        rd, odo = f["radar_data"][...], f["odometry"][...]
    scenes = json.loads((d / "scenes.json").read_text())["scenes"]
    odo_idx = np.zeros(len(rd), np.int64)
    for v in scenes.values():
        a, b = v["radar_indices"]
        odo_idx[a:b] = v["odometry_index"]
        assert (rd["sensor_id"][a:b] == v["sensor_id"]).all()
    m = np.array([mount[s] for s in rd["sensor_id"]])
    phi = rd["azimuth_sc"].astype(np.float64) + m[:, 2]
    r = rd["range_sc"].astype(np.float64)
    np.testing.assert_allclose(rd["x_cc"], m[:, 0] + r * np.cos(phi), atol=1e-3)
    np.testing.assert_allclose(rd["y_cc"], m[:, 1] + r * np.sin(phi), atol=1e-3)
    assert (np.abs(rd["azimuth_sc"]) <= np.deg2rad(60) + 1e-3).all() and (r > 0).all() and (r <= 100.5).all()
    vx, w = odo["vx"][odo_idx], odo["yaw_rate"][odo_idx]
    vc = rd["vr"] + (vx - w * m[:, 1]) * np.cos(phi) + (w * m[:, 0]) * np.sin(phi)
    ok = np.isfinite(rd["vr_compensated"])
    assert ok.mean() > 0.95  # NaN only before the first odometry row
    np.testing.assert_allclose(rd["vr_compensated"][ok], vc[ok], atol=2e-3)
    # x_seq: the car-frame point moved by the odometry pose (up to the <= 5 ms between scan and row)
    px, py, yaw = odo["x_seq"][odo_idx], odo["y_seq"][odo_idx], odo["yaw_seq"][odo_idx]
    xs = px + np.cos(yaw) * rd["x_cc"] - np.sin(yaw) * rd["y_cc"]
    ys = py + np.sin(yaw) * rd["x_cc"] + np.cos(yaw) * rd["y_cc"]
    ok = np.isfinite(rd["x_seq"])
    assert np.abs(xs[ok] - rd["x_seq"][ok]).max() < 0.25 and np.abs(ys[ok] - rd["y_seq"][ok]).max() < 0.25
    assert (np.isnan(rd["x_seq"]) == np.isnan(rd["vr_compensated"])).all()


def test_reader_points_match_newest_scan_car_frame(synth, tmp_path):
    """For the newest scan of a cloud, the reader's points are its x_cc, y_cc."""
    ds = RadarScenes(synth, "val", cache_dir=_cache(tmp_path), progress=False)
    with h5py.File(synth / "data" / "sequence_6" / "radar_data.h5", "r") as f:
        rd = f["radar_data"][...]
    uu = rd["uuid"].astype(str)
    pos = {u: k for k, u in enumerate(uu)}
    for i in (0, len(ds) // 2, len(ds) - 1):
        it = ds[i]
        rows = np.array([pos[u] for u in it["uuids"]])
        newest = rd["timestamp"][rows] == it["timestamp"]
        assert newest.sum() > 0 and len(np.unique(rd["sensor_id"][rows])) == 4
        np.testing.assert_allclose(it["points"][newest, 0], rd["x_cc"][rows[newest]], atol=0.1)
        np.testing.assert_allclose(it["points"][newest, 1], rd["y_cc"][rows[newest]], atol=0.1)
        assert (rd["timestamp"][rows] <= it["timestamp"]).all()


def test_generated_statistics(synth):
    rd, scans = [], []
    for name in ("sequence_1", "sequence_6", "sequence_13"):
        d = synth / "data" / name
        with h5py.File(d / "radar_data.h5", "r") as f:
            rd.append(f["radar_data"][...])
        sc = json.loads((d / "scenes.json").read_text())["scenes"]
        t = np.array([int(k) for k in sc])
        s = np.array([v["sensor_id"] for v in sc.values()])
        n = np.array([v["radar_indices"][1] - v["radar_indices"][0] for v in sc.values()])
        scans.append((t, s, n))
        # each sensor fires about every 74 ms, the firing order is fixed
        for k in range(1, 5):
            dt = np.diff(t[s == k]) / 1000.0
            assert 72 < np.median(dt) < 76
        # fixed firing order: each sensor is (almost always: ~3 % of cycles miss one) followed by the
        # same next sensor, and the successors form one 4-cycle
        succ = {}
        for k in range(1, 5):
            nxt = np.bincount(s[1:][s[:-1] == k], minlength=5)
            succ[k] = int(nxt.argmax())
            assert nxt.max() >= 0.85 * nxt.sum()
        cyc, k = [], 1
        for _ in range(4):
            cyc.append(k)
            k = succ[k]
        assert sorted(cyc) == [1, 2, 3, 4] and k == 1
        assert np.median(np.diff(t)) / 1000 == pytest.approx(15, abs=1.5)
    rd = np.concatenate(rd)
    lab = rd["label_id"]
    static = (lab == 11).mean()
    assert 0.9 < static < 0.99
    assert len(np.unique(lab[lab != 11])) >= 4
    n = np.concatenate([x[2] for x in scans])
    assert 60 < n.mean() < 350
    v = np.abs(rd["vr_compensated"][(lab == 11) & np.isfinite(rd["vr_compensated"])])
    assert np.median(v) < 0.25 and (v > 2).mean() > 0  # static near zero, with ghost/clutter outliers
    vm = np.abs(rd["vr_compensated"][(lab == 0) & np.isfinite(rd["vr_compensated"])])
    if len(vm):
        assert np.median(vm) > 1.0
    # only objects have track ids
    assert (rd["track_id"][lab == 11] == b"").all() and (rd["track_id"][lab != 11] != b"").all()
    assert len(np.unique(rd["uuid"])) == len(rd)
    assert rd["rcs"].min() >= -30.6 - 1e-4


def test_generator_deterministic(tmp_path):
    a = synthetic.generate(tmp_path / "a", sequences=1, seed=5, duration=2.0, workers=1)
    b = synthetic.generate(tmp_path / "b", sequences=1, seed=5, duration=2.0, workers=1)
    c = synthetic.generate(tmp_path / "c", sequences=1, seed=6, duration=2.0, workers=1)
    read = lambda r: h5py.File(r / "data" / "sequence_1" / "radar_data.h5", "r")["radar_data"][...]  # noqa: E731
    ra, rb, rc = read(a), read(b), read(c)
    assert ra.tobytes() == rb.tobytes()
    scenes = lambda r: (r / "data" / "sequence_1" / "scenes.json").read_text()  # noqa: E731
    assert scenes(a) == scenes(b)
    assert len(ra) != len(rc) or ra.tobytes() != rc.tobytes()
    with pytest.raises(ValueError, match="sequences"):
        synthetic.generate(tmp_path / "d", sequences=0)


def test_synthetic_cli(tmp_path, capsys):
    synthetic.main(["--out", str(tmp_path / "o"), "--sequences", "1", "--duration", "2", "--workers", "1",
                    "--plot"])
    assert (tmp_path / "o" / "data" / "sequence_1" / "radar_data.h5").is_file()
    png = tmp_path / "o" / "synth_cloud.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "plot:" in capsys.readouterr().out


# ----------------------------------------------------------------------------- radar effects
def _one_sequence(root, effects, seed=3, duration=6.0):
    """radar_data rows and scan timestamps of a one-sequence set generated with ``effects``."""
    synthetic.generate(root, sequences=1, seed=seed, duration=duration, workers=1, effects=effects)
    d = root / "data" / "sequence_1"
    with h5py.File(d / "radar_data.h5", "r") as f:
        rd = f["radar_data"][...]
    return rd, list(json.loads((d / "scenes.json").read_text())["scenes"])


def _static_outliers(rd):
    """Static detections whose compensated Doppler is far from zero (ghosts, clutter)."""
    v = rd["vr_compensated"]
    return rd[(rd["label_id"] == 11) & np.isfinite(v) & (np.abs(v) > 1.5)]


def _object_doppler_spread(rd, raw_labels):
    """Mean spread of vr_compensated among the detections of one object in one scan."""
    m = np.isin(rd["label_id"], raw_labels) & np.isfinite(rd["vr_compensated"])
    key = np.char.add(rd["track_id"][m].astype("U36"), rd["timestamp"][m].astype("U20"))
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    v = rd["vr_compensated"][m].astype(np.float64)
    mean = np.bincount(inv, v) / cnt
    sq = np.bincount(inv, (v - mean[inv]) ** 2)
    many = cnt >= 3
    return float(np.sqrt(sq[many] / cnt[many]).mean())


def test_effects_switch_off_ghosts_and_clutter(tmp_path):
    """Ghosts and clutter are the static detections with a large Doppler: each adds them,
    and with both off there are none; the scan schedule stays the same."""
    E = synthetic.Effects
    both, t_both = _one_sequence(tmp_path / "both", E())
    ghosts, _ = _one_sequence(tmp_path / "ghosts", E.without(["clutter"]))
    clutter, _ = _one_sequence(tmp_path / "clutter", E.without(["ghosts"]))
    none, t_none = _one_sequence(tmp_path / "none", E.without(["ghosts", "clutter"]))
    assert t_both == t_none  # same scans: only the effect goes
    assert len(_static_outliers(none)) == 0
    g, c = _static_outliers(ghosts), _static_outliers(clutter)
    assert len(g) > 0 and len(c) > 0 and len(_static_outliers(both)) > 0
    # clutter is weak (RCS ~ -20 dBsm); ghosts carry a moving object's (reduced) RCS
    assert np.median(c["rcs"]) < -12 < np.median(g["rcs"])
    assert (g["track_id"] == b"").all() and (c["track_id"] == b"").all()


def test_effects_switch_micro_doppler(tmp_path):
    """Micro-Doppler spreads the Doppler of one object's detections: pedestrians by
    ~0.45 m/s, vehicles (wheels at 0-2x their speed) by more; off, pedestrians keep only the
    0.11 m/s noise and vehicles only the geometric spread (the line of sight differs across a
    nearby vehicle)."""
    on, _ = _one_sequence(tmp_path / "on", synthetic.Effects())
    off, _ = _one_sequence(tmp_path / "off", synthetic.Effects.without(["micro_doppler"]))
    peds = (7, 8)  # pedestrian, pedestrian group
    assert _object_doppler_spread(on, peds) > 0.25 > 0.15 > _object_doppler_spread(off, peds)
    vehicles = (0, 1, 2, 3)
    assert _object_doppler_spread(on, vehicles) > _object_doppler_spread(off, vehicles) + 0.2


def _measured(effects, az_deg, r, n=4000, seed=0):
    """Measure ``n`` static points at azimuth ``az_deg`` and range ``r`` of sensor 2 in one
    scan of a fixed sequence; return their measured azimuths (deg)."""
    seq = synthetic._Sequence(np.random.default_rng(seed), 1, "train", 3.0, "urban", effects)
    sid = 2
    mount = synthetic.DEFAULT_MOUNTINGS[sid]
    t = 1.0
    M = len(seq.objects)
    ctx = seq._scan_context(t, sid, mount, np.zeros((M, 2)), np.zeros(M), np.zeros((M, 2)), np.zeros(M, bool))
    ang = ctx.sh + np.deg2rad(az_deg)
    pts = ctx.sp + r * np.tile([np.cos(ang), np.sin(ang)], (n, 1))
    ctx.add_static(pts, np.zeros((n, 2)), np.zeros(n))
    return np.rad2deg(seq._measure(ctx)["azimuth_sc"])


def test_effects_switch_azimuth_noise():
    """Azimuth noise sigma 0.25 deg at boresight, 0.25 + 0.9 (55/60)**2 deg at 55 deg; off: 0.25 everywhere."""
    keep = synthetic.Effects.without(["missed"])
    edge = 0.25 + 0.9 * (55 / 60) ** 2
    assert np.std(_measured(keep, 0.0, 20.0)) == pytest.approx(0.25, rel=0.1)
    assert np.std(_measured(keep, 55.0, 20.0)) == pytest.approx(edge, rel=0.1)
    flat = synthetic.Effects.without(["missed", "azimuth_noise"])
    assert np.std(_measured(flat, 55.0, 20.0)) == pytest.approx(0.25, rel=0.1)


def test_effects_switch_missed_detections():
    """Missed detections drop 0.02 + 0.28 r / 100 m of the detections; off, none."""
    for r in (10.0, 90.0):
        kept = len(_measured(synthetic.Effects(), 0.0, r, n=5000)) / 5000
        assert kept == pytest.approx(1 - (0.02 + 0.28 * r / 100), abs=0.025)
        assert len(_measured(synthetic.Effects.without(["missed"]), 0.0, r, n=5000)) == 5000


def test_effects_arguments(tmp_path):
    assert synthetic.Effects.without([]) == synthetic.Effects()
    assert not synthetic.Effects.without(["ghosts"]).ghosts and synthetic.Effects.without(["ghosts"]).clutter
    with pytest.raises(ValueError, match="unknown effect"):
        synthetic.Effects.without(["echo"])
    with pytest.raises(TypeError, match="effects"):
        synthetic.generate(tmp_path / "x", sequences=1, effects={"ghosts": False})
    with pytest.raises(SystemExit):
        synthetic.main(["--out", str(tmp_path / "y"), "--no-effect", "echo"])
    synthetic.main(["--out", str(tmp_path / "z"), "--sequences", "1", "--duration", "2", "--workers", "1",
                    "--no-effect", "ghosts", "--no-effect", "clutter"])
    with h5py.File(tmp_path / "z" / "data" / "sequence_1" / "radar_data.h5", "r") as f:
        assert len(_static_outliers(f["radar_data"][...])) == 0


def _realism_module():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "synthetic_realism.py")
    spec = importlib.util.spec_from_file_location("synthetic_realism", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_realism_judge():
    judge = _realism_module().judge
    assert judge(11.0, 12) == ("12", "0.92", "yes") and judge(8.0, 12)[2] == "no"
    assert judge(-6.0, -7)[2] == "yes" and judge(-4.0, -7)[2] == "no"  # negative values (dBsm)
    assert judge(900.0, (350, 800))[2] == "yes" and judge(1100.0, (350, 800))[2] == "no"
    assert judge(float("nan"), 3)[2] == "no" and judge(1.0, None) == ("—", "—", "—")


def test_realism_report(tmp_path):
    """The report runs end to end on a tiny set and writes its table, JSON and figure."""
    rows = _realism_module().main(["--out", str(tmp_path / "r"), "--sequences", "2", "--duration", "3"])
    md = (tmp_path / "r" / "realism.md").read_text()
    assert "detections per scan, driving, mean" in md and "sensor period" in md
    period = [v for _, name, v, _ in rows if name.startswith("sensor period")]
    assert period == [pytest.approx(74, abs=1.5)]
    assert len(json.loads((tmp_path / "r" / "realism.json").read_text())) == len(rows)
    assert (tmp_path / "r" / "realism.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- workers / pickling
def test_pickle_and_dataloader_workers(synth, tmp_path):
    ds = RadarScenes(synth, "train", cache_dir=_cache(tmp_path), progress=False)
    first = ds[0]  # opens a handle in this process
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._handles == {}
    np.testing.assert_array_equal(clone[0]["points"], first["points"])
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate)
    batch = next(iter(loader))
    ref = collate([ds[i] for i in range(4)])
    assert torch.equal(batch["points"], ref["points"]) and torch.equal(batch["offset"], ref["offset"])
    ds.close()
    # at most max_open_files handles per process, reopened on demand
    al = RadarScenes(synth, "all", cache_dir=_cache(tmp_path), progress=False)
    al.max_open_files = 1
    ref = [al[i]["uuids"] for i in (0, len(al) - 1, 0)]
    assert len(al._handles) == 1
    np.testing.assert_array_equal(ref[0], ref[2])
    assert ref[0][0] != ref[1][0]


# ----------------------------------------------------------------------------- collate / normaliser
def _item(n, f=4, seed=0):
    rng = np.random.default_rng(seed)
    return {"points": rng.normal(size=(n, 2)).astype(np.float32),
            "features": rng.normal(size=(n, f)).astype(np.float32),
            "labels": rng.integers(0, 6, n), "uuids": np.array([f"u{k}" for k in range(n)]),
            "track_ids": np.array([""] * n), "sequence": f"sequence_{seed}", "timestamp": seed}


def test_collate_offsets_and_passthrough():
    items = [_item(3, seed=1), _item(0, seed=2), _item(5, seed=3)]
    b = collate(items)
    assert b["offset"].dtype == torch.int64 and b["offset"].tolist() == [3, 3, 8]
    assert b["points"].shape == (8, 2) and b["points"].dtype == torch.float32
    assert b["features"].shape == (8, 4) and b["labels"].dtype == torch.int64
    assert torch.equal(b["points"][3:], torch.from_numpy(items[2]["points"]))
    assert b["sequence"] == ["sequence_1", "sequence_2", "sequence_3"] and b["timestamp"] == [1, 2, 3]
    assert len(b["uuids"]) == 3 and b["uuids"][2].tolist() == items[2]["uuids"].tolist()
    assert len(b["track_ids"]) == 3


def test_collate_errors():
    with pytest.raises(ValueError, match="empty"):
        collate([])
    with pytest.raises(ValueError, match="feature widths"):
        collate([_item(3, 4), _item(3, 3)])
    bad = _item(3)
    bad["labels"] = bad["labels"][:2]
    with pytest.raises(ValueError, match=r"items\[0\]"):
        collate([bad])
    floats = _item(3)
    floats["labels"] = np.array([0.0, 1.7, np.nan])  # a cast would give 1 and the lowest int64
    with pytest.raises(TypeError, match=r"items\[1\]\['labels'\] must hold integer class ids"):
        collate([_item(3), floats])
    three_d = _item(3)
    three_d["points"] = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match=r"collate: items have different point dimensions \[2, 3\]"):
        collate([_item(3), three_d])
    flat = _item(3)
    flat["features"] = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match=r"collate: items\[0\]\['features'\] must be \(n, F\), got shape \(3,\)"):
        collate([flat])
    # finite float64 values that float32 would make inf are refused; inf and NaN themselves pass
    huge = _item(3)
    huge["features"] = huge["features"].astype(np.float64)
    huge["features"][2, 1] = 1e300
    with pytest.raises(ValueError, match=r"items\[0\]\['features'\] holds finite values beyond float32's "
                                         r"range \(first in row 2: 1e\+300\)"):
        collate([huge])
    huge["features"][2, 1] = np.inf
    assert torch.isinf(collate([huge])["features"][2, 1])


def test_feature_normalizer(synth, tmp_path):
    ds = RadarScenes(synth, "train", cache_dir=_cache(tmp_path), progress=False)
    norm = FeatureNormalizer().fit(ds)
    f = torch.cat([torch.from_numpy(ds[i]["features"]) for i in range(len(ds))])
    z = norm(f)
    assert z.shape == f.shape
    torch.testing.assert_close(z.double().mean(0), torch.zeros(4, dtype=torch.float64), atol=1e-3, rtol=0)
    torch.testing.assert_close(z.double().std(0), torch.ones(4, dtype=torch.float64), atol=1e-2, rtol=0)
    path = tmp_path / "ckpt.pt"
    torch.save({"normalizer": norm.state_dict()}, path)
    back = FeatureNormalizer.from_state_dict(torch.load(path, weights_only=True)["normalizer"])
    torch.testing.assert_close(back(f), z)
    assert back.names == FEATURE_NAMES
    sub = FeatureNormalizer().fit(ds, max_items=5)
    assert torch.allclose(sub.mean, norm.mean, atol=5.0) and not torch.equal(sub.mean, norm.mean)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        norm(torch.zeros(3, 2))
    with pytest.raises(RuntimeError, match="not fitted"):
        FeatureNormalizer()(f)


def test_feature_normalizer_far_from_zero_bad_values_and_bad_state():
    rng = np.random.default_rng(4)
    far = [1e9 + rng.normal(0, 0.5, (200, 2)) for _ in range(3)]
    norm = FeatureNormalizer().fit([{"features": f} for f in far])
    np.testing.assert_allclose(norm.std.numpy(), np.concatenate(far).std(0), rtol=1e-6)  # not 1.0
    bad = [rng.normal(size=(5, 2)), rng.normal(size=(4, 2))]
    bad[1][2, 0] = np.nan
    with pytest.raises(ValueError, match="item 1 has NaN or inf features"):
        FeatureNormalizer().fit([{"features": f} for f in bad])
    for mean, std, match in (([0, 0], [1, 0], "std must be finite and > 0"), ([0, 0], [1, -1], "std must"),
                             ([0, np.nan], [1, 1], "mean must be finite"), ([0, 0], [np.inf, 1], "std must")):
        with pytest.raises(ValueError, match=match):
            FeatureNormalizer.from_state_dict({"mean": mean, "std": std})


@pytest.mark.parametrize("n", [0, 1, 2, 7, 100])
@pytest.mark.parametrize("m", [None, 0, 1, 2, 5, 99, 100, 1000])
def test_spread_indices(n, m):
    ids = spread_indices(n, m)
    assert ids.dtype == np.int64 and len(ids) == (n if m is None else min(n, m))
    assert len(np.unique(ids)) == len(ids) and (np.diff(ids) > 0).all() and ((ids >= 0) & (ids < n)).all()
    if len(ids) >= 2:
        assert ids[0] == 0 and ids[-1] == n - 1
        gaps = np.diff(ids)
        assert gaps.max() - gaps.min() <= 1  # evenly spread
    if n and m:  # the idiom it replaces
        assert ids.tolist() == np.unique(np.linspace(0, n - 1, m).round().astype(np.int64)).tolist()


def test_spread_indices_negative():
    with pytest.raises(ValueError, match="m must be >= 0"):
        spread_indices(5, -1)


# ----------------------------------------------------------------------------- augmentation
@pytest.fixture(scope="module")
def moving_item(synth):
    ds = RadarScenes(synth, "all", progress=False, cache_dir=synth / "cache")
    def n_moving(i):
        lab = ds.load(i)["labels"]
        return ((lab != STATIC) & (lab >= 0)).sum()

    best = max(range(0, len(ds), 3), key=n_moving)
    return ds, ds.load(best)


@pytest.mark.parametrize("features", [FEATURE_NAMES, ("v", "y", "rcs", "x"), ("x", "v")])
def test_rotation_keeps_ranges_and_doppler(moving_item, features):
    ds, base = moving_item
    cols = [FEATURE_NAMES.index(f) for f in features]
    item = dict(base, features=base["features"][:, cols])
    out = transforms.RandomRotation(np.pi, features=features, seed=3)(item)
    p, q = item["points"].astype(np.float64), out["points"].astype(np.float64)
    np.testing.assert_allclose(np.hypot(*q.T), np.hypot(*p.T), rtol=1e-5, atol=1e-4)
    ang = np.angle((q[:, 0] + 1j * q[:, 1]) / (p[:, 0] + 1j * p[:, 1]))
    far = np.hypot(*p.T) > 1
    assert np.ptp(np.unwrap(ang[far])) < 1e-4 and abs(ang[far][0]) > 1e-3  # one common, non-zero angle
    f = dict(zip(features, out["features"].T))
    np.testing.assert_allclose(f["x"], out["points"][:, 0], atol=1e-5)
    if "y" in f:
        np.testing.assert_allclose(f["y"], out["points"][:, 1], atol=1e-5)
    src = dict(zip(features, item["features"].T))
    for k in ("v", "rcs"):
        if k in f:
            np.testing.assert_array_equal(f[k], src[k])  # Doppler / RCS unchanged
    np.testing.assert_array_equal(out["labels"], item["labels"])
    assert np.shares_memory(out["points"], item["points"]) is False


def test_scale_and_jitter(moving_item):
    _, item = moving_item
    out = transforms.RandomScale(0.9, 1.1, seed=1)(item)
    ratio = out["points"] / np.where(item["points"] == 0, 1, item["points"])
    s = np.median(ratio)
    assert 0.9 <= s <= 1.1 and s != 1.0
    np.testing.assert_allclose(out["points"], item["points"] * s, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["features"][:, :2], out["points"])
    np.testing.assert_array_equal(out["features"][:, 2:], item["features"][:, 2:])
    j = transforms.RandomJitter(0.05, 0.08, seed=2)(item)
    d = j["points"] - item["points"]
    assert np.abs(d).max() <= 0.08 + 1e-5 and np.abs(d).mean() > 0.01
    np.testing.assert_allclose(j["features"][:, :2], j["points"])
    np.testing.assert_array_equal(j["features"][:, 2:], item["features"][:, 2:])
    with pytest.raises(ValueError, match="low"):
        transforms.RandomScale(1.2, 1.1)
    # NaN or inf would silently make every point NaN (or overflow later)
    for bad in (dict(sigma=np.nan), dict(sigma=np.inf), dict(clip=np.nan)):
        with pytest.raises(ValueError, match="RandomJitter: sigma and clip must be finite"):
            transforms.RandomJitter(**bad)
    with pytest.raises(ValueError, match="RandomRotation: max_angle must be finite"):
        transforms.RandomRotation(np.inf)
    with pytest.raises(ValueError, match="RandomJitter"):
        transforms.train_transform(jitter=np.nan)
    for bad in (np.nan, -0.1, 1.5):  # NaN turned instance pasting off without a word
        with pytest.raises(ValueError, match=r"train_transform: instance_prob must be in \[0, 1\]"):
            transforms.train_transform(None, instance_prob=bad)


def test_instance_augmentation(moving_item):
    ds, item = moving_item
    bank = transforms.InstanceBank.from_dataset(ds, max_items=60)
    assert len(bank) > 0 and set(bank.class_of.tolist()) <= {0, 1, 2, 3, 4}
    for inst in bank.instances:
        assert (inst["labels"] == inst["label"]).all() and len(np.unique(inst["track_ids"])) == 1
    aug = transforms.InstanceAugmentation(bank, prob=1.0, max_instances=3, seed=4)
    grew = 0
    for trial in range(5):
        out = aug(item)
        n = len(out["points"])
        assert all(len(out[k]) == n for k in ("features", "labels", "uuids", "track_ids"))
        mov_in = (item["labels"] != STATIC).sum()
        mov_out = (out["labels"] != STATIC).sum()
        assert mov_out >= mov_in
        grew += mov_out > mov_in
        # every original moving point is still there, unchanged
        orig = {u for u, l in zip(item["uuids"], item["labels"]) if l != STATIC}
        assert orig <= set(out["uuids"].tolist())
        # pasted points: from the bank, at their own range, with their own v and rcs
        pasted = np.arange(n) >= n - (mov_out - mov_in) if mov_out > mov_in else np.zeros(n, bool)
        for k in np.flatnonzero(pasted):
            src = next(i for i in bank.instances if out["uuids"][k] in set(i["uuids"].tolist()))
            j = src["uuids"].tolist().index(out["uuids"][k])
            assert out["labels"][k] == src["labels"][j]
            np.testing.assert_allclose(np.hypot(*out["points"][k]), np.hypot(*src["points"][j]), rtol=1e-4)
            np.testing.assert_allclose(out["features"][k, 2:], src["features"][j, 2:])
            np.testing.assert_allclose(out["features"][k, :2], out["points"][k])
        if pasted.any():  # never on top of the ego car
            q = out["points"][pasted]
            assert not ((q[:, 0] > -1.1) & (q[:, 0] < 4.0) & (np.abs(q[:, 1]) < 1.0)).any()
    assert grew >= 3
    assert transforms.InstanceAugmentation(bank, prob=0.0)(item) is item


def test_train_transform(moving_item):
    ds, item = moving_item
    before = {k: np.array(v, copy=True) for k, v in item.items() if isinstance(v, np.ndarray)}
    t = transforms.train_transform(ds, seed=0, bank_items=30)
    assert any(isinstance(x, transforms.InstanceAugmentation) for x in t.transforms)
    a, b = t(item), transforms.train_transform(ds, seed=0, bank_items=30)(item)
    np.testing.assert_array_equal(a["points"], b["points"])  # deterministic per seed
    assert a["points"].dtype == np.float32 and a["features"].shape[1] == 4
    for k, v in before.items():
        np.testing.assert_array_equal(item[k], v)  # input untouched
    plain = transforms.train_transform(None, scale=None, rotation=0, jitter=0)
    assert plain.transforms == [] and plain(item) is item
    ds2 = RadarScenes(ds.root, "train", transform=transforms.train_transform(seed=1), progress=False,
                      cache_dir=ds.root / "cache")
    assert not np.array_equal(ds2[0]["points"], ds2.load(0)["points"])


# ----------------------------------------------------------------------------- plot
def test_plot_cloud(tmp_path, moving_item):
    _, item = moving_item
    p = plot_cloud(item["points"], item["labels"], tmp_path / "a.png", title="t")
    assert p.read_bytes()[:4] == b"\x89PNG"
    q = plot_cloud(item["points"], item["labels"], tmp_path / "b.png", pred=np.full(len(item["labels"]), STATIC),
                   title="two panels")
    assert q.stat().st_size > p.stat().st_size * 1.2  # two panels
    import matplotlib.pyplot as plt

    for png in (p, q):  # nothing is cut off: the outer frame is background, the axis label is inside it
        img = plt.imread(png)[..., :3]
        assert (img[:3] == 1).all() and (img[-3:] == 1).all() and (img[:, :3] == 1).all() and (img[:, -3:] == 1).all()
        rows = np.flatnonzero((img < 0.5).any(axis=(1, 2)))
        assert img.shape[0] - rows.max() > 5  # the x-axis label's text ends above the bottom margin
    assert not list(tmp_path.glob(".*.tmp*"))  # written atomically
    with pytest.raises(ValueError, match="labels"):
        plot_cloud(item["points"], item["labels"][:-1], tmp_path / "c.png")


def test_sequences_argument_takes_one_name_and_refuses_unknown_ones(handbuilt, tmp_path):
    root, gt = handbuilt
    all_of_it = RadarScenes(root, "train", cache_dir=_cache(tmp_path), progress=False)
    one = RadarScenes(root, "train", sequences=gt["name"], cache_dir=_cache(tmp_path), progress=False)
    assert one.sequence_names == [gt["name"]] and len(one) == len(all_of_it) > 0  # not read letter by letter
    with pytest.raises(ValueError, match=r"sequences: \['seq_x'\] are not in .*sequences.json"):
        RadarScenes(root, "train", sequences=[gt["name"], "seq_x"], cache_dir=_cache(tmp_path), progress=False)
