"""An independent, high-precision oracle: the Abeles characteristic-matrix product in mpmath.

Unstable in float64 for thick absorbing or evanescent layers (it multiplies growing
exponentials), but exact enough with 60 digits and mpmath's unbounded exponent range. It shares
no code with calidea_mi's admittance recursion. The q = 0 limit of sin(delta)/Y is taken
through sinc, so an exact critical angle inside a layer is well defined here too.
"""
from __future__ import annotations

import mpmath as mp

mp.mp.dps = 60


def _passive_sqrt(z):
    q = mp.sqrt(z)
    if mp.im(q) < 0 or (mp.im(q) == 0 and mp.re(q) < 0):
        q = -q
    return q


def reference(wavelength_nm, n0, q0, layers, n_sub, pol):
    """(r, t, R, T) of ``n0 | layers | n_sub`` for one wavelength and polarization.

    ``q0`` = n0 cos(theta0) as an mpmath number (exactly what the caller wants); ``layers`` is a
    list of (complex index or ('eps', permittivity), thickness_nm). Conventions: those of
    calidea_mi.optics.solver (tmm's r_p, t_p).
    """
    k0 = 2 * mp.pi / mp.mpf(wavelength_nm)
    n0 = mp.mpf(n0)
    eps0 = n0 ** 2
    q0 = mp.mpf(q0)

    def eps_of(n):
        if isinstance(n, tuple) and n[0] == "eps":
            return mp.mpc(n[1])
        return mp.mpc(n) ** 2

    def admittance(eps, q):
        return q if pol == "s" else q / eps

    M = mp.matrix([[1, 0], [0, 1]])
    for n, d in layers:
        eps = eps_of(n)
        q = _passive_sqrt(eps - eps0 + q0 ** 2)
        c = 1 if pol == "s" else eps
        delta = k0 * q * mp.mpf(d)
        Y = admittance(eps, q)
        sinc = mp.sin(delta) / delta if delta != 0 else mp.mpf(1)
        sin_over_Y = k0 * mp.mpf(d) * c * sinc      # sin(delta) / Y, regular at q = 0
        Mj = mp.matrix([[mp.cos(delta), -1j * sin_over_Y],
                        [-1j * Y * mp.sin(delta), mp.cos(delta)]])
        M = M * Mj
    eps_s = eps_of(n_sub)
    q_s = _passive_sqrt(eps_s - eps0 + q0 ** 2)
    Ys = admittance(eps_s, q_s)
    Y0 = admittance(eps0, q0)
    U0 = M[0, 0] + M[0, 1] * Ys
    V0 = M[1, 0] + M[1, 1] * Ys
    r = (Y0 * U0 - V0) / (Y0 * U0 + V0)
    t_tan = 2 * Y0 / (Y0 * U0 + V0)
    T = 4 * Y0 * mp.re(Ys) * abs(1 / (Y0 * U0 + V0)) ** 2
    t = t_tan if pol == "s" else t_tan * n0 / mp.sqrt(eps_s)
    return complex(r), complex(t), float(abs(r) ** 2), float(T)
