"""grt.ops.segment_softmax: the fused cloud-wide softmax of ADS / AUS against its pure-PyTorch twin.

The twin (grt.ops.reference.segment_softmax, built on grt.nn.segment_softmax)
is the specification: values and gradients are compared with it on every
device, then the edge cases (empty and all-masked clouds, one cloud, NaN,
int32 offsets), the errors and the determinism of the kernels.
"""

from __future__ import annotations

import pytest
import torch

import grt
from grt.ops import reference

from conftest import DEVICES, make_offset, requires_cuda

SIZES = (5, 0, 17, 1, 300, 2)

# The op itself (with its C++ autograd): grt.ops.segment_softmax sends CUDA tensors to the twin
# under GRT_SEGMENT_SOFTMAX_CUDA=0 (grt.ops.segment.CUDA_KERNELS), and these tests check the kernels.
fused = torch.ops.grt.segment_softmax.default


def _case(gen, sizes, k, channels, dtype, device, masked):
    n = sum(sizes)
    shape = (n, channels) if k is None else (n, k, channels)
    x = (torch.randn(shape, generator=gen, dtype=torch.float64) * 3).to(dtype)
    mask = None
    if masked and k is not None:
        mask = torch.rand(n, k, generator=gen) > 0.3
    return x.to(device), make_offset(sizes, device=device), None if mask is None else mask.to(device)


def _rel_err(a, b):
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("k", [None, 1, 9])
@pytest.mark.parametrize("mean_one", [False, True])
def test_matches_twin_values_and_gradients(device, dtype, k, mean_one):
    gen = torch.Generator().manual_seed(hash((str(dtype), k, mean_one)) % 2**31)
    x, offset, mask = _case(gen, SIZES, k, 70, dtype, device, masked=True)
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    w1 = fused(x1, offset, mask, mean_one)
    w2 = reference.segment_softmax(x2, offset, mask, mean_one)
    assert w1.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    assert w1.shape == x.shape and w1.device == x.device
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert _rel_err(w1, w2) < tol
    g = torch.randn(w1.shape, generator=gen, dtype=w1.dtype).to(device)
    (w1 * g).sum().backward()
    (w2 * g).sum().backward()
    assert x1.grad.dtype == dtype
    # half-precision gradients are rounded once to the storage type by both
    gtol = tol if dtype in (torch.float64, torch.float32) else 8e-3
    assert _rel_err(x1.grad, x2.grad) < gtol


@pytest.mark.parametrize("device", DEVICES)
def test_sums_per_cloud_and_channel(device):
    gen = torch.Generator().manual_seed(1)
    x, offset, mask = _case(gen, SIZES, 9, 33, torch.float64, device, masked=True)
    w = fused(x, offset, mask, mean_one=False)
    wm = fused(x, offset, mask, mean_one=True)
    start = 0
    for size, end in zip(SIZES, offset.tolist()):
        rows = slice(start, end)
        entries = int(mask[rows].sum())
        if entries:
            torch.testing.assert_close(w[rows].sum(dim=(0, 1)), torch.ones(33, dtype=torch.float64, device=device))
            torch.testing.assert_close(wm[rows].sum(dim=(0, 1)),
                                       torch.full((33,), float(entries), dtype=torch.float64, device=device))
        assert bool((w[rows][~mask[rows]] == 0).all())
        start = end


@pytest.mark.parametrize("device", DEVICES)
def test_all_masked_and_empty_clouds_give_zero_weight_and_gradient(device):
    x = torch.randn(6, 3, 4, dtype=torch.float64, device=device, requires_grad=True)
    offset = torch.tensor([2, 2, 6], device=device)
    mask = torch.ones(6, 3, dtype=torch.bool, device=device)
    mask[:2] = False  # cloud 0: every entry masked
    w = fused(x, offset, mask, mean_one=True)
    assert bool((w[:2] == 0).all()) and bool(torch.isfinite(w).all())
    w.sum().backward()
    assert bool((x.grad[:2] == 0).all()) and bool(torch.isfinite(x.grad).all())


@pytest.mark.parametrize("device", DEVICES)
def test_gradcheck(device):
    gen = torch.Generator().manual_seed(2)
    x, offset, mask = _case(gen, (4, 0, 7), 3, 5, torch.float64, device, masked=True)
    x.requires_grad_()
    for mean_one in (False, True):
        assert torch.autograd.gradcheck(lambda s: fused(s, offset, mask, mean_one), (x,))
        assert torch.autograd.gradcheck(lambda s: fused(s[:, 0], offset, None, mean_one), (x,))


