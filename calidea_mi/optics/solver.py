"""The multilayer solver: one stable transfer-matrix formulation for NumPy and Dr.Jit.

Conventions (used everywhere in calidea_mi)
-------------------------------------------
* Time dependence ``exp(-i omega t)``; complex index ``N = n + ik`` with ``k >= 0`` absorbing;
  a wave travelling towards the substrate (+z) is ``exp(+i k_z z)`` with ``Im k_z >= 0``.
* ``q_j = N_j cos(theta_j) = sqrt(eps_j - N_0^2 sin^2 theta_0)`` on the passive branch.
* s (TE): amplitudes are ratios of E_y. ``r_s = (q_0 - q_1) / (q_0 + q_1)`` for one interface.
* p (TM): amplitudes are ratios of the field vectors in the Born & Wolf / ``tmm`` convention:
  ``r_p = (N_1 cos th_0 - N_0 cos th_1) / (N_1 cos th_0 + N_0 cos th_1)`` (the ratio of H_y),
  so ``r_p = -r_s`` at normal incidence; ``t_p = t_H N_0 / N_sub``. This ``r_p`` has the
  opposite sign of Mitsuba's ``fresnel_polarized`` ``a_p``.
* ``R = |r|^2``; ``T`` is the ratio of the z-components of the Poynting vector; ``A = 1 - R - T``.

The method
----------
An input-admittance (impedance) recursion from the substrate up. With ``Y = q`` (s) or
``Y = q / eps`` (p), ``x = 2 i k0 q d`` and ``E = exp(x)``, a layer maps the admittance below it,
``Y'``, to::

    Y_in = (Y' (1 + E) + Y^2 G) / ((1 + E) + Y' G),    G = (1 - E) / Y = -2 i k0 d c expm1(x)/x

with ``c = 1`` (s) or ``eps`` (p), and the tangential field across it by
``tau = 2 exp(x / 2) / ((1 + E) + Y' G)``. Every term is bounded: ``|E| <= 1`` (no growing
exponentials, so thick absorbers, 100 um layers and evanescent gaps stay finite), and ``G`` is
written through ``expm1(x) / x`` so that ``q = 0`` (the exact critical angle inside a layer,
where the classic 1/q of the characteristic matrix divides 0 by 0) is a regular point.
``T = 4 Y_0 Re(Y_sub) |prod tau|^2 / |Y_0 + Y_in|^2`` needs no division by ``Re(Y_0)``, so
grazing incidence (90 degrees) gives R = 1, T = 0 instead of NaN.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .cmath import NumpyOps

__all__ = ["Response", "solve", "numpy_response", "start", "layer_step", "layer_terms", "admittance_step", "finish"]


@dataclass(frozen=True)
class Response:
    """Complex amplitudes and power coefficients of a stack (arrays of one broadcast shape)."""

    r_s: Any
    r_p: Any
    t_s: Any
    t_p: Any
    R_s: Any
    R_p: Any
    T_s: Any
    T_p: Any

    def R(self, polarization: str = "unpolarized"):
        return _pick(self.R_s, self.R_p, polarization)

    def T(self, polarization: str = "unpolarized"):
        return _pick(self.T_s, self.T_p, polarization)

    def A(self, polarization: str = "unpolarized"):
        return 1.0 - self.R(polarization) - self.T(polarization)


POLARIZATIONS = ("unpolarized", "s", "p")


def _pick(s, p, polarization):
    if polarization == "s":
        return s
    if polarization == "p":
        return p
    if polarization == "unpolarized":
        return 0.5 * (s + p)
    raise ValueError(f"polarization must be one of {POLARIZATIONS}, got {polarization!r}")


def solve(ops, k0, n0, cos0, eps_layers: Sequence, d_layers: Sequence, eps_sub,
          transmission: bool = True) -> Response:
    """Amplitudes of a stack for one back end (see the module docstring for the method).

    Parameters
    ----------
    ops : NumpyOps or DrJitOps
        The complex arithmetic to use.
    k0 : array
        Vacuum wavenumber 2 pi / lambda [1/nm].
    n0 : array or float
        Real index of the incident medium.
    cos0 : array
        Cosine of the incidence angle, in [0, 1].
    eps_layers, d_layers : sequences
        Permittivity (n + ik)^2 and thickness [nm] of each layer, from the incident side.
    eps_sub : complex array
        Permittivity of the substrate.
    transmission : bool
        Skip t and T (left as 0) when False: the recursion for r alone is cheaper.
    """
    eps0, q0sq, ys0, yp0, state = start(ops, n0, cos0, eps_sub)
    for eps, d in zip(reversed(list(eps_layers)), reversed(list(d_layers))):
        state = layer_step(ops, k0, eps0, q0sq, eps, d, state, transmission)
    return finish(ops, n0, ys0, yp0, eps_sub, state, transmission)


def start(ops, n0, cos0, eps_sub):
    """The recursion's start at the substrate: (eps0, q0^2, Y_s0, Y_p0, state), with state =
    (Y_s, Y_p, prod tau_s, prod tau_p, Y_s_sub, Y_p_sub) (see :func:`layer_step`)."""
    eps0 = n0 * n0
    q0 = n0 * cos0
    q0sq = q0 * q0
    q_sub = ops.sqrt_passive(eps_sub - eps0 + q0sq)
    one = ops.complex(1.0)
    # s admittance of the incident medium (real, >= 0), and p (impedance of the H formulation)
    return eps0, q0sq, q0, q0 / eps0, (q_sub, q_sub / eps_sub, one, one, q_sub, q_sub / eps_sub)


def layer_step(ops, k0, eps0, q0sq, eps, d, state, transmission: bool):
    """One layer of the recursion (permittivity ``eps``, thickness ``d``): the admittances
    below it become those on top of it (module docstring); ``state`` as :func:`start` gives it."""
    ys, yp, ps, pp, ys_sub, yp_sub = state
    q, x, one_plus_e, g_s, _ = layer_terms(ops, k0, eps0, q0sq, eps, d)
    inv_s, inv_p, ys, yp = admittance_step(ys, yp, eps, q, one_plus_e, g_s)
    if transmission:
        half = ops.exp(x * 0.5)
        ps = ps * (half * inv_s * 2.0)
        pp = pp * (half * inv_p * 2.0)
    return ys, yp, ps, pp, ys_sub, yp_sub


def layer_terms(ops, k0, eps0, q0sq, eps, d):
    """A layer's own terms: q, x = 2 i k0 q d, 1 + E, G_s = (1 - E) / q and (E - 1) / x
    (module docstring)."""
    q = ops.sqrt_passive(eps - eps0 + q0sq)
    k0d = k0 * d
    x = ops.mul_i(q * (2.0 * k0d))
    e1, ratio = ops.expm1_ratio(x)
    return q, x, e1 + 2.0, ops.mul_i(ratio * (-2.0 * k0d)), ratio


def admittance_step(ys, yp, eps, q, one_plus_e, g_s):
    """(1 / D_s, 1 / D_p, Y_s, Y_p) on top of a layer from the admittances ``ys``, ``yp`` below
    it, D = (1 + E) + Y' G the Moebius map's denominator."""
    q2g = q * q * g_s
    inv_s = 1.0 / (one_plus_e + ys * g_s)
    inv_p = 1.0 / (one_plus_e + yp * (g_s * eps))
    return inv_s, inv_p, (ys * one_plus_e + q2g) * inv_s, (yp * one_plus_e + q2g / eps) * inv_p


def finish(ops, n0, ys0, yp0, eps_sub, state, transmission: bool) -> Response:
    """r, t, R, T at the top of the stack from the recursion's final ``state``."""
    ys, yp, ps, pp, ys_sub, yp_sub = state
    r_s, t_s, T_s = _top(ops, ys0, ys, ps, ys_sub, transmission)
    r_p, t_h, T_p = _top(ops, yp0, yp, pp, yp_sub, transmission)
    t_p = t_h * n0 / ops.sqrt_passive(eps_sub) if transmission else t_h
    return Response(r_s, r_p, t_s, t_p, ops.abs2(r_s), ops.abs2(r_p), T_s, T_p)


def _top(ops, y0, y_in, prod, y_sub, transmission):
    """r, t and T at the incident side (complex operands stay on the left of each operator,
    so that Dr.Jit arrays never meet a DrComplex first). ``y0 + y_in == 0`` only when both vanish (grazing
    incidence onto a stack that is invisible there): its limit is full transmission."""
    den = y_in + y0
    dead = ops.is_zero(den)
    den = ops.select(dead, 1.0, den)
    r = ops.select(dead, 0.0, -(y_in - y0) / den)
    if not transmission:
        return r, 0.0 * r, 0.0 * ops.real(r)
    t = ops.select(dead, prod, prod * (2.0 * y0) / den)
    T = ops.select(dead, ops.abs2(prod),
                   (4.0 * y0) * ops.real(y_sub) * ops.abs2(prod) / ops.abs2(den))
    return r, t, T


def numpy_response(k0, n0, cos0, eps_layers, d_layers, eps_sub, transmission=True) -> Response:
    """:func:`solve` on NumPy complex128 arrays, with floating-point warnings silenced (every
    0/0 is guarded by a select)."""
    with np.errstate(all="ignore"):
        return solve(NumpyOps, k0, n0, cos0, eps_layers, d_layers, eps_sub, transmission)
