"""Targets by features, for when only a description of a spectrum exists: peak positions and a
band ratio, fitted through the paper's closed forms (Eq. 2 for the main band, Eq. 5 for the
double-reflection sideband; :mod:`calidea_mi.bragg`) and checked through a simulated spectrum.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bragg import bragg_wavelength_nm, double_reflection_wavelength_nm

__all__ = ["spectral_features", "fit_features", "FeatureFit"]


def _peak(wl, y, mask):
    """Sub-bin peak position (parabola through the maximum and its neighbours) and height."""
    idx = np.nonzero(mask)[0]
    if not len(idx):
        return float("nan"), float("nan")
    i = idx[np.argmax(y[idx])]
    if 0 < i < len(y) - 1:
        a, b, c = y[i - 1], y[i], y[i + 1]
        den = a - 2 * b + c
        shift = 0.5 * (a - c) / den if den < 0 else 0.0
        return float(wl[i] + shift * 0.5 * (wl[i + 1] - wl[i - 1])), float(b)
    return float(wl[i]), float(y[i])


def spectral_features(wavelength_nm, total, sideband=None, main_window_nm=None, side_window_nm=None) -> dict:
    """Main band (maximum of ``total``) and sideband (maximum of the two-bounce component
    ``sideband`` if given, else of ``total`` in ``side_window_nm``): positions [nm], heights and
    their ratio ``sideband_height / main_height``."""
    wl, y = np.asarray(wavelength_nm, float), np.asarray(total, float)
    win = (lambda w: np.ones(wl.shape, bool) if w is None else (wl >= w[0]) & (wl <= w[1]))
    main_nm, main_h = _peak(wl, y, win(main_window_nm))
    s = y if sideband is None else np.asarray(sideband, float)
    side_mask = win(side_window_nm)
    if sideband is None:  # a local maximum of the total other than the main band
        local = np.zeros(wl.shape, bool)
        local[1:-1] = (y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:])
        side_mask &= local & (np.abs(wl - main_nm) > 20.0)
    side_nm, side_h = _peak(wl, s, side_mask)
    return {"main_nm": main_nm, "main_height": main_h, "sideband_nm": side_nm, "sideband_height": side_h,
            "ratio": side_h / main_h if main_h > 0 else float("nan")}


@dataclass
class FeatureFit:
    """Period a [nm] and mean index n from band positions, with 1-sigma uncertainties from the
    positions' tolerances, their correlation, and predictions at other incidences."""

    period_nm: float
    n_mean: float
    stderr: np.ndarray
    correlation: float
    incidence_deg: float
    targets: dict

    def predict(self, incidence_deg: float) -> dict:
        """Main band (Eq. 2, gamma = theta) and sideband (Eq. 5) at ``incidence_deg`` [nm], with
        uncertainties, and on which side of the main band the sideband falls."""
        main = bragg_wavelength_nm(self.period_nm, self.n_mean, incidence_deg)
        side = double_reflection_wavelength_nm(self.period_nm, self.n_mean, incidence_deg)
        J = _jacobian(self.period_nm, self.n_mean, incidence_deg)
        cov = np.outer(self.stderr, self.stderr) * np.array([[1, self.correlation], [self.correlation, 1]])
        err = np.sqrt(np.diag(J @ cov @ J.T))
        return {"incidence_deg": float(incidence_deg), "main_nm": float(main), "main_stderr": float(err[0]),
                "sideband_nm": float(side), "sideband_stderr": float(err[1]),
                "sideband_side": "long" if side > main else "short"}

    def to_dict(self) -> dict:
        return {"period_nm": self.period_nm, "n_mean": self.n_mean, "stderr": self.stderr.tolist(),
                "correlation": self.correlation, "incidence_deg": self.incidence_deg, "targets": self.targets}


def _jacobian(a, n, theta):
    """d(main, sideband)/d(a, n) of Eq. 2 and Eq. 5."""
    s = np.sin(np.radians(theta))
    q2 = np.sqrt(n * n - s * s)
    q5 = np.sqrt((2 * n * n - 1) / 2 + s / 2)
    return np.array([[2 * q2, 2 * a * n / q2], [2 * q5, 2 * a * n / q5]])


