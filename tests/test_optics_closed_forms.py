"""Rung 1 of the validation ladder: closed forms, plus the invariants any stack must obey."""
import numpy as np
import pytest

from calidea_mi.optics import Layer, Stack


def fresnel(n1, n2, theta1):
    """Textbook Fresnel amplitudes (Born & Wolf convention for p, as tmm)."""
    c1 = np.cos(theta1)
    s2 = n1 * np.sin(theta1) / n2
    c2 = np.sqrt(1 - s2 ** 2 + 0j)
    c2 = np.where(c2.imag < 0, -c2, c2)
    rs = (n1 * c1 - n2 * c2) / (n1 * c1 + n2 * c2)
    rp = (n2 * c1 - n1 * c2) / (n2 * c1 + n1 * c2)
    ts = 2 * n1 * c1 / (n1 * c1 + n2 * c2)
    tp = 2 * n1 * c1 / (n2 * c1 + n1 * c2)
    return rs, rp, ts, tp


@pytest.mark.parametrize("n1,n2", [(1.0, 1.5), (1.56, 1.0), (1.0, 2.4 + 0.3j), (1.33, 1.56)])
def test_bare_interface_matches_fresnel(n1, n2):
    ang = np.linspace(0, 89.5, 180)
    resp = Stack([], n1, n2).amplitudes(550.0, ang)
    rs, rp, ts, tp = fresnel(n1, n2, np.deg2rad(ang))
    np.testing.assert_allclose(resp.r_s, rs, atol=1e-13)
    np.testing.assert_allclose(resp.r_p, rp, atol=1e-13)
    np.testing.assert_allclose(resp.t_s, ts, atol=1e-13)
    np.testing.assert_allclose(resp.t_p, tp, atol=1e-13)


def test_brewster_angle_zeroes_p_reflection():
    n1, n2 = 1.0, 1.56
    brewster = np.degrees(np.arctan(n2 / n1))
    st = Stack([], n1, n2)
    assert st.reflectance(500.0, brewster, "p") < 1e-28
    assert st.reflectance(500.0, brewster, "s") > 0.1
    # a minimum, not a zero crossing of something else
    assert st.reflectance(500.0, brewster + 1.0, "p") > 1e-5


def test_total_internal_reflection_beyond_critical_angle():
    st = Stack([], 1.56, 1.0)
    crit = np.degrees(np.arcsin(1 / 1.56))
    ang = np.linspace(crit + 0.01, 90, 50)
    for pol in ("s", "p"):
        np.testing.assert_allclose(st.reflectance(500.0, ang, pol), 1.0, atol=1e-14)
        np.testing.assert_allclose(st.transmittance(500.0, ang, pol), 0.0, atol=1e-14)
    assert st.reflectance(500.0, crit - 1.0) < 0.5


def test_single_film_airy_formula():
    """Airy summation of a film: r = (r01 + r12 e^{2i beta}) / (1 + r01 r12 e^{2i beta})."""
    n0, n1, n2, d = 1.0, 2.1 + 0.05j, 1.5, 321.0
    wl = np.linspace(400, 800, 41)[:, None]
    ang = np.array([0.0, 30.0, 60.0, 80.0])
    th = np.deg2rad(ang)
    resp = Stack([Layer(n1, d)], n0, n2).amplitudes(wl, ang)
    kx = n0 * np.sin(th)
    c1 = np.sqrt(n1 ** 2 - kx ** 2 + 0j) / n1
    beta = 2 * np.pi / wl * n1 * c1 * d
    th1 = np.arccos(c1 + 0j)
    rs01, rp01, ts01, tp01 = fresnel(n0, n1, th + 0j)
    rs12, rp12, ts12, tp12 = fresnel(n1, n2, th1)
    ph = np.exp(2j * beta)
    for got, r01, r12 in ((resp.r_s, rs01, rs12), (resp.r_p, rp01, rp12)):
        np.testing.assert_allclose(got, (r01 + r12 * ph) / (1 + r01 * r12 * ph), atol=1e-12)
    ts_airy = ts01 * ts12 * np.exp(1j * beta) / (1 + rs01 * rs12 * ph)
    np.testing.assert_allclose(resp.t_s, ts_airy, atol=1e-12)


@pytest.mark.parametrize("pairs", [1, 3, 8, 15])
def test_quarter_wave_stack_peak_reflectance(pairs):
    """(HL)^N on a substrate at its design wavelength, normal incidence:
    Y = ns (nH/nL)^(2N) is the admittance the stack presents, R = ((n0 - Y) / (n0 + Y))^2."""
    nH, nL, n0, ns, lam = 1.56, 1.40, 1.0, 1.56, 560.0
    st = Stack.periodic([Layer(nH, lam / 4 / nH), Layer(nL, lam / 4 / nL)], pairs, n0, ns)
    y = (ns / n0) * (nH / nL) ** (2 * pairs)
    expected = ((1 - y) / (1 + y)) ** 2
    assert st.reflectance(lam, 0.0) == pytest.approx(expected, abs=1e-13)
    # the design wavelength is the centre of the stop band: reflectance is maximal there
    R = st.reflectance(np.linspace(lam - 60, lam + 60, 121), 0.0)
    assert np.argmax(R) == 60


