"""The vocabulary of a sweep: the inputs of :func:`~calidea_mi.measure` a sweep can vary or fix.

Every name carries its unit (``incidence_deg``, ``radius_um``) and says where it goes: the
measurement itself, the forward engine's options, the paper's stack (:meth:`Stack.paper`), the
dimpled surface (:class:`~calidea_mi.geometry.DimpleLattice`), the source or the detector
(:func:`~calidea_mi.paper_setup`'s objects). The same names serve as swept dimensions of the
result and as fixed settings.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import numbers
from dataclasses import dataclass

from ..validate import finite_number, whole_number

__all__ = ["Parameter", "PARAMETERS", "SETTINGS_ONLY", "normalize_value", "measure_inputs",
           "point_seed", "canonical_json"]


@dataclass(frozen=True)
class Parameter:
    """One sweepable input: its name (a dimension of the result), unit, and target."""

    name: str
    units: str
    group: str      # measure, engine, stack, surface, source, detector
    target: str     # the keyword it sets in that group
    kind: type      # float, int, str or bool
    doc: str


def _p(name, units, group, target, kind, doc):
    return Parameter(name, units, group, target, kind, doc)


PARAMETERS = {p.name: p for p in (
    _p("incidence_deg", "deg", "measure", "incidence_deg", float, "polar angle of the source"),
    _p("engine", "", "measure", "engine", str, "forward or reciprocal"),
    _p("rays", "", "measure", "rays", int, "source rays (forward) or samples (reciprocal)"),
    _p("batches", "", "measure", "batches", int, "independent batches for the error bars"),
    _p("flat", "", "measure", "flat", bool, "the flat stack instead of the dimpled surface"),
    _p("polarization", "", "measure", "polarization", str, "stokes or average (engine's model)"),
    _p("triangles_per_cell", "", "measure", "triangles_per_cell", int, "mesh resolution"),
    _p("preset", "", "measure", "preset", str, "mesh preset ('paper': 352 triangles)"),
    _p("max_bounces", "", "engine", "max_bounces", int, "longest path kept (forward)"),
    _p("collapse", "", "engine", "collapse", float, "the paper's i_c (forward)"),
    _p("wavelengths_per_bin", "", "engine", "wavelengths_per_bin", int, "quadrature nodes (forward)"),
    _p("illumination", "", "engine", "illumination", str, "source or cell (forward)"),
    _p("layer_thickness_nm", "nm", "stack", "thickness_nm", float, "layer thickness of Stack.paper"),
    _p("n_layers", "", "stack", "n_layers", int, "number of layers of Stack.paper"),
    _p("n_high", "", "stack", "n_high", float, "high index of Stack.paper (air side)"),
    _p("n_low", "", "stack", "n_low", float, "low index of Stack.paper"),
    _p("substrate_n", "", "stack", "substrate", float, "substrate index of Stack.paper"),
    _p("period_um", "um", "surface", "period_um", float, "lattice parameter a"),
    _p("radius_um", "um", "surface", "radius_um", float, "dip opening radius r"),
    _p("depth_um", "um", "surface", "depth_um", float, "dip depth (default: hemisphere)"),
    _p("lattice", "", "surface", "lattice", str, "square or hexagonal"),
    _p("corrugation_um", "um", "surface", "corrugation_um", float, "RMS corrugation height"),
    _p("corrugation_length_um", "um", "surface", "corrugation_length_um", float, "its correlation length"),
    _p("center_jitter_um", "um", "surface", "center_jitter_um", float, "dip centre jitter"),
    _p("radius_jitter_um", "um", "surface", "radius_jitter_um", float, "dip radius jitter"),
    _p("surface_seed", "", "surface", "seed", int, "seed of the surface's random realisation"),
    _p("azimuth_deg", "deg", "source", "azimuth_deg", float, "azimuth of the source"),
    _p("source_radius_um", "um", "source", "radius_um", float, "beam cross-section radius"),
    _p("source_distance_um", "um", "source", "distance_um", float, "source distance"),
    _p("source_shape", "", "source", "shape", str, "hexagon or disk"),
    _p("focus_um", "um", "source", "focus_um", float, "focus distance (unset: collimated)"),
    _p("source_polarization", "", "source", "polarization", str, "unpolarized, s or p"),
    _p("detector_polar_deg", "deg", "detector", "polar_deg", float, "detector polar angle (unset: specular)"),
    _p("detector_azimuth_deg", "deg", "detector", "azimuth_deg", float, "detector azimuth"),
    _p("detector_distance_um", "um", "detector", "distance_um", float, "detector distance"),
    _p("aperture_um", "um", "detector", "aperture_um", float, "detector aperture"),
    _p("detector_shape", "", "detector", "shape", str, "hexagon or disk"),
    _p("analyzer_deg", "deg", "detector", "analyzer_deg", float, "linear analyzer angle"),
)}

#: settings a sweep fixes but cannot vary (they shape every point's result alike)
SETTINGS_ONLY = {"bin_width_nm": "detector bin width [nm] (the wavelength dimension)",
                 "cells": "(n, m) finite patch instead of one periodic cell",
                 "stack": "a Stack (instead of Stack.paper's parameters)",
                 "surface": "a DimpleLattice the surface parameters modify"}


def normalize_value(name: str, value):
    """``value`` of parameter ``name`` as a plain Python value of its kind (one-line errors)."""
    kind = PARAMETERS[name].kind
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()            # NumPy scalars
    if kind is float:
        return finite_number(name, value)
    if kind is int:
        return whole_number(name, value)
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be True or False, got {value!r}")
        return value
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {value!r}")
    return value


def _groups(values: dict) -> dict:
    groups = {g: {} for g in ("measure", "engine", "stack", "surface", "source", "detector")}
    for name, v in values.items():
        if name in PARAMETERS:
            p = PARAMETERS[name]
            groups[p.group][p.target] = v
    return groups


def measure_inputs(settings: dict, point: dict, seed: int) -> dict:
    """The keyword arguments of :func:`~calidea_mi.measure` for one point of a sweep (cheap:
    builds the stack, surface, source and detector objects; no mesh, no JIT)."""
    from ..geometry import DimpleLattice
    from ..optics import Stack
    from ..spectrometer.setup import paper_setup
    g = _groups({**settings, **point})
    if g["stack"] and settings.get("stack") is not None:
        raise ValueError(f"{', '.join(sorted(g['stack']))}: parameters of Stack.paper cannot be "
                         f"combined with a given stack")
    stack = Stack.paper(**g["stack"]) if settings.get("stack") is None else settings["stack"]
    surface = DimpleLattice.paper() if settings.get("surface") is None else settings["surface"]
    if g["surface"]:
        surface = surface.replace(**g["surface"])
    m = g["measure"]
    incidence = m.pop("incidence_deg", 15.0)
    src, det = paper_setup(incidence, bin_width_nm=settings.get("bin_width_nm", 1.0))
    src = dataclasses.replace(src, **g["source"]) if g["source"] else src
    det = dataclasses.replace(det, **g["detector"]) if g["detector"] else det
    kwargs = dict(m, stack=stack, surface=surface, source=src, detector=det, seed=seed,
                  cells=settings.get("cells"), bin_width_nm=settings.get("bin_width_nm", 1.0))
    kwargs.update(g["engine"])
    return {"incidence_deg": incidence, **kwargs}


def canonical_json(obj) -> str:
    """A stable text form (sorted keys, repr floats) for hashing definitions and points."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_jsonable)


def _jsonable(obj):
    """The JSON form of a definition's object: its own (``to_dict``: a Stack in the form
    ``Stack.from_dict`` reads back; a raw dataclass dump of it could not be plotted), else its
    dataclass fields, list or number."""
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, numbers.Number):
        return float(obj)
    raise TypeError(f"cannot describe {type(obj).__name__} in a sweep definition")


def point_seed(sweep_seed: int, point: dict) -> int:
    """The seed of one point: SHA-256 of the sweep seed and the point's values, so it does not
    depend on the order of points or on which worker runs it (Python's ``hash()`` is salted
    per process). 31 bits: a valid seed of every engine (the reciprocal engine folds its
    per-batch Mitsuba seeds into 32 bits)."""
    digest = hashlib.sha256(canonical_json([int(sweep_seed), point]).encode()).digest()
    return int.from_bytes(digest[:4], "little") >> 1
