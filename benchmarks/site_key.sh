#!/usr/bin/env bash
# site_key.sh PYTHON ARCH [DIR]: the key that names a built site (.devcarry/site-KEY.tar.gz), a hash
# of PYTHON's version (major.minor: the extension's ABI tag, cpython-312 on the GPU machine), its
# torch version, the CUDA arch list and the build inputs of the checkout DIR (setup.py,
# build_backend.py, pyproject.toml and csrc/).  gpu_session.sh and build_site_cpu.sh both name their
# sites with it, so a site built on either machine is found by the other.
# site_key.sh PYTHON ARCH --tc SDIST: the key of a torch_cluster site built from the source
# distribution SDIST (.devcarry/tc-site-KEY.tar.gz): Python and torch versions, arch, SDIST's name.
set -euo pipefail
py=$1 arch=$2
if [ "${3:-}" = --tc ]; then
    { "$py" -c "import sys, torch; print(*sys.version_info[:2], torch.__version__)"; echo "$arch";
      basename "$4"; } | sha256sum | cut -c1-16
    exit 0
fi
cd "${3:-.}"
{ "$py" -c "import sys, torch; print(*sys.version_info[:2], torch.__version__)"; echo "$arch";
  cat setup.py build_backend.py pyproject.toml $(find csrc -type f | LC_ALL=C sort); } | sha256sum | cut -c1-16
