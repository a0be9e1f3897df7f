#!/usr/bin/env bash
# The GPU check: one command for a machine with an NVIDIA GPU, a read-only Python 3.12
# with numpy, matplotlib, imageio, tqdm, rich, colorama, pytest and hypothesis, and no
# network. Taichi (and dill) come as wheels in the working tree (demos/gpu_wheels.sh
# fills wheels/ beforehand; wheels/ is ignored by git, so carry it with the tree).
#
#   demos/gpu_check.sh [OUT_DIR]          # OUT_DIR: default $OUT, else gpu_check_out
#   demos/gpu_check.sh --dry-run [OUT_DIR] # the same steps on the CPU, small (about a minute)
#
# Steps ("parts"), each with its own time limit (seconds, T_<PART>), each appending its
# output to OUT/gpu_check.log and one line to OUT/summary.txt:
#   install    pip install --no-index --no-deps --target SITE wheels/*.whl (no venv);
#              SITE and the repository go on PYTHONPATH for every later part
#   info       nvidia-smi, Python, heaplets info
#   copy       the device's copy bandwidth (demos/gpu_check.py copy): the limit
#   same_seed  one seed on the CPU and on ARCH, the fields after each of 10 taps
#              compared (equal, or within the tolerance stated in demos/gpu_check.py)
#   bench      heaplets bench --sizes SIZES (up to 16384), whole taps at TAP_SIZES, the
#              relaxation schemes side by side at SCHEME_SIZES
#   big        heaplets bench at BIG = 32768 (the relaxation), when it fits the memory
#   demo       assets/scenes/demo.toml on ARCH without its movie (stills, metrics)
#   tests      the test suite on ARCH (TI_ARCH=ARCH overrides every arch the tests ask
#              for); tests that write MP4 movies skip where imageio-ffmpeg is absent
#   summary    site updates/s, share of the copy bandwidth, taps/s, GPU against CPU
# PARTS (default: all of them, in this order) picks some, e.g. PARTS="install bench".
#
# Exit status: 0 when every part passed, else the sum of the failed parts' bits:
# install 1, tests 2, bench 4, big 8, copy 16, same_seed 32, demo 64 (info and summary
# never fail the check; "big" left out for lack of memory is not a failure). The whole
# check stays within TOTAL seconds (480): the tests get what the other parts left
# (at least 90 s). The defaults are for an H100:
#   ARCH=cuda SIZES=256,1024,4096,8192,16384 TAP_SIZES=4096,16384 SCHEME_SIZES=4096
#   BIG=32768 COPY_MIB=1024
#   SAME_SIZE=128 SAME_TAPS=10 WHEELS=wheels SITE=.gpu-check/site PYTHON=python3.12
#   PYTEST_ARGS="-v -ra --durations=15" DEMO_SET="" T_INSTALL=45 T_INFO=15 T_COPY=20
#   T_SAME_SEED=60 T_BENCH=110 T_BIG=70 T_DEMO=30 T_TESTS=(the rest) T_SUMMARY=10
set -u
cd "$(dirname "$0")/.." || exit 1
ROOT=$(pwd)

SELF=$ROOT/demos/gpu_check.sh
if [ "${1:-}" = "--part" ]; then
    INNER=$2          # one part, run by the check itself under its time limit
    shift 2
fi
DRY=${DRY:-0}
if [ "${1:-}" = "--dry-run" ]; then
    DRY=1
    shift
fi
if [ -n "${INNER:-}" ]; then
    OUT_DIR=$GPU_CHECK_OUT
else
    OUT_DIR=${1:-${OUT:-gpu_check_out}}
fi
if [ "$DRY" = 1 ]; then
    : "${ARCH:=cpu}" "${SIZES:=32,64}" "${TAP_SIZES:=32}" "${BIG:=128}" "${COPY_MIB:=16}"
    : "${SAME_SIZE:=32}" "${SAME_TAPS:=10}" "${PROBE:=64}" "${SCHEME_SIZES:=32}"
    : "${DEMO_SET:=--set lattice.size=32 --set run.taps=6 --set record.stills.at=[2,6]}"
    : "${PYTEST_ARGS:=-q -ra tests/test_backend.py tests/test_demos.py::test_fig2_quick tests/test_demos.py::test_fig2_quick_writes_its_movie}"
fi
ARCH=${ARCH:-cuda}
SIZES=${SIZES:-256,1024,4096,8192,16384}
TAP_SIZES=${TAP_SIZES:-4096,16384}
SCHEME_SIZES=${SCHEME_SIZES:-4096}
BIG=${BIG-32768}
COPY_MIB=${COPY_MIB:-1024}
SAME_SIZE=${SAME_SIZE:-128}
SAME_TAPS=${SAME_TAPS:-10}
PROBE=${PROBE:-2048}
WHEELS=${WHEELS:-wheels}
SITE=${SITE:-.gpu-check/site}
PYTEST_ARGS=${PYTEST_ARGS:--v -ra --durations=15}
DEMO_SET=${DEMO_SET:-}
PARTS=${PARTS:-install info copy same_seed bench big demo tests summary}
if [ -z "${PYTHON:-}" ]; then
    PYTHON=python3
    for p in python3.12 python3; do
        if command -v "$p" >/dev/null 2>&1 && "$p" -c 'import sys' >/dev/null 2>&1; then PYTHON=$p; break; fi
    done
