#!/usr/bin/env bash
# Download, here, the wheels tools/gpu_check.sh installs on a GPU machine that cannot reach PyPI (Python 3.12,
# x86-64 Linux, the device machines' interpreter) into .whl/ (ignored by git; the device tool's `carry`).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 -d .whl cholespy==2.2.0 faiss-cpu==1.16.1
ls -la .whl
