#!/usr/bin/env bash
# Build, on a machine WITHOUT a GPU, the site that benchmarks/gpu_session.sh's `build` stage would
# make on the GPU machine: grt with its CUDA kernels (sm_90) against the GPU machine's torch, kept
# as .devcarry/site-KEY.tar.gz.  Carried to the GPU machine (`carry: [".devcarry"]`), it replaces
# the call's ~70 s compile.  About 5 minutes on 2 cores, plus the downloads (torch's CUDA build is
# about 4 GB installed).  Run from the repository root:
#
#     bash benchmarks/build_site_cpu.sh            # TORCH=2.11.0 CUDA=13.0 ARCH=9.0 PYTHON=python3.12
#                                                  # WORK=/tmp/grt_cpu_site
#     TORCH_CLUSTER=1 bash benchmarks/build_site_cpu.sh   # also torch_cluster, from its sdist
#
# PYTHON must be the GPU machine's minor version (3.12): the extension is built for one ABI
# (``_C.cpython-312-...so``), and a site of another version does not import there, so
# gpu_session.sh compiles again (the key holds the version, so such a site is not even tried).
# TORCH_CLUSTER=1 also builds torch_cluster (all its CUDA ops, sm_$ARCH) from its source
# distribution, .devcarry/torch_cluster-*.tar.gz (``pip download --no-deps --no-binary :all:
# torch-cluster``), into .devcarry/tc-site-KEY.tar.gz: gpu_session.sh puts it on PYTHONPATH, so the
# anchor stack of bench_model.py and bench_sampling.py imports it instead of a JIT build of minutes.
#
# How: one venv with torch==$TORCH (PyPI's default build of it is the +cu130 one the GPU machine
# runs; it also brings CUDA's headers and libraries), one with NVIDIA's compiler wheels, every one
# pinned to $CUDA.* (an unpinned nvidia-nvvm is newer, and its PTX is refused by the older ptxas).
# CUDA_HOME is the compiler's nvidia/cu13 folder, with torch's CUDA headers and libraries copied
# in and a libcudart.so link.  The key is gpu_session.sh's (benchmarks/site_key.sh: torch version,
# arch, csrc/ and the build files): a site built from other sources or for another torch is not
# reused there.
set -euo pipefail
TORCH=${TORCH:-2.11.0}
CUDA=${CUDA:-13.0}
ARCH=${ARCH:-9.0}
PYTHON=${PYTHON:-python3.12}
WORK=${WORK:-/tmp/grt_cpu_site}
REPO=$(pwd)
mkdir -p "$WORK"
export PIP_CONFIG_FILE=/dev/null  # this machine's pip cap and local index would pick the CPU torch

if [ ! -x "$WORK/torch/bin/python" ]; then
    "$PYTHON" -m venv "$WORK/torch"
    "$WORK/torch/bin/pip" install -q "torch==$TORCH" numpy setuptools wheel ninja pybind11
fi
want=$("$PYTHON" -c "import sys; print(*sys.version_info[:2])")
have=$("$WORK/torch/bin/python" -c "import sys; print(*sys.version_info[:2])")
if [ "$want" != "$have" ]; then
    echo "$WORK/torch is a Python $have venv, not $PYTHON's $want: pick another WORK" >&2
    exit 1
fi
if [ ! -x "$WORK/nvcc/bin/python" ]; then
    python3 -m venv "$WORK/nvcc"
    "$WORK/nvcc/bin/pip" install -q "nvidia-cuda-nvcc==$CUDA.*" "nvidia-cuda-runtime==$CUDA.*" \
        "nvidia-cuda-cccl==$CUDA.*" "nvidia-nvvm==$CUDA.*" "nvidia-cuda-crt==$CUDA.*"
fi
major=${CUDA%%.*}
T=$(ls -d "$WORK"/torch/lib/python3*/site-packages/nvidia/cu"$major")
C=$(ls -d "$WORK"/nvcc/lib/python3*/site-packages/nvidia/cu"$major")
cp -rn "$T"/include/. "$C"/include/
cp -rn "$T"/lib/. "$C"/lib/
[ -e "$C/lib/libcudart.so" ] || ln -s "libcudart.so.$major" "$C/lib/libcudart.so"

src=$WORK/src site=$WORK/site
rm -rf "$src" "$site"
git clone -q "$REPO" "$src"  # the committed tree: what the key hashes
(cd "$src" && CUDA_HOME=$C PATH=$C/bin:$PATH TORCH_CUDA_ARCH_LIST=$ARCH MAX_JOBS=${MAX_JOBS:-2} \
    "$WORK/torch/bin/python" -m pip install -q --no-build-isolation --no-deps --target "$site" .)
find "$site/grt" -maxdepth 1 -name '_C*.so' -exec strip --strip-debug {} +
key=$(bash "$REPO/benchmarks/site_key.sh" "$WORK/torch/bin/python" "$ARCH" "$src")
mkdir -p "$REPO/.devcarry"
tar -czf "$REPO/.devcarry/site-$key.tar.gz" --exclude=__pycache__ -C "$site" .
echo "built $REPO/.devcarry/site-$key.tar.gz ($(du -h "$REPO/.devcarry/site-$key.tar.gz" | cut -f1)) for torch" \
     "$("$WORK/torch/bin/python" -c "import torch; print(torch.__version__)"), sm_${ARCH/./}"

if [ "${TORCH_CLUSTER:-0}" = 1 ]; then
    sdist=$(ls "$REPO"/.devcarry/torch_cluster-*.tar.gz | head -n 1)
    tc_src=$WORK/tc_src tc_site=$WORK/tc_site
    rm -rf "$tc_src" "$tc_site" && mkdir -p "$tc_src" && tar -xzf "$sdist" -C "$tc_src"
    (cd "$tc_src"/torch_cluster-* && CUDA_HOME=$C PATH=$C/bin:$PATH TORCH_CUDA_ARCH_LIST=$ARCH FORCE_CUDA=1 \
        MAX_JOBS=${MAX_JOBS:-2} "$WORK/torch/bin/python" -m pip install -q --no-build-isolation --no-deps \
        --target "$tc_site" .)
    find "$tc_site" -name '*.so' -exec strip --strip-debug {} +
    tc_key=$(bash "$REPO/benchmarks/site_key.sh" "$WORK/torch/bin/python" "$ARCH" --tc "$sdist")
    tar -czf "$REPO/.devcarry/tc-site-$tc_key.tar.gz" --exclude=__pycache__ -C "$tc_site" .
    echo "built $REPO/.devcarry/tc-site-$tc_key.tar.gz ($(du -h "$REPO/.devcarry/tc-site-$tc_key.tar.gz" | cut -f1))"
fi
echo "the CPU tests under that torch: PYTHONPATH=$site $WORK/torch/bin/python -m pytest -q tests" \
     "(pip install pytest hypothesis scipy h5py tqdm matplotlib into $WORK/torch first)"
