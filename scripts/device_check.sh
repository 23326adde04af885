#!/usr/bin/env bash
# make device-check: on a machine with an NVIDIA GPU, run the engine and plugin tests in
# Mitsuba's cuda_ad_* variants and both benchmarks in quick mode, logging everything to
# $LOG (default out/device-check/device-check-<UTC time>.log).
#
#   - no CUDA here (no driver, or Dr.Jit finds no CUDA device): one line, exit 0 (CI-safe);
#   - otherwise: scripts/setup.sh (the venv; libllvm19 for the table builds, which run on the
#     CPU), then the tests with CALIDEA_VARIANTS=cuda (tests/conftest.py maps every llvm_*
#     variant of the tests to its cuda_* sibling), then
#     benchmarks/bench_spectrometer.py --quick --variant cuda_ad_rgb and
#     benchmarks/bench_plugin.py --quick --variant cuda_ad_spectral --variant cuda_ad_spectral_polarized.
#     Exit status: 0 if every step passed, else 1 (the log names the failed steps).
set -uo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY="$VENV/bin/python"
TESTS=${DEVICE_TESTS:-"tests/test_plugins.py tests/test_spectrometer.py tests/test_forward_right_or_refused.py tests/test_render.py"}

# 1. a cheap look for the driver before anything is installed
if ! { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; } \
   && ! ldconfig -p 2>/dev/null | grep -q 'libcuda\.so'; then
    echo "device-check: no CUDA driver on this machine (no nvidia-smi, no libcuda.so): skipped"
    exit 0
fi

# 2. the environment, then Dr.Jit's own answer
VENV="$VENV" scripts/setup.sh || { echo "device-check: scripts/setup.sh failed" >&2; exit 1; }
if ! "$PY" -c "import drjit as dr, sys; sys.exit(0 if dr.has_backend(dr.JitBackend.CUDA) else 1)" 2>/dev/null; then
    echo "device-check: Dr.Jit finds no usable CUDA device here: skipped"
    exit 0
fi

mkdir -p out/device-check
LOG=${LOG:-out/device-check/device-check-$(date -u +%Y%m%dT%H%M%SZ).log}
failed=()
step() {   # step NAME COMMAND...: run, log, remember failures
    local name=$1; shift
    echo "== $name: $*" | tee -a "$LOG"
    local t0=$SECONDS
    "$@" >>"$LOG" 2>&1
    local rc=$?
    echo "== $name: exit $rc after $((SECONDS - t0)) s" | tee -a "$LOG"
    [ $rc -eq 0 ] || failed+=("$name")
}

{
    echo "# device-check $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(hostname)"
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null || true
    "$PY" -c "import drjit, mitsuba; print('drjit', drjit.__version__, 'mitsuba', mitsuba.__version__)"
} >>"$LOG" 2>&1
# shellcheck disable=SC2086
step tests env CALIDEA_VARIANTS=cuda "$PY" -m pytest -q -p no:cacheprovider $TESTS
step bench_spectrometer "$PY" benchmarks/bench_spectrometer.py --quick --variant cuda_ad_rgb
step bench_plugin "$PY" benchmarks/bench_plugin.py --quick --variant cuda_ad_spectral \
    --variant cuda_ad_spectral_polarized

if [ ${#failed[@]} -eq 0 ]; then
    echo "device-check: all steps passed (log: $LOG)"
    exit 0
fi
echo "device-check: FAILED: ${failed[*]} (log: $LOG)"
exit 1
