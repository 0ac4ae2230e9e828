"""Tests of grt.nn: GTL, GTB, ADS, AUS and the Gaussian Radar Transformer.

Runs on the CPU kernels (fused ops) and checks them against the same network
under ``grt.ops.use_reference()``; the per-module oracles below loop over
clouds in Python on purpose (the modules themselves must not).
"""

from __future__ import annotations

import math
import os

import pytest
import torch
from torch import nn
import torch.nn.functional as F

import grt
from grt import ops
from grt.nn import (
    TABLE_II,
    AttentiveDownsampling,
    AttentiveUpsampling,
    GaussianRadarTransformer,
    GaussianTransformerBlock,
    GaussianTransformerLayer,
    segment_softmax,
)
from grt.packed import batch_from_offsets as cloud_ids

from conftest import DEVICES, requires_cuda, same_up_to_summation_order

SMALL = (8, 16, 16, 24, 32)  # narrow widths: same topology, faster tests


def make_batch(sizes, point_dim=2, channels=4, seed=0, dtype=torch.float32, offset_dtype=torch.int64):
    """Packed random clouds of the given sizes (radar-like spread: tens of metres)."""
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    points = (torch.rand(n, point_dim, generator=g, dtype=torch.float64) * 80 - 40).to(dtype)
    features = torch.randn(n, channels, generator=g, dtype=torch.float64).to(dtype)
    offset = torch.cumsum(torch.tensor(sizes, dtype=torch.int64), 0).to(offset_dtype)
    return points, features, offset


def bounds(offset):
    starts = [0] + offset.tolist()[:-1]
    return list(zip(starts, offset.tolist()))


def seeded(module_fn, seed=0):
    torch.manual_seed(seed)
    return module_fn()


# ----------------------------------------------------------------------------- segment ops


@pytest.mark.parametrize("three_d", [False, True])
def test_segment_softmax_matches_per_cloud_softmax(three_d):
    sizes = [4, 0, 1, 7]
    offset = torch.cumsum(torch.tensor(sizes), 0)
    n, k, c = sum(sizes), 3, 5
    g = torch.Generator().manual_seed(1)
    scores = torch.randn((n, k, c) if three_d else (n, c), generator=g, dtype=torch.float64) * 30
    mask = torch.rand(n, k, generator=g) > 0.3 if three_d else None
    if three_d:
        mask[:, 0] = True
    out = segment_softmax(scores, cloud_ids(offset, n), len(sizes), mask=mask)
    assert out.shape == scores.shape
    for lo, hi in bounds(offset):
        if lo == hi:
            continue
        s = scores[lo:hi]
        if three_d:
            s = s.masked_fill(~mask[lo:hi, :, None], float("-inf")).reshape(-1, c)
        ref = torch.softmax(s, dim=0)
        got = out[lo:hi].reshape(-1, c)
        torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(got.sum(0), torch.ones(c, dtype=torch.float64))


def test_segment_softmax_mean_one():
    offset = torch.tensor([2, 2, 5])
    ids = cloud_ids(offset, 5)
    scores = torch.randn(5, 3, 4, dtype=torch.float64)
    mask = torch.tensor([[True, False, False], [True, True, False], [True, True, True],
                         [True, False, True], [True, True, False]])
    w = segment_softmax(scores, ids, 3, mask=mask, mean_one=True)
    plain = segment_softmax(scores, ids, 3, mask=mask)
    torch.testing.assert_close(w[:2], plain[:2] * 3)  # cloud 0 has 3 valid pairs
    torch.testing.assert_close(w[2:], plain[2:] * 7)  # cloud 2 has 7
    w2 = segment_softmax(scores[:, 0], ids, 3, mean_one=True)
    torch.testing.assert_close(w2[2:].mean(0), torch.ones(4, dtype=torch.float64))


def test_segment_softmax_all_masked_segment_is_zero():
    scores = torch.randn(4, 2, 3)
    mask = torch.tensor([[True, True], [False, False], [False, False], [True, False]])
    w = segment_softmax(scores, cloud_ids(torch.tensor([1, 3, 4]), 4), 3, mask=mask)
    assert torch.isfinite(w).all() and (w[1:3] == 0).all()
    torch.testing.assert_close(w[0].sum(0), torch.ones(3))
    torch.testing.assert_close(w[3, 0], torch.ones(3))


@pytest.mark.parametrize("mean_one", [False, True])
def test_segment_softmax_gradient(mean_one):
    offset = torch.tensor([3, 5])
    scores = torch.randn(5, 2, 3, dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([[True, False], [True, True], [True, False], [True, True], [True, False]])
    fn = lambda s: segment_softmax(s, cloud_ids(offset, 5), 2, mask=mask, mean_one=mean_one)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (scores,))


@pytest.mark.parametrize("case", ["2d", "3d", "3d_masked", "3d_all_masked", "empty"])
@pytest.mark.parametrize("mean_one", [False, True])
def test_segment_softmax_one_segment_matches_general_path(case, mean_one):
    """One segment takes plain reductions; the same cloud beside an empty one takes the scatter path."""
    g = torch.Generator().manual_seed(3)
    n = 0 if case == "empty" else 7
    scores = torch.randn((n, 5) if case == "2d" else (n, 3, 5), generator=g, dtype=torch.float64) * 20
    scores.requires_grad_(True)
    mask = None
    if case.endswith("masked") or case == "empty":
        mask = torch.rand(n, 3, generator=g) > 0.4
        mask[:, 0] = case != "3d_all_masked"
        if case == "3d_all_masked":
            mask[:] = False
    one = segment_softmax(scores, None, 1, mask=mask, mean_one=mean_one)
    general = segment_softmax(scores, torch.zeros(n, dtype=torch.int64), 2, mask=mask, mean_one=mean_one)
    assert one.shape == scores.shape and torch.isfinite(one).all()
    torch.testing.assert_close(one, general, rtol=1e-12, atol=1e-12)
    if case == "3d_all_masked":
        assert (one == 0).all()
    if n:
        w = torch.randn(scores.shape, generator=g, dtype=torch.float64)
        (g_one,) = torch.autograd.grad((one * w).sum(), scores)
        (g_general,) = torch.autograd.grad((general * w).sum(), scores)
        torch.testing.assert_close(g_one, g_general, rtol=1e-10, atol=1e-12)


def test_segment_softmax_one_segment_keeps_nan_and_checks_ids():
    scores = torch.randn(4, 3)
    scores[2, 1] = float("nan")
    w = segment_softmax(scores, None, 1)
    assert torch.isnan(w[:, 1]).all() and torch.isfinite(w[:, [0, 2]]).all()  # one NaN spoils its channel
    with pytest.raises(ValueError, match="ids may be None only for one segment"):
        segment_softmax(scores, None, 2)
    with pytest.raises(ValueError, match="mask is only for"):
        segment_softmax(scores, None, 1, mask=torch.ones(4, 3, dtype=torch.bool))


# ----------------------------------------------------------------------------- GTL / GTB


