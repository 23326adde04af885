#!/usr/bin/env bash
# One-shot, idempotent set-up of a fresh Debian 12 machine for calidea_mi:
#   1. Debian's libllvm19 (Dr.Jit's LLVM backend aborts with the default libLLVM-15),
#   2. a virtual environment in $VENV (default .venv) with calidea_mi and its test extras,
#      installed as a normal (non-editable) package.
# Re-running it only reinstalls calidea_mi when a source file changed.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
EXTRAS=${EXTRAS:-test}

have_llvm() {
    # Dr.Jit needs LLVM >= 17 here (15 and 16 abort on 'fminimum', 14 is refused).
    if [ -n "${DRJIT_LIBLLVM_PATH:-}" ]; then return 0; fi
    for v in 22 21 20 19 18 17; do
        if ldconfig -p 2>/dev/null | grep -q "libLLVM[.-]${v}\b\|libLLVM\.so\.${v}\b\|libLLVM-${v}\.so"; then return 0; fi
    done
    return 1
}

if ! have_llvm; then
    echo "[setup] installing Debian's libllvm19 (needed by Dr.Jit's LLVM backend)"
    if [ "$(id -u)" -eq 0 ]; then SUDO=""; elif command -v sudo >/dev/null; then SUDO="sudo"; else
        echo "[setup] error: libllvm19 is missing and this user cannot install it; run: sudo apt-get install -y libllvm19" >&2
        exit 1
    fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19 >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating virtual environment $VENV"
    "$PYTHON" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
fi

stamp="$VENV/.calidea_mi-installed-$EXTRAS"
newest=$(find pyproject.toml calidea_mi plugins -type f \( -name '*.py' -o -name '*.toml' -o -name '*.csv' -o -name '*.json' -o -name '*.xml' \) -newer "$stamp" 2>/dev/null | head -n 1 || true)
if [ ! -f "$stamp" ] || [ -n "$newest" ]; then
    echo "[setup] installing calidea_mi[$EXTRAS] into $VENV"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check ".[$EXTRAS]"
    rm -rf build calidea_mi.egg-info
    touch "$stamp"
fi
"$VENV/bin/python" -c "import calidea_mi; calidea_mi.check_llvm(strict=True)"
