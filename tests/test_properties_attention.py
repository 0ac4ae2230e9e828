"""Property-based tests (hypothesis) of grt.ops.gaussian_vector_attention.

Hypothesis draws ragged neighbour lists: -1 padding anywhere, rows without any
neighbour, duplicate neighbours, K = 1, channel counts that are not multiples
of 4 or 8, cross attention (M != N, M = 0), both modes and both pe_in_value.
On the CPU the float64 kernels must match the float64 pure-PyTorch reference,
forward and all four gradients; on a GPU the CUDA kernels must match the CPU
ones (float64 tightly, float32 to float32 accuracy).
"""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import requires_cuda
from grt.ops import gaussian_vector_attention as gva
from grt.ops.reference import gaussian_vector_attention as ref_gva

SETTINGS = settings(max_examples=40, deadline=None)


@st.composite
def cases(draw):
    """(q, k, v, pe, idx, mode, pe_in_value, grad_out): float64 CPU tensors."""
    n = draw(st.integers(0, 9))
    m = draw(st.integers(0, 9))
    kk = draw(st.integers(1, 6))
    c = draw(st.sampled_from([1, 2, 3, 5, 6, 7, 8, 13, 16]))
    # few distinct keys make duplicates likely; -1 is the padding
    entry = st.integers(-1, m - 1)
    rows = draw(st.lists(st.lists(entry, min_size=kk, max_size=kk), min_size=n, max_size=n))
    if n and draw(st.booleans()):
        rows[draw(st.integers(0, n - 1))] = [-1] * kk  # a row with no neighbour
    idx = torch.tensor(rows, dtype=torch.int64).reshape(n, kk)
    scale = draw(st.sampled_from([0.1, 1.0, 4.0]))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    rnd = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    q, k, v, pe = rnd(n, c) * scale, rnd(m, c) * scale, rnd(m, c), rnd(n, kk, c) * scale
    mode = draw(st.sampled_from(["gaussian", "softmax"]))
    return q, k, v, pe, idx, mode, draw(st.booleans()), rnd(n, c)


def forward_backward(fn, case, device="cpu", dtype=torch.float64):
    """out and the grads of q, k, v, pe (CPU float64) for grad_out."""
    q, k, v, pe, idx, mode, piv, grad_out = case
    leaves = [t.to(device, dtype).requires_grad_(True) for t in (q, k, v, pe)]
    out = fn(*leaves, idx.to(device), mode, piv)
    grads = torch.autograd.grad(out, leaves, grad_out.to(device, dtype), allow_unused=True)
    grads = [torch.zeros_like(t) if gr is None else gr for gr, t in zip(grads, leaves)]
    return [t.detach().double().cpu() for t in (out, *grads)]


def close(got, want, rtol, atol):
    for name, a, b in zip(("out", "grad_q", "grad_k", "grad_v", "grad_pe"), got, want):
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol, msg=lambda s: f"{name}: {s}")


@SETTINGS
@given(cases())
def test_cpu_matches_float64_reference(case):
    got = forward_backward(gva, case)
    close(got, forward_backward(ref_gva, case), rtol=1e-10, atol=1e-12)
    empty = (case[4] < 0).all(dim=1)
    assert torch.all(got[0][empty] == 0)  # a row without neighbours gives exactly 0


@requires_cuda
@SETTINGS
@given(cases(), st.booleans())
def test_cuda_matches_cpu(case, deterministic):
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(deterministic)
    try:
        cuda64 = forward_backward(gva, case, "cuda")
        cuda32 = forward_backward(gva, case, "cuda", torch.float32)
    finally:
        torch.use_deterministic_algorithms(prev)
    cpu64 = forward_backward(gva, case)
    close(cuda64, cpu64, rtol=1e-10, atol=1e-12)
    close(cuda32, cpu64, rtol=1e-4, atol=1e-4)
