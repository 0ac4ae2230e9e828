"""Tests of grt.Predictor: labels equal the model's argmax, bucket padding leaves
real points' outputs unchanged, push_scan reproduces the reader's clouds,
checkpoints load through it, bad input gets a clear error; on a GPU the CUDA
graph path agrees with the CPU."""

from __future__ import annotations

import contextlib
import json
import os

import h5py
import numpy as np
import pytest
import torch

import grt
from conftest import make_offset, requires_cuda, slow_test
from grt.checkpoint import CheckpointError, save_checkpoint
from grt.data import CLASS_NAMES, FEATURE_NAMES, FeatureNormalizer, RadarScenes
from grt.nn import GaussianRadarTransformer
from grt.predictor import NonFiniteOutputError, Predictor, bucket_size

TINY = dict(widths=(8, 16, 16, 16, 16), num_neighbors=4, sampling_neighbors=3)


# tiny models: one intra-op thread is faster (conftest.one_thread)
pytestmark = pytest.mark.usefixtures("one_thread")


def _model(seed=0):
    torch.manual_seed(seed)
    return GaussianRadarTransformer(**TINY).eval()


def _normalizer():
    return FeatureNormalizer([1.0, -2.0, 0.5, -10.0], [20.0, 15.0, 2.0, 8.0], FEATURE_NAMES)


def _cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-50, 50, size=(n, 2)).astype(np.float32)
    features = np.concatenate([points, rng.normal(0, 2, (n, 1)), rng.normal(-10, 8, (n, 1))], 1).astype(np.float32)
    return points, features


def _reference_logits(model, norm, points, features, offset):
    with torch.no_grad():
        return model(torch.as_tensor(points), norm(torch.as_tensor(features)), torch.as_tensor(offset))


