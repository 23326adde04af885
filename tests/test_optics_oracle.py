"""Rung 2: random stacks against the `tmm` package (test-only oracle) and NumPy against Dr.Jit."""
import numpy as np
import pytest
import tmm
from hypothesis import given, settings, strategies as st

from calidea_mi.optics import Layer, Stack
from conftest import mitsuba_variant

index = st.tuples(st.floats(1.0, 3.0), st.one_of(st.just(0.0), st.floats(0.0, 0.5)))
layer = st.tuples(index, st.floats(0.0, 500.0))


@settings(max_examples=60, deadline=None)
@given(layers=st.lists(layer, min_size=0, max_size=12),
       n0=st.floats(1.0, 1.7), n_sub=index,
       wavelength=st.floats(300.0, 1000.0), angle=st.floats(0.0, 85.0),
       pol=st.sampled_from(["s", "p"]))
def test_random_stacks_match_tmm(layers, n0, n_sub, wavelength, angle, pol):
    stack = Stack([Layer(n, d) for n, d in layers], n0, n_sub)
    n_list = [n0] + [complex(*n) for n, _ in layers] + [complex(*n_sub)]
    d_list = [np.inf] + [d for _, d in layers] + [np.inf]
    ref = tmm.coh_tmm(pol, n_list, d_list, np.deg2rad(angle), wavelength)
    resp = stack.amplitudes(wavelength, angle)
    assert abs(getattr(resp, "r_" + pol) - ref["r"]) <= 1e-9
    assert abs(getattr(resp, "t_" + pol) - ref["t"]) <= 1e-9
    assert abs(getattr(resp, "R_" + pol) - ref["R"]) <= 1e-9
    assert abs(getattr(resp, "T_" + pol) - ref["T"]) <= 1e-9


def _random_stacks(rng, count):
    for _ in range(count):
        layers = [Layer((rng.uniform(1, 2.6), rng.choice([0.0, rng.uniform(0, 0.4)])), rng.uniform(0, 300))
                  for _ in range(rng.integers(0, 25))]
        yield Stack(layers, rng.uniform(1.0, 1.6), (rng.uniform(1.0, 2.5), rng.choice([0.0, 0.2])))


WL = np.linspace(380, 780, 41)[:, None]
ANG = np.linspace(0, 90, 31)


def test_drjit_double_equals_numpy(rng):
    for stack in _random_stacks(rng, 6):
        a = stack.amplitudes(WL, ANG)
        b = stack.amplitudes(WL, ANG, backend="drjit", precision="double")
        for f in ("r_s", "r_p", "t_s", "t_p", "R_s", "R_p", "T_s", "T_p"):
            np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=1e-12, err_msg=f)


def test_drjit_single_error_is_bounded(rng):
    """float32 Dr.Jit against float64 NumPy: |dR| <= 1e-5 on random and the paper's stack
    (measured about 1e-6 here), and amplitudes to 1e-5."""
    worst = 0.0
    for stack in [Stack.paper()] + list(_random_stacks(rng, 5)):
        a = stack.amplitudes(WL, ANG)
        b = stack.amplitudes(WL, ANG, backend="drjit", precision="single")
        for f in ("R_s", "R_p", "T_s", "T_p", "r_s", "r_p", "t_s", "t_p"):
            err = np.max(np.abs(getattr(b, f) - getattr(a, f)))
            worst = max(worst, err)
            assert err <= 1e-5, (f, err)
        np.testing.assert_allclose(stack.reflectance(WL, ANG, backend="drjit", precision="single"),
                                   a.R(), atol=1e-5)
    assert worst > 0  # it really ran in float32


def test_drjit_paths_agree_on_every_output_selection():
    stack = Stack.paper()
    for method in ("reflectance", "transmittance", "absorptance"):
        for pol in ("s", "p", "unpolarized"):
            a = getattr(stack, method)(WL, ANG, pol)
            b = getattr(stack, method)(WL, ANG, pol, backend="drjit", precision="double")
            np.testing.assert_allclose(b, a, atol=1e-12)


def test_drjit_is_differentiable_in_thickness_and_index():
    """Forward-mode derivatives of R through the Dr.Jit kernel equal central differences of
    the NumPy float64 solver."""
    import drjit as dr
    from drjit.llvm.ad import Float64
    from calidea_mi.optics.cmath import DrComplex
    from calidea_mi.optics.drjit_backend import stack_response

    stack = Stack.paper()
    wl = np.linspace(450, 650, 11)
    cos0 = np.cos(np.deg2rad(20.0))
    d3 = Float64(90.0)
    n5 = Float64(1.40)
    dr.enable_grad(d3, n5)
    thick = [l.thickness_nm for l in stack.layers]
    thick[3] = d3
    for param, step, rebuild in ((d3, 1e-4, lambda h: _with(stack, 3, thickness=90.0 + h)),
                                 (n5, 1e-7, lambda h: _with(stack, 5, index=1.40 + h))):
        resp = stack_response(stack, Float64(wl), Float64(np.full(wl.shape, cos0)), thickness_nm=thick,
                              nk={5: DrComplex(n5, 0.0)}, double=True)
        R = 0.5 * (resp.R_s + resp.R_p)
        dr.forward(param)
        grad = np.asarray(dr.grad(R))
        fd = (rebuild(step).reflectance(wl, 20.0) - rebuild(-step).reflectance(wl, 20.0)) / (2 * step)
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7)
        assert np.max(np.abs(grad)) > 1e-4  # a real sensitivity, not zeros


def _with(stack, i, thickness=None, index=None):
    layers = list(stack.layers)
    old = layers[i]
    layers[i] = Layer(index if index is not None else old.material, thickness if thickness is not None else old.thickness_nm)
    return Stack(layers, stack.incident, stack.substrate)


def test_drjit_runs_on_mitsuba_spectrum_lanes():
    """In a plugin the wavelengths of a path come as a 4-lane Spectrum: each lane must equal a
    separate evaluation."""
    from calidea_mi.optics.drjit_backend import stack_response
    with mitsuba_variant("llvm_ad_spectral") as mi:
        stack = Stack.paper()
        wl = mi.Spectrum([400.0, 450.0], [500.0, 550.0], [600.0, 650.0], [700.0, 750.0])
        cos0 = mi.Float([1.0, 0.5])
        resp = stack_response(stack, wl, cos0)
        R = 0.5 * (resp.R_s + resp.R_p)
        for lane in range(4):
            ref = stack.reflectance(np.asarray(wl[lane]), np.degrees(np.arccos([1.0, 0.5])))
            np.testing.assert_allclose(np.asarray(R[lane]), ref, atol=2e-6)
