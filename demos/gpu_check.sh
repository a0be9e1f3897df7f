#!/usr/bin/env bash
# One command for a machine with an NVIDIA GPU: install from wheels carried in the
# working tree, run the tests on arch "cuda", run the benchmark up to N = 16384, and
# write everything to one folder.
#
#   demos/gpu_check.sh [OUT_DIR]            # on the GPU machine (no network needed)
#   demos/gpu_check.sh --fetch              # beforehand, where PyPI is reachable: fill wheels/
#
# The tests run on ARCH through TI_ARCH, which overrides every init(arch=...) they make.
# Settings (environment): ARCH (default cuda), SIZES (default 64,...,16384),
# WHEELS (default ./wheels), PYTEST_ARGS (default -q -x). ARCH=cpu SIZES=64,128 runs the
# same steps on a CPU, which is how the script itself is tested.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=${WHEELS:-wheels}
ARCH=${ARCH:-cuda}
SIZES=${SIZES:-64,128,256,512,1024,2048,4096,8192,16384}
PYTHON=${PYTHON:-python3}

if [ "${1:-}" = "--fetch" ]; then
    mkdir -p "$WHEELS"
    "$PYTHON" -m pip download --dest "$WHEELS" --only-binary=:all: \
        "taichi>=1.7.2" numpy matplotlib imageio imageio-ffmpeg tqdm pytest hypothesis setuptools wheel
    echo "wheels in $WHEELS: carry them with the working tree"
    exit 0
fi

OUT=${1:-gpu_check_out}
mkdir -p "$OUT"
VENV=${VENV:-.gpu-venv}
if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
if [ -d "$WHEELS" ] && ls "$WHEELS"/*.whl >/dev/null 2>&1; then
    "$VENV/bin/python" -m pip install --quiet --no-index --find-links "$WHEELS" --no-build-isolation -e ".[test]"
else
    echo "no wheels in $WHEELS: installing from the package index" | tee "$OUT/install.txt"
    "$VENV/bin/python" -m pip install --quiet -e ".[test]"
fi
{
    date -u
    command -v nvidia-smi >/dev/null && nvidia-smi || echo "nvidia-smi: not found"
    "$VENV/bin/heaplets" info
} > "$OUT/machine.txt" 2>&1 || true

status=0
TI_ARCH="$ARCH" MPLBACKEND=Agg "$VENV/bin/python" -m pytest ${PYTEST_ARGS:--q -x} \
    > "$OUT/tests.txt" 2>&1 || status=$?
tail -n 3 "$OUT/tests.txt"
"$VENV/bin/heaplets" bench --arch "$ARCH" --sizes "$SIZES" --no-numba -o "$OUT/bench.json" \
    > "$OUT/bench.txt" 2>&1 || status=$?
cat "$OUT/bench.txt"
echo "results in $OUT (tests exit $status)"
exit $status
