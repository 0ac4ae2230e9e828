"""Tests of the main job: losses, metrics, checkpoints, training loop, resume,
DDP (2 CPU processes, gloo), viewer JSON and the CLI's error handling."""

from __future__ import annotations

import itertools
import json
import math
import os
import platform
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from grt.checkpoint import CheckpointError, check_config_matches, clean_state_dict, load_checkpoint, save_checkpoint
from grt.evaluate import ConfusionMatrix, confusion_matrix, format_table, majority_baseline, metrics_from_confusion
from grt.losses import GRTLoss, class_weights, lovasz_grad, lovasz_softmax

IGN = -100


# tiny models: one intra-op thread is faster (conftest.one_thread)
pytestmark = pytest.mark.usefixtures("one_thread")


# --------------------------------------------------------------------------- Lovász vs brute force


def _jaccard_loss_of_set(S, fg):
    """Berman et al.: Delta_J(M) = |M| / |F u M| for the set M of mispredicted points."""
    S = set(S)
    if not S:
        return 0.0
    return len(S) / len(fg | S)


def _lovasz_bruteforce(errors, fg):
    """Lovász extension of the (submodular) Jaccard loss evaluated at ``errors``,
    as the max over ALL orderings of the greedy sum (valid for submodular set
    functions); no sorting involved."""
    p = len(errors)
    best = -math.inf
    for perm in itertools.permutations(range(p)):
        total, prev, S = 0.0, 0.0, []
        for i in perm:
            S.append(i)
            cur = _jaccard_loss_of_set(S, fg)
            total += errors[i] * (cur - prev)
            prev = cur
        best = max(best, total)
    return best


def _lovasz_softmax_reference(probs, labels, ignore_index=IGN):
    keep = [i for i in range(len(labels)) if labels[i] != ignore_index]
    present = sorted({int(labels[i]) for i in keep})
    vals = []
    for c in present:
        fg = {j for j, i in enumerate(keep) if labels[i] == c}
        errs = [abs((1.0 if labels[i] == c else 0.0) - float(probs[i, c])) for i in keep]
        vals.append(_lovasz_bruteforce(errs, fg))
    return sum(vals) / len(vals)


@pytest.mark.parametrize("seed", range(6))
def test_lovasz_softmax_matches_bruteforce(seed):
    g = torch.Generator().manual_seed(seed)
    n = 6
    logits = torch.randn(n, 3, generator=g, dtype=torch.float64) * 2
    labels = torch.randint(0, 3, (n,), generator=g)
    if seed % 2 == 0:  # some ignored points
        labels[torch.randperm(n, generator=g)[:2]] = IGN
    probs = logits.softmax(1)
    got = lovasz_softmax(probs, labels, ignore_index=IGN)
    ref = _lovasz_softmax_reference(probs.numpy(), labels.numpy())
    assert got.item() == pytest.approx(ref, abs=1e-12)


def test_lovasz_ties_and_perfect_prediction():
    labels = torch.tensor([0, 0, 1, 1, 2])
    perfect = torch.nn.functional.one_hot(labels, 3).double()
    assert lovasz_softmax(perfect, labels).item() == pytest.approx(0.0, abs=1e-12)
    uniform = torch.full((5, 3), 1.0 / 3, dtype=torch.float64)  # all errors tie
    ref = _lovasz_softmax_reference(uniform.numpy(), labels.numpy())
    assert lovasz_softmax(uniform, labels).item() == pytest.approx(ref, abs=1e-12)


def test_lovasz_grad_is_jaccard_increment():
    gt = torch.tensor([1.0, 0.0, 1.0, 0.0])
    g = lovasz_grad(gt)
    fg = {0, 2}
    expect, prev = [], 0.0
    for k in range(1, 5):
        cur = _jaccard_loss_of_set(range(k), fg)
        expect.append(cur - prev)
        prev = cur
    assert torch.allclose(g, torch.tensor(expect), atol=1e-7)


def test_grt_loss_ignore_and_weights():
    torch.manual_seed(0)
    logits = torch.randn(10, 6, requires_grad=True)
    labels = torch.tensor([0, 5, 5, 1, IGN, 2, 5, 3, 4, IGN])
    w = class_weights(6, static_index=5)
    assert w.tolist() == [8.0, 8.0, 8.0, 8.0, 8.0, 0.5]
    loss, parts = GRTLoss(w)(logits, labels)
    keep = labels != IGN
    ce = torch.nn.functional.cross_entropy(logits[keep], labels[keep], weight=w)
    lov = lovasz_softmax(logits[keep].softmax(1), labels[keep])
    assert loss.item() == pytest.approx((ce + lov).item(), rel=1e-6)
    assert parts["ce"].item() == pytest.approx(ce.item(), rel=1e-6)
    loss.backward()
    assert logits.grad[~keep].abs().max().item() == 0.0  # ignored rows get no gradient
    assert logits.grad[keep].abs().sum().item() > 0
    # all points ignored: finite zero loss, still differentiable
    loss0, _ = GRTLoss(w)(logits, torch.full((10,), IGN))
    assert loss0.item() == 0.0 and loss0.requires_grad


# --------------------------------------------------------------------------- metrics