@pytest.mark.parametrize("device", DEVICES)
def test_one_cloud_int32_offsets_and_nan(device):
    gen = torch.Generator().manual_seed(3)
    x, _, mask = _case(gen, (50,), 9, 40, torch.float32, device, masked=True)
    off32 = torch.tensor([50], dtype=torch.int32, device=device)
    w = fused(x, off32, mask, True)
    torch.testing.assert_close(w, reference.segment_softmax(x, off32.long(), mask, True), rtol=2e-6, atol=1e-6)
    x[3, 0, 7] = float("nan")
    mask[3, 0] = True
    w = fused(x, off32, mask, True)
    assert bool(w[..., 7].isnan().all())  # NaN spreads over its cloud's channel, no further
    assert bool(torch.isfinite(torch.cat([w[..., :7], w[..., 8:]], -1)).all())


@pytest.mark.parametrize("device", DEVICES)
def test_list_and_numpy_offsets_are_converted(device):
    import numpy as np

    gen = torch.Generator().manual_seed(8)
    x = torch.randn(10, 3, generator=gen).to(device)
    want = grt.ops.segment_softmax(x, make_offset([4, 6], device=device))
    for off in ([4, 10], np.array([4, 10], dtype=np.int32)):
        assert torch.equal(grt.ops.segment_softmax(x, off), want)
    with pytest.raises(ValueError, match="non-decreasing"):
        grt.ops.segment_softmax(x.cpu(), [6, 4, 10])
    assert grt.ops.sample_offsets([3, 3, 7], 0.5).tolist() == [2, 2, 4]
    assert grt.ops.sample_offsets(np.array([3, 4], dtype=np.int32), 0.5).dtype == torch.int32


@pytest.mark.parametrize("device", DEVICES)
def test_empty_batch(device):
    x = torch.zeros(0, 9, 8, device=device)
    assert fused(x, torch.zeros(0, dtype=torch.int64, device=device), None, False).shape == (0, 9, 8)
    assert fused(x, torch.tensor([0, 0], device=device), None, True).shape == (0, 9, 8)


def test_double_backward_raises():
    x = torch.randn(5, 2, 3, dtype=torch.float64, requires_grad=True)
    w = fused(x, torch.tensor([5]), None, True)
    (g,) = torch.autograd.grad((w * w).sum(), x, create_graph=True)
    with pytest.raises(NotImplementedError, match="double backward"):
        g.sum().backward()


@pytest.mark.parametrize("bad, match, exc", [
    (dict(scores=torch.zeros(4)), r"scores must be \(N, C\) or \(N, K, C\)", ValueError),
    (dict(scores=torch.zeros(4, 2, dtype=torch.int64)), "scores must be a floating tensor", TypeError),
    (dict(offset=torch.tensor([2, 3])), r"offset\[-1\] must equal the number of rows of scores \(4\)", ValueError),
    (dict(offset=torch.tensor([3, 2, 4])), "offset must be non-decreasing", ValueError),
    (dict(offset=torch.tensor([4.0])), "offset must be int32 or int64", TypeError),
    (dict(offset=torch.tensor([[4]])), "offset must be a 1-D tensor", ValueError),
    (dict(mask=torch.ones(4, 2)), "mask must be bool", TypeError),
    (dict(mask=torch.ones(4, 3, dtype=torch.bool)), r"mask must be \(N, K\) = \(4, 2\)", ValueError),
    (dict(scores=torch.zeros(4, 2), mask=torch.ones(4, 2, dtype=torch.bool)), "mask is only for", ValueError),
    (dict(offset=torch.tensor([4], device="meta")), "offset is on meta but scores is on cpu", ValueError),
])
def test_bad_arguments_name_the_argument(bad, match, exc):
    args = dict(scores=torch.zeros(4, 2, 3), offset=torch.tensor([4]), mask=None)
    args.update(bad)
    with pytest.raises(exc, match=match) as info:
        grt.ops.segment_softmax(args["scores"], args["offset"], args["mask"])
    message = str(info.value)
    # the op's name starts the message once, however often the argument is named in it
    assert message.startswith("segment_softmax: ") and message.count("segment_softmax") == 1, message


@pytest.mark.parametrize("device", DEVICES)
def test_bitwise_repeatable(device):
    gen = torch.Generator().manual_seed(4)
    x, offset, mask = _case(gen, (900, 400, 1200), 9, 64, torch.float32, device, masked=True)
    x.requires_grad_()
    runs = []
    for _ in range(2):
        w = fused(x, offset, mask, True)
        (gx,) = torch.autograd.grad(w.square().sum(), x)
        runs.append((w, gx))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("k, channels", [(None, 64), (9, 32)])
