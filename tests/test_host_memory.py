"""grt.host_memory: large freed host blocks are reused instead of being mapped afresh."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import pytest

glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                           reason="mallopt tuning is glibc-only")

# Allocate, touch and free a 64 MiB tensor 15 times (warm-up), then 30 more; print the tune
# result, the minor page faults of those 30 rounds, and the bytes glibc holds in mmap'd blocks while one such tensor lives
# (mallinfo2's hblkhd).  Untuned, glibc maps every such block afresh (16k faults a round).
_PROBE = textwrap.dedent("""
    import ctypes, resource, sys, torch
    import grt.host_memory as hm
    tuned = False
    if sys.argv[1] == "1":
        tuned = hm.tune_cpu_allocator()
        assert hm.tune_cpu_allocator() == tuned  # idempotent: the first call decides
    class MallInfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                     "fordblks", "keepcost")]
    mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    mallinfo2.restype = MallInfo2
    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(16 << 20)
    mapped = mallinfo2().hblkhd
    del x
    for _ in range(15):  # tuned, the heap grows in the first few rounds while small objects settle
        x = torch.ones(16 << 20); del x
    f0 = faults()
    for _ in range(30):
        x = torch.ones(16 << 20); del x
    print(tuned, faults() - f0, mapped)
""")
BLOCK = 64 << 20
ROUND = BLOCK // 4096  # pages of one block


def _probe(call: bool, **env) -> tuple[str, int, int]:
    out = subprocess.run([sys.executable, "-c", _PROBE, "1" if call else "0"], capture_output=True, text=True,
                         env={**os.environ, **env}, check=True).stdout.split()
    return out[0], int(out[1]), int(out[2])


@glibc
def test_tuned_allocator_reuses_large_blocks():
    tuned, faults, mapped = _probe(True)
    plain, plain_faults, plain_mapped = _probe(False)
    assert tuned == "True" and plain == "False"
    # untuned, the live 64 MiB block is an mmap of its own; tuned, it comes from the heap
    assert plain_mapped >= BLOCK and mapped < BLOCK
    # untuned, every round maps (and faults in) the block afresh
    assert plain_faults > 28 * ROUND * 0.97
    # tuned, after the warm-up freed blocks are reused (the heap grew in at most the first 5-8
    # rounds, none later, in every probe seen)
    assert faults < 5 * ROUND


@glibc
def test_opt_out_and_preloaded_allocators_leave_malloc_alone():
    for env in ({"GRT_TUNE_CPU_ALLOCATOR": "0"}, {"LD_PRELOAD": "/nonexistent/libjemalloc.so.2"}):
        tuned, _, mapped = _probe(True, **env)
        assert tuned == "False" and mapped >= BLOCK


def test_trainer_tunes_on_the_cpu_only(monkeypatch):
    from grt import runs

    calls = []
    monkeypatch.setattr("grt.host_memory.tune_cpu_allocator", lambda: calls.append(1) or True)
    assert runs.run_device("cpu").type == "cpu" and calls == [1]


# The host cache (csrc/cpu/host_cache.cpp), in a subprocess: it becomes the process's CPU allocator.
_CACHE_PROBE = textwrap.dedent("""
    import os, random, sys, torch
    import torch.nn.functional as F
    import grt.host_memory as hm
    torch.manual_seed(0)
    x = torch.randn(1 << 20)
    lin = torch.nn.Linear(64, 64)
    h = torch.randn(40000, 64, requires_grad=True)
    ref = (F.gelu(x), lin(h).sum())  # computed by torch's own allocator
    ref[1].backward(); ref_grad = h.grad.clone(); h.grad = None
    assert hm.tune_cpu_allocator()
    # the same results through the cache (oneDNN's scratch memory comes through raw_allocate/raw_deallocate)
    out = lin(h).sum(); out.backward()
    assert torch.equal(F.gelu(x), ref[0]) and torch.equal(out, ref[1]) and torch.equal(h.grad, ref_grad)
    # the last freed block of a class is handed out again for another size of that class
    # (6 MiB + 4 KiB and 6 MiB + 8 KiB: both 7 MiB, the classes between 4 and 8 MiB being 1 MiB apart)
    a = torch.empty((6 << 20) + 4096, dtype=torch.uint8); pa = a.data_ptr(); del a
    before = hm.host_cache_stats()
    b = torch.empty((6 << 20) + 8192, dtype=torch.uint8)
    assert b.data_ptr() % 64 == 0
    if "GRT_HOST_CACHE_MB" not in os.environ:  # (a small limit may have given a back already)
        assert b.data_ptr() == pa, (b.data_ptr(), pa)
        assert hm.host_cache_stats()["hits"] == before["hits"] + 1
    del b
    # live blocks never overlap: random allocations and frees, each live block filled with its own value
    rng = random.Random(1)
    live = {}
    for step in range(400):
        if live and rng.random() < 0.45:
            key = rng.choice(sorted(live))
            t = live.pop(key)
            assert bool((t == key % 251).all()), f"block {key} was overwritten"
        else:
            n = rng.randrange(1 << 20, 9 << 20)
            live[step] = torch.full((n,), step % 251, dtype=torch.uint8)
    spans = sorted((t.data_ptr(), t.data_ptr() + t.numel()) for t in live.values())
    assert all(e0 <= s1 for (_, e0), (s1, _) in zip(spans, spans[1:]))
    assert all(bool((t == k % 251).all()) for k, t in live.items())
    live.clear()
    del t
    h.grad = None  # the last block allocated through the cache
    stats = hm.host_cache_stats()
    assert stats["blocks_in_use"] == 0, stats
    limit = int(float(os.environ.get("GRT_HOST_CACHE_MB", "1e9")) * (1 << 20))
    assert stats["cached_bytes"] <= limit, stats
    print(stats["released"])
