"""Tests of the fused Gaussian / softmax vector attention (grt.ops.gaussian_vector_attention).

CPU tests run everywhere; the CUDA tests run only where a CUDA device and the
CUDA kernels exist (the device machine).  Every test draws from its own seeded
generator, so values do not depend on test order.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import grt
from grt.ops import gaussian_vector_attention as gva
from grt.ops import reference

ref_gva = reference.gaussian_vector_attention

HAS_CUDA = torch.cuda.is_available() and grt.ops._extension.has_kernel("gaussian_vector_attention", "CUDA")
cuda_only = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device and the CUDA kernels")
MODES = ("gaussian", "softmax")


def make_inputs(n, m, kk, c, dtype=torch.float64, device="cpu", p_missing=0.2, empty_rows=0, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, c, generator=g, dtype=torch.float64) * scale
    k = torch.randn(m, c, generator=g, dtype=torch.float64) * scale
    v = torch.randn(m, c, generator=g, dtype=torch.float64)
    pe = torch.randn(n, kk, c, generator=g, dtype=torch.float64) * scale
    if m > 0:
        idx = torch.randint(0, m, (n, kk), generator=g)
        idx[torch.rand(n, kk, generator=g) < p_missing] = -1
    else:
        idx = torch.full((n, kk), -1, dtype=torch.int64)
    if empty_rows and n:
        idx[torch.randperm(n, generator=g)[:empty_rows]] = -1
    cast = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
    return cast(q), cast(k), cast(v), cast(pe), idx.to(device)


def randn(*shape, seed, dtype=torch.float64):
    """Seeded standard normal values (generated on the CPU)."""
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def grads_of(fn, inputs, grad_out):
    leaves = [t.detach().clone().requires_grad_(True) for t in inputs[:4]]
    out = fn(*leaves, inputs[4])
    grads = torch.autograd.grad(out, leaves, grad_out, allow_unused=True)
    return out.detach(), [g if g is not None else torch.zeros_like(l) for g, l in zip(grads, leaves)]


def rel_err(a, b, scale=None):
    """||a - b|| / ||b|| (or / ||scale|| where the true value b is ~0)."""
    a, b = a.double().cpu(), b.double().cpu()
    den = (b if scale is None else scale.double().cpu()).norm().item()
    return (a - b).norm().item() / max(den, 1e-30)


def grad_errs(grads, rgrads, mode):
    # softmax is invariant to a shift of q, so grad_q is exactly 0 in exact
    # arithmetic, and so is grad_k where a row has one neighbour (K = 1): measure
    # both against the scale of the (k, v) gradients instead.
    errs = {}
    kv_scale = torch.cat([rgrads[1].flatten(), rgrads[2].flatten()])
    for name, a, b in zip("q k v pe".split(), grads, rgrads):
        scale = kv_scale if (name in "qk" and mode == "softmax") else None
        errs[name] = rel_err(a, b, scale)
    return errs


# --------------------------------------------------------------------------- CPU, float64 vs reference


SHAPES = [
    # n, m, K, C, p_missing, empty_rows
    (37, 37, 16, 32, 0.2, 3),
    (41, 23, 5, 7, 0.3, 2),  # M != N, odd C
    (19, 50, 1, 3, 0.0, 0),  # K = 1
    (9, 30, 64, 5, 0.5, 1),  # K = 64
    (12, 40, 9, 130, 0.1, 0),  # C > 128, not a multiple of 4
]


@pytest.fixture(params=["buffers", "csr"])
def cpu_backward_path(request, monkeypatch):
    """The CPU backward's two grad_k/grad_v strategies (per-chunk buffers, or
    a key-row pass through a reverse-neighbour CSR, forced by a 0 scratch limit)."""
    if request.param == "csr":
        monkeypatch.setenv("GRT_ATTENTION_CPU_SCRATCH", "0")
    return request.param


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "n{}m{}K{}C{}".format(*s[:4]))
def test_cpu_matches_reference_float64(mode, pe_in_value, shape, cpu_backward_path):
    n, m, kk, c, p, e = shape
    inp = make_inputs(n, m, kk, c, p_missing=p, empty_rows=e, seed=n * 7 + kk)
    g = randn(n, c, seed=n + c)
    fn = lambda *a: gva(*a, mode=mode, pe_in_value=pe_in_value)  # noqa: E731
    rfn = lambda *a: ref_gva(*a, mode=mode, pe_in_value=pe_in_value)  # noqa: E731
    out, grads = grads_of(fn, inp, g)
    rout, rgrads = grads_of(rfn, inp, g)
    torch.testing.assert_close(out, rout, rtol=1e-10, atol=1e-12)
    for name, a, b in zip(("q", "k", "v", "pe"), grads, rgrads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=lambda s: f"grad_{name}: {s}")
    if e:  # rows without neighbours give exactly 0, and zero grads for q
        empty = (inp[4] < 0).all(dim=1)
        assert empty.any()
        assert torch.all(out[empty] == 0)
        assert torch.all(grads[0][empty] == 0)


# The comparisons above, in a fresh process where every heap block comes back
# from malloc filled with 0x5a bytes (glibc MALLOC_PERTURB_; the mmap threshold
# raised so that no block is a zeroed mmap page): an output, gradient or
# scratch element that a CPU kernel reads or returns without writing it shows
# as a wrong value (~1.8e127), whatever the thread count or backward path.
_PERTURBED_RUN = """
import itertools, os, sys, torch
sys.path.insert(0, sys.argv[1])
import test_attention as T
for threads, path in itertools.product((1, 2, 3), ("buffers", "csr")):
    torch.set_num_threads(threads)
    if path == "csr":
        os.environ["GRT_ATTENTION_CPU_SCRATCH"] = "0"
    else:
        os.environ.pop("GRT_ATTENTION_CPU_SCRATCH", None)
    for shape, mode, pe_in_value in itertools.product(T.SHAPES, T.MODES, (True, False)):
        T.test_cpu_matches_reference_float64(mode, pe_in_value, shape, path)
    T.test_non_contiguous_inputs()