def test_metrics_against_hand_computed_confusion():
    target = torch.tensor([0, 0, 0, 1, 1, IGN, IGN, 0, 1])
    pred = torch.tensor([0, 0, 1, 1, 2, 3, 0, 0, 1])
    cm = confusion_matrix(pred, target, 4, IGN)
    expect = torch.tensor([[3, 1, 0, 0], [0, 2, 1, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    assert torch.equal(cm, expect)
    m = metrics_from_confusion(cm, ["a", "b", "c", "d"])
    pc = m["per_class"]
    assert pc["a"]["iou"] == pytest.approx(3 / 4) and pc["a"]["f1"] == pytest.approx(6 / 7)
    assert pc["b"]["iou"] == pytest.approx(2 / 4) and pc["b"]["f1"] == pytest.approx(4 / 6)
    # absent from the ground truth but predicted: scores 0 and counts
    assert pc["c"]["iou"] == 0.0 and pc["c"]["f1"] == 0.0 and pc["c"]["support"] == 0
    # absent and never predicted (its only prediction is on an ignored point): undefined, excluded
    assert pc["d"]["iou"] is None and pc["d"]["f1"] is None
    assert m["miou"] == pytest.approx((3 / 4 + 1 / 2 + 0) / 3)
    assert m["f1"] == pytest.approx((6 / 7 + 4 / 6 + 0) / 3)
    assert m["num_points"] == 7 and m["accuracy"] == pytest.approx(5 / 7)
    json.dumps(m)  # JSON-ready


def test_confusion_accumulates_over_batches_and_table():
    acc = ConfusionMatrix(3, IGN)
    g = torch.Generator().manual_seed(1)
    t = torch.randint(0, 3, (200,), generator=g)
    p = torch.randint(0, 3, (200,), generator=g)
    t[::7] = IGN
    for s in range(0, 200, 37):
        acc.update(p[s:s + 37], t[s:s + 37])
    assert torch.equal(acc.matrix, confusion_matrix(p, t, 3, IGN))
    with pytest.raises(ValueError, match="target"):
        confusion_matrix(torch.tensor([0]), torch.tensor([5]), 3)
    names = ["car", "pedestrian", "static"]
    m = metrics_from_confusion(acc.matrix, names)
    base = majority_baseline(acc.matrix, names)
    assert sum(v["iou"] is not None and v["iou"] > 0 for v in base["per_class"].values()) == 1
    table = format_table({"model": m, "majority": base})
    assert "mIoU" in table and "static" in table and "ped." in table
    assert f"{100 * m['miou']:.1f}" in table


# --------------------------------------------------------------------------- checkpoints


def test_checkpoint_atomic_roundtrip_and_errors(tmp_path):
    lin = torch.nn.Linear(3, 2)
    state = {"model": {"module._orig_mod." + k: v for k, v in lin.state_dict().items()},
             "model_config": {"widths": [8, 16]}, "epoch": 3, "class_names": ["a", "b"]}
    path = save_checkpoint(tmp_path / "c.pt", state)
    assert sorted(os.listdir(tmp_path)) == ["c.pt"]  # no temp file left behind
    got = load_checkpoint(path)
    assert set(got["model"]) == {"weight", "bias"}
    assert torch.equal(got["model"]["weight"], lin.weight.detach())
    check_config_matches(got, {"widths": (8, 16)})
    with pytest.raises(CheckpointError, match="widths"):
        check_config_matches(got, {"widths": [8, 32]})
    # truncated file
    raw = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path / "trunc.pt")
    # a torch file that is not a grt checkpoint
    torch.save({"weight": lin.weight}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a grt checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    assert clean_state_dict({"_orig_mod.module.a": 1}) == {"a": 1}


# --------------------------------------------------------------------------- training loop (tiny model, in-memory data)

TINY = (8, 16, 16, 16, 16)


class _Clouds(torch.utils.data.Dataset):
    """Small learnable clouds in the ``grt.data.RadarScenes`` item format:
    static clutter (v ~ 0, class 5) plus one moving object (v ~ 6 m/s, class 0)
    and one ignored (label -100) point per cloud."""

    def __init__(self, n, seed, points=48):
        rng = np.random.default_rng(seed)
        self.items = []
        for c in range(n):
            k = points + int(rng.integers(-8, 8))
            pts = rng.uniform(-30, 30, size=(k, 2)).astype(np.float32)
            v = rng.normal(0, 0.2, size=k).astype(np.float32)
            labels = np.full(k, 5, dtype=np.int64)
            m = int(rng.integers(4, 9))
            centre = rng.uniform(-20, 20, size=2)
            pts[:m] = (centre + rng.normal(0, 1.0, size=(m, 2))).astype(np.float32)
            v[:m] = rng.normal(6, 1, size=m)
            labels[:m] = 0
            labels[m] = -100
            rcs = rng.normal(0, 5, size=k).astype(np.float32)
            feats = np.stack([pts[:, 0], pts[:, 1], v, rcs], 1).astype(np.float32)
            tracks = np.array([f"t{seed}-{c}" if i < m else "" for i in range(k)])
            self.items.append({
                "points": pts, "features": feats, "labels": labels, "track_ids": tracks,
                "uuids": np.array([f"s{seed}c{c}p{i}" for i in range(k)]),
                "sequence": f"sequence_{seed}", "timestamp": 1000 * c,
            })

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _cfg(tmp_path, name, **kw):
    from grt.config import TrainConfig
    from grt.nn.model import ModelConfig

    base = dict(data="", out=str(tmp_path / name), epochs=2, batch_size=4, lr=0.02, device="cpu", workers=0,
                seed=3, model=ModelConfig(widths=TINY, num_neighbors=8), progress=False, quiet=True, augment=False)
    base.update(kw)
    return TrainConfig(**base)


def test_few_steps_lower_the_loss():
    from grt.data import collate
    from grt.runs import build_model

    torch.manual_seed(0)
    model = build_model(dict(in_channels=4, num_classes=6, widths=TINY, num_neighbors=8))
    batch = collate(_Clouds(4, seed=0).items)
    feats = batch["features"] / torch.tensor([30.0, 30.0, 3.0, 5.0])
    crit = GRTLoss(class_weights(6, 5))
    opt = torch.optim.SGD(model.parameters(), lr=0.02, momentum=0.9)
    losses = []
    for _ in range(8):
        loss, _ = crit(model(batch["points"], feats, batch["offset"]), batch["labels"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(x) for x in losses)
    assert losses[-1] < 0.8 * losses[0], losses


def _weights(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_resume_after_interruption_equals_uninterrupted(tmp_path):
    from grt.train import train

    tr, va = _Clouds(10, seed=1), _Clouds(4, seed=2)  # 10 clouds / batch 4 -> 3 steps per epoch
    full = train(_cfg(tmp_path, "full", augment=True), train_set=tr, val_set=va)
    assert full.epochs_done == 2 and full.global_step == 6 and not full.interrupted
    log = [json.loads(line) for line in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2] and all("val_miou" in r and "lr" in r for r in log)
    assert log[-1]["lr"] == pytest.approx(0.0, abs=1e-9)  # cosine annealed to 0 at the end

    part = train(_cfg(tmp_path, "part", augment=True, max_steps=4), train_set=tr, val_set=va)
    assert part.interrupted and part.global_step == 4
    ck = load_checkpoint(tmp_path / "part" / "last.pt")
    assert (ck["epoch"], ck["step_in_epoch"]) == (1, 1)  # mid-epoch
    assert not all(torch.equal(a, b) for a, b in zip(_weights(part.model).values(), _weights(full.model).values()))
    resumed = train(_cfg(tmp_path, "part", augment=True, resume=True), train_set=tr, val_set=va)
    assert resumed.global_step == 6 and resumed.epochs_done == 2
    wf, wr = _weights(full.model), _weights(resumed.model)
    assert wf.keys() == wr.keys()
    for k in wf:
        assert torch.equal(wf[k], wr[k]), k
    # best.pt / last.pt hold unwrapped weights and everything needed to continue
    last = load_checkpoint(tmp_path / "part" / "last.pt")
    for key in ("optimizer", "scheduler", "class_names", "model_config", "train_config"):
        assert last[key] is not None, key
    # the feature normaliser is part of the model: fitted statistics in its buffers
    assert "normalizer" not in last and not torch.equal(last["model"]["input_norm.std"], torch.ones(4))
    assert (tmp_path / "part" / "best.pt").is_file()

    # a run that defines another schedule cannot be resumed from this checkpoint
    with pytest.raises(CheckpointError, match="lr"):
        train(_cfg(tmp_path, "part", augment=True, resume=True, lr=0.5), train_set=tr, val_set=va)
    # a finished run is not overwritten silently
    with pytest.raises(CheckpointError, match="--resume"):
        train(_cfg(tmp_path, "full", augment=True), train_set=tr, val_set=va)


def test_checkpoint_of_another_config_is_rejected(tmp_path):
    from grt.checkpoint import load_model
    from grt.train import train

    res = train(_cfg(tmp_path, "run", epochs=1), train_set=_Clouds(4, seed=1), val_set=_Clouds(2, seed=2))
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=True)  # plain values only: safe to load
    model, st = load_model(tmp_path / "run" / "last.pt", "cpu")
    assert st["class_names"][5] == "static" and not model.training
    assert torch.equal(model.input_norm.mean, res.model.input_norm.mean)
    state["model_config"]["widths"] = [8, 16, 16, 16, 32]
    torch.save(state, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(tmp_path / "other.pt", "cpu")


class _Poisoned(_Clouds):
    """``_Clouds`` whose clouds ``bad`` carry an inf feature when trained on; ``load`` (used to fit
    the normaliser) gives the clean clouds."""

    def __init__(self, n, seed, bad):
        super().__init__(n, seed)
        self.bad = set(bad)

    def load(self, i):
        return self.items[i]

    def __getitem__(self, i):
        item = self.items[i]
        if i in self.bad:
            item = {**item, "features": item["features"].copy()}
            item["features"][0, 3] = np.inf
        return item


def test_nonfinite_loss_stops_or_is_skipped(tmp_path):
    from grt.train import NonFiniteError, train

    tr, va = _Poisoned(8, seed=1, bad=[5]), _Clouds(3, seed=2)
    with pytest.raises(NonFiniteError, match=r"non-finite loss \(nan\) at epoch 1, step \d/2.*no checkpoint was "
                                             r"written yet.*holds no last.pt.*--lr 0.02"):
        train(_cfg(tmp_path, "stop"), train_set=tr, val_set=va)
    assert not (tmp_path / "stop" / "best.pt").exists() and not (tmp_path / "stop" / "last.pt").exists()

    res = train(_cfg(tmp_path, "skip", on_nonfinite="skip"), train_set=tr, val_set=va)
    assert res.skipped_nonfinite == 2 and res.epochs_done == 2 and res.global_step == 4  # one bad batch per epoch
    for name in ("best.pt", "last.pt"):
        ck = load_checkpoint(tmp_path / "skip" / name)
        assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point()), name
        assert ck["skipped_nonfinite"] == 2
    log = [json.loads(line) for line in (tmp_path / "skip" / "log.jsonl").read_text().splitlines()]
    assert [r["skipped_nonfinite"] for r in log] == [1, 2] and all(math.isfinite(r["loss"]) for r in log)


def test_resume_refuses_incomplete_or_garbage_checkpoints(tmp_path):
    from grt.train import train

    tr, va = _Clouds(8, seed=1), _Clouds(3, seed=2)
    (tmp_path / "run").mkdir()
    stale = tmp_path / "run" / ".last.pt.tmp999999999"  # left by a writer killed mid-save
    stale.write_bytes(b"partial")
    train(_cfg(tmp_path, "run", epochs=1, overwrite=True), train_set=tr, val_set=va)
    assert not stale.exists()
    last = tmp_path / "run" / "last.pt"
    good = torch.load(last, weights_only=True)
    cases = {
        "no optimizer": ({**good, "optimizer": None}, "holds no optimizer state"),
        "no scheduler": ({k: v for k, v in good.items() if k != "scheduler"}, "holds no scheduler state"),
        "T_max": ({**good, "scheduler": {**good["scheduler"], "T_max": 999}}, "scheduler state does not fit.*T_max"),
        "last_epoch": ({**good, "scheduler": {**good["scheduler"], "last_epoch": 77}}, "last_epoch 77"),
        "base_lrs": ({**good, "scheduler": {**good["scheduler"], "base_lrs": [0.3, 0.3]}}, "base_lrs"),
        "position": ({**good, "global_step": 5}, "does not fit 2 steps per epoch"),
    }
    for name, (state, match) in cases.items():
        torch.save(state, last)
        with pytest.raises(CheckpointError, match=match):
            train(_cfg(tmp_path, "run", epochs=2, resume=True), train_set=tr, val_set=va)


def test_skipped_steps_leave_weights_and_momentum_untouched(tmp_path):
    """Every batch non-finite under --on-nonfinite skip: the fused optimiser skips each update on
    the device, so the weights are the initial ones and the momentum buffers stay zero."""
    from grt.nn.model import GaussianRadarTransformer
    from grt.train import seed_everything, train

    cfg = _cfg(tmp_path, "allbad", on_nonfinite="skip", epochs=2, log_every=1)
    res = train(cfg, train_set=_Poisoned(8, seed=1, bad=range(8)), val_set=None)
    assert res.skipped_nonfinite == 4 and res.global_step == 4
    seed_everything(cfg.seed)
    init = GaussianRadarTransformer(cfg.model).state_dict()
    for k, v in res.model.state_dict().items():
        if not k.startswith("input_norm."):
            assert torch.equal(v, init[k]), k
    ck = load_checkpoint(tmp_path / "allbad" / "last.pt")
    assert all(not s["momentum_buffer"].any() for s in ck["optimizer"]["state"].values())


def test_log_every_bounds_host_reads(tmp_path, monkeypatch):
    from grt import train as gtrain

    reads = []
    real = gtrain._EpochMeter.flush

    def counting(self):
        reads.append(len(self.pending))
        return real(self)

    monkeypatch.setattr(gtrain._EpochMeter, "flush", counting)
    gtrain.train(_cfg(tmp_path, "le", epochs=1, batch_size=2, log_every=3), train_set=_Clouds(14, seed=1),
                 val_set=None)  # 7 steps: reads after steps 3, 6 and 7
    assert [n for n in reads if n] == [3, 3, 1]


class _FixedMiou:
    """``evaluate_model`` stand-in: validation mIoU from a list, one per call."""

    def __init__(self, values):
        self.values = list(values)

    def __call__(self, *args, **kwargs):
        miou = self.values.pop(0)
        return types.SimpleNamespace(compute=lambda names: {"miou": miou, "f1": miou, "per_class": {}})


def test_patience_stops_early_and_records_it(tmp_path, monkeypatch):
    from grt import train as gtrain

    monkeypatch.setattr(gtrain, "evaluate_model", _FixedMiou([0.2, 0.3, 0.3, 0.25, 0.9, 0.9]))
    tr, va = _Clouds(4, seed=1), _Clouds(2, seed=2)
    res = gtrain.train(_cfg(tmp_path, "p", epochs=6, patience=2), train_set=tr, val_set=va)
    assert res.stopped_early and not res.interrupted and res.stop_reason == "patience"
    assert res.epochs_done == 4 and res.best_epoch == 2 and res.best_miou == pytest.approx(0.3)
    log = [json.loads(line) for line in (tmp_path / "p" / "log.jsonl").read_text().splitlines()]
    assert [r["best_epoch"] for r in log] == [1, 2, 2, 2]
    assert [r["stopped_early"] for r in log] == [False, False, False, True]
    ck = load_checkpoint(tmp_path / "p" / "last.pt")
    assert (ck["best_epoch"], ck["stale_validations"], ck["epoch"]) == (2, 2, 4)
    # resumed with the same patience: nothing to do; with --patience 0 it trains on to --epochs
    again = gtrain.train(_cfg(tmp_path, "p", epochs=6, patience=2, resume=True), train_set=tr, val_set=va)
    assert again.epochs_done == 4 and again.stopped_early
    more = gtrain.train(_cfg(tmp_path, "p", epochs=6, patience=0, resume=True), train_set=tr, val_set=va)
    assert more.epochs_done == 6 and not more.stopped_early and more.best_epoch == 5


def test_cache_trains_the_same_weights(tmp_path):
    from grt.runs import InMemory, TrainItems
    from grt.train import train

    tr, va = _Clouds(10, seed=1), _Clouds(3, seed=2)
    mem = InMemory(tr, workers=1)
    assert len(mem) == 10 and mem.labels.dtype == np.int8
    for i in (0, 9):
        for k in ("points", "features", "labels"):
            np.testing.assert_array_equal(mem[i][k], tr[i][k])
    a, b = TrainItems(tr, ("x", "y", "v", "rcs"), 5), TrainItems(mem, ("x", "y", "v", "rcs"), 5, bank_from=tr)
    for key in ((0, 3), (1, 3), (1, 7)):  # same augmentation from the cache as from the data set
        for k in ("points", "features", "labels"):
            np.testing.assert_array_equal(a[key][k], b[key][k])
    plain = train(_cfg(tmp_path, "plain", augment=True), train_set=tr, val_set=va)
    cached = train(_cfg(tmp_path, "cached", augment=True, cache=True), train_set=tr, val_set=va)
    for k, v in _weights(plain.model).items():
        assert torch.equal(v, _weights(cached.model)[k]), k


def test_size_buckets_train_the_same_weights(tmp_path):
    """--bucket-points: every batch gets a filler cloud (ignored by the loss) up to a multiple of the
    bucket; the run trains the weights of the unpadded run, counts only the real points, and its
    batches take two shapes instead of one per batch."""
    from grt.data.collate import BucketCollate
    from grt.train import train

    tr, va = _Clouds(10, seed=1), _Clouds(3, seed=2)
    plain = train(_cfg(tmp_path, "plain"), train_set=tr, val_set=va)
    bucketed = train(_cfg(tmp_path, "bucketed", bucket_points=64), train_set=tr, val_set=va)
    for k, v in _weights(plain.model).items():
        torch.testing.assert_close(_weights(bucketed.model)[k], v, rtol=1e-4, atol=2e-5, msg=k)  # sum order
    for key in ("loss", "lovasz", "ce"):
        np.testing.assert_allclose([r[key] for r in bucketed.history], [r[key] for r in plain.history], rtol=1e-5)
    from grt.train import _EpochMeter

    collate = BucketCollate(64, 0.5, len(TINY) - 1, -100)
    shapes = set()
    for start in range(0, 10, 4):
        items = tr.items[start:start + 4]
        batch = collate(items).unpack()
        n = sum(len(it["points"]) for it in items)
        assert batch["points"].shape[0] % 64 == 0 and batch["points"].shape[0] >= n + 16 * (len(items) + 1)
        assert batch["real_clouds"] == len(items) and batch["real_points"] == n
        assert batch["labels"][n:].eq(-100).all()
        meter, zero = _EpochMeter("cpu", 0), torch.zeros(())
        meter.add(zero, {"lovasz": zero, "ce": zero}, zero, batch)
        assert (meter.clouds, meter.points) == (len(items), n)  # the filler is not counted
        shapes.add((batch["points"].shape[0], tuple(batch["num_samples"])))
        assert batch["level_offsets"][:, -1].tolist() == batch["num_samples"]
    assert len(shapes) <= 2
    with pytest.raises(ValueError, match="--bucket-points"):
        _cfg(tmp_path, "bad", bucket_points=-1)


def test_validation_workers_fork_before_training_and_change_nothing(tmp_path):
    """The validation loader's workers are forked when the Trainer is built (before the steps
    grow the process, so no copy-on-write of its memory later); the batches their early
    iterator prefetched are dropped, so every epoch's validation equals a run without workers."""
    import multiprocessing

    import grt.distributed as gdist
    from grt.train import Trainer, train

    tr, va = _Clouds(8, seed=4), _Clouds(6, seed=5)
    before = set(multiprocessing.active_children())
    trainer = Trainer(_cfg(tmp_path, "w1", workers=1), gdist.DistInfo(0, 1, 0), torch.device("cpu"), tr, va)
    try:
        started = set(multiprocessing.active_children()) - before
        assert len(started) == 1, started  # the validation worker, ahead of any training step
    finally:
        trainer.close()
    with_workers = train(_cfg(tmp_path, "w", workers=1, epochs=3), train_set=tr, val_set=va)
    without = train(_cfg(tmp_path, "n", workers=0, epochs=3), train_set=tr, val_set=va)
    got = [r["val_miou"] for r in with_workers.history]
    assert got == [r["val_miou"] for r in without.history] and len(got) == 3
    for k, v in _weights(without.model).items():
        assert torch.equal(v, _weights(with_workers.model)[k]), k


def test_packed_batch_roundtrip_through_a_worker():
    from grt.data import collate
    from grt.data.collate import PackedBatch, collate_packed
    from grt.runs import make_loader

    ds = _Clouds(6, seed=4)
    loader = make_loader(ds, 3, workers=1, collate_fn=collate_packed)
    for s, packed in zip((0, 3), loader):
        assert isinstance(packed, PackedBatch) and packed.buffer.dtype == torch.uint8
        got, want = packed.unpack(), collate(ds.items[s:s + 3])
        for k in ("points", "features", "labels", "offset"):
            assert torch.equal(got[k], want[k]) and got[k].is_contiguous(), k
            assert got[k].data_ptr() % PackedBatch.ALIGN == packed.buffer.data_ptr() % PackedBatch.ALIGN
        assert got["sequence"] == want["sequence"]
    empty = PackedBatch.of(collate([{"points": np.zeros((0, 2), np.float32),
                                     "features": np.zeros((0, 4), np.float32), "labels": np.zeros(0, int)}]))
    assert empty.unpack()["points"].shape == (0, 2) and empty.unpack()["offset"].tolist() == [0]


def test_tf32_switch_is_scoped_to_the_run(tmp_path):
    from grt import distributed as gdist
    from grt.train import Trainer

    before = (torch.get_float32_matmul_precision(), torch.backends.mkldnn.matmul.fp32_precision)
    # on the CPU --tf32 changes nothing: oneDNN's float32 products stay as they were
    tr = Trainer(_cfg(tmp_path, "tf", tf32=True), gdist.DistInfo(), torch.device("cpu"), _Clouds(4, seed=1), None)
    try:
        assert (torch.get_float32_matmul_precision(), torch.backends.mkldnn.matmul.fp32_precision) == before
    finally:
        tr.close()
    # the switch is CUDA's, entered for the run and left at close()
    from grt.runs import cuda_tf32

    cuda_before = torch.backends.cuda.matmul.allow_tf32
    with cuda_tf32():
        assert torch.backends.cuda.matmul.allow_tf32
    assert torch.backends.cuda.matmul.allow_tf32 == cuda_before
    # a set-up that fails inside (--resume with nothing to resume) gives the process-wide switches
    # back: the subnormal-float mode it had set for the run
    from grt.denormals import denormals_flushed, flush_denormals

    flushed = denormals_flushed()
    flush_denormals(False)
    try:
        with pytest.raises(CheckpointError, match="no checkpoint to resume"):
            Trainer(_cfg(tmp_path, "tf2", tf32=True, resume=True), gdist.DistInfo(), torch.device("cpu"),
                    _Clouds(4, seed=1), None)
        assert not denormals_flushed()
    finally:
        flush_denormals(flushed)


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="FTZ/DAZ is x86-64's")
def test_cpu_run_flushes_subnormals_and_restores_them(tmp_path, monkeypatch):
    """A CPU run flushes subnormal floats in every thread (its GEMMs read subnormal gradients 2-3x
    slower otherwise); close() restores the state it found; GRT_FLUSH_DENORMALS=0 keeps them."""
    from grt import denormals
    from grt import distributed as gdist
    from grt.train import Trainer

    denormals.flush_denormals(False)
    seen = []
    for env, name in (("1", "on"), ("0", "off")):
        monkeypatch.setenv("GRT_FLUSH_DENORMALS", env)
        tr = Trainer(_cfg(tmp_path, name), gdist.DistInfo(), torch.device("cpu"), _Clouds(4, seed=1), None)
        try:
            seen.append(denormals.denormals_flushed())
            tr.train_epoch()
            seen.append(denormals.denormals_flushed())
        finally:
            tr.close()
        assert not denormals.denormals_flushed()
    assert seen == [True, True, False, False]


def test_cpu_bf16_autocast_trains_close_to_float32(tmp_path):
    """--amp on the CPU runs the forward under bf16 autocast (GEMMs and the fused attention's
    storage in bf16, its arithmetic in float32), keeps float32 master weights, and trains to about the float32 run's weights; fp16 is
    refused there (float32 training)."""
    from grt import distributed as gdist
    from grt.evaluate import amp_context
    from grt.train import Trainer

    tr, va = _Clouds(8, seed=1), _Clouds(4, seed=2)
    weights, init = {}, None
    for amp, dtype in ((False, "bf16"), (True, "bf16"), (True, "fp16")):
        trainer = Trainer(_cfg(tmp_path, f"amp{amp}{dtype}", amp=amp, amp_dtype=dtype), gdist.DistInfo(),
                          torch.device("cpu"), tr, va)
        try:
            assert trainer.use_amp == (amp and dtype == "bf16")
            if init is None:
                init = _weights(trainer.model)
            assert all(torch.equal(a, b) for a, b in zip(init.values(), _weights(trainer.model).values()))
            model = trainer.run().model
        finally:
            trainer.close()
        assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())
        weights[amp, dtype] = _weights(model)
    floats = [k for k in init if init[k].is_floating_point()]
    w32, w16 = weights[False, "bf16"], weights[True, "bf16"]
    d32 = torch.cat([(w32[k] - init[k]).flatten() for k in floats])
    d16 = torch.cat([(w16[k] - init[k]).flatten() for k in floats])
    cos = float(torch.nn.functional.cosine_similarity(d32, d16, dim=0))
    assert not torch.equal(d32, d16) and cos > 0.9, cos  # bf16 rounding, the same training
    assert all(torch.equal(w32[k], weights[True, "fp16"][k]) for k in init)  # fp16 refused: the float32 run
    with amp_context("cpu", torch.bfloat16):
        assert model.head[0](torch.ones(2, TINY[0])).dtype == torch.bfloat16
    with amp_context("cpu", torch.float16):
        assert model.head[0](torch.ones(2, TINY[0])).dtype == torch.float32


@pytest.mark.parametrize("native", [False, True])
def test_cpu_bf16_autocast_warns_where_the_cpu_emulates_bf16(tmp_path, monkeypatch, capsys, native):
    """--amp on a CPU without AVX-512 BF16 or AMX says that its bf16 products are emulated (a
    16x slower step was measured on such a CPU) and still trains in bf16 as asked; on a CPU
    with them, and without --amp, nothing is said."""
    from grt import distributed as gdist
    from grt import train as gtrain

    monkeypatch.setattr(gtrain, "cpu_has_native_bf16", lambda: native)
    for amp in (True, False):
        trainer = gtrain.Trainer(_cfg(tmp_path, f"warn{amp}", amp=amp, quiet=False), gdist.DistInfo(),
                                 torch.device("cpu"), _Clouds(4, seed=1), _Clouds(2, seed=2))
        try:
            assert trainer.use_amp == amp
        finally:
            trainer.close()
        said = "emulates the bf16 products" in capsys.readouterr().out
        assert said == (amp and not native)


def test_cpu_has_native_bf16_follows_torch_probes(monkeypatch):
    """cpu_has_native_bf16: true when torch reports AVX-512 BF16 or AMX tiles, false when neither."""
    from grt.evaluate import cpu_has_native_bf16

    for avx512_bf16, amx, want in ((False, False, False), (True, False, True), (False, True, True)):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v, raising=False)
        assert cpu_has_native_bf16() is want


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_training_step_does_not_sync(tmp_path):
    """On the GPU the loop's part of a training step (copy in, forward, backward, fused step with
    its non-finite skip, meter) makes no device->host sync; the meter's read every --log-every
    steps is the one.  The criterion is the Trainer's own GRTLoss (Lovász-softmax + weighted CE)."""
    from grt import distributed as gdist
    from grt.train import Trainer, _EpochMeter

    tr = Trainer(_cfg(tmp_path, "gpu", device="cuda", log_every=100), gdist.DistInfo(), torch.device("cuda"),
                 _Clouds(12, seed=1), None)
    try:
        assert isinstance(tr.criterion, GRTLoss)
        batches = [b for _, b in zip(range(3), tr.train_loader)]
        meter = _EpochMeter(tr.device, 0)
        tr.train_step(batches[0], meter)  # first step: allocations, cuBLAS handles
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            for b in batches[1:]:
                tr.train_step(b, meter)
        finally:
            torch.cuda.set_sync_debug_mode("default")
        assert meter.flush() is None and meter.sums[3] == 3
    finally:
        tr.close()


# --------------------------------------------------------------------------- CUDA graphs of the training step


class _Rerun:
    """A CPU stand-in for a CUDA graph: ``replay`` runs the step again and writes its results into
    the tensors of the recorded call, as a graph's replay overwrites its static outputs."""

    def __init__(self, fn):
        self.fn, self.outputs = fn, fn()

    def replay(self):
        loss, parts = self.fn()
        self.outputs[0].copy_(loss)
        for k, v in parts.items():
            self.outputs[1][k].copy_(v)


def _rerun_capture(fn, pool=None, device=None):
    graph = _Rerun(fn)
    return graph, graph.outputs


def _bucket_batches(items, sizes, bucket=64):
    from grt.data.collate import BucketCollate

    collate, pool = BucketCollate(bucket, 0.5, len(TINY) - 1, IGN), itertools.cycle(items)
    return [collate([next(pool) for _ in range(n)]) for n in sizes]


def test_graphed_train_step_trains_the_eager_weights():
    """grt.graphs.GraphedTrainStep (``grt train --cuda-graphs``), with a stand-in for the CUDA graph:
    the batch goes through its layout's static buffer, the gradients are zeroed and accumulated in
    the same tensors by every graph, one graph per layout is recorded; the losses and the weights of
    5 SGD steps are those of the eager step, bit for bit; a zero_grad(set_to_none) elsewhere is
    undone; the least recently used graph is dropped beyond max_graphs."""
    import copy

    from grt.data.collate import collate_packed
    from grt.graphs import GraphedTrainStep
    from grt.nn.model import GaussianRadarTransformer, ModelConfig

    torch.manual_seed(0)
    eager = GaussianRadarTransformer(ModelConfig(in_channels=4, num_classes=6, widths=TINY, num_neighbors=8))
    graphed = copy.deepcopy(eager)
    crit = GRTLoss(class_weights(6, 5))
    opt_e, opt_g = (torch.optim.SGD(m.parameters(), lr=0.02, momentum=0.9) for m in (eager, graphed))
    items = _Clouds(12, seed=1).items
    batches = _bucket_batches(items, [4, 4, 2, 4, 2])
    keys = [(b.layout, tuple(b.rest["num_samples"])) for b in batches]
    assert len(set(keys)) >= 2 and len(set(keys)) < len(keys)  # layouts repeat: replays
    step = GraphedTrainStep(graphed, crit, capture_fn=_rerun_capture)
    for i, packed in enumerate(batches):
        b = packed.unpack()
        logits = eager(b["points"], b["features"], b["offset"], num_samples=b["num_samples"],
                       level_offsets=b["level_offsets"])
        loss_e, parts_e = crit(logits, b["labels"])
        opt_e.zero_grad(set_to_none=True)
        loss_e.backward()
        opt_e.step()
        if i == 2:
            graphed.zero_grad(set_to_none=True)  # undone by the next call
        loss_g, parts_g = step(packed, b["num_samples"])
        assert all(p.grad is g for p, g in zip(graphed.parameters(), step.grads))
        opt_g.step()
        assert torch.equal(loss_g, loss_e.detach()), i
        assert torch.equal(parts_g["ce"], parts_e["ce"]), i
    assert step.captures == len(set(keys)) == len(step.entries)
    for (k, v), w in zip(eager.state_dict().items(), graphed.state_dict().values()):
        assert torch.equal(v, w), k
    small = GraphedTrainStep(copy.deepcopy(eager), crit, max_graphs=1, capture_fn=_rerun_capture)
    for packed in batches:
        small(packed, packed.rest["num_samples"])
    assert len(small.entries) == 1
    assert small.captures == 1 + sum(a != b for a, b in zip(keys, keys[1:]))
    with pytest.raises(ValueError, match="--bucket-points"):  # no level offsets: not a bucketed batch
        step(collate_packed(items[:4]), b["num_samples"])

    def failing_capture(fn, pool=None, device=None):
        raise RuntimeError("operation not permitted when stream is capturing")

    bad = GraphedTrainStep(copy.deepcopy(eager), crit, capture_fn=failing_capture)
    with pytest.raises(RuntimeError, match="--cuda-graphs: recording .* failed .*not permitted"):
        bad(batches[0], batches[0].rest["num_samples"])
    assert not bad.entries and bad.captures == 0


def test_cuda_graphs_flag_is_checked(tmp_path):
    from grt import distributed as gdist
    from grt.train import Trainer

    with pytest.raises(ValueError, match="--bucket-points must be > 0 with --cuda-graphs"):
        _cfg(tmp_path, "g", cuda_graphs=True)
    with pytest.raises(ValueError, match="--compile must be off with --cuda-graphs"):
        _cfg(tmp_path, "g", cuda_graphs=True, bucket_points=64, compile=True)
    with pytest.raises(ValueError, match="--amp-dtype must be bf16"):
        _cfg(tmp_path, "g", cuda_graphs=True, bucket_points=64, amp=True, amp_dtype="fp16")
    with pytest.raises(ValueError, match="--cuda-graphs needs a CUDA device"):
        Trainer(_cfg(tmp_path, "g", cuda_graphs=True, bucket_points=64), gdist.DistInfo(), torch.device("cpu"),
                _Clouds(4, seed=1), None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("amp", [False, True])
def test_cuda_graphs_train_the_eager_weights_without_syncs(tmp_path, amp):
    """``--cuda-graphs`` on the GPU: 8 steps over batches of 3 layouts train the weights of the
    eager bucketed run (atomics in the attention backward: not bit for bit), with the same losses;
    once each layout is recorded, the steps make no device->host sync; bf16 autocast too."""
    from grt import distributed as gdist
    from grt.train import Trainer, _EpochMeter

    def trainer(name, **kw):
        return Trainer(_cfg(tmp_path, name, device="cuda", log_every=100, bucket_points=64, amp=amp, **kw),
                       gdist.DistInfo(), torch.device("cuda"), _Clouds(12, seed=1), None)

    eager, graphed = trainer("e"), trainer("g", cuda_graphs=True)
    try:
        batches = [p.pin_memory() for p in _bucket_batches(_Clouds(12, seed=1).items, [4, 2, 3, 4, 2, 3, 4, 3])]
        keys = [(b.layout, tuple(b.rest["num_samples"])) for b in batches]
        recorded = max(keys.index(k) for k in keys) + 1  # every layout recorded: replays from here
        assert recorded < len(keys) - 1
        meters = [_EpochMeter(t.device, 0) for t in (eager, graphed)]
        for i, packed in enumerate(batches):
            eager.train_step(packed, meters[0])
            if i == recorded:
                torch.cuda.synchronize()
                torch.cuda.set_sync_debug_mode("error")
            try:
                graphed.train_step(packed, meters[1])
            finally:
                torch.cuda.set_sync_debug_mode("default")
        assert graphed.graphed.captures == len(set(keys)) >= 3
        rows = [torch.stack(m.pending).cpu() for m in meters]
        tol = dict(rtol=2e-2, atol=2e-3) if amp else dict(rtol=1e-4, atol=2e-5)
        torch.testing.assert_close(rows[1], rows[0], **tol)
        for (k, v), w in zip(eager.model.state_dict().items(), graphed.model.state_dict().values()):
            torch.testing.assert_close(w, v, msg=k, **tol)
    finally:
        eager.close()
        graphed.close()
    from grt.train import train

    res = train(_cfg(tmp_path, "run", device="cuda", bucket_points=64, amp=amp, cuda_graphs=True),
                train_set=_Clouds(10, seed=1), val_set=_Clouds(3, seed=2))  # whole epochs, validation, saves
    assert all(math.isfinite(r["loss"]) for r in res.history)
    assert 1 <= res.history[0]["cuda_graphs"] <= res.history[-1]["cuda_graphs"] <= 3 * len(res.history)


@pytest.mark.parametrize("bucket_points", [0, 64])  # ~3 s each on 2 cores: dynamo with the eager backend
def test_compile_does_not_recompile_every_batch(tmp_path, monkeypatch, bucket_points):
    """--compile with batches of 4, 4 and 2 clouds (different point counts and sample counts):
    the point dimension is dynamic, so at most one recompile (when the ints go symbolic); also
    with size buckets (level_offsets traced through the model's checks)."""
    from torch._dynamo.utils import counters

    from grt.nn.model import ModelConfig
    from grt.train import train

    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda m, **kw: real(m, backend="eager", **kw))  # no C++ compiler
    # dynamo's caches start empty: a model compiled by an earlier test in this process shares the
    # forward's code object, and its cache entries made this count 10-11 graphs
    torch._dynamo.reset()
    counters.clear()
    res = train(_cfg(tmp_path, "c", compile=True, epochs=2, model=ModelConfig(widths=(8, 16), num_neighbors=8),
                     bucket_points=bucket_points),
                train_set=_Clouds(10, seed=1), val_set=_Clouds(3, seed=2))
    assert res.global_step == 6 and all(math.isfinite(r["loss"]) for r in res.history)
    assert counters["stats"]["unique_graphs"] <= 2, dict(counters["stats"])


# --------------------------------------------------------------------------- DDP: 2 CPU processes, gloo


def _ddp_worker(rank, world, init_file, tmp):
    import torch.distributed as dist

    import grt  # noqa: F401
    from grt.distributed import ShardSampler
    from grt.evaluate import evaluate_model
    from grt.runs import make_loader
    from grt.train import train

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        tmp = Path(tmp)
        tr, va = _Clouds(8, seed=1), _Clouds(5, seed=2)
        res = train(_cfg(tmp, "ddp", epochs=1, batch_size=4), train_set=tr, val_set=va)
        torch.save(_weights(res.model), tmp / f"w{rank}.pt")
        sampler = ShardSampler(len(va), rank, world)
        loader = make_loader(va, 2, workers=0, sampler=sampler)
        cm = evaluate_model(res.model, loader, num_classes=6, device="cpu")
        with torch.no_grad():  # this rank's logits, per cloud of its shard
            logits = [res.model(b["points"], b["features"], b["offset"]) for b in loader]
        torch.save({"cm": cm.matrix, "clouds": list(sampler), "logits": torch.cat(logits)}, tmp / f"eval{rank}.pt")
        dist.barrier()  # no rank tears down while another still talks to it
    finally:
        dist.destroy_process_group()
    # DDP keeps gloo's worker threads alive past destroy_process_group (torch-internal); a gloo
    # thread that drops a Python-owned tensor during interpreter finalisation aborts the process
    # ("terminate called without an active exception", SIGABRT).  End the way forked workers do,
    # without finalisation, once every file is written.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def test_ddp_two_cpu_processes(tmp_path):
    import torch.multiprocessing as mp

    from grt.checkpoint import load_model
    from grt.evaluate import confusion_matrix

    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "store"), str(tmp_path)), nprocs=2, join=True)
    w0, w1 = torch.load(tmp_path / "w0.pt"), torch.load(tmp_path / "w1.pt")
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    ck = load_checkpoint(tmp_path / "ddp" / "last.pt")  # written by rank 0, unwrapped
    assert set(ck["model"]) == set(w0) and ck["global_step"] == 2  # 8 clouds / global batch 4
    # distributed evaluation: the all-reduced matrix (the same on both ranks) counts every
    # labelled point once, with the predictions each rank made on its shard
    ev = [torch.load(tmp_path / f"eval{r}.pt") for r in (0, 1)]
    assert torch.equal(ev[0]["cm"], ev[1]["cm"])
    va = _Clouds(5, seed=2)
    assert sorted(ev[0]["clouds"] + ev[1]["clouds"]) == list(range(5))
    labels = torch.cat([torch.as_tensor(va.items[i]["labels"]) for e in ev for i in e["clouds"]])
    pred = torch.cat([e["logits"] for e in ev]).argmax(1)
    assert torch.equal(ev[0]["cm"], confusion_matrix(pred, labels, 6, IGN))
    assert int(ev[0]["cm"].sum()) == sum(int((it["labels"] != IGN).sum()) for it in va.items)
    # a single process gives the same logits up to float rounding (another batch packing may
    # round differently, so argmax near-ties could flip: compare logits, not predictions)
    model, _ = load_model(tmp_path / "ddp" / "last.pt")
    with torch.no_grad():
        single = {i: model(torch.as_tensor(it["points"]), torch.as_tensor(it["features"]),
                           torch.tensor([len(it["points"])])) for i, it in enumerate(va.items)}
    torch.testing.assert_close(torch.cat([e["logits"] for e in ev]),
                               torch.cat([single[i] for e in ev for i in e["clouds"]]), rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- viewer JSON, CLI


def test_viewer_json_roundtrip(tmp_path):
    from grt.data import CLASS_NAMES
    from grt.predict import read_viewer_predictions, write_viewer_predictions

    preds = {"3f1c-aa": 0, b"77-bytes-uuid": 5, np.str_("np-uuid"): 3}
    path = write_viewer_predictions(tmp_path / "p.json", preds, CLASS_NAMES)
    raw = json.loads(path.read_text())
    assert raw["schema"] == 1 and set(raw) == {"schema", "label_mapping", "new_label_names", "predictions"}
    got, mapping, names = read_viewer_predictions(path)
    assert got == {"3f1c-aa": 0, "77-bytes-uuid": 5, "np-uuid": 3}
    assert names == dict(enumerate(CLASS_NAMES))
    # raw RadarScenes label ids: car 0 -> 0, bus 3 -> large_vehicle, bicycle 5 -> two_wheeler, animal -> None
    assert mapping[0] == 0 and mapping[3] == 4 and mapping[5] == 3 and mapping[9] is None and mapping[11] == 5
    (tmp_path / "bad.json").write_text(json.dumps({"predictions": {}}))
    with pytest.raises(ValueError, match="schema"):
        read_viewer_predictions(tmp_path / "bad.json")


_ENV1 = {**os.environ, "OMP_NUM_THREADS": "1"}


def _grt(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "grt", *args], capture_output=True, text=True, timeout=600, cwd=cwd,
                          env=_ENV1)


