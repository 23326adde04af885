"""Derivatives of a stack's amplitudes with respect to every layer's thickness and permittivity
at once: the adjoint (one forward sweep, one backward sweep) of the admittance recursion of
:mod:`calidea_mi.optics.solver`, written against the same ``ops`` (NumPy complex128 or
Dr.Jit :class:`~calidea_mi.optics.cmath.DrComplex`).

The maths (notation of the solver's docstring; layer j maps the admittance Y' below it to Y,
``Y = N / D`` with ``D = (1 + E) + Y' G``):

* ``dY / dY' = 4 E / D^2 = tau^2``: a change below a layer reaches its top times tau^2;
* thickness (Riccati): ``dY / dd = i k0 (c Y^2 - q^2 / c)`` and ``d ln tau / dd = i k0 c Y``
  (c = 1 for s, eps for p);
* permittivity: through the even (in q) form ``N / D = N_e / D_e`` (``cos(k0 q d)``,
  ``sin(k0 q d) / (k0 q d)``) scaled by ``2 exp(x / 2)``, whose derivatives in ``q^2`` are
  regular at q = 0 (a layer at its critical angle): ``s d cos / d q^2 = -(k0 d)^2 (E - 1) / x``
  and ``s d sinc / d q^2 = -2 (k0 d)^2 chi(x)``, ``chi = (1 + E - 2 (E - 1) / x) / x^2``
  (a series below |x| = 1/2); ``tau = 1 / D_e``, so ``d ln tau = -d D_e / D_e``;
* the top: ``r = (Y0 - Y_in) / (Y0 + Y_in)``, ``ln t = sum_j ln tau_j + ln(2 Y0) - ln(Y0 + Y_in)``
  (+ a constant for p). Backwards from the top, ``mu = dr / dY`` and ``lam = d ln t / dY``
  obey ``mu <- mu tau^2`` and ``lam <- lam tau^2 + d ln tau / dY'`` (``= -G c / D``).

Every term is bounded like the solver's own (``|E| <= 1``; no division by q or tau), so thick
absorbers, evanescent substrates and critical angles inside layers stay finite. t's derivatives
are returned as those of ln t (t's are t times them; T's are ``2 T Re(d ln t)``).
"""
from __future__ import annotations

from dataclasses import dataclass
from math import factorial

from .solver import Response, admittance_step, finish, layer_terms, start

__all__ = ["LayerDerivatives", "sweep", "channel_derivatives"]

#: chi(x) = sum_m (m + 1) / (m + 3)! x^m, to 13 terms: below |x| = 1/2 its truncation is < 1e-16
_CHI_SERIES = [(m + 1) / factorial(m + 3) for m in range(13)]
_CHI_SERIES_LIMIT = 0.5


@dataclass(frozen=True)
class LayerDerivatives:
    """Per polarization ("s", "p"), per layer (stack order, 0 = the incident side): dr / d d_j
    [1/nm], dr / d eps_j, d ln t / d d_j and d ln t / d eps_j (the last two empty without
    transmission). eps_j = (n_j + i k_j)^2: d / dn = 2 N d / d eps, d / dk = 2 i N d / d eps."""

    r_thickness: dict
    r_eps: dict
    lnt_thickness: dict
    lnt_eps: dict


def sweep(ops, k0, n0, cos0, eps_layers, d_layers, eps_sub, transmission: bool = True):
    """The stack's :class:`~calidea_mi.optics.solver.Response` and its
    :class:`LayerDerivatives` (arguments as :func:`calidea_mi.optics.solver.solve`)."""
    eps0, q0sq, ys0, yp0, state = start(ops, n0, cos0, eps_sub)
    ys, yp, ps, pp, ys_sub, yp_sub = state
    local = []
    for eps, d in zip(reversed(list(eps_layers)), reversed(list(d_layers))):
        q, x, one_plus_e, g_s, ratio = layer_terms(ops, k0, eps0, q0sq, eps, d)
        inv_s, inv_p, ys_top, yp_top = admittance_step(ys, yp, eps, q, one_plus_e, g_s)
        terms = (q, x, one_plus_e, g_s, ratio)
        local.append(_local(ops, k0, d, eps, eps0 - q0sq, terms, (ys, yp), (ys_top, yp_top), (inv_s, inv_p)))
        if transmission:
            half = ops.exp(x * 0.5)
            ps = ps * (half * inv_s * 2.0)
            pp = pp * (half * inv_p * 2.0)
        ys, yp = ys_top, yp_top
    resp = finish(ops, n0, ys0, yp0, eps_sub, (ys, yp, ps, pp, ys_sub, yp_sub), transmission)
    return resp, _backward(ops, local[::-1], {"s": (ys, ys0), "p": (yp, yp0)}, transmission)


def _chi(ops, x, one_plus_e, ratio):
    """chi(x) = (1 + E - 2 (E - 1) / x) / x^2, its series below |x| = 1/2 (cancellation)."""
    small = ops.abs2(x) < _CHI_SERIES_LIMIT ** 2
    safe = ops.select(small, 1.0, x)
    direct = (one_plus_e - ratio * 2.0) / (safe * safe)
    series = x * _CHI_SERIES[-1] + _CHI_SERIES[-2]
    for c in reversed(_CHI_SERIES[:-2]):
        series = series * x + c
    return ops.select(small, series, direct)


