"""CUDA farthest point sampling on radar-sized batches (the small-cloud kernel,
csrc/cuda/fps_small.cuh) against the CPU kernel: identical indices on ragged
batches, ties, duplicates, NaN points, float64, 1-point and empty clouds, and
clouds just below / above the kernel's register capacity and size limit.

``GRT_FPS_SMALL_WARPS`` (read on every call) forces 1, 2, 4 or 8 warps per
cloud, or 0 for the multi-block kernel, so every configuration is compared."""

from __future__ import annotations

import pytest
import torch

import grt

from conftest import make_offset, make_ragged, requires_cuda

pytestmark = requires_cuda

WARPS = ["1", "2", "4", "8"]
ITEMS = 16  # register rows per thread of the small kernel (kItems)
MAX_MEAN_ROWS = 2048  # above this mean cloud size the multi-block kernel runs


def cpu_and_cuda(points: torch.Tensor, offset: torch.Tensor, ratio: float = 0.5):
    """(CPU indices, CUDA indices) of the same FPS call."""
    new_offset = grt.ops.sample_offsets(offset, ratio)
    cpu = grt.ops.fps(points, offset, new_offset)
    gpu = grt.ops.fps(points.cuda(), offset.cuda(), new_offset.cuda(), num_samples=int(new_offset[-1]))
    return cpu, gpu.cpu()


def radar_sizes(num_clouds: int, lo: int, hi: int, seed: int) -> list:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(lo, hi + 1, (num_clouds,), generator=g).tolist()


