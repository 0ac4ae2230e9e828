"""The install contract: the torch-version record and check, the C++ standard
rule (torch chooses it; it satisfies the torch headers), and the build
backend's choice of torch (setup.py and build_backend.py)."""

import ctypes
import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import grt
from grt.ops import _extension

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    """Import a file of the repository root (setup.py without running setup())."""
    sys.path.insert(0, str(ROOT))
    try:
        spec = importlib.util.spec_from_file_location(f"_grt_{name}", ROOT / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(ROOT))


@pytest.fixture(scope="module")
def setup_py():
    return _load("setup")


@pytest.fixture(scope="module")
def backend():
    return _load("build_backend")


# ---------------------------------------------------------------- version record


def test_build_record_matches_running_torch():
    from grt import _build_info

    assert _build_info.TORCH_VERSION == torch.__version__
    _extension.check_torch_version()  # the check `import grt` ran passes again


def test_mismatched_torch_is_a_one_line_import_error(monkeypatch):
    from grt import _build_info

    monkeypatch.setattr(_build_info, "TORCH_VERSION", "2.6.0+cu124")
    with pytest.raises(ImportError) as info:
        _extension.check_torch_version()
    message = str(info.value)
    assert "\n" not in message
    assert "torch 2.6.0+cu124" in message and f"torch {torch.__version__}" in message
    assert "rebuild" in message


def test_running_torch_change_is_caught(monkeypatch):
    monkeypatch.setattr(torch, "__version__", "9.9.9")
    with pytest.raises(ImportError, match=r"built against torch .* but torch 9\.9\.9 is installed"):
        _extension.check_torch_version()


def test_missing_build_record_is_an_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "grt._build_info", None)  # makes the import fail
    with pytest.raises(ImportError, match="no build record"):
        _extension.check_torch_version()


def test_import_grt_fails_in_a_fresh_process_on_mismatch(tmp_path):
    """The real import path: a copy of the package whose record names another torch."""
    pkg = Path(grt.__file__).parent
    copy = tmp_path / "grt"
    subprocess.run(["cp", "-r", str(pkg), str(copy)], check=True)
    (copy / "_build_info.py").write_text('TORCH_VERSION = "2.6.0"\n')
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", "import grt"], env=env, capture_output=True, text=True)
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: grt was built against torch 2.6.0 but torch ")
    assert torch.__version__ in last


# ---------------------------------------------------------------- C++ standard


def _aten_guard() -> str:
    """The oldest ``__cplusplus`` the installed torch's headers accept (ATen's own guard)."""
    header = (Path(torch.__file__).parent / "include" / "ATen" / "ATen.h").read_text()
    return re.search(r"__cplusplus\s*<\s*(\d+)L", header).group(1)


def test_extension_leaves_the_standard_to_torch(setup_py):
    (ext,) = setup_py.extensions()
    args = ext.extra_compile_args
    for flags in args.values() if isinstance(args, dict) else [args]:
        assert not [f for f in flags if f.startswith("-std")], flags


