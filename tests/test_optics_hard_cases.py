"""Rung 3: the cases where common solvers fail, against a 60-digit characteristic-matrix oracle.

For the record (measured here, tmm 0.2.0): tmm returns NaN for the 100-um air gap at 60 deg,
R = 1 with T = 1.77 at the exact critical angle inside the gap, and T = 3.4e-31 instead of
9e-57 for the 5-um absorber (it clamps opaque layers).
"""
import math

import mpmath as mp
import numpy as np
import pytest

from calidea_mi.optics import Layer, Stack
from calidea_mi.optics.solver import numpy_response
from reference_tmm import reference

SILVER_LIKE = (0.05, 3.0)
CRIT_DEG = math.degrees(math.asin(1 / 1.56))

CASES = {
    "thirty 1-um silver-like layers": (Stack([Layer(SILVER_LIKE if i % 2 == 0 else 1.5, 1000) for i in range(30)],
                                             1.0, 1.5), 500.0, 30.0),
    "100-um air gap at 60 deg": (Stack([Layer(1.0, 1e5)], 1.56, 1.56), 500.0, 60.0),
    "critical angle inside the gap": (Stack([Layer(1.0, 100)], 1.56, 1.56), 500.0, CRIT_DEG),
    "5-um absorber 2+1i": (Stack([Layer((2, 1), 5000)], 1.0, 1.5), 500.0, 30.0),
    "500-um absorber 2+1i": (Stack([Layer((2, 1), 5e5)], 1.0, 1.5), 500.0, 30.0),
    "frustrated TIR, 200-nm gap": (Stack([Layer(1.0, 200)], 1.56, 1.56), 500.0, 60.0),
    "paper stack at 89.99 deg": (Stack.paper(), 500.0, 89.99),
    "1000 layers": (Stack.paper(n_layers=1000), 550.0, 20.0),
    "zero-thickness layers": (Stack([Layer(2.0, 0), Layer(1.56, 90), Layer((3, 1), 0)], 1.0, 1.56), 500.0, 40.0),
    "100-um coherent layer": (Stack([Layer(1.56, 1e5)], 1.0, 1.0), 500.3, 10.0),
    "absorbing substrate": (Stack.paper(substrate=(1.2, 2.5)), 480.0, 50.0),
}


def _oracle(stack, wl, ang, pol):
    n0 = stack.incident.n
    q0 = mp.mpf(n0) * mp.cos(mp.radians(mp.mpf(ang)))
    layers = [(complex(l.material.n, l.material.k), l.thickness_nm) for l in stack.layers]
    return reference(wl, n0, q0, layers, complex(stack.substrate.n, stack.substrate.k), pol)


@pytest.mark.parametrize("name", list(CASES))
def test_hard_case_against_high_precision(name):
    stack, wl, ang = CASES[name]
    resp = stack.amplitudes(wl, ang)
    single = stack.amplitudes(wl, ang, backend="drjit", precision="single")
    for pol in ("s", "p"):
        r, t, R, T = _oracle(stack, wl, ang, pol)
        got = {f: getattr(resp, f"{f}_{pol}") for f in ("r", "t", "R", "T")}
        assert all(np.isfinite(v) for v in got.values()), got
        assert abs(got["r"] - r) < 1e-12 and abs(got["R"] - R) < 1e-12
        assert abs(got["T"] - T) < 1e-12 and abs(got["t"] - t) < 1e-12
        assert 1 - R - T >= -1e-12
        # float32 Dr.Jit: finite, within 3e-5; for 1000 layers rounding accumulates over the
        # product of layer factors (measured |dT| = 1.0e-4, |dR| = 2.2e-5): 3e-4 there
        tol = 3e-5 if len(stack) < 100 else 3e-4
        assert np.isfinite(getattr(single, f"R_{pol}")) and np.isfinite(getattr(single, f"T_{pol}"))
        assert abs(getattr(single, f"R_{pol}") - R) < tol
        assert abs(getattr(single, f"T_{pol}") - T) < tol


