"""Tests of the one model config (ModelConfig), the in-model input normaliser, the
training config (TrainConfig, config files) and the checkpoint formats (v1 upgrade,
load_model)."""

from __future__ import annotations

import fractions
import json
import math
import sys

import numpy as np
import pytest
import torch

from grt.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from grt.config import TrainConfig, merge_options, read_config_file
from grt.data import FeatureNormalizer
from grt.nn.model import TABLE_II, GaussianRadarTransformer, ModelConfig

TINY = (8, 16, 16)


def _batch(sizes=(30, 7, 0, 12), seed=0):
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    points = torch.rand(n, 2, generator=g, dtype=torch.float64).float() * 60 - 30
    feats = torch.cat([points, torch.randn(n, 2, generator=g) * torch.tensor([2.0, 8.0]) + 3.0], 1)
    return points, feats, torch.tensor(sizes).cumsum(0)


def _seeded_model(**kw):
    torch.manual_seed(0)
    return GaussianRadarTransformer(widths=TINY, num_neighbors=4, **kw)


# --------------------------------------------------------------------------- ModelConfig


def test_model_config_and_keywords_build_the_same_model():
    cfg = ModelConfig(widths=TINY, num_neighbors=4, ads=False)
    a = GaussianRadarTransformer(cfg)
    b = GaussianRadarTransformer(widths=[8, 16, 16], num_neighbors=4, ads=False)
    assert a.model_config == b.model_config == cfg and a.config() == cfg.to_dict()
    assert b.load_state_dict(a.state_dict()) is not None  # same names and shapes
    assert GaussianRadarTransformer(cfg, attention="softmax").model_config.attention == "softmax"  # override
    assert ModelConfig(**cfg.to_dict()) == cfg and ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert ModelConfig.table_ii("A", widths=TINY) == ModelConfig(widths=TINY, **TABLE_II["A"])
    with pytest.raises(TypeError, match="ModelConfig"):
        GaussianRadarTransformer(4)
    with pytest.raises(ValueError, match="unknown option.*depth"):
        ModelConfig.from_dict({"depth": 3})