def test_build_compiles_in_a_standard_torchs_headers_accept(setup_py, tmp_path):
    """Our compile flags through torch's BuildExtension, on a probe that fails to
    compile below ATen's guard and records the standard it was compiled in."""
    (ext,) = setup_py.extensions()
    cxx = ext.extra_compile_args["cxx"] if isinstance(ext.extra_compile_args, dict) else ext.extra_compile_args
    guard = _aten_guard()
    (tmp_path / "probe.cpp").write_text(
        f"#if __cplusplus < {guard}L\n#error compiled below the standard of the torch headers\n#endif\n"
        "extern \"C\" long grt_probe_standard() { return __cplusplus; }\n"
    )
    script = (
        "import sys; from setuptools import setup; "
        "from torch.utils.cpp_extension import BuildExtension, CppExtension; "
        f"setup(name='probe', ext_modules=[CppExtension('probe', ['probe.cpp'], extra_compile_args={cxx!r})], "
        "cmdclass={'build_ext': BuildExtension.with_options(use_ninja=False)}, script_args=['-q', 'build_ext', '--inplace'])"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    (built,) = tmp_path.glob("probe*.so")
    standard = ctypes.CDLL(str(built)).grt_probe_standard
    standard.restype = ctypes.c_long
    assert standard() >= int(guard)


def test_wheel_pins_the_installed_torch_distribution(setup_py, monkeypatch):
    """The pin is the distribution's version, which pip can match, even where
    ``torch.__version__`` carries a local label the metadata lacks (PyPI's CUDA wheels)."""
    import importlib.metadata

    monkeypatch.setattr(torch, "__version__", "2.14.1+cu130")
    assert setup_py.torch_requirement() == f"torch=={importlib.metadata.version('torch')}"


# ---------------------------------------------------------------- torch range and backend


@pytest.mark.parametrize("version", ["2.6.0", "2.13.0+cpu", "2.14.1+cu130", "2.10"])
def test_supported_torch_passes(backend, version):
    backend.check_torch_version(version)


@pytest.mark.parametrize("version", ["2.5.1", "2.14.2", "2.15.0", "3.0.0"])
def test_unsupported_torch_stops_with_one_line(backend, version):
    with pytest.raises(SystemExit) as info:
        backend.check_torch_version(version)
    message = str(info.value)
    assert "\n" not in message and f"torch {version}" in message and backend.TORCH_REQUIREMENT in message


def test_torch_requirement_spells_the_range(backend):
    assert backend.TORCH_REQUIREMENT == "torch>=2.6,<=2.14.1"
    assert backend.parse_version("2.14.0a0+git123") == (2, 14, 0)
    with pytest.raises(ValueError, match="cannot read"):
        backend.parse_version("nightly")


def test_backend_finds_the_target_interpreters_torch(backend):
    version, folder = backend.target_torch()
    assert version.split("+")[0] == torch.__version__.split("+")[0]
    assert Path(folder, "torch") == Path(torch.__file__).parent


def test_isolated_hook_builds_against_the_target_torch(tmp_path):
    """pip's view: a build environment with setuptools only, site-packages hidden (``-S``),
    the hook run by the target interpreter; the build then imports the target's torch."""
    site = Path(importlib.util.find_spec("setuptools").origin).parents[1]
    buildenv = tmp_path / "buildenv"
    buildenv.mkdir()
    for name in ("setuptools", "pkg_resources", "_distutils_hack"):
        if (site / name).exists():
            (buildenv / name).symlink_to(site / name)
    hook = (
        f"import importlib.util, json, sys; sys.path[:0] = [{str(buildenv)!r}, {str(ROOT)!r}]; "
        "assert importlib.util.find_spec('torch') is None; "
        "import build_backend; reqs = build_backend.get_requires_for_build_wheel(); "
        "import torch; print(json.dumps([reqs, torch.__version__]))"
    )
    out = subprocess.run([sys.executable, "-S", "-c", hook], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    reqs, version = json.loads(out.stdout.strip().splitlines()[-1])
    assert reqs == [] and version == torch.__version__


def test_sdist_carries_every_kernel_source_and_header(tmp_path):
    """An sdist (what ``pip download --no-binary`` or a source mirror gives a user) holds every
    file of csrc/: setuptools alone packs only the .cpp/.cu named in setup.py, not the headers
    and included kernels (MANIFEST.in adds them)."""
    import tarfile

    out = subprocess.run([sys.executable, "setup.py", "-q", "sdist", "-d", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    (archive,) = tmp_path.glob("grt-*.tar.gz")
    with tarfile.open(archive) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    wanted = {p.relative_to(ROOT).as_posix() for p in (ROOT / "csrc").rglob("*") if p.is_file()}
    assert wanted and wanted <= names, sorted(wanted - names)
    assert {"setup.py", "build_backend.py", "pyproject.toml", "src/grt/__init__.py"} <= names
