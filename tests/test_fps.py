"""grt.ops.fps / sample_offsets: against the pure-PyTorch twin, an independent
float64 oracle, the semantics of docs/ops.md and every bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import grt
from grt.ops import reference as ref

from conftest import CUDA_READY, DEVICES, RAGGED_SIZES, make_offset, make_ragged, requires_cuda, slow_test

DTYPES = [torch.float32, torch.float64]


def oracle_fps(points: np.ndarray, sizes, counts) -> list:
    """Independent float64 loop: farthest point sampling cloud by cloud."""
    out, start = [], 0
    for n, m in zip(sizes, counts):
        p = points[start : start + n].astype(np.float64)
        if m:
            mind = np.full(n, np.inf)
            chosen = [0]
            for _ in range(1, m):
                mind = np.minimum(mind, ((p - p[chosen[-1]]) ** 2).sum(1))
                mind[chosen] = -np.inf
                chosen.append(int(np.argmax(mind)))
            out += [start + c for c in chosen]
        start += n
    return out


def counts_of(offset: torch.Tensor) -> list:
    return torch.diff(offset.cpu(), prepend=offset.new_zeros(1).cpu()).tolist()


# ---------------------------------------------------------------- correctness


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("offset_dtype", [torch.int32, torch.int64])
def test_fps_matches_reference(device, dtype, dim, offset_dtype):
    points, offset = make_ragged(RAGGED_SIZES, dim, dtype, device, offset_dtype=offset_dtype, seed=dim)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    idx = grt.ops.fps(points, offset, new_offset)
    expect = ref.fps(points, offset, new_offset)
    assert idx.dtype == torch.int64 and idx.device == points.device
    assert torch.equal(idx, expect)


@pytest.mark.parametrize("device", DEVICES)
def test_fps_greedy_property_and_oracle(device):
    """Each sample maximises the float64 distance to the chosen set; float64 input
    gives exactly the float64 loop's indices."""
    sizes = [1, 2, 5, 200, 0, 90]
    points, offset = make_ragged(sizes, 2, torch.float64, device, seed=3)
    new_offset = grt.ops.sample_offsets(offset, 0.25)
    idx = grt.ops.fps(points, offset, new_offset).cpu()
    p = points.cpu().numpy()
    assert idx.tolist() == oracle_fps(p, sizes, counts_of(new_offset))
    # float32 input: the greedy property holds up to float32 rounding
    idx32 = grt.ops.fps(points.float(), offset, new_offset).cpu().tolist()
    start = 0
    for b, (n, m) in enumerate(zip(sizes, counts_of(new_offset))):
        chosen = idx32[sum(counts_of(new_offset)[:b]) : sum(counts_of(new_offset)[:b]) + m]
        if m:
            assert chosen[0] == start
        q = p[start : start + n]
        for i in range(1, m):
            mind = ((q[:, None, :] - q[np.array(chosen[:i]) - start][None]) ** 2).sum(-1).min(1)
            assert mind[chosen[i] - start] >= mind.max() * (1 - 1e-5) - 1e-6
        start += n


@pytest.mark.parametrize("device", DEVICES)
def test_fps_structure(device):
    points, offset = make_ragged(RAGGED_SIZES, 2, torch.float32, device, seed=7)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    idx = grt.ops.fps(points, offset, new_offset, num_samples=int(new_offset[-1])).cpu()
    ends = offset.cpu().tolist()
    nends = new_offset.cpu().tolist()
    starts, nstarts = [0] + ends[:-1], [0] + nends[:-1]
    for s, e, ns, ne in zip(starts, ends, nstarts, nends):
        seg = idx[ns:ne]
        if e > s:
            assert ne - ns == math.ceil((e - s) * 0.5)
            assert seg[0] == s  # first sample: the cloud's first point
        assert ((seg >= s) & (seg < e)).all()
        assert len(set(seg.tolist())) == len(seg)  # never twice


