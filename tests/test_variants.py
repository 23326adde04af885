"""The variant guard: every public call gives the caller's Mitsuba variant back."""
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import calidea_mi as cm
from calidea_mi.variants import require_jit_variant, use_variant
from conftest import ROOT


def test_use_variant_restores_after_success_and_error():
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    with use_variant("llvm_ad_spectral") as m:
        assert m.variant() == "llvm_ad_spectral"
        assert m.Float.__module__.startswith("drjit.llvm")
    assert mi.variant() == "scalar_rgb"
    with pytest.raises(ZeroDivisionError):
        with use_variant("scalar_spectral"):
            1 / 0
    assert mi.variant() == "scalar_rgb"
    with pytest.raises(ValueError, match="variant must be one of Mitsuba's variants.*got 'llvm_ad_rbg'"):
        with use_variant("llvm_ad_rbg"):
            pass
    assert mi.variant() == "scalar_rgb"


def test_require_jit_variant_keeps_a_jit_caller_and_switches_nothing():
    import mitsuba as mi
    mi.set_variant("scalar_spectral")
    assert require_jit_variant() == "llvm_ad_rgb"
    assert mi.variant() == "scalar_spectral"
    mi.set_variant("llvm_ad_mono")
    assert require_jit_variant() == "llvm_ad_mono"


@pytest.mark.parametrize("engine", ["forward", "reciprocal"])
def test_measure_restores_the_callers_variant(engine):
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    res = cm.measure(15.0, engine=engine, rays=4096, preset="paper", batches=2, bin_width_nm=20.0)
    assert mi.variant() == "scalar_rgb"
    assert np.all(np.isfinite(res.values)) and res.values.max() > 0.01


def test_render_and_flat_spectrum_restore_the_callers_variant():
    import mitsuba as mi
    from calidea_mi.render import render_scene
    mi.set_variant("scalar_rgb")
    res = render_scene("flat_multilayer", spp=4, progress=False)
    assert mi.variant() == "scalar_rgb" and np.all(np.isfinite(res.rgb))
    mi.set_variant("scalar_spectral")
    wl, R = cm.flat_spectrum(cm.Stack.paper(), 15.0, spp=256, bin_width_nm=40.0)
    assert mi.variant() == "scalar_spectral" and R.max() > 0.2


def test_calls_from_no_variant_work_and_leave_the_used_one():
    """Mitsuba 3.9's own variant_context raises TypeError on exit when no variant was set;
    the guard does not (Mitsuba cannot unset, so the call's variant stays)."""
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {ROOT!r})
        import mitsuba as mi
        import calidea_mi as cm
        assert mi.variant() is None
        wl, R = cm.flat_spectrum(cm.Stack.paper(), 15.0, spp=64, bin_width_nm=40.0)
        assert mi.variant() == "llvm_ad_spectral", mi.variant()
        print("ok", R.max() > 0.2)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok True")


def test_one_owner_picks_the_variant_that_models_the_polarization():
    """'stokes' runs polarized, 'average' unpolarized; an explicit variant that contradicts the
    polarization, a bad polarization or a non-spectral variant is one line naming them (before,
    measure(engine="reciprocal", polarization="linear") silently ran the s/p average)."""
    from calidea_mi.variants import spectral_variant
    assert spectral_variant() == "llvm_ad_spectral_polarized"
    assert spectral_variant("average") == "llvm_ad_spectral"
    assert spectral_variant("stokes", "cuda_ad_spectral_polarized") == "cuda_ad_spectral_polarized"
    with pytest.raises(ValueError, match=r"variant 'llvm_ad_spectral' does not model polarization='stokes': use "
                                         r"variant='llvm_ad_spectral_polarized', or polarization='average'"):
        spectral_variant("stokes", "llvm_ad_spectral")
    with pytest.raises(ValueError, match="use variant='llvm_ad_spectral', or polarization='stokes'"):
        spectral_variant("average", "llvm_ad_spectral_polarized")
    with pytest.raises(ValueError, match="spectral Mitsuba variant"):
        spectral_variant("stokes", "llvm_ad_rgb_polarized")
    for engine in ("forward", "reciprocal"):
        with pytest.raises(ValueError, match="polarization must be one of 'stokes', 'average', got 'linear'"):
            cm.measure(15.0, engine=engine, polarization="linear", flat=True, rays=64, batches=2)


def test_a_cuda_variant_without_cuda_is_one_line():
    """Without an NVIDIA GPU a cuda_* variant is refused before Mitsuba is touched, naming the
    llvm_ sibling (it was an 'internal error: ImportError: jit_init_thread_state()')."""
    import drjit as dr
    from calidea_mi.variants import check_variant
    if dr.has_backend(dr.JitBackend.CUDA):
        assert check_variant("cuda_ad_rgb") == "cuda_ad_rgb"
        return
    with pytest.raises(RuntimeError, match="'cuda_ad_spectral' needs an NVIDIA GPU with CUDA.*'llvm_ad_spectral'"):
        check_variant("cuda_ad_spectral")
