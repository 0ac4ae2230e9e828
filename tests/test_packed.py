"""Tests of grt.packed: ids <-> offsets, padded <-> packed, gathers, and the module-boundary checks
(offsets as lists / numpy arrays, messages naming the user's argument, neighbours of another cloud,
an empty coarse cloud under a fine one, ``num_neighbors > MAX_K``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from grt.data import batch2offset, offset2batch
from grt.nn import AttentiveDownsampling, AttentiveUpsampling, GaussianTransformerBlock, GaussianTransformerLayer
from grt.ops.knn import MAX_K
from grt.packed import (
    batch_from_offsets,
    gather_rows,
    offsets_from_batch,
    packed_from_padded,
    padded_from_packed,
    relative_positions,
)

from conftest import make_offset


def _cloud(sizes, dim=2, channels=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = sum(sizes)
    return torch.randn(n, dim, generator=g) * 20, torch.randn(n, channels, generator=g), make_offset(sizes)


# ----------------------------------------------------------------------------- ids <-> offsets


@pytest.mark.parametrize("offset_dtype", [torch.int32, torch.int64])
def test_batch_from_offsets(offset_dtype):
    offset = torch.tensor([3, 3, 5, 9], dtype=offset_dtype)
    expected = [0, 0, 0, 2, 2, 3, 3, 3, 3]
    assert batch_from_offsets(offset, 9).tolist() == expected
    assert batch_from_offsets(offset).tolist() == expected  # N read from offset[-1]
    assert batch_from_offsets(offset).dtype == torch.int64
    assert batch_from_offsets([3, 3, 5, 9]).tolist() == expected
    assert batch_from_offsets(torch.zeros(0, dtype=offset_dtype)).shape == (0,)
    # malformed host offsets would give rows a wrong (or a B-th, non-existent) cloud: refused
    for bad, rows, match in (([3, 2, 5], None, "non-decreasing"), ([2, 5], 7, r"offset\[-1\].*N=7"),
                             ([-1, 3], None, "non-negative"), ([], 4, "empty"), ([[3, 5]], None, "1-D")):
        with pytest.raises(ValueError, match=match):
            batch_from_offsets(torch.tensor(bad, dtype=offset_dtype), rows)


def test_offsets_from_batch():
    batch = torch.tensor([0, 0, 0, 2, 2, 3, 3, 3, 3])
    assert offsets_from_batch(batch).tolist() == [3, 3, 5, 9]
    assert offsets_from_batch(batch, num_clouds=6).tolist() == [3, 3, 5, 9, 9, 9]  # trailing empty clouds
    assert offsets_from_batch(np.array([1, 1], dtype=np.int32)).tolist() == [0, 2]  # leading empty cloud
    assert offsets_from_batch([], num_clouds=2).tolist() == [0, 0]
    assert offsets_from_batch(torch.zeros(0, dtype=torch.int64)).shape == (0,)


def test_offsets_from_batch_rejects_bad_batch():
    with pytest.raises(ValueError, match="batch must be sorted"):
        offsets_from_batch(torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match="batch must hold non-negative"):
        offsets_from_batch(torch.tensor([-1, 0]))
    with pytest.raises(ValueError, match="num_clouds=2"):
        offsets_from_batch(torch.tensor([0, 2]), num_clouds=2)
    with pytest.raises(TypeError, match="batch must be an integer tensor"):
        offsets_from_batch(torch.tensor([0.0, 1.0]))
    with pytest.raises(TypeError, match="batch must hold integers"):
        offsets_from_batch([0.5, 1.0])
    with pytest.raises(ValueError, match="batch must be a 1-D"):
        offsets_from_batch(torch.zeros(2, 2, dtype=torch.int64))


def test_data_keeps_pointcept_names():
    offset = torch.tensor([2, 2, 5])
    assert offset2batch(offset).tolist() == [0, 0, 2, 2, 2]
    assert batch2offset(offset2batch(offset), 3).tolist() == offset.tolist()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=0, max_size=8), st.sampled_from([torch.int32, torch.int64]))
def test_ids_and_offsets_round_trip(sizes, dtype):
    offset = make_offset(sizes, dtype)
    batch = batch_from_offsets(offset, sum(sizes))
    assert batch.tolist() == [b for b, n in enumerate(sizes) for _ in range(n)]
    assert offsets_from_batch(batch, num_clouds=len(sizes)).tolist() == offset.tolist()


# ----------------------------------------------------------------------------- padded <-> packed


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=1, max_size=6), st.integers(0, 2))
def test_padded_and_packed_round_trip(sizes, extra):
    x, _, offset = _cloud(sizes, dim=3, seed=len(sizes))
    padded, lengths = padded_from_packed(x, offset, max_len=max(sizes) + extra, fill=-7.0)
    assert padded.shape == (len(sizes), max(sizes) + extra, 3)
    assert lengths.tolist() == sizes
    for b, (lo, n) in enumerate(zip([0] + offset.tolist()[:-1], sizes)):
        assert torch.equal(padded[b, :n], x[lo:lo + n])
        assert (padded[b, n:] == -7.0).all()
    packed, offset2 = packed_from_padded(padded, lengths)
    assert torch.equal(packed, x) and offset2.tolist() == offset.tolist()


def test_padded_conversions_defaults_gradients_and_errors():
    x, _, offset = _cloud([2, 0, 3])
    padded, lengths = padded_from_packed(x, [2, 2, 5])  # list offsets, P = the longest cloud
    assert padded.shape == (3, 3, 2) and (padded[1] == 0).all()
    x.requires_grad_(True)
    padded_from_packed(x, offset)[0].sum().backward()
    assert torch.equal(x.grad, torch.ones_like(x))
    y = torch.randn(2, 4, 5, requires_grad=True)
    packed, off = packed_from_padded(y, [1, 3])
    assert packed.shape == (4, 5) and off.tolist() == [1, 4]
    packed.sum().backward()
    assert y.grad[0, 1:].abs().sum() == 0 and (y.grad[1, :3] == 1).all()
    with pytest.raises(ValueError, match="max_len=2 is shorter than the longest cloud"):
        padded_from_packed(x, offset, max_len=2)
    with pytest.raises(ValueError, match=r"offset\[-1\] must equal the number of points N=5"):
        padded_from_packed(x, [2, 4])
    with pytest.raises(ValueError, match=r"lengths must lie in \[0, P=4\]"):
        packed_from_padded(y, [1, 5])
    with pytest.raises(ValueError, match=r"lengths must be \(2,\)"):
        packed_from_padded(y, [1])


# ----------------------------------------------------------------------------- gathers


def test_gathers_pad_with_row_zero():
    x = torch.arange(12.0).view(4, 3)
    idx = torch.tensor([[2, -1], [0, 3]])
    g = gather_rows(x, idx)
    assert g.shape == (2, 2, 3)
    assert torch.equal(g[0, 0], x[2]) and torch.equal(g[0, 1], x[0]) and torch.equal(g[1, 1], x[3])
    p = torch.tensor([[1.0, 1.0], [0.0, 2.0], [5.0, 5.0], [3.0, 0.0]])
    r = relative_positions(p[:2], p, idx)
    assert torch.equal(r[0, 0], p[0] - p[2]) and torch.equal(r[1, 1], p[1] - p[3])


# ----------------------------------------------------------------------------- module boundary


@pytest.mark.parametrize("as_user", [list, np.array, lambda o: np.array(o, dtype=np.int32)])
def test_layers_take_list_and_numpy_offsets(as_user):
    points, features, offset = _cloud([7, 0, 5])
    torch.manual_seed(0)
    gtl = GaussianTransformerLayer(4, num_neighbors=4)
    user = as_user(offset.tolist())
    torch.testing.assert_close(gtl(points, features, user), gtl(points, features, offset), rtol=0, atol=0)
    ads = AttentiveDownsampling(4, 6, num_neighbors=3)
    centres, out, new_offset = ads(points, features, user)
    assert isinstance(new_offset, torch.Tensor) and new_offset.tolist() == [4, 4, 7]
    aus = AttentiveUpsampling(6, 4, 5, num_neighbors=3)
    up = aus(centres, out, new_offset.tolist(), points, features, user)
    torch.testing.assert_close(up, aus(centres, out, new_offset, points, features, offset), rtol=0, atol=0)


def test_messages_name_the_users_argument():
    points, features, offset = _cloud([3, 2])
    gtl = GaussianTransformerLayer(4, num_neighbors=2)
    batch = torch.tensor([0, 0, 0, 1, 1])
    with pytest.raises(ValueError, match=r"GaussianTransformerLayer: offset\[-1\] must equal the number of "
                                         r"points N=5, got 1; offset looks like a per-point batch vector: "
                                         r"convert it with grt.packed.offsets_from_batch") as err:
        gtl(points, features, batch)
    assert "query_offset" not in str(err.value)
    with pytest.raises(ValueError, match="offset looks like a per-point batch vector") as err:
        gtl(points, features, batch.tolist())
    with pytest.raises(ValueError, match=r"offset must be non-decreasing .* offset\[1\] = 2 < offset\[0\] = 3"):
        gtl(points, features, [3, 2, 5])
    with pytest.raises(ValueError, match="offset is empty"):
        gtl(points, features, [])
    with pytest.raises(TypeError, match="GaussianTransformerLayer: offset must hold integers"):
        gtl(points, features, [3.0, 5.0])
    with pytest.raises(TypeError, match="offset must be a torch.Tensor, list or numpy array"):
        gtl(points, features, "3,5")
    with pytest.raises(TypeError, match="features must be a float tensor"):
        gtl(points, features.long(), offset)
    aus = AttentiveUpsampling(4, 4, 4, num_neighbors=2)
    with pytest.raises(ValueError, match=r"AttentiveUpsampling: coarse_offset\[-1\] must equal .* N=5"):
        aus(points, features, [2, 4], points, features, offset)
    with pytest.raises(ValueError, match=r"AttentiveUpsampling: fine_offset\[-1\]") as err:
        aus(points, features, offset, points, features, [2, 4])
    assert "query_offset" not in str(err.value) and "ref_offset" not in str(err.value)


def test_aus_refuses_an_empty_coarse_cloud_under_a_fine_one():
    points, features, offset = _cloud([4, 3])
    aus = AttentiveUpsampling(4, 4, 5, num_neighbors=2)
    coarse, coarse_features = points[:2], features[:2]
    with pytest.raises(ValueError, match="cloud 1 has 3 fine points but no coarse point"):
        aus(coarse, coarse_features, [2, 2], points, features, offset)
    with pytest.raises(ValueError, match="cloud 0 has 4 fine points"):
        aus(coarse, coarse_features, [0, 2], points, features, offset)
    # an empty fine cloud over an empty coarse cloud is fine
    assert aus(coarse, coarse_features, [2, 2], points[:4], features[:4], [4, 4]).shape == (4, 5)


def test_neighbors_of_another_cloud_are_refused():
    points, features, offset = _cloud([4, 3])
    torch.manual_seed(0)
    gtl = GaussianTransformerLayer(4, num_neighbors=3)
    own = gtl.neighbors(points, offset)
    torch.testing.assert_close(gtl(points, features, offset, own), gtl(points, features, offset))
    foreign = own.clone()
    foreign[5, 1] = 0  # row 5 is in cloud 1, row 0 in cloud 0
    with pytest.raises(ValueError, match=r"neighbors\[5, 1\] = 0 is a row of cloud 0, not of the query's cloud 1"):
        gtl(points, features, offset, foreign)
    out_of_range = own.clone()
    out_of_range[0, 0] = 7
    with pytest.raises(ValueError, match=r"neighbors must be -1 or a row in \[0, N=7\)"):
        gtl(points, features, offset, out_of_range)
    block = GaussianTransformerBlock(4, num_neighbors=3)
    with pytest.raises(ValueError, match="not of the query's cloud"):
        block(points, features, offset, foreign)
    # check_neighbors=False: the caller vouches for the index (e.g. straight from grt.ops.knn)
    assert gtl(points, features, offset, foreign, check_neighbors=False).shape == (7, 4)


@pytest.mark.parametrize("make", [
    lambda k: GaussianTransformerLayer(8, num_neighbors=k),
    lambda k: GaussianTransformerBlock(8, num_neighbors=k),
    lambda k: AttentiveDownsampling(8, 8, num_neighbors=k),
    lambda k: AttentiveUpsampling(8, 8, 8, num_neighbors=k),
], ids=["GTL", "GTB", "ADS", "AUS"])
def test_constructors_refuse_more_neighbours_than_knn_supports(make):
    assert make(MAX_K) is not None
    with pytest.raises(ValueError, match=rf"num_neighbors must be in \[1, {MAX_K}\]"):
        make(MAX_K + 1)
    with pytest.raises(ValueError, match="num_neighbors must be in"):
        make(0)
    with pytest.raises(TypeError, match="num_neighbors must be an int"):
        make(4.5)
    assert make(np.int64(4)) is not None  # numpy ints are ints