def _main(capsys, *args):
    from grt.cli import main

    rc = main(list(args))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_bad_data_is_one_line_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    # the real entry point, in a fresh interpreter
    r = _grt("train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run"))
    assert r.returncode == 2, r
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("grt train: error: --data"), r.stderr
    assert "does not exist" in lines[0] and "Traceback" not in r.stderr
    for args in (
        ["eval", "--data", str(tmp_path / "empty"), "--checkpoint", str(tmp_path / "x.pt")],
        ["predict", "--data", str(tmp_path / "empty"), "--checkpoint", str(tmp_path / "x.pt"), "--out", str(tmp_path)],
        ["eval", "--data", str(tmp_path / "empty" / "nope.txt"), "--checkpoint", str(tmp_path / "x.pt")],
    ):
        rc, out, err = _main(capsys, *args)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"grt {args[0]}: error: --data"), err
    with pytest.raises(SystemExit) as exc:
        _main(capsys, "--help")
    assert exc.value.code == 0
    help_text = capsys.readouterr().out
    assert all(c in help_text for c in ("train", "eval", "predict", "demo", "synth"))


# --------------------------------------------------------------------------- end to end through the CLI

_TINY_ARGS = ["--widths", "8,16,16,16,16", "--num-neighbors", "8", "--workers", "0", "--batch-size", "4",
              "--no-progress", "--limit-train", "12", "--limit-val", "8"]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from grt.data import synthetic

    root = tmp_path_factory.mktemp("syn")
    return synthetic.generate(root, sequences=2, seed=1)


