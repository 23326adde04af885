"""Dr.Jit evaluation of a stack: the kernel the Mitsuba plugins trace, and the NumPy-facing
``backend="drjit"`` path of :class:`~calidea_mi.optics.Stack`.

The formulation is :func:`calidea_mi.optics.solver.solve`, run on :class:`DrComplex` values, so
it works for any Dr.Jit float type (``Float``, ``Float64``, AD or not, LLVM or CUDA) and for
Mitsuba ``Spectrum`` arrays whose lanes are the wavelengths of one path.
"""
from __future__ import annotations

import functools
import gc
from typing import Any, Sequence

import numpy as np

from ..jit_arrays import to_jit
from .cmath import DrComplex, DrJitOps
from .solver import Response, solve

__all__ = ["stack_response", "stack_response_loop", "evaluate_numpy"]

TWO_PI = 2.0 * np.pi


def _eps(nk: DrComplex) -> DrComplex:
    return nk * nk


def stack_response(stack, wavelength_nm, cos_theta, *, thickness_nm: Sequence | None = None,
                   nk: dict[int, DrComplex] | None = None, transmission: bool = True,
                   double: bool = False) -> Response:
    """Amplitudes of ``stack`` as Dr.Jit values (fields of :class:`Response` are
    :class:`DrComplex` for amplitudes, Dr.Jit arrays for powers).

    Parameters
    ----------
    stack : Stack
        Layers and media; the incident medium must be non-absorbing.
    wavelength_nm : Dr.Jit array
        Vacuum wavelengths [nm] (``Float``, ``Float64`` or a Mitsuba ``Spectrum``).
    cos_theta : Dr.Jit array
        Cosine of the incidence angle in the incident medium, clamped to [0, 1] here.
    thickness_nm : sequence, optional
        Per-layer thicknesses [nm] replacing the stack's (Dr.Jit values to differentiate).
    nk : dict, optional
        ``{layer index: DrComplex(n, k)}`` replacing those layers' indices (differentiable);
        the keys ``"incident"`` and ``"substrate"`` replace the outer media.
    transmission : bool
        Also compute t and T (False skips that work, e.g. for an absorbing substrate).
    double : bool
        Chooses the series thresholds of the small-argument expansions (float64 inputs).
    """
    import drjit as dr

    nk = nk or {}
    ops = DrJitOps(double)
    cache: dict[int, DrComplex] = {}

    def eps_of(material) -> DrComplex:
        if id(material) not in cache:
            cache[id(material)] = _eps(material.nk_drjit(wavelength_nm))
        return cache[id(material)]

    eps_layers = [_eps(nk[i]) if i in nk else eps_of(layer.material)
                  for i, layer in enumerate(stack.layers)]
    d_layers = list(thickness_nm) if thickness_nm is not None else [l.thickness_nm for l in stack.layers]
    if len(d_layers) != len(eps_layers):
        raise ValueError(f"thickness_nm has {len(d_layers)} entries for {len(eps_layers)} layers")
    n0 = nk["incident"].re if "incident" in nk else stack.incident.nk_drjit(wavelength_nm).re
    eps_sub = _eps(nk["substrate"]) if "substrate" in nk else eps_of(stack.substrate)
    cos0 = dr.clip(cos_theta, 0.0, 1.0)
    k0 = TWO_PI / wavelength_nm
    return solve(ops, k0, n0, cos0, eps_layers, d_layers, eps_sub, transmission)


#: What a NumPy-facing evaluation returns: amplitudes and powers, or powers only.
OUTPUTS = {"all": ("r_s", "r_p", "t_s", "t_p", "R_s", "R_p", "T_s", "T_p"),
           "RT": ("R_s", "R_p", "T_s", "T_p"),
           "R": ("R_s", "R_p"),
           # the smooth quantities a Mueller matrix is built from (see polarized_channels)
           "channels": ("R_s", "R_p", "rr_re", "rr_im", "T_s", "T_p", "tt_re", "tt_im")}