def test_exact_zero_normal_wavevector_inside_a_layer():
    """q = 0 exactly inside a layer (the 0/0 of the classic 1/q form) is a regular point: the
    result equals the oracle's q -> 0 limit, and is continuous with nearby angles."""
    n0, cos0 = 2.0, math.sqrt(0.75)
    q0sq = (n0 * cos0) ** 2
    eps_layer = n0 * n0 - q0sq            # exact (Sterbenz), so eps - eps0 + q0^2 == 0 exactly
    assert (eps_layer - n0 * n0) + q0sq == 0.0
    wl, d, n_sub = 600.0, 150.0, 1.7
    resp = numpy_response(np.array(2 * np.pi / wl), n0, np.array(cos0), [eps_layer], [d], n_sub ** 2)
    for pol in ("s", "p"):
        r, t, R, T = reference(wl, n0, mp.mpf(n0) * mp.sqrt(mp.mpf("0.75")), [(("eps", eps_layer), d)],
                               n_sub, pol)
        assert abs(getattr(resp, "r_" + pol) - r) < 1e-12
        assert abs(getattr(resp, "T_" + pol) - T) < 1e-12
    # the Dr.Jit kernel is regular there too, in float32 and float64
    import drjit as dr
    from drjit.llvm import Float, Float64
    from calidea_mi.optics.cmath import DrComplex, DrJitOps
    from calidea_mi.optics.solver import solve
    for F, double in ((Float64, True), (Float, False)):
        q0f = F(cos0) * n0
        eps_f = DrComplex(n0 * n0 - q0f * q0f, 0.0)
        out = solve(DrJitOps(double), F(2 * np.pi / wl), n0, F(cos0), [eps_f], [d],
                    DrComplex(n_sub ** 2, 0.0))
        assert np.all(np.isfinite(np.asarray(out.R_s))) and np.all(np.isfinite(np.asarray(out.T_p)))
        assert abs(float(out.R_s[0]) - resp.R_s) < (1e-12 if double else 1e-5)


def test_grazing_incidence_limits():
    """At 90 deg every real interface reflects everything; an invisible stack transmits."""
    for stack in (Stack.paper(), Stack([], 1.0, 1.5), Stack([Layer((2, 1), 50)], 1.2, 1.2)):
        for backend, precision in (("numpy", "double"), ("drjit", "single"), ("drjit", "double")):
            a = stack.amplitudes(np.array([400.0, 550.0, 700.0]), 90.0, backend, precision)
            np.testing.assert_allclose(a.R_s, 1.0, atol=1e-6)
            np.testing.assert_allclose(a.R_p, 1.0, atol=1e-6)
            np.testing.assert_allclose(a.T_s, 0.0, atol=1e-6)
    invisible = Stack([Layer(1.9, 0.0)], 1.3, 1.3)
    a = invisible.amplitudes(500.0, 90.0)
    assert a.R_s == 0 and a.T_s == 1 and a.T_p == 1
    # continuity towards 90 deg
    ang = np.array([89.0, 89.9, 89.99, 89.999, 90.0])
    R = Stack.paper().reflectance(550.0, ang)
    assert np.all(np.diff(R) > 0) and R[-1] == 1.0


