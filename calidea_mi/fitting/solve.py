"""``fit``: bounded, weighted least squares of a model spectrum to measurements, with the
model's exact Jacobian, several starts, and a scan over the number of periods."""
from __future__ import annotations

import time
import warnings

import numpy as np

from ..optics import Stack
from ..validate import MAX_SEED, ray_count, whole_number
from .measurement import as_measurements
from .models import FlatModel
from .params import StackParameters
from .result import FitQualityWarning, FitResult

__all__ = ["fit", "least_squares_fit", "start_points", "model_error_factor", "MODEL_ERROR_ROUNDS", "MAX_STARTS",
           "MAX_PERIODS"]

#: most starts of a multi-start search (each a full bounded fit; ``calidea fit --starts`` too)
MAX_STARTS = 100
#: most periods of one scanned structure (``calidea fit --periods`` too)
MAX_PERIODS = 1000


class _Objective:
    """Weighted residuals and Jacobian of ``model`` against the data. The Jacobian is computed
    only where the optimizer asks for it (rejected trial steps cost one forward pass)."""

    def __init__(self, model, params, data, sigma):
        self.model, self.params, self.data, self.sigma = model, params, data, sigma
        self.sigma_model = None   # the model's own Monte Carlo standard error, where it has one
        self._chol = None
        self._cache = {}
        self.evaluations = 0
        self.jacobians = 0

    def set_model_error(self, U) -> None:
        """Weigh by C = diag(sigma_data^2) + U U^T (the model's error covariance, None: none):
        residuals and Jacobian whitened by C's Cholesky factor L (L^-1 r, L^-1 J)."""
        if U is None:
            self._chol = self.sigma_model = None
            return
        self.sigma_model = np.sqrt(np.sum(U * U, axis=1))
        self._chol = np.linalg.cholesky(np.diag(self.sigma ** 2) + U @ U.T)

    def _whiten(self, a):
        from scipy.linalg import solve_triangular
        if self._chol is None:
            return a / (self.sigma if a.ndim == 1 else self.sigma[:, None])
        return solve_triangular(self._chol, a, lower=True)

    def _eval(self, x, jacobian: bool):
        key = (tuple(np.asarray(x, dtype=np.float64).tolist()), jacobian)
        if key not in self._cache:
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[key] = self.model.evaluate(self.params, x, jacobian=jacobian)
            self.evaluations += 1
            self.jacobians += int(jacobian)
            if jacobian:
                self._cache[(key[0], False)] = self._cache[key]
        return self._cache[key]

    def residuals(self, x):
        return self._whiten(self._eval(x, False)[0] - self.data)

    def jacobian(self, x):
        return self._whiten(self._eval(x, True)[1])


#: said where data without stderr meet a model with its own Monte Carlo error (and kept in the
#: fit's result: it had reached the console only, not its summary or JSON report)
NO_STDERR = ("the data carry no stderr, so the model's own Monte Carlo error (correlated across wavelengths, "
             "mostly a common scale) is not in the weights: the uncertainties, from the residuals' scatter, may "
             "be too small; give the data's stderr")


def start_points(params: StackParameters, starts: int, spread: float = 0.1, seed: int = 0) -> list:
    """The stack's own start, then ``starts - 1`` points drawn uniformly within +/- ``spread``
    (relative; absolute for values at 0) of it, clipped into the bounds."""
    x0 = np.array(params.start, dtype=np.float64)
    rng = np.random.default_rng(seed)
    pts = [x0]
    lo, hi = params.lower, params.upper
    width = np.where(x0 != 0, np.abs(x0) * spread, spread * np.minimum(hi - lo, 1.0))
    for _ in range(max(int(starts), 1) - 1):
        pts.append(np.clip(x0 + rng.uniform(-1, 1, x0.shape) * width, lo, hi))
    return pts