def polarized_channels(resp: Response) -> dict:
    """R_s, R_p, conj(r_s) r_p, T_s, T_p and conj(t_s) t_p f (f = T / |t|^2, the power factor
    of the outer media) from a Dr.Jit :class:`Response`: smooth in angle and wavelength, unlike
    the phases themselves, and all a reflection or transmission Mueller matrix needs."""
    import drjit as dr
    rr = resp.r_s.conj() * resp.r_p
    tt = resp.t_s.conj() * resp.t_p
    ts2 = resp.t_s.re * resp.t_s.re + resp.t_s.im * resp.t_s.im
    tp2 = resp.t_p.re * resp.t_p.re + resp.t_p.im * resp.t_p.im
    prod = ts2 * tp2
    f = dr.select(prod > 0, dr.safe_sqrt(resp.T_s * resp.T_p / dr.select(prod > 0, prod, 1.0)), 0.0)
    return {"R_s": resp.R_s, "R_p": resp.R_p, "rr_re": rr.re, "rr_im": rr.im,
            "T_s": resp.T_s, "T_p": resp.T_p, "tt_re": tt.re * f, "tt_im": tt.im * f}


#: Above this many layers a non-differentiable evaluation runs the recursion as one symbolic
#: loop over the layers: an unrolled kernel grows with the layer count (LLVM compiles a
#: 200-layer one in ~10 s, a 1000-layer one not within 10 min).
LOOP_LAYERS = 8


@functools.lru_cache(maxsize=64)
def _frozen_kernel(stack, double: bool, what: str):
    """A ``dr.freeze``-recorded kernel for one (immutable) stack: replays without re-tracing."""
    import drjit as dr

    fields = OUTPUTS[what]

    # deep stacks: the symbolic loop, one kernel whatever the depth (float64 ones had been
    # unrolled: 400 layers took 9 s to compile, 2000 over a minute, 1e5 crashed the process)
    respond = stack_response_loop if len(stack.layers) > LOOP_LAYERS else stack_response

    def kernel(wl, cos0):
        resp = respond(stack, wl, cos0, double=double, transmission=(what != "R"))
        source = polarized_channels(resp) if what == "channels" else {f: getattr(resp, f) for f in fields}
        out = []
        for f in fields:
            z = source[f]
            out += [z.re, z.im] if isinstance(z, DrComplex) else [z]
        zero = 0.0 * wl  # literal results (e.g. an empty stack) become arrays of the input size
        return tuple(x + zero for x in out)

    # dr.freeze records kernel launches and replays them without re-tracing Python; a material
    # with uploaded tables (Tabulated) would be a non-input variable of the recording, so such
    # stacks are traced on every call instead.
    # The symbolic loop (many layers) is traced in a moment and compiles once: not frozen.
    media = [stack.incident, stack.substrate] + [l.material for l in stack.layers]
    freeze = respond is stack_response and all(m.freezable for m in media)
    return dr.freeze(kernel) if freeze else kernel


def evaluate_numpy(stack, wl: np.ndarray, ang: np.ndarray, double: bool, what: str = "all") -> dict:
    """NumPy in, NumPy out, through a Dr.Jit LLVM kernel in float32 or float64.

    Returns ``{field: array}`` for the fields of ``OUTPUTS[what]`` (complex for amplitudes).
    """
    import drjit as dr
    from .._llvm import check_llvm
    check_llvm(strict=True)
    from drjit.llvm import Float, Float64

    shape = np.broadcast_shapes(wl.shape, ang.shape)
    stack.incident_index(wl)  # refuses an absorbing incident medium
    for m in {id(l.material): l.material for l in stack.layers}.values():
        m.nk(wl)                   # range checks happen here, outside the kernel
    stack.substrate.nk(wl)
    dtype = np.float64 if double else np.float32
    FloatT = Float64 if double else Float
    for m in [stack.incident, stack.substrate] + [l.material for l in stack.layers]:
        m.prepare_drjit(FloatT)
    cos0 = np.where(ang >= 90.0, 0.0, np.cos(np.deg2rad(ang))).astype(dtype)
    # aligned: the buffer's alignment is part of the kernel's key (see jit_arrays)
    wl_in = to_jit(FloatT, np.broadcast_to(wl, shape), dtype)
    cos_in = to_jit(FloatT, np.broadcast_to(cos0, shape), dtype)
    # a garbage collection while dr.freeze records (one freeing Dr.Jit variables of unrelated
    # objects in reference cycles) aborts the process: none during the call
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        out = iter(_frozen_kernel(stack, double, what)(wl_in, cos_in))
    finally:
        if gc_was_enabled:
            gc.enable()
    result = {}
    for f in OUTPUTS[what]:
        re = np.asarray(next(out)).reshape(shape)
        result[f] = re + 1j * np.asarray(next(out)).reshape(shape) if f in ("r_s", "r_p", "t_s", "t_p") else re
    return result