def _local(ops, k0, d, eps, sin2_eps0, terms, below, top, inv):
    """One layer's own derivatives, per polarization: (dY/dd, dY/deps, d ln tau/dd,
    d ln tau/deps, tau^2 = dY/dY', d ln tau/dY'), at fixed admittance Y' below it.
    ``sin2_eps0`` is eps0 - q0^2 = (n0 sin theta0)^2 = eps - q^2."""
    q, x, one_plus_e, g_s, ratio = terms
    ys, yp = below
    ys_top, yp_top = top
    inv_s, inv_p = inv
    kd = k0 * d
    u = q * q
    e4 = (one_plus_e - 1.0) * 4.0
    c_u = ratio * (-(kd * kd))                              # s d cos / d q^2
    g_u = ops.mul_i(_chi(ops, x, one_plus_e, ratio) * (2.0 * kd * kd * kd))   # s d(-i k0 d sinc) / d q^2
    inv_eps = 1.0 / eps
    s = (ops.mul_i((ys_top * ys_top - u) * k0),
         (g_s + (ys - ys_top) * c_u + (u - ys_top * ys) * g_u) * inv_s,
         ops.mul_i(ys_top * k0),
         -((c_u + ys * g_u) * inv_s),
         e4 * inv_s * inv_s,
         -(g_s * inv_s))
    dn_p = yp * c_u + g_s * (inv_eps * inv_eps * sin2_eps0) + g_u * (u * inv_eps)
    dd_p = c_u + yp * (g_s + g_u * eps)
    p = (ops.mul_i((yp_top * yp_top * eps - u * inv_eps) * k0),
         (dn_p - yp_top * dd_p) * inv_p,
         ops.mul_i(yp_top * eps * k0),
         -(dd_p * inv_p),
         e4 * inv_p * inv_p,
         -(g_s * eps * inv_p))
    return {"s": s, "p": p}


def _backward(ops, local_top_down, tops, transmission: bool) -> LayerDerivatives:
    """The backward sweep: per polarization the adjoints mu = dr/dY and lam = d ln t/dY carried
    from the top of the stack down, layer by layer, times each layer's own derivatives."""
    out = {"r_thickness": {}, "r_eps": {}, "lnt_thickness": {}, "lnt_eps": {}}
    for pol, (y_in, y0) in tops.items():
        den = ops.select(ops.is_zero(y_in + y0), 1.0, y_in + y0)   # as the solver's top
        inv_den = 1.0 / den
        mu, lam = inv_den * inv_den * (y0 * -2.0), -inv_den
        r_d, r_e, t_d, t_e = [], [], [], []
        for loc in local_top_down:
            dy_dd, dy_de, dlt_dd, dlt_de, tau2, dlt_dy = loc[pol]
            r_d.append(mu * dy_dd)
            r_e.append(mu * dy_de)
            if transmission:
                t_d.append(dlt_dd + lam * dy_dd)
                t_e.append(dlt_de + lam * dy_de)
                lam = lam * tau2 + dlt_dy
            mu = mu * tau2
        for key, v in zip(out, (r_d, r_e, t_d, t_e)):
            out[key][pol] = v
    return LayerDerivatives(**out)


def _conj(z):
    return z.conj() if hasattr(z, "conj") else z.conjugate()


def _re_conj_mul(a, b):
    """Re(conj(a) b)."""
    return a.real * b.real + a.imag * b.imag


def channel_derivatives(resp: Response, der: LayerDerivatives, coef_thickness, coef_eps, tt=None) -> list:
    """Per parameter, the derivatives of the response's channels from the layers' derivatives.

    Parameters
    ----------
    resp, der : what :func:`sweep` returns.
    coef_thickness, coef_eps : lists (one per parameter) of ``[(layer, coefficient)]``
        d d_layer / d x_j [nm] (real) and d eps_layer / d x_j (complex, e.g. 2 N dn / dx_j).
    tt : (re, im), optional
        The channel conj(t_s) t_p f (:func:`calidea_mi.optics.drjit_backend.polarized_channels`):
        given, the 8 channels R_s, R_p, rr_re, rr_im, T_s, T_p, tt_re, tt_im; else the
        unpolarized R alone (one channel).
    """
    out = []
    for cd, ce in zip(coef_thickness, coef_eps):
        def total(field, pol):
            terms = [getattr(der, field + "_thickness")[pol][layer] * c for layer, c in cd]
            terms += [getattr(der, field + "_eps")[pol][layer] * c for layer, c in ce]
            if not terms:
                raise ValueError("channel_derivatives: a parameter that changes no layer")
            acc = terms[0]
            for t in terms[1:]:
                acc = acc + t
            return acc
        dr_s, dr_p = total("r", "s"), total("r", "p")
        dR_s, dR_p = _re_conj_mul(resp.r_s, dr_s) * 2.0, _re_conj_mul(resp.r_p, dr_p) * 2.0
        if tt is None:
            out.append([(dR_s + dR_p) * 0.5])
            continue
        drr = _conj(dr_s) * resp.r_p + _conj(resp.r_s) * dr_p
        dl_s, dl_p = total("lnt", "s"), total("lnt", "p")
        w = _conj(dl_s) + dl_p
        out.append([dR_s, dR_p, drr.real, drr.imag, resp.T_s * (dl_s.real * 2.0), resp.T_p * (dl_p.real * 2.0),
                    tt[0] * w.real - tt[1] * w.imag, tt[0] * w.imag + tt[1] * w.real])
    return out