fi

if [ -z "${INNER:-}" ]; then
    mkdir -p "$OUT_DIR" "$(dirname "$SITE")" || exit 1
    OUT_DIR=$(cd "$OUT_DIR" && pwd)
    case "$SITE" in /*) ;; *) SITE=$ROOT/$SITE ;; esac
    export PYTHONPATH="$SITE:$ROOT${PYTHONPATH:+:$PYTHONPATH}"
    export MPLBACKEND=Agg
    # Taichi's kernel cache: one for the parts of this check (the tests keep their own)
    export TI_OFFLINE_CACHE_FILE_PATH=${TI_OFFLINE_CACHE_FILE_PATH:-$ROOT/.gpu-check/ticache}
    unset TI_ARCH
    export DRY ARCH SIZES TAP_SIZES SCHEME_SIZES BIG COPY_MIB SAME_SIZE SAME_TAPS PROBE WHEELS SITE PYTEST_ARGS DEMO_SET PYTHON
fi
export GPU_CHECK_OUT=$OUT_DIR
LOG=$OUT_DIR/gpu_check.log
SUMMARY=$OUT_DIR/summary.txt

declare -A BIT=([install]=1 [tests]=2 [bench]=4 [big]=8 [copy]=16 [same_seed]=32 [demo]=64)
status=0
failed=""

say() { echo "$*" | tee -a "$SUMMARY"; }

# part NAME LIMIT FUNCTION: run the function FUNCTION (this script, --part FUNCTION) under
# `timeout LIMIT` (the whole process group: a test's subprocesses too), output to the log
part() {
    local name=$1 limit=$2
    shift 2
    case " $PARTS " in *" $name "*) ;; *) return 0 ;; esac
    {
        echo
        echo "===== $name (limit ${limit}s)"
    } >> "$LOG"
    local t0=$SECONDS rc
    timeout --kill-after=10 "$limit" bash "$SELF" --part "$@" >> "$LOG" 2>&1
    rc=$?
    local dt=$((SECONDS - t0)) verdict
    case $rc in
        0) verdict="ok" ;;
        124|137) verdict="TIMED OUT after ${limit}s" ;;   # 137: killed (after the limit, or for memory)
        3) [ "$name" = big ] && verdict="left out (memory)" || verdict="FAILED (exit 3)" ;;
        *) verdict="FAILED (exit $rc)" ;;
    esac
    echo "===== $name: $verdict in ${dt}s" >> "$LOG"
    say "$(printf '%-10s %-28s %4ss' "$name" "$verdict" "$dt")"
    if [ "$rc" != 0 ] && ! { [ "$name" = big ] && [ "$rc" = 3 ]; }; then
        if [ -n "${BIT[$name]:-}" ]; then
            status=$((status | BIT[$name]))
            failed="$failed $name"
        fi
    fi
    return 0
}

install() {
    if ! ls "$WHEELS"/*.whl >/dev/null 2>&1; then
        echo "no wheels in $WHEELS: run demos/gpu_wheels.sh where PyPI is reachable, and carry $WHEELS"
        return 1
    fi
    ls -l "$WHEELS"/*.whl
    if "$PYTHON" -m pip --version >/dev/null 2>&1; then
        "$PYTHON" -m pip install --quiet --disable-pip-version-check --root-user-action=ignore --no-cache-dir --no-index --no-deps --upgrade \
            --target "$SITE" "$WHEELS"/*.whl || return 1
    else
        echo "$PYTHON has no pip: unpacking the wheels into $SITE"
        "$PYTHON" - "$SITE" "$WHEELS"/*.whl <<'EOF' || return 1
import sys, zipfile
for w in sys.argv[2:]:
    zipfile.ZipFile(w).extractall(sys.argv[1])
EOF
    fi
    "$PYTHON" - <<'EOF'
import importlib, sys
print("python", sys.version.split()[0], sys.executable)
missing = []
for name in ("taichi", "dill", "numpy", "matplotlib", "imageio", "tqdm", "rich", "colorama", "pytest",
             "hypothesis", "PIL", "taichi_heaplets"):
    try:
        m = importlib.import_module(name)
        print(f"{name:16s} {getattr(m, '__version__', '')} {getattr(m, '__file__', '')}")
    except Exception as e:
        missing.append(name)
        print(f"{name:16s} MISSING: {e}")
try:
    import imageio_ffmpeg
    print("imageio_ffmpeg  ", imageio_ffmpeg.__version__, "(MP4 tests will run)")
except ImportError:
    print("imageio_ffmpeg   not installed: the tests that write MP4 movies skip")
sys.exit(1 if missing else 0)
EOF
}

info() {
    date -u
    if command -v nvidia-smi >/dev/null 2>&1; then nvidia-smi; else echo "nvidia-smi: not found"; fi
    "$PYTHON" -m taichi_heaplets info
}

tests() {
    set -f                      # PYTEST_ARGS is split into words, never globbed
    echo "TI_ARCH=$ARCH $PYTHON -m pytest $PYTEST_ARGS"
    unset TI_OFFLINE_CACHE_FILE_PATH      # the tests make a kernel cache of their own (tests/conftest.py)
    # shellcheck disable=SC2086
    TI_ARCH=$ARCH "$PYTHON" -m pytest $PYTEST_ARGS
}

big() {
    [ -n "$BIG" ] || { echo "BIG is empty: left out"; return 3; }
    "$PYTHON" demos/gpu_check.py fits --arch "$ARCH" --size "$BIG" --probe "$PROBE" || return $?
    # the relaxation alone at BIG (a whole tap there is left to the long runs)
    "$PYTHON" -m taichi_heaplets bench --arch "$ARCH" --sizes "$BIG" --tap-sizes "$(echo "$SIZES" | cut -d, -f1)" \
        --schemes explicit --no-numba --no-batch -o "$OUT_DIR/bench_$BIG.json"
}

demo() {
    set -f                      # DEMO_SET is split into words, never globbed
    # shellcheck disable=SC2086
    "$PYTHON" -m taichi_heaplets run assets/scenes/demo.toml -o "$OUT_DIR/demo" --arch "$ARCH" --force -q \
        --set 'record.movie=[]' $DEMO_SET || return 1
    "$PYTHON" - "$OUT_DIR/demo" <<'EOF'
import json, sys
from pathlib import Path
run = Path(sys.argv[1])
status = json.loads((run / "run.json").read_text())
print("demo:", status.get("status"), "k =", status.get("k"), "backend", status.get("backend"))
print("files:", sorted(p.name for p in run.iterdir()))
assert status.get("status") == "completed", status
assert not list(run.glob("*.mp4")) and not list(run.glob("*.gif")), "the movie was not dropped"
EOF
}

copy() {
    "$PYTHON" demos/gpu_check.py copy --arch "$ARCH" --mib "$COPY_MIB" --json "$OUT_DIR/copy.json"
}

same_seed() {
    "$PYTHON" demos/gpu_check.py same-seed --arch "$ARCH" --size "$SAME_SIZE" --taps "$SAME_TAPS" \
        --json "$OUT_DIR/same_seed.json"
}

bench() {
    "$PYTHON" -m taichi_heaplets bench --arch "$ARCH" --sizes "$SIZES" --tap-sizes "$TAP_SIZES" \
        --scheme-sizes "$SCHEME_SIZES" --no-numba -o "$OUT_DIR/bench.json"
}

summarize() {
    [ -f "$OUT_DIR/bench.json" ] || { echo "no bench.json"; return 1; }
    "$PYTHON" demos/gpu_check.py summary --bench "$OUT_DIR/bench.json" --copy "$OUT_DIR/copy.json" \
        --big "$OUT_DIR/bench_$BIG.json" --json "$OUT_DIR/summary.json" > "$OUT_DIR/figures.txt" || return 1
    cat "$OUT_DIR/figures.txt"
}

if [ -n "${INNER:-}" ]; then
    "$INNER"
    exit $?
fi
: > "$LOG"
: > "$SUMMARY"
say "gpu_check: arch $ARCH, python $PYTHON, parts: $PARTS$([ "$DRY" = 1 ] && echo ' (dry run)')"
say "output: $OUT_DIR"
part install "${T_INSTALL:-45}" install
part info "${T_INFO:-15}" info
part copy "${T_COPY:-20}" copy
part same_seed "${T_SAME_SEED:-60}" same_seed
part bench "${T_BENCH:-110}" bench
part big "${T_BIG:-70}" big
part demo "${T_DEMO:-30}" demo
# the tests get what is left of TOTAL (at least 90 s)
left=$(( ${TOTAL:-480} - SECONDS - ${T_SUMMARY:-10} ))
part tests "${T_TESTS:-$(( left > 90 ? left : 90 ))}" tests
# the figures worth reading at once (each part's verdict is above)
grep -E "^(copy bandwidth on|f32: |f64: |N = [0-9]+: needs)" "$LOG" | sed 's/^/  /' | tee -a "$SUMMARY"
case " $PARTS " in *" tests "*) grep -E "[0-9]+ (passed|failed)" "$LOG" | tail -n 1 | sed 's/^/  tests: /' | tee -a "$SUMMARY" ;; esac
rm -f "$OUT_DIR/figures.txt"
part summary "${T_SUMMARY:-10}" summarize
[ -f "$OUT_DIR/figures.txt" ] && tee -a "$SUMMARY" < "$OUT_DIR/figures.txt"
if [ "$status" = 0 ]; then
    say "gpu_check: every part passed (exit 0); log $LOG"
else
    say "gpu_check: failed:$failed (exit $status); log $LOG"
fi
exit "$status"
