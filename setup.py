"""Builds the one extension of grt, ``grt._C``, from ``csrc/``.

* A CPU-only torch (or no nvcc) builds the CPU kernels only.
* A CUDA torch with nvcc builds the CUDA kernels too; ``FORCE_CUDA=1`` forces
  them, ``GRT_NO_CUDA=1`` skips them, and ``TORCH_CUDA_ARCH_LIST`` picks the
  architectures as usual.
* ``GRT_ONLY="fps knn"`` (developers) compiles only the kernel files whose name
  starts with one of the words, plus the schema file; the other ops are then
  declared but have no kernel.
"""

import glob
import os
import shutil

from setuptools import setup

import torch
from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension

ROOT = os.path.dirname(os.path.abspath(__file__))


def _selected(paths):
    only = os.environ.get("GRT_ONLY", "").split()
    if not only:
        return paths
    return [p for p in paths if any(os.path.basename(p).startswith(w) for w in only)]


def extensions():
    rel = lambda ps: sorted(os.path.relpath(p, ROOT) for p in ps)  # noqa: E731
    sources = ["csrc/grt.cpp"] + rel(_selected(glob.glob(os.path.join(ROOT, "csrc", "cpu", "*.cpp"))))
    use_cuda = (
        os.environ.get("GRT_NO_CUDA", "0") != "1"
        and CUDA_HOME is not None
        and torch.version.cuda is not None
        and (torch.cuda.is_available() or os.environ.get("FORCE_CUDA", "0") == "1" or "TORCH_CUDA_ARCH_LIST" in os.environ)
    )
    # -ffp-contract=off: no fused multiply-add even where the target has one,
    # so the CPU FPS/kNN round every product and sum like the CUDA kernels.
    cxx = ["-O3", "-std=c++17", "-fopenmp", "-ffp-contract=off"]
    kwargs = dict(
        name="grt._C",
        include_dirs=[os.path.join(ROOT, "csrc")],
        extra_link_args=["-fopenmp"],
        py_limited_api=False,
    )
    if use_cuda:
        sources += rel(_selected(glob.glob(os.path.join(ROOT, "csrc", "cuda", "*.cu"))))
        # no --use_fast_math: FPS/kNN must match the CPU bit for bit, attention to 1e-5.
        nvcc = ["-O3", "-std=c++17", "-lineinfo", "--expt-relaxed-constexpr"]
        return [CUDAExtension(sources=sources, extra_compile_args={"cxx": cxx + ["-DGRT_WITH_CUDA"], "nvcc": nvcc + ["-DGRT_WITH_CUDA"]}, **kwargs)]
    return [CppExtension(sources=sources, extra_compile_args={"cxx": cxx}, **kwargs)]


class AtomicBuildExtension(BuildExtension):
    """Replaces an in-place ``.so`` by rename, so a process that has the old one
    loaded keeps running while a rebuild lands."""

    def copy_file(self, infile, outfile, *args, **kwargs):
        if str(outfile).endswith(".so"):
            tmp = f"{outfile}.tmp{os.getpid()}"
            shutil.copyfile(infile, tmp)
            os.replace(tmp, outfile)
            return outfile, 1
        return super().copy_file(infile, outfile, *args, **kwargs)


setup(
    ext_modules=extensions(),
    cmdclass={"build_ext": AtomicBuildExtension.with_options(use_ninja=True)},
)
