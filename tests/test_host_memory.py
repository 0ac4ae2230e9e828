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
