"""Inverse design: a stack (and, in an outer loop, the dip radius) for colour objectives.

Objectives, per viewing (incidence) angle:

* ``target_srgb={angle: (r, g, b)}``: linear sRGB (D65, scale 1) of the reflection spectrum;
  linear in the spectrum (XYZ = spectrum @ W, sRGB = XYZ @ A), so its Jacobian is exact;
* ``target_dominant_nm={angle: nm}``: the dominant wavelength (the hue angle around the white
  point, towards the spectral locus at that wavelength); the Jacobian chains the exact
  d spectrum / d x with d angle / d XYZ (3 numbers, central differences);
* ``sideband=True`` (dimpled model): the strongest two-bounce sideband (its mean over the
  sideband's bins) with the main band kept at ``keep_main`` of its start height.

The spectrum and its Jacobian come from the models of :mod:`.models` / :mod:`.paths` (the solver's adjoint; Dr.Jit AD through the paths).
"""
from __future__ import annotations

import numpy as np

from ..optics import Stack
from ..spectral import MAX_BINS, MITSUBA_RANGE_NM
from ..validate import finite_number, whole_number
from .models import FlatModel
from .measurement import Measurement
from .params import StackParameters
from .solve import check_free

__all__ = ["design", "DesignResult"]


class DesignResult(dict):
    """``x`` (name -> value), ``stack``, ``objective`` and per-angle ``achieved`` values."""


def _srgb_matrix():
    from ..color import XYZ_to_srgb
    return np.asarray(XYZ_to_srgb(np.eye(3), chromatic_adaptation=None))


def _hue_angle(XYZ, white_xy, locus_xy):
    s = XYZ.sum()
    v = np.array([XYZ[0] / s, XYZ[1] / s]) - white_xy
    u = locus_xy - white_xy
    return np.arctan2(v[0] * u[1] - v[1] * u[0], v @ u)


def _flat_spectra(params, x, angles, wl, jacobian=True):
    """{angle: (spectrum (N,), jacobian (N, P))} of the flat stack."""
    out = {}
    for a in angles:
        m = FlatModel([Measurement(wl, np.zeros_like(wl), None, a)])
        out[a] = m.evaluate(params, x, jacobian)
    return out


def _dimpled_spectra(model, params, x, angles, jacobian=True):
    out = {}
    for a in angles:
        s, ds = model.bin_spectra(params, x, jacobian, model.incidences.index(float(a)))
        out[a] = (s, ds)
    return out


def design(free, stack: Stack | None = None, *, target_srgb=None, target_dominant_nm=None, sideband: bool = False,
           model=None, keep_main: float = 0.9, bounds=None, start=None, wavelength_nm=None, max_nfev: int = 100):
    """Optimize ``free`` parameters of ``stack`` for the objectives (module docstring).

    ``model``: None (flat stack) or a :class:`~calidea_mi.fitting.paths.DimpledModel` traced at
    the objective's angles. Returns a :class:`DesignResult`."""
    from scipy.optimize import least_squares
    wl = np.arange(380.0, 781.0, 5.0) if wavelength_nm is None else _check_grid(wavelength_nm)
    targets = _check_targets(target_srgb, target_dominant_nm)
    whole_number("max_nfev", max_nfev, 1)
    finite_number("keep_main", keep_main, 0.0, 1.0)
    params = StackParameters.build(Stack.paper() if stack is None else stack, check_free(free), bounds, start)
    if not targets and not sideband:
        raise ValueError("design: give target_srgb, target_dominant_nm or sideband=True")
    if sideband and model is None:
        raise ValueError("design: sideband=True needs model=DimpledModel(...)")
    angles = sorted({a for _, a in targets} | (set(model.incidences[:1]) if sideband else set()))
    missing = [a for a in angles if model is not None and float(a) not in model.incidences]
    if missing:                  # (a bare "45.0 is not in list" from deep inside)
        raise ValueError(f"design: a target at {missing[0]:g} deg, where the model has no trace (its incidences: "
                         f"{', '.join(f'{a:g}' for a in model.incidences)}): trace the model there")
    grid = wl if model is None else model.centers_nm
    from ..color import XYZ_to_xy, weighting_matrix, white_point
    W, A = weighting_matrix(grid), _srgb_matrix()
    # the white on the spectra's grid, as color.dominant_wavelength takes it (on colour's 1-nm
    # grid a 400-nm goal was met as 398 nm by color's reading of the same spectrum)
    white = np.asarray(XYZ_to_xy(white_point(wavelength_nm=grid)))
    sb = _SidebandGoal(model, params, keep_main) if sideband else None

    def spectra(x, jac):
        if model is None:
            return {a: (y, J) for a, (y, J) in _flat_spectra(params, x, angles, wl, jac).items()}
        return {a: (s[0], None if ds is None else ds[:, 0].T) for a, (s, ds) in _dimpled_spectra(model, params, x, angles, jac).items()}

    def residuals_and_jac(x):
        sp = spectra(x, True)
        rows, jrows = [], []
        for (kind, a), goal in targets.items():
            y, J = sp[a]
            XYZ, dXYZ = y @ W, J.T @ W                           # (3,), (P, 3)
            if kind == "srgb":
                rows += list((XYZ @ A - goal) * 10.0)
                jrows += list((dXYZ @ A).T * 10.0)
            else:
                locus = _locus_xy(goal)
                h = 1e-6 * max(XYZ.sum(), 1e-12)
                g = np.array([(_hue_angle(XYZ + h * e, white, locus) - _hue_angle(XYZ - h * e, white, locus)) / (2 * h)
                              for e in np.eye(3)])
                rows.append(_hue_angle(XYZ, white, locus))
                jrows.append(dXYZ @ g)
        if sb is not None:
            r, j = sb.residuals(x)
            rows += r
            jrows += j
        return np.array(rows), np.array(jrows)

    cache = {}

    def fun(x):
        cache["x"], cache["v"] = x.copy(), residuals_and_jac(x)
        return cache["v"][0]

    def jac(x):
        if "x" not in cache or not np.array_equal(cache["x"], x):
            fun(x)
        return cache["v"][1]

    r = least_squares(fun, np.array(params.start), jac=jac, bounds=(params.lower, params.upper), method="trf",
                      x_scale="jac", max_nfev=max_nfev)
    sp = spectra(r.x, False)
    achieved = {f"{k}@{a:g}": _achieved(k, sp[a][0] @ W, A, white) for (k, a) in targets}
    if sb is not None:
        achieved["sideband"] = sb.value(r.x)
    return DesignResult(x=params.named(r.x.tolist()), stack=params.stack_at(r.x), objective=float(2 * r.cost),
                        achieved=achieved, spectra={a: sp[a][0] for a in angles}, wavelength_nm=grid)