@pytest.mark.parametrize("point_dim", [2, 3])
@pytest.mark.parametrize("mode", ["gaussian", "softmax"])
def test_gtl_matches_formula(point_dim, mode):
    """GTL == the paper's formula written out per point, over the kNN of its own cloud."""
    points, features, offset = make_batch([9, 4, 13], point_dim=point_dim, channels=6, seed=2)
    layer = seeded(lambda: GaussianTransformerLayer(6, num_neighbors=5, mode=mode, point_dim=point_dim))
    out = layer(points, features, offset)
    assert out.shape == (26, 6)
    q, k, v = layer.to_qkv(features).chunk(3, dim=-1)
    for lo, hi in bounds(offset):
        for i in range(lo, hi):
            d2 = ((points[lo:hi] - points[i]) ** 2).sum(-1)
            nb = lo + torch.argsort(d2, stable=True)[: min(5, hi - lo)]
            pe = layer.pos_enc(points[i] - points[nb])
            z = q[i] - k[nb] + pe
            a = torch.exp(-z * z / 2) if mode == "gaussian" else torch.softmax(z, dim=0)
            ref = (a * (v[nb] + pe)).sum(0)
            torch.testing.assert_close(out[i], ref, rtol=1e-4, atol=1e-5)


def test_gtl_padding_neighbours_take_no_part():
    """A cloud smaller than k: the -1 padded neighbours change nothing."""
    points, features, offset = make_batch([5], channels=8, seed=3)
    big = seeded(lambda: GaussianTransformerLayer(8, num_neighbors=16))
    small = GaussianTransformerLayer(8, num_neighbors=5)
    small.load_state_dict(big.state_dict())
    assert (big.neighbors(points, offset) == -1).any()
    out_big, out_small = big(points, features, offset), small(points, features, offset)
    torch.testing.assert_close(out_big, out_small)
    # the padding pairs' positional encodings (finite, unmasked) get no gradient either
    out_big.square().sum().backward()
    out_small.square().sum().backward()
    for (name, a), b in zip(big.named_parameters(), small.parameters()):
        torch.testing.assert_close(a.grad, b.grad, msg=lambda m: f"{name}: {m}")


def test_gtb_shared_neighbors_and_relative_positions_change_nothing():
    """A block given the kNN index and its relative positions (as the network shares them between the
    encoder and decoder blocks of a level) computes what it computes alone, gradients included;
    a relative tensor of the wrong shape or without neighbors is refused."""
    from grt.packed import relative_positions

    points, features, offset = make_batch([30, 3, 12], channels=8, seed=21)
    block = seeded(lambda: GaussianTransformerBlock(8, num_neighbors=6))
    idx = block.neighbors(points, offset)
    rel = relative_positions(points, points, idx)
    alone = block(points, features, offset)
    grads = torch.autograd.grad(alone.square().sum(), list(block.parameters()))
    shared = block(points, features, offset, idx, check_neighbors=False, relative=rel)
    torch.testing.assert_close(shared, alone, rtol=0, atol=0)
    for a, b in zip(torch.autograd.grad(shared.square().sum(), list(block.parameters())), grads):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="relative must be"):
        block(points, features, offset, idx, relative=rel[:, :3])
    with pytest.raises(ValueError, match="needs neighbors"):
        block(points, features, offset, relative=rel)
    with pytest.raises(ValueError, match="relative must be"):
        block(points, features, offset, idx, relative=idx.unsqueeze(-1).expand(-1, -1, 2))


def test_gtl_rejects_bad_input():
    layer = GaussianTransformerLayer(8)
    points, features, offset = make_batch([5], channels=8)
    with pytest.raises(ValueError, match="point_dim"):
        layer(torch.cat([points, points[:, :1]], 1), features, offset)
    with pytest.raises(ValueError, match="channels"):
        layer(points, features[:, :4], offset)
    with pytest.raises(ValueError, match="offset"):
        layer(points, features, offset.float())
    with pytest.raises(ValueError, match="D >= 2"):
        layer(points[:, :1], features, offset)
    for dtype in (torch.float16, torch.bfloat16, torch.int64):  # named at the layer, not inside knn
        with pytest.raises(TypeError, match=f"^GaussianTransformerLayer: points must be float32 or float64, got "
                                            f"{dtype}"):
            layer(points.to(dtype), features, offset)
    with pytest.raises(ValueError, match="mode"):
        GaussianTransformerLayer(8, mode="cosine")
    with pytest.raises(ValueError, match="neighbors"):
        layer(points, features, offset, neighbors=torch.zeros(5, 3, dtype=torch.int32))


def test_modules_name_bad_widths_and_feature_dtypes():
    for make, arg, bad in ((lambda v: GaussianTransformerLayer(v), "dim", 8.0),
                           (lambda v: GaussianTransformerBlock(v), "dim", True),
                           (lambda v: AttentiveDownsampling(8, v), "out_dim", 16.5),
                           (lambda v: AttentiveUpsampling(8, v, 8), "skip_dim", torch.tensor(4))):
        with pytest.raises(TypeError, match=f": {arg} must be an int, got"):
            make(bad)
        with pytest.raises(ValueError, match=f": {arg} must be >= 1, got 0"):
            make(0)
    with pytest.raises(ValueError, match="AttentiveUpsampling: point_dim must be >= 2, got 1"):
        AttentiveUpsampling(8, 8, 8, point_dim=1)
    for bad, kind in (("0.5", TypeError), (None, TypeError), (True, TypeError), (float("nan"), ValueError), (2, ValueError)):
        with pytest.raises(kind, match="^AttentiveDownsampling: ratio must be"):
            AttentiveDownsampling(8, 8, ratio=bad)
    points, features, offset = make_batch([12, 20], channels=8)
    modules = {"GaussianTransformerLayer": GaussianTransformerLayer(8), "GaussianTransformerBlock":
               GaussianTransformerBlock(8), "AttentiveDownsampling": AttentiveDownsampling(8, 16)}
    for name, module in modules.items():
        with pytest.raises(TypeError, match=f"^{name}: features has dtype torch.float64 but the module's "
                                            f"parameters are torch.float32"):
            module(points, features.double(), offset)
        # the points may have either float dtype; features of the parameters' dtype run
        out = module(points.double(), features, offset)
        assert (out[1] if isinstance(out, tuple) else out).dtype == torch.float32  # ADS: (points, features, offset)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # autocast casts for the layers, except float64
            module(points, features.bfloat16(), offset)
            with pytest.raises(TypeError, match=f"^{name}: features has dtype torch.float64"):
                module(points, features.double(), offset)
    up = AttentiveUpsampling(8, 4, 16)
    coarse, coarse_offset = points[[0, 1, 12, 13]], torch.tensor([2, 4])
    with pytest.raises(TypeError, match="^AttentiveUpsampling: fine_features has dtype torch.float16"):
        up(coarse, torch.randn(4, 8), coarse_offset, points, features[:, :4].half(), offset)
    net = GaussianRadarTransformer(in_channels=8, num_classes=3)
    with pytest.raises(TypeError, match="^GaussianRadarTransformer: features has dtype torch.float64"):
        net(points, features.double(), offset)
    with pytest.raises(TypeError, match="^GaussianRadarTransformer: num_samples must be a sequence of 4 ints"):
        net(points, features, offset, num_samples="abcd")


