"""Precomputed multilayer response on a (wavelength, cos theta) grid: the one response table of
calidea_mi, used by the plugins (spectral, RGB) and by the forward engine.

For stacks that are uniform over a surface, one exact float64 solve per grid node up front
replaces the layer recursion in the render kernel by lookups. A table holds one or more stacks
(e.g. a stack seen from its front and from its substrate), each on the same grid:

* the **cos theta** axis (incident medium) is linearly interpolated on nodes uniform in a
  coordinate u in [0, 1] (:func:`grid_cell` + :func:`lerp`, written once for NumPy and Dr.Jit):
  ``axis="cos"`` (default) u = cos theta; ``axis="critical"`` (incidence from the denser
  medium, e.g. a stack seen from its substrate) the coordinate of :class:`CriticalAxis`, in
  which the response has no kink at the critical angle;
* the **wavelength** axis is either a uniform grid, interpolated too (the plugins: any
  wavelength Mitsuba samples), or a list of nodes looked up by index (the forward engine's
  quadrature nodes; the RGB channels of :meth:`ResponseTable.weighted`).

The default grid (0.25 nm x 512) keeps the interpolation error of the paper's stack below 1e-4
in R (measured 4.2e-5 max, 5.6e-6 rms over Mitsuba's spectral range and all angles). Nodes
uniform in wavenumber (``wavelength_axis="wavenumber"``, the plugins' tables) keep the same
0.25 nm step at 360 nm with 817 nodes instead of 1881; :meth:`ResponseTable.quantize` stores
16-bit values (the plugins: half the memory again, the error measured after rounding). A table is
never trusted blindly: :meth:`ResponseTable.max_errors` measures it against the exact recursion
for each stack, :meth:`ResponseTable.pilot_error` estimates it before a table is built (so a
caller can choose the grid, as the forward engine does), and the callers fall back to the exact recursion for a stack whose table cannot meet the bound.

Channels (per grid node):

* ``unpolarized``: R, T (means of s and p).
* ``polarized``: R_s, R_p, Re(r_s* r_p), Im(r_s* r_p), T_s, T_p, Re(t_s* t_p) f, Im(t_s* t_p) f,
  with f = T / |t|^2 the power factor, so that the transmission Mueller matrix is built from
  smooth quantities (phases themselves wrap and would interpolate badly); see
  :mod:`calidea_mi.optics.polarization`.
* ``reciprocal`` (lossless layers between non-dispersive media, the substrate denser): both
  sides of the stack in 8 channels on the incident side's angles. By reciprocity and energy
  conservation the substrate side, at the Snell-conjugate angle, has the same R_s, R_p,
  T = 1 - R and (t_s* t_p) f; only r_s* r_p differs: R_s, R_p, rr_re, rr_im, tt_re, tt_im and
  rrb_re, rrb_im (r_s* r_p of the reversed stack).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..jit_arrays import to_jit
from ..spectral import MITSUBA_RANGE_NM
from .drjit_backend import LOOP_LAYERS
from .stack import Stack

__all__ = ["ResponseTable", "CriticalAxis", "conjugate_cos", "snell_cos_squared", "critical_ratio", "cos_squared_minus", "CHANNELS", "TABLE_TOLERANCE", "grid_cell", "lerp"]

CHANNELS = {
    "unpolarized": ("R", "T"),
    "polarized": ("R_s", "R_p", "rr_re", "rr_im", "T_s", "T_p", "tt_re", "tt_im"),
    "reciprocal": ("R_s", "R_p", "rr_re", "rr_im", "tt_re", "tt_im", "rrb_re", "rrb_im"),
}

#: A table is used only where its measured max interpolation error (any channel) is below this.
TABLE_TOLERANCE = 1e-4

#: Range of each channel (|r_s* r_p| <= sqrt(R_s R_p) <= 1, likewise the transmitted term):
#: the span of the 16-bit fixed-point grid of a :meth:`ResponseTable.quantize` d table.
CHANNEL_RANGES = {"R": (0.0, 1.0), "T": (0.0, 1.0), "R_s": (0.0, 1.0), "R_p": (0.0, 1.0),
                  "rr_re": (-1.0, 1.0), "rr_im": (-1.0, 1.0), "T_s": (0.0, 1.0), "T_p": (0.0, 1.0),
                  "tt_re": (-1.0, 1.0), "tt_im": (-1.0, 1.0), "rrb_re": (-1.0, 1.0), "rrb_im": (-1.0, 1.0)}
#: Steps of the fixed-point grid over a channel's range (16-bit codes).
QUANT_STEPS = 65535


def _is_drjit(x) -> bool:
    return type(x).__module__.startswith("drjit")


def grid_cell(x, n: int, lo: float = 0.0, hi: float = 1.0):
    """Cell ``i`` in [0, n - 2] and weight ``w`` in [0, 1] of ``x`` (clamped to [lo, hi]) on the
    uniform grid of ``n`` nodes over [lo, hi]: the value there is ``lerp(v[i], v[i + 1], w)``.
    NumPy arrays or Dr.Jit arrays (then ``i`` is a ``UInt32`` array)."""
    scale = (n - 1) / (hi - lo)
    if _is_drjit(x):
        import drjit as dr
        t = (dr.clip(x, lo, hi) - lo) * scale
        i = dr.minimum(dr.uint32_array_t(type(t))(t), n - 2)
        return i, t - type(t)(i)
    t = (np.clip(np.asarray(x, dtype=np.float64), lo, hi) - lo) * scale
    i = np.minimum(t.astype(np.int64), n - 2)
    return i, t - i


def _picked(values, indices) -> list:
    """The entries ``indices`` of ``values``."""
    return [values[k] for k in indices]


def _nodes(values_at, node, w, u=None) -> list:
    """The values (``values_at(node)``, a list) lerped between ``node`` and ``node + 1`` with
    weight ``w``; with a uniform sample ``u``: those of node + 1 where u < w, else of node
    (stochastic interpolation: the same mean, one gather instead of two)."""
    if u is None:
        return [lerp(a, b, w) for a, b in zip(values_at(node), values_at(node + 1))]
    import drjit as dr
    return values_at(dr.select(u < w, node + 1, node))


def lerp(a, b, w):
    """a (1 - w) + b w, for NumPy and Dr.Jit values alike."""
    return a + (b - a) * w


def cos_squared_minus(cos_theta, cos_critical: float):
    """cos^2 - cos_critical^2 = (kz_t / n_i)^2, accurate near the critical angle in float32
    too: as (cos - c_hi - c_lo) (cos + cos_critical), c_hi + c_lo = cos_critical with c_hi a
    float32 (cos - c_hi is then exact), where 1 - ratio^2 sin^2 would lose all its digits
    (an error of 1e-7 there is 3e-4 in kz_t, 1e-3 in T)."""
    hi = float(np.float32(cos_critical))
    return ((cos_theta - hi) - (cos_critical - hi)) * (cos_theta + cos_critical)


#: Share of a :class:`CriticalAxis`' nodes beyond the critical angle.
TIR_SHARE = 0.1


class CriticalAxis:
    """The cos theta axis of a table for light incident from the denser medium (index ratio
    ``ratio`` = n_exit / n_incident < 1): nodes uniform in a coordinate u in [0, 1] in which the
    response is smooth on both sides of the critical angle, with a node on it.

    The response of a planar stack is an analytic function of the normal wavevectors of its
    two semi-infinite media, kz_i = n_i cos theta (incident) and kz_t (exit), and of the
    layers' kz only through kz^2; in cos theta it has a square-root kink where kz_t = 0 (the
    critical angle, cos_c = sqrt(1 - ratio^2)). So:

    * below the critical angle (cos theta >= cos_c, light gets out) u runs linearly in
      cos theta_t = kz_t / n_t, the cosine in the exit medium, from u_c to 1;
    * beyond it (total reflection, kz_t = i |kz_t|) (kz_i, |kz_t|) lies on a circle of radius
      n_i cos_c, and u runs linearly in its angle phi = atan2(|kz_t|, kz_i), from u_c
      (phi = 0, the critical angle) down to 0 (phi = pi / 2, grazing).

    ``tir_share`` of the nodes lie beyond the critical angle, the node at the critical angle
    has index ``node`` (u_c = node / (n - 1)). Light that gets out sees a smooth response (512
    nodes, 10 % beyond: 5e-5 max in cos for the paper's stack seen from its substrate, order
    2); beyond the critical angle a stack with layers denser than the exit medium guides
    modes (frustrated total reflection): R = 1 but the phase of conj(r_s) r_p turns by 2 pi
    over a few 1e-3 in cos, which no affordable table resolves (0.4 error at 1024 nodes).
    :meth:`ResponseTable.max_error` with ``cos_range`` measures each part on its own.
    """

    def __init__(self, ratio: float, n_nodes: int, tir_share: float = TIR_SHARE):
        if not (0.0 < ratio < 1.0):
            raise ValueError(f"CriticalAxis needs an index ratio n_exit / n_incident in (0, 1), got {ratio!r}")
        if n_nodes < 3:
            raise ValueError(f"a CriticalAxis needs >= 3 cos nodes, got {n_nodes!r}")
        self.ratio = float(ratio)
        self.cos_critical = math.sqrt(1.0 - self.ratio ** 2)
        self.node = min(max(int(round(tir_share * (n_nodes - 1))), 1), n_nodes - 2)
        self.u_critical = self.node / (n_nodes - 1)

    def coordinate(self, cos_theta):
        """u of ``cos_theta`` (incident medium, NumPy or Dr.Jit, clipped to [0, 1])."""
        uc = self.u_critical
        if _is_drjit(cos_theta):
            import drjit as dr
            c = dr.clip(cos_theta, 0.0, 1.0)
            q = cos_squared_minus(c, self.cos_critical)       # (kz_t / n_i)^2
            out = uc + (1.0 - uc) / self.ratio * dr.safe_sqrt(q)
            tir = uc - uc * (2.0 / math.pi) * dr.atan2(dr.safe_sqrt(-q), c)
            return dr.select(q >= 0, out, tir)
        c = np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0)
        q = cos_squared_minus(c, self.cos_critical)
        return np.where(q >= 0, uc + (1.0 - uc) / self.ratio * np.sqrt(np.maximum(q, 0.0)),
                        uc * (1.0 - (2.0 / math.pi) * np.arctan2(np.sqrt(np.maximum(-q, 0.0)), c)))

    def cos_theta(self, u) -> np.ndarray:
        """cos theta (incident medium) at coordinate ``u`` (NumPy): the inverse of :meth:`coordinate`."""
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        uc = self.u_critical
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_t = (u - uc) / (1.0 - uc)
            out = np.sqrt(1.0 - self.ratio ** 2 * (1.0 - cos_t ** 2))
            tir = self.cos_critical * np.cos((1.0 - u / uc) * (math.pi / 2))
        return np.clip(np.where(u >= uc, out, tir), 0.0, 1.0)

def critical_ratio(stacks) -> float | None:
    """n_substrate / n_incident common to ``stacks`` where it is below 1 (both media
    non-dispersive, the substrate lossless): the ``ratio`` of their :class:`CriticalAxis`;
    None where they have no (common) critical angle."""
    ratios = set()
    for s in stacks:
        if not (s.incident.is_constant() and s.substrate.is_constant()) or s.substrate.k != 0:
            return None
        ratios.add(s.substrate.n / s.incident.n)
    ratio = ratios.pop() if len(ratios) == 1 else None
    return ratio if ratio is not None and 0.0 < ratio < 1.0 else None


def _axis(stacks, axis: str, n_nodes: int) -> CriticalAxis | None:
    """The coordinate map of ``axis`` (None: u = cos theta); a one-line error if it cannot apply."""
    if axis == "cos":
        return None
    if axis != "critical":
        raise ValueError(f"axis must be 'cos' or 'critical', got {axis!r}")
    ratio = critical_ratio(stacks)
    if ratio is None:
        raise ValueError("axis='critical' needs stacks seen from a denser medium (one common ratio "
                         "n_substrate / n_incident < 1, non-dispersive media, lossless substrate)")
    return CriticalAxis(ratio, n_nodes)


def _channels_from_response(resp, mode: str) -> np.ndarray:
    if mode == "unpolarized":
        return np.stack([0.5 * (resp.R_s + resp.R_p), 0.5 * (resp.T_s + resp.T_p)], axis=-1)
    rr = np.conj(resp.r_s) * resp.r_p
    tt = np.conj(resp.t_s) * resp.t_p
    ts2 = np.abs(resp.t_s) ** 2
    tp2 = np.abs(resp.t_p) ** 2
    with np.errstate(all="ignore"):
        f = np.where((ts2 > 0) & (tp2 > 0), np.sqrt(resp.T_s * resp.T_p / np.maximum(ts2 * tp2, 1e-300)), 0.0)
    return np.stack([resp.R_s, resp.R_p, rr.real, rr.imag, resp.T_s, resp.T_p, (tt * f).real,
                     (tt * f).imag], axis=-1)


#: Points per Dr.Jit evaluation: the recorded kernel is reused for every chunk of this size
#: (a new size would record and compile it again: seconds for a few hundred layers).
EXACT_CHUNK = 2 ** 16


def snell_cos_squared(cos_theta, n_from: float, n_to: float):
    """cos^2 theta in the medium of index ``n_to`` of light at ``cos_theta`` in ``n_from``
    (Snell; <= 0 beyond the critical angle), NumPy or Dr.Jit: the one owner of that map. From
    the denser side through :func:`cos_squared_minus` (no float32 cancellation near the
    critical angle)."""
    ratio = n_from / n_to
    if ratio > 1:
        return ratio * ratio * cos_squared_minus(cos_theta, math.sqrt(1.0 - 1.0 / (ratio * ratio)))
    return 1.0 - ratio * ratio * (1.0 - cos_theta * cos_theta)


def conjugate_cos(stack: Stack, cos_theta):
    """cos theta in the substrate of light at ``cos_theta`` in the incident medium (Snell;
    non-dispersive media, the substrate denser)."""
    return np.sqrt(snell_cos_squared(np.asarray(cos_theta), stack.incident.n, stack.substrate.n))


def exact_channels(stack: Stack, wavelength_nm, cos_theta, mode: str) -> np.ndarray:
    """The table's channels computed by the exact recursion (float64), shape broadcast + (n_ch,).
    Through Dr.Jit's LLVM kernel when it is usable (~30x faster than NumPy), else NumPy."""
    if mode == "reciprocal":
        front = exact_channels(stack, wavelength_nm, cos_theta, "polarized")
        cos_back = conjugate_cos(stack, np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0))
        back = exact_channels(stack.reversed(), wavelength_nm, cos_back, "polarized")
        return np.concatenate([front[..., [0, 1, 2, 3, 6, 7]], back[..., 2:4]], axis=-1)
    from .._llvm import llvm_problem
    wl, c = np.broadcast_arrays(np.asarray(wavelength_nm, dtype=np.float64),
                                np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0))
    angles = np.degrees(np.arccos(c))
    if llvm_problem() is not None or len(stack.layers) > LOOP_LAYERS:
        # NumPy float64 for deep stacks (NumPy runs 65536 points x 1000 layers in ~10 s here; the
        # Dr.Jit layer loop would serve too, now that it runs in float64: not measured here)
        return _channels_from_response(stack.amplitudes(wl, angles), mode)
    from .drjit_backend import evaluate_numpy
    names = CHANNELS["polarized"]
    flat_wl, flat_ang = wl.ravel(), angles.ravel()
    size = flat_wl.size
    chunk = 2 ** 12 if size <= 2 ** 12 else EXACT_CHUNK       # two recorded sizes per stack
    out = np.empty((size, len(names)))
    for start in range(0, size, chunk):
        n = min(chunk, size - start)
        pad = np.full(chunk, flat_wl[start]), np.zeros(chunk)
        pad[0][:n], pad[1][:n] = flat_wl[start:start + n], flat_ang[start:start + n]
        res = evaluate_numpy(stack, pad[0], pad[1], double=True, what="channels")
        out[start:start + n] = np.stack([res[ch][:n] for ch in names], axis=-1)
    out = out.reshape(wl.shape + (len(names),))
    if mode == "unpolarized":
        return np.stack([0.5 * (out[..., 0] + out[..., 1]), 0.5 * (out[..., 4] + out[..., 5])], axis=-1)
    return out