@pytest.mark.parametrize("device", DEVICES)
def test_fps_coincident_points_never_repeat(device):
    # one cloud of 6 identical points, one with two clusters of duplicates
    a = torch.zeros(6, 2)
    b = torch.tensor([[0.0, 0.0]] * 3 + [[5.0, 5.0]] * 3)
    points = torch.cat([a, b]).to(device)
    offset = make_offset([6, 6], device=device)
    new_offset = make_offset([6, 4], device=device)
    idx = grt.ops.fps(points, offset, new_offset).cpu().tolist()
    assert idx[:6] == [0, 1, 2, 3, 4, 5]  # all ties: lowest index first
    assert idx[6:] == [6, 9, 7, 8]  # far cluster, then the remaining ties in index order


@pytest.mark.parametrize("device", DEVICES)
def test_fps_far_coordinates(device):
    """+inf start distances: no sentinel clips points hundreds of metres apart."""
    points = torch.tensor([[0.0, 0.0], [250.0, 0.0], [-300.0, 290.0], [1.0, 1.0]], device=device)
    offset = make_offset([4], device=device)
    idx = grt.ops.fps(points, offset, make_offset([3], device=device)).cpu().tolist()
    assert idx == [0, 2, 1]


@pytest.mark.parametrize("device", DEVICES)
def test_fps_nan_points_last(device):
    points, offset = make_ragged([10, 5], 2, torch.float32, device, seed=1)
    points[3] = float("nan")
    points[7, 1] = float("nan")
    points[10] = float("nan")  # the first point of cloud 2 is NaN: every distance is NaN
    idx = grt.ops.fps(points, offset, make_offset([10, 5], device=device)).cpu().tolist()
    assert sorted(idx[:10]) == list(range(10))
    assert set(idx[8:10]) == {3, 7}  # NaN rows only after every finite one
    assert idx[10:] == [10, 11, 12, 13, 14]  # nothing comparable: index order
    assert torch.equal(torch.tensor(idx), ref.fps(points.cpu(), offset.cpu(), make_offset([10, 5])))


@pytest.mark.parametrize("device", DEVICES)
def test_fps_non_contiguous(device):
    base, offset = make_ragged([40, 0, 25], 4, torch.float32, device, seed=5)
    points = base[:, ::2]  # (N, 2), stride 2
    assert not points.is_contiguous()
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    assert torch.equal(grt.ops.fps(points, offset, new_offset), grt.ops.fps(points.contiguous(), offset, new_offset))


@pytest.mark.parametrize("device", DEVICES)
def test_fps_all_empty(device):
    points = torch.zeros(0, 2, device=device)
    offset = make_offset([0, 0], device=device)
    idx = grt.ops.fps(points, offset, offset.clone())
    assert idx.shape == (0,) and idx.dtype == torch.int64


def test_sample_offsets():
    off = make_offset([0, 1, 2, 3, 700, 5])
    new = grt.ops.sample_offsets(off, 0.5)
    assert new.dtype == off.dtype
    assert counts_of(new) == [0, 1, 1, 2, 350, 3]
    assert counts_of(grt.ops.sample_offsets(off, 0.1)) == [0, 1, 1, 1, 70, 1]
    assert counts_of(grt.ops.sample_offsets(off.int(), 1.0)) == [0, 1, 2, 3, 700, 5]
    assert grt.ops.sample_offsets(off.int(), 0.25).dtype == torch.int32
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="ratio"):
            grt.ops.sample_offsets(off, bad)
    with pytest.raises(TypeError, match="ratio"):
        grt.ops.sample_offsets(off, "half")
    with pytest.raises(TypeError, match="offset"):
        grt.ops.sample_offsets(off.float(), 0.5)


def test_use_reference_dispatches(monkeypatch):
    points, offset = make_ragged([30, 4], 2)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    calls = []
    real = grt.ops._ref_sampling.fps

    def spy(*args):
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(grt.ops._ref_sampling, "fps", spy)
    fast = grt.ops.fps(points, offset, new_offset)
    assert not calls
    with grt.ops.use_reference():
        slow = grt.ops.fps(points, offset, new_offset)
    assert calls and torch.equal(fast, slow)


