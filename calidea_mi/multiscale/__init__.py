"""Multiscale: the dimpled surface's spectral BRDF from its microstructure (the forward engine
with a goniometer), its table over incidence and the documented file a macro-scale material
reads (docs/brdf.rst)."""
from .brdf import COMPONENTS, FORMAT, BrdfSetup, brdf
from .goniometer import Goniometer, HemisphereBins
from .table import brdf_table, fold_azimuth, load_brdf_table, write_brdf

__all__ = ["brdf", "BrdfSetup", "FORMAT", "COMPONENTS", "Goniometer", "HemisphereBins", "brdf_table",
           "fold_azimuth", "load_brdf_table", "write_brdf"]