@pytest.mark.parametrize("point_dim", [2, 3])
def test_gtb_residual_shape_and_grad(point_dim):
    points, features, offset = make_batch([30, 0, 7], point_dim=point_dim, channels=16)
    block = seeded(lambda: GaussianTransformerBlock(16, point_dim=point_dim))
    features.requires_grad_(True)
    out = block(points, features, offset)
    assert out.shape == features.shape
    out.square().sum().backward()
    assert torch.isfinite(features.grad).all()
    for name, p in block.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    # the residual branch is not the identity
    assert not torch.allclose(out, features)


# ----------------------------------------------------------------------------- ADS


@pytest.mark.parametrize("point_dim", [2, 3])
def test_ads_matches_formula(point_dim):
    sizes = [12, 0, 5, 20]
    points, features, offset = make_batch(sizes, point_dim=point_dim, channels=6, seed=4)
    ads = seeded(lambda: AttentiveDownsampling(6, 10, num_neighbors=9, point_dim=point_dim))
    new_points, out, new_offset = ads(points, features, offset)
    assert new_offset.tolist() == [6, 6, 9, 19]
    assert new_points.shape == (19, point_dim) and out.shape == (19, 10)
    scores = ads.score(torch.cat([features, points], -1))
    new_bounds = bounds(new_offset)
    for (lo, hi), (nlo, nhi) in zip(bounds(offset), new_bounds):
        if lo == hi:
            assert nlo == nhi
            continue
        # softmax over the whole cloud, per channel, scaled to average 1
        a = torch.softmax(scores[lo:hi], dim=0) * (hi - lo)
        for i in range(nlo, nhi):
            # the centre is a point of the same cloud
            assert ((points[lo:hi] - new_points[i]).abs().sum(-1) == 0).any()
            d2 = ((points[lo:hi] - new_points[i]) ** 2).sum(-1)
            nb = torch.argsort(d2, stable=True)[: min(9, hi - lo)]
            y = (a[nb] * features[lo:hi][nb]).sum(0)
            torch.testing.assert_close(out[i], ads.proj(y), rtol=1e-4, atol=1e-5)


def test_ads_maxpool_matches_formula():
    points, features, offset = make_batch([7, 11], channels=5, seed=5)
    ads = seeded(lambda: AttentiveDownsampling(5, 8, num_neighbors=4, mode="maxpool"))
    new_points, out, new_offset = ads(points, features, offset)
    for (lo, hi), (nlo, nhi) in zip(bounds(offset), bounds(new_offset)):
        for i in range(nlo, nhi):
            d2 = ((points[lo:hi] - new_points[i]) ** 2).sum(-1)
            nb = lo + torch.argsort(d2, stable=True)[:4]
            h = ads.proj(torch.cat([points[nb] - new_points[i], features[nb]], -1))
            torch.testing.assert_close(out[i], h.amax(0), rtol=1e-4, atol=1e-5)


def test_ads_known_sample_count_and_errors():
    points, features, offset = make_batch([9, 3], channels=4)
    ads = seeded(lambda: AttentiveDownsampling(4, 8))
    p1, x1, o1 = ads(points, features, offset)
    p2, x2, o2 = ads(points, features, offset, new_offset=ops.sample_offsets(offset, 0.5), num_samples=7)
    assert o1.tolist() == o2.tolist() == [5, 7]
    torch.testing.assert_close(x1, x2)
    with pytest.raises(ValueError, match="ratio"):
        AttentiveDownsampling(4, 8, ratio=0.0)
    with pytest.raises(ValueError, match="mode"):
        AttentiveDownsampling(4, 8, mode="avgpool")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mode", ["attentive", "maxpool"])
def test_ads_given_self_knn_is_its_own_knn_bit_for_bit(mode, device):
    """The first k columns of the points' self-kNN (k2 >= k) at the centres are the centres' kNN:
    the same output bit for bit, on clouds smaller than k and k2, with duplicate points (ties)."""
    points, features, offset = make_batch([40, 5, 0, 12, 1, 23], channels=6, seed=7)
    points[3:9] = points[2]  # ties: equal distances go to the lower row in both indexes
    points, features, offset = points.to(device), features.to(device), offset.to(device)
    ads = seeded(lambda: AttentiveDownsampling(6, 10, num_neighbors=9, mode=mode)).to(device)
    new_offset = ops.sample_offsets(offset, 0.5)
    rows = ops.fps(points, offset, new_offset)
    own, _ = ops.knn(points[rows], new_offset, points, offset, 9)
    # on CUDA the softmax twin sums with atomics: outputs equal up to their order there
    same = (lambda a, b: torch.equal(a, b)) if device == "cpu" else \
        (lambda a, b: torch.allclose(a, b, rtol=1e-5, atol=1e-6))
    want = ads(points, features, offset, new_offset=new_offset)
    for k2 in (9, 16):
        self_knn, _ = ops.knn(points, offset, points, offset, k2)
        assert torch.equal(self_knn[rows, :9], own)
        got = ads(points, features, offset, new_offset=new_offset, neighbors=self_knn)
        assert all(same(a, b) for a, b in zip(got, want))
    with pytest.raises(ValueError, match="fewer than num_neighbors=9"):
        ads(points, features, offset, neighbors=self_knn[:, :8])
    with pytest.raises(ValueError, match="neighbors must be an"):
        ads(points, features, offset, neighbors=self_knn[:-1])
    # the centres' rows given (FPS skipped): the same output; a malformed index names the argument
    got = ads(points, features, offset, new_offset=new_offset, num_samples=rows.shape[0], sample_idx=rows)
    assert all(same(a, b) for a, b in zip(got, want))
    for bad in (rows.int(), rows[:-1], rows[:, None]):
        with pytest.raises(ValueError, match="sample_idx must be the"):
            ads(points, features, offset, new_offset=new_offset, num_samples=rows.shape[0], sample_idx=bad)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("ads", [True, False])
def test_model_reuses_the_level_knn_and_fps_for_downsampling(ads, device, monkeypatch):
    """The network hands each level's self-kNN to its ADS, and from the second ADS on the centres
    (the first rows of every cloud: an FPS sample is its own FPS): 4 kNN and 3 FPS calls fewer per
    forward for the paper's config, the same logits and gradients as when every ADS runs its own."""
    points, features, offset = [t.to(device) for t in make_batch([300, 12, 0, 57, 1], seed=12)]
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL, ads=ads)).to(device)
    calls = {"knn": 0, "fps": 0}
    for op in calls:
        monkeypatch.setattr(ops, op, lambda *a, _op=getattr(ops, op), _name=op, **kw:
                            calls.__setitem__(_name, calls[_name] + 1) or _op(*a, **kw))
    logits = model(points, features, offset)
    grads = torch.autograd.grad(logits.square().sum(), list(model.parameters()))
    reusing = dict(calls)
    areas = AttentiveDownsampling._areas  # the local areas of the network's ADS: without the reused rows
    monkeypatch.setattr(AttentiveDownsampling, "_areas",
                        lambda self, p, o, new_o, m, sample_idx, neighbors, check: areas(self, p, o, new_o, m, None,
                                                                                         None, check))
    calls.update(knn=0, fps=0)
    want = model(points, features, offset)
    want_grads = torch.autograd.grad(want.square().sum(), list(model.parameters()))
    stages = len(SMALL) - 1
    assert reusing == {"knn": 2 * stages + 1, "fps": 1} and calls == {"knn": 3 * stages + 1, "fps": stages}
    # bit for bit on the CPU; on CUDA, sums with atomics (the backwards' index_add and attention
    # gradients) are equal up to their order
    for g, w in zip([logits, *grads], [want, *want_grads]):
        assert torch.equal(g, w) if device == "cpu" else same_up_to_summation_order(g, w)
    # GTBs with fewer neighbours than the ADS: each ADS runs its own kNN
    monkeypatch.setattr(AttentiveDownsampling, "_areas", areas)
    narrow = seeded(lambda: GaussianRadarTransformer(widths=SMALL, ads=ads, num_neighbors=4)).to(device)
    calls.update(knn=0, fps=0)
    narrow(points, features, offset)
    assert calls == {"knn": 3 * stages + 1, "fps": 1}


