"""Builds the one extension of grt, ``grt._C``, from ``csrc/``, against the torch on ``sys.path``.

``pip install .`` goes through ``build_backend.py``, which makes that torch the
one of the environment being installed into.  The build

* compiles in the C++ standard of that torch (its BuildExtension's own choice);
* writes ``grt/_build_info.py`` next to ``_C`` with the torch version it was
  compiled against (``import grt`` refuses another one) and pins that exact
  torch distribution in the wheel's dependencies;
* builds the CPU kernels with a CPU-only torch (or without nvcc), and the CUDA
  kernels too with a CUDA torch and nvcc; ``FORCE_CUDA=1`` forces them,
  ``GRT_NO_CUDA=1`` skips them, ``TORCH_CUDA_ARCH_LIST`` picks the
  architectures as usual;
* ``GRT_ONLY="fps knn"`` (developers) compiles only the kernel files whose name
  starts with one of the words, plus the schema file; the other ops are then
  declared but have no kernel.
"""

import functools
import glob
import importlib.metadata
import importlib.util
import os
import sys

from setuptools import setup

ROOT = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, ROOT)

import torch  # noqa: E402
from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension  # noqa: E402

from build_backend import check_torch_version  # noqa: E402

def _selected(paths):
    only = os.environ.get("GRT_ONLY", "").split()
    if not only:
        return paths
    return [p for p in paths if any(os.path.basename(p).startswith(w) for w in only)]


def _use_cuda():
    return (
        os.environ.get("GRT_NO_CUDA", "0") != "1"
        and CUDA_HOME is not None
        and torch.version.cuda is not None
        and (torch.cuda.is_available() or os.environ.get("FORCE_CUDA", "0") == "1" or "TORCH_CUDA_ARCH_LIST" in os.environ)
    )


def extensions():
    rel = lambda ps: sorted(os.path.relpath(p, ROOT) for p in ps)  # noqa: E731
    sources = ["csrc/grt.cpp"] + rel(_selected(glob.glob(os.path.join(ROOT, "csrc", "cpu", "*.cpp"))))
    # No -std flag: torch's BuildExtension then adds the standard the torch
    # being built against uses itself (C++17 in older releases, C++20 in newer
    # ones, whose headers need it), for g++ and nvcc alike.
    # -ffp-contract=off: no fused multiply-add even where the target has one,
    # so the CPU FPS/kNN round every product and sum like the CUDA kernels.
    cxx = ["-O3", "-fopenmp", "-ffp-contract=off"]
    kwargs = dict(
        name="grt._C",
        include_dirs=[os.path.join(ROOT, "csrc")],
        extra_link_args=["-fopenmp"],
        py_limited_api=False,
    )
    if _use_cuda():
        sources += rel(_selected(glob.glob(os.path.join(ROOT, "csrc", "cuda", "*.cu"))))
        # no --use_fast_math: FPS/kNN must match the CPU bit for bit, attention to 1e-5.
        nvcc = ["-O3", "-lineinfo", "--expt-relaxed-constexpr"]
        return [CUDAExtension(sources=sources, extra_compile_args={"cxx": cxx + ["-DGRT_WITH_CUDA"], "nvcc": nvcc + ["-DGRT_WITH_CUDA"]}, **kwargs)]
    return [CppExtension(sources=sources, extra_compile_args={"cxx": cxx}, **kwargs)]


@functools.lru_cache(maxsize=None)
def _load_io():
    """``grt._io`` (atomic writes) loaded from its file: the package itself needs ``_C``."""
    spec = importlib.util.spec_from_file_location("_grt_io", os.path.join(ROOT, "src", "grt", "_io.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BUILD_INFO = '''"""Written by setup.py when grt._C was built: the torch it was compiled against."""

TORCH_VERSION = {version!r}
'''


class GrtBuildExtension(BuildExtension):
    """Writes ``grt/_build_info.py`` beside ``_C``, and replaces an in-place
    ``.so`` by rename, so a process that has the old one loaded keeps running
    while a rebuild lands."""

    def run(self):
        super().run()
        info = os.path.join(os.path.dirname(self.get_ext_fullpath("grt._C")), "_build_info.py")
        _load_io().atomic_write_text(info, BUILD_INFO.format(version=torch.__version__))

    def copy_file(self, infile, outfile, *args, **kwargs):
        if str(outfile).endswith(".so"):
            with open(infile, "rb") as f:
                _load_io().atomic_write_bytes(outfile, f.read())
            return outfile, 1
        return super().copy_file(infile, outfile, *args, **kwargs)


def torch_requirement():
    """``torch==<the installed distribution's version>``: the wheel runs only with that torch.

    The distribution's version, not ``torch.__version__``: PyPI's CUDA wheels
    say ``2.14.1`` in their metadata but ``2.14.1+cu130`` in ``__version__``,
    and a pin pip cannot match makes the install unresolvable.
    """
    return f"torch=={importlib.metadata.version('torch')}"


if __name__ == "__main__":
    check_torch_version(torch.__version__)
    setup(
        install_requires=[torch_requirement(), "numpy>=1.24", "h5py>=3.8", "tqdm>=4.60", "matplotlib>=3.7"],
        ext_modules=extensions(),
        cmdclass={"build_ext": GrtBuildExtension.with_options(use_ninja=True)},
    )
