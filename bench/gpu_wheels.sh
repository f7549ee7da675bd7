#!/usr/bin/env bash
# The wheels an offline GPU node may lack, for bench/gpu_check.py (make gpu-wheels). Run it on a machine with
# network access; copy the folder next to the repository tree on the node (the check installs from it, offline).
#
#   bench/gpu_wheels.sh                  # -> gpu_wheels/, for CPython 3.12 on manylinux x86-64
#   PY=3.11 bench/gpu_wheels.sh DIR      # another Python of the node (python3 --version there)
#
# The project's requirements (setup.cfg) and pytest with their dependencies, binary wheels only, for the node's
# Python and platform tags, never torch: the node's own CUDA build is the one under test. gpu_check.py installs
# only the wheels of distributions the node does not have (pip install --no-index --no-deps --target).
set -euo pipefail

DIR=${1:-gpu_wheels}
PY=${PY:-3.12}
PYTHON=${PYTHON:-python3}
PLATFORMS=${PLATFORMS:-"manylinux2014_x86_64 manylinux_2_17_x86_64 manylinux_2_28_x86_64"}
REQUIREMENTS=${REQUIREMENTS:-"shapely>=2.0 tqdm>=4.60 safetensors>=0.4 transformers>=4.51 tokenizers>=0.20 numpy>=1.24 pytest>=7"}

if ! [[ $PY =~ ^3\.[0-9]+$ ]]; then
    echo "gpu_wheels.sh: PY must be a Python version like 3.12, got '$PY'" >&2
    exit 2
fi
platform_args=()
for p in $PLATFORMS; do platform_args+=(--platform "$p"); done
mkdir -p "$DIR"
# shellcheck disable=SC2086  # REQUIREMENTS is a list of specifiers
"$PYTHON" -m pip download --only-binary=:all: --python-version "$PY" --implementation cp "${platform_args[@]}" \
    --dest "$DIR" $REQUIREMENTS
n=$(find "$DIR" -maxdepth 1 -name '*.whl' | wc -l)
echo "gpu_wheels.sh: $n wheels for CPython $PY ($PLATFORMS) in $DIR: $(du -sh "$DIR" | cut -f1)"