# ----------------------------------------------------------------------------- size buckets


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("ads", [True, False])
def test_padded_bucket_keeps_the_real_clouds_logits_and_gradients(ads, device):
    """pad_to_bucket appends one filler cloud; given its level_offsets and num_samples, the real
    clouds' logits are those of the unpadded batch (bit for bit on the CPU) and a loss that
    ignores the filler's labels has the same gradients."""
    points, features, offset = make_batch([300, 12, 0, 57, 1, 33], seed=21)
    labels = torch.randint(0, 6, (points.shape[0],), generator=torch.Generator().manual_seed(3))
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL, ads=ads)).to(device)
    n = points.shape[0]
    pad = model.pad_to_bucket(points, features, offset, n + model.bucket_padding(6) + 5, labels=labels)
    assert pad["points"].shape[0] == n + model.bucket_padding(6) + 5 and pad["offset"].shape == (7,)
    assert pad["labels"][n:].eq(-100).all() and torch.equal(pad["labels"][:n], labels)
    dev = {k: v.to(device) for k, v in pad.items() if isinstance(v, torch.Tensor)}
    levels = [o.to(device) for o in pad["level_offsets"]]
    points, features, offset, labels = (t.to(device) for t in (points, features, offset, labels))
    want = model(points, features, offset)
    got = model(dev["points"], dev["features"], dev["offset"], num_samples=pad["num_samples"],
                level_offsets=levels)
    assert torch.equal(got[:n], want) if device == "cpu" else same_up_to_summation_order(got[:n], want)
    params = list(model.parameters())
    want_grads = torch.autograd.grad(F.cross_entropy(want, labels), params)
    grads = torch.autograd.grad(F.cross_entropy(got, dev["labels"], ignore_index=-100), params)
    # the filler cloud changes how sums split into blocks (segment_softmax's blocks per cloud follow
    # the mean cloud size) and, on CUDA, the order of atomic adds: equal up to that rounding
    for g, w in zip(grads, want_grads):
        assert same_up_to_summation_order(g, w), (g - w).abs().max() / w.abs().max()


def test_bucket_totals_depend_on_the_bucket_only():
    """Batches of the same cloud count padded to one bucket share every level's total, at the
    smallest padding bucket_padding allows, also for sizes where every ceil rounds up (2^L k + 1),
    single points and empty clouds; each level keeps 1..all of the filler of the level above."""
    model = GaussianRadarTransformer(widths=SMALL)
    b = 8
    bucket = 8 * 905 + model.bucket_padding(b)
    g = torch.Generator().manual_seed(4)
    batches = [[17 * 16 + 1] * b, [1] * b, [0, 1, 2, 3, 905, 905, 0, 40],
               torch.randint(0, 906, (b,), generator=g).tolist(), [905] * b]
    seen = set()
    for sizes in batches:
        points, features, offset = make_batch(sizes, seed=len(seen))
        pad = model.pad_to_bucket(points, features, offset, bucket)
        assert pad["num_samples"] == model.bucket_totals(bucket, b)
        assert [int(o[-1]) for o in pad["level_offsets"]] == pad["num_samples"]
        filler = [bucket - sum(sizes)] + [int(o[-1] - o[-2]) for o in pad["level_offsets"]]
        assert all(1 <= filler[l] <= filler[l - 1] for l in range(1, len(filler))), filler
        seen.add(tuple(pad["num_samples"]))
    assert len(seen) == 1
    # the bound is the tight one of docs: 528 filler points for 32 clouds at ratio 1/2, 4 stages
    assert GaussianRadarTransformer().bucket_padding(32) == 528


def test_pad_to_bucket_and_level_offsets_refuse_bad_input():
    model = GaussianRadarTransformer(widths=SMALL)
    points, features, offset = make_batch([30, 9], seed=5)
    with pytest.raises(ValueError, match="bucket_points=40 is too small"):
        model.pad_to_bucket(points, features, offset, 40)
    with pytest.raises(ValueError, match="labels must be"):
        model.pad_to_bucket(points, features, offset, 200, labels=torch.zeros(3, dtype=torch.long))
    levels = model.level_offsets(offset)[1:]
    with pytest.raises(ValueError, match="level_offsets must be a sequence of 4"):
        model(points, features, offset, level_offsets=levels[:2])
    with pytest.raises(ValueError, match=r"level_offsets\[1\] \(level 2\) must be a 1-D"):
        model(points, features, offset, level_offsets=[levels[0], levels[1].float(), *levels[2:]])
    grown = [levels[0], levels[0].clone(), *levels[2:]]  # level 2 keeps all of level 1, then level 3 ...
    grown[0] = torch.tensor([15, 39])  # ... cloud 1 keeps 24 of its 9 points
    with pytest.raises(ValueError, match="cloud 1 24 points of the 9"):
        model(points, features, offset, level_offsets=grown)
    emptied = [torch.tensor([15, 15]), *levels[1:]]
    with pytest.raises(ValueError, match="cloud 1 0 points of the 9"):
        model(points, features, offset, level_offsets=emptied)
    with pytest.raises(ValueError, match="must be the totals of level_offsets"):
        model(points, features, offset, level_offsets=levels, num_samples=[1, 2, 3, 4])


# ----------------------------------------------------------------------------- AUS


def _coarse_of(points, features, offset, ratio=0.5, seed=0):
    new_offset = ops.sample_offsets(offset, ratio)
    idx = ops.fps(points, offset, new_offset)
    g = torch.Generator().manual_seed(seed)
    return points[idx], torch.randn(idx.shape[0], 12, generator=g), new_offset


@pytest.mark.parametrize("point_dim", [2, 3])
def test_aus_matches_formula(point_dim):
    points, features, offset = make_batch([10, 0, 3, 17], point_dim=point_dim, channels=6, seed=6)
    cp, cf, co = _coarse_of(points, features, offset)
    aus = seeded(lambda: AttentiveUpsampling(12, 6, 7, num_neighbors=9, point_dim=point_dim))
    out = aus(cp, cf, co, points, features, offset)
    assert out.shape == (30, 7)
    skip, f = aus.skip_proj(features), aus.coarse_proj(cf)
    for (lo, hi), (clo, chi) in zip(bounds(offset), bounds(co)):
        if lo == hi:
            continue
        k = min(9, chi - clo)
        nbs, scores = [], []
        for i in range(lo, hi):
            d2 = ((cp[clo:chi] - points[i]) ** 2).sum(-1)
            nb = clo + torch.argsort(d2, stable=True)[:k]
            nbs.append(nb)
            # s_ij = W [f_j, p_i - p_j] as one FC layer on the concatenation
            w = torch.cat([aus.score_feat.weight, aus.score_pos.weight], 1)
            scores.append(torch.cat([f[nb], points[i] - cp[nb]], -1) @ w.T + aus.score_feat.bias)
        # softmax over all pairs of the cloud, per channel, scaled to average 1
        pairs = (hi - lo) * k
        a = torch.softmax(torch.stack(scores).reshape(-1, 7), dim=0).reshape(hi - lo, k, 7) * pairs
        for r, i in enumerate(range(lo, hi)):
            ref = skip[i] + aus.out_proj((a[r] * f[nbs[r]]).sum(0))
            torch.testing.assert_close(out[i], ref, rtol=1e-4, atol=1e-5)