@pytest.fixture(params=[None] + WARPS, ids=["auto"] + [f"warps{w}" for w in WARPS])
def warps(request, monkeypatch):
    """Every warp count of the small kernel, and its automatic choice."""
    if request.param is not None:
        monkeypatch.setenv("GRT_FPS_SMALL_WARPS", request.param)
    else:
        monkeypatch.delenv("GRT_FPS_SMALL_WARPS", raising=False)
    return request.param


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_radar_batch(warps, dtype, dim):
    sizes = radar_sizes(32, 300, 900, seed=dim)
    points, offset = make_ragged(sizes, dim, dtype, seed=dim)
    cpu, gpu = cpu_and_cuda(points, offset)
    assert gpu.shape == cpu.shape == (sum((n + 1) // 2 for n in sizes),)
    assert torch.equal(gpu, cpu)


@pytest.mark.parametrize("sizes, ratio", [([700] * 32, 0.5), ([1000] * 32, 0.25), ([1] * 40, 1.0)],
                         ids=["32x700", "32x1000", "40x1"])
def test_benchmark_sizes(warps, sizes, ratio):
    points, offset = make_ragged(sizes, 2, torch.float32, seed=len(sizes))
    cpu, gpu = cpu_and_cuda(points, offset, ratio)
    assert torch.equal(gpu, cpu)


def test_empty_and_single_point_clouds(warps):
    sizes = [0, 1, 0, 2, 1, 500, 0, 3, 1]
    points, offset = make_ragged(sizes, 2, torch.float32, seed=3)
    for ratio in (0.5, 1.0):
        cpu, gpu = cpu_and_cuda(points, offset, ratio)
        assert torch.equal(gpu, cpu)
    starts = [0] + torch.tensor(sizes).cumsum(0).tolist()[:-1]
    first = grt.ops.sample_offsets(offset, 1.0)
    idx = grt.ops.fps(points.cuda(), offset.cuda(), first.cuda()).cpu()
    heads = [0] + first.tolist()[:-1]
    assert [int(idx[h]) for h, n in zip(heads, sizes) if n] == [s for s, n in zip(starts, sizes) if n]


def test_ties_on_a_grid(warps):
    """Integer grids: many equal distances, which every device breaks to the lowest row."""
    g = torch.Generator().manual_seed(5)
    clouds = [torch.randint(0, 6, (n, 2), generator=g).float() for n in (700, 350, 64, 900)]
    points, offset = torch.cat(clouds), make_offset([c.shape[0] for c in clouds])
    for ratio in (0.25, 1.0):
        cpu, gpu = cpu_and_cuda(points, offset, ratio)
        assert torch.equal(gpu, cpu)
        assert len(set(gpu.tolist())) == len(gpu)  # no row twice (rows are global)


def test_duplicates_never_repeat(warps):
    """A cloud of 40 distinct points each repeated 10 times, sampled completely."""
    base, _ = make_ragged([40], 2, torch.float32, seed=9)
    points = base.repeat(10, 1)
    offset = make_offset([400])
    cpu, gpu = cpu_and_cuda(points, offset, 1.0)
    assert torch.equal(gpu, cpu)
    assert sorted(gpu.tolist()) == list(range(400))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nan_points(warps, dtype):
    """NaN rows (also a cloud's first row, and a whole NaN cloud) go last, in index order."""
    sizes = [600, 300, 5, 700]
    points, offset = make_ragged(sizes, 2, dtype, seed=11)
    points[[3, 17, 599], 0] = float("nan")
    points[600, 1] = float("nan")  # first row of cloud 1
    points[900:905] = float("nan")  # all of cloud 2
    points[1000, :] = 1e18  # far but finite (inf coordinates are refused, docs/ops.md)
    for ratio in (0.5, 1.0):
        cpu, gpu = cpu_and_cuda(points, offset, ratio)
        assert torch.equal(gpu, cpu)
    assert gpu[-sizes[-1] - sizes[-2]:-sizes[-1]].tolist() == list(range(900, 905))


def test_int32_offsets(warps):
    points, offset = make_ragged(radar_sizes(16, 300, 900, seed=4), 2, torch.float32, seed=4,
                                 offset_dtype=torch.int32)
    cpu, gpu = cpu_and_cuda(points, offset)
    assert torch.equal(gpu, cpu)


@pytest.mark.parametrize("w", WARPS)
@pytest.mark.parametrize("delta", [-1, 0, 1])
def test_register_capacity_edges(monkeypatch, w, delta):
    """Clouds one row below, at and above the forced warp count's register capacity
    (rows beyond it are kept in global scratch) and a cloud of several capacities."""
    monkeypatch.setenv("GRT_FPS_SMALL_WARPS", w)
    cap = int(w) * 32 * ITEMS
    sizes = [cap + delta, 3, cap + delta, 2 * cap + 5]
    points, offset = make_ragged(sizes, 2, torch.float32, seed=cap + delta)
    cpu, gpu = cpu_and_cuda(points, offset, 0.25)
    assert torch.equal(gpu, cpu)


@pytest.mark.parametrize("mean", [MAX_MEAN_ROWS - 1, MAX_MEAN_ROWS, MAX_MEAN_ROWS + 1])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_size_limit_edges(monkeypatch, mean, dtype):
    """Batches whose mean cloud size is just below / at / above the small kernel's limit
    (above it the multi-block kernel runs): identical indices either way."""
    monkeypatch.delenv("GRT_FPS_SMALL_WARPS", raising=False)
    sizes = [mean - 100, mean + 100, mean]
    points, offset = make_ragged(sizes, 2, dtype, seed=mean)
    cpu, gpu = cpu_and_cuda(points, offset, 0.25)
    assert torch.equal(gpu, cpu)


def test_small_and_multi_block_kernels_agree(monkeypatch):
    points, offset = make_ragged(radar_sizes(32, 300, 900, seed=8), 3, torch.float32, seed=8)
    new_offset = grt.ops.sample_offsets(offset, 0.5).cuda()
    points, offset = points.cuda(), offset.cuda()
    results = []
    for w in ("0", "1", "2", "4", "8"):
        monkeypatch.setenv("GRT_FPS_SMALL_WARPS", w)
        results.append(grt.ops.fps(points, offset, new_offset).cpu())
    assert all(torch.equal(r, results[0]) for r in results[1:])


def test_surplus_samples_are_minus_one(warps):
    """Trusted CUDA offsets asking a cloud for more samples than it has rows: the
    surplus slots hold -1 and the rest equal the CPU's full sampling."""
    points, offset = make_ragged([10, 4, 6], 2, torch.float32, seed=2)
    idx = torch.ops.grt.fps(points.cuda(), offset.cuda(), torch.tensor([12, 16, 22], device="cuda"), 22).cpu()
    full = grt.ops.fps(points, offset, offset.clone())
    assert torch.equal(idx[:10], full[:10]) and idx[10:12].tolist() == [-1, -1]
    assert torch.equal(idx[12:16], full[10:14]) and torch.equal(idx[16:22], full[14:20])


def test_under_cuda_graph_capture():
    """Sync-free: the small kernel runs inside a captured CUDA graph."""
    points, offset = make_ragged([700] * 32, 2, torch.float32, seed=1)
    new_offset = grt.ops.sample_offsets(offset, 0.5)
    expect = grt.ops.fps(points, offset, new_offset)
    p, o, no = points.cuda(), offset.cuda(), new_offset.cuda()
    m = int(new_offset[-1])
    grt.ops.fps(p, o, no, num_samples=m)  # warm-up outside the graph
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = grt.ops.fps(p, o, no, num_samples=m)
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(out.cpu(), expect)