#: rounds of a weighted fit to a model with its own Monte Carlo error: each refits from the
#: last optimum with the model's error covariance re-estimated there
MODEL_ERROR_ROUNDS = 2


def model_error_factor(model, params, x):
    """U (n, batches) with U U^T the covariance of the model's own Monte Carlo error at ``x``
    (the spread of its source batches, ``model.has_batches``: the dimpled model), or None."""
    if not getattr(model, "has_batches", False):
        return None
    _, _, per_batch = model.evaluate(params, x, jacobian=False, batches=True)
    B = per_batch.shape[0]
    if B < 2:
        return None
    return (per_batch - per_batch.mean(axis=0)).T / np.sqrt(B * (B - 1.0))


def least_squares_fit(model, params: StackParameters, measurements, starts: int = 1, seed: int = 0,
                      max_nfev: int = 200):
    """The best of ``starts`` bounded trust-region (scipy ``trf``) fits: (x, objective, weighted).
    Weighted by the data's stderr and, for a model with its own Monte Carlo error, by its
    covariance too (:meth:`_Objective.set_model_error`), estimated at the start, then refitted
    from each optimum with it re-estimated there (:data:`MODEL_ERROR_ROUNDS`); the objective
    returned weighs by the model's error at the final optimum."""
    from scipy.optimize import least_squares
    data = np.concatenate([m.values for m in measurements])
    weighted = all(m.stderr is not None for m in measurements)
    sigma = np.concatenate([m.stderr for m in measurements]) if weighted else np.ones_like(data)
    obj = _Objective(model, params, data, sigma)
    U = model_error_factor(model, params, params.start) if weighted else None
    if not weighted and getattr(model, "has_batches", False):
        warnings.warn(NO_STDERR, FitQualityWarning, stacklevel=3)
    points = start_points(params, starts, seed=seed)
    for _ in range(MODEL_ERROR_ROUNDS if U is not None else 1):
        obj.set_model_error(U)
        best = None
        for x0 in points:
            r = least_squares(obj.residuals, x0, jac=obj.jacobian, bounds=(params.lower, params.upper),
                              method="trf", x_scale="jac", max_nfev=max_nfev)
            if best is None or r.cost < best.cost:
                best = r
        points = [best.x]
        U = None if U is None else model_error_factor(model, params, best.x)
    obj.set_model_error(U)
    return best.x, obj, weighted


def _curves(model, params, x, measurements, sigma_model=None):
    y, _ = model.evaluate(params, x, jacobian=False)
    curves, start = [], 0
    for m in measurements:
        n = len(m.wavelength_nm)
        yy = y[start:start + n]
        curves.append({"incidence_deg": m.incidence_deg, "wavelength_nm": m.wavelength_nm, "data": m.values,
                       "stderr": m.stderr, "model": yy, "residual": m.values - yy})
        if sigma_model is not None:
            curves[-1]["model_stderr"] = sigma_model[start:start + n]
        start += n
    return curves