@pytest.mark.parametrize("device", DEVICES)
def test_fps_opcheck(device):
    points, offset = make_ragged([20, 0, 9], 3, torch.float32, device)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    torch.library.opcheck(torch.ops.grt.fps.default, (points, offset, new_offset, int(new_offset[-1])))


# ------------------------------------------------------------------ CUDA vs CPU


CUDA_SIZES = {
    "radar": [700] * 32,  # one block per cloud
    "ragged": [0, 1, 3, 1000, 17, 0, 256],
    "overflow": [5000] + [1] * 10,  # small-cloud config; rows beyond registers in scratch
    "medium": [3000, 10, 2000],  # 512-thread config
    "multi": [20000, 3000],  # several blocks per cloud (cooperative)
    "large": [60000],
}


@requires_cuda
@pytest.mark.parametrize("sizes", list(CUDA_SIZES.values()), ids=list(CUDA_SIZES))
@pytest.mark.parametrize("dim", [2, 3, 5])
def test_fps_cuda_equals_cpu(sizes, dim):
    if dim == 5 and sum(sizes) > 10000:
        pytest.skip("generic-D path: small sizes only")
    points, offset = make_ragged(sizes, dim, torch.float32, "cpu", seed=len(sizes) + dim)
    new_offset = grt.ops.sample_offsets(offset, 0.25 if sum(sizes) > 10000 else 0.5)
    cpu = grt.ops.fps(points, offset, new_offset)
    gpu = grt.ops.fps(points.cuda(), offset.cuda(), new_offset.cuda(), num_samples=int(new_offset[-1]))
    torch.cuda.synchronize()
    assert torch.equal(gpu.cpu(), cpu)


@requires_cuda
def test_fps_cuda_float64_and_int32():
    points, offset = make_ragged([500, 0, 33, 4000], 2, torch.float64, "cpu", offset_dtype=torch.int32)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    cpu = grt.ops.fps(points, offset, new_offset)
    gpu = grt.ops.fps(points.cuda(), offset.cuda(), new_offset.cuda())
    assert torch.equal(gpu.cpu(), cpu)


# ------------------------------------------------------------------ bad inputs


def _good():
    points, offset = make_ragged([10, 6], 2)
    return points, offset, make_offset([5, 3])


@pytest.mark.parametrize(
    "mutate, exc, match",
    [
        (lambda p, o, n: (p[:, 0], o, n), ValueError, "points"),
        (lambda p, o, n: (p.int(), o, n), TypeError, "points"),
        (lambda p, o, n: (p.half(), o, n), TypeError, "points"),
        (lambda p, o, n: (p[:, :0], o, n), ValueError, "points"),
        (lambda p, o, n: ([[0.0, 1.0]], o, n), TypeError, "points"),
        (lambda p, o, n: (p, o.float(), n), TypeError, "offset"),
        (lambda p, o, n: (p, o[None], n), ValueError, "offset"),
        (lambda p, o, n: (p, torch.tensor([10, 9]), n), ValueError, "offset"),
        (lambda p, o, n: (p, torch.tensor([-1, 16]), n), ValueError, "offset"),
        (lambda p, o, n: (p, torch.tensor([10, 15]), n), ValueError, r"offset\[-1\]"),
        (lambda p, o, n: (p, o.to("meta"), n), ValueError, "offset"),
        (lambda p, o, n: (p, o, n[:1]), ValueError, "new_offset"),
        (lambda p, o, n: (p, o, n.int()), TypeError, "new_offset"),
        (lambda p, o, n: (p, o, torch.tensor([5, 2])), ValueError, "new_offset"),
        (lambda p, o, n: (p, o, torch.tensor([11, 12])), ValueError, "more samples than points"),
        (lambda p, o, n: (p, o, torch.tensor([5, 12])), ValueError, "more samples than points"),
    ],
)
def test_fps_bad_inputs(mutate, exc, match):
    args = mutate(*_good())
    with pytest.raises(exc, match=match):
        grt.ops.fps(*args)