def test_bucket_sizes():
    assert [bucket_size(n) for n in (0, 1, 64, 65, 96, 97, 129, 600, 768, 769)] == \
        [64, 64, 64, 96, 96, 128, 192, 768, 768, 1024]
    for n in range(1, 5000, 37):  # the smallest bucket >= n, wasting at most a third
        b = bucket_size(n)
        assert b >= n and (b <= 64 or n > b * 2 // 3)


def test_labels_equal_model_argmax_numpy_and_torch():
    model, norm = _model(), _normalizer()
    pred = Predictor(model, norm, device="cpu")
    points, features = _cloud(300, seed=1)
    ref = _reference_logits(model, norm, points, features, [300])
    labels, probs = pred.predict(points, features, return_probs=True)
    assert isinstance(labels, np.ndarray) and labels.dtype == np.int64 and labels.shape == (300,)
    np.testing.assert_array_equal(labels, ref.argmax(1).numpy())
    np.testing.assert_allclose(probs, torch.softmax(ref, 1).numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(pred.predict_proba(points, features), probs)
    t = pred.predict(torch.from_numpy(points).double(), torch.from_numpy(features))
    assert isinstance(t, torch.Tensor) and t.device.type == "cpu" and torch.equal(t, ref.argmax(1))
    assert pred.predict(np.zeros((0, 2)), np.zeros((0, 4))).shape == (0,)


def test_batch_equals_model_and_clouds_stay_independent():
    model, norm = _model(1), _normalizer()
    pred = Predictor(model, norm, device="cpu")
    sizes = (5, 0, 120, 1, 64)
    points, features = _cloud(sum(sizes), seed=2)
    offset = make_offset(sizes)
    ref = _reference_logits(model, norm, points, features, offset)
    labels = pred.predict_batch(points, features, offset.tolist())
    np.testing.assert_array_equal(labels, ref.argmax(1).numpy())
    a, b = 125, 126  # the 1-point cloud alone gives the same label as inside the batch
    assert pred.predict(points[a:b], features[a:b])[0] == labels[a]


@pytest.mark.parametrize("sizes", [(1,), (7,), (63,), (64,), (65,), (100,), (300,), (17, 0, 40), (96, 33)])
def test_bucket_padding_keeps_real_outputs(sizes):
    model, norm = _model(2), _normalizer()
    eager = Predictor(model, norm, device="cpu", static_shapes=False)
    padded = Predictor(model, norm, device="cpu", static_shapes=True)
    points, features = _cloud(sum(sizes), seed=sum(sizes))
    offset = make_offset(sizes)
    l0, p0 = eager.predict_batch(points, features, offset, return_probs=True)
    l1, p1 = padded.predict_batch(points, features, offset, return_probs=True)
    np.testing.assert_allclose(p1, p0, rtol=0, atol=2e-5)
    top2 = np.sort(p0, axis=1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-4  # labels may only differ at near-ties
    np.testing.assert_array_equal(l1[clear], l0[clear])
    assert clear.mean() > 0.9
    (key,) = padded._static  # one bucket key: padded rows (with room for the filler), clouds + the filler
    assert key == (bucket_size(sum(sizes) + model.bucket_padding(len(sizes))), len(sizes) + 1)


def test_one_static_batch_per_bucket_whatever_the_sample_counts():
    """Clouds of 500, 509, 511 and 700 points fall in one bucket (768 rows) and keep different
    per-level counts (ceil(n / 2^l)); the filler takes the rest of the bucket's fixed totals, so they
    share one static batch (one CUDA graph on a GPU) and keep their own outputs."""
    model, norm = _model(2), _normalizer()
    eager = Predictor(model, norm, device="cpu", static_shapes=False)
    padded = Predictor(model, norm, device="cpu", static_shapes=True)
    counts = set()
    for n in (500, 509, 511, 700):
        points, features = _cloud(n, seed=n)
        counts.add(tuple(model.sample_counts(torch.tensor([n]))))
        np.testing.assert_allclose(padded.predict(points, features, return_probs=True)[1],
                                   eager.predict(points, features, return_probs=True)[1], rtol=0, atol=2e-5)
    assert len(counts) == 4 and list(padded._static) == [(768, 2)]


def test_bad_input_names_the_argument():
    pred = Predictor(_model(), _normalizer(), device="cpu")
    points, features = _cloud(20)
    bad = features.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"features holds NaN or inf values \(first in row 3\)"):
        pred.predict(points, bad)
    with pytest.raises(ValueError, match="points holds NaN or inf"):
        pred.predict(points.astype(np.float64) * 1e39, features)  # beyond float32
    far = points.copy()
    far[7, 0] = 1e30  # finite, beyond the kernels' range: named "points", not knn's "query"
    with pytest.raises(ValueError, match="^points has a coordinate of magnitude 1e\\+30; float32 squared"):
        pred.predict(far, features)
    with pytest.raises(ValueError, match=r"features must have shape \(n, 4\)"):
        pred.predict(points, features[:, :3])
    with pytest.raises(ValueError, match="features has 19 rows but points has 20"):
        pred.predict(points, features[:19])
    with pytest.raises(TypeError, match="points must be a numpy array or a torch tensor"):
        pred.predict("cloud", features)
    with pytest.raises(TypeError, match="points must hold real numbers"):
        pred.predict(points.astype(bool), features)
    with pytest.raises(ValueError, match="offset must be non-decreasing"):
        pred.predict_batch(points, features, [15, 5, 20])
    with pytest.raises(ValueError, match=r"offset\[-1\] must equal the number of rows \(20\)"):
        pred.predict_batch(points, features, [5, 19])
    with pytest.raises(ValueError, match="offset must be a 1-D sequence of ints"):
        pred.predict_batch(points, features, [5.0, 20.0])
    with pytest.raises(ValueError, match="feature_names has 2 names"):
        Predictor(_model(), feature_names=("x", "y"), device="cpu")
    with pytest.raises(ValueError, match=r"feature_names has 4 names \(3 distinct\)"):
        Predictor(_model(), feature_names=("x", "y", "v", "v"), device="cpu")
    with pytest.raises(ValueError, match="class_names has 1 names but the model has 6 output classes"):
        Predictor(_model(), class_names=("a",), device="cpu")
    nan_model = _model()
    with torch.no_grad():
        nan_model.head[-1].bias[0] = float("inf")
    with pytest.raises(ValueError, match=r"model: head\.3\.bias holds NaN or inf"):
        Predictor(nan_model, device="cpu")
    with pytest.raises(TypeError, match=r"model: the Predictor runs float32 models, this one has torch\.float64"):
        Predictor(_model().double(), device="cpu")


def _checkpoint(path, net, norm, *, normalizer=None, **over):
    """A checkpoint of ``net`` whose in-model normaliser holds ``normalizer`` (default: ``norm``'s state)."""
    stats = normalizer or norm.state_dict()
    weights = over.pop("model", None) or net.state_dict()
    weights = {**weights, "input_norm.mean": torch.as_tensor(stats["mean"], dtype=torch.float32),
               "input_norm.std": torch.as_tensor(stats["std"], dtype=torch.float32)}
    state = {"model": weights, "model_config": net.config(), "epoch": 1,
             "class_names": list(CLASS_NAMES), "features": list(FEATURE_NAMES),
             "train_config": {"features": list(FEATURE_NAMES)}}
    state.update(over)
    return save_checkpoint(path, state)


def test_from_checkpoint_and_refused_checkpoints(tmp_path):
    model, norm = _model(3), _normalizer()
    pred = Predictor.from_checkpoint(_checkpoint(tmp_path / "ok.pt", model, norm), device="cpu")
    assert pred.feature_names == FEATURE_NAMES and pred.class_names == CLASS_NAMES and not pred.static_shapes
    points, features = _cloud(90, seed=3)
    ref = _reference_logits(model, norm, points, features, [90])
    np.testing.assert_array_equal(pred.predict(points, features), ref.argmax(1).numpy())

    weights = {k: v.clone() for k, v in model.state_dict().items()}
    weights["stem.weight"][0, 0] = float("nan")
    with pytest.raises(CheckpointError, match="stem.weight holds NaN or inf"):
        Predictor.from_checkpoint(_checkpoint(tmp_path / "nan.pt", model, norm, model=weights), device="cpu")
    zero_std = dict(norm.state_dict(), std=[1.0, 0.0, 1.0, 1.0])
    with pytest.raises(CheckpointError, match="std <= 0"):
        Predictor.from_checkpoint(_checkpoint(tmp_path / "std.pt", model, norm, normalizer=zero_std),
                                  device="cpu")
    # names that do not fit the model: a label would index a wrong or missing class name
    for over, match in (({"class_names": ["a"]}, "class_names .* must be 6 strings"),
                        ({"features": ["x", "y", "zz", "rcs"]}, "features .* must be 4 distinct names"),
                        ({"features": ["x", "y", "v"]}, "features .* must be 4 distinct names")):
        with pytest.raises(CheckpointError, match=match):
            Predictor.from_checkpoint(_checkpoint(tmp_path / "names.pt", model, norm, **over), device="cpu")


def test_overflowing_finite_input_is_refused_not_labelled():
    """Finite features so large that the network's float32 arithmetic overflows give NaN logits;
    the predictor refuses them (argmax of NaN would be class 0), and push_scan skips that frame."""
    pred = Predictor(_model(), _normalizer(), device="cpu")
    points, features = _cloud(40, seed=5)
    labels = pred.predict(points, features)
    assert labels.min() >= 0
    with pytest.raises(NonFiniteOutputError, match="NaN or inf for 40 of 40 detections"):
        pred.predict(points, features * 1e20)
    with pytest.raises(ValueError, match="overflow float32"):
        pred.predict_proba(points, features * 1e20)
    np.testing.assert_array_equal(pred.predict(points, features), labels)  # the predictor still works
    # push_scan screens a frame as the data reader screens a cloud (grt.data.radarscenes.PLAUSIBLE_LIMITS),
    # so a finite but absurd velocity or pose never reaches the network
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    for col, pose, field in ((2, (0.0, 0.0, 0.0), "vr_compensated"), (None, (0.0, 0.0, 1e5), "pose yaw_seq")):
        with pytest.warns(UserWarning, match=f"implausible values in {field}"):
            v = features[:, 2] * (1e30 if col == 2 else 1)
            frames = [pred.push_scan(s, x, y, v, features[:, 3], pose) for s in (1, 2, 3, 4)]
        assert frames == [None] * 4
    assert pred.num_skipped == 2
    # an rcs beyond the limits does not matter to a predictor without the rcs feature
    torch.manual_seed(3)
    pred_xyv = Predictor(GaussianRadarTransformer(**{**TINY, "in_channels": 3}).eval(),
                         FeatureNormalizer([1.0, -2.0, 0.5], [20.0, 15.0, 2.0], ("x", "y", "v")),
                         feature_names=("x", "y", "v"), device="cpu")
    frames = [pred_xyv.push_scan(s, x, y, features[:, 2], features[:, 3] * 1e30, (0.0, 0.0, 0.0))
              for s in (1, 2, 3, 4)]
    assert frames[-1] is not None and pred_xyv.num_skipped == 0


def test_push_scan_time_order_holds_across_frames():
    pred = Predictor(_model(), _normalizer(), device="cpu")
    points, features = _cloud(30, seed=6)
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    frames = [pred.push_scan(s, x, y, features[:, 2], features[:, 3], (0.0, 0.0, 0.0), timestamp=10 * s)
              for s in (1, 2, 3, 4)]
    assert frames[-1] is not None and frames[-1].timestamp == 40
    with pytest.raises(ValueError, match=r"timestamp 5 is older than the previous scan's \(40\)"):
        pred.push_scan(1, x, y, features[:, 2], features[:, 3], (0.0, 0.0, 0.0), timestamp=5)
    pred.reset()  # starts over
    assert pred.push_scan(1, x, y, features[:, 2], features[:, 3], (0.0, 0.0, 0.0), timestamp=5) is None
    assert pred.push_scan(2, x, y, features[:, 2], features[:, 3], (0.0, 0.0, 0.0), timestamp=6.0) is None
    for bad in (7.9, "8", True, float("nan")):  # 7.9 was stored as 7
        with pytest.raises(ValueError, match="timestamp must be an int"):
            pred.push_scan(3, x, y, features[:, 2], features[:, 3], (0.0, 0.0, 0.0), timestamp=bad)


def test_cli_eval_and_predict_refuse_non_finite_checkpoints(tmp_path, capsys):
    from grt.cli import main

    (tmp_path / "data" / "data").mkdir(parents=True)
    (tmp_path / "data" / "data" / "sequences.json").write_text(json.dumps({"sequences": {}}))
    model, norm = _model(), _normalizer()
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    weights["head.3.weight"].fill_(float("inf"))
    nan_ckpt = _checkpoint(tmp_path / "nan.pt", model, norm, model=weights)
    std_ckpt = _checkpoint(tmp_path / "std.pt", model, norm, normalizer=dict(norm.state_dict(), std=[0, 1, 1, 1]))
    for ckpt, why in ((nan_ckpt, "NaN or inf"), (std_ckpt, "std <= 0")):
        for cmd in (["eval"], ["predict", "--out", str(tmp_path / "out")]):
            rc = main([*cmd, "--data", str(tmp_path / "data"), "--checkpoint", str(ckpt), "--device", "cpu"])
            err = capsys.readouterr().err
            assert rc == 2 and why in err and len(err.strip().splitlines()) == 1, err


# --------------------------------------------------------------------------- streaming


@pytest.fixture(scope="module")
def one_sequence(tmp_path_factory):
    from grt.data import synthetic

    return synthetic.generate(tmp_path_factory.mktemp("stream"), sequences=1, seed=5, duration=4.0, workers=1)


def _scans(seq_dir):
    """The scans of a sequence in time order: (sensor_id, rows of radar_data, odometry pose, timestamp)."""
    scenes = json.loads((seq_dir / "scenes.json").read_text())["scenes"]
    with h5py.File(seq_dir / "radar_data.h5", "r") as f:
        rd, odo = f["radar_data"][...], f["odometry"][...]
    for ts in sorted(scenes, key=int):
        s = scenes[ts]
        a, b = s["radar_indices"]
        o = odo[s["odometry_index"]]
        yield int(s["sensor_id"]), rd[a:b], (o["x_seq"], o["y_seq"], o["yaw_seq"]), int(ts)


def test_push_scan_reproduces_the_readers_clouds(one_sequence):
    data = one_sequence / "data"
    name = next(p.name for p in data.iterdir() if p.name.startswith("sequence_"))
    reader = RadarScenes(one_sequence, split="all", sequences=[name], cache_dir=data.parent / "cache")
    model, norm = _model(4), _normalizer()
    pred = Predictor(model, norm, device="cpu")
    frames = []
    with pytest.warns(UserWarning, match="skipped a frame") if reader.num_skipped else contextlib.nullcontext():
        for sensor, rows, pose, ts in _scans(data / name):
            frame = pred.push_scan(sensor, rows["x_seq"], rows["y_seq"], rows["vr_compensated"], rows["rcs"], pose,
                                   timestamp=ts)
            if frame is not None:
                frames.append(frame)
    assert len(reader) > 5 and len(frames) == len(reader) and pred.num_skipped == reader.num_skipped
    for i, frame in enumerate(frames):
        item = reader[i]
        assert frame.timestamp == item["timestamp"] and sum(frame.scan_sizes) == len(item["points"])
        assert sorted(frame.sensor_ids) == [1, 2, 3, 4]
        np.testing.assert_array_equal(frame.points, item["points"])
        np.testing.assert_array_equal(frame.features, item["features"])
        np.testing.assert_array_equal(frame.labels, pred.predict(item["points"], item["features"]))
        assert frame.probs is None


def test_push_scan_window_rule_and_errors():
    pred = Predictor(_model(), _normalizer(), device="cpu")
    rng = np.random.default_rng(0)

    def push(sensor, n=5, ts=None, **kw):
        x, y = rng.uniform(-20, 20, (2, n))
        return pred.push_scan(sensor, x, y, rng.normal(size=n), rng.normal(size=n), (1.0, 2.0, 0.3),
                              timestamp=ts, **kw)

    # sensor 1 twice: the newer scan replaces the older one; the frame holds one scan per sensor
    assert push(1, 3) is None and push(2) is None and push(1, 4) is None and push(3) is None
    frame = push(4, 6, return_probs=True)
    assert frame.sensor_ids == (2, 1, 3, 4) and frame.scan_sizes == (5, 4, 5, 6)
    assert frame.probs.shape == (20, 6) and np.allclose(frame.probs.sum(1), 1, atol=1e-5)
    assert push(4) is None  # a new, empty window
    pred.reset()
    assert [push(s) for s in (1, 2, 3)] == [None] * 3 and push(4) is not None

    with pytest.raises(ValueError, match=r"sensor_id must be one of \(1, 2, 3, 4\)"):
        push(5)
    with pytest.raises(ValueError, match="one value per detection"):
        pred.push_scan(1, [0.0, 1.0], [0.0], [0.0], [0.0], (0, 0, 0))
    with pytest.raises(ValueError, match="pose must be"):
        pred.push_scan(1, [0.0], [0.0], [0.0], [0.0], (0, 0))
    push(1, ts=100)
    with pytest.raises(ValueError, match="older than the previous scan"):
        push(2, ts=99)
    pred.reset()
    with pytest.warns(UserWarning, match="skipped a frame"):
        for s in (1, 2, 3, 4):
            x = np.full(3, np.inf) if s == 2 else np.zeros(3)
            assert pred.push_scan(s, x, np.zeros(3), np.zeros(3), np.zeros(3), (0, 0, 0)) is None
    assert pred.num_skipped == 1


# --------------------------------------------------------------------------- CUDA graphs (GPU only)


@requires_cuda
@pytest.mark.parametrize("compiled", [
    False,
    pytest.param(True, marks=pytest.mark.xfail(
        reason="on an H200 (2026-12-16) the inductor-compiled forward's probabilities differed from the "
               "CPU's by up to 5.7e-3 (34% of them beyond 1e-4); cause open, so compile is opt-in",
        strict=False)),
], ids=["eager-graphs", "compiled-graphs"])
def test_cuda_graph_predictor_agrees_with_cpu(compiled):
    model, norm = _model(5), _normalizer()
    cpu = Predictor(model, norm, device="cpu")
    gpu = Predictor(_model(5), norm, device="cuda", compile=compiled)
    assert gpu.static_shapes and gpu.compiled == compiled  # CUDA graphs of the eager or compiled forward
    for n in (600, 601, 640, 599, 600, 33):  # same bucket, other sample-count patterns, replays
        points, features = _cloud(n, seed=n)
        l0, p0 = cpu.predict(points, features, return_probs=True)
        l1, p1 = gpu.predict(points, features, return_probs=True)
        np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-4)
        top2 = np.sort(p0, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-3
        np.testing.assert_array_equal(l1[clear], l0[clear])
        t = gpu.predict(torch.from_numpy(points).cuda(), torch.from_numpy(features).cuda())
        assert t.device.type == "cuda" and np.array_equal(t.cpu().numpy(), l1)
    # one graph per (bucket, cloud count): the filler cloud takes the rest of the bucket's per-level
    # totals, so 599, 600, 601 and 640 points (other sample-count patterns) share one graph
    buckets = {grt.predictor.bucket_size(n + gpu.model.bucket_padding(1)) for n in (600, 601, 640, 599, 33)}
    assert set(gpu._static) == {(b, 2) for b in buckets} and len(buckets) == 2
    sizes = (300, 0, 250, 7)
    points, features = _cloud(sum(sizes), seed=9)
    l0 = cpu.predict_batch(points, features, make_offset(sizes))
    l1 = gpu.predict_batch(points, features, make_offset(sizes))
    assert (l0 == l1).mean() > 0.99
    assert gpu.compiled == compiled  # no fallback to eager happened


def test_tf32_is_a_cuda_switch_scoped_to_each_call():
    model, norm = _model(), _normalizer()
    with pytest.raises(TypeError, match="tf32"):
        Predictor(model, norm, device="cpu", tf32=1)
    plain, cpu32 = Predictor(model, norm, device="cpu"), Predictor(_model(), norm, device="cpu", tf32=True)
    assert not plain.tf32 and not cpu32.tf32  # nothing to switch on the CPU
    points, features = _cloud(200, seed=3)
    np.testing.assert_array_equal(cpu32.predict_proba(points, features), plain.predict_proba(points, features))
    before = torch.backends.cuda.matmul.allow_tf32
    with grt.runs.cuda_tf32(True):
        assert torch.backends.cuda.matmul.allow_tf32
    assert torch.backends.cuda.matmul.allow_tf32 == before
    with pytest.raises(RuntimeError, match="boom"), grt.runs.cuda_tf32(True):
        raise RuntimeError("boom")
    assert torch.backends.cuda.matmul.allow_tf32 == before


@requires_cuda
def test_cuda_tf32_predictor_stays_close_to_float32_and_restores_the_flag():
    norm = _normalizer()
    fp32 = Predictor(GaussianRadarTransformer().eval(), norm, device="cuda")  # paper widths: TF32 GEMMs
    torch.manual_seed(0)
    tf32 = Predictor(GaussianRadarTransformer().eval(), norm, device="cuda", tf32=True)
    tf32.model.load_state_dict(fp32.model.state_dict())
    assert tf32.tf32
    before = torch.backends.cuda.matmul.allow_tf32
    for n in (600, 600, 590):  # direct, captured, replayed
        points, features = _cloud(n, seed=n)
        l0, p0 = fp32.predict(points, features, return_probs=True)
        l1, p1 = tf32.predict(points, features, return_probs=True)
        assert torch.backends.cuda.matmul.allow_tf32 == before
        np.testing.assert_allclose(p1, p0, rtol=0, atol=2e-2)
        top2 = np.sort(p0, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 5e-2
        np.testing.assert_array_equal(l1[clear], l0[clear])


# --------------------------------------------------------------------------- the compiled forward


def _compile_with(monkeypatch, backend):
    """Make torch.compile (as the predictor calls it) use ``backend`` (no C++ compiler needed here)."""
    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, **{**kw, "backend": backend}))


def test_compiled_forward_matches_eager(monkeypatch):
    """compile=True traces the whole normalised forward in one graph (fullgraph; dynamo's eager
    backend here, inductor on CUDA): same probabilities and labels as the eager predictor."""
    import warnings

    _compile_with(monkeypatch, "eager")
    model, norm = _model(3), _normalizer()
    eager = Predictor(model, norm, device="cpu", static_shapes=True, compile=False)
    torch._dynamo.reset()
    compiled = Predictor(model, norm, device="cpu", static_shapes=True, compile=True)
    assert compiled.compiled and not eager.compiled
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager would warn
        for sizes in [(300,), (17, 0, 40)]:
            points, features = _cloud(sum(sizes), seed=len(sizes))
            l0, p0 = eager.predict_batch(points, features, make_offset(sizes), return_probs=True)
            l1, p1 = compiled.predict_batch(points, features, make_offset(sizes), return_probs=True)
            np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-6)
            np.testing.assert_array_equal(l1, l0)
    assert compiled.compiled


