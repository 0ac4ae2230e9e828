"""Property-based tests of grt.ops.fps, knn and sample_offsets (hypothesis).

Ragged batches are drawn with empty and 1-point clouds, clouds with fewer
points than k, duplicate points (coordinates snapped to a coarse grid), large
coordinates (up to 1e17) and int32/int64 offsets.  The compiled CPU kernels
must agree exactly with the pure-PyTorch references of ``grt.ops.reference``;
with a GPU, the CUDA kernels must agree exactly with the CPU kernels.
Examples are derandomised, so every run draws the same batches.
"""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import grt
from grt.ops import reference as ref
from grt.ops._ref_sampling import ratio_fraction

from conftest import CUDA_READY, make_offset

SETTINGS = settings(
    max_examples=40, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)

sizes_st = st.lists(st.one_of(st.sampled_from([0, 1, 2]), st.integers(0, 40)), min_size=1, max_size=6)


@st.composite
def ragged_batches(draw, sizes=sizes_st):
    """``(points, offset)`` drawn from a seeded generator; float32/64, int32/64 offsets."""
    sizes = draw(sizes)
    dim = draw(st.sampled_from([2, 3]))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    offset_dtype = draw(st.sampled_from([torch.int32, torch.int64]))
    scale = draw(st.sampled_from([1.0, 300.0, 1e6, 1e17]))
    grid = draw(st.sampled_from([None, 0.25]))  # 0.25 of the scale: many duplicate points and ties
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    x = torch.rand(sum(sizes), dim, generator=g, dtype=torch.float64) * 2 - 1
    if grid is not None:
        x = torch.round(x / grid) * grid
    return (x * scale).to(dtype), make_offset(sizes, offset_dtype)


def _counts(offset):
    return torch.diff(offset.long(), prepend=torch.zeros(1, dtype=torch.long)).tolist()


def _on_cuda(*tensors):
    return [t.cuda() for t in tensors]


def _check_fps(points, offset, new_offset):
    idx = grt.ops.fps(points, offset, new_offset)
    assert torch.equal(idx, ref.fps(points, offset, new_offset))
    ends, nends = offset.tolist(), new_offset.tolist()
    for b, (e, ne) in enumerate(zip(ends, nends)):
        s, ns = (ends[b - 1] if b else 0), (nends[b - 1] if b else 0)
        seg = idx[ns:ne].tolist()
        assert len(set(seg)) == len(seg) and all(s <= i < e for i in seg)
        if seg:
            assert seg[0] == s
    return idx


@SETTINGS
@given(batch=ragged_batches(), ratio=st.floats(0.01, 1.0))
def test_fps_matches_reference(batch, ratio):
    points, offset = batch
    idx = _check_fps(points, offset, grt.ops.sample_offsets(offset, ratio))
    if CUDA_READY:
        new_offset = grt.ops.sample_offsets(offset, ratio)
        assert torch.equal(grt.ops.fps(*_on_cuda(points, offset, new_offset)).cpu(), idx)


@SETTINGS
@given(batch=ragged_batches(), ratios=st.lists(st.floats(0.01, 1.0), min_size=2, max_size=4),
       nan_rows=st.lists(st.integers(0, 10**6), max_size=2))
def test_fps_of_an_fps_sample_is_its_prefix(batch, ratios, nan_rows):
    """The network's levels: an FPS sample in FPS order is its own FPS, so every later level's
    centres are the first rows of each cloud (grt.packed.cloud_prefix_rows), with ties and NaN."""
    points, offset = batch
    for r in nan_rows:
        if points.shape[0]:
            points[r % points.shape[0]] = float("nan")
    new_offset = grt.ops.sample_offsets(offset, ratios[0])
    points, offset = points[grt.ops.fps(points, offset, new_offset)], new_offset
    for ratio in ratios[1:]:
        new_offset = grt.ops.sample_offsets(offset, ratio)
        m = int(new_offset[-1])
        prefix = grt.packed.cloud_prefix_rows(offset, new_offset, m)
        assert torch.equal(grt.ops.fps(points, offset, new_offset), prefix)
        assert torch.equal(ref.fps(points, offset, new_offset), prefix)
        if CUDA_READY:
            cuda_args = _on_cuda(points, offset, new_offset)
            assert torch.equal(grt.ops.fps(*cuda_args).cpu(), prefix)
            assert torch.equal(grt.packed.cloud_prefix_rows(*cuda_args[1:], m).cpu(), prefix)
        points, offset = points[prefix], new_offset


@SETTINGS
@given(batch=ragged_batches(), data=st.data(), k=st.integers(1, 20))
def test_knn_matches_reference(batch, data, k):
    ref_points, ref_offset = batch
    b = ref_offset.shape[0]
    q_sizes = data.draw(st.lists(st.integers(0, 12), min_size=b, max_size=b))
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1)))
    scale = float(ref_points.abs().max()) if ref_points.numel() else 1.0
    query = ((torch.rand(sum(q_sizes), ref_points.shape[1], generator=g, dtype=torch.float64) * 2 - 1) * scale).to(
        ref_points.dtype
    )
    query_offset = make_offset(q_sizes, ref_offset.dtype)
    idx, dist2 = grt.ops.knn(query, query_offset, ref_points, ref_offset, k)
    ridx, rdist2 = ref.knn(query, query_offset, ref_points, ref_offset, k)
    assert torch.equal(idx, ridx) and torch.equal(dist2, rdist2)
    assert torch.equal(idx >= 0, torch.isfinite(dist2))  # a real neighbour never looks like padding
    if CUDA_READY:
        gidx, gdist2 = grt.ops.knn(*_on_cuda(query, query_offset, ref_points, ref_offset), k)
        assert torch.equal(gidx.cpu(), idx) and torch.equal(gdist2.cpu(), dist2)


