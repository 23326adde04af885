import os
import sys

import numpy as np
import pytest

# Tests run against the source tree (the installed copy is checked by test_packaging.py).
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


import contextlib


#: CALIDEA_VARIANTS=cuda runs the tests' JIT variants as their cuda_* siblings (make device-check).
JIT_BACKEND = os.environ.get("CALIDEA_VARIANTS", "llvm").strip().lower() or "llvm"
if JIT_BACKEND not in ("llvm", "cuda"):
    raise RuntimeError(f"CALIDEA_VARIANTS must be 'llvm' or 'cuda', got {JIT_BACKEND!r}")


def jit_variant(name: str) -> str:
    """``name`` with its llvm_ prefix replaced by the backend of CALIDEA_VARIANTS."""
    return JIT_BACKEND + name[4:] if name.startswith("llvm_") else name


@contextlib.contextmanager
def mitsuba_variant(name):
    """Like mi.variant_context, but also when no variant was set before (Mitsuba 3.9's
    variant_context fails to restore None); llvm_* names follow CALIDEA_VARIANTS."""
    import mitsuba as mi
    old = mi.variant()
    mi.set_variant(jit_variant(name))
    try:
        yield mi
    finally:
        if old is not None:
            mi.set_variant(old)


@pytest.fixture(scope="module")
def jit():
    """A JIT variant for tests that trace rays (the caller's if it is one of the backend of
    CALIDEA_VARIANTS, else llvm_ad_rgb / cuda_ad_rgb)."""
    import mitsuba as mi
    if mi.variant() is None or not mi.variant().startswith(JIT_BACKEND + "_"):
        mi.set_variant(jit_variant("llvm_ad_rgb"))
    return mi