@slow_test("inductor compiles the network's forward for several shapes (minutes on 2 cores)")
def test_inductor_compiled_padded_forward_matches_eager_on_cpu():
    """The CUDA path's shape handling (padding cloud, buckets, sample-count patterns) through
    inductor's CPU code: same probabilities as the eager CPU predictor.  (On an H200 the CUDA
    compiled forward disagreed, see test_cuda_graph_predictor_agrees_with_cpu; this pins the
    disagreement to the CUDA side.)"""
    model, norm = _model(5), _normalizer()
    eager = Predictor(model, norm, device="cpu")
    torch._dynamo.reset()
    compiled = Predictor(_model(5), norm, device="cpu", static_shapes=True, compile=True)
    for n in (600, 601, 640, 599, 33):
        points, features = _cloud(n, seed=n)
        l0, p0 = eager.predict(points, features, return_probs=True)
        l1, p1 = compiled.predict(points, features, return_probs=True)
        np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(l1, l0)
    assert compiled.compiled  # no fallback to eager


def test_failed_compile_warns_and_falls_back_to_eager(monkeypatch):
    def broken(gm, example_inputs):
        raise RuntimeError("no inductor here")

    _compile_with(monkeypatch, broken)
    model, norm = _model(4), _normalizer()
    torch._dynamo.reset()
    pred = Predictor(model, norm, device="cpu", static_shapes=True, compile=True)
    points, features = _cloud(50, seed=4)
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        labels = pred.predict(points, features)
    assert not pred.compiled
    # the traceback is kept, down to the backend that raised
    assert "no inductor here" in pred.compile_error and "in broken" in pred.compile_error
    assert Predictor(model, norm, device="cpu").compile_error is None
    np.testing.assert_array_equal(labels, Predictor(model, norm, device="cpu").predict(points, features))


