#!/usr/bin/env bash
# Build MinkowskiEngine 0.5.4 (its last release, source only) CPU-only and install it into the
# Python environment of PYTHON (default: the `python` on PATH), for the optional `minkowski` sparse
# backend and the `me-reference` model of benchmarks/bench_minkloc3d.py.
#   bash scripts/install_minkowski.sh [PYTHON]
# Why a separate build environment: the engine's setup.py needs numpy.distutils, which breaks on
# current setuptools (and is gone from numpy 2), so it builds beside the target with numpy < 2 and
# setuptools < 60, against the same torch version; only the finished wheel enters the target.
# Needs a C++ compiler and OpenBLAS headers (Debian: apt-get install g++ libopenblas-dev).
# About 10 minutes on 2 cores.
set -euo pipefail
target=${1:-python}
torch_version=$("$target" -c "import torch; print(torch.__version__.split('+')[0])")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
pip_build=("$work/venv/bin/pip" install -q)
"${pip_build[@]}" "torch==$torch_version" "numpy<2" wheel ninja
"${pip_build[@]}" --no-deps "setuptools<60"   # torch asks for a newer one; the build needs this one
(cd "$work" && "$work/venv/bin/pip" download -q --no-deps --no-binary :all: --no-build-isolation \
  MinkowskiEngine==0.5.4 -d . && tar xzf MinkowskiEngine-0.5.4.tar.gz)
(cd "$work/MinkowskiEngine-0.5.4" && MAX_JOBS=${MAX_JOBS:-2} "$work/venv/bin/python" setup.py -q \
  bdist_wheel --cpu_only --blas=openblas)
"$target" -m pip install --no-deps "$work"/MinkowskiEngine-0.5.4/dist/*.whl
"$target" -c "from lifelongpr.models.sparse import available_backends; print('sparse backends:', available_backends())"
