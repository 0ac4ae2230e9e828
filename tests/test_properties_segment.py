"""Property-based tests (hypothesis) of grt.ops.segment_softmax.

Hypothesis draws ragged batches: empty clouds anywhere (leading, trailing,
consecutive), one-row clouds, 2-D and 3-D scores, K = 1, channel counts that
are not multiples of 16, masks with all-masked rows and clouds, large score
ranges.  On the CPU the float64 kernels must match the float64 twin, forward
and gradient, and the weights must sum to 1 (or average 1) per cloud and
channel; on a GPU the CUDA kernels must match the CPU ones.
"""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import requires_cuda
from grt.ops.reference import segment_softmax as twin

fused = torch.ops.grt.segment_softmax.default
SETTINGS = settings(max_examples=40, deadline=None)


@st.composite
def cases(draw):
    """(scores, offset, mask, mean_one, grad): float64 CPU tensors."""
    sizes = draw(st.lists(st.integers(0, 12), min_size=1, max_size=6))
    n = sum(sizes)
    k = draw(st.sampled_from([None, 1, 2, 5, 9]))
    c = draw(st.sampled_from([1, 3, 7, 16, 17, 33]))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    scale = draw(st.sampled_from([0.01, 1.0, 30.0]))
    shape = (n, c) if k is None else (n, k, c)
    scores = torch.randn(shape, generator=g, dtype=torch.float64) * scale
    mask = None
    if k is not None and draw(st.booleans()):
        mask = torch.rand(n, k, generator=g) > draw(st.sampled_from([0.0, 0.5, 0.9]))
    offset = torch.tensor(sizes, dtype=torch.int64).cumsum(0)
    return scores, offset, mask, draw(st.booleans()), torch.randn(shape, generator=g, dtype=torch.float64)


def forward_backward(fn, case, device="cpu"):
    scores, offset, mask, mean_one, grad = case
    x = scores.to(device).requires_grad_(True)
    w = fn(x, offset.to(device), None if mask is None else mask.to(device), mean_one)
    (gx,) = torch.autograd.grad(w, x, grad.to(device))
    return w.detach().cpu(), gx.cpu()


@SETTINGS
@given(cases())
def test_cpu_matches_twin(case):
    w, gx = forward_backward(fused, case)
    w_ref, gx_ref = forward_backward(twin, case)
    torch.testing.assert_close(w, w_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gx, gx_ref, rtol=1e-10, atol=1e-10)


@SETTINGS
@given(cases())
def test_weights_sum_or_average_to_one(case):
    scores, offset, mask, mean_one, _ = case
    w = fused(scores, offset, mask, mean_one)
    k = w.shape[1] if w.dim() == 3 else 1
    start = 0
    for end in offset.tolist():
        rows = w[start:end].reshape(end - start, k, w.shape[-1])
        valid = torch.ones(rows.shape[:2], dtype=torch.bool) if mask is None else mask[start:end].reshape(rows.shape[:2])
        entries = int(valid.sum())
        total = rows.sum(dim=(0, 1))
        want = torch.full_like(total, float(entries) if mean_one else 1.0) if entries else torch.zeros_like(total)
        torch.testing.assert_close(total, want, rtol=1e-12, atol=1e-12)
        assert bool((rows[~valid] == 0).all())
        start = end


@requires_cuda
@SETTINGS
@given(cases())
def test_cuda_matches_cpu(case):
    w, gx = forward_backward(fused, case, "cuda")
    w_cpu, gx_cpu = forward_backward(fused, case)
    torch.testing.assert_close(w, w_cpu, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gx, gx_cpu, rtol=1e-10, atol=1e-10)
