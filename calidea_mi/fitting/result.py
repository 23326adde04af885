"""The answer of a fit: best values with uncertainties, correlations and warnings, the fitted
curves with residuals (PNG) and a JSON report (written atomically)."""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FitResult", "BoundWarning", "CorrelationWarning", "FitQualityWarning", "uncertainties", "CORRELATED",
           "CHI2_P_VALUE"]

#: |correlation| above which two parameters are reported as trading off
CORRELATED = 0.9
#: a weighted fit whose chi^2 is less probable than this (chi^2 law with dof degrees of freedom)
#: does not fit within the error bars: its uncertainties are scaled by sqrt(reduced chi^2)
CHI2_P_VALUE = 1e-3


class BoundWarning(UserWarning):
    """A fitted value sits on its bound: the optimum may lie beyond it; its uncertainty is not
    meaningful."""


class CorrelationWarning(UserWarning):
    """Two fitted parameters trade off (|correlation| > 0.9): the data fix a combination."""


class FitQualityWarning(UserWarning):
    """The model does not fit within the data's error bars (an improbable chi^2): the
    uncertainties were scaled up by sqrt(reduced chi^2) rather than returned too small."""


def uncertainties(J: np.ndarray, residuals: np.ndarray, weighted: bool):
    """Covariance (P, P) from the weighted Jacobian at the optimum, cov = (J^T J)^-1, times the
    reduced chi^2 when the data carry no standard errors (then the noise is estimated from the
    residuals) or when the weighted chi^2 is improbable (p < ``CHI2_P_VALUE``: the model misses
    the data by more than their error bars, e.g. its own Monte Carlo noise or a missing
    parameter; the Birge ratio, never below 1). A direction the data cannot see (a zero
    singular value) gets infinite variance."""
    n, P = J.shape
    dof = max(n - P, 1)
    chi2 = float(residuals @ residuals)
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    tiny = s <= s.max() * 1e-10 if s.size and s.max() > 0 else np.ones_like(s, dtype=bool)
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, s) ** 2)
    cov = (Vt.T * inv) @ Vt
    for k in np.nonzero(tiny)[0]:  # unconstrained directions
        cov += np.outer(Vt[k], Vt[k]) * 1e30
    if not weighted or chi2_improbable(chi2, dof):
        cov = cov * max(chi2 / dof, 1.0 if weighted else 0.0)
    return cov, chi2, dof


def chi2_improbable(chi2: float, dof: int) -> bool:
    """Whether a chi^2 this large has probability below ``CHI2_P_VALUE`` for ``dof`` degrees of
    freedom (the fit's weighted residuals are then not the data's noise alone)."""
    from scipy.stats import chi2 as chi2_law
    return bool(np.isfinite(chi2) and chi2_law.sf(chi2, max(dof, 1)) < CHI2_P_VALUE)


def _correlation(cov):
    d = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(all="ignore"):
        rho = cov / np.outer(d, d)
    return np.where(np.isfinite(rho), np.clip(rho, -1, 1), 0.0), d