def test_cli_train_eval_predict(tiny_data, tmp_path, capsys):
    from grt.data import RadarScenes
    from grt.predict import read_viewer_predictions

    run = tmp_path / "run"
    rc, out, err = _main(capsys, "train", "--data", str(tiny_data), "--out", str(run), "--epochs", "2", *_TINY_ARGS)
    assert rc == 0, err[-2000:]
    assert (run / "best.pt").is_file() and (run / "last.pt").is_file()
    assert len((run / "log.jsonl").read_text().splitlines()) == 2
    rc, out, err = _main(capsys, "train", "--data", str(tiny_data), "--out", str(run), "--lr", "0.5", "--resume",
                         *_TINY_ARGS)
    assert rc == 2 and "lr" in err and "another configuration" in err  # resume refuses another recipe

    rc, out, err = _main(capsys, "eval", "--data", str(tiny_data), "--checkpoint", str(run / "best.pt"),
                         "--split", "val", "--out", str(tmp_path / "ev"), "--workers", "0", "--limit", "6")
    assert rc == 0, err[-2000:]
    assert "mIoU" in out and "ped. grp." in out and "majority class" in out
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert {"miou", "f1", "per_class", "confusion_matrix"} <= set(m)
    from grt.runs import Limited

    val = Limited(RadarScenes(tiny_data, split="val"), 6)  # the clouds --limit 6 picks
    assert len(val) == 6
    n_labelled = sum(int((val[i]["labels"] != IGN).sum()) for i in range(len(val)))
    assert m["num_points"] == n_labelled  # every labelled point of the split, once
    assert (tmp_path / "ev" / "confusion_matrix.png").stat().st_size > 1000

    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    rc, out, err = _main(capsys, "eval", "--data", str(tiny_data), "--checkpoint", str(tmp_path / "garbage.pt"))
    assert rc == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1

    rc, out, err = _main(capsys, "predict", "--data", str(tiny_data), "--checkpoint", str(run / "best.pt"),
                         "--split", "val", "--out", str(tmp_path / "pr"), "--workers", "0", "--num-plots", "2",
                         "--limit", "6", "--tf32")  # (a no-op on the CPU)
    assert rc == 0, err[-2000:]
    preds, mapping, names = read_viewer_predictions(tmp_path / "pr" / "predictions_val.json")
    uuids = {str(u) for i in range(len(val)) for u in val[i]["uuids"]}
    assert set(preds) == uuids and set(preds.values()) <= set(range(6))
    assert len(list((tmp_path / "pr" / "bev").glob("*.png"))) == 2