print("checked")
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="MALLOC_PERTURB_ is a glibc feature")
def test_cpu_kernels_write_every_element_they_return():
    env = {**os.environ, "MALLOC_PERTURB_": "165", "MALLOC_MMAP_THRESHOLD_": str(1 << 30)}
    env.pop("GRT_ATTENTION_CPU_SCRATCH", None)
    run = subprocess.run([sys.executable, "-c", _PERTURBED_RUN, str(Path(__file__).parent)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0 and run.stdout.strip() == "checked", run.stdout + run.stderr


@pytest.mark.parametrize("mode", MODES)
def test_cpu_float32_close_to_float64_reference(mode):
    inp64 = make_inputs(200, 150, 16, 32, seed=3)
    inp32 = [t.float() if t.is_floating_point() else t for t in inp64]
    g = randn(200, 32, seed=13)
    out, grads = grads_of(lambda *a: gva(*a, mode=mode), inp32, g.float())
    rout, rgrads = grads_of(lambda *a: ref_gva(*a, mode=mode), inp64, g)
    assert out.dtype == torch.float32
    assert rel_err(out, rout) < 1e-5
    errs = grad_errs(grads, rgrads, mode)
    assert max(errs.values()) < 1e-5, errs


HALF_TOL = 1e-2  # float16 / bfloat16 storage, float32 arithmetic: the rounding of out and grads to storage


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "n{}m{}K{}C{}".format(*s[:4]))
def test_cpu_half_types_match_float64_reference(dtype, mode, pe_in_value, shape, cpu_backward_path):
    """The CPU kernels for float16 / bfloat16 storage (what CPU autocast runs): computed in float32,
    rounded to the storage type once.  The reference sees the same rounded inputs, so only the
    kernels' error is measured."""
    n, m, kk, c, p, e = shape
    inp64 = [t.to(dtype).double() if t.is_floating_point() else t
             for t in make_inputs(n, m, kk, c, p_missing=p, empty_rows=e, seed=n * 7 + kk)]
    g64 = randn(n, c, seed=n + c).to(dtype).double()
    inp = [t.to(dtype) if t.is_floating_point() else t for t in inp64]
    out, grads = grads_of(lambda *a: gva(*a, mode=mode, pe_in_value=pe_in_value), inp, g64.to(dtype))
    rout, rgrads = grads_of(lambda *a: ref_gva(*a, mode=mode, pe_in_value=pe_in_value), inp64, g64)
    assert out.dtype == dtype and all(x.dtype == dtype for x in grads)
    assert rel_err(out, rout) <= HALF_TOL, rel_err(out, rout)
    errs = grad_errs(grads, rgrads, mode)
    assert max(errs.values()) <= HALF_TOL, errs
    if e:
        empty = (inp[4] < 0).all(dim=1)
        assert torch.all(out[empty] == 0) and torch.all(grads[0][empty] == 0)


def test_cpu_bfloat16_rounds_to_nearest_even_and_keeps_specials():
    """bfloat16 results are the float32 results rounded to nearest even, as torch rounds them,
    with NaN and infinities kept."""
    q, k, v, pe, idx = make_inputs(40, 40, 8, 37, dtype=torch.float32, seed=40, scale=3.0)
    bq, bk, bv, bpe = (t.bfloat16() for t in (q, k, v, pe))
    want = gva(bq.float(), bk.float(), bv.float(), bpe.float(), idx, "softmax")
    assert torch.equal(gva(bq, bk, bv, bpe, idx, "softmax"), want.bfloat16())
    bv[3, 5], bv[7, 2] = float("nan"), float("inf")
    got, ref = gva(bq, bk, bv, bpe, idx), gva(bq.float(), bk.float(), bv.float(), bpe.float(), idx)
    assert torch.equal(got.isnan(), ref.isnan()) and torch.equal(got.isinf(), ref.isinf())
    assert ref.isnan().any() and ref.isinf().any()
    fin = ref.isfinite()
    assert torch.equal(got[fin], ref[fin].bfloat16())


@pytest.mark.parametrize("mode", MODES)
def test_empty_inputs(mode):
    # N = 0
    q, k, v, pe, idx = make_inputs(0, 5, 4, 3)
    out = gva(q, k, v, pe, idx, mode)
    assert out.shape == (0, 3)
    # M = 0: every neighbour must be -1; output and all grads are zeros
    q, k, v, pe, idx = make_inputs(6, 0, 4, 3)
    _, grads = grads_of(lambda *a: gva(*a, mode=mode), (q, k, v, pe, idx), torch.ones(6, 3, dtype=torch.float64))
    assert torch.all(gva(q, k, v, pe, idx, mode) == 0)
    assert grads[1].shape == (0, 3) and torch.all(grads[3] == 0)
    # K = 0
    q, k, v, pe, idx = make_inputs(6, 4, 0, 3)
    assert torch.all(gva(q, k, v, pe, idx, mode) == 0)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
def test_gradcheck(mode, pe_in_value):
    q, k, v, pe, idx = make_inputs(7, 5, 4, 3, p_missing=0.3, empty_rows=1, seed=11)
    args = [t.requires_grad_(True) for t in (q, k, v, pe)]
    assert torch.autograd.gradcheck(
        lambda q, k, v, pe: gva(q, k, v, pe, idx, mode, pe_in_value), args, eps=1e-6, atol=1e-7
    )


@pytest.mark.parametrize("mode", MODES)
def test_opcheck(mode):
    q, k, v, pe, idx = make_inputs(10, 8, 4, 5, seed=5)
    for t in (q, k, v, pe):
        t.requires_grad_(True)
    torch.library.opcheck(torch.ops.grt.gaussian_vector_attention.default, (q, k, v, pe, idx, mode, True))
    g = randn(10, 5, seed=15)
    with torch.no_grad():
        out, lse = torch.ops.grt.gaussian_vector_attention(q, k, v, pe, idx, mode, True)
    torch.library.opcheck(
        torch.ops.grt.gaussian_vector_attention_backward.default,
        (g, q.detach(), k.detach(), v.detach(), pe.detach(), idx, out, lse, mode, True, False),
    )


@pytest.mark.parametrize("mode", MODES)
def test_wrapper_and_raw_op_share_one_autograd_path(mode):
    # the wrapper adds nothing to the op: the same C++ Autograd kernel records
    # the same node and gives bit-identical outputs and grads
    assert torch._C._dispatch_has_kernel_for_dispatch_key("grt::gaussian_vector_attention", "Autograd")
    assert torch._C._dispatch_has_kernel_for_dispatch_key("grt::gaussian_vector_attention_backward", "Autograd")
    inp = make_inputs(20, 15, 6, 5, p_missing=0.3, seed=6)
    g = randn(20, 5, seed=16)
    leaves = [t.detach().clone().requires_grad_(True) for t in inp[:4]]
    raw_out = torch.ops.grt.gaussian_vector_attention(*leaves, inp[4], mode, True)[0]
    assert type(gva(*leaves, inp[4], mode).grad_fn) is type(raw_out.grad_fn)
    assert raw_out.grad_fn.name().startswith("torch::autograd::CppNode")  # a C++ autograd::Function
    out_w, grads_w = grads_of(lambda *a: gva(*a, mode=mode), inp, g)
    out_o, grads_o = grads_of(lambda *a: torch.ops.grt.gaussian_vector_attention(*a, mode, True)[0], inp, g)
    assert torch.equal(out_w, out_o)
    for a, b in zip(grads_w, grads_o):
        assert torch.equal(a, b)


def _compiled_step_matches_eager(inputs, backend, rtol=None, atol=None):
    """torch.compile(fullgraph=True) of forward + loss; backward through the compiled graph."""

    def fwd(q, k, v, pe, idx):
        out = gva(q, k, v, pe, idx, "gaussian") + gva(q, k, v, pe, idx, "softmax", False)
        return out, (out * out).sum()

    torch._dynamo.reset()
    compiled = torch.compile(fwd, fullgraph=True, backend=backend)
    results = []
    for f in (compiled, fwd):
        leaves = [t.detach().clone().requires_grad_(True) for t in inputs[:4]]
        out, loss = f(*leaves, inputs[4])
        loss.backward()
        results.append((out, [t.grad for t in leaves]))
    (out_c, grads_c), (out_e, grads_e) = results
    torch.testing.assert_close(out_c, out_e, rtol=rtol, atol=atol)
    for a, b in zip(grads_c, grads_e):
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol)


