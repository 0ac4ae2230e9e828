"""grt's PEP 517 build backend: setuptools, compiling against the torch grt will run with.

A C++ extension only loads with the torch it was compiled against, so the
build must use the torch of the environment being installed into.  pip builds
in an isolated environment (its own site-packages; the target's are hidden)
and would fetch a torch of its own there.  This backend asks the target
interpreter (``sys.executable``, which pip runs the hooks with) where its torch
is and puts that folder at the END of ``sys.path`` of the build, so the build
compiles against exactly the installed torch and downloads none:

* target has a supported torch  -> no torch build requirement; build against it;
* target has an unsupported one -> stop in the first hook with one line saying
  what to install;
* target has no torch           -> require ``TORCH_REQUIREMENT`` in the build
  environment; the wheel then pins that exact version (see ``setup.py``).

Every other hook is setuptools' own.  With ``--no-build-isolation`` (or
``python setup.py ...``) the torch on ``sys.path`` is used as it is.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from typing import Optional, Tuple

from setuptools import build_meta as _setuptools

TORCH_MIN = (2, 6, 0)
TORCH_MAX = (2, 14, 1)
TORCH_REQUIREMENT = "torch>={}.{},<={}.{}.{}".format(*TORCH_MIN[:2], *TORCH_MAX)
"""The torch releases grt builds and runs with (both ends tested)."""

# Run by the target interpreter with pip's build-environment variables removed:
# prints [version, folder holding the torch package] or null.
_FIND_TORCH = (
    "import importlib.metadata as m, importlib.util as u, json, os\n"
    "s = u.find_spec('torch')\n"
    "print(json.dumps(s and [m.version('torch'), os.path.dirname(list(s.submodule_search_locations)[0])]))"
)


def parse_version(version: str) -> Tuple[int, int, int]:
    """``"2.13.0+cpu"`` -> ``(2, 13, 0)``; a missing patch number counts as 0."""
    m = re.match(r"(\d+)\.(\d+)(?:\.(\d+))?", version)
    if m is None:
        raise ValueError(f"cannot read a torch version from {version!r}")
    return int(m.group(1)), int(m.group(2)), int(m.group(3) or 0)


def check_torch_version(version: str) -> None:
    """Stop the build with one line if ``version`` is outside ``TORCH_REQUIREMENT``."""
    if not TORCH_MIN <= parse_version(version) <= TORCH_MAX:
        raise SystemExit(
            f"grt needs {TORCH_REQUIREMENT} but this environment has torch {version}; "
            f"run `pip install '{TORCH_REQUIREMENT}'` first (or use a fresh environment), then install grt again."
        )


def target_torch() -> Optional[Tuple[str, str]]:
    """``(version, folder)`` of the torch the target interpreter imports, or None."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONNOUSERSITE")}
    out = subprocess.run([sys.executable, "-c", _FIND_TORCH], env=env, capture_output=True, text=True, check=True)
    found = json.loads(out.stdout)
    return tuple(found) if found else None


def _use_target_torch() -> bool:
    """Make the target's torch importable here if the build has none; whether a torch is importable."""
    if importlib.util.find_spec("torch") is not None:
        return True
    found = target_torch()
    if found is None:
        return False
    check_torch_version(found[0])
    sys.path.append(found[1])
    return True


def _torch_requirements(config_settings=None):
    return [] if _use_target_torch() else [TORCH_REQUIREMENT]


get_requires_for_build_wheel = _torch_requirements
get_requires_for_build_editable = _torch_requirements
get_requires_for_build_sdist = _torch_requirements


def _with_torch(hook):
    def run(*args, **kwargs):
        _use_target_torch()
        return hook(*args, **kwargs)

    run.__name__ = hook.__name__
    return run


prepare_metadata_for_build_wheel = _with_torch(_setuptools.prepare_metadata_for_build_wheel)
prepare_metadata_for_build_editable = _with_torch(_setuptools.prepare_metadata_for_build_editable)
build_wheel = _with_torch(_setuptools.build_wheel)
build_editable = _with_torch(_setuptools.build_editable)
build_sdist = _with_torch(_setuptools.build_sdist)