def test_a_folder_with_any_run_file_needs_overwrite_which_clears_the_old_checkpoints(tmp_path):
    """best.pt or a log alone is a run too: a new run there without --overwrite was allowed and
    emptied the log; with --overwrite the old best.pt stayed beside the new run's last.pt."""
    from grt.train import train

    tr, va = _Clouds(8, seed=1), _Clouds(3, seed=2)
    train(_cfg(tmp_path, "run", epochs=1), train_set=tr, val_set=va)
    run = tmp_path / "run"
    old_log = (run / "log.jsonl").read_text()
    (run / "last.pt").unlink()
    with pytest.raises(CheckpointError, match=r"already holds a run \(best.pt, log.jsonl\)"):
        train(_cfg(tmp_path, "run", epochs=1), train_set=tr, val_set=va)
    assert (run / "log.jsonl").read_text() == old_log and (run / "best.pt").is_file()
    # --overwrite: a run of another network leaves no checkpoint of the old one behind
    from grt.nn.model import ModelConfig

    wide = ModelConfig(widths=(8, 16), num_neighbors=8)
    train(_cfg(tmp_path, "run", epochs=1, overwrite=True, model=wide, max_steps=0), train_set=tr, val_set=va)
    for name in ("best.pt", "last.pt"):
        if (run / name).exists():
            assert tuple(load_checkpoint(run / name)["model_config"]["widths"]) == (8, 16), name