def test_torch_compile_forward_backward_fullgraph():
    _compiled_step_matches_eager(make_inputs(30, 20, 6, 8, dtype=torch.float32, seed=2), "aot_eager")


def test_deterministic_backward_bit_identical_cpu(cpu_backward_path):
    inp = make_inputs(300, 300, 16, 32, dtype=torch.float32, p_missing=0.1, seed=4)
    g = randn(300, 32, seed=17, dtype=torch.float32)
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        _, g1 = grads_of(gva, inp, g)
        _, g2 = grads_of(gva, inp, g)
    finally:
        torch.use_deterministic_algorithms(prev)
    for a, b in zip(g1, g2):
        assert torch.equal(a, b)
    # and both CPU strategies agree with the reference
    _, gr = grads_of(ref_gva, [t.double() if t.is_floating_point() else t for t in inp], g.double())
    errs = grad_errs(g1, gr, "gaussian")
    assert max(errs.values()) < 1e-5, errs


def _cpu_isas() -> list:
    """The instruction-set copies of the CPU attention kernels this CPU runs, baseline first."""
    order = ["default", "avx2", "avx512"]
    return order[: order.index(torch.ops.grt.cpu_isa()) + 1]


# max |copy - baseline| over the scale of the pair terms, per dtype: one rounding of each fused
# multiply-add apart (the outputs and gradients of half types are rounded to that type once)
_ISA_TOL = {torch.float32: 2e-6, torch.float64: 1e-14, torch.float16: 2e-3, torch.bfloat16: 1.6e-2}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("mode,pe_in_value", [("gaussian", True), ("gaussian", False), ("softmax", True),
                                              ("softmax", False)])
def test_cpu_instruction_set_copies_agree(dtype, mode, pe_in_value, cpu_backward_path, monkeypatch):
    """The AVX2 and AVX-512 copies fuse the exp's and the sum's multiply-adds (an exactly defined
    IEEE operation), so they give the same bits; the baseline copy rounds every product and agrees
    with them up to that rounding.  C = 37 leaves a vector tail, empty rows and -1 padding take the
    masked paths; scale 3 spreads z over the exp's whole range."""
    inp = make_inputs(70, 50, 16, 37, dtype=dtype, p_missing=0.15, empty_rows=2, seed=21, scale=3.0)
    g = randn(70, 37, seed=22, dtype=dtype)
    fn = lambda *a: gva(*a, mode=mode, pe_in_value=pe_in_value)  # noqa: E731
    results = {}
    for isa in _cpu_isas():
        monkeypatch.setenv("GRT_CPU_ISA", isa)
        assert torch.ops.grt.cpu_isa() == isa
        results[isa] = [t.double() for t in (lambda r: [r[0], *r[1]])(grads_of(fn, inp, g))]
    base = results.pop("default")
    assert torch.isfinite(base[0]).all() and base[0].abs().max() > 0
    # the pair terms' scale: softmax's grad_q is a sum of terms that cancel to 0 (shift invariance),
    # so each tensor is compared on the scale of the largest output or gradient
    scale = max(t.abs().max().item() for t in base)
    for isa, ts in results.items():
        for name, a, b in zip(("out", "grad_q", "grad_k", "grad_v", "grad_pe"), ts, base):
            assert (a - b).abs().max().item() <= _ISA_TOL[dtype] * scale, (isa, name)
            assert torch.equal(a == 0, b == 0) or dtype in (torch.float16, torch.bfloat16) or name == "grad_q", \
                (isa, name)  # the masked entries are exact zeros in every copy
    if len(results) == 2:
        for a, b in zip(results["avx2"], results["avx512"]):
            assert torch.equal(a, b)


def test_cpu_instruction_set_override(monkeypatch):
    best = torch.ops.grt.cpu_isa()
    if platform.machine() in ("x86_64", "AMD64") and platform.system() == "Linux":
        flags = Path("/proc/cpuinfo").read_text()
        assert best in ("avx2", "avx512") or "avx2" not in flags or " fma" not in flags  # wide copies: + FMA
    monkeypatch.setenv("GRT_CPU_ISA", "avx512")  # never above what the CPU has
    assert torch.ops.grt.cpu_isa() == best
    monkeypatch.setenv("GRT_CPU_ISA", "default")
    assert torch.ops.grt.cpu_isa() == "default"
    monkeypatch.setenv("GRT_CPU_ISA", "sse9")
    with pytest.raises(RuntimeError, match="GRT_CPU_ISA must be default, avx2 or avx512, got 'sse9'"):
        torch.ops.grt.cpu_isa()
    inp = make_inputs(5, 5, 4, 3, dtype=torch.float32, seed=1)
    with pytest.raises(RuntimeError, match="GRT_CPU_ISA"):
        gva(*inp)


