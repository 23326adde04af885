"""The adjoint of the transfer-matrix recursion (calidea_mi.optics.adjoint): every layer's
derivatives from one backward sweep equal central differences of the NumPy solver, in the hard
cases too; the Dr.Jit path equals the NumPy path; the fit's Jacobian equals Dr.Jit forward AD."""
import math

import numpy as np
import pytest

from calidea_mi.optics import Stack
from calidea_mi.optics.adjoint import channel_derivatives, sweep
from calidea_mi.optics.cmath import NumpyOps
from calidea_mi.optics.solver import numpy_response
from calidea_mi.optics.table import _channels_from_response

WL = np.array([420.0, 515.0, 640.0])
CRIT_LOW_DEG = math.degrees(math.asin(1.40 / 1.56))   # q = 0 in a 1.40 layer seen from 1.56

# (layer indices N, thicknesses [nm], incident index, angle [deg], substrate index)
CASES = {
    "paper stack": ([1.56, 1.40] * 6, [90.0] * 12, 1.0, 20.0, 1.56),
    "absorbing metal-like layer": ([1.5, 0.05 + 3.0j, 1.45 + 0.01j], [80.0, 30.0, 100.0], 1.0, 35.0, 1.6),
    "evanescent substrate (beyond the critical angle)": ([1.56, 1.40, 1.56], [90.0, 90.0, 90.0], 1.56, 60.0, 1.0),
    "20-um layer": ([1.56, 1.40], [20000.0, 90.0], 1.0, 10.0, 1.56),
    "critical angle inside a layer (q = 0)": ([1.56, 1.40, 1.56], [90.0, 100.0, 90.0], 1.56, CRIT_LOW_DEG, 1.3),
    "near grazing, zero-thickness layer": ([1.56, 2.0, 1.40], [90.0, 0.0, 90.0], 1.0, 85.0, 1.56),
}
STEPS = {"d": 1e-4, "n": 1e-6, "k": 1e-6}


def _response(case, index=None, thickness=None):
    N, d, n0, ang, n_sub = case
    N = list(N) if index is None else index
    d = list(d) if thickness is None else thickness
    cos0 = np.full(WL.shape, math.cos(math.radians(ang)))
    return numpy_response(2 * np.pi / WL, n0, cos0, [complex(z) ** 2 for z in N], d, complex(n_sub) ** 2)


def _perturbed(case, j, what, h):
    N, d = [complex(z) for z in case[0]], list(case[1])
    if what == "d":
        d[j] += h
    else:
        N[j] += h if what == "n" else 1j * h
    return _response(case, N, d)


def _adjoint(case):
    N, d, n0, ang, n_sub = case
    cos0 = np.full(WL.shape, math.cos(math.radians(ang)))
    return sweep(NumpyOps, 2 * np.pi / WL, n0, cos0, [complex(z) ** 2 for z in N], d, complex(n_sub) ** 2)


def _check(got, fd, scale):
    np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-7 * scale)


@pytest.mark.parametrize("name", list(CASES))
def test_every_layers_amplitude_derivatives_equal_central_differences(name):
    """r and t (complex), s and p, with respect to the thickness, n and k of each layer."""
    case = CASES[name]
    resp, der = _adjoint(case)
    for j, Nj in enumerate(case[0]):
        for what, h in STEPS.items():
            up, dn = _perturbed(case, j, what, h), _perturbed(case, j, what, -h)
            chain = 1.0 if what == "d" else 2 * complex(Nj) * (1 if what == "n" else 1j)
            for pol in "sp":
                fd_r = (getattr(up, "r_" + pol) - getattr(dn, "r_" + pol)) / (2 * h)
                fd_t = (getattr(up, "t_" + pol) - getattr(dn, "t_" + pol)) / (2 * h)
                field = "thickness" if what == "d" else "eps"
                got_r = getattr(der, "r_" + field)[pol][j] * chain
                got_t = getattr(der, "lnt_" + field)[pol][j] * chain * getattr(resp, "t_" + pol)
                scale_r = max(np.abs(fd_r).max(), 1e-3 * (1.0 if what == "d" else 100.0))
                _check(got_r, fd_r, scale_r)
                _check(got_t, fd_t, max(np.abs(fd_t).max(), np.abs(fd_r).max()))


def _channels(resp):
    return _channels_from_response(resp, "polarized")


@pytest.mark.parametrize("name", ["paper stack", "absorbing metal-like layer", "critical angle inside a layer (q = 0)"])
def test_channel_derivatives_equal_central_differences(name):
    """R_s, R_p, conj(r_s) r_p, T_s, T_p, conj(t_s) t_p f (the table's channels) and the
    unpolarized R, for a parameter that moves several layers at once (all thicknesses
    scaled, one layer's n and k changed)."""
    case = CASES[name]
    resp, der = _adjoint(case)
    N, d = [complex(z) for z in case[0]], list(case[1])
    L = len(N)
    # x = (s, n1, k1): d_i = s d_i^0, N_1 = n1 + i k1
    coef_d = [[(i, d[i]) for i in range(L)], [], []]
    coef_e = [[], [(1, 2 * N[1])], [(1, 2j * N[1])]]
    ch = _channels(resp)
    polarized = channel_derivatives(resp, der, coef_d, coef_e, (ch[:, 6], ch[:, 7]))
    unpolarized = channel_derivatives(resp, der, coef_d, coef_e)

    def at(s, n1, k1):
        NN = list(N)
        NN[1] = n1 + 1j * k1
        return _channels(_response(case, NN, [s * v for v in d]))

    x0, h = np.array([1.0, N[1].real, N[1].imag]), 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (at(*(x0 + e)) - at(*(x0 - e))) / (2 * h)
        scale = np.abs(fd).max()
        for c in range(8):
            _check(polarized[j][c], fd[:, c], scale)
        _check(unpolarized[j][0], 0.5 * (fd[:, 0] + fd[:, 1]), scale)