def test_fps_bad_num_samples():
    p, o, n = _good()
    with pytest.raises(ValueError, match=r"new_offset\[-1\]"):
        grt.ops.fps(p, o, n, num_samples=7)
    with pytest.raises(ValueError, match="num_samples"):
        grt.ops.fps(p, o, n, num_samples=-1)
    with pytest.raises(TypeError, match="num_samples"):
        grt.ops.fps(p, o, n, num_samples=8.0)


def test_fps_direct_op_checks():
    """torch.ops.grt.fps itself refuses bad input (no out-of-range access)."""
    p, o, n = _good()
    with pytest.raises(ValueError, match="more samples than points"):
        torch.ops.grt.fps(p, o, torch.tensor([11, 12]), 12)
    with pytest.raises(ValueError, match=r"new_offset\[-1\]"):
        torch.ops.grt.fps(p, o, n, 9)
    with pytest.raises(ValueError, match="offset"):
        torch.ops.grt.fps(p, torch.tensor([12, 10]), n, 8)
    with pytest.raises(TypeError, match="points"):
        torch.ops.grt.fps(p.int(), o, n, 8)


@requires_cuda
def test_fps_cuda_device_mismatch():
    p, o, n = _good()
    with pytest.raises(ValueError, match="points is on cuda:0 but offset is on cpu"):
        grt.ops.fps(p.cuda(), o, n.cuda(), num_samples=8)
    with pytest.raises(ValueError, match="new_offset"):
        grt.ops.fps(p.cuda(), o.cuda(), n, num_samples=8)


@requires_cuda
def test_fps_cuda_unchecked_offsets_stay_in_range():
    """Trusted (unchecked) CUDA offsets never produce out-of-range rows."""
    p, o, n = _good()
    bad = torch.tensor([11, 12], device="cuda")  # cloud 0 asks for 11 of its 10 points
    idx = torch.ops.grt.fps(p.cuda(), o.cuda(), bad, 12).cpu()
    assert ((idx >= -1) & (idx < p.shape[0])).all()
    assert idx[10] == -1
    assert torch.equal(idx[:10], grt.ops.fps(p, o, torch.tensor([10, 12]))[:10])


def test_fps_numpy_scalars_and_python_offsets():
    p, o, n = _good()
    want = grt.ops.fps(p, o, n)
    assert torch.equal(grt.ops.fps(p, o, n, num_samples=np.int64(8)), want)
    assert torch.equal(grt.ops.fps(p, [10, 16], [5, 8]), want)
    assert torch.equal(grt.ops.fps(p, np.array([10, 16]), np.array([5, 8], dtype=np.int64)), want)
    assert torch.equal(grt.ops.fps(p, np.array([10, 16], np.int32), np.array([5, 8], np.int32)), want)
    with pytest.raises(TypeError, match="num_samples must be an int, got bool"):
        grt.ops.fps(p, o, n, num_samples=True)
    for bad in ([10.0, 16.0], {"a": 1}, None, [[10, 16]], ["10", "16"]):
        with pytest.raises(TypeError, match="offset must be a 1-D int32/int64 tensor"):
            grt.ops.fps(p, bad, n)


def test_fps_batch_vector_as_offset():
    p, _, n = _good()
    batch = torch.tensor([0] * 10 + [1] * 6)
    with pytest.raises(ValueError, match="looks like a per-point batch vector.*grt.packed.offsets_from_batch"):
        grt.ops.fps(p, batch, n)
    with pytest.raises(ValueError, match=r"offset\[-1\] must equal .* per-point batch vector"):
        grt.ops.fps(p, batch, torch.arange(1, 17))  # same B: found from the values