@dataclass
class FitResult:
    """Best values, uncertainties (1 sigma), the correlation matrix, warnings, the fitted stack
    and the curves (per measurement: wavelength, data, stderr, model, residual)."""

    names: list
    values: np.ndarray
    stderr: np.ndarray
    correlation: np.ndarray
    covariance: np.ndarray
    chi2: float
    dof: int
    weighted: bool
    on_bound: list
    curves: list
    stack: object
    model: str
    periods: int | None = None
    warnings: list = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / max(self.dof, 1)

    @property
    def best(self) -> dict:
        return dict(zip(self.names, self.values.tolist()))

    def correlated_pairs(self, threshold: float = CORRELATED) -> list:
        """(name_a, name_b, rho) of the pairs with |rho| > threshold."""
        P = len(self.names)
        return [(self.names[i], self.names[j], float(self.correlation[i, j]))
                for i in range(P) for j in range(i + 1, P) if abs(self.correlation[i, j]) > threshold]

    @classmethod
    def build(cls, names, x, J_weighted, residuals, weighted, lower, upper, curves, stack, model, **kw):
        cov, chi2, dof = uncertainties(J_weighted, residuals, weighted)
        rho, sd = _correlation(cov)
        span = upper - lower
        on_bound = [n for n, v, lo, hi, s in zip(names, x, lower, upper, span)
                    if min(v - lo, hi - v) <= 1e-6 * max(s, 1e-12)]
        res = cls(list(names), np.asarray(x, float), sd, rho, cov, chi2, dof, weighted, on_bound, curves,
                  stack, model, **kw)
        res._warn()
        return res

    def _warn(self) -> None:
        msgs = []
        if self.weighted and chi2_improbable(self.chi2, self.dof):
            msgs.append((FitQualityWarning, f"fit: the model misses the data by more than their error bars (reduced "
                                            f"chi2 {self.reduced_chi2:.3g} on {self.dof} degrees of freedom): the "
                                            f"uncertainties are scaled by sqrt({self.reduced_chi2:.3g}); check that the "
                                            f"model is the measurement's (its bins, mesh, incidence, stack) and, for a "
                                            f"dimpled model, give it more rays (its own Monte Carlo noise)"))
        for n in self.on_bound:
            msgs.append((BoundWarning, f"fit: {n} = {self.best[n]:.6g} sits on its bound; the optimum may lie "
                                       f"beyond it (widen bounds={{'{n}': (lo, hi)}}) and its uncertainty is not "
                                       f"meaningful"))
        for a, b, r in self.correlated_pairs():
            hint = (" (here the optical thickness n d)" if {_kind_of(a), _kind_of(b)} == {"d", "n"} else "")
            msgs.append((CorrelationWarning, f"fit: {a} and {b} trade off (correlation {r:+.3f}): the data fix "
                                             f"a combination of them{hint}, not each alone"))
        for category, text in msgs:
            self.warnings.append(text)
            warnings.warn(text, category, stacklevel=4)

    # ------------------------------------------------------------------ output
    def summary(self) -> str:
        lines = [f"fit ({self.model}{', ' + str(self.periods) + ' periods' if self.periods else ''}): "
                 f"chi2 = {self.chi2:.4g}, dof = {self.dof}, reduced chi2 = {self.reduced_chi2:.3g}"
                 + ("" if self.weighted else " (no stderr: noise estimated from the residuals)")]
        for n, v, s in zip(self.names, self.values, self.stderr):
            lines.append(f"  {n:>12s} = {v:.6g} +/- {s:.2g}" + ("  [on bound]" if n in self.on_bound else ""))
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        def clean(a):
            return [[_num(v) for v in row] for row in np.atleast_2d(a)]
        return {"model": self.model, "periods": self.periods,
                "parameters": {n: {"value": _num(v), "stderr": _num(s)}
                               for n, v, s in zip(self.names, self.values, self.stderr)},
                "correlation": {"names": self.names, "matrix": clean(self.correlation)},
                "correlated_pairs": [list(p) for p in self.correlated_pairs()],
                "on_bound": self.on_bound, "chi2": _num(self.chi2), "dof": self.dof,
                "reduced_chi2": _num(self.reduced_chi2), "weighted": self.weighted,
                "warnings": self.warnings, "stack": self.stack.to_dict() if self.stack is not None else None,
                "curves": [{k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()}
                           for c in self.curves],
                "meta": self.meta}

    def save_json(self, path, name: str = "path") -> None:
        """The report as JSON, written atomically (:func:`calidea_mi.files.atomic_write`)."""
        from ..files import atomic_write
        with atomic_write(path, "w", name=name) as fh:
            json.dump(self.to_dict(), fh, indent=2, allow_nan=False)
            fh.write("\n")

    def plot(self, path, name: str = "path") -> None:
        """Data with error bars, the fitted curve, and the residuals below (PNG, atomic)."""
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from ..files import atomic_path
        fig, (ax, axr) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
        for c in self.curves:
            label = f"{c['incidence_deg']:g} deg"
            err = c["stderr"] if c["stderr"] is not None else None
            ax.errorbar(c["wavelength_nm"], c["data"], yerr=err, fmt=".", ms=3, label=f"data {label}")
            ax.plot(c["wavelength_nm"], c["model"], "-", label=f"fit {label}")
            axr.plot(c["wavelength_nm"], c["residual"], ".", ms=3)
        axr.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("reflection factor")
        axr.set_ylabel("data - fit")
        axr.set_xlabel("wavelength [nm]")
        ax.legend(fontsize=8)
        ax.set_title(self.summary().splitlines()[0], fontsize=8)
        fig.tight_layout()
        with atomic_path(path, name=name) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        plt.close(fig)


def _kind_of(name: str) -> str:
    """'d' for a thickness parameter, 'n' for a real index, '' otherwise."""
    if name.endswith("_nm") or name == "gradient":
        return "d"
    return "n" if name.startswith("n") else ""


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None