def fit(measurement, model="flat", free=("period_nm",), *, stack: Stack | None = None, bounds=None,
        start=None, periods=None, starts: int = 1, seed: int = 0, incidence_deg=None,
        bin_width_nm: float | None = None, unit_layers: int = 2, **model_options) -> FitResult:
    """Fit a structure to measured spectra.

    Parameters
    ----------
    measurement : Measurement, MeasuredSpectrum, CSV path, (wavelength, value[, stderr]) or a list
        One or several spectra (e.g. 15 and 45 degrees fitted together).
    model : {"flat", "dimpled"} or a model object
        The flat stack, or the dimpled surface through recorded ray paths
        (:class:`~calidea_mi.fitting.paths.DimpledModel`; ``model_options`` go to it).
    free : str or sequence of str
        Free parameters (:mod:`calidea_mi.fitting.params`), e.g. ``"period_nm,n_low,scale"``.
    stack : Stack
        Start structure (default :meth:`Stack.paper`).
    bounds, start : dict, optional
        ``{name: (lo, hi)}`` and ``{name: value}``.
    periods : iterable of int, optional
        Numbers of periods to scan (the unit: the stack's first ``unit_layers`` layers); the
        one with the lowest chi^2 is returned (all in ``meta['period_scan']``).
    starts : int
        Starts of the multi-start search (the stack's own values, then random nearby points).
    seed : int
        The random nearby points' seed, and the dimpled model's trace's (its rays).
    bin_width_nm : float, optional
        The model spectra's bins [nm]: the flat model averages R over bins this wide centred
        at the measured wavelengths (default: R there); the dimpled model's detector bins
        (default 5). A model object bins its own.

    Returns
    -------
    FitResult
        Values, 1-sigma uncertainties from the Jacobian at the optimum (scaled by the reduced
        chi^2 when the data carry no stderr), correlations, warnings (quality, bounds, trade-offs,
        data without stderr for a model with its own Monte Carlo error). A
        weighted fit to a model with its own Monte Carlo error (the dimpled model) weighs the
        residuals by C = diag(sigma_data^2) + C_model, C_model the covariance of the model's
        spectrum across wavelengths from its source batches, at the optimum
        (:func:`least_squares_fit`; the curves then carry its diagonal as ``model_stderr``).
    """
    t0 = time.perf_counter()
    stack = Stack.paper() if stack is None else stack
    _check_model_options(model, model_options)
    if bin_width_nm is not None:
        from ..spectral import MAX_BIN_NM
        from ..validate import finite_number
        bin_width_nm = finite_number("bin_width_nm", bin_width_nm, 0.0, MAX_BIN_NM, strict_min=True)
        if model not in ("flat", "dimpled"):
            raise TypeError(f"bin_width_nm={bin_width_nm:g} is for the 'flat' and 'dimpled' models; a model object "
                            f"bins its own spectra")
    free, starts, periods = _check_options(free, stack, starts, seed, periods, model_options)
    meas = as_measurements(measurement, incidence_deg)
    params = StackParameters.build(stack, free, bounds, start)
    points = sum(int(np.count_nonzero(np.isfinite(m.values))) for m in meas)
    if points < len(params.free):       # (an SVD of fewer rows drops the unseen directions: finite error bars)
        raise ValueError(f"free: {len(params.free)} free parameters ({', '.join(params.free)}) for {points} data "
                         f"point(s): a fit needs at least as many points as free parameters")
    mdl = _model_for(model, meas, params.stack, bin_width_nm, seed, model_options)
    scan = [None] if periods is None else periods
    results = []
    for n_periods in scan:
        par = params if n_periods is None else params.with_periods(n_periods, unit_layers)
        x, obj, weighted = least_squares_fit(mdl, par, meas, starts, seed)
        results.append((float(obj.residuals(x) @ obj.residuals(x)), n_periods, par, x, obj, weighted))
    chi2, n_periods, par, x, obj, weighted = min(results, key=lambda r: r[0])
    meta = {"evaluations": obj.evaluations, "jacobians": obj.jacobians, "starts": starts, "wall_s": round(time.perf_counter() - t0, 3),
            "model_meta": getattr(mdl, "meta", {}), "model_error_in_weights": obj.sigma_model is not None}
    if periods is not None:
        meta["period_scan"] = {str(r[1]): r[0] for r in results}
    result = FitResult.build(par.free, x, obj.jacobian(x), obj.residuals(x), weighted, par.lower, par.upper,
                             _curves(mdl, par, x, meas, obj.sigma_model), par.stack_at(x), getattr(mdl, "kind", "custom"),
                             periods=n_periods, meta=meta)
    if not weighted and getattr(mdl, "has_batches", False):
        result.warnings.insert(0, NO_STDERR)                   # (said by least_squares_fit)
    return result