@pytest.mark.parametrize("name", ["absorbing metal-like layer", "evanescent substrate (beyond the critical angle)",
                                  "critical angle inside a layer (q = 0)"])
def test_drjit_adjoint_equals_numpy_adjoint(name):
    import drjit as dr
    from drjit.llvm import Float64
    from calidea_mi.optics.cmath import DrComplex, DrJitOps
    N, d, n0, ang, n_sub = CASES[name]
    wl = np.repeat(WL, 2)
    cos0 = np.tile([math.cos(math.radians(ang)), 0.7], len(WL))
    z = [complex(v) for v in N]
    ref_resp, ref = sweep(NumpyOps, 2 * np.pi / wl, n0, cos0, [v ** 2 for v in z], d, complex(n_sub) ** 2)
    F = Float64
    eps = [DrComplex(F(v.real), F(v.imag)) * DrComplex(F(v.real), F(v.imag)) for v in z]
    sub = complex(n_sub) ** 2
    resp, der = sweep(DrJitOps(True), 2 * np.pi / F(wl), n0, F(cos0), eps, [dr.opaque(F, v) for v in d],
                      DrComplex(sub.real, sub.imag))
    for field in ("r_thickness", "r_eps", "lnt_thickness", "lnt_eps"):
        for pol in "sp":
            for a, b in zip(getattr(der, field)[pol], getattr(ref, field)[pol]):
                got = np.asarray(a.re) + 1j * np.asarray(a.im)
                np.testing.assert_allclose(got, b, rtol=1e-9, atol=1e-12 * (1 + np.abs(b).max()))
    np.testing.assert_allclose(np.asarray(resp.R_p), ref_resp.R_p, rtol=1e-12)


def _forward_ad_jacobian(params, x, wl, cos, what, reverse):
    """Oracle: Dr.Jit forward-mode AD through the solver, one pass per parameter (what the fits
    used before the adjoint)."""
    import drjit as dr
    from drjit.llvm.ad import Float64 as F
    from calidea_mi.fitting.ad import CHANNELS, STACK_FREE_EXCLUDED
    from calidea_mi.optics.cmath import DrComplex
    from calidea_mi.optics.drjit_backend import polarized_channels, stack_response
    out = []
    for j, name in enumerate(params.free):
        xs = [F(float(v)) for v in x]
        dr.enable_grad(xs[j])
        d, nk, _, _ = params.layer_values(xs)
        stack, nkd = params.stack, {i: DrComplex(n, k) for i, (n, k) in nk.items()}
        if reverse:
            L = len(stack.layers)
            stack, d, nkd = stack.reversed(), d[::-1], {L - 1 - i: v for i, v in nkd.items()}
        resp = stack_response(stack, F(wl), F(cos), thickness_nm=d, nk=nkd, double=True,
                              transmission=what == "polarized")
        ch = polarized_channels(resp) if what == "polarized" else {"R": 0.5 * (resp.R_s + resp.R_p)}
        outs = [ch[k] + 0.0 * F(wl) for k in (CHANNELS if what == "polarized" else ("R",))]
        if name in STACK_FREE_EXCLUDED:
            out.append(np.zeros((len(outs), len(wl))))
            continue
        dr.forward_from(xs[j])
        grads = [dr.grad(o) for o in outs]
        dr.eval(*grads)  # one kernel per parameter
        out.append(np.stack([np.asarray(g) for g in grads]))
    return np.array(out)


@pytest.mark.parametrize("what", ["R", "polarized"])
def test_fit_jacobian_equals_forward_ad_and_replays_its_kernel(what):
    """All tied parameters at once (period, n_low, gradient, absorption, one layer, scale), R on
    the front side, the 8 channels on the back side; a second call at other values compiles
    nothing (opaque values)."""
    import drjit as dr
    from calidea_mi.fitting import StackParameters
    from calidea_mi.fitting.ad import segments_and_jacobian
    p = StackParameters.build(Stack.paper(n_layers=4), ["period_nm", "n_low", "gradient", "k", "d3_nm", "scale"])
    x = np.array([183.0, 1.41, 0.03, 0.002, 95.0, 1.2])
    wl = np.linspace(400.0, 700.0, 7).repeat(3)
    cos = np.tile([1.0, 0.6, 0.1], 7)
    values, jac = segments_and_jacobian(p, x, [(wl, cos, False), (wl, cos, True)], what)
    for k, reverse in enumerate((False, True)):
        if reverse != (what == "polarized"):
            continue  # one side per mode against the oracle: its kernels take seconds to compile
        oracle = _forward_ad_jacobian(p, x, wl, cos, what, reverse)
        got = jac[:, :, k * len(wl):(k + 1) * len(wl)]
        np.testing.assert_allclose(got, oracle, rtol=1e-9, atol=1e-12 * np.abs(oracle).max())
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # clear
        segments_and_jacobian(p, x * 1.01, [(wl, cos, False), (wl, cos, True)], what)
        history = [h for h in dr.kernel_history() if h.get("type") == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert history and all(h["cache_hit"] for h in history), [h.get("cache_hit") for h in history]
