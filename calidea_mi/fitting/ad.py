"""Exact derivatives of a stack's response with respect to its free parameters: Dr.Jit
forward-mode AD through the transfer-matrix solver (:func:`calidea_mi.optics.drjit_backend.stack_response`),
one pass per parameter, float64 (LLVM).

Parameter values enter as ``dr.opaque`` scalars, so every iteration of a fit replays the same
kernels (no recompilation when the values change). Several segments (e.g. a model's front and
back tables) go through one call: each pass scatters its channels into one Dr.Jit buffer per
channel (allocated first: a scatter into a lazy or dirty buffer flushes the queue and splits the
kernel), copied into NumPy once per pass, channel-major. Measured alternatives, not taken: reverse
mode with one parameter copy per point gives every parameter's derivative in one pass, but in
Dr.Jit 1.5 its ~10,000-operation kernel was not keyed the same from one call to the next (an
~8 s LLVM compile on most calls); all tangents of one traced graph in one kernel ran no faster
and compiled 8 s (2 tangents) to 44 s (4 tangents) per new stack (measured again with the
buffers above: the same kernel time as two passes); float32 tangent passes (float64 primal)
gave NaN derivatives and re-keyed kernels. Where a dimpled gradient's time goes (paper stack,
2 stack parameters): each tangent pass runs a kernel of ~3.5x the primal's operations (7,072
vs 1,998 for the front table) and ~3x its time, so the response's gradient costs ~6 forward
responses; the path sums' gradient ~2.3 forward path sums.
"""
from __future__ import annotations

import numpy as np

from ..optics.cmath import DrComplex
from ..optics.drjit_backend import polarized_channels, stack_response

__all__ = ["response_and_jacobian", "segments_and_jacobian", "STACK_FREE_EXCLUDED"]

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
    values, jac = segments_and_jacobian(params, x, [(wavelength_nm, cos_theta, reverse)], what, jacobian)
    return values.T, (None if jac is None else np.swapaxes(jac, 1, 2))


def segments_and_jacobian(params, x, segments, what: str = "R", jacobian: bool = True):
    """:func:`response_and_jacobian` of several segments ``(wavelength_nm, cos_theta, reverse)``,
    concatenated, channel-major: values (C, sum n) and jac (P, C, sum n) (or None); each pass
    writes per channel into one Dr.Jit buffer (one kernel per segment), copied once into NumPy."""
    import drjit as dr
    F = _float64()
    U = dr.uint32_array_t(F)
    C = 8 if what == "polarized" else 1
    pts = []
    for wl, cos, reverse in segments:
        wl, cos = (np.asarray(a, dtype=np.float64).ravel() for a in (wl, cos))
        pts.append((F(wl), F(cos), bool(reverse), len(wl)))
    total = sum(p[3] for p in pts)
    active = [j for j, f in enumerate(params.free) if f not in STACK_FREE_EXCLUDED] if jacobian else []
    jac = np.zeros((len(params.free), C, total)) if jacobian else None
    dr.eval()  # pending work of others must not merge into (and re-key) these kernels
    values = None
    for j in active or [None]:
        # per channel one buffer for the values (first pass) and one for the tangent, allocated
        # before the scatters (a scatter into a lazy or dirty buffer flushes the queue)
        value_bufs = [dr.zeros(F, total) for _ in range(C)] if values is None else []
        grad_bufs = [dr.zeros(F, total) for _ in range(C)] if j is not None else []
        dr.make_opaque(*value_bufs, *grad_bufs)
        offset = 0
        for wl, cos, reverse, n in pts:
            xs = [dr.opaque(F, float(v)) for v in x]
            if j is not None:
                dr.enable_grad(xs[j])
            outs = [o + 0.0 * wl for o in _evaluate(params, xs, wl, cos, what, reverse)]
            if j is not None:
                dr.forward_from(xs[j])
            idx = dr.opaque(U, offset) + dr.arange(U, n)
            for c, o in enumerate(outs):
                if value_bufs:
                    dr.scatter(value_bufs[c], dr.detach(o), idx)
                if grad_bufs:
                    dr.scatter(grad_bufs[c], dr.grad(o), idx)
            dr.eval(*value_bufs, *grad_bufs)  # one kernel per segment and pass
            offset += n
        if value_bufs:
            values = np.stack([np.asarray(b) for b in value_bufs])
        if grad_bufs:
            np.stack([np.asarray(b) for b in grad_bufs], out=jac[j])
    return values, jac
