"""Reader for RadarScenes (real or synthetic): one item = one GRT input cloud.

Layout read (see ``docs/data.md``)::

    <root>/data/sequences.json
    <root>/data/sensors.json                      (optional for reading)
    <root>/data/sequence_<N>/radar_data.h5       (datasets radar_data, odometry)
    <root>/data/sequence_<N>/scenes.json

Cloud-building rule (exactly as the issue specifies): the scans of a sequence
are taken in time order into a group; a scan from a sensor the group already
holds replaces the older scan of that sensor; the moment the group holds one
scan of each of the four sensors it is emitted as a cloud and a new, empty
group starts.  Clouds are therefore disjoint and every detection is in at most
one cloud.  All points of a cloud are moved into the car frame of its newest
scan: ``(x_seq, y_seq)`` minus the position of that scan's odometry row
(``scenes.json`` ``odometry_index``), rotated by ``-yaw_seq``.  Clouds with a
NaN in a used field (``x_seq``/``y_seq`` and the pose always, ``vr_compensated``
if ``"v"`` is a requested feature, ``rcs`` if ``"rcs"`` is) are skipped, and
the number skipped is reported with one :class:`DataWarning`.  "NaN" here means
any value that is not finite or lies beyond :data:`PLAUSIBLE_LIMITS` (``|x_seq|,
|y_seq| <= 1e6`` m, ``|vr_compensated| <= 1e3`` m/s, ``|rcs| <= 1e3`` dBsm, pose
``|x|, |y| <= 1e6`` m, ``|yaw| <= 1e4`` rad): such a value is a corrupt file,
not a measurement, and would overflow float32 squared distances downstream.
A ``label_id`` outside ``0..11`` raises :class:`RadarScenesError` naming the
sequence and the file.

Scaling to the real data set (158 sequences, ~800k scans): the index of the
clouds of each sequence (row ranges of its four scans, pose, NaN flags) is
built once from ``scenes.json`` and a few columns of ``radar_data`` and cached
in an ``.npz`` file per sequence, in ``cache_dir`` or by default in
:func:`default_cache_dir` (``$XDG_CACHE_HOME/grt/index/<hash of the data
folder>``, ``~/.cache/grt/...`` without ``XDG_CACHE_HOME``) -- never inside
the data set.  A cache entry is used only while both files have the same
size, mtime, ctime and inode and the same digest of their first and last 64
KiB: an in-place rewrite changes the ctime (which no program can set back),
a replaced file has a new inode, and the digest covers file systems whose
time stamps are coarse.  HDF5 files are opened lazily, once per process (so
each DataLoader worker opens its own handles; the dataset pickles without
them), and an item reads only the contiguous span of rows of its four scans.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch.utils.data

from .._io import atomic_path
from .labels import FEATURE_NAMES, SPLITS, VAL_SEQUENCES, map_labels

__all__ = ["RadarScenes", "RadarScenesError", "DataWarning", "PLAUSIBLE_LIMITS", "build_clouds", "split_of",
           "find_data_dir", "default_cache_dir"]

SENSOR_IDS = (1, 2, 3, 4)
RADAR_FIELDS = ("timestamp", "sensor_id", "x_seq", "y_seq", "vr_compensated", "rcs",
                "label_id", "uuid", "track_id")
ODOMETRY_FIELDS = ("timestamp", "x_seq", "y_seq", "yaw_seq")
_INDEX_VERSION = 4
# bits of the per-cloud mask of unusable values, and the fields behind each
_NAN_XY, _NAN_V, _NAN_RCS = 1, 2, 4
_MASK_FIELDS = {_NAN_XY: "x_seq/y_seq/pose", _NAN_V: "vr_compensated", _NAN_RCS: "rcs"}
#: Largest plausible magnitude per field (radar_data and odometry); beyond it, or
#: not finite, a value makes its cloud unusable (see the module docstring).
PLAUSIBLE_LIMITS = {"x_seq": 1e6, "y_seq": 1e6, "vr_compensated": 1e3, "rcs": 1e3, "yaw_seq": 1e4}
# bytes at the head and the tail of a file that its cache key digests
_KEY_BYTES = 1 << 16


class RadarScenesError(RuntimeError):
    """A RadarScenes file is truncated, malformed or inconsistent.

    The message names the sequence and the file."""


class DataWarning(UserWarning):
    """Something in the data was skipped or could not be cached; printed as one line
    (``DataWarning: <message>``, no source line) once :mod:`grt.data` is imported."""


def install_warning_format() -> None:
    """Make :func:`warnings.formatwarning` print a :class:`DataWarning` as one line.

    Other categories keep the format they had; installing twice changes nothing.
    """
    base = warnings.formatwarning
    if getattr(base, "_grt_data_warning", False):
        return

    def formatwarning(message, category, filename, lineno, line=None):
        if issubclass(category, DataWarning):
            return f"{category.__name__}: {message}\n"
        return base(message, category, filename, lineno, line)

    formatwarning._grt_data_warning = True
    warnings.formatwarning = formatwarning


def find_data_dir(root: str | os.PathLike) -> Path:
    """Return the folder holding ``sequences.json``: ``root`` itself or ``root/data``."""
    root = Path(root)
    for cand in (root, root / "data"):
        if (cand / "sequences.json").is_file():
            return cand
    raise FileNotFoundError(
        f"root={str(root)!r}: no sequences.json in it or in its data/ folder "
        "(expected the RadarScenes top folder or its data/ folder)")


def sequence_number(name: str) -> int:
    """``"sequence_42" -> 42``; ``ValueError`` for other names."""
    head, _, num = name.rpartition("_")
    if head != "sequence" or not num.isdigit():
        raise ValueError(f"sequence name {name!r} is not of the form 'sequence_<N>'")
    return int(num)


def split_of(name: str, category: str) -> str:
    """The paper's split of a sequence: ``"train"``, ``"val"`` or ``"test"``.

    ``train`` category -> ``"train"``; ``validation`` category -> ``"val"`` for
    sequences 6, 42, 58, 85, 99, 122 and ``"test"`` for the others.
    """
    number = sequence_number(name)
    if category == "train":
        return "train"
    if category == "validation":
        return "val" if number in VAL_SEQUENCES else "test"
    raise ValueError(f"{name}: category {category!r} is neither 'train' nor 'validation'")


def build_clouds(sensor_ids: Sequence[int], sensors: Sequence[int] = SENSOR_IDS) -> np.ndarray:
    """Group scans (given in time order by their sensor ids) into clouds.

    Returns ``(n_clouds, len(sensors))`` int64: ``out[c, k]`` is the index (into
    ``sensor_ids``) of the scan of sensor ``sensors[k]`` in cloud ``c``.  A scan of
    a sensor already in the open group replaces the older one; a full group is
    emitted and a new one opened.  Scans of unknown sensors raise ``ValueError``.
    """
    slot = {int(s): k for k, s in enumerate(sensors)}
    n = len(slot)
    cur = [-1] * n
    have = 0
    out = []
    for j, sid in enumerate(sensor_ids):
        k = slot.get(int(sid))
        if k is None:
            raise ValueError(f"scan {j}: sensor_id {sid} not in {tuple(sensors)}")
        if cur[k] < 0:
            have += 1
        cur[k] = j
        if have == n:
            out.append(cur)
            cur = [-1] * n
            have = 0
    return np.asarray(out, dtype=np.int64).reshape(-1, n)


def _file_key(path: Path) -> list:
    """Cache key of one file: size, mtime, ctime, inode and a digest of its head and tail."""
    st = path.stat()
    with open(path, "rb") as f:
        head = f.read(_KEY_BYTES)
        f.seek(max(st.st_size - _KEY_BYTES, 0))
        tail = f.read(_KEY_BYTES)
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, hashlib.sha1(head + tail).hexdigest()]


def _implausible(a: np.ndarray, field: str) -> np.ndarray:
    """``True`` where ``a`` is not finite or beyond ``PLAUSIBLE_LIMITS[field]``."""
    return ~(np.abs(a.astype(np.float64)) <= PLAUSIBLE_LIMITS[field])


def _as_str(a: np.ndarray) -> np.ndarray:
    """Fixed-length bytes / variable-length strings -> numpy unicode array."""
    if a.dtype.kind == "S":
        return a.astype(str)
    if a.dtype.kind == "U":
        return a
    return np.array([x.decode() if isinstance(x, bytes) else str(x) for x in a], dtype=str)


def _read_fields(ds, fields: Iterable[str], name: str, path: Path) -> dict:
    """Read whole columns of a compound dataset by name (only those fields)."""
    have = ds.dtype.names or ()
    missing = [f for f in fields if f not in have]
    if missing:
        raise RadarScenesError(f"{name}: {path} dataset {ds.name!r} lacks fields {missing} "
                               f"(has {list(have)})")
    return {f: ds.fields(f)[...] for f in fields}


def _index_sequence(seq_dir: Path, name: str) -> dict:
    """Build the cloud index of one sequence (see module docstring)."""
    import h5py

    scenes_path = seq_dir / "scenes.json"
    h5_path = seq_dir / "radar_data.h5"
    for p in (scenes_path, h5_path):
        if not p.is_file():
            raise FileNotFoundError(f"{name}: missing file {p}")
    try:
        with open(scenes_path) as f:
            scenes = json.load(f)["scenes"]
        ts_keys = sorted(scenes, key=int)
        scan_ts = np.array([int(t) for t in ts_keys], dtype=np.int64)
        scan_sensor = np.array([_whole(scenes[t]["sensor_id"], "sensor_id", t) for t in ts_keys], dtype=np.int64)
        scan_rows = np.array([[_whole(i, "radar_indices", t) for i in scenes[t]["radar_indices"]]
                              for t in ts_keys], dtype=np.int64).reshape(-1, 2)
        scan_odo = np.array([_whole(scenes[t]["odometry_index"], "odometry_index", t) for t in ts_keys],
                            dtype=np.int64)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RadarScenesError(f"{name}: malformed {scenes_path}: {type(e).__name__}: {e}") from e

    try:
        with h5py.File(h5_path, "r") as f:
            for dname in ("radar_data", "odometry"):
                if dname not in f:
                    raise RadarScenesError(f"{name}: {h5_path} has no dataset {dname!r}")
            rd = f["radar_data"]
            n_rows = rd.shape[0]
            cols = _read_fields(rd, ("timestamp", "sensor_id", "x_seq", "y_seq", "vr_compensated", "rcs",
                                     "label_id"), name, h5_path)
            odo = _read_fields(f["odometry"], ODOMETRY_FIELDS, name, h5_path)
            # the item reader needs these too: check now, not in a worker
            missing = [x for x in RADAR_FIELDS if x not in (rd.dtype.names or ())]
            if missing:
                raise RadarScenesError(f"{name}: {h5_path} radar_data lacks fields {missing}")
    except RadarScenesError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise RadarScenesError(f"{name}: cannot read {h5_path} (truncated or malformed?): "
                               f"{type(e).__name__}: {e}") from e

    # consistency of scenes.json with radar_data
    bad = (scan_rows[:, 0] < 0) | (scan_rows[:, 1] < scan_rows[:, 0]) | (scan_rows[:, 1] > n_rows)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise RadarScenesError(f"{name}: {scenes_path} scan {ts_keys[j]} radar_indices "
                               f"{scan_rows[j].tolist()} outside radar_data's {n_rows} rows of {h5_path}")
    n_odo = len(odo["timestamp"])
    if ((scan_odo < 0) | (scan_odo >= n_odo)).any():
        raise RadarScenesError(f"{name}: {scenes_path} odometry_index outside the {n_odo} rows "
                               f"of {h5_path} odometry")
    row_ts = cols["timestamp"].astype(np.int64)
    row_sensor = cols["sensor_id"].astype(np.int64)
    scan_of_row = np.full(n_rows, -1, dtype=np.int64)
    lens = scan_rows[:, 1] - scan_rows[:, 0]
    if lens.sum():
        rows = np.concatenate([np.arange(a, b) for a, b in scan_rows if b > a])
        scan_of_row[rows] = np.repeat(np.arange(len(scan_rows)), lens)
        covered = scan_of_row >= 0
        if np.count_nonzero(covered) != lens.sum():  # a row in two scans: name the first pair
            order = np.argsort(scan_rows[:, 0], kind="stable")
            order = order[lens[order] > 0]
            j = int(np.flatnonzero(scan_rows[order[1:], 0] < scan_rows[order[:-1], 1])[0])
            a, b = order[j], order[j + 1]
            raise RadarScenesError(f"{name}: {scenes_path} scans {ts_keys[a]} and {ts_keys[b]} share rows "
                                   f"of radar_data (radar_indices {scan_rows[a].tolist()} and "
                                   f"{scan_rows[b].tolist()})")
        if (row_ts[covered] != scan_ts[scan_of_row[covered]]).any() or \
                (row_sensor[covered] != scan_sensor[scan_of_row[covered]]).any():
            raise RadarScenesError(f"{name}: rows of {h5_path} disagree with the timestamp/sensor_id "
                                   f"of their scan in {scenes_path}")
    unknown = sorted(set(np.unique(scan_sensor).tolist()) - set(SENSOR_IDS))
    if unknown:
        raise RadarScenesError(f"{name}: {scenes_path} has scans of unknown sensors {unknown}")
    try:
        map_labels(cols["label_id"])
    except (TypeError, ValueError) as e:
        raise RadarScenesError(f"{name}: {h5_path} radar_data: {e}") from None

    # rows that no scan covers are never read: counted, and reported by the loader
    uncovered = int(n_rows - lens.sum())

    # per-scan counts of unusable values through cumulative sums over rows
    def scan_is_bad(*fields):
        flag = np.zeros(n_rows, dtype=bool)
        for field in fields:
            flag |= _implausible(cols[field], field)
        cs = np.concatenate([[0], np.cumsum(flag)])
        return (cs[scan_rows[:, 1]] - cs[scan_rows[:, 0]]) > 0

    nan_xy = scan_is_bad("x_seq", "y_seq")
    nan_v = scan_is_bad("vr_compensated")
    nan_rcs = scan_is_bad("rcs")

    clouds = build_clouds(scan_sensor)  # (n, 4) scan indices
    newest = clouds.max(axis=1) if len(clouds) else np.zeros(0, np.int64)
    pose_fields = ("x_seq", "y_seq", "yaw_seq")
    pose = np.stack([odo[k].astype(np.float64)[scan_odo[newest]] for k in pose_fields], axis=1).reshape(-1, 3)
    bad_pose = np.stack([_implausible(pose[:, j], k) for j, k in enumerate(pose_fields)], axis=1).any(axis=1)
    mask = np.zeros(len(clouds), dtype=np.uint8)
    mask[nan_xy[clouds].any(axis=1) | bad_pose] |= _NAN_XY
    mask[nan_v[clouds].any(axis=1)] |= _NAN_V
    mask[nan_rcs[clouds].any(axis=1)] |= _NAN_RCS
    # keep the scans of a cloud in time order (oldest first)
    order = np.argsort(clouds, axis=1)
    clouds = np.take_along_axis(clouds, order, axis=1)
    return {
        "rows": scan_rows[clouds].reshape(-1, clouds.shape[1], 2),  # (n, 4, [start, end))
        "timestamp": scan_ts[newest],
        "pose": pose,
        "nan_mask": mask,
        "n_scans": np.int64(len(scan_ts)),
        "uncovered_rows": np.int64(uncovered),
    }


def is_whole_number(value) -> bool:
    """Whether ``value`` is an int or a float of a whole value (Python's or numpy's; ``3.0`` is,
    ``3.7``, NaN, ``True`` and text are not): what a cast to int would keep unchanged."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, np.integer)):
        return True
    return isinstance(value, (float, np.floating)) and float(value).is_integer()