def test_no_nan_or_inf_over_a_wide_sweep(rng):
    """Random extreme stacks (thick, absorbing, metallic, zero-thickness, huge contrast) over
    all angles and a wide spectrum: every output finite, R and T in [0, 1]."""
    wl = np.geomspace(200, 20000, 25)[:, None]
    ang = np.concatenate([np.linspace(0, 90, 19), [89.99, 89.9999]])
    for _ in range(15):
        layers = [Layer((rng.choice([0.05, 1.0, 1.5, 4.0, 0.2]), rng.choice([0.0, 0.01, 1.0, 8.0])),
                        rng.choice([0.0, 1e-3, 50.0, 1e4, 1e6])) for _ in range(rng.integers(0, 40))]
        stack = Stack(layers, rng.choice([1.0, 1.33, 3.5]), (rng.choice([1.0, 1.5, 0.1]), rng.choice([0.0, 5.0])))
        for backend, precision in (("numpy", "double"), ("drjit", "single")):
            a = stack.amplitudes(wl, ang, backend, precision)
            for f in ("r_s", "r_p", "t_s", "t_p", "R_s", "R_p", "T_s", "T_p"):
                assert np.all(np.isfinite(getattr(a, f))), (f, backend)
            for f in ("R_s", "R_p", "T_s", "T_p"):
                v = getattr(a, f)
                assert np.all((v >= -1e-6) & (v <= 1 + 1e-5)), (f, backend, v.min(), v.max())


def test_empty_inputs_give_empty_answers_on_every_back_end():
    """No wavelengths (or no angles) is an empty answer of the broadcast shape; on the Dr.Jit
    back end it had aborted the whole process ("jit_var(r0): unknown variable", exit 134)."""
    stack = Stack.paper()
    for backend, precision in (("numpy", "double"), ("drjit", "single"), ("drjit", "double")):
        assert stack.reflectance([], 15.0, backend=backend, precision=precision).shape == (0,)
        assert stack.transmittance([[500.0], [600.0], [700.0]], np.zeros(0), backend=backend,
                                   precision=precision).shape == (3, 0)
        assert stack.amplitudes([], [], backend, precision).r_p.dtype == complex
    with pytest.raises(ValueError, match="double precision only"):
        stack.reflectance([], 15.0, backend="numpy", precision="single")
    with pytest.raises(ValueError, match=r"wavelength_nm \(shape \(2,\)\) and angle_deg \(shape \(3,\)\) must broadcast"):
        stack.reflectance([500.0, 600.0], [0.0, 10.0, 20.0])


def test_the_layer_loop_runs_in_float64_when_asked():
    """The symbolic layer loop (stacks of more than 8 layers) took a constant material's
    permittivity through dr.select as float32: its float64 runs erred by 1.5e-7 in R on a
    20-layer mirror and by 7.5e-5 with a 1-mm layer on top (the plugins' float64 phases for
    thick deep stacks ran this loop). Now it agrees with NumPy to rounding, and Dr.Jit's
    float64 deep stacks take the loop (they had been unrolled: 400 layers compiled for 9 s,
    1e5 crashed the process)."""
    from drjit.llvm import Float64
    from calidea_mi.optics import Layer
    from calidea_mi.optics.drjit_backend import stack_response_loop
    wl = np.linspace(400.0, 700.0, 31)
    cos = np.full(wl.shape, np.cos(np.radians(15.0)))
    for stack in (Stack.periodic([Layer(1.56, 90.0), Layer(1.40, 90.0)], 10, 1.0, 1.56),
                  Stack([Layer(1.56, 1e6)] + [Layer(1.56, 90.0), Layer(1.40, 90.0)] * 6, 1.0, 1.56),
                  Stack([Layer("chitin_leertouwer", 1e5)] + [Layer((1.56, 0.01), 90.0), Layer(1.40, 90.0)] * 6,
                        1.0, 1.56)):
        ref = stack.amplitudes(wl, 15.0)
        got = stack_response_loop(stack, Float64(wl), Float64(cos), double=True)
        np.testing.assert_allclose(np.asarray(got.R_s), ref.R_s, atol=1e-12)
        np.testing.assert_allclose(np.asarray(got.T_p), ref.T_p, atol=1e-12)
    deep = Stack.periodic([Layer(1.56, 90.0), Layer(1.40, 90.0)], 1000, 1.0, 1.56)
    np.testing.assert_allclose(deep.amplitudes(wl, 15.0, backend="drjit").R_p, deep.amplitudes(wl, 15.0).R_p,
                               atol=1e-10)
