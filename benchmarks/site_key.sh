#!/usr/bin/env bash
# site_key.sh PYTHON ARCH [DIR]: the key that names a built site (.devcarry/site-KEY.tar.gz), a hash
# of PYTHON's torch version, the CUDA arch list and the build inputs of the checkout DIR (setup.py,
# build_backend.py, pyproject.toml and csrc/).  gpu_session.sh and build_site_cpu.sh both name their
# sites with it, so a site built on either machine is found by the other.
set -euo pipefail
py=$1 arch=$2
cd "${3:-.}"
{ "$py" -c "import torch; print(torch.__version__)"; echo "$arch";
  cat setup.py build_backend.py pyproject.toml $(find csrc -type f | LC_ALL=C sort); } | sha256sum | cut -c1-16
