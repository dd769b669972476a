#!/bin/bash
# Wheels for a GPU machine that cannot reach a package registry: the packages this repository
# imports that a CUDA JAX image (Python 3.12, x86-64) usually lacks, downloaded here into .whl/
# (git-ignored) without their dependencies, each pinned to the version CI tests.
#
#   bash experiments/gpu_wheels.sh [PYTHON_VERSION]      (default 3.12)
#
# On the GPU machine, before any command that imports sim/, data_pipeline/ or serving:
#   python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
#   export PYTHONPATH=/tmp/site:$PWD
set -euo pipefail
PYV=${1:-3.12}
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
PINS=(
  grain==0.2.18 array-record==0.8.6 cloudpickle==3.1.3 portpicker==1.6.0  # data loader
  mujoco==3.17.0 mujoco-mjx==3.17.0 glfw==2.11.0 pyopengl==3.1.10 trimesh==5.2.4  # simulator
  mink==1.3.0 qpsolvers==4.13.0 daqp==0.11.0  # retargeting and scripted experts
  websockets==17.4  # serving
)
PLATFORMS=()
for p in manylinux_2_28 manylinux_2_27 manylinux_2_24 manylinux_2_17 manylinux2014 manylinux1; do
  PLATFORMS+=(--platform "${p}_x86_64")
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PYV" \
  --implementation cp "${PLATFORMS[@]}" -d .whl "${PINS[@]}"
du -sh .whl