@SETTINGS
@given(
    sizes=st.lists(st.one_of(st.integers(0, 5000), st.integers(0, 2**40)), min_size=1, max_size=8),
    places=st.integers(1, 9),
    data=st.data(),
    offset_dtype=st.sampled_from([torch.int32, torch.int64]),
)
def test_sample_offsets_is_exact_ceil(sizes, places, data, offset_dtype):
    """Every ratio of up to nine decimal places: exactly ceil(n * ratio) for the decimal
    (int32 offsets: clouds that fit)."""
    if offset_dtype == torch.int32:
        sizes = [n % 5000 for n in sizes]
    q = 10**places
    p = data.draw(st.integers(1, q))
    ratio = float(Fraction(p, q))
    counts = _counts(grt.ops.sample_offsets(make_offset(sizes, offset_dtype), ratio))
    assert counts == [min(n, max(1, -(-n * p // q))) if n else 0 for n in sizes]


@pytest.mark.parametrize(
    "ratio, n, expect",
    [
        (0.1, 30, 3),  # 30 * 0.1 == 3.0000000000000004 in float64
        (0.1, 700, 70),  # 700 * 0.1 == 70.00000000000001
        (0.3, 10, 3),  # 10 * 0.3 == 3.0000000000000004
        (0.7, 10, 7),  # 10 * 0.7 == 7.000000000000001
        (0.35, 20, 7),
        (1 / 3, 3, 1),
        (1 / 3, 300, 100),
        (2 / 3, 3, 2),
        (0.1, 31, 4),
        (0.000001, 5, 1),  # at least one sample
        (1.0, 9, 9),
    ],
)
def test_sample_offsets_edge_cases(ratio, n, expect):
    assert grt.ops.sample_offsets(make_offset([n]), ratio).tolist() == [expect]


def test_sample_offsets_numpy_ratio():
    np = pytest.importorskip("numpy")
    off = make_offset([30, 10, 0, 1])
    for r in (np.float32(0.1), np.float64(0.1)):
        assert _counts(grt.ops.sample_offsets(off, r)) == [3, 1, 0, 1]
    assert ratio_fraction(np.float32(0.5)) == (1, 2)
    assert ratio_fraction(Fraction(1, 3)) == (1, 3)
    for bad in (True, np.bool_(True), torch.tensor(0.5), "0.5"):
        with pytest.raises(TypeError, match="ratio"):
            grt.ops.sample_offsets(off, bad)
    assert ratio_fraction(0.123456789) == (123456789, 10**9)
    assert math.isclose(float(Fraction(*ratio_fraction(0.1234567891234))), 0.1234567891234, rel_tol=1e-15)


@SETTINGS
@given(sizes=st.lists(st.integers(0, 300), min_size=0, max_size=12),
       ratio=st.sampled_from([0.5, 0.25, 0.4, 0.75, 1 / 3, 1.0]), stages=st.integers(0, 5),
       extra=st.integers(0, 40), dim=st.sampled_from([2, 3]))
def test_bucket_padding_bound_holds_for_any_ratio_and_depth(sizes, ratio, stages, extra, dim):
    """pad_to_bucket at (or above) N + bucket_padding(B): the totals are bucket_totals(bucket, B)
    for any cloud sizes, the real clouds keep sample_offsets' counts at every level, and the filler
    keeps between 1 and all of its points of the level above (the bound's derivation, for ratios
    p/q with p > 1 too)."""
    from grt.nn.model import bucket_padding, bucket_totals, pad_to_bucket

    n, b = sum(sizes), len(sizes)
    offset = torch.tensor(sizes, dtype=torch.int64).cumsum(0)
    bucket = n + bucket_padding(b, ratio, stages) + extra
    points, features = torch.rand(n, dim, dtype=torch.float64), torch.zeros(n, 4)
    pad = pad_to_bucket(points, features, offset, bucket, ratio=ratio, stages=stages)
    assert pad["num_samples"] == bucket_totals(bucket, b, ratio, stages)
    assert pad["points"].shape == (bucket, dim) and pad["offset"].tolist() == offset.tolist() + [bucket]
    real, above = offset, pad["offset"]
    for level, o in enumerate(pad["level_offsets"]):
        real = ref.sample_offsets(real, ratio)
        assert o[:-1].tolist() == real.tolist() and int(o[-1]) == pad["num_samples"][level]
        kept, had = torch.diff(o, prepend=o.new_zeros(1)), torch.diff(above, prepend=above.new_zeros(1))
        assert bool((kept <= had).all()) and bool(((kept == 0) == (had == 0)).all()), (kept, had)
        assert int(kept[-1]) >= 1  # the filler is never empty
        above = o