def test_aus_interpolate_matches_formula():
    points, features, offset = make_batch([10, 6], channels=6, seed=7)
    cp, cf, co = _coarse_of(points, features, offset)
    aus = seeded(lambda: AttentiveUpsampling(12, 6, 5, mode="interpolate"))
    assert aus.num_neighbors == 3
    out = aus(cp, cf, co, points, features, offset)
    skip, f = aus.skip_proj(features), aus.coarse_proj(cf)
    for (lo, hi), (clo, chi) in zip(bounds(offset), bounds(co)):
        for i in range(lo, hi):
            d = ((cp[clo:chi] - points[i]) ** 2).sum(-1).sqrt()
            order = torch.argsort(d, stable=True)[:3]
            w = 1 / (d[order] + 1e-8)
            ref = skip[i] + (w[:, None] / w.sum() * f[clo + order]).sum(0)
            torch.testing.assert_close(out[i], ref, rtol=1e-4, atol=1e-5)


def test_aus_padding_neighbours_take_no_part():
    """Only 2 coarse points but k = 9: same as k = 2."""
    points, features, offset = make_batch([4], channels=6, seed=8)
    cp, cf, co = _coarse_of(points, features, offset)
    assert co.tolist() == [2]
    big = seeded(lambda: AttentiveUpsampling(12, 6, 5, num_neighbors=9))
    small = AttentiveUpsampling(12, 6, 5, num_neighbors=2)
    small.load_state_dict(big.state_dict())
    torch.testing.assert_close(big(cp, cf, co, points, features, offset), small(cp, cf, co, points, features, offset))


def test_aus_rejects_mismatched_clouds():
    points, features, offset = make_batch([10, 6], channels=6)
    cp, cf, co = _coarse_of(points, features, offset)
    aus = AttentiveUpsampling(12, 6, 5)
    with pytest.raises(ValueError, match="same number of clouds"):
        aus(cp, cf, co[:1], points, features, offset)
    with pytest.raises(ValueError, match="channels"):
        aus(cp, cf[:, :5], co, points, features, offset)


# ----------------------------------------------------------------------------- the network


@pytest.mark.parametrize("point_dim", [2, 3])
def test_model_shapes(point_dim):
    points, features, offset = make_batch([40, 12, 1, 0, 25], point_dim=point_dim)
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL, point_dim=point_dim))
    logits = model(points, features, offset)
    assert logits.shape == (78, 6) and logits.dtype == torch.float32
    assert torch.isfinite(logits).all()
    assert model.sample_counts(offset) == [40, 21, 12, 7]  # ceil halving per cloud, >= 1 when non-empty


def test_model_num_samples_given_or_read():
    points, features, offset = make_batch([40, 12, 0, 25])
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL))
    counts = model.sample_counts(offset)
    torch.testing.assert_close(model(points, features, offset, num_samples=counts), model(points, features, offset))
    with pytest.raises(ValueError, match="num_samples"):
        model(points, features, offset, num_samples=counts[:2])
    with pytest.raises(ValueError, match=r"num_samples \[40, .* must be the totals of the levels, \[39, "):
        model(points, features, offset, num_samples=[counts[0] + 1] + counts[1:])  # caught on the CPU, named
    for bad in (1e20, -math.inf):  # the kernels' coordinate range, named for the model's argument
        far = points.clone()
        far[3, 1] = bad
        with pytest.raises(ValueError, match="^GaussianRadarTransformer: points has a coordinate of magnitude"):
            model(far, features, offset)


@pytest.mark.parametrize("config", sorted(TABLE_II))
def test_table_ii_configurations_forward_backward(config):
    """Every Table II configuration, default widths, runs forward and backward; every parameter
    gets a finite gradient, and the configuration switches the modules it names."""
    points, features, offset = make_batch([60, 12, 0, 33], seed=9)
    points.requires_grad_()  # the points' gradient too (rows A, B: coarse points coincide with fine ones)
    model = seeded(lambda: GaussianRadarTransformer(**TABLE_II[config]))
    logits = model(points, features, offset)
    assert logits.shape == (105, 6)
    labels = torch.randint(0, 6, (105,), generator=torch.Generator().manual_seed(0))
    F.cross_entropy(logits, labels).backward()
    assert torch.isfinite(points.grad).all(), f"{config}: the points' gradient is not finite"
    for name, p in model.named_parameters():
        assert p.grad is not None, f"{config}: {name} got no gradient"
        assert torch.isfinite(p.grad).all(), f"{config}: {name} has a non-finite gradient"
    assert sum(p.grad.abs().sum() > 0 for p in model.parameters()) >= 0.9 * len(list(model.parameters()))
    cfg = TABLE_II[config]
    assert all(d.mode == ("attentive" if cfg["ads"] else "maxpool") for d in model.down)
    assert all(u.mode == ("attentive" if cfg["aus"] else "interpolate") for u in model.up)
    assert model.stem_block.attn.mode == cfg["attention"]


def test_table_ii_is_the_papers():
    assert TABLE_II == {
        "A": dict(ads=False, aus=False, attention="softmax"),
        "B": dict(ads=True, aus=False, attention="softmax"),
        "C": dict(ads=False, aus=True, attention="softmax"),
        "D": dict(ads=True, aus=True, attention="softmax"),
        "E": dict(ads=True, aus=True, attention="gaussian"),
    }


def test_config_rebuilds_the_model():
    model = GaussianRadarTransformer(in_channels=3, num_classes=4, widths=(8, 16, 32), ads=False,
                                     attention="softmax", num_neighbors=8, point_dim=3)
    cfg = model.config()
    assert cfg["in_channels"] == 3 and cfg["widths"] == (8, 16, 32) and cfg["ads"] is False
    clone = GaussianRadarTransformer(**cfg)
    clone.load_state_dict(model.state_dict())  # same parameter names and shapes
    assert clone.config() == cfg
    points, features, offset = make_batch([20, 9], point_dim=3, channels=3)
    torch.testing.assert_close(clone(points, features, offset), model(points, features, offset))


