"""Exact derivatives of a stack's response with respect to its free parameters: Dr.Jit
forward-mode AD through the transfer-matrix solver (:func:`calidea_mi.optics.drjit_backend.stack_response`),
one pass per parameter, float64 (LLVM).

Parameter values enter as ``dr.opaque`` scalars, so every iteration of a fit replays the same
kernels (no recompilation when the values change). Measured alternatives, not taken: reverse
mode with one parameter copy per point gives every parameter's derivative in one pass, but in
Dr.Jit 1.5 its ~10,000-operation kernel was not keyed the same from one call to the next (an
~8 s LLVM compile on most calls); all tangents of one traced graph in one kernel ran no faster
and compiled 8 s (2 tangents) to 44 s (4 tangents) per new stack.
"""
from __future__ import annotations

import numpy as np

from ..optics.cmath import DrComplex
from ..optics.drjit_backend import polarized_channels, stack_response

__all__ = ["response_and_jacobian", "STACK_FREE_EXCLUDED"]

#: parameters that do not change the stack (applied to the spectrum by the models)
STACK_FREE_EXCLUDED = ("scale", "background")


def _float64():
    from .._llvm import check_llvm
    check_llvm(strict=True)
    from drjit.llvm.ad import Float64
    return Float64


def _evaluate(params, xs, wl, cos, what: str, reverse: bool):
    """Dr.Jit outputs (list of arrays) of one side of the stack for parameter values ``xs``."""
    d, nk, _, _ = params.layer_values(xs)
    stack = params.stack
    nkd = {i: DrComplex(n, k) for i, (n, k) in nk.items()}
    if reverse:
        N = len(stack.layers)
        stack, d = stack.reversed(), d[::-1]
        nkd = {N - 1 - i: z for i, z in nkd.items()}
    resp = stack_response(stack, wl, cos, thickness_nm=d, nk=nkd, double=True,
                          transmission=(what == "polarized"))
    if what == "R":
        return [0.5 * (resp.R_s + resp.R_p)]
    ch = polarized_channels(resp)
    return [ch[k] for k in ("R_s", "R_p", "rr_re", "rr_im", "T_s", "T_p", "tt_re", "tt_im")]


def response_and_jacobian(params, x, wavelength_nm, cos_theta, what: str = "R", reverse: bool = False,
                          jacobian: bool = True):
    """Response of ``params.stack`` at parameters ``x`` and its derivatives.

    Parameters
    ----------
    params : StackParameters
    x : sequence of float
        Parameter vector (all of ``params.free``; scale and background do not act here).
    wavelength_nm, cos_theta : array_like, same shape (n,)
        Evaluation points [nm] and cos of the incidence angle in the incident medium.
    what : {"R", "polarized"}
        Unpolarized R, or the 8 polarized channels of the response table.
    reverse : bool
        The stack seen from its substrate (the table's back side).

    Returns
    -------
    values : (n, C) ndarray
    jac : (P, n, C) ndarray, d values / d x_j (zero for scale and background), or None
    """
    import drjit as dr
    F = _float64()
    wl = F(np.asarray(wavelength_nm, dtype=np.float64).ravel())
    cos = F(np.asarray(cos_theta, dtype=np.float64).ravel())
    n = dr.width(wl)
    active = [j for j, f in enumerate(params.free) if f not in STACK_FREE_EXCLUDED] if jacobian else []
    values, jac = None, np.zeros((len(params.free), n, 8 if what == "polarized" else 1)) if jacobian else None
    dr.eval()  # pending work of others must not merge into (and re-key) these kernels
    for j in active or [None]:
        xs = [dr.opaque(F, float(v)) for v in x]
        if j is not None:
            dr.enable_grad(xs[j])
        outs = [o + 0.0 * wl for o in _evaluate(params, xs, wl, cos, what, reverse)]
        grads = []
        if j is not None:
            dr.forward_from(xs[j])
            grads = [dr.grad(o) for o in outs]
        prim = [dr.detach(o) for o in outs] if values is None else []
        dr.eval(*prim, *grads)  # one kernel per pass
        if grads:
            jac[j] = np.stack([np.asarray(g, dtype=np.float64) for g in grads], axis=-1)
        if prim:
            values = np.stack([np.asarray(o, dtype=np.float64) for o in prim], axis=-1)
    return values, jac