@pytest.mark.parametrize("bad, match", [
    (dict(num_neighbors=200), "num_neighbors=200 exceeds.*MAX_K = 128"),
    (dict(sampling_neighbors=129), "sampling_neighbors"),
    (dict(widths=(8, 0)), "widths"),
    (dict(widths=()), "widths"),
    (dict(attention="linear"), "attention"),
    (dict(ratio=0.0), "ratio"),
    (dict(point_dim=1), "point_dim"),
    (dict(in_channels=2.5), "in_channels"),
    (dict(in_channels="four"), "in_channels must be a positive int"),
    # a config file's text "false" / "no" is a true string in Python: refused, not read as on
    (dict(ads="false"), "ads must be true or false"), (dict(aus="no"), "aus must be true or false"),
    (dict(ads=2), "ads must be true or false"),
])
def test_model_config_refuses_bad_values(bad, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(**bad)


# --------------------------------------------------------------------------- input normaliser inside the model


def test_normaliser_buffers_make_a_loaded_model_right_on_raw_features():
    points, feats, offset = _batch()
    norm = FeatureNormalizer(mean=[1.0, -2.0, 3.0, 0.5], std=[10.0, 20.0, 2.0, 8.0])
    plain = _seeded_model().eval()  # identity normaliser: the old layout, normalised by hand
    model = _seeded_model().eval()
    model.input_norm.set_statistics(norm.mean, norm.std)
    assert {"input_norm.mean", "input_norm.std"} <= set(model.state_dict())
    clone = GaussianRadarTransformer(model.model_config).eval()
    clone.load_state_dict(model.state_dict())
    with torch.no_grad():
        want = plain(points, norm(feats), offset)
        torch.testing.assert_close(model(points, feats, offset), want, rtol=0, atol=0)
        torch.testing.assert_close(clone(points, feats, offset), want, rtol=0, atol=0)
    for std in ([1.0, 0.0, 1.0, 1.0], [1.0, math.nan, 1.0, 1.0], [-1.0, 1.0, 1.0, 1.0]):
        with pytest.raises(ValueError, match="std"):
            model.input_norm.set_statistics([0.0] * 4, std)
    with pytest.raises(ValueError, match="4 mean and std"):
        model.input_norm.set_statistics([0.0] * 3, [1.0] * 3)


def _v1_checkpoint(model, norm, path):
    """A checkpoint as grt wrote it before the normaliser moved into the model (format 1)."""
    weights = {k: v for k, v in model.state_dict().items() if not k.startswith("input_norm.")}
    cfg = model.config()
    train_config = {"data": "", "out": str(path.parent), "epochs": 2, "batch_size": 4, "lr": 0.02,
                    "momentum": 0.9, "weight_decay": 1e-4, "device": "cpu", "resume": False, "overwrite": False,
                    "amp": False, "amp_dtype": "bf16", "compile": False, "workers": 0, "seed": 3,
                    "ads": cfg["ads"], "aus": cfg["aus"], "attention": cfg["attention"],
                    "features": ["x", "y", "v", "rcs"], "widths": list(cfg["widths"]),
                    "num_neighbors": cfg["num_neighbors"], "augment": True, "val_split": "val", "val_every": 1,
                    "max_steps": None, "limit_train": None, "limit_val": None, "normalizer_items": 5000,
                    "cache_dir": None, "progress": False, "quiet": True}
    state = {"format": "grt-checkpoint", "version": 1, "model": weights,
             "model_config": {**cfg, "widths": list(cfg["widths"])}, "optimizer": None, "scheduler": None,
             "scaler": None, "epoch": 2, "step_in_epoch": 0, "global_step": 6, "train_config": train_config,
             "normalizer": norm.state_dict(), "class_names": ["car", "pedestrian", "pedestrian_group",
                                                              "two_wheeler", "large_vehicle", "static"],
             "features": ["x", "y", "v", "rcs"], "best_miou": 0.5, "metrics": None}
    torch.save(state, path)
    return path


def test_old_format_checkpoint_still_loads(tmp_path):
    points, feats, offset = _batch(seed=1)
    norm = FeatureNormalizer(mean=[0.5, -1.0, 2.0, 1.0], std=[15.0, 12.0, 3.0, 6.0])
    old = _seeded_model().eval()
    path = _v1_checkpoint(old, norm, tmp_path / "v1.pt")
    model, ck = load_model(path)
    assert ck["version"] == 2 and "normalizer" not in ck
    with torch.no_grad():
        torch.testing.assert_close(model(points, feats, offset), old(points, norm(feats), offset), rtol=0, atol=0)
    cfg = TrainConfig.from_dict(ck["train_config"], source="v1")  # the flat train config got its model table
    assert cfg.model == model.model_config and cfg.epochs == 2
    # saved again, it is a version-2 file with the normaliser in the weights
    save_checkpoint(tmp_path / "v2.pt", {**ck, "model": model.state_dict()})
    raw = torch.load(tmp_path / "v2.pt", weights_only=True)
    assert raw["version"] == 2 and torch.equal(raw["model"]["input_norm.std"], norm.std.float())


def test_load_model_refuses_nonfinite_weights_and_zero_std(tmp_path):
    model = _seeded_model()
    base = {"model_config": model.config(), "epoch": 1, "class_names": ["a"] * 6, "features": ["x", "y", "v", "rcs"]}
    sd = model.state_dict()
    save_checkpoint(tmp_path / "nan.pt", {**base, "model": {**sd, "stem.weight": sd["stem.weight"] * math.nan}})
    with pytest.raises(CheckpointError, match="non-finite weights.*stem.weight"):
        load_model(tmp_path / "nan.pt")
    save_checkpoint(tmp_path / "std0.pt", {**base, "model": {**sd, "input_norm.std": torch.zeros(4)}})
    with pytest.raises(CheckpointError, match="std <= 0"):
        load_model(tmp_path / "std0.pt")
    save_checkpoint(tmp_path / "cfg.pt", {**base, "model": sd, "model_config": {**base["model_config"],
                                                                                "num_neighbors": 500}})
    with pytest.raises(CheckpointError, match="cannot build.*num_neighbors"):
        load_model(tmp_path / "cfg.pt")


def test_foreign_files_are_not_grt_checkpoints(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"epochs": 2}))
    with pytest.raises(CheckpointError, match="not a grt checkpoint") as exc:
        load_checkpoint(tmp_path / "config.json")
    assert "weights_only" not in str(exc.value)

    torch.save({"obj": fractions.Fraction(1, 3)}, tmp_path / "pickled.pt")  # not a plain value
    with pytest.raises(CheckpointError, match="not a grt checkpoint.*pickled") as exc:
        load_checkpoint(tmp_path / "pickled.pt")
    assert "weights_only" not in str(exc.value)


# --------------------------------------------------------------------------- TrainConfig


