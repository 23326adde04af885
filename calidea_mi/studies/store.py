"""The sweep's labelled result and its Zarr store (one chunk per point, written as points finish).

A store holds any Dataset whose ``done`` (and ``seed``) variables span the point dims: a spectrum
sweep's (:func:`empty_dataset`) or a BRDF table's (:mod:`calidea_mi.multiscale.table`), each
point's variables over whatever further dims the measurement has.

Why Zarr: a point's result is a few small chunks (one per variable) written in place, each by
zarr's own atomic write (a temporary file renamed over the chunk), so finished points land
while others run and nothing already stored is rewritten. A NetCDF/HDF5 file would be rewritten
whole or updated in place, where a kill midway can corrupt the file. The ``done`` flag of a
point is written last, so a point counts as finished only once all its variables are stored:
Ctrl-C (or a kill) loses only the points in flight. The store is written only by the process
that runs :func:`~calidea_mi.studies.sweep` (workers return results to it), so workers need no
shared file system.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..files import OutputError
from .parameters import PARAMETERS

__all__ = ["VARIABLES", "empty_dataset", "point_arrays", "create_store", "open_store", "write_point",
           "finished_mask", "read_store", "SweepStoreError"]

COMPONENTS = ("one_bounce", "two_bounce", "three_plus")
#: every variable of a sweep over (point dims..., wavelength_nm)
VARIABLES = ("reflectance", "stderr", "flat", *COMPONENTS, *(f"{c}_stderr" for c in COMPONENTS))
_DOC = {"reflectance": "reflection factor (fraction of the source's power at the detector)",
        "stderr": "standard error of reflectance", "flat": "flat stack's R at the incidence",
        "one_bounce": "paths with one reflection", "two_bounce": "paths with two reflections",
        "three_plus": "paths with three or more"}


#: keys a sweep's public definition gained (its store holds what they name), and since when: a
#: store without them is an older version's, which cannot be resumed (not "another sweep")
ADDED_KEYS = {"paths": "BRDF tables counted their Monte Carlo paths per bin ('paths')",
              "phi_cells": "BRDF tables pooled the azimuth bins near the pole into cells ('phi_o_cell_bins')",
              "symmetry": "hexagonal BRDF tables were folded by C6v (their cells tile 60 deg)"}


class SweepStoreError(OutputError):
    """A store that belongs to another sweep, or is not a sweep store."""


def _string_array(values):
    return np.array(values, dtype=np.dtypes.StringDType())


def _coordinate(name, values):
    v = _string_array(values) if PARAMETERS[name].kind is str else np.asarray(values)
    return v


def empty_dataset(definition: dict):
    """The sweep's Dataset with every result NaN and ``done`` False (the store's skeleton)."""
    import xarray as xr
    dims, coords = list(definition["dims"]), {}
    shape = [len(definition["coords"][d]) for d in dims] if definition["mode"] == "grid" \
        else [len(definition["points"])]
    if definition["mode"] == "grid":
        for d in dims:
            coords[d] = (d, _coordinate(d, definition["coords"][d]), {"units": PARAMETERS[d].units,
                                                                       "long_name": PARAMETERS[d].doc})
    else:
        for d in definition["names"]:
            coords[d] = ("point", _coordinate(d, [p[d] for p in definition["points"]]),
                         {"units": PARAMETERS[d].units, "long_name": PARAMETERS[d].doc})
        dims = ["point"]
    wl = np.asarray(definition["wavelength_nm"], dtype=np.float64)
    coords["wavelength_nm"] = ("wavelength_nm", wl, {"units": "nm", "long_name": "detector bin centre"})
    full = tuple(shape) + (len(wl),)
    data = {}
    for v in VARIABLES:
        base = v.removesuffix("_stderr")
        doc = _DOC[v] if v in _DOC else f"standard error of {base}"
        data[v] = (dims + ["wavelength_nm"], np.full(full, np.nan), {"units": "1", "long_name": doc})
    data["seed"] = (dims, np.zeros(shape, dtype=np.int64), {"long_name": "the point's seed"})
    data["done"] = (dims, np.zeros(shape, dtype=bool), {"long_name": "the point is measured"})
    attrs = {"title": "calidea_mi sweep", "sweep_id": definition["id"],
             "sweep_definition": json.dumps(definition["public"], sort_keys=True),
             **definition["attrs"]}
    return xr.Dataset(data, coords=coords, attrs=attrs)


def point_arrays(spectrum) -> dict:
    """The per-wavelength arrays of one measured point, by variable name (NaN where missing)."""
    ds = spectrum.to_xarray()
    return {v: (ds[v].values if v in ds else np.full(len(spectrum.wavelength_nm), np.nan)) for v in VARIABLES}


def _encoding(ds) -> dict:
    """One chunk per point: 1 along the point dims (those of ``done``), whole along the others."""
    point_dims = set(ds["done"].dims)
    enc = {}
    for name, var in ds.data_vars.items():
        enc[name] = {"chunks": tuple(1 if d in point_dims else var.sizes[d] for d in var.dims)}
    return enc


def create_store(path: Path, template, name: str = "store") -> None:
    """Write the skeleton (every chunk NaN, no point done) to a new store at ``path``, whole
    or not at all (:func:`calidea_mi.files.atomic_folder`)."""
    from ..files import atomic_folder
    with atomic_folder(path, name) as tmp:
        template.to_zarr(tmp, mode="w", encoding=_encoding(template), consolidated=False)


def open_store(path: Path, definition: dict, name: str = "store"):
    """The zarr group of an existing store of *this* sweep; refuses another sweep's store."""
    import zarr
    try:
        group = zarr.open_group(str(path), mode="r+")
        stored = group.attrs.get("sweep_id")
    except Exception:  # noqa: BLE001 - any unreadable folder is "not a sweep store"
        stored = None
    if stored is None:
        raise SweepStoreError(f"{name} {str(path)!r} exists and is not a calidea_mi sweep store; "
                              f"choose another path")
    if stored != definition["id"]:
        old = json.loads(group.attrs.get("sweep_definition", "{}"))
        kinds = [_kind(d) for d in (old, definition["public"])]
        if None not in kinds and kinds[0] != kinds[1]:    # (every field then "differs", even those alike)
            raise SweepStoreError(f"{name} {str(path)!r} holds a {kinds[0]}, not a {kinds[1]}; choose another path")
        diff = sorted(k for k in set(old) | set(definition["public"]) if old.get(k) != definition["public"].get(k))
        added = [k for k in diff if k in ADDED_KEYS and k not in old]
        if added and added == diff:
            raise SweepStoreError(f"{name} {str(path)!r} was begun by an older calidea_mi, before "
                                  f"{ADDED_KEYS[added[0]]}: it cannot be resumed; start again in another folder")
        detail = [p for k in diff for p in _differences(old.get(k), definition["public"].get(k), k)]
        shown = ", ".join(detail[:6]) + (", ..." if len(detail) > 6 else "")
        raise SweepStoreError(f"{name} {str(path)!r} holds another sweep (differs in: {shown or '?'}); "
                              f"rerun the same sweep to resume it, or choose another path")
    return group


