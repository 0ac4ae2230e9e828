"""grt.ops.knn: against the pure-PyTorch twin, scipy's cKDTree, the padding and
tie rules of docs/ops.md, torch.compile, and every bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import grt
from grt.ops import reference as ref

from conftest import DEVICES, RAGGED_SIZES, make_offset, make_ragged, requires_cuda

DTYPES = [torch.float32, torch.float64]


def _batch(device, dtype=torch.float32, dim=2, sizes=RAGGED_SIZES, ratio=0.5, seed=0, offset_dtype=torch.int64):
    points, offset = make_ragged(sizes, dim, dtype, device, seed=seed, offset_dtype=offset_dtype)
    g = torch.Generator().manual_seed(seed + 1)
    q_sizes = [math.ceil(n * ratio) for n in sizes]
    query = ((torch.rand(sum(q_sizes), dim, generator=g, dtype=torch.float64) * 2 - 1) * 300).to(dtype=dtype, device=device)
    return query, make_offset(q_sizes, offset_dtype, device), points, offset


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("k", [1, 9, 16])
def test_knn_matches_reference(device, dtype, dim, k):
    query, qoff, points, off = _batch(device, dtype, dim, seed=k + dim)
    idx, dist2 = grt.ops.knn(query, qoff, points, off, k)
    ridx, rdist2 = ref.knn(query, qoff, points, off, k)
    assert idx.shape == (query.shape[0], k) and idx.dtype == torch.int64 and dist2.dtype == dtype
    assert torch.equal(idx, ridx)
    torch.testing.assert_close(dist2, rdist2, rtol=1e-6, atol=0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_knn_against_ckdtree(device, dtype):
    sizes = [0, 1, 5, 300, 40, 0, 700]
    k = 16
    query, qoff, points, off = _batch(device, dtype, 2, sizes=sizes, seed=11)
    idx, dist2 = grt.ops.knn(query, qoff, points, off, k)
    idx, dist2 = idx.cpu().numpy(), dist2.cpu().numpy()
    q, p = query.cpu().double().numpy(), points.cpu().double().numpy()
    qe, pe = qoff.cpu().tolist(), off.cpu().tolist()
    for b in range(len(sizes)):
        qs, rs = (qe[b - 1] if b else 0), (pe[b - 1] if b else 0)
        n = pe[b] - rs
        if qe[b] == qs:
            continue
        if n == 0:
            assert (idx[qs : qe[b]] == -1).all() and np.isinf(dist2[qs : qe[b]]).all()
            continue
        kk = min(k, n)
        d, j = cKDTree(p[rs : pe[b]]).query(q[qs : qe[b]], k=kk)
        d, j = d.reshape(-1, kk), j.reshape(-1, kk)
        np.testing.assert_allclose(dist2[qs : qe[b], :kk], d**2, rtol=1e-5, atol=1e-6)
        # the returned rows really are at the returned distances
        got = ((q[qs : qe[b], None, :] - p[idx[qs : qe[b], :kk]]) ** 2).sum(-1)
        np.testing.assert_allclose(got, d**2, rtol=1e-5, atol=1e-6)
        assert (idx[qs : qe[b], kk:] == -1).all() and np.isinf(dist2[qs : qe[b], kk:]).all()
        assert ((idx[qs : qe[b], :kk] >= rs) & (idx[qs : qe[b], :kk] < pe[b])).all()


@pytest.mark.parametrize("device", DEVICES)
def test_knn_ties_and_padding(device):
    refs = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [7.0, 7.0]], device=device)
    query = torch.tensor([[0.0, 0.0], [0.5, 0.0], [3.0, 3.0]], device=device)
    qoff, roff = make_offset([2, 1], device=device), make_offset([5, 1], device=device)
    idx, dist2 = grt.ops.knn(query, qoff, refs, roff, 7)
    idx, dist2 = idx.cpu(), dist2.cpu()
    assert idx[0].tolist() == [0, 2, 1, 3, 4, -1, -1]
    assert dist2[0].tolist() == [0.0, 0.0, 1.0, 1.0, 4.0, math.inf, math.inf]
    assert idx[1].tolist() == [0, 1, 2, 3, 4, -1, -1]  # four ties at 0.25: index order
    assert idx[2].tolist() == [5, -1, -1, -1, -1, -1, -1]
    assert dist2[2, 0] == 32.0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("k", [1, 5, 20])
def test_knn_grid_ties(device, k):
    """A lattice: many equal distances and equal x; every tie goes to the lower row
    whatever order a kernel visits the refs in."""
    g = torch.arange(8, dtype=torch.float32)
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    refs = torch.cat([grid[torch.randperm(64, generator=torch.Generator().manual_seed(k))], grid[:10]]).to(device)
    query = torch.cat([grid, grid + 0.5])[::3].to(device)
    qoff, roff = make_offset([query.shape[0]], device=device), make_offset([refs.shape[0]], device=device)
    idx, dist2 = grt.ops.knn(query, qoff, refs, roff, k)
    ridx, rdist2 = ref.knn(query, qoff, refs, roff, k)
    assert torch.equal(idx, ridx) and torch.equal(dist2, rdist2)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_empty_clouds(device):
    g = torch.Generator().manual_seed(12)
    query = torch.rand(4, 2, generator=g).to(device)
    refs = torch.rand(3, 2, generator=g).to(device)
    qoff, roff = make_offset([0, 2, 2, 0], device=device), make_offset([3, 0, 0, 0], device=device)
    idx, dist2 = grt.ops.knn(query, qoff, refs, roff, 2)
    assert (idx == -1).all() and torch.isinf(dist2).all()
    idx, dist2 = grt.ops.knn(query[:0], make_offset([0, 0], device=device), refs[:0], make_offset([0, 0], device=device), 3)
    assert idx.shape == (0, 3) and dist2.shape == (0, 3)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("k", [33, 64, 128])
def test_knn_large_k(device, k):
    query, qoff, points, off = _batch(device, torch.float32, 2, sizes=[150, 0, 90, 3], seed=k)
    idx, dist2 = grt.ops.knn(query, qoff, points, off, k)
    ridx, rdist2 = ref.knn(query, qoff, points, off, k)
    assert torch.equal(idx, ridx) and torch.equal(dist2, rdist2)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_nan(device):
    query, qoff, points, off = _batch(device, torch.float32, 2, sizes=[20, 8], seed=4)
    query[1] = float("nan")
    points[[2, 5, 23]] = float("nan")
    idx, dist2 = grt.ops.knn(query, qoff, points, off, 8)
    assert (idx[1] == -1).all() and torch.isinf(dist2[1]).all()
    for bad in (2, 5, 23):
        assert not (idx == bad).any()
    assert ((idx >= -1) & (idx < points.shape[0])).all()
    assert (idx[10:, 7] == -1).all() and (idx[10:, :7] >= 20).all()  # cloud 2: 8 refs, one NaN
    ridx, rdist2 = ref.knn(query, qoff, points, off, 8)
    assert torch.equal(idx, ridx) and torch.equal(dist2, rdist2)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_dist2_gradient(device):
    """dist2 carries the gradient of the squared distances in query and ref (the reference's,
    which sorts a dense distance matrix); padding entries (a 3-point cloud, k = 5) get none."""
    query, qoff, points, off = _batch(device, torch.float64, 2, sizes=[20, 0, 3], seed=21)
    g = torch.Generator().manual_seed(22)
    weight = torch.rand(query.shape[0], 5, generator=g, dtype=torch.float64).to(device)
    grads = []
    for fn in (grt.ops.knn, ref.knn):
        q, p = query.clone().requires_grad_(), points.clone().requires_grad_()
        idx, dist2 = fn(q, qoff, p, off, 5)
        assert dist2.requires_grad
        torch.where(idx >= 0, dist2 * weight, 0.0).sum().backward()
        grads.append((idx, dist2.detach(), q.grad, p.grad))
    (idx, d, gq, gp), (ridx, rd, rgq, rgp) = grads
    assert torch.equal(idx, ridx) and torch.allclose(d, rd, rtol=1e-12, atol=0)
    assert torch.allclose(gq, rgq, rtol=1e-10, atol=1e-10) and torch.allclose(gp, rgp, rtol=1e-10, atol=1e-10)
    assert gq.abs().sum() > 0 and torch.isinf(d[-2:, 3:]).all()  # cloud 3: 2 queries, 3 refs
    q = query[:6].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: grt.ops.knn(x, make_offset([6], device=device), x,
                                                          make_offset([6], device=device), 3)[1], (q,))
    with torch.no_grad():  # no recomputation without grad mode
        assert not grt.ops.knn(q, make_offset([6], device=device), q, make_offset([6], device=device), 3)[1].requires_grad


@pytest.mark.parametrize("device", DEVICES)
def test_knn_dist2_gradient_keeps_nan_in_its_point(device):
    """A NaN point gives no gradient to other points: not across clouds (padding gathers row 0 of
    the whole tensor, here the NaN one) and not within its cloud (its pairs are never returned)."""
    nan = float("nan")
    cases = (
        ([[nan, 0.0], [5.0, 5.0], [6.0, 5.0]], [1, 2], 3, [[0.0, 0.0], [-4.0, 0.0], [4.0, 0.0]]),
        ([[0.0, 0.0], [1.0, 0.0], [nan, 5.0]], [2, 1], 2, [[-4.0, 0.0], [4.0, 0.0], [0.0, 0.0]]),
        ([[0.0, 0.0], [1.0, 0.0], [nan, 5.0], [3.0, 0.0]], [4], 3, None),
    )
    for rows, sizes, k, expected in cases:
        for fn in (grt.ops.knn, ref.knn):
            p = torch.tensor(rows, dtype=torch.float64, device=device, requires_grad=True)
            off = make_offset(sizes, device=device)
            idx, dist2 = fn(p, off, p, off, k)
            dist2[idx >= 0].sum().backward()
            finite = ~torch.isnan(p.detach()).any(1)
            assert torch.isfinite(p.grad[finite]).all(), (fn, rows, p.grad)
            if expected is not None:
                assert torch.equal(p.grad.cpu(), torch.tensor(expected, dtype=torch.float64)), (fn, p.grad)
            else:  # one cloud with a NaN point: the finite points' gradient is the one without it
                q = p.detach()[finite].clone().requires_grad_()
                qoff = make_offset([int(finite.sum())], device=device)
                qidx, qd = fn(q, qoff, q, qoff, k)
                qd[qidx >= 0].sum().backward()
                assert torch.allclose(p.grad[finite], q.grad), (fn, p.grad, q.grad)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_mixed_offsets_non_contiguous(device):
    query, qoff, points, off = _batch(device, torch.float32, 4, sizes=[30, 0, 12], seed=9)
    q2, p2 = query[:, 1::2], points.t().contiguous().t()[:, :2]
    assert not q2.is_contiguous() and not p2.is_contiguous()
    a = grt.ops.knn(q2, qoff.int(), p2, off, 5)
    b = grt.ops.knn(q2.contiguous(), qoff, p2.contiguous(), off, 5)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("device", DEVICES)
def test_knn_opcheck(device):
    query, qoff, points, off = _batch(device, torch.float32, 3, sizes=[25, 0, 7], seed=2)
    torch.library.opcheck(torch.ops.grt.knn.default, (query, qoff, points, off, 4))


def test_use_reference_dispatches(monkeypatch):
    query, qoff, points, off = _batch("cpu", sizes=[30, 4])
    calls = []
    real = grt.ops._ref_sampling.knn
    monkeypatch.setattr(grt.ops._ref_sampling, "knn", lambda *a: calls.append(1) or real(*a))
    fast = grt.ops.knn(query, qoff, points, off, 3)
    assert not calls
    with grt.ops.use_reference():
        slow = grt.ops.knn(query, qoff, points, off, 3)
    assert calls and torch.equal(fast[0], slow[0])


@pytest.mark.parametrize("device", DEVICES)
def test_compile_fps_then_knn(device):
    """fps -> gather -> knn traced whole by torch.compile (fake kernels, no graph break)."""
    points, offset = make_ragged([50, 0, 20, 1], 2, torch.float32, device, seed=6)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    m = int(new_offset[-1])

    def down(points, offset, new_offset):
        idx = grt.ops.fps(points, offset, new_offset, num_samples=m)
        centres = points[idx]
        nbr, d2 = grt.ops.knn(centres, new_offset, points, offset, 4)
        return idx, nbr, d2

    compiled = torch.compile(down, fullgraph=True, backend="aot_eager" if device == "cpu" else "inductor")
    got = compiled(points, offset, new_offset)
    want = down(points, offset, new_offset)
    for g, w in zip(got, want):
        assert torch.equal(g, w)


# ------------------------------------------------------------------ CUDA vs CPU


@requires_cuda
@pytest.mark.parametrize(
    "sizes", [[700] * 32, [0, 1, 3, 1000, 17, 0, 256], [16384, 2000], [30000]], ids=lambda s: f"{len(s)}x{max(s)}"
)
@pytest.mark.parametrize("k", [1, 9, 16, 64, 100])
def test_knn_cuda_equals_cpu(sizes, k):
    dim = {9: 3, 100: 5}.get(k, 2)  # 5: the generic-D path
    query, qoff, points, off = _batch("cpu", torch.float32, dim, sizes=sizes, ratio=0.25, seed=k)
    ci, cd = grt.ops.knn(query, qoff, points, off, k)
    gi, gd = grt.ops.knn(query.cuda(), qoff.cuda(), points.cuda(), off.cuda(), k)
    torch.testing.assert_close(gd.cpu(), cd, rtol=1e-5, atol=0)
    assert (gi.cpu() == ci).float().mean() > 0.9999  # identical up to exact distance ties
    assert torch.equal(gi.cpu() == -1, ci == -1)


@requires_cuda
def test_knn_cuda_float64_int32():
    query, qoff, points, off = _batch("cpu", torch.float64, 2, sizes=[300, 0, 50], offset_dtype=torch.int32)
    ci, cd = grt.ops.knn(query, qoff, points, off, 16)
    gi, gd = grt.ops.knn(query.cuda(), qoff.cuda(), points.cuda(), off.cuda(), 16)
    assert torch.equal(gi.cpu(), ci) and torch.equal(gd.cpu(), cd)


# ------------------------------------------------------------------ bad inputs


def _good():
    return _batch("cpu", sizes=[10, 6])


@pytest.mark.parametrize(
    "mutate, exc, match",
    [
        (lambda q, qo, r, ro, k: (q[:, 0], qo, r, ro, k), ValueError, "query"),
        (lambda q, qo, r, ro, k: (q.int(), qo, r, ro, k), TypeError, "query"),
        (lambda q, qo, r, ro, k: (q, qo, r.double(), ro, k), TypeError, "ref"),
        (lambda q, qo, r, ro, k: (q, qo, r[:, :1], ro, k), ValueError, "ref"),
        (lambda q, qo, r, ro, k: (q, qo, r[None], ro, k), ValueError, "ref"),
        (lambda q, qo, r, ro, k: (q, qo.float(), r, ro, k), TypeError, "query_offset"),
        (lambda q, qo, r, ro, k: (q, qo, r, ro[:1], k), ValueError, "ref_offset"),
        (lambda q, qo, r, ro, k: (q, qo, r, torch.tensor([12, 10]), k), ValueError, "ref_offset"),
        (lambda q, qo, r, ro, k: (q, qo, r, torch.tensor([10, 17]), k), ValueError, r"ref_offset\[-1\]"),
        (lambda q, qo, r, ro, k: (q, torch.tensor([5, 9]), r, ro, k), ValueError, r"query_offset\[-1\]"),
        (lambda q, qo, r, ro, k: (q, qo.to("meta"), r, ro, k), ValueError, "query_offset"),
        (lambda q, qo, r, ro, k: (q, qo, r, ro, 0), ValueError, "k must be >= 1"),
        (lambda q, qo, r, ro, k: (q, qo, r, ro, -3), ValueError, "k must be >= 1"),
        (lambda q, qo, r, ro, k: (q, qo, r, ro, 129), ValueError, "k must be <= 128"),
        (lambda q, qo, r, ro, k: (q, qo, r, ro, 4.0), TypeError, "k"),
    ],
)
def test_knn_bad_inputs(mutate, exc, match):
    q, qo, r, ro = _good()
    with pytest.raises(exc, match=match):
        grt.ops.knn(*mutate(q, qo, r, ro, 4))


def test_knn_direct_op_checks():
    q, qo, r, ro = _good()
    with pytest.raises(ValueError, match="k must be <= 128"):
        torch.ops.grt.knn(q, qo, r, ro, 500)
    with pytest.raises(ValueError, match="ref_offset"):
        torch.ops.grt.knn(q, qo, r, torch.tensor([3, 2]), 4)
    with pytest.raises(TypeError, match="ref"):
        torch.ops.grt.knn(q, qo, r.double(), ro, 4)


def test_knn_numpy_k_and_python_offsets():
    q, qo, r, ro = _good()
    want = grt.ops.knn(q, qo, r, ro, 4)
    for got in (
        grt.ops.knn(q, qo, r, ro, np.int64(4)),
        grt.ops.knn(q, qo.tolist(), r, ro.numpy(), 4),
        grt.ops.knn(q, tuple(qo.tolist()), r, ro.int().numpy(), np.int32(4)),
    ):
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    with pytest.raises(TypeError, match="k must be an int, got bool"):
        grt.ops.knn(q, qo, r, ro, True)
    with pytest.raises(TypeError, match="k must be an int, got Tensor"):
        grt.ops.knn(q, qo, r, ro, torch.tensor(4))
    with pytest.raises(TypeError, match="ref_offset must be a 1-D int32/int64 tensor"):
        grt.ops.knn(q, qo, r, [10.0, 16.0], 4)
    with pytest.raises(TypeError, match="ref must be a torch.Tensor"):
        grt.ops.knn(q, qo, r.numpy(), ro, 4)


def test_knn_batch_vector_as_offset():
    q, qo, r, ro = _good()
    qbatch = torch.repeat_interleave(torch.arange(2), torch.diff(qo, prepend=qo.new_zeros(1)))
    rbatch = torch.repeat_interleave(torch.arange(2), torch.diff(ro, prepend=ro.new_zeros(1)))
    with pytest.raises(ValueError, match="query_offset has one entry per row.*grt.packed.offsets_from_batch"):
        grt.ops.knn(q, qbatch, r, ro, 4)
    with pytest.raises(ValueError, match="ref_offset has one entry per row.*grt.packed.offsets_from_batch"):
        grt.ops.knn(q, qo, r, rbatch, 4)
    with pytest.raises(ValueError, match=r"query_offset\[-1\].*per-point batch vector"):
        grt.ops.knn(r, rbatch, r, rbatch, 4)  # same B: found from the values
    three = torch.rand(3, 2, generator=torch.Generator().manual_seed(1))
    with pytest.raises(ValueError, match="ref_offset must be non-decreasing") as err:  # ends, not cloud ids
        grt.ops.knn(three, [1, 2, 3], three, [1, 3, 2], 1)
    assert "batch vector" not in str(err.value)


@pytest.mark.parametrize("dtype, big", [(torch.float32, 1e19), (torch.float32, -math.inf), (torch.float64, 1e160)])
@pytest.mark.parametrize("culprit", ["query", "ref"])
def test_knn_refuses_overflowing_coordinates(dtype, big, culprit):
    q, qo, r, ro = (t.to(dtype) if t.is_floating_point() else t for t in _good())
    (q if culprit == "query" else r)[3, 1] = big
    for fn in (grt.ops.knn, ref.knn):
        with pytest.raises(ValueError, match=f"{culprit} has a coordinate of magnitude"):
            fn(q, qo, r, ro, 4)


@pytest.mark.parametrize("device", DEVICES)
def test_knn_far_neighbour_is_not_padding(device):
    """A real neighbour at the largest allowed float32 distance keeps a finite dist2."""
    limit = math.sqrt(torch.finfo(torch.float32).max / 16)  # D = 2
    refs = torch.tensor([[-limit, -limit], [limit, limit]], dtype=torch.float64).mul(0.999).float().to(device)
    query = refs[:1].clone()
    off = make_offset([1], device=device)
    idx, dist2 = grt.ops.knn(query, off, refs, make_offset([2], device=device), 3)
    assert idx.cpu().tolist() == [[0, 1, -1]]
    assert torch.isfinite(dist2[0, :2]).all() and dist2[0, 1] > 1e38 and torch.isinf(dist2[0, 2])


@requires_cuda
def test_knn_cuda_device_values_opt_in():
    from grt.ops._checks import set_check_device_values

    q, qo, r, ro = (t.cuda() for t in _good())
    previous = set_check_device_values(True)
    try:
        with pytest.raises(ValueError, match="ref_offset must be non-decreasing"):
            grt.ops.knn(q, qo, r, torch.tensor([12, 10], device="cuda"), 4)
    finally:
        set_check_device_values(previous)


@requires_cuda
def test_knn_cuda_device_mismatch():
    q, qo, r, ro = _good()
    with pytest.raises(ValueError, match="query is on cuda:0 but ref is on cpu"):
        grt.ops.knn(q.cuda(), qo.cuda(), r, ro.cuda(), 4)
    with pytest.raises(ValueError, match="ref_offset"):
        grt.ops.knn(q.cuda(), qo.cuda(), r.cuda(), ro, 4)


@requires_cuda
def test_knn_cuda_unchecked_offsets_stay_in_range():
    q, qo, r, ro = _good()
    bad = torch.tensor([12, 10], device="cuda")  # decreasing, unchecked on the GPU
    idx, _ = torch.ops.grt.knn(q.cuda(), qo.cuda(), r.cuda(), bad, 4)
    assert ((idx >= -1) & (idx < r.shape[0])).all()