def _model_for(model, meas, stack, bin_width_nm, seed: int, model_options: dict):
    """The model ``fit`` evaluates: the flat stack's, the dimpled surface's (traced with
    ``seed``), or the model object given."""
    if isinstance(model, str) and model == "flat":
        return FlatModel(meas, bin_width_nm)
    if isinstance(model, str) and model == "dimpled":
        from .paths import DimpledModel
        width = {} if bin_width_nm is None else {"bin_width_nm": bin_width_nm}   # (it had been ignored)
        # (its one trace's seed: it had stayed 0 whatever seed was given, and fits repeated
        # over seeds to check their error bars met one model realisation)
        return DimpledModel.for_measurements(meas, stack, **width, seed=seed, **model_options)
    if hasattr(model, "evaluate"):
        return model
    raise ValueError(f"model must be 'flat', 'dimpled' or a model object, got {model!r}")


def check_free(free):
    """``free`` as a str or a tuple of str (the names :class:`StackParameters` takes), or a
    TypeError naming ``free``."""
    free = free if isinstance(free, str) or not hasattr(free, "__iter__") else tuple(free)
    if not isinstance(free, (str, tuple)) or not all(isinstance(f, str) for f in free):
        raise TypeError(f"free must be a parameter name, a comma-separated string or a list of names, got {free!r}")
    return free


def _check_model_options(model, model_options) -> None:
    """Refuse ``fit`` keywords the model does not take (the flat model and a model object take
    none; the dimpled one :class:`~calidea_mi.fitting.paths.DimpledModel`'s and its engine's),
    naming them and the allowed ones: they were ignored, or refused after the mesh was built."""
    import inspect
    allowed = set()
    if isinstance(model, str) and model == "dimpled":
        from ..spectrometer import ForwardEngine
        from .paths import DimpledModel
        own = {"incidences_deg", "stack", "sample", "source", "detector", "seed", "bin_width_nm"}  # fit's or given
        for cls in (DimpledModel, ForwardEngine):
            allowed |= {n for n, p in inspect.signature(cls).parameters.items()
                        if p.kind is not p.VAR_KEYWORD and n not in own}
    unknown = sorted(set(model_options) - allowed)
    if unknown:
        takes = ", ".join(sorted(allowed)) if allowed else "none (the model's settings are fit's own keywords)"
        name = repr(model) if isinstance(model, str) else type(model).__name__
        raise TypeError(f"unknown option(s) {', '.join(unknown)} for model={name}; it takes: {takes}")


def _check_options(free, stack, starts, seed, periods, model_options):
    """Refuse bad ``fit`` options before any work, naming the parameter: ``free`` not names,
    a stack of no layers, ``starts`` above :data:`MAX_STARTS`, ``rays`` above
    :data:`~calidea_mi.validate.MAX_RAYS`. Returns the checked ``free``, ``starts`` and ``periods``."""
    free = check_free(free)
    if not isinstance(stack, Stack):
        raise TypeError(f"stack must be a Stack, got {type(stack).__name__}")
    if not stack.layers:
        raise ValueError("stack: it has no layers to fit (give a stack with at least one layer)")
    starts = whole_number("starts", starts, 1, MAX_STARTS)
    whole_number("seed", seed, 0, MAX_SEED)
    if "rays" in model_options:
        model_options["rays"] = ray_count("rays", model_options["rays"])
    if periods is not None:
        if isinstance(periods, (str, bytes)) or not hasattr(periods, "__iter__"):
            raise TypeError(f"periods must be a list of whole numbers such as [5, 6, 7], got {periods!r}")
        periods = [whole_number("periods", p, 1, MAX_PERIODS) for p in periods]
        if not periods:
            raise ValueError("periods: give at least one number of periods to scan (or None)")
        twice = sorted({p for p in periods if periods.count(p) > 1})
        if twice:
            raise ValueError(f"periods repeats {', '.join(map(str, twice))}: give each number of periods once, "
                             f"got {periods}")
    return free, starts, periods