def test_default_model_is_the_papers():
    model = GaussianRadarTransformer()
    cfg = model.config()
    assert (cfg["in_channels"], cfg["num_classes"], cfg["widths"]) == (4, 6, (32, 64, 128, 256, 512))
    assert (cfg["ads"], cfg["aus"], cfg["attention"], cfg["num_neighbors"]) == (True, True, "gaussian", 16)
    assert all(d.num_neighbors == 9 for d in model.down) and all(u.num_neighbors == 9 for u in model.up)
    assert [b.attn.dim for b in model.encoder] == [64, 128, 256, 512]
    assert [b.attn.dim for b in model.decoder] == [256, 128, 64, 32]
    assert model.head[-1].out_features == 6


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("config", ["A", "E"])
def test_no_cross_cloud_leakage(config, device):
    """A cloud's logits are the same alone and inside a ragged batch (with an empty cloud)."""
    sizes = [300, 12, 0, 57, 1]
    points, features, offset = [t.to(device) for t in make_batch(sizes, seed=10)]
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL, **TABLE_II[config])).eval().to(device)
    batched = model(points, features, offset)
    for lo, hi in bounds(offset):
        if lo == hi:
            continue
        alone = model(points[lo:hi], features[lo:hi], torch.tensor([hi - lo], device=device))
        torch.testing.assert_close(batched[lo:hi], alone, rtol=1e-4, atol=1e-5)