def test_log_stays_one_line_per_epoch_and_best_survives_a_resume_without_validation(tmp_path):
    from grt.train import train

    tr, va = _Clouds(8, seed=1), _Clouds(3, seed=2)
    train(_cfg(tmp_path, "run", epochs=1), train_set=tr, val_set=va)
    run = tmp_path / "run"
    best = load_checkpoint(run / "best.pt")
    # a line cut short by a full disk (no newline) must not swallow the next epoch's line
    with open(run / "log.jsonl", "a") as f:
        f.write('{"epoch": 2, "loss": 1.')
    # resumed without the validation split (it is the same split: val_split is unchanged): best.pt
    # keeps the validated epoch 1 instead of following last.pt
    train(_cfg(tmp_path, "run", epochs=2, resume=True), train_set=tr, val_set=None)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2]
    kept = load_checkpoint(run / "best.pt")
    assert kept["epoch"] == best["epoch"] == 1 and kept["best_miou"] == best["best_miou"]
    assert load_checkpoint(run / "last.pt")["epoch"] == 2
    # resuming against another validation split is refused: best.pt compares epochs on one split
    with pytest.raises(CheckpointError, match="limit_val"):
        train(_cfg(tmp_path, "run", epochs=3, resume=True, limit_val=2), train_set=tr, val_set=va)