def stack_response_loop(stack, wavelength_nm, cos_theta, *, transmission: bool = True,
                        double: bool = False) -> Response:
    """:func:`stack_response` as one symbolic Dr.Jit loop over the layers (the same
    :func:`calidea_mi.optics.solver.layer_step`), so that the kernel's size does not grow with
    the number of layers: a 1000-layer stack unrolled is a kernel of 3 million variables that
    LLVM compiles for many minutes. Layers are read by gathers (thickness and which material);
    the materials' permittivities are computed once, before the loop. Not differentiable
    (use :func:`stack_response` for gradients); ``double`` as in :func:`stack_response`."""
    import drjit as dr

    from .solver import finish, layer_step, start

    if not stack.layers:
        return stack_response(stack, wavelength_nm, cos_theta, transmission=transmission, double=double)
    ops = DrJitOps(double)
    k0 = TWO_PI / wavelength_nm
    S = type(k0)
    Float = dr.leaf_t(k0) if dr.depth_v(k0) > 1 else S
    UInt = dr.uint32_array_t(Float)
    width = max(dr.width(k0), dr.width(cos_theta))
    mats = list({id(l.material): l.material for l in stack.layers}.values())
    # (as arrays of the loop's float type: a constant material's Python numbers went through
    # dr.select as float32, and float64 runs erred by 1.5e-7, 7.5e-5 with a 1-mm layer)
    eps_m = [DrComplex(S(e.re) + dr.zeros(S, width), S(e.im) + dr.zeros(S, width))
             for e in (_eps(m.nk_drjit(wavelength_nm)) for m in mats)]
    ids = {id(m): j for j, m in enumerate(mats)}
    order = stack.layers[::-1]                    # the recursion runs from the substrate up
    d_arr = Float([l.thickness_nm for l in order])
    m_arr = UInt([ids[id(l.material)] for l in order])
    n0 = stack.incident.nk_drjit(wavelength_nm).re
    eps_sub = _eps(stack.substrate.nk_drjit(wavelength_nm))
    eps0, q0sq, ys0, yp0, state = start(ops, n0, dr.clip(cos_theta, 0.0, 1.0), eps_sub)
    zero = dr.zeros(S, width)
    flat = [zero + S(part) for z in state for part in ((z.re, z.im) if isinstance(z, DrComplex) else (z, 0.0))]

    def body(i, *parts):
        cur = tuple(DrComplex(parts[2 * j], parts[2 * j + 1]) for j in range(6))
        d = dr.gather(Float, d_arr, i)
        mid = dr.gather(UInt, m_arr, i)
        eps = eps_m[-1]
        for j in range(len(mats) - 2, -1, -1):
            eps = ops.select(mid == j, eps_m[j], eps)
        new = layer_step(ops, k0, eps0, q0sq, eps, d, cur, transmission)
        return (i + 1, *[zero + S(part) for z in new for part in (z.re, z.im)])

    out = dr.while_loop((dr.zeros(UInt, width), *flat), lambda i, *_: i < len(order), body,
                        label="calidea_mi.layer_recursion")
    final = tuple(DrComplex(out[1 + 2 * j], out[2 + 2 * j]) for j in range(6))
    return finish(ops, n0, ys0, yp0, eps_sub, final, transmission)
