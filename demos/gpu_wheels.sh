#!/usr/bin/env bash
# Fill wheels/ for demos/gpu_check.sh, where PyPI is reachable: the packages the GPU
# machine lacks, for its Python (3.12, manylinux_2_27 x86_64), without their deps:
# taichi 1.7.4 and dill (taichi also needs numpy, colorama and rich, which the GPU
# machine has; imageio-ffmpeg is not carried: the tests that need it skip there).
# Then checks that the working tree that travels (tracked and untracked files that git
# does not ignore) and the wheels fit in LIMIT_MIB (64).
#
#   demos/gpu_wheels.sh [DIR]                    # DIR: default wheels
#   PYVER=3.11 demos/gpu_wheels.sh DIR           # wheels for another Python
#   demos/gpu_wheels.sh --host-deps DIR PYTHON   # the packages the GPU machine has
#       installed (numpy, matplotlib, imageio, tqdm, rich, colorama, pytest,
#       hypothesis and their deps), for PYTHON: only for a dry run of the check on a
#       machine whose Python lacks them (tests/test_gpu_check.py); never carried
#
# Exit status: 0, 1 when a download failed, 2 when the tree and wheels exceed LIMIT_MIB.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "${1:-}" = "--host-deps" ]; then
    DIR=${2:?--host-deps DIR PYTHON}
    PY=${3:?--host-deps DIR PYTHON}
    mkdir -p "$DIR"
    "$PY" -m pip download --quiet --disable-pip-version-check --only-binary=:all: -d "$DIR" \
        numpy matplotlib imageio tqdm rich colorama pytest hypothesis || exit 1
    ls -l "$DIR"
    exit 0
fi

DIR=${1:-wheels}
PYVER=${PYVER:-3.12}
PLATFORM=${PLATFORM:-manylinux_2_27_x86_64}
LIMIT_MIB=${LIMIT_MIB:-64}
mkdir -p "$DIR"
python3 -m pip download --quiet --disable-pip-version-check --no-deps --python-version "$PYVER" \
    --only-binary=:all: --platform "$PLATFORM" -d "$DIR" taichi==1.7.4 dill || exit 1
ls -l "$DIR"

tree=$(git ls-files -z --cached --others --exclude-standard | xargs -0 stat -c %s 2>/dev/null \
       | awk '{s += $1} END {print s + 0}')
wheels=$(find "$DIR" -maxdepth 1 -name '*.whl' -printf '%s\n' | awk '{s += $1} END {print s + 0}')
total=$((tree + wheels))
limit=$((LIMIT_MIB * 1024 * 1024))
awk -v t="$tree" -v w="$wheels" -v l="$LIMIT_MIB" 'BEGIN {
    printf "working tree %.1f MiB + wheels %.1f MiB = %.1f MiB (limit %d MiB)\n", t / 2^20, w / 2^20, (t + w) / 2^20, l }'
if [ "$total" -gt "$limit" ]; then
    echo "over the limit: the tree and $DIR do not travel together"
    exit 2
fi
echo "carry $DIR with the working tree"