def test_an_epoch_resumed_mid_way_logs_the_means_of_all_its_steps(tmp_path):
    """A stop in the middle of an epoch (here --max-steps 1 of 2) keeps the epoch's loss sums in
    last.pt: the resumed epoch's logged losses equal an uninterrupted run's, not the mean of the
    steps after the resume alone."""
    from grt.train import train

    tr, va = _Clouds(8, seed=1), _Clouds(3, seed=2)
    train(_cfg(tmp_path, "full", epochs=1), train_set=tr, val_set=va)
    train(_cfg(tmp_path, "cut", epochs=1, max_steps=1), train_set=tr, val_set=va)
    ck = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert ck["step_in_epoch"] == 1 and len(ck["epoch_sums"]) == 4 and ck["epoch_sums"][3] == 1
    train(_cfg(tmp_path, "cut", epochs=1, resume=True), train_set=tr, val_set=va)
    full, cut = ([json.loads(line) for line in (tmp_path / run / "log.jsonl").read_text().splitlines()]
                 for run in ("full", "cut"))
    assert [r["epoch"] for r in cut] == [1]
    for key in ("loss", "lovasz", "ce"):
        assert cut[0][key] == pytest.approx(full[0][key], rel=1e-6), key


def test_demo_regenerates_data_made_with_other_settings(tmp_path, capsys, monkeypatch):
    """`grt demo` reuses its synthetic data only when the tree's record says it was made with the
    --sequences and --seed asked for; other settings (or no record) are generated over."""
    import grt.train
    from grt.data import synthetic

    calls = []

    def fake_generate(out_dir, sequences, seed, **kw):
        calls.append((sequences, seed))
        data = Path(out_dir) / "data"
        data.mkdir(parents=True, exist_ok=True)
        (data / "sequences.json").write_text("{}")
        (data / synthetic.GENERATION_RECORD).write_text(json.dumps(synthetic.generation_settings(sequences, seed)))

    class Stop(Exception):
        pass

    def stop_training(cfg):
        raise Stop

    monkeypatch.setattr(synthetic, "generate", fake_generate)
    monkeypatch.setattr(grt.train, "train", stop_training)
    out = tmp_path / "demo"

    def demo(*flags):
        with pytest.raises(Stop):
            _main(capsys, "demo", "--out", str(out), *flags)
        return capsys.readouterr().out

    assert "generating 3 synthetic" in demo("--sequences", "3") and calls == [(3, 0)]
    assert "reusing" in demo("--sequences", "3") and calls == [(3, 0)]
    printed = demo("--sequences", "3", "--seed", "5")
    assert "made with 3 sequences, seed 0" in printed and calls == [(3, 0), (3, 5)]
    assert "reusing" in demo("--sequences", "3", "--seed", "5") and len(calls) == 2
    (out / "synthetic" / "data" / synthetic.GENERATION_RECORD).unlink()  # a tree made before the record
    assert "unrecorded settings" in demo("--sequences", "3", "--seed", "5") and len(calls) == 3


