"""Every benchmark script starts: its imports resolve and its arguments parse (``--help``).

The benchmarks run mostly on the GPU machine, in calls of a few minutes that are hard to get;
a script that fails on an import or a typo in its argument parser loses such a call.  This
runs each one's ``--help`` on any machine, in a fresh interpreter (the scripts put
``benchmarks/`` on ``sys.path`` themselves, as they do there).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import grt

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
SCRIPTS = sorted(p.name for p in BENCHMARKS.glob("*.py") if not p.name.startswith("_"))


def test_the_scripts_are_found():
    assert {"bench_attention.py", "bench_model.py", "ncu_attention.py", "profile_model.py"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_help_runs(script):
    env = dict(os.environ)
    here = str(Path(grt.__file__).resolve().parent.parent)  # the grt these tests import, installed or not
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    res = subprocess.run([sys.executable, str(BENCHMARKS / script), "--help"], capture_output=True, text=True,
                         env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "usage:" in res.stdout
