"""grt.ops.layer_norm_gelu: GELU(LayerNorm(x)) (+ residual) against its pure-PyTorch twin.

The twin (PyTorch's layer_norm, exact GELU and add) is the specification: values and the
gradients of x, weight, bias and residual are compared with it on every device, for every
width class of the CUDA kernels (channels per lane 1 to 16, and the wide-row path), then the
edge cases, the errors, autocast, torch.compile and the repeatability of the CUDA backward.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import grt
from grt.ops import reference

from conftest import DEVICES, requires_cuda

# The op itself (with its C++ autograd): grt.ops.layer_norm_gelu sends CUDA tensors to the twin
# under GRT_LAYER_NORM_GELU_CUDA=0 (grt.ops.norm.CUDA_KERNELS); these tests check the kernels.
fused = torch.ops.grt.layer_norm_gelu.default

TOL = {torch.float64: 1e-10, torch.float32: 2e-5, torch.float16: 1e-2, torch.bfloat16: 2e-2}


def _inputs(gen, n, c, dtype, device, residual=True):
    mk = lambda *s, scale=1.0: (torch.randn(*s, generator=gen, dtype=torch.float64) * scale).to(device, dtype)  # noqa: E731
    x = mk(n, c, scale=3.0) + 1.5
    w = mk(c) * 0.5 + 1.0
    b = mk(c) * 0.3
    r = mk(n, c) if residual else None
    return x, w, b, r


def _err(a, b):
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm().clamp_min(1.0))  # absolute where the value is ~0 (C = 1: grad_x)


def _run(fn, x, w, b, r, g):
    leaves = [t.detach().clone().requires_grad_() for t in (x, w, b) + ((r,) if r is not None else ())]
    y = fn(*leaves[:3], 1e-5, leaves[3] if r is not None else None)
    y = y[0] if isinstance(y, tuple) else y
    y.backward(g)
    return y, [t.grad for t in leaves]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("c", [1, 7, 32, 33, 64, 100, 128, 256, 300, 512, 513, 700])
@pytest.mark.parametrize("residual", [False, True])
def test_matches_twin_values_and_gradients(device, dtype, c, residual):
    gen = torch.Generator().manual_seed(c * 10 + residual)
    n = 37
    x, w, b, r = _inputs(gen, n, c, dtype, device, residual)
    g = torch.randn(n, c, generator=gen, dtype=torch.float64).to(device, dtype)
    # the twin in float64 on the same (rounded) inputs measures the kernel's own error
    y1, g1 = _run(fused, x, w, b, r, g)
    y2, g2 = _run(reference.layer_norm_gelu, *(t.double() if t is not None else None for t in (x, w, b, r)),
                  g.double())
    assert y1.dtype == dtype and y1.shape == x.shape and y1.device == x.device
    tol = TOL[dtype]
    assert _err(y1, y2) < tol
    for name, a, e in zip(("x", "weight", "bias", "residual"), g1, g2):
        assert a.dtype == dtype, name
        assert _err(a, e) < tol * (4 if name != "residual" else 1), name


@pytest.mark.parametrize("device", DEVICES)
def test_statistics_are_returned_in_the_accumulation_type(device):
    gen = torch.Generator().manual_seed(3)
    for dtype in (torch.float64, torch.float32, torch.bfloat16):
        x, w, b, _ = _inputs(gen, 11, 40, dtype, device, residual=False)
        y, mean, rstd = fused(x, w, b, 1e-5, None)
        want = torch.float64 if dtype == torch.float64 else torch.float32
        assert mean.dtype == rstd.dtype == want and mean.shape == rstd.shape == (11,)
        xd = x.double()
        torch.testing.assert_close(mean.double(), xd.mean(1), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(rstd.double(), (xd.var(1, unbiased=False) + 1e-5).rsqrt(), rtol=1e-4, atol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_empty_rows_and_constant_rows(device):
    gen = torch.Generator().manual_seed(4)
    x, w, b, _ = _inputs(gen, 0, 16, torch.float32, device, residual=False)
    x.requires_grad_()
    y = grt.ops.layer_norm_gelu(x, w, b)
    assert y.shape == (0, 16)
    y.sum().backward()
    assert x.grad.shape == (0, 16)
    # a constant row: variance 0, h = 0, y = GELU(bias); finite gradients
    x = torch.full((3, 16), 2.5, device=device, requires_grad=True)
    wl = w.clone().requires_grad_()
    bl = b.clone().requires_grad_()
    y = fused(x, wl, bl, 1e-5, None)[0]
    torch.testing.assert_close(y, F.gelu(b).expand(3, 16))
    y.sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(wl.grad).all()
    torch.testing.assert_close(bl.grad, 3 * _gelu_grad(b.double()).float())


def _gelu_grad(a):
    a = a.clone().requires_grad_()
    F.gelu(a).sum().backward()
    return a.grad


@pytest.mark.parametrize("device", DEVICES)
def test_nan_row_stays_in_its_row(device):
    gen = torch.Generator().manual_seed(5)
    x, w, b, _ = _inputs(gen, 4, 24, torch.float32, device, residual=False)
    x[1, 3] = float("nan")
    y = fused(x, w, b, 1e-5, None)[0]
    assert torch.isnan(y[1]).all()
    assert torch.isfinite(y[[0, 2, 3]]).all()


def test_wrapper_shapes_autocast_mixed_dtypes_and_reference():
    gen = torch.Generator().manual_seed(6)
    x, w, b, r = _inputs(gen, 30, 20, torch.float32, "cpu")
    # any leading dimensions
    x3 = x.reshape(5, 6, 20)
    torch.testing.assert_close(grt.ops.layer_norm_gelu(x3, w, b, residual=r.reshape(5, 6, 20)),
                               reference.layer_norm_gelu(x3, w, b, residual=r.reshape(5, 6, 20)))
    # CPU autocast: what F.layer_norm does there (the input's dtype)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        xb = x.bfloat16()
        got = grt.ops.layer_norm_gelu(xb, w, b)
        want = reference.layer_norm_gelu(xb, w, b)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got, want)
    # a residual of another dtype is added after the op, with PyTorch's promotion
    got = grt.ops.layer_norm_gelu(x, w, b, residual=r.double())
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, reference.layer_norm_gelu(x, w, b, residual=r.double()))
    # weights of another dtype follow the twin (PyTorch's behaviour, whatever it is)
    with pytest.raises(RuntimeError):
        reference.layer_norm_gelu(x.double(), w, b)
    with pytest.raises(RuntimeError):
        grt.ops.layer_norm_gelu(x.double(), w, b)
    # a norm without affine parameters (None) follows the twin
    torch.testing.assert_close(grt.ops.layer_norm_gelu(x, None, None), F.gelu(F.layer_norm(x, (20,))))
    with grt.ops.use_reference():
        torch.testing.assert_close(grt.ops.layer_norm_gelu(x, w, b, 1e-3), F.gelu(F.layer_norm(x, (20,), w, b, 1e-3)))


def test_bad_inputs_raise_clear_errors():
    x = torch.randn(4, 8)
    w, b = torch.ones(8), torch.zeros(8)
    with pytest.raises(ValueError, match="layer_norm_gelu: x must be a 2-D"):
        fused(x.reshape(2, 2, 8), w, b, 1e-5, None)
    with pytest.raises(TypeError, match="layer_norm_gelu: x must be a floating"):
        fused(x.long(), w.long(), b.long(), 1e-5, None)
    with pytest.raises(ValueError, match=r"layer_norm_gelu: weight must be \(C,\)"):
        fused(x, torch.ones(7), b, 1e-5, None)
    with pytest.raises(TypeError, match="layer_norm_gelu: bias must have the dtype of x"):
        fused(x, w, b.double(), 1e-5, None)
    with pytest.raises(ValueError, match="layer_norm_gelu: residual must have the shape of x"):
        fused(x, w, b, 1e-5, torch.zeros(4, 7))
    # the wrapper's inputs that go to the twin get the same kind of message, naming the argument
    with pytest.raises(ValueError, match="layer_norm_gelu: residual must have the shape of x"):
        grt.ops.layer_norm_gelu(x, w, b, residual=torch.zeros(4, 7))
    with pytest.raises(ValueError, match="layer_norm_gelu: residual must have the shape of x"):
        grt.ops.layer_norm_gelu(x, w, b, residual=torch.zeros(3, 4, 8))  # would widen the result
    torch.testing.assert_close(grt.ops.layer_norm_gelu(x, w, b, residual=torch.ones(1, 8)),
                               grt.ops.layer_norm_gelu(x, w, b) + 1)  # broadcasting to x's shape is kept
    with pytest.raises(ValueError, match="layer_norm_gelu: x must have at least one dimension"):
        grt.ops.layer_norm_gelu(torch.tensor(1.0), w[:1], b[:1])
    with pytest.raises(TypeError, match="layer_norm_gelu: x must be a floating"):
        grt.ops.layer_norm_gelu(x.long(), w, b)
    with pytest.raises(TypeError, match="layer_norm_gelu: x must be a tensor"):
        grt.ops.layer_norm_gelu(x.tolist(), w, b)
    with pytest.raises(ValueError, match="layer_norm_gelu: eps must be finite"):
        fused(x, w, b, float("nan"), None)
    with pytest.raises(ValueError, match="layer_norm_gelu: eps must be finite"):
        fused(x, w, b, -1.0, None)
    # the wrapper takes numpy's scalars as numbers, so they meet the same check (not the twin's none)
    with pytest.raises(ValueError, match="layer_norm_gelu: eps must be finite"):
        grt.ops.layer_norm_gelu(x, w, b, np.float32("nan"))
    assert torch.equal(grt.ops.layer_norm_gelu(x, w, b, np.float64(1e-5)), grt.ops.layer_norm_gelu(x, w, b, 1e-5))
    with pytest.raises(ValueError, match="layer_norm_gelu: x must have 1 to"):
        fused(torch.zeros(4, 0), torch.ones(0), torch.zeros(0), 1e-5, None)
    y, mean, rstd = fused(x, w, b, 1e-5, None)
    with pytest.raises(TypeError, match="layer_norm_gelu: mean must be Float for Float x"):
        torch.ops.grt.layer_norm_gelu_backward(y, x, w, b, mean.double(), rstd)
    with pytest.raises(ValueError, match=r"layer_norm_gelu: rstd must be \(N,\)"):
        torch.ops.grt.layer_norm_gelu_backward(y, x, w, b, mean, rstd[:3])


def test_double_backward_raises():
    x = torch.randn(5, 6, dtype=torch.float64, requires_grad=True)
    w = torch.ones(6, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    y = fused(x, w, b, 1e-5, None)[0]
    (gx,) = torch.autograd.grad(y.square().sum(), x, create_graph=True)
    with pytest.raises(NotImplementedError, match="double backward"):
        gx.sum().backward()


@pytest.mark.parametrize("device", DEVICES)
def test_backward_fills_no_zero_gradient_for_the_statistics(device):
    """mean and rstd take no gradient, and none is materialised: the backward runs the fused
    backward op and no zero fill (two per call, 70 per training step of the network, before)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Ops(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.names = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.names.append(func.__name__.split(".")[0])
            return func(*args, **(kwargs or {}))

    gen = torch.Generator().manual_seed(8)
    x, w, b, r = (t.requires_grad_() for t in _inputs(gen, 40, 32, torch.float32, device))
    y, mean, rstd = fused(x, w, b, 1e-5, r)
    assert not (mean.requires_grad or rstd.requires_grad)
    g = torch.randn_like(y)
    with Ops() as ops:
        y.backward(g)
    assert "layer_norm_gelu_backward" in ops.names
    assert not {"zeros", "zeros_like", "fill", "zero"} & set(ops.names), ops.names
    torch.testing.assert_close(r.grad, g)


def test_gradcheck_float64():
    gen = torch.Generator().manual_seed(7)
    x, w, b, r = (t.requires_grad_() for t in _inputs(gen, 6, 9, torch.float64, "cpu"))
    assert torch.autograd.gradcheck(lambda *a: fused(*a[:3], 1e-5, a[3])[0], (x, w, b, r))


def test_opcheck_and_compile_fullgraph():
    gen = torch.Generator().manual_seed(8)
    x, w, b, r = _inputs(gen, 10, 12, torch.float32, "cpu")
    torch.library.opcheck(torch.ops.grt.layer_norm_gelu, (x, w, b, 1e-5, r))
    torch.library.opcheck(torch.ops.grt.layer_norm_gelu, (x, w, b, 1e-5, None))
    fn = torch.compile(lambda x, w, b, r: grt.ops.layer_norm_gelu(x, w, b, residual=r), fullgraph=True,
                       backend="aot_eager")
    leaves = [t.clone().requires_grad_() for t in (x, w, b, r)]
    fn(*leaves).sum().backward()
    want = [t.clone().requires_grad_() for t in (x, w, b, r)]
    reference.layer_norm_gelu(*want[:3], residual=want[3]).sum().backward()
    for a, e in zip(leaves, want):
        torch.testing.assert_close(a.grad, e.grad, rtol=1e-5, atol=1e-5)


@requires_cuda
@pytest.mark.parametrize("c", [32, 64, 128, 256, 512])
def test_cuda_backward_bitwise_repeatable_and_matches_cpu(c):
    gen = torch.Generator().manual_seed(c)
    n = 20_000 // (c // 32)  # a radar level: N * C about constant
    x, w, b, r = _inputs(gen, n, c, torch.float32, "cpu")
    g = torch.randn(n, c, generator=gen)
    cpu = _run(fused, x, w, b, r, g)
    runs = [_run(fused, *(t.cuda() for t in (x, w, b, r)), g.cuda()) for _ in range(2)]
    for a, e in zip(runs[0][1], runs[1][1]):
        assert torch.equal(a, e)
    assert _err(runs[0][0].cpu(), cpu[0]) < 1e-5
    for a, e in zip(runs[0][1], cpu[1]):
        assert _err(a.cpu(), e) < 1e-4


@requires_cuda
def test_cuda_network_widths_under_autocast_and_wrapper(monkeypatch):
    monkeypatch.setattr(grt.ops.norm, "CUDA_KERNELS", True)
    gen = torch.Generator().manual_seed(9)
    x, w, b, r = (t.cuda() for t in _inputs(gen, 500, 64, torch.float32, "cpu"))
    with torch.autocast("cuda", dtype=torch.bfloat16):
        got = grt.ops.layer_norm_gelu(x.bfloat16(), w, b, residual=r)
        want = reference.layer_norm_gelu(x.bfloat16(), w, b, residual=r)
    assert got.dtype == want.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