def test_non_contiguous_inputs():
    n, m, kk, c = 25, 25, 8, 6
    qkv = randn(n, 3 * c, seed=18)
    q, k, v = qkv[:, :c], qkv[:, c : 2 * c], qkv[:, 2 * c :]
    pe = randn(n, c, kk, seed=19).transpose(1, 2)
    idx = torch.randint(-1, m, (kk, n), generator=torch.Generator().manual_seed(20)).t()
    assert not (q.is_contiguous() or pe.is_contiguous() or idx.is_contiguous())
    g = randn(n, c, seed=21)
    for mode in MODES:
        out, grads = grads_of(lambda *a: gva(*a, mode=mode), (q, k, v, pe, idx), g)
        rout, rgrads = grads_of(lambda *a: ref_gva(*a, mode=mode), (q, k, v, pe, idx), g)
        torch.testing.assert_close(out, rout)
        for a, b in zip(grads, rgrads):
            torch.testing.assert_close(a, b)


def strided_qkv(n, m, c, seed, dtype=torch.float64, device="cpu", pad=0):
    """q, k, v as column chunks of one (rows, 3C + pad) tensor (strided rows, stride(1) == 1)."""
    qkv = randn(max(n, m), 3 * c + pad, seed=seed).to(device=device, dtype=dtype)
    return qkv[:n, :c], qkv[:m, c : 2 * c], qkv[:m, 2 * c : 3 * c]


def grads_of_strided(fn, inputs, grad_out, pad=1):
    """Like grads_of, with q, k, v passed as column chunks of one (rows, 3C + pad) leaf."""
    q, k, v, pe, idx = inputs
    n, c = q.shape
    m = k.shape[0]
    qkv = torch.zeros(max(n, m), 3 * c + pad, dtype=q.dtype, device=q.device)
    qkv[:n, :c], qkv[:m, c : 2 * c], qkv[:m, 2 * c : 3 * c] = q, k, v
    qkv.requires_grad_(True)
    pe = pe.detach().clone().requires_grad_(True)
    views = qkv[:n, :c], qkv[:m, c : 2 * c], qkv[:m, 2 * c : 3 * c]
    assert n < 2 or not views[0].is_contiguous()
    out = fn(*views, pe, idx)
    gqkv, gpe = torch.autograd.grad(out, (qkv, pe), grad_out)
    return out.detach(), [gqkv[:n, :c], gqkv[:m, c : 2 * c], gqkv[:m, 2 * c : 3 * c], gpe]


