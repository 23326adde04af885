"""Fits and inverse design: from a measured spectrum back to the structure, and from a wanted
colour to a design (the solver's adjoint and Dr.Jit AD through recorded ray paths).

>>> import calidea_mi as cm
>>> result = cm.fit("measured.csv", "flat", free="period_nm,n_low,scale")   # doctest: +SKIP
>>> print(result.summary())                                                 # doctest: +SKIP
"""
from .measurement import Measurement, as_measurements
from .params import DEFAULT_BOUNDS, StackParameters
from .result import BoundWarning, CorrelationWarning, FitQualityWarning, FitResult
from .solve import fit
from .design import design, DesignResult
from .features import fit_features, fit_features_model, model_features, spectral_features

__all__ = ["fit", "Measurement", "as_measurements", "StackParameters", "DEFAULT_BOUNDS", "FitResult",
           "BoundWarning", "CorrelationWarning", "FitQualityWarning",
           "design", "DesignResult", "fit_features", "fit_features_model", "model_features", "spectral_features",
           "fit_geometry", "DimpledModel"]


def __getattr__(name):
    """The dimpled model and the geometry loop import Mitsuba: on first use."""
    if name == "DimpledModel":
        from .paths import DimpledModel
        return DimpledModel
    if name == "fit_geometry":
        from .geometry import fit_geometry
        return fit_geometry
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