def test_tiny_clouds():
    """A 12-point cloud reaches 1 point at N/16 (fewer than every k), alone and with a 1-point
    cloud; an all-empty batch gives empty logits."""
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL))
    for sizes in ([12], [1], [1, 12], [0, 12, 0]):
        points, features, offset = make_batch(sizes, offset_dtype=torch.int32)
        logits = model(points, features, offset)
        assert logits.shape == (sum(sizes), 6) and torch.isfinite(logits).all()
        logits.sum().backward()
    points, features, offset = make_batch([0, 0])
    assert model(points, features, offset).shape == (0, 6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("config", ["A", "E"])
def test_fused_matches_reference_ops(config, device):
    """Same network, fused kernels vs grt.ops.use_reference(): logits (float32, the training dtype)
    and every parameter gradient (float64 on the CPU; float32 on CUDA, which has no float64 attention)."""
    points, features, offset = [t.to(device) for t in make_batch([120, 12, 0, 45], seed=11)]
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL, **TABLE_II[config])).to(device)
    fused = model(points, features, offset)
    with ops.use_reference():
        ref = model(points, features, offset)
    torch.testing.assert_close(fused, ref, rtol=1e-4, atol=1e-4)

    if device == "cpu":
        model, points, features = model.double(), points.double(), features.double()
    fused = model(points, features, offset)
    grads = torch.autograd.grad(fused.square().sum(), list(model.parameters()))
    with ops.use_reference():
        ref = model(points, features, offset)
        ref_grads = torch.autograd.grad(ref.square().sum(), list(model.parameters()))
    tol = 1e-4 if device == "cpu" else 1e-3
    torch.testing.assert_close(fused, ref, rtol=1e-4, atol=1e-4)
    for (name, _), g, r in zip(model.named_parameters(), grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=tol, atol=tol, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("config", ["A", "E"])
def test_autocast_bf16_runs(config):
    """Mixed precision (CPU autocast here; CUDA autocast runs the half attention kernels):
    finite logits close to float32, finite gradients."""
    points, features, offset = make_batch([60, 12, 0, 33], seed=15)
    model = seeded(lambda: GaussianRadarTransformer(widths=(8, 16, 32), **TABLE_II[config]))
    full = model(points, features, offset)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = model(points, features, offset)
    assert half.dtype == torch.bfloat16 and torch.isfinite(half).all()
    # bf16 keeps ~3 significant digits; the Gaussian weights exp(-z^2/2) amplify the rounding of z
    err = (half.float() - full).abs()
    assert err.mean() < 0.05 * full.abs().mean() and err.max() < 0.3 * full.abs().max()
    half.float().sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def _assert_grads_close(grads, eager_grads, names):
    """float32 gradients of two orderings of the same sums agree to their rounding error.

    The tolerance is relative to the gradients' size, not absolute: against a float64 run, the float32
    gradients of the test model (``widths=(8, 16)``, 93 points) are off by up to 5e-5 of each tensor's
    largest entry (4e-3 absolute on entries of ~100: every weight gradient sums over all points and
    neighbour pairs), and a compiled graph reorders those sums, so two float32 runs may differ by twice
    that; ``1e-4 * max|g|`` per tensor covers it.  A parameter whose exact gradient is 0 (the AUS score
    bias: the cloud-wide softmax is invariant to it) carries only rounding noise of the network's
    gradient scale: the floor ``1e-6 * max`` over all tensors.
    """
    scale = max(e.abs().max().item() for e in eager_grads)
    for name, g, e in zip(names, grads, eager_grads):
        atol = 1e-4 * e.abs().max().item() + 1e-6 * scale
        torch.testing.assert_close(g, e, rtol=1e-4, atol=atol, msg=lambda m: f"{name}: {m}")


def _compile_matches_eager(model, batch, **compile_kwargs):
    """torch.compile(model) forward + backward == eager, both through the default path (one graph
    break at the host read of the sample totals) and fullgraph with ``num_samples`` given."""
    points, features, offset = batch
    counts = model.sample_counts(offset)
    names = [name for name, _ in model.named_parameters()]
    eager = model(points, features, offset)
    eager_grads = torch.autograd.grad(eager.square().sum(), list(model.parameters()))
    torch._dynamo.reset()
    for kwargs in (dict(), dict(fullgraph=True)):
        compiled = torch.compile(model, **kwargs, **compile_kwargs)
        call_kw = dict(num_samples=counts) if kwargs else {}
        out = compiled(points, features, offset, **call_kw)
        torch.testing.assert_close(out, eager, rtol=1e-4, atol=1e-5)
        grads = torch.autograd.grad(out.square().sum(), list(model.parameters()))
        _assert_grads_close(grads, eager_grads, names)


@pytest.mark.parametrize("device", DEVICES)
def test_torch_compile_agrees_with_eager(device):
    """CPU: the aot_eager backend (dynamo + AOT autograd over the ops' fake kernels and autograd);
    CUDA: inductor.  Inductor on the CPU is ``test_torch_compile_inductor_cpu`` (slow)."""
    model = seeded(lambda: GaussianRadarTransformer(widths=(8, 16))).to(device)
    batch = [t.to(device) for t in make_batch([50, 12, 0, 31], seed=12)]
    _compile_matches_eager(model, batch, backend="aot_eager" if device == "cpu" else "inductor")


@pytest.mark.parametrize("device,capture_scalars", [
    pytest.param("cpu", False, id="cpu-plain"),
    pytest.param("cpu", True, id="cpu-capture_scalar_outputs"),
    pytest.param("cuda", False, id="cuda-inductor", marks=requires_cuda),
])
def test_torch_compile_fullgraph_without_num_samples(device, capture_scalars):
    """fullgraph=True with the sample totals read inside the graph (each fps has a data-dependent
    output size, an unbacked SymInt): forward and backward as eager, with or without dynamo's
    ``capture_scalar_outputs`` (CPU: aot_eager; CUDA: inductor); a batch of other sizes runs
    through the same compiled model."""
    model = seeded(lambda: GaussianRadarTransformer(widths=(8, 16))).to(device)
    names = [name for name, _ in model.named_parameters()]
    points, features, offset = [t.to(device) for t in make_batch([50, 12, 0, 31], seed=12)]
    eager = model(points, features, offset)
    eager_grads = torch.autograd.grad(eager.square().sum(), list(model.parameters()))
    torch._dynamo.reset()
    with torch._dynamo.config.patch(capture_scalar_outputs=capture_scalars):
        compiled = torch.compile(model, fullgraph=True, backend="aot_eager" if device == "cpu" else "inductor")
        out = compiled(points, features, offset)
        torch.testing.assert_close(out, eager, rtol=1e-4, atol=1e-5)
        _assert_grads_close(torch.autograd.grad(out.square().sum(), list(model.parameters())), eager_grads, names)
        other = [t.to(device) for t in make_batch([40, 22, 7], seed=3)]
        torch.testing.assert_close(compiled(*other), model(*other), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("q", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("offset_dtype", [torch.int32, torch.int64])
def test_stacked_level_offsets_equal_chained_sample_offsets(q, offset_dtype):
    """The device path of level_offsets (all levels of a 1/q ratio in one broadcast) equals
    sample_offsets applied level by level, for empty, tiny and large clouds."""
    from grt.nn.model import stacked_level_offsets

    g = torch.Generator().manual_seed(q)
    for _ in range(50):
        sizes = torch.randint(0, 3000, (int(torch.randint(1, 7, (1,), generator=g)),), generator=g)
        sizes[torch.rand(sizes.shape, generator=g) < 0.2] = 0
        sizes[torch.rand(sizes.shape, generator=g) < 0.2] = 1
        offset = sizes.cumsum(0).to(offset_dtype)
        chained = [offset]
        for _ in range(4):
            chained.append(ops.sample_offsets(chained[-1], 1 / q))
        got = stacked_level_offsets(offset, q, 4)
        assert got.dtype == offset_dtype and got.shape == (4, sizes.numel())
        for level, (a, b) in enumerate(zip(got.unbind(0), chained[1:])):
            assert torch.equal(a, b), f"level {level + 1} of sizes {sizes.tolist()}: {a.tolist()} != {b.tolist()}"


def test_fps_fullgraph_without_num_samples_has_a_data_dependent_size():
    """grt.ops.fps without num_samples under fullgraph compile: the output length is read inside the op."""
    points, offset = make_batch([30, 0, 7, 1], seed=8)[0::2]
    new_offset = ops.sample_offsets(offset, 0.5)

    def down(points, offset, new_offset):
        idx = ops.fps(points, offset, new_offset)
        return idx, points[idx]

    torch._dynamo.reset()
    got = torch.compile(down, fullgraph=True, backend="aot_eager")(points, offset, new_offset)
    want = down(points, offset, new_offset)
    assert got[0].shape == (int(new_offset[-1]),)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("GRT_SLOW_TESTS") != "1",
                    reason="cold inductor C++ compile takes ~100 s on a 2-core machine; set GRT_SLOW_TESTS=1")
@pytest.mark.parametrize("sizes", [[50, 12, 0, 31], [64]], ids=["4-clouds", "1-cloud"])
def test_torch_compile_inductor_cpu(sizes):
    # one cloud: the per-cloud sums are plain sums (inductor fails on a scatter into one row)
    model = seeded(lambda: GaussianRadarTransformer(widths=(8, 16)))
    _compile_matches_eager(model, make_batch(sizes, seed=12))


@requires_cuda
def test_cuda_graph_capture_matches_eager():
    """With ``num_samples`` given the forward has no host sync, so it can be captured in a CUDA graph."""
    model = seeded(lambda: GaussianRadarTransformer()).cuda().eval()
    points, features, offset = [t.cuda() for t in make_batch([300, 12, 0, 90], seed=14)]
    counts = model.sample_counts(offset)
    with torch.no_grad():
        eager = model(points, features, offset)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            model(points, features, offset, num_samples=counts)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static = model(points, features, offset, num_samples=counts)
        features.mul_(0.5)  # new input in the captured buffer
        graph.replay()
        expected = model(points, features, offset)
    torch.testing.assert_close(static, expected, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(static, eager)


@pytest.mark.parametrize("config", ["A", "E"])
def test_geometry_computed_first_gives_the_lazy_logits_bit_for_bit(config, monkeypatch):
    """The side-stream schedule (grt.nn.streams) computes every positions-only item before the
    feature pass. Its CPU stand-in (no streams, the same order) gives the lazy schedule's logits
    bit for bit, with the sample counts read or given."""
    from grt.nn import streams

    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL, **TABLE_II[config])).eval()
    points, features, offset = make_batch([300, 12, 0, 90, 1], seed=21)
    counts = model.sample_counts(offset)
    with torch.no_grad():
        lazy = model(points, features, offset)
        calls = []
        monkeypatch.setattr(streams, "runs_ahead", lambda device, enabled: calls.append(device) or True)
        ahead = model(points, features, offset)
        given = model(points, features, offset, num_samples=counts)
    assert len(calls) == 2 and torch.equal(ahead, lazy) and torch.equal(given, lazy)


def test_geometry_runs_ahead_only_in_cuda_inference(monkeypatch):
    """The side stream is for CUDA tensors without autograd, and is switched on by GRT_GEOMETRY_STREAM=1."""
    from grt.nn.streams import geometry_stream_default, runs_ahead

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    with torch.no_grad():
        assert not runs_ahead(cpu, True)
        assert not runs_ahead(cuda, False)
        assert runs_ahead(cuda, True) == torch.cuda.is_available()
    with torch.inference_mode():
        assert runs_ahead(cuda, True) == torch.cuda.is_available()
    with torch.enable_grad():
        assert not runs_ahead(cuda, True)  # training: one stream
    monkeypatch.setenv("GRT_GEOMETRY_STREAM", "1")
    assert geometry_stream_default() and GaussianRadarTransformer(widths=(8, 16)).geometry_stream
    monkeypatch.delenv("GRT_GEOMETRY_STREAM")
    assert not GaussianRadarTransformer(widths=(8, 16)).geometry_stream  # off until tested on a GPU


def test_precomputed_geometry_is_checked():
    """pe given to a GTL, areas given to an ADS or AUS: a wrong shape raises an error naming it."""
    points, features, offset = make_batch([30, 9], seed=22)
    gtb = seeded(lambda: GaussianTransformerBlock(4, 8))
    idx = gtb.neighbors(points, offset)
    with pytest.raises(ValueError, match="pe must be"):
        gtb(points, features, offset, idx, pe=torch.zeros(39, 8, 5))
    with pytest.raises(ValueError, match="pe must be"):
        gtb(points, features, offset, None, pe=torch.zeros(39, 8, 4))
    rel = grt.packed.relative_positions(points, points, idx)
    pe = gtb.attn.position_encoding(rel, torch.float32)
    assert torch.equal(gtb(points, features, offset, idx, pe=pe), gtb(points, features, offset, idx))
    ads = seeded(lambda: AttentiveDownsampling(4, 8, num_neighbors=5))
    areas = ads.local_areas(points, offset)
    assert all(torch.equal(a, b) for a, b in zip(ads(points, features, offset, areas=areas),
                                                  ads(points, features, offset)))
    with pytest.raises(ValueError, match="areas must be"):
        ads(points, features, offset, areas=ads.local_areas(points, offset)._replace(idx=idx))
    coarse_p, coarse_x, coarse_o = ads(points, features, offset)
    aus = seeded(lambda: AttentiveUpsampling(8, 4, 4, num_neighbors=3))
    up = aus.local_areas(coarse_p, coarse_o, points, offset)
    assert torch.equal(aus(coarse_p, coarse_x, coarse_o, points, features, offset, areas=up),
                       aus(coarse_p, coarse_x, coarse_o, points, features, offset))
    with pytest.raises(ValueError, match="areas must be"):
        aus(coarse_p, coarse_x, coarse_o, points, features, offset, areas=up._replace(pos=None))


@requires_cuda
@pytest.mark.parametrize("config", ["A", "E"])
def test_cuda_geometry_stream_gives_the_one_stream_logits(config):
    """On CUDA in inference the positions-only work runs on a side stream (grt.nn.streams): the
    logits are those of the one-stream forward bit for bit, eagerly and replayed from a CUDA graph
    (whose capture records the two chains and their joins), run after run."""
    model = seeded(lambda: GaussianRadarTransformer(**TABLE_II[config])).cuda().eval()
    points, features, offset = [t.cuda() for t in make_batch([300, 12, 0, 90, 900, 1], seed=23)]
    counts = model.sample_counts(offset)

    def same(got, what):  # the size of a difference tells a missing wait (large) from reassociation (~1e-7)
        assert torch.equal(got, want), f"{what}: max |diff| {(got - want).abs().max().item():.3g}"

    with torch.inference_mode():
        model.geometry_stream = False
        want = model(points, features, offset, num_samples=counts)
        model.geometry_stream = True
        for i in range(3):
            same(model(points, features, offset), f"eager side-stream run {i}")
        graph, static = grt.graphs.capture(lambda: model(points, features, offset, num_samples=counts))
        for i in range(3):
            static.zero_()
            graph.replay()
            same(static, f"side-stream graph replay {i}")
        model.geometry_stream = False
        graph1, static1 = grt.graphs.capture(lambda: model(points, features, offset, num_samples=counts))
        graph1.replay()
        same(static1, "one-stream graph replay")


@requires_cuda
def test_cuda_forward_backward_bitwise_repeatable_under_deterministic_algorithms(monkeypatch):
    """Under torch.use_deterministic_algorithms(True) the CUDA forward and backward repeat bit for bit
    (index_add runs sorted, the attention backward gathers instead of using atomics)."""
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    model = seeded(lambda: GaussianRadarTransformer(widths=SMALL)).cuda()
    points, features, offset = [t.cuda() for t in make_batch([300, 12, 0, 90, 600, 1], seed=16)]
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        runs = []
        for _ in range(3):
            out = model(points, features, offset)
            runs.append([out] + list(torch.autograd.grad(out.square().sum(), list(model.parameters()))))
    finally:
        torch.use_deterministic_algorithms(previous)
    names = ["logits"] + [name for name, _ in model.named_parameters()]
    for run in runs[1:]:
        for name, a, b in zip(names, run, runs[0]):
            assert torch.equal(a, b), f"{name} differs between identical runs"


def test_gtl_drops_into_a_3d_point_model_and_trains():
    """A small 3-D segmentation model around one GTB learns a task that needs the neighbourhood:
    each point's label is whether the majority of its 8 nearest neighbours has a positive feature."""
    torch.manual_seed(0)
    sizes = [64, 48, 80]
    points, features, offset = make_batch(sizes, point_dim=3, channels=1, seed=13)
    idx, _ = ops.knn(points, offset, points, offset, 8)
    labels = ((features[idx.clamp_min(0), 0] > 0) & (idx >= 0)).sum(1).gt(4).long()

    class PointModel(nn.Module):
        def __init__(self):
            super().__init__()
            self.embed = nn.Linear(1, 16)
            self.block = GaussianTransformerBlock(16, num_neighbors=8, point_dim=3)
            self.out = nn.Linear(16, 2)

        def forward(self, p, x, o):
            return self.out(self.block(p, self.embed(x), o))

    model = PointModel()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        loss = F.cross_entropy(model(points, features, offset), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.7 * losses[0], losses
    acc = (model(points, features, offset).argmax(1) == labels).float().mean()
    assert acc > 0.75


# ----------------------------------------------------------------------------- NarrowLinear


class _MatmulShapes(torch.utils._python_dispatch.TorchDispatchMode):
    """Records the operand shapes of every mm / addmm dispatched inside the mode."""

    def __init__(self):
        super().__init__()
        self.shapes = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket in (torch.ops.aten.mm, torch.ops.aten.addmm):
            mats = [a for a in args if isinstance(a, torch.Tensor) and a.dim() == 2]
            self.shapes.append(tuple(tuple(m.shape) for m in mats[-2:]))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("lead", [(300,), (40, 7)])
def test_narrow_linear_is_nn_linear_by_grt_kernel(bias, lead):
    """NarrowLinear: nn.Linear's parameters, keys, output and gradients (to float32 rounding), on
    2-D and 3-D input, in training and inference; on the CPU it runs grt.ops.narrow_linear and
    dispatches no mm / addmm (the slow GEMMs of inner or outer size 2); over
    grt.ops.narrow.MAX_FEATURES inputs it is nn.Linear."""
    from grt.nn.linear import NarrowLinear
    from grt.ops.narrow import MAX_FEATURES

    g = torch.Generator().manual_seed(3)
    torch.manual_seed(0)
    narrow, plain = NarrowLinear(2, 24, bias=bias), nn.Linear(2, 24, bias=bias)
    plain.load_state_dict(narrow.state_dict())
    assert list(narrow.state_dict()) == list(plain.state_dict())
    x = torch.randn(*lead, 2, generator=g)
    grad = torch.randn(*lead, 24, generator=g)
    outs = []
    for module in (narrow, plain):
        with _MatmulShapes() as mode:
            y = module(x)
            y.backward(grad)
        outs.append((y.detach(), module.weight.grad, mode.shapes))
    torch.testing.assert_close(outs[0][0], outs[1][0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(outs[0][1], outs[1][1], rtol=1e-5, atol=1e-5)
    if bias:
        torch.testing.assert_close(narrow.bias.grad, plain.bias.grad, rtol=1e-5, atol=1e-5)
    assert outs[0][2] == [] and outs[1][2] != []  # no GEMM for NarrowLinear; nn.Linear's are there
    with torch.no_grad():
        torch.testing.assert_close(narrow(x), plain(x), rtol=1e-6, atol=1e-6)
    wide = NarrowLinear(MAX_FEATURES + 1, 4)
    xw = torch.randn(5, MAX_FEATURES + 1, generator=g)
    with _MatmulShapes() as mode:
        wide(xw).sum().backward()
    assert ((4, 5), (5, MAX_FEATURES + 1)) in mode.shapes


def test_network_narrow_layers_are_narrow_linear():
    """The layers fed with positions or raw features (pe first layers, AUS position scores, the
    stem) are NarrowLinear."""
    from grt.nn.linear import NarrowLinear

    model = GaussianRadarTransformer(widths=SMALL)
    narrow = {name for name, m in model.named_modules() if isinstance(m, NarrowLinear)}
    assert "stem" in narrow and "stem_block.attn.pos_enc.0" in narrow and "up.0.score_pos" in narrow
    assert len(narrow) == 1 + 9 + 4