def test_float32_sums_of_a_large_cloud_stay_accurate(device, k, channels):
    # 20,000 points x 9 entries: a float32 sum in one running total drifts by ~2e-4 relative
    # (the CPU kernel did, before its sums were blocked); the float64 twin is the yardstick
    gen = torch.Generator().manual_seed(7)
    x, offset, mask = _case(gen, (20000, 700), k, channels, torch.float32, device, masked=True)
    x.requires_grad_()
    w = fused(x, offset, mask, True)
    g = torch.randn(w.shape, generator=gen).to(device)
    (gx,) = torch.autograd.grad((w * g).sum(), x)
    x64 = x.detach().double().requires_grad_()
    w64 = reference.segment_softmax(x64, offset, mask, True)
    (gx64,) = torch.autograd.grad((w64 * g.double()).sum(), x64)
    assert _rel_err(w, w64) < 1e-5
    assert _rel_err(gx, gx64) < 1e-5


@requires_cuda
@pytest.mark.parametrize("k, channels", [(None, 512), (9, 32), (9, 45), (1, 3)])
def test_cuda_matches_cpu_on_large_clouds(k, channels):
    # one large cloud (many blocks per cloud) and a radar batch (many clouds)
    gen = torch.Generator().manual_seed(5)
    for sizes in ((20000,), tuple(range(300, 940, 20))):
        x, offset, mask = _case(gen, sizes, k, channels, torch.float32, "cpu", masked=True)
        x.requires_grad_()
        w = fused(x, offset, mask, True)
        (gx,) = torch.autograd.grad((w * w.detach().flip(0)).sum(), x)
        xc = x.detach().cuda().requires_grad_()
        wc = fused(xc, offset.cuda(), None if mask is None else mask.cuda(), True)
        (gxc,) = torch.autograd.grad((wc * wc.detach().flip(0)).sum(), xc)
        assert _rel_err(wc.cpu(), w) < 1e-5
        assert _rel_err(gxc.cpu(), gx) < 1e-4


@pytest.mark.parametrize("device", DEVICES)
def test_wrapper_runs_the_kernels_or_the_twin(device, monkeypatch):
    gen = torch.Generator().manual_seed(6)
    x, offset, mask = _case(gen, (7, 3), 4, 5, torch.float64, device, masked=True)
    twin = reference.segment_softmax(x, offset, mask, True)
    assert torch.equal(grt.ops.segment_softmax(x, offset, mask, True),
                       fused(x, offset, mask, True) if device == "cpu" or grt.ops.segment.CUDA_KERNELS else twin)
    monkeypatch.setattr(grt.ops.segment, "CUDA_KERNELS", True)
    assert torch.equal(grt.ops.segment_softmax(x, offset, mask, True), fused(x, offset, mask, True))
    with grt.ops.use_reference():
        assert torch.equal(grt.ops.segment_softmax(x, offset, mask, True), twin)
        if device == "cpu":  # the twin checks host offsets as the op does, one cloud too
            for bad, match in ((offset.flip(0), "non-decreasing"), (offset[:1], r"offset\[-1\] must equal")):
                with pytest.raises(ValueError, match=match):
                    grt.ops.segment_softmax(x, bad, mask, True)


def test_compiles_fullgraph():
    x = torch.randn(30, 9, 8)
    offset = torch.tensor([10, 30])
    mask = torch.rand(30, 9) > 0.2
    fn = torch.compile(lambda s: grt.ops.segment_softmax(s, offset, mask, True) * 2, fullgraph=True,
                       backend="aot_eager")
    torch.testing.assert_close(fn(x), fused(x, offset, mask, True) * 2)


def test_twin_of_an_empty_cloud_stays_in_the_graph():
    # found by tests/test_properties_segment.py: the twin's one-cloud path returned a detached zeros_like
    x = torch.zeros(0, 3, dtype=torch.float64, requires_grad=True)
    for fn in (fused, reference.segment_softmax):
        w = fn(x, torch.tensor([0]), None, False)
        assert w.requires_grad
        (g,) = torch.autograd.grad(w.sum(), x)
        assert g.shape == x.shape


def test_segment_ids_must_name_existing_segments():
    """grt.nn.segment_softmax: ids outside [0, num_segments) are refused on the CPU, also for one
    segment, which reduces over all rows without the ids (ids 0, 1, 0, 1 were ignored)."""
    from grt.nn import segment_softmax as by_ids

    scores = torch.randn(6, 3, generator=torch.Generator().manual_seed(2))
    ids = torch.tensor([0, 1, 0, 1, 0, 1])
    w = by_ids(scores, ids, 2)
    assert torch.allclose(w[ids == 0].sum(0), torch.ones(3)) and torch.allclose(w[ids == 1].sum(0), torch.ones(3))
    assert torch.allclose(by_ids(scores, torch.zeros(6, dtype=torch.int64), 1), by_ids(scores, None, 1))
    for bad, segments in ((ids, 1), (ids - 1, 2), (ids + 1, 2)):
        with pytest.raises(ValueError, match=rf"ids must be in \[0, num_segments={segments}\)"):
            by_ids(scores, bad, segments)
