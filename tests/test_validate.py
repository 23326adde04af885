"""Bad values given to the Python API are refused with one line naming the parameter and the
value, before anything large is allocated."""
from __future__ import annotations

import re
import tracemalloc

import pytest

from calidea_mi.spectral import MAX_BINS, SpectralBins


def _peak_bytes(call) -> int:
    """Peak memory Python allocated while ``call()`` ran (it is expected to raise)."""
    tracemalloc.start()
    try:
        with pytest.raises(ValueError) as info:
            call()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    call.error = str(info.value)
    return peak


def test_too_many_bins_are_refused_before_their_edges_exist():
    call = lambda: SpectralBins.uniform(380.0, 780.0, 1e-6)  # noqa: E731: 4e8 bins, 13 GB as a tuple
    assert _peak_bytes(call) < 2 ** 20
    assert call.error == ("width_nm 1e-06 gives 4e+08 bins over 380-780 nm; at most 100000 "
                          "(width_nm >= 0.004)")
    assert len(SpectralBins.uniform(380.0, 780.0, 400.0 / MAX_BINS)) == MAX_BINS  # the limit itself
    for bad, name in (("nan", "start_nm"), (float("inf"), "start_nm")):
        with pytest.raises(ValueError, match=f"{name} must be a finite number, got"):
            SpectralBins.uniform(bad, 780.0, 5.0)


def test_validators_name_the_parameter_and_the_value():
    from calidea_mi.validate import MAX_RAYS, ray_count, whole_number

    assert ray_count("rays", "1e6") == 10 ** 6 and ray_count("rays", MAX_RAYS) == MAX_RAYS
    with pytest.raises(ValueError, match=r"^rays 1e\+20 is too many for one run: at most 2\*\*36"):
        ray_count("rays", 1e20)
    with pytest.raises(ValueError, match=r"^rays must be >= 2, got 1$"):
        ray_count("rays", 1, 2)
    for bad in (float("nan"), float("inf"), "many", True, 2.5):
        with pytest.raises(ValueError, match=r"^rays must be a whole number"):
            whole_number("rays", bad)


@pytest.mark.parametrize("call", ["measure", "brdf"])
def test_the_api_refuses_1e20_rays_at_once(call, monkeypatch):
    """cm.measure(rays=1e20) and cm.brdf(rays=1e20) started tracing (millennia of work)."""
    import calidea_mi as cm
    from calidea_mi.spectrometer.forward import ForwardEngine

    def traced(*args, **kwargs):
        raise AssertionError("the rays were being traced")

    monkeypatch.setattr(ForwardEngine, "_batch_groups", traced)  # the first step of a trace
    with pytest.raises(ValueError, match=r"rays 1e\+20 is too many for one run"):
        if call == "measure":
            cm.measure(15.0, rays=1e20, batches=2, preset="paper")
        else:
            cm.brdf(15.0, rays=1e20, batches=2, preset="paper", theta_step_deg=15, phi_step_deg=45,
                    bin_width_nm=50)


def test_a_huge_patch_is_refused_before_its_cells_are_allocated():
    """measure(cells=(100000, 100000)) was a MemoryError ("Unable to allocate 149. GiB")."""
    import calidea_mi as cm
    from calidea_mi.geometry import DimpleLattice

    call = lambda: cm.measure(15.0, rays=4096, batches=2, preset="paper", cells=(100000, 100000))  # noqa: E731
    assert _peak_bytes(call) < 2 ** 24
    assert "cells (100000, 100000) is 1e+10 cells; at most 1e+06" in call.error
    assert DimpleLattice.paper().replace(cells=(1000, 1000)).n_cells == 10 ** 6  # the limit itself


def test_too_many_outgoing_bins_are_a_value_error_not_a_drjit_failure():
    """cm.brdf(theta_step_deg=1e-9) failed inside Dr.Jit ("drjit.minimum(<drjit.llvm.ad.Int>):
    Could not initialize element with a value of type 'int'")."""
    from calidea_mi.multiscale.goniometer import MAX_OUTGOING_BINS, HemisphereBins

    with pytest.raises(ValueError, match=r"^theta_step_deg 1e-09 and phi_step_deg 2 give 1.62e\+13 outgoing "
                                         r"bins; at most 1048576"):
        HemisphereBins(1e-9, 2.0)
    assert len(HemisphereBins(90.0 / 1024, 360.0 / 1024)) == MAX_OUTGOING_BINS  # the limit itself


def test_boolean_takes_bools_only():
    import numpy as np
    from calidea_mi.validate import boolean

    assert boolean("flat", True) is True and boolean("flat", np.bool_(False)) is False
    for bad in ("yes", "no", "False", 1, 0, None, 1.0, [True]):
        with pytest.raises(TypeError, match=rf"^flat must be True or False, got {re.escape(repr(bad))}$"):
            boolean("flat", bad)


@pytest.mark.parametrize("name,kwargs", [
    ("flat", {}), ("progress", {}),                                       # measure's own
    ("transmission", {"flat": True}), ("flat_control", {"flat": True}),    # the forward engine's
    ("stratify", {"flat": True}), ("split_nodes", {"flat": True}),
    ("components", {"flat": True, "engine": "reciprocal"}),                # the reciprocal engine's
])
def test_measure_refuses_non_bool_flags_before_any_work(name, kwargs, monkeypatch, jit):
    """measure(flat="no") measured the flat stack ("no" is truthy): every boolean keyword of
    measure and of the engine options it passes on is refused in one line naming it and the
    value, before a ray is traced or a scene rendered."""
    import mitsuba as mi
    import calidea_mi as cm
    from calidea_mi.spectrometer.forward import ForwardEngine

    def work(*args, **kw):
        raise AssertionError("the measurement started")

    monkeypatch.setattr(ForwardEngine, "_build_table", work)
    monkeypatch.setattr(mi, "render", work)
    mesh = {} if kwargs.get("flat") else {"preset": "paper"}        # (a flat sample has no mesh)
    for bad in ("no", 1):
        with pytest.raises(TypeError) as info:
            cm.measure(15.0, rays=4096, batches=2, **mesh, **{**kwargs, name: bad})
        assert str(info.value) == f"{name} must be True or False, got {bad!r}"