@pytest.mark.parametrize("bad, flag", [
    (dict(lr=math.nan), "--lr"), (dict(lr=math.inf), "--lr"), (dict(lr=0.0), "--lr"), (dict(lr=-0.1), "--lr"),
    (dict(epochs=0), "--epochs"), (dict(batch_size=0), "--batch-size"), (dict(max_steps=-1), "--max-steps"),
    (dict(momentum=1.0), "--momentum"), (dict(weight_decay=math.nan), "--weight-decay"),
    (dict(on_nonfinite="ignore"), "--on-nonfinite"), (dict(features="x,q"), "--features"),
    (dict(workers=-1), "--workers"), (dict(workers="many"), "--workers"), (dict(amp_dtype="fp8"), "--amp-dtype"),
    (dict(patience=-1), "--patience"), (dict(log_every=0), "--log-every"),
    (dict(amp="no"), "--amp must be true or false"), (dict(augment="false"), "--augment must be true or false"),
    (dict(cuda_graphs=1), "--cuda-graphs must be true or false"), (dict(quiet=None), "--quiet"),
    (dict(resume=True, overwrite=True), "--overwrite must be off with --resume"),
    (dict(compile_mode="reduce-overhead"), "--compile-mode must be default without --compile"),
])
def test_train_config_refuses_bad_values(bad, flag):
    with pytest.raises(ValueError, match=flag):
        TrainConfig(**bad)


def test_train_config_dict_roundtrip_and_derived_model_fields():
    cfg = TrainConfig(epochs=3, features="x,y,v", model=ModelConfig(widths=TINY, num_neighbors=4))
    assert cfg.model.in_channels == 3 and cfg.model.num_classes == 6  # follow features and the class list
    d = cfg.to_dict()
    assert json.loads(json.dumps(d)) == d and d["model"]["widths"] == [8, 16, 16]
    assert TrainConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="run.yaml: unknown option.*epoch"):
        TrainConfig.from_dict({"epoch": 3}, source="run.yaml")
    with pytest.raises(ValueError, match="model.in_channels is 4 but must be 3"):
        TrainConfig.from_dict({"features": ["x", "y", "v"], "model": {"in_channels": 4}})
    with pytest.raises(ValueError, match="f.toml: .*num_neighbors=200"):
        TrainConfig.from_dict({"model": {"num_neighbors": 200}}, source="f.toml")
    assert merge_options({"epochs": 2, "model": {"widths": [8], "ads": False}}, {"model": {"widths": [4]}}) == \
        {"epochs": 2, "model": {"widths": [4], "ads": False}}


def test_config_files_yaml_toml_json_agree(tmp_path):
    want = TrainConfig(data="/d", epochs=7, lr=0.01, model=ModelConfig(widths=TINY, num_neighbors=4, aus=False))
    (tmp_path / "a.json").write_text(json.dumps({"data": "/d", "epochs": 7, "lr": 0.01,
                                                 "model": {"widths": [8, 16, 16], "num_neighbors": 4,
                                                           "aus": False}}))
    (tmp_path / "a.toml").write_text('data = "/d"\nepochs = 7\nlr = 0.01\n\n[model]\nwidths = [8, 16, 16]\n'
                                     'num_neighbors = 4\naus = false\n')
    files = ["a.json", "a.toml"]
    if sys.modules.get("yaml") is not None or _has_yaml():
        (tmp_path / "a.yaml").write_text("data: /d\nepochs: 7\nlr: 1e-2\nmodel:\n  widths: [8, 16, 16]\n"
                                         "  num_neighbors: 4\n  aus: false\n")
        files.append("a.yaml")
    for name in files:
        assert TrainConfig.from_dict(read_config_file(tmp_path / name), source=name) == want, name
    (tmp_path / "bad.json").write_text("{epochs: 7")
    with pytest.raises(ValueError, match="bad.json.*not valid JSON"):
        read_config_file(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="mapping"):
        read_config_file(tmp_path / "list.json")
    with pytest.raises(ValueError, match="expected a .yaml"):
        read_config_file(tmp_path / "run.ini")
    with pytest.raises(ValueError, match="cannot read"):
        read_config_file(tmp_path / "missing.yaml")


def _has_yaml() -> bool:
    try:
        import yaml  # noqa: F401
    except ImportError:
        return False
    return True


def test_yaml_without_pyyaml_says_what_to_install(tmp_path, monkeypatch):
    (tmp_path / "run.yaml").write_text("epochs: 2\n")
    monkeypatch.setitem(sys.modules, "yaml", None)  # import yaml -> ImportError
    with pytest.raises(ValueError, match=r"PyYAML: pip install 'grt\[yaml\]'"):
        read_config_file(tmp_path / "run.yaml")


def test_workers_auto_is_a_share_of_the_cores(monkeypatch):
    from grt.runs import auto_workers

    assert TrainConfig().workers == "auto" and TrainConfig(workers=3).workers == 3
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(16)))
    assert auto_workers() == 8 and auto_workers(4) == 2 and auto_workers(8) == 1  # 16 cores: 1 GPU, 4, 8
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1})
    assert auto_workers() == 1  # never 0


def test_limited_spreads_evenly():
    from grt.runs import Limited

    lim = Limited(list(range(10)), 4)
    assert [lim[i] for i in range(len(lim))] == [0, 3, 6, 9]
    assert len(Limited(list(range(3)), 10)) == 3 and np.array_equal(Limited([], 5).index, [])