def test_generate_records_its_settings(tmp_path):
    from grt.data import synthetic

    synthetic.generate(tmp_path, sequences=2, seed=4, duration=1.0, effects=synthetic.Effects(ghosts=False))
    rec = synthetic.read_generation_settings(tmp_path)
    assert rec == synthetic.generation_settings(2, 4, 1.0, synthetic.Effects(ghosts=False))
    assert rec["effects"]["ghosts"] is False and rec["seed"] == 4
    assert rec != synthetic.generation_settings(2, 4, 1.0)
    (tmp_path / "data" / synthetic.GENERATION_RECORD).write_text("{not json")
    assert synthetic.read_generation_settings(tmp_path) is None


def test_synth_refuses_to_write_over_a_data_set_it_did_not_make(tmp_path, capsys):
    """`grt synth --out` on a RadarScenes tree without the generator's record (the real data set,
    say) is one error line and leaves the files as they were; --overwrite writes over it, and a
    tree grt synth made is written over without it.  Bad --seed / --workers name the option."""
    root = tmp_path / "real"
    (root / "data").mkdir(parents=True)
    (root / "data" / "sequences.json").write_text('{"sequences": {}}')
    args = ["synth", "--out", str(root), "--sequences", "1", "--duration", "1", "--workers", "1"]
    rc, out, err = _main(capsys, *args)
    assert rc == 2 and "grt synth: error: out_dir=" in err and "did not make" in err and "--overwrite" in err
    assert (root / "data" / "sequences.json").read_text() == '{"sequences": {}}'
    assert list((root / "data").iterdir()) == [root / "data" / "sequences.json"]
    rc, _, _ = _main(capsys, *args, "--overwrite")
    assert rc == 0 and (root / "data" / "synthetic.json").is_file()
    rc, _, _ = _main(capsys, *args, "--seed", "3")  # its own tree now
    assert rc == 0 and json.loads((root / "data" / "synthetic.json").read_text())["seed"] == 3
    for flag, value in (("--seed", "-5"), ("--workers", "0"), ("--sequences", "0")):
        with pytest.raises(SystemExit):
            _main(capsys, "synth", "--out", str(tmp_path / "x"), flag, value)
        assert f"argument {flag}: expected an integer >= " in capsys.readouterr().err
    from grt.data import synthetic
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        synthetic.generate(tmp_path / "y", sequences=1, seed=-1)


def test_cli_eval_and_predict_check_out_before_the_work(tmp_path, capsys):
    """An --out that cannot be written is one error line naming --out, before the checkpoint is
    read or a cloud evaluated (it was found only when the results were written)."""
    root = tmp_path / "rs"
    (root / "data").mkdir(parents=True)
    (root / "data" / "sequences.json").write_text('{"sequences": {}}')
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for cmd, out in (("eval", a_file), ("predict", a_file), ("eval", a_file / "sub")):
        rc, _, err = _main(capsys, cmd, "--data", str(root), "--checkpoint", str(tmp_path / "missing.pt"),
                           "--out", str(out))
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1, err
        assert lines[0].startswith(f"grt {cmd}: error: --out {str(out)!r}: cannot write there"), err
    assert a_file.read_text() == "x" and not list(tmp_path.glob("**/.grt-write-check-*"))


def test_amp_run_validates_in_float32_like_grt_eval(tmp_path, monkeypatch):
    """--amp trains under autocast, but the validation forward stays float32 (docs/model.md): the
    logged val mIoU and F1 are grt eval's numbers for best.pt, on which best.pt is chosen."""
    from grt.checkpoint import load_model
    from grt.data import IGNORE_INDEX
    from grt.evaluate import evaluate_model
    from grt.runs import make_loader
    import grt.train
    from grt.train import train

    seen = []

    def spy(*args, **kwargs):  # the validation forward's autocast dtype
        seen.append(kwargs.get("amp_dtype"))
        return evaluate_model(*args, **kwargs)

    monkeypatch.setattr(grt.train, "evaluate_model", spy)
    tr, va = _Clouds(8, seed=1, points=24), _Clouds(4, seed=2, points=24)
    res = train(_cfg(tmp_path, "amp", epochs=1, amp=True, amp_dtype="bf16"), train_set=tr, val_set=va)
    assert seen == [None] and res.epochs_done == 1
    log = [json.loads(line) for line in (tmp_path / "amp" / "log.jsonl").read_text().splitlines()]
    model, state = load_model(tmp_path / "amp" / "best.pt", "cpu")
    loader = make_loader(va, 4, workers=0)
    want = evaluate_model(model, loader, num_classes=6, device="cpu", ignore_index=IGNORE_INDEX).compute(
        list(state["class_names"]))
    assert log[-1]["val_miou"] == want["miou"] and log[-1]["val_f1"] == want["f1"], (log[-1], want)


def test_validation_without_a_labelled_point_keeps_best_and_a_strict_log(tmp_path, capsys):
    """A validation split whose every label is ignored has no mIoU: best.pt follows the last
    epoch (it was never written), with a warning, and log.jsonl holds null, not a bare NaN."""
    from grt.train import train

    tr, va = _Clouds(8, seed=1, points=24), _Clouds(4, seed=2, points=24)
    for item in va.items:
        item["labels"] = np.full_like(item["labels"], -100)
    cfg = _cfg(tmp_path, "unlabelled", epochs=2, quiet=False)
    train(cfg, train_set=tr, val_set=va)
    assert (tmp_path / "unlabelled" / "best.pt").is_file()
    assert load_checkpoint(tmp_path / "unlabelled" / "best.pt")["epoch"] == 2
    text = (tmp_path / "unlabelled" / "log.jsonl").read_text()
    lines = [json.loads(line, parse_constant=lambda c: pytest.fail(f"bare {c} in log.jsonl")) for line in
             text.splitlines()]
    assert len(lines) == 2 and all(r["val_miou"] is None for r in lines)
    out = capsys.readouterr()
    assert (out.out + out.err).count("has no labelled point") == 1