def random_stack(rng, n_layers, absorbing=True, n_sub=None):
    layers = []
    for _ in range(n_layers):
        n = rng.uniform(1.0, 2.8)
        k = rng.uniform(0, 0.3) if absorbing and rng.random() < 0.5 else 0.0
        layers.append(Layer((n, k), rng.uniform(0, 400)))
    return Stack(layers, rng.uniform(1.0, 1.6), n_sub if n_sub is not None else rng.uniform(1.0, 2.0))


def test_energy_conservation_lossless(rng):
    wl = np.linspace(350, 900, 56)[:, None]
    ang = np.linspace(0, 89.9, 40)
    for _ in range(10):
        st = random_stack(rng, rng.integers(1, 30), absorbing=False)
        for pol in ("s", "p"):
            R = st.reflectance(wl, ang, pol)
            T = st.transmittance(wl, ang, pol)
            np.testing.assert_allclose(R + T, 1.0, atol=1e-12)


def test_absorption_is_positive_and_balances(rng):
    wl = np.linspace(350, 900, 56)[:, None]
    ang = np.linspace(0, 89.9, 40)
    for _ in range(10):
        st = random_stack(rng, rng.integers(1, 30), absorbing=True)
        for pol in ("s", "p"):
            A = st.absorptance(wl, ang, pol)
            assert np.all(A >= -1e-13)
            R = st.reflectance(wl, ang, pol)
            T = st.transmittance(wl, ang, pol)
            np.testing.assert_allclose(R + T + A, 1.0, atol=1e-13)
            assert np.all((R >= 0) & (R <= 1 + 1e-13) & (T >= 0))


def test_s_equals_p_at_normal_incidence(rng):
    wl = np.linspace(350, 900, 56)
    for _ in range(5):
        st = random_stack(rng, 12)
        a = st.amplitudes(wl, 0.0)
        np.testing.assert_allclose(a.R_s, a.R_p, atol=1e-14)
        np.testing.assert_allclose(a.T_s, a.T_p, atol=1e-14)
        np.testing.assert_allclose(a.r_s, -a.r_p, atol=1e-14)  # Born & Wolf sign convention


def test_transmittance_is_reciprocal(rng):
    """T from the top at theta0 equals T from the substrate at the Snell angle, even with
    absorbing layers (reciprocity), while R generally differs when layers absorb."""
    wl = np.linspace(400, 800, 21)
    for _ in range(8):
        st = random_stack(rng, rng.integers(1, 15), absorbing=True)
        n0, ns = st.incident.n, st.substrate.n
        th0 = rng.uniform(0, 80)
        s_sub = n0 * np.sin(np.deg2rad(th0)) / ns
        if s_sub >= 1:
            continue
        th_sub = np.degrees(np.arcsin(s_sub))
        for pol in ("s", "p"):
            T_fwd = st.transmittance(wl, th0, pol)
            T_back = st.reversed().transmittance(wl, th_sub, pol)
            np.testing.assert_allclose(T_fwd, T_back, rtol=1e-11, atol=1e-14)


def test_lossless_reflectance_is_the_same_from_both_sides(rng):
    wl = np.linspace(400, 800, 21)
    st = random_stack(rng, 10, absorbing=False, n_sub=1.9)
    n0, ns = st.incident.n, st.substrate.n
    th0 = 35.0
    th_sub = np.degrees(np.arcsin(n0 * np.sin(np.deg2rad(th0)) / ns))
    np.testing.assert_allclose(st.reflectance(wl, th0), st.reversed().reflectance(wl, th_sub),
                               atol=1e-12)


def test_broadcasting_shapes():
    st = Stack.paper()
    assert st.reflectance(np.linspace(400, 700, 7)[:, None], np.arange(5.0)).shape == (7, 5)
    assert st.reflectance(500.0, 10.0).shape == ()
    assert st.reflectance([500.0, 510.0], [10.0, 20.0]).shape == (2,)
    R2d = st.reflectance(np.linspace(400, 700, 7)[:, None], np.arange(5.0))
    np.testing.assert_allclose(R2d[3, 2], st.reflectance(np.linspace(400, 700, 7)[3], 2.0), rtol=1e-14)
    with pytest.raises(ValueError):
        st.reflectance([500.0, 510.0, 520.0], [10.0, 20.0])