def _ops_called(fn) -> list:
    """Names of the ops that fn calls directly (top-level CPU profiler events)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fn()
    return [e.name for e in prof.events() if e.cpu_parent is None]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pad", [0, 1])
def test_strided_rows_read_in_place(mode, pad):
    # the column chunks of one (N, 3C) Linear output: same bits as contiguous
    # copies, no copy made, and contiguous gradients
    n, m, kk, c = 40, 33, 7, 8
    inp = make_inputs(n, m, kk, c, p_missing=0.2, empty_rows=2, seed=32)
    g = randn(n, c, seed=33)
    fn = lambda *a: gva(*a, mode=mode)  # noqa: E731
    out_s, grads_s = grads_of_strided(fn, inp, g, pad)
    out_c, grads_c = grads_of(fn, inp, g)
    assert torch.equal(out_s, out_c)
    for a, b in zip(grads_s, grads_c):
        assert torch.equal(a, b)
    q, k, v = strided_qkv(n, m, c, seed=31, pad=pad)
    assert q.stride() == (3 * c + pad, 1) and not q.is_contiguous()
    pe, idx = inp[3], inp[4]
    with torch.no_grad():
        called = _ops_called(lambda: torch.ops.grt.gaussian_vector_attention(q, k, v, pe, idx, mode, True))
    assert called == ["grt::gaussian_vector_attention"]
    out, lse = torch.ops.grt.gaussian_vector_attention(q, k, v, pe, idx, mode, True)
    bwd = torch.ops.grt.gaussian_vector_attention_backward
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        grads = bwd(g, q, k, v, pe, idx, out, lse, mode, True, False)
    names = {e.name for e in prof.events()}
    assert not names & {"aten::contiguous", "aten::clone", "aten::copy_"}, names
    assert all(t.is_contiguous() for t in grads)


def test_strided_rows_fake_kernel_and_compile():
    q, k, v = strided_qkv(30, 20, 8, seed=34, dtype=torch.float32)
    _, _, _, pe, idx = make_inputs(30, 20, 6, 8, dtype=torch.float32, seed=35)
    assert q.stride() == (24, 1)
    _compiled_step_matches_eager((q, k, v, pe, idx), "aot_eager")
    q, k, v = strided_qkv(30, 20, 8, seed=34)
    pe = pe.double()
    for t in (q, k, v):
        t.requires_grad_(True)
    torch.library.opcheck(torch.ops.grt.gaussian_vector_attention.default, (q, k, v, pe, idx, "softmax", True))


def test_wrapper_calls_one_op():
    # no Python-side work between the user's call and the one torch.ops call:
    # checks, autograd and autocast are C++ kernels
    q, k, v, pe, idx = make_inputs(6, 5, 4, 3, seed=36)
    qb, kf = q.bfloat16(), k.float()
    with torch.no_grad():
        assert _ops_called(lambda: gva(q, k, v, pe, idx)) == ["grt::gaussian_vector_attention"]
        with torch.autocast("cpu", dtype=torch.bfloat16):  # the casts happen inside the op
            assert _ops_called(lambda: gva(qb, kf, v, pe, idx)) == ["grt::gaussian_vector_attention"]


def test_cpu_autocast_under_compile():
    q, k, v, pe, idx = make_inputs(12, 12, 4, 8, dtype=torch.float32, seed=37)
    fn = lambda q, k, v, pe: gva(q.bfloat16(), k, v, pe, idx, "softmax")  # noqa: E731
    torch._dynamo.reset()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = torch.compile(fn, fullgraph=True, backend="aot_eager")(q, k, v, pe)
        want = fn(q, k, v, pe)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got, want)


def test_large_finite_inputs_stay_finite():
    q, k, v, pe, idx = make_inputs(20, 20, 8, 4, seed=9, scale=1e18)
    for mode in MODES:
        out, grads = grads_of(lambda *a: gva(*a, mode=mode), (q, k, v, pe, idx), torch.ones(20, 4, dtype=torch.float64))
        assert torch.isfinite(out).all()
        assert all(torch.isfinite(g).all() for g in grads)
    # softmax is max-subtracted: shifting z by a huge constant changes nothing
    q, k, v, pe, idx = make_inputs(20, 20, 8, 4, seed=9)
    base = gva(q, k, v, pe, idx, "softmax")
    torch.testing.assert_close(gva(q + 1e4, k, v, pe, idx, "softmax"), base, rtol=1e-9, atol=1e-9)


def test_use_reference_dispatches_to_twin():
    q, k, v, pe, idx = make_inputs(10, 10, 4, 3, seed=1)
    bad_idx = idx.clone()
    bad_idx[0, 0] = 10  # out of range: the kernel path and the twin path raise alike
    with grt.ops.use_reference():
        out = gva(q, k, v, pe, idx)
        with pytest.raises(IndexError, match=r"idx must be -1 or in \[0, M=10\)"):
            gva(q, k, v, pe, bad_idx)
        bad_idx[0, 0] = -2  # the twin alone would read it as padding
        with pytest.raises(IndexError, match=r"idx must be -1 or in \[0, M=10\)"):
            gva(q, k, v, pe, bad_idx)
        with pytest.raises(TypeError, match="q, k, v and pe must share one dtype"):
            gva(q, k.to(torch.float32 if k.dtype == torch.float64 else torch.float64), v, pe, idx)  # twin: promotes
    torch.testing.assert_close(out, ref_gva(q, k, v, pe, idx))


def test_twin_follows_the_ops_autocast_rule():
    """Under grt.ops.use_reference() and CPU autocast the twin casts as the op's autocast kernel
    does: the autocast dtype out, mixed input dtypes accepted, four float64 inputs kept; its
    values are the twin's on the cast inputs, and near the kernel's."""
    q, k, v, pe, idx = make_inputs(30, 30, 8, 5, dtype=torch.float32, seed=3)
    for dtype in (torch.bfloat16, torch.float16):
        with torch.autocast("cpu", dtype=dtype):
            kernel = gva(q.bfloat16(), k, v, pe, idx, "softmax")
            with grt.ops.use_reference():
                twin = gva(q.bfloat16(), k, v, pe, idx, "softmax")
        assert twin.dtype == kernel.dtype == dtype
        cast = [t.to(dtype) for t in (q.bfloat16(), k, v, pe)]
        with grt.ops.use_reference():
            assert torch.equal(twin, gva(*cast, idx, "softmax"))
        assert (twin.float() - kernel.float()).abs().max() <= 0.05 * kernel.float().abs().max()
    q64, k64, v64, pe64, idx = make_inputs(10, 10, 4, 3, seed=1)
    with torch.autocast("cpu", dtype=torch.bfloat16), grt.ops.use_reference():
        assert gva(q64, k64, v64, pe64, idx).dtype == torch.float64
        assert gva(q64, k64, v64, pe64.float(), idx).dtype == torch.bfloat16  # not all four: cast
    with grt.ops.use_reference(), pytest.raises(TypeError, match="q, k, v and pe must share one dtype"):
        gva(q.bfloat16(), k, v, pe, idx)  # no autocast: mixed dtypes are refused


def test_cpu_autocast_runs_the_autocast_dtype():
    """Under CPU autocast the inputs are cast to the autocast dtype and its kernel runs (float64
    inputs stay float64), as on CUDA."""
    q, k, v, pe, idx = make_inputs(10, 10, 4, 3, dtype=torch.float32, seed=1)
    for dtype in (torch.bfloat16, torch.float16):
        with torch.autocast("cpu", dtype=dtype):
            out = gva(q.bfloat16(), k, v, pe, idx)
        assert out.dtype == dtype
        assert torch.equal(out, gva(q.bfloat16().to(dtype), k.to(dtype), v.to(dtype), pe.to(dtype), idx))
    q, k, v, pe, idx = make_inputs(10, 10, 4, 3, seed=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert gva(q, k, v, pe, idx).dtype == torch.float64


def test_bad_inputs_raise_clear_errors():
    q, k, v, pe, idx = make_inputs(6, 5, 4, 3)
    with pytest.raises(ValueError, match="mode"):
        gva(q, k, v, pe, idx, "relu")
    with pytest.raises(ValueError, match="q must be"):
        gva(q[0], k, v, pe, idx)
    with pytest.raises(ValueError, match="k must be"):
        gva(q, k[:, :2], v, pe, idx)
    with pytest.raises(ValueError, match="v must"):
        gva(q, k, v[:4], pe, idx)
    with pytest.raises(ValueError, match="pe must"):
        gva(q, k, v, pe[:, :3], idx)
    with pytest.raises(ValueError, match="idx must"):
        gva(q, k, v, pe, idx[:5])
    with pytest.raises(TypeError, match="idx must be int64"):
        gva(q, k, v, pe, idx.int())
    with pytest.raises(TypeError, match="k has dtype"):
        gva(q, k.float(), v, pe, idx)
    f8 = torch.float8_e4m3fn
    with pytest.raises(TypeError, match="not supported on cpu"):
        gva(q.to(f8), k.to(f8), v.to(f8), pe.to(f8), idx)
    with pytest.raises(TypeError, match="pe must be a torch.Tensor"):
        gva(q, k, v, None, idx)
    with pytest.raises(ValueError, match="on meta"):
        gva(q, k.to("meta"), v, pe, idx)
    for bad in (5, -2):
        b = idx.clone()
        b[2, 1] = bad
        with pytest.raises(IndexError, match=rf"idx must be -1 or in \[0, M=5\), got values in \[.*{bad}"):
            gva(q, k, v, pe, b)
        # CPU indices are checked inside the kernel, whatever check_idx says
        with pytest.raises(IndexError, match="idx must be -1 or in"):
            gva(q, k, v, pe, b, check_idx=False)
    # the checks live in C++: the raw op raises the same Python exception
    # types (since the boundary moved there, mode is a ValueError, no longer
    # a RuntimeError)
    with pytest.raises(ValueError, match=r"mode must be one of \('gaussian', 'softmax'\), got 'nope'"):
        torch.ops.grt.gaussian_vector_attention(q, k, v, pe, idx, "nope", True)
    with pytest.raises(ValueError, match=r"pe must be \(N, K, C\) = \(6, 4, 3\)"):
        torch.ops.grt.gaussian_vector_attention(q, k, v, pe[:, :3], idx, "gaussian", True)


def test_check_idx_op():
    # the opt-in check the wrapper runs for CUDA tensors, callable on any device
    q, k, v, pe, idx = make_inputs(6, 5, 4, 3)
    check = torch.ops.grt.gaussian_vector_attention_check_idx
    check(idx, k)  # valid: no error
    bad = idx.clone()
    bad[1, 1] = 7
    with pytest.raises(IndexError, match=r"idx must be -1 or in \[0, M=5\), got values in \[.*, 7\]"):
        check(bad, k)
    with pytest.raises(TypeError, match="idx must be int64"):
        check(idx.int(), k)


def test_bad_backward_inputs_raise_clear_errors():
    q, k, v, pe, idx = make_inputs(6, 5, 4, 3)
    out, lse = torch.ops.grt.gaussian_vector_attention(q, k, v, pe, idx, "softmax", True)
    bwd = torch.ops.grt.gaussian_vector_attention_backward
    with pytest.raises(ValueError, match=r"grad_out must be \(N, C\)"):
        bwd(out[:5], q, k, v, pe, idx, out, lse, "softmax", True, False)
    with pytest.raises(TypeError, match="grad_out has dtype"):
        bwd(out.float(), q, k, v, pe, idx, out, lse, "softmax", True, False)
    with pytest.raises(ValueError, match="softmax mode needs the forward's out and lse"):
        bwd(out, q, k, v, pe, idx, out, lse[:0], "softmax", True, False)
    with pytest.raises(TypeError, match="lse Double"):
        bwd(out, q, k, v, pe, idx, out, lse.float(), "softmax", True, False)
    with pytest.raises(TypeError, match="grad_out must be a torch.Tensor"):
        bwd(None, q, k, v, pe, idx, out, lse, "softmax", True, False)


def test_double_backward_raises_instead_of_dropping_terms():
    q, k, v, pe, idx = make_inputs(7, 5, 4, 3, seed=24)
    for mode in MODES:
        leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
        out = gva(*leaves, idx, mode)
        # first-order grads under create_graph=True are still exact
        (gq,) = torch.autograd.grad(out.sum(), leaves[0], create_graph=True)
        (rgq,) = torch.autograd.grad(ref_gva(*leaves, idx, mode).sum(), leaves[0])
        torch.testing.assert_close(gq, rgq, rtol=1e-10, atol=1e-12)
        # a penalty on the gradient must not silently vanish
        with pytest.raises(NotImplementedError, match="does not support double backward"):
            (out.sum() + gq.square().sum()).backward()
    args = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
    with pytest.raises(NotImplementedError, match="does not support double backward"):
        torch.autograd.gradgradcheck(lambda q, k, v, pe: gva(q, k, v, pe, idx), args)
    # the suggested way out works: the twin is twice differentiable
    with grt.ops.use_reference():
        assert torch.autograd.gradgradcheck(lambda q, k, v, pe: gva(q, k, v, pe, idx), args)


def test_nan_input_propagates():
    q, k, v, pe, idx = make_inputs(10, 10, 4, 3, p_missing=0.0, seed=25)
    q[2, 1] = float("nan")
    for mode in MODES:
        out = gva(q, k, v, pe, idx, mode)
        assert torch.isnan(out[2, 1]), mode  # not clamped into a finite weight
        assert torch.isfinite(out[torch.arange(10) != 2]).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16], ids=str)
def test_gaussian_far_and_infinite_z_weigh_zero_with_zero_gradients(dtype, monkeypatch):
    """A pair with an infinite z (an infinite query entry) or a finite z far beyond the Gaussian's
    reach (|z| from 13.3, where the float exp is exactly 0, to 1e5) weighs 0, and its z passes no
    gradient: every gradient stays finite and the pairs' grad_pe is 0, in every instruction-set copy
    (the float kernels take z's factor as 0 where the weight is 0, the double kernels clamp z)."""
    q, k, v, pe, idx = make_inputs(8, 8, 4, 5, dtype=torch.float64, p_missing=0.0, seed=26)
    q[0, 1], q[1, 2] = float("inf"), -float("inf")
    pe[2, 1, 3], pe[3, 0, 0], pe[4, 2, 4] = 13.3 + k[idx[2, 1], 3] - q[2, 3], 40.0, -1e5
    q, k, v, pe = (t.to(dtype) for t in (q, k, v, pe))
    for isa in _cpu_isas():
        monkeypatch.setenv("GRT_CPU_ISA", isa)
        leaves = [t.clone().requires_grad_(True) for t in (q, k, v, pe)]
        out = gva(*leaves, idx)
        grads = torch.autograd.grad(out.sum(), leaves)
        assert out[0, 1] == 0 and out[1, 2] == 0, isa
        assert all(gr.isfinite().all() for gr in grads), isa
        assert grads[0][0, 1] == 0 and grads[0][1, 2] == 0, isa
        assert grads[3][3, 0, 0] == 0 and grads[3][4, 2, 4] == 0, isa
        # |z| = 13.3: exactly 0 in the float kernels; exp(-88.4) ~ 4e-39 in double
        assert grads[3][2, 1, 3] == 0 if dtype != torch.float64 else 0 < abs(grads[3][2, 1, 3]) < 1e-35, isa
        assert grads[3][2, 1, 2] != 0, isa  # a near pair of the same row still passes its gradient


# --------------------------------------------------------------------------- CUDA


CUDA_TOL = {torch.float32: 1e-5, torch.float16: 1e-2, torch.bfloat16: 1e-2}
CUDA_DTYPES = [torch.float32, torch.float16, torch.bfloat16, torch.float64]
CUDA_TOL_ALL = {**CUDA_TOL, torch.float64: 1e-10}


def _cuda_vs_float64_reference(inp64, g64, dtype, mode, pe_in_value, deterministic, pad=None):
    """Run the CUDA kernels on inp64 rounded to dtype (the reference sees the rounded inputs, so only
    kernel error is measured); assert out and grads match the float64 reference.
    pad: None, or q, k, v as column chunks of one (rows, 3C + pad) tensor (strided rows)."""
    inp64 = [t.to(dtype).double() if t.is_floating_point() else t for t in inp64]
    g64 = g64.to(dtype).double()
    inp = [t.to("cuda", dtype) if t.is_floating_point() else t.cuda() for t in inp64]
    fn = lambda *a: gva(*a, mode=mode, pe_in_value=pe_in_value)  # noqa: E731
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(deterministic)
    try:
        if pad is None:
            out, grads = grads_of(fn, inp, g64.to("cuda", dtype))
        else:
            out, grads = grads_of_strided(fn, inp, g64.to("cuda", dtype), pad)
    finally:
        torch.use_deterministic_algorithms(prev)
    rout, rgrads = grads_of(lambda *a: ref_gva(*a, mode=mode, pe_in_value=pe_in_value), inp64, g64)
    tol = CUDA_TOL_ALL[dtype]
    assert out.dtype == dtype and all(x.dtype == dtype for x in grads)
    assert rel_err(out, rout) <= tol, rel_err(out, rout)
    assert all(torch.isfinite(a).all() for a in grads)
    errs = grad_errs(grads, rgrads, mode)
    assert max(errs.values()) <= tol, errs
    return out, grads


@cuda_only
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
@pytest.mark.parametrize("deterministic", [False, True])
@pytest.mark.parametrize(
    "shape", [(500, 500, 16, 32), (300, 170, 7, 13), (64, 90, 64, 8), (40, 40, 3, 520), (1000, 900, 16, 64)],
    ids=lambda s: "n{}m{}K{}C{}".format(*s),
)
def test_cuda_matches_float64_reference(dtype, mode, pe_in_value, deterministic, shape):
    n, m, kk, c = shape
    inp64 = make_inputs(n, m, kk, c, p_missing=0.15, empty_rows=2, seed=n + c)
    g64 = randn(n, c, seed=n * c)
    _cuda_vs_float64_reference(inp64, g64, dtype, mode, pe_in_value, deterministic)


@cuda_only
@pytest.mark.parametrize("dtype", CUDA_DTYPES, ids=str)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
@pytest.mark.parametrize("c", [1, 3, 32, 64, 67, 128])
@pytest.mark.parametrize("kk", [1, 5, 16, 33])
def test_cuda_every_width_and_chunk(dtype, mode, pe_in_value, c, kk):
    # every vector width (C), every neighbour-chunk tail (K), -1 entries and
    # rows without neighbours; atomic and deterministic backward
    n, m = 70, 55
    inp64 = make_inputs(n, m, kk, c, p_missing=0.2, empty_rows=3, seed=c * 100 + kk)
    g64 = randn(n, c, seed=c + kk)
    for deterministic in (False, True):
        _cuda_vs_float64_reference(inp64, g64, dtype, mode, pe_in_value, deterministic)


@cuda_only
@pytest.mark.parametrize("variant", ["chunk4", "chunk8-prefetch", "chunk4-prefetch"])
@pytest.mark.parametrize("dtype", CUDA_DTYPES, ids=str)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
@pytest.mark.parametrize("c,kk", [(32, 16), (64, 13), (8, 33), (128, 4), (67, 9)])
def test_cuda_forward_variants_match_reference(variant, dtype, mode, pe_in_value, c, kk, monkeypatch):
    # the forward schedules under trial (GRT_ATTENTION_FWD, csrc/cuda/attention.cu): every chunk
    # tail, -1 entries and rows without neighbours; the Gaussian sum runs over the neighbours in
    # the same order in every schedule, so its output is bit-identical to the default's
    n, m = 90, 70
    inp64 = make_inputs(n, m, kk, c, p_missing=0.2, empty_rows=3, seed=c * 10 + kk)
    g64 = randn(n, c, seed=c + 7 * kk)
    monkeypatch.delenv("GRT_ATTENTION_FWD", raising=False)
    base, _ = _cuda_vs_float64_reference(inp64, g64, dtype, mode, pe_in_value, False)
    monkeypatch.setenv("GRT_ATTENTION_FWD", variant)
    out, _ = _cuda_vs_float64_reference(inp64, g64, dtype, mode, pe_in_value, False)
    if mode == "gaussian":
        assert torch.equal(out, base)


@cuda_only
def test_cuda_forward_variant_name_is_checked(monkeypatch):
    inp = [t.cuda() for t in make_inputs(8, 8, 4, 8, p_missing=0.0, empty_rows=0, seed=1)]
    monkeypatch.setenv("GRT_ATTENTION_FWD", "chunk9")
    with pytest.raises(RuntimeError, match="GRT_ATTENTION_FWD"):
        gva(*inp)


@cuda_only
@pytest.mark.parametrize("dtype", CUDA_DTYPES, ids=str)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("c", [3, 32, 64])
@pytest.mark.parametrize("pad", [0, 1], ids=["stride3C", "stride3C+1"])
def test_cuda_strided_rows(dtype, mode, c, pad):
    # q, k, v as column chunks (row stride 3C keeps the 16-byte vector path
    # where C allows; 3C + 1 forces the scalar path): values and grads against
    # the reference, and bit-identical to contiguous inputs in deterministic mode
    n, m, kk = 90, 80, 16
    inp64 = make_inputs(n, m, kk, c, p_missing=0.1, empty_rows=2, seed=c + 7)
    g64 = randn(n, c, seed=c + 8)
    for deterministic in (False, True):
        out_s, grads_s = _cuda_vs_float64_reference(inp64, g64, dtype, mode, True, deterministic, pad=pad)
        out_c, grads_c = _cuda_vs_float64_reference(inp64, g64, dtype, mode, True, deterministic)
        if deterministic:
            assert torch.equal(out_s, out_c)
            for a, b in zip(grads_s, grads_c):
                assert torch.equal(a, b)
    # the op itself returns contiguous gradients for strided inputs
    q, k, v = strided_qkv(n, m, c, seed=c + 9, dtype=dtype, device="cuda", pad=pad)
    _, _, _, pe, idx = make_inputs(n, m, kk, c, dtype=dtype, device="cuda", seed=c + 10)
    out, lse = torch.ops.grt.gaussian_vector_attention(q, k, v, pe, idx, mode, True)
    g = torch.ones_like(out)
    grads = torch.ops.grt.gaussian_vector_attention_backward(g, q, k, v, pe, idx, out, lse, mode, True, False)
    assert all(t.is_contiguous() for t in grads)


@cuda_only
@pytest.mark.parametrize("dtype", CUDA_DTYPES, ids=str)
def test_cuda_empty_n_and_all_absent(dtype):
    for n, m, kk in ((0, 7, 4), (9, 0, 4), (9, 7, 0)):
        q, k, v, pe, idx = make_inputs(n, m, kk, 8, dtype=dtype, device="cuda", seed=38)
        for mode in MODES:
            out, grads = grads_of(lambda *a: gva(*a, mode=mode), (q, k, v, pe, idx), torch.ones(n, 8, dtype=dtype, device="cuda"))
            assert out.shape == (n, 8) and torch.all(out == 0)
            assert all(g.shape == t.shape and torch.all(g == 0) for g, t in zip(grads, (q, k, v, pe)))


@cuda_only
@pytest.mark.parametrize("mode", MODES)
def test_cuda_deterministic_bit_identical(mode):
    inp = make_inputs(4000, 4000, 16, 32, dtype=torch.float32, device="cuda", seed=8)
    inp[4][:] = torch.randint(0, 64, inp[4].shape, generator=torch.Generator().manual_seed(22)).cuda()  # few keys
    g = randn(4000, 32, seed=23, dtype=torch.float32).cuda()
    torch.use_deterministic_algorithms(True)
    try:
        runs = [grads_of(lambda *a: gva(*a, mode=mode), inp, g)[1] for _ in range(3)]
    finally:
        torch.use_deterministic_algorithms(False)
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            assert torch.equal(a, b)
    _, atomic = grads_of(lambda *a: gva(*a, mode=mode), inp, g)
    errs = grad_errs(atomic, runs[0], mode)
    assert max(errs.values()) < 1e-5, errs


@cuda_only
def test_cuda_empty_and_autocast_and_compile():
    q, k, v, pe, idx = make_inputs(0, 7, 4, 8, dtype=torch.float32, device="cuda")
    assert gva(q, k, v, pe, idx).shape == (0, 8)
    q, k, v, pe, idx = make_inputs(50, 0, 4, 8, dtype=torch.float32, device="cuda")
    assert torch.all(gva(q, k, v, pe, idx) == 0)
    q, k, v, pe, idx = make_inputs(64, 64, 8, 16, dtype=torch.float32, device="cuda")
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = gva(q, k, v, pe, idx)
    assert out.dtype == torch.bfloat16
    assert rel_err(out, gva(q, k, v, pe, idx)) < 1e-2
    _compiled_step_matches_eager((q, k, v, pe, idx), "inductor", rtol=1e-4, atol=1e-5)


@cuda_only
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("pe_in_value", [True, False])
@pytest.mark.parametrize("deterministic", [False, True])
def test_cuda_float64_gradcheck_and_reference(mode, pe_in_value, deterministic):
    q, k, v, pe, idx = make_inputs(7, 5, 4, 3, p_missing=0.3, empty_rows=1, seed=26, device="cuda")
    assert q.dtype == torch.float64
    prev = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(deterministic)
    try:
        args = [t.detach().clone().requires_grad_(True) for t in (q, k, v, pe)]
        assert torch.autograd.gradcheck(
            lambda q, k, v, pe: gva(q, k, v, pe, idx, mode, pe_in_value), args, eps=1e-6, atol=1e-7
        )
        inp = make_inputs(60, 45, 9, 10, p_missing=0.2, empty_rows=2, seed=27)
        g = randn(60, 10, seed=28)
        fn = lambda *a: gva(*a, mode=mode, pe_in_value=pe_in_value)  # noqa: E731
        out, grads = grads_of(fn, [t.cuda() for t in inp], g.cuda())
    finally:
        torch.use_deterministic_algorithms(prev)
    rout, rgrads = grads_of(lambda *a: ref_gva(*a, mode=mode, pe_in_value=pe_in_value), inp, g)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.cpu(), rout, rtol=1e-10, atol=1e-12)
    for a, b in zip(grads, rgrads):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-10, atol=1e-12)


