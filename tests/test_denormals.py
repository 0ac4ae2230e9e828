"""grt.denormals: subnormal floats flushed to zero in the calling thread and every intra-op thread."""

from __future__ import annotations

import platform

import pytest
import torch

from grt import denormals

x86 = pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                         reason="the FTZ/DAZ switch is x86-64's MXCSR")
TINY = torch.finfo(torch.float32).tiny


@pytest.fixture
def restored():
    """Two intra-op threads (on any core count), subnormals kept again afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    denormals.flush_denormals(False)
    yield
    denormals.flush_denormals(False)
    torch.set_num_threads(threads)


def _subnormal_products() -> torch.Tensor:
    """1e-39 * 1 over 4M elements: an elementwise op large enough to run on every intra-op thread;
    returns the count of nonzero results per quarter of the tensor."""
    x = torch.full((4 << 20,), 1e-39, dtype=torch.float32)
    y = x * torch.ones((), dtype=torch.float32)
    return (y != 0).view(4, -1).sum(1)


@x86
def test_flush_reaches_every_intra_op_thread(restored):
    kept = _subnormal_products()
    assert kept.tolist() == [1 << 20] * 4  # subnormals survive by default
    assert not denormals.denormals_flushed()
    assert denormals.flush_denormals(True)
    assert denormals.denormals_flushed()
    flushed, seen = torch.ops.grt.flush_denormals_state()
    assert flushed == seen == 2  # the caller is one of the pool's two threads
    assert _subnormal_products().tolist() == [0] * 4  # every thread's share flushed, not only the caller's
    big = torch.tensor([TINY, 1.0, -TINY])  # the smallest normal float is not touched
    assert torch.equal(big * 1.0, big)
    assert denormals.flush_denormals(False)
    assert not denormals.denormals_flushed() and _subnormal_products().tolist() == [1 << 20] * 4


@x86
def test_flushed_state_survives_a_resized_pool(restored):
    """Threads the pool creates later copy the creating thread's MXCSR."""
    denormals.flush_denormals(True)
    torch.set_num_threads(1)
    torch.set_num_threads(2)
    assert denormals.denormals_flushed() and _subnormal_products().tolist() == [0] * 4


@x86
def test_auto_flush_follows_the_environment(restored, monkeypatch):
    monkeypatch.setenv("GRT_FLUSH_DENORMALS", "0")
    assert not denormals.auto_flush_denormals() and not denormals.denormals_flushed()
    monkeypatch.setenv("GRT_FLUSH_DENORMALS", "yes")
    with pytest.raises(ValueError, match="GRT_FLUSH_DENORMALS"):
        denormals.auto_flush_denormals()
    monkeypatch.delenv("GRT_FLUSH_DENORMALS")
    assert denormals.auto_flush_denormals() and denormals.denormals_flushed()


def test_flush_denormals_wants_a_bool():
    with pytest.raises(TypeError, match="enabled must be a bool"):
        denormals.flush_denormals(1)


def test_commands_flush_on_the_cpu_only(monkeypatch):
    from grt import runs

    calls = []
    monkeypatch.setattr("grt.host_memory.tune_cpu_allocator", lambda: True)
    monkeypatch.setattr("grt.denormals.auto_flush_denormals", lambda: calls.append(1) or True)
    assert runs.run_device("cpu").type == "cpu" and calls == [1]