@pytest.mark.parametrize("dtype, big", [(torch.float32, 1e19), (torch.float32, math.inf), (torch.float64, 1e160)])
def test_fps_refuses_overflowing_coordinates(dtype, big):
    """Squared distances that overflow would make FPS pick arbitrary rows."""
    points = torch.tensor([[0.0, 0.0], [big, 0.0], [1.0, 1.0]], dtype=dtype)
    off, new = make_offset([3]), make_offset([2])
    for fn in (grt.ops.fps, ref.fps):
        with pytest.raises(ValueError, match="points has a coordinate of magnitude"):
            fn(points, off, new)


@pytest.mark.parametrize("device", DEVICES)
def test_fps_large_coordinates_in_range(device):
    """float32 coordinates up to the documented limit give the true farthest points."""
    limit = math.sqrt(torch.finfo(torch.float32).max / 16)  # D = 2
    points = torch.tensor([[0.0, 0.0], [0.5, 0.5], [-1.0, 0.25], [1.0, -1.0], [0.9, 0.9]], dtype=torch.float64)
    points = (points * limit * 0.999).float().to(device)
    idx = grt.ops.fps(points, make_offset([5], device=device), make_offset([5], device=device)).cpu()
    assert idx.tolist() == oracle_fps(points.cpu().double().numpy(), [5], [5])
    assert torch.equal(idx, ref.fps(points.cpu(), make_offset([5]), make_offset([5])))


def test_fps_nan_still_allowed_by_range_check():
    points = torch.tensor([[0.0, 0.0], [float("nan"), 1.0], [3.0, 4.0]])
    assert grt.ops.fps(points, make_offset([3]), make_offset([3])).tolist() == [0, 2, 1]


def test_check_device_values_switch():
    from grt import _C
    from grt.ops._checks import set_check_device_values, values_checkable

    previous = set_check_device_values(True)
    try:
        assert _C.check_device_values() is True
        assert set_check_device_values(False) is True and _C.check_device_values() is False
        assert values_checkable(torch.zeros(1)) and not values_checkable(torch.zeros(1, device="meta"))
    finally:
        set_check_device_values(previous)


def test_check_device_values_env(tmp_path):
    import os
    import subprocess
    import sys

    code = "import grt; from grt import _C; print(_C.check_device_values())"
    out = subprocess.run(
        [sys.executable, "-c", code], env=dict(os.environ, GRT_CHECK_DEVICE_VALUES="1"), capture_output=True,
        text=True, timeout=120, check=True,
    )
    assert out.stdout.strip() == "True"


@requires_cuda
def test_fps_cuda_device_values_opt_in():
    from grt.ops._checks import set_check_device_values

    p, o, _ = _good()
    bad = torch.tensor([11, 12], device="cuda")
    previous = set_check_device_values(True)
    try:
        with pytest.raises(ValueError, match="more samples than points"):
            grt.ops.fps(p.cuda(), o.cuda(), bad, num_samples=12)
        with pytest.raises(ValueError, match="points has a coordinate"):
            grt.ops.fps(torch.full((16, 2), 1e20, device="cuda"), o.cuda(), _good()[2].cuda(), num_samples=8)
    finally:
        set_check_device_values(previous)


@requires_cuda
def test_cuda_sampling_ops_do_not_sync():
    """Default policy: CUDA offsets and coordinates are trusted, so neither op
    (num_samples given) nor sample_offsets synchronises with the host."""
    points, offset = make_ragged([40, 0, 9], 2, torch.float32, "cuda", seed=2)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        new_offset = grt.ops.sample_offsets(offset, 0.5)
        idx = grt.ops.fps(points, offset, new_offset, num_samples=25)
        grt.ops.knn(points[idx], new_offset, points, offset, 4)
    finally:
        torch.cuda.set_sync_debug_mode(0)


