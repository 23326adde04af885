"""Exact derivatives of a stack's response with respect to all free parameters in one pass:
the adjoint of the transfer-matrix recursion (:mod:`calidea_mi.optics.adjoint`: one forward
and one backward sweep give every layer's d/d thickness and d/d eps), chained to the parameters
through the Jacobian of :meth:`StackParameters.layer_values` (exact, small: per layer and
parameter), in Dr.Jit float64 (LLVM).

Values and every parameter's derivatives come out of one kernel per segment, whatever the number
of parameters. Layer values and chain coefficients are read from one uploaded array, so every
iteration of a fit replays the same kernels (no recompilation when the values change). Several
segments (e.g. a model's front and back tables) go through one call: each scatters its channels
into one Dr.Jit buffer per output (allocated first: a scatter into a lazy or dirty buffer flushes
the queue and splits the kernel), copied into NumPy once, channel-major.
Measured (benchmarks/bench_fit.py, dimpled 15-degree fit, 2 stack parameters): the response's
gradient costs ~2.2 responses, the whole gradient (with the path sums' tangents) ~2.1-2.6
forward passes (3.95 before). Replaced: Dr.Jit forward-mode AD, one tangent pass per parameter,
each tangent kernel ~3.5x the primal's operations; Dr.Jit 1.5's reverse mode re-keyed its
kernel on most calls (an ~8 s compile each).
"""
from __future__ import annotations

import numpy as np

from ..optics.adjoint import channel_derivatives, sweep
from ..optics.cmath import DrComplex, DrJitOps
from ..optics.drjit_backend import polarized_channels
from ..optics.solver import solve

__all__ = ["response_and_jacobian", "segments_and_jacobian", "STACK_FREE_EXCLUDED"]

#: parameters that do not change the stack (applied to the spectrum by the models)
STACK_FREE_EXCLUDED = ("scale", "background")
CHANNELS = ("R_s", "R_p", "rr_re", "rr_im", "T_s", "T_p", "tt_re", "tt_im")


def _float64():
    from .._llvm import check_llvm
    check_llvm(strict=True)
    from drjit.llvm.ad import Float64
    return Float64


def _scalars(params, x, active, order):
    """The numbers a segment's kernel reads, for its layers ``order`` (its layer -> params'
    layer): thicknesses [nm], {layer: (n, k)} of the free indices, and per active parameter
    [(layer, d thickness / dx)] and [(layer, d eps / dx)] (eps = N^2: d eps = 2 N (dn + i dk))."""
    d, nk, _, _ = params.layer_values([float(v) for v in x])
    jd, jnk = params.layer_jacobian(x)
    coef_d, coef_eps = [], []
    for j in active:
        coef_d.append([(s, jd[i, j]) for s, i in enumerate(order) if jd[i, j] != 0])
        ce = [(s, 2.0 * complex(*nk[i]) * complex(jnk[i][0][j], jnk[i][1][j])) for s, i in enumerate(order) if i in jnk]
        coef_eps.append([(s, c) for s, c in ce if c != 0])
    return [d[i] for i in order], {s: nk[i] for s, i in enumerate(order) if i in nk}, coef_d, coef_eps


def _segment(params, x, wl, cos, what: str, reverse: bool, active):
    """Dr.Jit values (list of C arrays) of one side of the stack at ``x``, and per active
    parameter the list of their derivatives (one graph: the adjoint sweep)."""
    import drjit as dr
    F = type(wl)
    U = dr.uint32_array_t(F)
    stack = params.stack.reversed() if reverse else params.stack
    N = len(stack.layers)
    d, nk, coef_d, coef_eps = _scalars(params, x, active, list(range(N))[::-1] if reverse else list(range(N)))
    # every number the kernel reads from one uploaded array (not literals: the kernel stays the
    # same for other values; one upload, not one per scalar)
    numbers = list(d) + [v for nk_i in nk.values() for v in nk_i] + [c for cd in coef_d for _, c in cd]
    numbers += [part for ce in coef_eps for _, c in ce for part in (c.real, c.imag)]
    table, at = F(np.array(numbers, dtype=np.float64)), iter(range(len(numbers)))

    def read():
        return dr.gather(F, table, U(next(at)))

    d_layers = [read() for _ in d]
    nk_dr = {s: DrComplex(read(), read()) for s in nk}
    coef_d = [[(s, read()) for s, _ in cd] for cd in coef_d]
    coef_eps = [[(s, DrComplex(read(), read())) for s, _ in ce] for ce in coef_eps]
    cache = {}

    def eps_of(material):
        if id(material) not in cache:
            z = material.nk_drjit(wl)
            cache[id(material)] = z * z
        return cache[id(material)]

    eps_layers = [nk_dr[s] * nk_dr[s] if s in nk_dr else eps_of(layer.material) for s, layer in enumerate(stack.layers)]
    args = (2.0 * np.pi / wl, stack.incident.nk_drjit(wl).re, dr.clip(cos, 0.0, 1.0), eps_layers, d_layers,
            eps_of(stack.substrate))
    ops, polarized = DrJitOps(True), what == "polarized"
    resp, der = sweep(ops, *args, transmission=polarized) if active else (solve(ops, *args, transmission=polarized), None)
    if polarized:
        ch = polarized_channels(resp)
        values = [ch[k] for k in CHANNELS]
    else:
        values = [0.5 * (resp.R_s + resp.R_p)]
    if not active:
        return values, []
    tt = (values[6], values[7]) if polarized else None
    return values, channel_derivatives(resp, der, coef_d, coef_eps, tt)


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
    concatenated, channel-major: values (C, sum n) and jac (P, C, sum n) (or None); values and
    all derivatives of a segment in one kernel, written per output into one Dr.Jit buffer."""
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
    dr.eval()  # pending work of others must not merge into (and re-key) these kernels
    # one buffer per output, allocated before the scatters (a scatter into a lazy or dirty
    # buffer flushes the queue)
    bufs = [dr.zeros(F, total) for _ in range(C * (1 + len(active)))]
    dr.make_opaque(*bufs)
    offset = 0
    for wl, cos, reverse, n in pts:
        values, derivs = _segment(params, x, wl, cos, what, reverse, active)
        idx = dr.opaque(U, offset) + dr.arange(U, n)
        outs = values + [g for per_param in derivs for g in per_param]
        for buf, o in zip(bufs, outs):
            dr.scatter(buf, o + 0.0 * wl, idx)
        dr.eval(*bufs)  # one kernel per segment
        offset += n
    arr = np.stack([np.asarray(b) for b in bufs]).reshape(1 + len(active), C, total)
    if not jacobian:
        return arr[0], None
    jac = np.zeros((len(params.free), C, total))
    jac[active] = arr[1:]
    return arr[0], jac
