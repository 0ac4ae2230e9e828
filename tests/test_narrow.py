"""grt.ops.narrow_linear: F.linear for layers with a few input features, by grt's CPU kernel."""

import pytest
import torch
import torch.nn.functional as F

import grt.ops as ops
from grt.ops.narrow import MAX_FEATURES


def _inputs(m, d, c, dtype=torch.float64, bias=True, seed=0, lead=None):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*(lead or (m,)), d, generator=g, dtype=dtype)
    w = torch.randn(c, d, generator=g, dtype=dtype)
    b = torch.randn(c, generator=g, dtype=dtype) if bias else None
    return x, w, b


def _fb(fn, x, w, b, grad):
    leaves = [t.clone().requires_grad_(True) if t is not None else None for t in (x, w, b)]
    y = fn(*leaves)
    grads = torch.autograd.grad(y, [t for t in leaves if t is not None], grad)
    return y.detach(), grads


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=str)
@pytest.mark.parametrize("m,d,c,bias", [(1000, 2, 37, True), (300, 3, 64, False), (7, 1, 1, True),
                                        (2500, MAX_FEATURES, 5, True), (0, 2, 8, True), (5, 2, 0, True)])
def test_matches_f_linear(dtype, m, d, c, bias):
    x, w, b = _inputs(m, d, c, dtype, bias, seed=m + d + c)
    grad = torch.randn(m, c, generator=torch.Generator().manual_seed(1), dtype=dtype)
    y, gs = _fb(ops.narrow_linear, x, w, b, grad)
    # the truth: float64 F.linear of the same values
    yr, grs = _fb(F.linear, *(t.double() if t is not None else None for t in (x, w, b)), grad.double())
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(y.double(), yr, rtol=tol, atol=tol)
    for a, r in zip(gs, grs):
        assert a.shape == r.shape and a.dtype == dtype
        scale = max(1.0, r.abs().max().item()) if r.numel() else 1.0
        torch.testing.assert_close(a.double(), r, rtol=tol, atol=tol * scale)
    if m == 0 and c:
        assert torch.equal(gs[1], torch.zeros_like(gs[1]))