@cuda_only
@pytest.mark.parametrize("mode", MODES)
def test_cuda_out_of_range_idx_documented_behaviour(mode):
    # unchecked (the default on CUDA: no sync), an out-of-range entry is
    # skipped exactly like -1; checked on request, it raises IndexError
    q, k, v, pe, idx = make_inputs(30, 20, 6, 8, dtype=torch.float32, device="cuda", seed=29)
    bad, padded = idx.clone(), idx.clone()
    bad[3, 2], bad[7, 0] = 20, -5
    padded[3, 2], padded[7, 0] = -1, -1
    assert torch.equal(gva(q, k, v, pe, bad, mode), gva(q, k, v, pe, padded, mode))
    with pytest.raises(IndexError, match=r"idx must be -1 or in \[0, M=20\), got values in \[-5, 20\]"):
        gva(q, k, v, pe, bad, mode, check_idx=True)
    prev = grt.ops._checks.set_check_device_values(True)
    try:
        with pytest.raises(IndexError, match="idx must be -1 or in"):
            gva(q, k, v, pe, bad, mode)
    finally:
        grt.ops._checks.set_check_device_values(prev)
    gva(q, k, v, pe, padded, mode, check_idx=True)  # valid indices pass the check


@cuda_only
def test_cuda_nan_input_propagates():
    q, k, v, pe, idx = make_inputs(10, 10, 4, 8, p_missing=0.0, dtype=torch.float32, device="cuda", seed=30)
    q[2, 1] = float("nan")
    for mode in MODES:
        out = gva(q, k, v, pe, idx, mode).cpu()
        assert torch.isnan(out[2, 1]), mode
        assert torch.isfinite(out[torch.arange(10) != 2]).all()


