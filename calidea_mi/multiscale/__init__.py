"""Multiscale: the dimpled surface's spectral BRDF from its microstructure (the forward engine
with a goniometer), its table over incidence and the documented file a macro-scale material
reads (/BRDF_FORMAT.md)."""
from .brdf import COMPONENTS, FORMAT, BrdfSetup, brdf
from .goniometer import Goniometer, HemisphereBins

__all__ = ["brdf", "BrdfSetup", "FORMAT", "COMPONENTS", "Goniometer", "HemisphereBins"]