def test_the_kernel_runs_and_no_gemm_is_dispatched():
    """On CPU float32 with a gradient, neither mm nor addmm runs: the op and its backward do."""
    x, w, b = _inputs(500, 2, 24, torch.float32)
    seen = []

    class Record(torch.utils._python_dispatch.TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            seen.append(str(func.overloadpacket))
            return func(*args, **(kwargs or {}))

    w.requires_grad_(True)
    b.requires_grad_(True)
    with Record():
        ops.narrow_linear(x, w, b).sum().backward()
    assert "grt.narrow_linear" in seen and "grt.narrow_linear_backward" in seen, seen
    assert not {"aten.mm", "aten.addmm", "aten.linear"} & set(seen), seen


def test_leading_dimensions_and_non_contiguous_input():
    x, w, b = _inputs(0, 3, 9, torch.float64, lead=(40, 7))
    y = ops.narrow_linear(x, w, b)
    assert y.shape == (40, 7, 9)
    torch.testing.assert_close(y, F.linear(x, w, b), rtol=1e-13, atol=1e-13)
    xt = torch.randn(3, 50, dtype=torch.float64).t()  # (50, 3), not contiguous
    assert not xt.is_contiguous()
    torch.testing.assert_close(ops.narrow_linear(xt, w, b), F.linear(xt, w, b), rtol=1e-13, atol=1e-13)
    one = torch.randn(3, dtype=torch.float64)  # a single row, 1-D
    torch.testing.assert_close(ops.narrow_linear(one, w, b), F.linear(one, w, b), rtol=1e-13, atol=1e-13)


def test_gradcheck_and_exact_second_order():
    x, w, b = (t.requires_grad_(True) for t in _inputs(20, 3, 5, torch.float64, seed=4))
    assert torch.autograd.gradcheck(ops.narrow_linear, (x, w, b))
    assert torch.autograd.gradgradcheck(ops.narrow_linear, (x, w, b))
    assert torch.autograd.gradcheck(lambda x, w: ops.narrow_linear(x, w, None), (x, w))


def test_bit_identical_run_to_run_and_in_every_instruction_set_copy(monkeypatch):
    x, w, b = _inputs(9000, 2, 37, torch.float32, seed=5)
    grad = torch.randn(9000, 37, generator=torch.Generator().manual_seed(6))
    first = _fb(ops.narrow_linear, x, w, b, grad)
    assert first[1][1].abs().max() > 0
    order = ["default", "avx2", "avx512"]
    for isa in order[: order.index(torch.ops.grt.cpu_isa()) + 1]:
        monkeypatch.setenv("GRT_CPU_ISA", isa)
        y, gs = _fb(ops.narrow_linear, x, w, b, grad)
        assert torch.equal(y, first[0]), isa
        assert all(torch.equal(a, r) for a, r in zip(gs, first[1])), isa


def test_other_inputs_take_f_linear():
    """Half types, wide inputs, mixed dtypes and the reference mode are F.linear itself."""
    x, w, b = _inputs(30, 2, 6, torch.float32)
    for args in [(x.bfloat16(), w.bfloat16(), b.bfloat16()), _inputs(30, MAX_FEATURES + 1, 6, torch.float32)]:
        torch.testing.assert_close(ops.narrow_linear(*args), F.linear(*args), rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="same dtype"):  # F.linear's own refusal of mixed dtypes
        ops.narrow_linear(x.double(), w, b)
    with ops.use_reference():
        assert torch.equal(ops.narrow_linear(x, w, b), F.linear(x, w, b))
    assert ops.reference.narrow_linear is F.linear


def test_cpu_autocast_runs_the_float32_kernel_and_rounds_once():
    """Under CPU autocast: autocast's dtype out, the float32 result rounded once, gradients in
    the parameters' float32, and no GEMM (autocast's bf16 linear is the slow path it replaces)."""
    x, w, b = _inputs(300, 2, 16, torch.float32, seed=8)
    w.requires_grad_(True)
    seen = []

    class Record(torch.utils._python_dispatch.TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            seen.append(str(func.overloadpacket))
            return func(*args, **(kwargs or {}))

    with Record():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = ops.narrow_linear(x, w, b)
        got.float().sum().backward()
    assert got.dtype == torch.bfloat16 and w.grad.dtype == torch.float32
    assert not {"aten.mm", "aten.addmm", "aten.linear"} & set(seen), seen
    torch.testing.assert_close(got, F.linear(x, w, b).bfloat16(), rtol=8e-3, atol=1e-6)
    torch.testing.assert_close(w.grad, (x.t() @ torch.ones(300, 16)).t(), rtol=1e-5, atol=1e-4)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # float64 keeps F.linear's own handling
        assert torch.equal(ops.narrow_linear(x.double(), w.double(), b.double()),
                           F.linear(x.double(), w.double(), b.double()))


def test_direct_calls_are_checked():
    x, w, b = _inputs(4, 2, 3, torch.float32)
    with pytest.raises(TypeError, match="narrow_linear: weight must have x's dtype"):
        torch.ops.grt.narrow_linear(x, w.double(), b)
    with pytest.raises(ValueError, match=r"narrow_linear: weight must be \(C, 2\)"):
        torch.ops.grt.narrow_linear(x, w[:, :1], b)
    with pytest.raises(ValueError, match=r"narrow_linear: bias must be \(3,\)"):
        torch.ops.grt.narrow_linear(x, w, b[:2])
    with pytest.raises(TypeError, match="narrow_linear: x must be float32 or float64"):
        torch.ops.grt.narrow_linear(x.half(), w.half(), None)
    # the wrapper words shape faults the same way on every path, F.linear's included
    for xs in (x, x.half(), torch.zeros(4, 20)):  # kernel, F.linear for a half type, F.linear for a wide x
        d = xs.shape[1]
        with pytest.raises(ValueError, match=rf"narrow_linear: weight must be \(C, {d}\)"):
            ops.narrow_linear(xs, torch.zeros(3, d + 1, dtype=xs.dtype), None)
        with pytest.raises(ValueError, match=r"narrow_linear: bias must be \(3,\)"):
            ops.narrow_linear(xs, torch.zeros(3, d, dtype=xs.dtype), torch.zeros(2, dtype=xs.dtype))
    with pytest.raises(ValueError, match="narrow_linear: x must have at least one dimension"):
        ops.narrow_linear(torch.tensor(1.0), w[:, :1], b)
    with pytest.raises(ValueError, match=r"narrow_linear: grad must be \(4, 3\)"):
        torch.ops.grt.narrow_linear_backward(torch.zeros(4, 2), x, w, True, False)


def test_compiles_fullgraph():
    x, w, b = _inputs(64, 2, 8, torch.float32, seed=7)
    w.requires_grad_(True)
    fn = torch.compile(lambda x, w, b: ops.narrow_linear(x, w, b).square().sum(), fullgraph=True, backend="aot_eager")
    loss = fn(x, w, b)
    (gw,) = torch.autograd.grad(loss, w)
    ref = F.linear(x, w, b).square().sum()
    (rgw,) = torch.autograd.grad(ref, w)
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gw, rgw, rtol=1e-4, atol=1e-4)