def test_softmax_backward_error_follows_the_documented_lse_bound():
    """docs/ops.md: the softmax backward recomputes the weights from a log-sum-exp rounded to the
    accumulation type, so its error grows like |lse| * eps, the order of the rounding of z itself.
    In float32 against the float64 twin on the same (rounded) inputs, at |z| up to 1e2 and 1e4."""
    q, k, v, pe, idx = make_inputs(64, 64, 8, 6, seed=3)
    weight = torch.randn(64, 6, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    eps = torch.finfo(torch.float32).eps
    for shift in (1e2, 1e4):
        inputs = [t.float() for t in (q + shift, k, v, pe)]  # the float32 values both sides see

        def grads(dtype, reference_twin):
            leaves = [t.detach().to(dtype).requires_grad_() for t in inputs]
            fn = reference.gaussian_vector_attention if reference_twin else gva
            (fn(*leaves, idx, mode="softmax") * weight.to(dtype)).sum().backward()
            return [t.grad.double() for t in leaves]

        got, want = grads(torch.float32, False), grads(torch.float64, True)
        # q's gradient is 0 up to rounding (the softmax is shift invariant over j): every error is
        # measured against the largest gradient of k, v and pe
        scale = max(float(w.abs().max()) for w in want[1:])
        err = max(float((g - w).abs().max()) for g, w in zip(got, want)) / scale
        assert err <= 4 * shift * eps, (shift, err)  # measured: 0.2-0.3 x shift * eps
    # exactly representable scores, where the rounded lse is all the error: 4 equal z = 1e8
    q1 = torch.full((1, 1), 1e8, requires_grad=True)
    v1 = torch.randn(4, 1, generator=torch.Generator().manual_seed(5)).requires_grad_()
    gva(q1, torch.zeros(4, 1), v1, torch.zeros(1, 4, 1), torch.arange(4)[None], mode="softmax").sum().backward()
    assert torch.allclose(v1.grad, torch.ones(4, 1))  # 4x the exact 0.25, as documented