def fit_features(main_nm: float = 560.0, sideband_nm: float = 500.0, incidence_deg: float = 15.0,
                 tolerance_nm: float = 5.0) -> FeatureFit:
    """(a, n) whose main band (Eq. 2) and double-reflection sideband (Eq. 5) fall at the given
    positions [nm], each known to +/- ``tolerance_nm`` (1 sigma); Newton on the 2 x 2 system."""
    from scipy.optimize import least_squares

    from ..validate import finite_number
    main_nm = finite_number("main_nm", main_nm, 0.0, strict_min=True)       # (scipy's "initial guess is
    sideband_nm = finite_number("sideband_nm", sideband_nm, 0.0, strict_min=True)   # outside the bounds")
    incidence_deg = finite_number("incidence_deg", incidence_deg, 0.0, 90.0, strict_max=True)
    tolerance_nm = finite_number("tolerance_nm", tolerance_nm, 0.0, strict_min=True)
    y = np.array([main_nm, sideband_nm], float)

    def residual(p):
        return (np.array([bragg_wavelength_nm(p[0], p[1], incidence_deg),
                          double_reflection_wavelength_nm(p[0], p[1], incidence_deg)]) - y) / tolerance_nm

    r = least_squares(residual, [0.5 * main_nm / 1.5, 1.5], jac=lambda p: _jacobian(p[0], p[1], incidence_deg)
                      / tolerance_nm, bounds=([1.0, 1.0], [5000.0, 4.0]), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    if np.max(np.abs(r.fun)) > 1e-6:
        raise ValueError(f"no mean index >= 1 puts the main band at {main_nm:g} nm and the sideband at "
                         f"{sideband_nm:g} nm at {incidence_deg:g} deg (Eq. 2 and Eq. 5)")
    cov = np.linalg.inv(r.jac.T @ r.jac)
    sd = np.sqrt(np.diag(cov))
    return FeatureFit(float(r.x[0]), float(r.x[1]), sd, float(cov[0, 1] / (sd[0] * sd[1])), float(incidence_deg),
                      {"main_nm": main_nm, "sideband_nm": sideband_nm, "tolerance_nm": tolerance_nm})


def model_features(model, params, x, incidence_deg: float) -> dict:
    """:func:`spectral_features` of a :class:`~calidea_mi.fitting.paths.DimpledModel`'s
    spectrum at ``x`` (the sideband: the two-bounce component)."""
    i = model.incidences.index(float(incidence_deg))
    s, _ = model.bin_spectra(params, x, jacobian=False, incidence_index=i)
    return spectral_features(model.centers_nm, s[0], s[2])


def fit_features_model(model, params, main_nm: float = 560.0, sideband_nm: float = 500.0,
                       max_ratio: float = 0.1, incidence_deg: float = 15.0, tolerance_nm: float = 5.0,
                       max_evaluations: int = 120) -> dict:
    """Stack parameters whose simulated spectrum (recorded paths of ``model``) has its main band
    at ``main_nm``, its two-bounce sideband at ``sideband_nm`` and a sideband/main ratio below
    ``max_ratio``: derivative-free (Nelder-Mead within the bounds; peak positions are not
    smooth in the parameters at the bin scale). Returns the best x, its features and the
    objective (0 = every target met within its tolerance)."""
    from scipy.optimize import minimize

    def objective(x):
        f = model_features(model, params, x, incidence_deg)
        if not np.isfinite(f["main_nm"] + f["sideband_nm"]):
            return 1e6
        ratio_pen = max(0.0, f["ratio"] - max_ratio) / (0.1 * max_ratio)
        return (((f["main_nm"] - main_nm) / tolerance_nm) ** 2 + ((f["sideband_nm"] - sideband_nm) / tolerance_nm) ** 2
                + ratio_pen ** 2)

    r = minimize(objective, np.array(params.start), method="Nelder-Mead",
                 bounds=list(zip(params.lower, params.upper)),
                 options={"maxfev": max_evaluations, "xatol": 1e-3, "fatol": 1e-3})
    return {"x": dict(zip(params.free, r.x.tolist())), "objective": float(r.fun), "evaluations": int(r.nfev),
            "features": model_features(model, params, r.x, incidence_deg)}