def _check_grid(wavelength_nm) -> np.ndarray:
    """``wavelength_nm``: 2 to :data:`~calidea_mi.spectral.MAX_BINS` increasing wavelengths
    in Mitsuba's 360-830 nm (the colour-matching functions' range), checked before any work."""
    size = np.size(wavelength_nm)
    if size > MAX_BINS:
        raise ValueError(f"wavelength_nm has {size:.3g} points; at most {MAX_BINS} (give a coarser grid)")
    try:
        wl = np.asarray(wavelength_nm, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"wavelength_nm must be numbers [nm], got {wavelength_nm!r}") from None
    lo, hi = MITSUBA_RANGE_NM
    if wl.ndim != 1 or wl.size < 2 or not np.all(np.isfinite(wl)) or np.any(np.diff(wl) <= 0) \
            or wl[0] < lo or wl[-1] > hi:
        raise ValueError(f"wavelength_nm must be two or more increasing, finite wavelengths in {lo:g}-{hi:g} nm, "
                         f"got {np.array2string(wl.ravel(), threshold=6)}")
    return wl


def _check_targets(target_srgb, target_dominant_nm) -> dict:
    """The objectives ``{(kind, angle): goal}``: angles in [0, 90) deg, sRGB goals three finite
    numbers, dominant wavelengths numbers in 360-830 nm (one-line errors naming the parameter)."""
    targets = {}
    for name, given in (("target_srgb", target_srgb), ("target_dominant_nm", target_dominant_nm)):
        if given is None:
            continue
        if not isinstance(given, dict):
            raise TypeError(f"{name} must be a dict {{incidence_deg: goal}}, got {given!r}")
        for angle, goal in given.items():
            a = finite_number(f"{name}: incidence {angle!r}", angle, 0.0, 90.0, strict_max=True)
            if name == "target_dominant_nm":
                targets[("dominant", a)] = finite_number(f"{name}[{angle!r}]", goal, *MITSUBA_RANGE_NM)
                continue
            rgb = np.asarray(goal, dtype=object).ravel()
            if rgb.size != 3 or not all(_is_number(v) for v in rgb):
                raise ValueError(f"{name}[{angle!r}] must be three finite numbers (linear r, g, b), got {goal!r}")
            targets[("srgb", a)] = rgb.astype(np.float64)
    return targets


def _is_number(v) -> bool:
    try:
        finite_number("value", v)
    except ValueError:
        return False
    return True


def _achieved(kind, XYZ, A, white):
    if kind == "srgb":
        return (XYZ @ A).tolist()
    from ..color import XYZ_to_xy
    import colour
    xy = np.asarray(XYZ_to_xy(XYZ))
    return float(colour.dominant_wavelength(xy, white)[0])


def _locus_xy(wavelength_nm):
    import colour
    return np.asarray(colour.XYZ_to_xy(colour.wavelength_to_XYZ(float(wavelength_nm))))


class _SidebandGoal:
    """Maximize the two-bounce sideband's mean over its bins (chosen at the start) while the
    main band's peak bin keeps ``keep`` of its start height (a one-sided penalty)."""

    def __init__(self, model, params, keep):
        self.model, self.params, self.keep = model, params, keep
        s, _ = model.bin_spectra(params, params.start, jacobian=False)
        self.main_bin = int(np.argmax(s[1]))
        two = s[2]
        self.side = two >= 0.5 * two.max()
        self.scale = float(two[self.side].mean())
        self.main0 = float(s[0][self.main_bin])

    def value(self, x) -> float:
        s, _ = self.model.bin_spectra(self.params, x, jacobian=False)
        return float(s[2][self.side].mean())

    def residuals(self, x):
        s, ds = self.model.bin_spectra(self.params, x)
        side = s[2][self.side].mean() / self.scale
        dside = ds[:, 2][:, self.side].mean(axis=1) / self.scale
        short = self.keep * self.main0 - s[0][self.main_bin]
        active = short > 0
        r_main = 30.0 * short / self.main0 if active else 0.0
        j_main = -30.0 * ds[:, 0, self.main_bin] / self.main0 if active else np.zeros(len(x))
        # least squares of 1 / side: a larger sideband is a smaller residual
        return [1.0 / side, r_main], [-dside / side ** 2, j_main]
