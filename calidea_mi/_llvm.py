"""Check that Dr.Jit's LLVM backend found a libLLVM that can compile Mitsuba 3.9 kernels.

Mitsuba 3.9 / Dr.Jit 1.5 emit the ``fminimum`` intrinsic: libLLVM 15 and 16 abort the whole
process at the first render ("LLVM ERROR: Cannot select ... fminimum"), 14 is refused at import.
Debian 12 ships 15 by default; ``apt-get install -y libllvm19`` fixes it (Dr.Jit then picks the
newest one by itself, ``DRJIT_LIBLLVM_PATH`` overrides).
"""
from __future__ import annotations

import warnings

MIN_LLVM_MAJOR = 17
FIX = "fix: apt-get install -y libllvm19 (or point DRJIT_LIBLLVM_PATH at libLLVM >= 17)"


def llvm_problem() -> str | None:
    """One line describing why the LLVM backend cannot be used, or ``None`` if it can."""
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.LLVM):
        return f"calidea_mi: Dr.Jit found no usable libLLVM; {FIX}"
    version = dr.detail.llvm_version()
    if version[0] < MIN_LLVM_MAJOR:
        return (f"calidea_mi: Dr.Jit loaded libLLVM {'.'.join(map(str, version))}, which aborts "
                f"Mitsuba's first render (needs >= {MIN_LLVM_MAJOR}); {FIX}")
    return None


def check_llvm(strict: bool = False) -> bool:
    """Warn (or raise ``RuntimeError`` if ``strict``) when the LLVM backend is unusable."""
    problem = llvm_problem()
    if problem is None:
        return True
    if strict:
        raise RuntimeError(problem)
    warnings.warn(problem, RuntimeWarning, stacklevel=2)
    return False