""")


def _cache_probe(**env) -> int:
    res = subprocess.run([sys.executable, "-c", _CACHE_PROBE], capture_output=True, text=True,
                         env={**os.environ, **env}, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return int(res.stdout.split()[-1])


def test_host_cache_reuses_blocks_and_never_aliases_live_ones():
    assert _cache_probe() == 0  # a quarter of the RAM: nothing had to be given back


def test_host_cache_gives_blocks_back_above_its_limit():
    assert _cache_probe(GRT_HOST_CACHE_MB="16") > 0


def test_host_cache_survives_forked_loader_workers():
    """DataLoader workers fork while the parent allocates through the cache on other threads;
    the child must not inherit its lock held (that would hang the worker)."""
    script = textwrap.dedent("""
        import threading, torch
        import grt.host_memory as hm
        assert hm.tune_cpu_allocator()
        stop = threading.Event()
        def churn():
            while not stop.is_set():
                torch.empty(3 << 20, dtype=torch.uint8).fill_(1)
        threads = [threading.Thread(target=churn) for _ in range(2)]
        for t in threads: t.start()
        class Big(torch.utils.data.Dataset):
            def __len__(self): return 24
            def __getitem__(self, i): return torch.full((2 << 20,), float(i))
        loader = torch.utils.data.DataLoader(Big(), batch_size=4, num_workers=2, multiprocessing_context="fork")
        sums = [float(b[:, 0].sum()) for _ in range(2) for b in loader]
        stop.set()
        for t in threads: t.join()
        assert sums == [float(sum(range(i, i + 4))) for i in range(0, 24, 4)] * 2, sums
        print("ok")
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0 and res.stdout.split()[-1] == "ok", res.stderr[-3000:]


@pytest.mark.parametrize("value", ["lots", "-1", "inf", "nan"])
def test_host_cache_limit_must_be_a_size(value):
    res = subprocess.run([sys.executable, "-c", "import grt.host_memory as hm; hm.tune_cpu_allocator()"],
                         capture_output=True, text=True, env={**os.environ, "GRT_HOST_CACHE_MB": value})
    assert res.returncode != 0 and "GRT_HOST_CACHE_MB" in res.stderr and repr(value) in res.stderr
