"""Lattice parameters (dip radius, period, depth): a derivative-free outer loop around the
stack fit. Each evaluation re-traces the dimpled surface with the same seed (common random
numbers: the Monte Carlo noise is the same realisation at every geometry, so chi^2 varies
smoothly enough for a bounded scalar search) and fits the stack parameters through the
recorded paths of that trace."""
from __future__ import annotations

import numpy as np

from .measurement import as_measurements
from .paths import DimpledModel
from .solve import fit

__all__ = ["fit_geometry"]

GEOMETRY = ("radius_um", "period_um", "depth_um")


def fit_geometry(measurement, geometry: dict, free=("period_nm",), *, surface=None, stack=None, rays: int = 2 ** 15,
                 seed: int = 0, bin_width_nm: float = 5.0, preset: str | None = "paper", xatol: float = 0.5,
                 max_evaluations: int = 20, incidence_deg=None, **fit_options):
    """Fit ``geometry`` ({name: (lo, hi)} of :class:`~calidea_mi.geometry.DimpleLattice`
    fields) in an outer loop, and the stack's ``free`` parameters inside it.

    One geometry parameter: bounded Brent search (``xatol`` [um]); several: Nelder-Mead within
    the bounds. Returns the inner :class:`FitResult` at the best geometry, with
    ``meta['geometry']`` (best values) and ``meta['geometry_scan']`` (every evaluation). The
    geometry has no Jacobian-based uncertainty (derivative-free); read the scan's chi^2
    profile: Delta chi^2 = 1 bounds a 1-sigma interval when the data carry stderr."""
    from scipy.optimize import minimize, minimize_scalar
    from ..geometry import DimpleLattice
    for name in geometry:
        if name not in GEOMETRY:
            raise ValueError(f"geometry: unknown lattice parameter {name!r}; allowed: {', '.join(GEOMETRY)}")
    meas = as_measurements(measurement, incidence_deg)
    base = DimpleLattice.paper() if surface is None else surface
    names = list(geometry)
    scan, results = [], {}

    def inner(values):
        surf = base.replace(**dict(zip(names, map(float, values))))
        model = DimpledModel.for_measurements(meas, _paper() if stack is None else stack, surface=surf, rays=rays,
                                              seed=seed, bin_width_nm=bin_width_nm, preset=preset)
        r = fit(meas, model, free, stack=stack, **fit_options)
        key = tuple(float(v) for v in values)
        results[key] = r
        scan.append({**dict(zip(names, key)), "chi2": r.chi2})
        return r.chi2

    if len(names) == 1:
        lo, hi = geometry[names[0]]
        minimize_scalar(lambda v: inner([v]), bounds=(lo, hi), method="bounded",
                        options={"xatol": xatol, "maxiter": max_evaluations})
    else:
        x0 = [0.5 * (lo + hi) for lo, hi in geometry.values()]
        minimize(inner, x0, method="Nelder-Mead", bounds=list(geometry.values()),
                 options={"maxfev": max_evaluations, "xatol": xatol})
    best = min(results, key=lambda k: results[k].chi2)
    r = results[best]
    r.meta["geometry"] = dict(zip(names, best))
    r.meta["geometry_scan"] = scan
    r.meta["geometry_method"] = "derivative-free outer loop, common random numbers (seed %d)" % seed
    return r


def _paper():
    from ..optics import Stack
    return Stack.paper()
