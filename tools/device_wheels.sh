#!/usr/bin/env bash
# Fetch, on a machine with internet, the wheels a GPU machine without internet lacks: Taichi, the two small
# packages it and we need that a bare GPU image does not hold, and a setuptools new enough to build this
# checkout (pyproject.toml's SPDX license string needs >= 77; the image's may be older). They go to .whl/
# (git-ignored; about 58 MB). Copy .whl/ with the checkout to the GPU machine and run tools/device_check.sh
# there.
#
#   bash tools/device_wheels.sh [PYTHON_VERSION]    # default 3.12, the GPU image's python3
set -euo pipefail
cd "$(dirname "$0")/.."
py="${1:-3.12}"
mkdir -p .whl
rm -f .whl/*.whl
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  platforms+=(--platform "$p")
done
# versions pinned to the ones CI tests (pyproject.toml allows taichi 1.7.x)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$py" --implementation cp "${platforms[@]}" \
  -d .whl taichi==1.7.4 dill==0.4.1 plyfile==1.1.5 setuptools==84.2.1
ls -l .whl
du -ch .whl/*.whl | tail -1