def _whole(value, field: str, scan: str) -> int:
    """A whole number of a scan's entry in ``scenes.json`` (:func:`is_whole_number`; else
    ``ValueError``: a cast would silently pick another row)."""
    if not is_whole_number(value):
        raise ValueError(f"scan {scan}: {field} must hold whole numbers, got {value!r}")
    return int(value)


def default_cache_dir(data_dir: str | os.PathLike) -> Path:
    """Where the index of the data set in ``data_dir`` is cached unless ``cache_dir`` says otherwise:
    ``$XDG_CACHE_HOME/grt/index/<16 hex digits of the resolved data_dir>`` (``~/.cache`` without
    ``XDG_CACHE_HOME``), outside the data set."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "grt" / "index" / hashlib.sha1(str(Path(data_dir).resolve()).encode()).hexdigest()[:16]


class IndexCache:
    """The per-sequence cloud indices of one data set, cached as ``.npz`` files in ``root``.

    ``root=None`` caches nothing.  The first failed write warns once and turns the
    cache off for the rest of this load (a read-only or full disk is not an error).
    """

    def __init__(self, root: Path | None):
        self.root = root

    def get(self, seq_dir: Path, name: str) -> dict:
        """The cloud index of one sequence, from the cache when its key matches."""
        h5_path, scenes_path = seq_dir / "radar_data.h5", seq_dir / "scenes.json"
        for p in (scenes_path, h5_path):
            if not p.is_file():
                raise FileNotFoundError(f"{name}: missing file {p}")
        key = json.dumps([_INDEX_VERSION, _file_key(h5_path), _file_key(scenes_path)])
        cache = None if self.root is None else self.root / f"{name}.index.npz"
        if cache is not None and cache.is_file():
            try:
                with np.load(cache, allow_pickle=False) as z:
                    if str(z["key"]) == key:
                        return {k: z[k] for k in z.files if k != "key"}
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
                pass  # unreadable (empty, truncated, half-written, bad CRC): rebuild
        idx = _index_sequence(seq_dir, name)
        if cache is not None:
            self._save(cache, key, idx)
        return idx

    def _save(self, cache: Path, key: str, idx: dict) -> None:
        try:
            with atomic_path(cache) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, key=np.array(key), **idx)
        except OSError as e:
            warnings.warn(f"RadarScenes: index cache off, cannot write {cache}: {e}", DataWarning)
            self.root = None


class RadarScenes(torch.utils.data.Dataset):
    """RadarScenes clouds as a map-style dataset.

    Args:
        root: the data set's top folder (holding ``data/``) or ``data/`` itself.
        split: ``"train"`` (category train), ``"val"`` (validation sequences 6,
            42, 58, 85, 99, 122), ``"test"`` (the other validation sequences)
            or ``"all"``.
        features: names from :data:`FEATURE_NAMES` (any subset, any order) giving
            the columns of ``item["features"]``; ``"v"`` is ``vr_compensated``.
        transform: optional callable ``item -> item`` applied in ``__getitem__``.
        cache_dir: where the per-sequence cloud index is cached (default:
            :func:`default_cache_dir`, outside the data set; see the module doc).
        sequences: optional iterable of sequence names (``"sequence_3"``) or
            numbers (or one of them) to restrict to, intersected with the split;
            a name that is not in ``sequences.json`` raises ``ValueError``.
        progress: show a tqdm bar while indexing (default: only on a terminal).

    Item (``__getitem__``), for a cloud of ``n`` points, oldest scan first:
        ``points`` (n, 2) float32, x/y in metres, car frame of the newest scan;
        ``features`` (n, F) float32, columns as ``features``;
        ``labels`` (n,) int64, class index into ``CLASS_NAMES`` or ``IGNORE_INDEX``;
        ``uuids`` (n,) str, detection uuids; ``track_ids`` (n,) str (``""`` = no
        object); ``sequence`` str; ``timestamp`` int (newest scan, microseconds).

    Attributes: ``sequence_names``, ``num_skipped`` (clouds dropped for a NaN,
    infinite or implausible value in a used field), ``skipped_by_field``
    (``{"x_seq/y_seq/pose" | "vr_compensated" | "rcs": clouds}``, a cloud may
    count under several), ``uncovered_rows`` (``{sequence: rows}`` of ``radar_data`` that no scan
    of ``scenes.json`` lists: never read, and warned about), ``cloud_sequence`` /
    ``cloud_timestamp`` (per item).
    """

    def __init__(self, root, split: str = "train", features: Sequence[str] = FEATURE_NAMES,
                 transform: Callable | None = None, cache_dir=None, *,
                 sequences: Iterable | None = None, progress: bool | None = None):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if isinstance(features, str):
            features = (features,)
        features = tuple(features)
        bad = [f for f in features if f not in FEATURE_NAMES]
        if bad or not features or len(set(features)) != len(features):
            raise ValueError(f"features must be distinct names from {FEATURE_NAMES}, got {features!r}")
        self.root = Path(root)
        self.data_dir = find_data_dir(root)
        self.split = split
        self.features = features
        self.transform = transform

        seq_json = self.data_dir / "sequences.json"
        try:
            with open(seq_json) as f:
                meta = json.load(f)["sequences"]
            cats = {name: m["category"] for name, m in meta.items()}
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise RadarScenesError(f"malformed {seq_json}: {type(e).__name__}: {e}") from e
        names = [n for n in cats if split == "all" or split_of(n, cats[n]) == split]
        if sequences is not None:
            if isinstance(sequences, (str, int)):  # one name or number, not its characters or digits
                sequences = [sequences]
            want = {s if isinstance(s, str) else f"sequence_{int(s)}" for s in sequences}
            unknown = sorted(want - set(cats))
            if unknown:  # a misspelt name would otherwise just select nothing
                raise ValueError(f"sequences: {unknown} are not in {seq_json}")
            names = [n for n in names if n in want]
        self.sequence_names = sorted(names, key=sequence_number)
        self.categories = {n: cats[n] for n in self.sequence_names}

        cache = IndexCache(Path(cache_dir) if cache_dir is not None else default_cache_dir(self.data_dir))
        from tqdm.auto import tqdm

        need = _NAN_XY | (_NAN_V if "v" in features else 0) | (_NAN_RCS if "rcs" in features else 0)
        rows, ts, pose, seq, masks, uncovered = [], [], [], [], [], {}
        for k, name in enumerate(tqdm(self.sequence_names, desc=f"indexing RadarScenes {split}",
                                      unit="seq", disable=(not progress) if progress is not None else None)):
            idx = cache.get(self.data_dir / name, name)
            if int(idx["uncovered_rows"]):
                uncovered[name] = int(idx["uncovered_rows"])
            keep = (idx["nan_mask"] & need) == 0
            masks.append(idx["nan_mask"] & need)
            rows.append(idx["rows"][keep])
            ts.append(idx["timestamp"][keep])
            pose.append(idx["pose"][keep])
            seq.append(np.full(int(keep.sum()), k, dtype=np.int32))
        cat = lambda xs, shape, dt: np.concatenate(xs) if xs else np.zeros(shape, dt)  # noqa: E731
        self._rows = cat(rows, (0, len(SENSOR_IDS), 2), np.int64)
        self.cloud_timestamp = cat(ts, (0,), np.int64)
        self._pose = cat(pose, (0, 3), np.float64)
        self.cloud_sequence = cat(seq, (0,), np.int32)
        self._report_skipped(cat(masks, (0,), np.uint8))
        self.uncovered_rows = uncovered
        if uncovered:
            first = ", ".join(f"{n}: {c}" for n, c in list(uncovered.items())[:3])
            warnings.warn(f"RadarScenes({self.split!r}): {sum(uncovered.values())} rows of radar_data in "
                          f"{len(uncovered)} sequences belong to no scan of their scenes.json and are not "
                          f"read ({first}{', ...' if len(uncovered) > 3 else ''})", DataWarning)
        self._handles: dict = {}  # sequence name -> open h5py.File, least recently used first
        self._pid = None

    def _report_skipped(self, mask: np.ndarray) -> None:
        """Set ``num_skipped`` / ``skipped_by_field`` from the per-cloud masks of used fields; warn once."""
        self.skipped_by_field = {f: int((mask & bit != 0).sum()) for bit, f in _MASK_FIELDS.items()
                                 if (mask & bit).any()}
        self.num_skipped = int((mask != 0).sum())
        if self.num_skipped:
            why = ", ".join(f"{n} for {f}" for f, n in self.skipped_by_field.items())
            warnings.warn(f"RadarScenes({self.split!r}): skipped {self.num_skipped} of {len(mask)} clouds with a "
                          f"NaN, infinite or implausible value in a used field ({why})", DataWarning)

    #: at most this many HDF5 files are open at once per process
    max_open_files = 32

    # -- pickling: never carry open HDF5 handles into workers -----------------
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = {}
        state["_pid"] = None
        return state

    def _file(self, name: str):
        import h5py

        if self._pid != os.getpid():  # new process (forked worker): own handles
            self._handles = {}
            self._pid = os.getpid()
        f = self._handles.pop(name, None)
        if f is None:
            while len(self._handles) >= self.max_open_files:  # bounded: close the least recently used
                old = self._handles.pop(next(iter(self._handles)))
                old.close()
            path = self.data_dir / name / "radar_data.h5"
            try:
                f = h5py.File(path, "r")
            except OSError as e:
                raise RadarScenesError(f"{name}: cannot open {path}: {e}") from e
        self._handles[name] = f  # (re)insert as the most recently used
        return f

    def close(self) -> None:
        """Close the HDF5 handles of this process."""
        for f in self._handles.values():
            try:
                f.close()
            except Exception:  # noqa: BLE001
                pass
        self._handles = {}

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i: int) -> dict:
        item = self.load(i)
        if self.transform is not None:
            item = self.transform(item)
        return item

    def load(self, i: int) -> dict:
        """The item of cloud ``i`` without the transform."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"cloud index {i} out of range for {n} clouds")
        i = int(i) % n
        name = self.sequence_names[self.cloud_sequence[i]]
        rows = self._rows[i]
        a, b = int(rows[:, 0].min()), int(rows[:, 1].max())
        sel = np.concatenate([np.arange(s, e) for s, e in rows]) - a
        path = self.data_dir / name / "radar_data.h5"
        try:
            block = self._file(name)["radar_data"][a:b]
        except RadarScenesError:
            raise
        except (OSError, KeyError, ValueError) as e:
            raise RadarScenesError(f"{name}: cannot read rows {a}:{b} of {path}: {e}") from e
        block = block[sel]
        px, py, yaw = self._pose[i]
        dx = block["x_seq"].astype(np.float64) - px
        dy = block["y_seq"].astype(np.float64) - py
        c, s = np.cos(yaw), np.sin(yaw)
        x = (c * dx + s * dy).astype(np.float32)
        y = (-s * dx + c * dy).astype(np.float32)
        cols = {"x": x, "y": y,
                "v": block["vr_compensated"].astype(np.float32),
                "rcs": block["rcs"].astype(np.float32)}
        return {
            "points": np.stack([x, y], axis=1),
            "features": np.stack([cols[f] for f in self.features], axis=1).astype(np.float32, copy=False),
            "labels": map_labels(block["label_id"]),
            "uuids": _as_str(block["uuid"]),
            "track_ids": _as_str(block["track_id"]),
            "sequence": name,
            "timestamp": int(self.cloud_timestamp[i]),
        }

    def __repr__(self) -> str:
        return (f"RadarScenes(root={str(self.root)!r}, split={self.split!r}, features={self.features}, "
                f"sequences={len(self.sequence_names)}, clouds={len(self)}, skipped={self.num_skipped})")
