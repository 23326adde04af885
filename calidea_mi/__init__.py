"""calidea_mi: spectral rendering of structural colour on curved multilayers.

``import calidea_mi as cm`` gives the optics core (:class:`Stack`, :class:`Layer`, materials)
and registers the Mitsuba plugins (``multilayer``, ``rough_multilayer``) for the active Mitsuba
variant and every variant set afterwards.
"""
from __future__ import annotations

from . import _cli_interrupt as _cli_interrupt

_cli_interrupt.install_if_cli()  # the calidea CLI only: Ctrl-C during the imports below is one line

import importlib.util as _ilu  # noqa: E402
import sys as _sys  # noqa: E402
from pathlib import Path as _Path  # noqa: E402

__version__ = "0.1.0"


def _mount_source_plugins() -> None:
    """In a source checkout the top-level ``plugins/`` folder is ``calidea_mi.plugins`` (an
    installed package maps it there through setuptools' ``package-dir``)."""
    here = _Path(__file__).resolve().parent
    if (here / "plugins").is_dir() or "calidea_mi.plugins" in _sys.modules:
        return
    src = here.parent / "plugins"
    if not (src / "__init__.py").is_file():
        return
    spec = _ilu.spec_from_file_location("calidea_mi.plugins", src / "__init__.py",
                                        submodule_search_locations=[str(src)])
    module = _ilu.module_from_spec(spec)
    _sys.modules["calidea_mi.plugins"] = module
    globals()["plugins"] = module
    spec.loader.exec_module(module)


_mount_source_plugins()

from ._llvm import check_llvm, llvm_problem  # noqa: E402
from .optics import (Cauchy, ConstantIndex, Layer, Material, Response, Sellmeier,  # noqa: E402
                     Stack, Tabulated, as_material, builtin_names, material)

__all__ = ["Stack", "Layer", "Material", "ConstantIndex", "Cauchy", "Sellmeier", "Tabulated",
           "material", "as_material", "builtin_names", "Response", "check_llvm", "llvm_problem",
           "register_plugins"]


def register_plugins(variant: str | None = None) -> list[str]:
    """Register calidea_mi's Mitsuba plugins for ``variant`` (default: the active one)."""
    from .plugins import register
    return register(variant)


check_llvm()  # one warning line with the fix, instead of a JIT abort at the first render

from . import plugins  # noqa: E402

plugins.install()

from .spectrometer import (Detector, ForwardEngine, ForwardSample, MeasuredSpectrum,  # noqa: E402
                           Source, SpectralBins, flat_spectrum, measure, paper_setup, probe,
                           reciprocal_spectrum)

__all__ += ["Source", "Detector", "SpectralBins", "paper_setup", "MeasuredSpectrum", "measure",
            "ForwardEngine", "ForwardSample", "flat_spectrum", "reciprocal_spectrum", "probe"]

_SUBMODULES = ("bragg", "color", "geometry", "io", "plots", "render", "scenes", "spectrometer", "optics",
               "studies", "fitting", "multiscale")
#: functions of lazy submodules offered at the top level (``cm.sweep`` pulls in xarray, ``cm.fit``
#: scipy's optimizers, only when used)
_LAZY_FUNCTIONS = {"sweep": "studies", "open_sweep": "studies", "fit": "fitting", "design": "fitting",
                   "brdf": "multiscale", "brdf_table": "multiscale", "load_brdf_table": "multiscale"}


def __getattr__(name):
    """``cm.color``, ``cm.render``, ... imported on first use (they pull in colour-science,
    matplotlib or trimesh, which ``import calidea_mi`` alone does not need)."""
    if name in _SUBMODULES:
        import importlib
        module = importlib.import_module(f".{name}", __name__)
        globals()[name] = module
        return module
    if name in _LAZY_FUNCTIONS:
        value = getattr(__getattr__(_LAZY_FUNCTIONS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'calidea_mi' has no attribute {name!r}")