def _check_settings(mode, wavelength_range_nm, wavelength_step_nm, cos_samples):
    if mode not in CHANNELS:
        raise ValueError(f"mode must be one of {tuple(CHANNELS)}, got {mode!r}")
    lo, hi = (float(x) for x in wavelength_range_nm)
    if not (0 < lo < hi) or not np.isfinite(hi):
        raise ValueError(f"wavelength_range_nm must be (lo, hi) with 0 < lo < hi, got {wavelength_range_nm!r}")
    if not (wavelength_step_nm > 0):
        raise ValueError(f"wavelength_step_nm must be > 0, got {wavelength_step_nm!r}")
    if isinstance(cos_samples, bool) or not isinstance(cos_samples, (int, np.integer)) or cos_samples < 2:
        raise ValueError(f"cos_samples must be an integer >= 2, got {cos_samples!r}")
    return lo, hi


class ResponseTable:
    """The response of one or more stacks sampled on a common grid.

    Parameters
    ----------
    stacks : Stack or sequence of Stack
        The multilayers, each seen from its incident medium; table ``t`` is ``stacks[t]``.
    skip : set of int
        Table ids not computed (zeros): stacks the caller evaluates exactly.
    wavelength_range_nm : (float, float)
        Covered wavelengths [nm] of the uniform grid (default Mitsuba's spectral range).
    wavelength_step_nm : float
        Grid step in wavelength [nm].
    cos_samples : int
        Number of grid nodes in cos(theta) over [0, 1].
    mode : {"unpolarized", "polarized", "reciprocal"}
        Which channels to store (see the module docstring).
    wavelength_nodes_nm : array_like, optional
        Instead of the uniform grid: wavelengths [nm] looked up by node index, not interpolated.
    axis : {"cos", "critical"}
        Nodes uniform in cos theta, or in the :class:`CriticalAxis` coordinate (stacks seen from
        the denser medium: no interpolation kink at the critical angle).
    wavelength_axis : {"wavelength", "wavenumber"}
        Uniform grid nodes uniform in wavelength, or in wavenumber 1 / lambda with
        ``wavelength_step_nm`` the step at the shortest wavelength: interference fringes are
        periodic in 1 / lambda, so the error is about even over the range with fewer nodes
        (360-830 nm: 2.3x fewer).
    """

    def __init__(self, stacks: Stack | Sequence[Stack], wavelength_range_nm=MITSUBA_RANGE_NM,
                 wavelength_step_nm: float = 0.25, cos_samples: int = 512, mode: str = "unpolarized", *,
                 wavelength_nodes_nm=None, skip=(), axis: str = "cos", wavelength_axis: str = "wavelength"):
        lo, hi = _check_settings(mode, wavelength_range_nm, wavelength_step_nm, cos_samples)
        if wavelength_axis not in ("wavelength", "wavenumber"):
            raise ValueError(f"wavelength_axis must be 'wavelength' or 'wavenumber', got {wavelength_axis!r}")
        #: uniform grid nodes uniform in 1 / lambda (else in lambda)
        self.wavenumber = wavelength_axis == "wavenumber" and wavelength_nodes_nm is None
        self.stacks = [stacks] if isinstance(stacks, Stack) else list(stacks)
        if not self.stacks or not all(isinstance(s, Stack) for s in self.stacks):
            raise TypeError("stacks must be a Stack or a non-empty sequence of Stack")
        self.mode = mode
        self.interpolated = wavelength_nodes_nm is None
        if self.wavenumber:
            n = int(np.ceil(lo * (1.0 - lo / hi) / wavelength_step_nm)) + 1
            self.wavelength_nm = 1.0 / np.linspace(1.0 / lo, 1.0 / hi, n)
            self.wavelength_nm[[0, -1]] = lo, hi
        elif self.interpolated:
            self.wavelength_nm = np.linspace(lo, hi, int(np.ceil((hi - lo) / wavelength_step_nm)) + 1)
        else:
            self.wavelength_nm = np.asarray(wavelength_nodes_nm, dtype=np.float64).ravel()
            if self.wavelength_nm.size < 1 or not np.all(self.wavelength_nm > 0):
                raise ValueError("wavelength_nodes_nm must be one or more positive wavelengths [nm]")
        mapping = _axis(self.stacks, axis, int(cos_samples))
        #: per table, the coordinate map of its cos axis (None: nodes uniform in cos theta)
        self.axes = [mapping] * len(self.stacks)
        u = np.linspace(0.0, 1.0, int(cos_samples))
        #: cos theta (incident medium) at the nodes (per table, (n_tables, n_cos), for a
        #: :meth:`joined` table whose tables have different axes)
        self.cos_theta = u if mapping is None else mapping.cos_theta(u)
        #: float64 values, shape (n_tables, n_wavelengths, n_cos, n_channels)
        shape = (len(self.wavelength_nm), len(self.cos_theta), len(CHANNELS[mode]))
        self.values = np.stack([np.zeros(shape) if t in skip else
                                exact_channels(s, self.wavelength_nm[:, None], self.cos_theta[None, :], mode)
                                for t, s in enumerate(self.stacks)])
        #: table ids left empty (their stacks are evaluated exactly by the caller)
        self.skipped = frozenset(skip)
        self.weights = None
        #: values rounded to the 16-bit grid (:meth:`quantize`): Dr.Jit gathers packed words
        self.quantized = False
        self._drjit = {}

    # ---------------------------------------------------------------- derived tables
    @classmethod
    def _from_values(cls, like: "ResponseTable", values: np.ndarray, weights) -> "ResponseTable":
        t = cls.__new__(cls)
        t.stacks, t.mode, t.cos_theta, t.axes = like.stacks, like.mode, like.cos_theta, like.axes
        t.interpolated = False
        t.wavelength_nm = like.wavelength_nm
        t.values, t.weights, t._drjit, t.skipped = values, weights, {}, like.skipped
        t.quantized, t.wavenumber = False, False
        return t

    @classmethod
    def joined(cls, tables: Sequence["ResponseTable"]) -> "ResponseTable":
        """One table holding the tables of ``tables`` in order (same wavelength grid, mode and
        number of cos nodes; their cos axes may differ), so that a kernel looks any of them up
        with one set of gathers (``table`` a ``UInt32`` per lane)."""
        first = tables[0]
        for t in tables[1:]:
            if (t.mode != first.mode or t.n_cos != first.n_cos or t.interpolated != first.interpolated
                    or not np.array_equal(t.wavelength_nm, first.wavelength_nm) or t.weights is not None):
                raise ValueError("joined() needs tables of one mode, wavelength grid and cos node count")
        out = cls._from_values(first, np.concatenate([t.values for t in tables]), None)
        out.interpolated, out.wavenumber = first.interpolated, first.wavenumber
        out.quantized = all(t.quantized for t in tables)
        out.stacks = [s for t in tables for s in t.stacks]
        out.axes = [a for t in tables for a in t.axes]
        out.skipped = frozenset(k + sum(len(u.stacks) for u in tables[:n]) for n, t in enumerate(tables)
                                for k in t.skipped)
        out.cos_theta = (first.cos_theta if all(a is out.axes[0] for a in out.axes) else
                         np.stack([np.broadcast_to(t.cos_theta, (len(t.stacks), t.n_cos)) for t in tables]
                                  ).reshape(len(out.axes), -1))
        return out

    @property
    def axis(self) -> CriticalAxis | None:
        """The cos axis' coordinate map common to all tables (None: uniform in cos theta)."""
        if any(a is not self.axes[0] for a in self.axes):
            raise ValueError("the tables of this joined table have different cos axes: see .axes")
        return self.axes[0]

    @staticmethod
    def pilot_error(stack: Stack, wavelengths_nm, cos_samples: int, mode: str = "polarized", probes: int = 8,
                    axis: str = "cos") -> float:
        """Estimated max interpolation error of a table of ``stack`` with ``cos_samples``
        nodes (on ``axis``), from the exact values at the nodes and midpoints of a few
        wavelengths: cheap, so a table that could not meet its bound is never built."""
        wl = np.asarray(wavelengths_nm, dtype=np.float64).ravel()
        wl = wl[np.linspace(0, len(wl) - 1, min(probes, len(wl))).astype(int)]
        grid = np.linspace(0.0, 1.0, 2 * cos_samples - 1)         # nodes and midpoints
        mapping = _axis([stack], axis, cos_samples)
        if mapping is not None:
            grid = mapping.cos_theta(grid)
        v = exact_channels(stack, wl[:, None], grid[None, :], mode)
        mid = 0.5 * (v[:, 0:-1:2] + v[:, 2::2])
        return float(np.max(np.abs(mid - v[:, 1::2])))

    def weighted(self, weights) -> "ResponseTable":
        """A table whose wavelength nodes are the rows of ``weights`` (k, n_wavelengths): node
        c holds sum_j weights[c, j] channel(lambda_j) (RGB channels, band means), still a table
        in cos(theta), looked up by node index."""
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != len(self.wavelength_nm):
            raise ValueError(f"weights must be (k, {len(self.wavelength_nm)}), got {w.shape}")
        return self._from_values(self, np.einsum("cj,tjkh->tckh", w, self.values), w)

    def quantize(self) -> "ResponseTable":
        """Round the values to 16-bit fixed point over each channel's :data:`CHANNEL_RANGES`
        (error <= half a step: 7.6e-6 in R, T; 1.5e-5 in the interference terms), in place, so
        that :meth:`max_error` measures what a kernel sees. Dr.Jit lookups then gather two
        channels per 32-bit word: half the memory, half the cache misses. Returns self."""
        lo, step = self._quant_grid()
        hi = lo + step * QUANT_STEPS
        self.values = lo + step * np.round((np.clip(self.values, lo, hi) - lo) / step)
        self.quantized = True
        self._drjit = {}
        return self

    def _quant_grid(self):
        """(lo, step) per channel of the 16-bit grid (float64 arrays)."""
        lo, hi = np.array([CHANNEL_RANGES[c] for c in self.channels]).T
        return lo, (hi - lo) / QUANT_STEPS

    # ---------------------------------------------------------------- properties
    @property
    def channels(self) -> tuple[str, ...]:
        return CHANNELS[self.mode]

    @property
    def n_cos(self) -> int:
        return self.cos_theta.shape[-1]

    @property
    def nbytes_float32(self) -> int:
        return self.values.size * 4

    def coordinate(self, cos_theta, table=0):
        """The grid coordinate u in [0, 1] of ``cos_theta`` (NumPy or Dr.Jit) on the cos axis of
        ``table`` (an int or, per lane, an array): the nodes are uniform in u (u = cos theta
        unless that table has a :class:`CriticalAxis`)."""
        on = lambda a: cos_theta if a is None else a.coordinate(cos_theta)
        axes = self.axes
        if all(a is axes[0] for a in axes):
            return on(axes[0])
        if isinstance(table, (int, np.integer)):
            return on(axes[table])
        select = np.where
        if _is_drjit(cos_theta):
            import drjit as dr
            select = dr.select
        u = on(axes[0])
        for t in range(1, len(axes)):
            if axes[t] is not axes[0]:
                u = select(table == t, on(axes[t]), u)
        return u

    def wavelength_cell(self, wavelength_nm):
        """Grid cell ``i`` and weight ``w`` of ``wavelength_nm`` (NumPy or Dr.Jit) on the uniform
        wavelength grid, in wavelength or in wavenumber (see :func:`grid_cell`)."""
        lo, hi = float(self.wavelength_nm[0]), float(self.wavelength_nm[-1])
        if not self.wavenumber:
            return grid_cell(wavelength_nm, len(self.wavelength_nm), lo, hi)
        if _is_drjit(wavelength_nm):
            import drjit as dr
            x = -dr.rcp(wavelength_nm)
        else:
            x = -1.0 / np.asarray(wavelength_nm, dtype=np.float64)
        return grid_cell(x, len(self.wavelength_nm), -1.0 / lo, -1.0 / hi)

    def cell(self, cos_theta, table=0):
        """Grid cell ``j`` and weight ``w`` of ``cos_theta`` on the cos axis of ``table`` (see
        :func:`grid_cell`)."""
        return grid_cell(self.coordinate(cos_theta, table), self.n_cos)

    # ---------------------------------------------------------------- NumPy lookup
    def lookup(self, wavelength_nm, cos_theta, table: int = 0) -> np.ndarray:
        """Bilinear interpolation (NumPy, uniform-grid tables); shape broadcast + (n_channels,)."""
        if not self.interpolated:
            raise ValueError("lookup() needs a uniform wavelength grid; use lookup_node() for node tables")
        wl, c = np.broadcast_arrays(np.asarray(wavelength_nm, dtype=np.float64),
                                    np.asarray(cos_theta, dtype=np.float64))
        lo, hi = self.wavelength_nm[0], self.wavelength_nm[-1]
        outside = ~((wl >= lo) & (wl <= hi))             # (it returned the edge's value, unsaid)
        if np.any(outside):
            raise ValueError(f"wavelength_nm {float(wl[outside].flat[0]):g} is outside the table's {lo:g}-{hi:g} nm")
        i, wi = self.wavelength_cell(wl)
        j, wj = self.cell(c, table)
        v = self.values[table]
        a = lerp(v[i, j], v[i, j + 1], wj[..., None])
        b = lerp(v[i + 1, j], v[i + 1, j + 1], wj[..., None])
        return lerp(a, b, wi[..., None])

    def lookup_node(self, node, cos_theta, table=0) -> np.ndarray:
        """Interpolation in cos(theta) at wavelength node indices (NumPy); shape + (n_channels,)."""
        node, c, table = np.broadcast_arrays(np.asarray(node), np.asarray(cos_theta, dtype=np.float64),
                                             np.asarray(table))
        j, w = self.cell(c, table)
        v = self.values
        return lerp(v[table, node, j], v[table, node, j + 1], w[..., None])

    def exact(self, table: int, wavelength_nm, cos_theta) -> np.ndarray:
        """What the table approximates, from the exact recursion: shape broadcast + (n_ch,)."""
        out = exact_channels(self.stacks[table], wavelength_nm, cos_theta, self.mode)
        if self.weights is None:
            return out
        raise ValueError("exact() of a weighted table: evaluate the base table's nodes and weight them")

    def max_errors(self, n_probe: int = 4096, seed: int = 0) -> list[float]:
        """Max |table - exact| over all channels at random points, per stack (float64 solver)."""
        if self.weights is not None:
            raise ValueError("max_errors() of a weighted table: bound the base table instead")
        rng = np.random.default_rng(seed)
        c = rng.uniform(0.0, 1.0, n_probe)
        out = []
        for t in range(len(self.stacks)):
            if t in self.skipped:
                out.append(math.inf)
                continue
            if self.interpolated:
                wl = rng.uniform(self.wavelength_nm[0], self.wavelength_nm[-1], n_probe)
                approx = self.lookup(wl, c, t)
            else:
                node = rng.integers(0, len(self.wavelength_nm), n_probe)
                wl = self.wavelength_nm[node]
                approx = self.lookup_node(node, c, t)
            out.append(float(np.max(np.abs(approx - self.exact(t, wl, c)))))
        return out

    def weighted_max_error(self, cells: int = 128) -> float:
        """Max |table - exact| of a :meth:`weighted` table (RGB / mono channels) over its tables
        and channels, at the midpoints of ``cells`` of its cos cells (where a lerp of a smooth
        function errs most): half of them where the values' second differences (the lerp's
        error, h^2 f'' / 8) are largest, half spread evenly; the exact values there weight the
        recursion at the base wavelength nodes. (Every cell: as long as building the table.)"""
        if self.weights is None:
            raise ValueError("weighted_max_error() needs a weighted() table; use max_error()")
        u = np.linspace(0.0, 1.0, self.n_cos)
        err = 0.0
        for t, stack in enumerate(self.stacks):
            curvature = np.abs(np.diff(self.values[t], n=2, axis=1)).max(axis=(0, 2))        # (n_cos - 2,)
            per_cell = np.maximum(np.r_[curvature, 0.0], np.r_[0.0, curvature])               # (n_cos - 1,)
            chosen = np.union1d(np.argsort(per_cell)[-(cells // 2):],
                                np.linspace(0, self.n_cos - 2, min(cells // 2, self.n_cos - 1)).astype(int))
            mid = 0.5 * (u[chosen] + u[chosen + 1])
            c = mid if self.axes[t] is None else self.axes[t].cos_theta(mid)
            exact = exact_channels(stack, self.wavelength_nm[None, :], c[:, None], self.mode)   # (cos, wl, ch)
            want = np.einsum("nw,cwk->cnk", self.weights, exact)
            got = self.lookup_node(np.arange(len(self.weights))[None, :], c[:, None], t)
            err = max(err, float(np.max(np.abs(got - want))))
        return err

    def max_error(self, n_probe: int = 20000, seed: int = 0, cos_range=(0.0, 1.0)) -> dict:
        """Max |table - exact| per channel (over all stacks) at random points, cos theta in
        ``cos_range`` (e.g. either side of a :class:`CriticalAxis`' critical angle)."""
        rng = np.random.default_rng(seed)
        wl = rng.uniform(self.wavelength_nm[0], self.wavelength_nm[-1], n_probe)
        c = rng.uniform(float(cos_range[0]), float(cos_range[1]), n_probe)
        err = np.zeros(len(self.channels))
        for t in range(len(self.stacks)):
            err = np.maximum(err, np.max(np.abs(self.lookup(wl, c, t) - self.exact(t, wl, c)), axis=0))
        return dict(zip(self.channels, err.tolist()))

    # ---------------------------------------------------------------- Dr.Jit lookup
    def prepare_drjit(self, Float, channels=None, nodes: bool = False) -> None:
        """Upload the table as a flat ``Float`` array (once per type), ahead of tracing; a
        quantized table with ``channels`` (indices): its packed words of those channels;
        ``nodes``: the cos-major copy that lookups at wavelength nodes read instead
        (:meth:`lookup_node_drjit`)."""
        if nodes:
            self._cos_major(Float)
            return
        if self.quantized and channels is not None:
            import sys
            self._packed(sys.modules[Float.__module__].UInt32, tuple(channels))
            return
        if Float not in self._drjit:
            import drjit as dr
            flat = to_jit(Float, self.values, np.float64 if "64" in Float.__name__ else np.float32)
            dr.eval(flat)
            self._drjit[Float] = flat

    def _cos_major(self, Float):
        """The table uploaded cos-major, (tables, n_cos, n_wl, channels) flat, for the lookups
        at wavelength nodes (once per type): a kernel's neighbouring lanes are one path's
        neighbouring nodes at one cos (:meth:`PathOptics._multi_bounce`), so their gathers
        share cache lines (measured: the hybrid BRDF at 15 deg ~1.2x faster than wavelength-major)."""
        key = (Float, "cos-major")
        if key not in self._drjit:
            import drjit as dr
            flat = to_jit(Float, self.values.transpose(0, 2, 1, 3),      # (to_jit copies it C-contiguous)
                          np.float64 if "64" in Float.__name__ else np.float32)
            dr.eval(flat)
            self._drjit[key] = flat
        return self._drjit[key]

    def _gather_row(self, Float, table, node, j, w, channels, channel_offset=0):
        """lerp over cos of the channels (plus ``channel_offset``, an int or array) at wavelength
        node ``node`` of table ``table`` (the cos-major copy: :meth:`_cos_major`)."""
        import drjit as dr
        data = self._cos_major(Float)
        n_ch, n_wl = self.values.shape[-1], self.values.shape[1]
        base = ((table * self.n_cos + j) * n_wl + node) * n_ch + channel_offset
        step = n_wl * n_ch
        return [lerp(dr.gather(Float, data, base + c), dr.gather(Float, data, base + step + c), w)
                for c in channels]

    def lookup_drjit(self, wavelength_nm, cos_theta, table=0, channels=None, *, samples=None):
        """Interpolation in a kernel (uniform-grid tables), bilinear or stochastic: a list of
        the ``channels`` (indices, default all) shaped like ``wavelength_nm`` (``Float`` or a
        Mitsuba ``Spectrum``, lanes one by one); ``table`` an int or a ``UInt32`` array. A
        quantized table gathers only the words holding ``channels``.

        ``samples`` (a pair of ``Float`` uniform in [0, 1), one pair per path): stochastic
        interpolation. The first picks the wavelength row above with probability w (the lerp's
        weight), else the row below; the second picks the cos node likewise where the two nodes
        are separate gathers (a float table, or several quantized channels; one quantized
        channel's word holds both nodes, lerped). The mean over ``samples`` is the bilinear
        value, so a Monte Carlo estimate stays unbiased, with half or a quarter of the gathers;
        each sample deviates from the bilinear value by up to the change between neighbouring
        nodes."""
        import drjit as dr
        chans = tuple(range(len(self.channels)) if channels is None else channels)
        cell = self.cell(cos_theta, table)               # once for all lanes
        lane = lambda wl: self._lookup_lane(wl, cell, table, chans, samples)  # noqa: E731
        if dr.depth_v(wavelength_nm) > 1:
            lanes = [lane(wavelength_nm[i]) for i in range(len(wavelength_nm))]
            Spectrum = type(wavelength_nm)
            return [Spectrum(*[values[c] for values in lanes]) for c in range(len(chans))]
        return lane(wavelength_nm)

    def _lookup_lane(self, wavelength_nm, cell, table, chans, samples=None):
        """:meth:`lookup_drjit` of one ``Float`` of wavelengths, at the cos cell ``cell``."""
        import drjit as dr
        Float = type(wavelength_nm)
        i, wi = self.wavelength_cell(wavelength_nm)
        j, wj = cell
        row = table * len(self.wavelength_nm) + i
        u_cos = None if samples is None else samples[1]
        if self.quantized:
            gather = lambda r: self._gather_codes(Float, r, j, wj, chans, u_cos)  # noqa: E731
        else:
            gather = lambda r: _picked(self._gather_nodes(Float, r, j, wj, u_cos), chans)  # noqa: E731
        if samples is not None:
            values = gather(dr.select(samples[0] < wi, row + 1, row))
        else:
            values = [lerp(a, b, wi) for a, b in zip(gather(row), gather(row + 1))]
        if not self.quantized:
            return values
        lo, step = self._quant_grid()
        return [float(lo[c]) + float(step[c]) * v for c, v in zip(chans, values)]

    def _packed(self, UInt32, chans):
        """The 16-bit codes of ``chans`` as a flat ``UInt32`` array (once per type and
        channels): one channel, word (row, j) = code(j) | code(j + 1) << 16 (both cos nodes of
        a cell in one gather); several, per node ceil(n / 2) words of two channels each."""
        key = (UInt32, chans)
        if key not in self._drjit:
            import drjit as dr
            lo, step = self._quant_grid()
            sel = list(chans)
            codes = np.round((self.values[..., sel] - lo[sel]) / step[sel]).astype(np.uint32)
            if len(sel) == 1:
                c = codes[..., 0]
                words = c | (np.concatenate([c[..., 1:], c[..., -1:]], axis=-1) << 16)
            else:
                if len(sel) % 2:
                    codes = np.concatenate([codes, np.zeros_like(codes[..., :1])], axis=-1)
                words = codes[..., 0::2] | (codes[..., 1::2] << 16)
            self._drjit[key] = to_jit(UInt32, words, np.uint32)
            dr.eval(self._drjit[key])
        return self._drjit[key]

    def _gather_codes(self, Float, row, j, w, chans, u=None):
        """The 16-bit codes of ``chans`` at flat row ``row``, lerped in cos between nodes j and
        j + 1 (as ``Float``): one gather per row for one channel, else a packet per node (one
        node, picked by ``u``, with stochastic interpolation: see :func:`_nodes`)."""
        import sys

        import drjit as dr
        module = sys.modules[Float.__module__]
        data = self._packed(module.UInt32, chans)
        node = row * self.n_cos + j
        code = lambda word, half: Float(word >> 16) if half else Float(word & 0xFFFF)  # noqa: E731
        if len(chans) == 1:
            word = dr.gather(module.UInt32, data, node)
            return [lerp(code(word, 0), code(word, 1), w)]
        m = (len(chans) + 1) // 2

        def codes_at(n):
            words = dr.gather(module.ArrayXu, data, n, shape=(m, dr.width(n)))
            return [code(words[k // 2], k % 2) for k in range(len(chans))]
        return _nodes(codes_at, node, w, u)

    def _gather_nodes(self, Float, row, j, w, u=None):
        """All channels at flat row ``row`` (table * n_wl + wavelength), lerped in cos between
        nodes j and j + 1 (or one node picked by ``u``: see :func:`_nodes`). A node's channels
        are contiguous: one packet gather per node (Dr.Jit's ``PacketOps``: aligned loads and a
        transpose, not one gather per channel; measured: the polarized lookup ~1.4x faster). A
        layout with a grid cell's four corners contiguous (4x the memory, one packet per
        lookup) measured no faster."""
        import sys

        import drjit as dr
        self.prepare_drjit(Float)
        data = self._drjit[Float]
        n_ch = self.values.shape[-1]
        ArrayXf = sys.modules[Float.__module__].ArrayXf
        node = row * self.n_cos + j
        packet_at = lambda n: list(dr.gather(ArrayXf, data, n, shape=(n_ch, dr.width(n))))  # noqa: E731
        return _nodes(packet_at, node, w, u)

    def lookup_node_drjit(self, node, cos_theta, table=0, channels=None, channel_offset=0):
        """Interpolation in cos(theta) at wavelength node indices in a kernel: a list of the
        ``channels`` (indices, default all; each shifted by ``channel_offset``, an int or a
        ``UInt32`` array) as arrays of ``cos_theta``'s type."""
        Float = type(cos_theta)
        j, w = self.cell(cos_theta, table)
        chans = range(self.values.shape[-1]) if channels is None else channels
        return self._gather_row(Float, table, node, j, w, chans, channel_offset)