def _kind(public: dict) -> str | None:
    """What a sweep definition sweeps: a BRDF table (calidea brdf), spectra (calidea sweep, which
    names its swept parameters) or, unrecognised, None."""
    if public.get("table") == "calidea_mi.brdf":
        return "BRDF table (calidea brdf --store)"
    return "sweep of spectra (calidea sweep)" if "sweep" in public else None


def _differences(old, new, where: str) -> list:
    """The dotted paths at which two sweep definitions' values differ (``setup.surface.depth_um``):
    into dictionaries on both sides, else ``where`` itself."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [p for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)
                for p in _differences(old.get(k), new.get(k), f"{where}.{k}")]
    return [where]


def finished_mask(group) -> np.ndarray:
    """Which points of the store are finished (their ``done`` flag, written last)."""
    return np.asarray(group["done"][...], dtype=bool)


def write_point(group, index: tuple, arrays: dict, seed: int) -> None:
    """Store one point's arrays (by variable name: the point's slice of each, e.g. a spectrum
    over ``wavelength_nm``), then its seed, then its ``done`` flag (last: a point counts as
    finished only when everything else is there)."""
    for v, a in arrays.items():
        group[v][index] = a
    group["seed"][index] = seed
    group["done"][index] = True


def read_store(path, name: str = "store"):
    """The Dataset of a sweep store (loaded into memory; ``done`` says which points are in)."""
    import xarray as xr
    p = Path(path)
    if not (p / "zarr.json").is_file():
        raise FileNotFoundError(f"{name} {str(p)!r} is not a sweep store (no zarr.json)")
    with xr.open_zarr(p, consolidated=False) as ds:
        if "sweep_id" not in ds.attrs:
            raise SweepStoreError(f"{name} {str(p)!r} is a Zarr store but not a calidea_mi sweep")
        return ds.load()
