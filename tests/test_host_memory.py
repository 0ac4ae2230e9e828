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

# Allocate, touch and free a 64 MiB tensor 31 times; print (tune result, minor page faults of the
# last 30 rounds).  Untuned, glibc maps every such block afresh (16k faults a round).
_PROBE = textwrap.dedent("""
    import resource, sys, torch
    import grt.host_memory as hm
    tuned = False
    if sys.argv[1] == "1":
        tuned = hm.tune_cpu_allocator()
        assert hm.tune_cpu_allocator() == tuned  # idempotent: the first call decides
    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(16 << 20); del x
    f0 = faults()
    for _ in range(30):
        x = torch.ones(16 << 20); del x
    print(tuned, faults() - f0)
""")


def _probe(call: bool, **env) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", _PROBE, "1" if call else "0"], capture_output=True, text=True,
                         env={**os.environ, **env}, check=True).stdout.split()
    return out[0], int(out[1])


@glibc
def test_tuned_allocator_reuses_large_blocks():
    tuned, faults = _probe(True)
    plain, plain_faults = _probe(False)
    assert tuned == "True" and plain == "False"
    assert plain_faults > 28 * 16000  # each round maps (and faults in) its 16k pages afresh
    # tuned, the freed block is reused; the heap may still grow a few times while small Python
    # objects settle into the freed space (seen: one or two rounds' worth)
    assert faults < 5 * 16384


@glibc
def test_opt_out_and_preloaded_allocators_leave_malloc_alone():
    assert _probe(True, GRT_TUNE_CPU_ALLOCATOR="0")[0] == "False"
    assert _probe(True, LD_PRELOAD="/nonexistent/libjemalloc.so.2")[0] == "False"


def test_trainer_tunes_on_the_cpu_only(monkeypatch):
    from grt import runs

    calls = []
    monkeypatch.setattr("grt.host_memory.tune_cpu_allocator", lambda: calls.append(1) or True)
    assert runs.run_device("cpu").type == "cpu" and calls == [1]