def test_compile_defaults_off_on_the_cpu():
    assert not Predictor(_model(), _normalizer(), device="cpu").compiled
    assert not Predictor(_model(), _normalizer(), device="cpu", static_shapes=True).compiled


def _benchmark_script(name):
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _check_inductor_cuda():
    return _benchmark_script("check_inductor_cuda")


def test_count_ops_launch_budget(capsys):
    """benchmarks/count_ops.py: the paper's network dispatches 9 kNN calls and 1 FPS per forward,
    no zero fill for LayerNorm statistics in the backward, and no more operators than when this
    budget was set (243 / 258 / 260 / 313: each AUS gathers its coarse points apart from the
    features since the positions-only work moved to its own chain, 1 operator more in the
    forward and 2 fewer in the backward, where those positions now need no gradient; in training
    on the CPU, the 14 NarrowLinear layers run grt.ops.narrow_linear, one operator each way; with
    a weight copy and addmm instead, the budget was 274 / 341, then 260 / 303; each AUS gathers its
    coarse features and their score term apart, not as one tensor split in two: 1 operator more in
    its backward, 260 / 307); of the eval forward's
    operators, 143 are left outside the positions-only chain; the twins' count is larger, and
    grt.ops is restored."""
    count_ops = _benchmark_script("count_ops")
    fused_norm = grt.ops.layer_norm_gelu
    rows = {r["case"]: r for r in count_ops.main(["--top", "3"])}
    assert {c: rows[c]["ops"] <= b for c, b in
            {"infer_1": 243, "infer_b4": 258, "train_b4_forward": 260, "train_b4_backward": 307}.items()} \
        == dict.fromkeys(rows, True), {c: r["ops"] for c, r in rows.items()}
    # the eval forward's feature chain (what is left when grt.nn.streams runs the geometry beside it)
    assert {c: rows[c]["ops"] - rows[c]["geometry_ops"] for c in ("infer_1", "infer_b4")} == \
        {"infer_1": 143, "infer_b4": 143}
    for case in ("infer_1", "infer_b4", "train_b4_forward"):
        assert rows[case]["by_op"]["knn"] == 9 and rows[case]["by_op"]["fps"] == 1
        assert not {"view", "detach", "expand"} & set(rows[case]["by_op"])
    assert "zeros" not in rows["train_b4_backward"]["by_op"]
    twins = count_ops.main(["--cases", "infer_1", "--twin-ops", "layer_norm_gelu,segment_softmax"])
    assert twins[0]["ops"] > rows["infer_1"]["ops"] and "layer_norm_gelu" not in twins[0]["by_op"]
    assert grt.ops.layer_norm_gelu is fused_norm
    assert "device: cpu" in capsys.readouterr().out


def test_check_inductor_cuda_script(capsys):
    """The development check refuses a CPU-only torch in one line; with a CUDA torch and no GPU
    (GRT_SLOW_TESTS=1), inductor generates the single-cloud forward's CUDA kernels."""
    check = _check_inductor_cuda()
    if torch.version.cuda is None:
        assert check.main([]) == 2
        assert "needs a CUDA build of torch" in capsys.readouterr().err
        return
    if torch.cuda.is_available() or os.environ.get("GRT_SLOW_TESTS") != "1":
        pytest.skip("a CUDA torch without a GPU, and GRT_SLOW_TESTS=1 (inductor runs for about a minute)")
    assert check.main(["--clouds", "1", "--dynamic"]) == 0
    assert capsys.readouterr().out.startswith("ok:")