@slow_test("cold inductor C++ compile takes ~90 s on a loaded 2-core machine")
def test_fps_compile_without_num_samples():
    """fullgraph torch.compile (inductor) of fps without num_samples: a data-dependent size."""
    points, offset = make_ragged([30, 0, 7, 1], 2, torch.float32, "cpu", seed=8)
    new_offset = grt.ops.sample_offsets(offset, 0.5)

    def down(points, offset, new_offset):
        idx = grt.ops.fps(points, offset, new_offset)
        return idx, points[idx]

    got = torch.compile(down, fullgraph=True, backend="inductor")(points, offset, new_offset)
    want = down(points, offset, new_offset)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def test_sample_offsets_compiles_without_dynamo_warnings():
    """sample_offsets under torch.compile: the ratio's fraction is traced as a constant, with no
    warning about a cache wrapper dynamo skips (users saw "Silent incorrectness ... risk")."""
    import warnings

    from torch._dynamo.utils import warn_once_cache

    for msg in [m for m in warn_once_cache if "lru_cache" in m]:
        warn_once_cache.discard(msg)  # dynamo warns once per process: let it warn again here
    torch._dynamo.reset()
    offset = torch.tensor([30, 30, 37, 38])
    fn = torch.compile(lambda o: grt.ops.sample_offsets(o, 0.37), fullgraph=True, backend="eager")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = fn(offset)
    assert torch.equal(got, grt.ops.sample_offsets(offset, 0.37))
    assert not [str(w.message) for w in caught if "lru_cache" in str(w.message)]


def test_fps_cpu_vector_paths_agree(tmp_path):
    """The AVX2 and the portable 16-byte CPU paths pick the same rows
    (``GRT_NO_AVX2=1`` forces the latter, read once per process)."""
    import os
    import subprocess
    import sys

    script = (
        "import sys, torch, grt\n"
        "g = torch.Generator().manual_seed(0)\n"
        "off = torch.tensor([0, 1, 5, 333, 0, 70]).cumsum(0)\n"
        "out = []\n"
        "for dt in (torch.float32, torch.float64):\n"
        "    for dim in (2, 3, 4):\n"
        "        p = ((torch.rand(int(off[-1]), dim, generator=g, dtype=torch.float64) * 2 - 1) * 300).to(dt)\n"
        "        p[7, 0] = float('nan')\n"
        "        out.append(grt.ops.fps(p, off, grt.ops.sample_offsets(off, 0.5)))\n"
        "torch.save(out, sys.argv[1])\n"
    )
    results = []
    for flag in ("0", "1"):
        path = tmp_path / f"idx{flag}.pt"
        env = dict(os.environ, GRT_NO_AVX2=flag)
        subprocess.run([sys.executable, "-c", script, str(path)], check=True, env=env, timeout=120)
        results.append(torch.load(path))
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_offsets_given_as_lists_or_small_int_arrays():
    """A list new_offset takes the dtype of a tensor offset (a list has none to mismatch); numpy
    offsets of any integer dtype are read as their values; values beyond the offset's dtype raise."""
    g = torch.Generator().manual_seed(5)
    points = torch.rand(8, 2, generator=g)
    want = grt.ops.fps(points, torch.tensor([3, 8]), torch.tensor([2, 4]))
    assert torch.equal(grt.ops.fps(points, torch.tensor([3, 8], dtype=torch.int32), [2, 4]), want)
    for dt in (np.uint8, np.int16, np.uint32):
        assert torch.equal(grt.ops.fps(points, np.array([3, 8], dtype=dt), np.array([2, 4], dtype=dt)), want)
    idx, _ = grt.ops.knn(points, np.array([3, 8], dtype=np.uint16), points, np.array([3, 8], dtype=np.int8), 2)
    assert torch.equal(idx, grt.ops.knn(points, [3, 8], points, [3, 8], 2)[0])
    with pytest.raises(ValueError, match="does not fit the torch.int32"):
        grt.ops.fps(points, torch.tensor([3, 8], dtype=torch.int32), [2, 2**40])
    with pytest.raises(TypeError, match="new_offset must have the dtype of offset"):  # two tensors: still checked
        grt.ops.fps(points, torch.tensor([3, 8], dtype=torch.int32), torch.tensor([2, 4]))
