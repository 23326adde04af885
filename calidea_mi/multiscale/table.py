"""The BRDF table over incidence, its resumable store and its file (/BRDF_FORMAT.md).

The file
--------
One ``xarray.Dataset`` saved as NetCDF-4 (``.nc``, engine h5netcdf) or Zarr (``.zarr``):

* dims ``theta_i_deg`` (incidence polar angles, in [0, 90)), ``phi_i_deg`` (incidence azimuths
  in the square lattice's fundamental domain [0, 45]: C4v symmetry), ``wavelength_nm`` (bin
  centres; ``wavelength_edge_nm`` the edges), ``theta_o_deg`` / ``phi_o_deg`` (outgoing bin
  centres; ``theta_o_edge_deg`` from 0 to 90, ``phi_o_edge_deg`` from 0 to 360);
* ``brdf`` and ``brdf_stderr`` (theta_i, phi_i, wavelength, theta_o, phi_o) float32 [1/sr]: the
  tabulated lobe averaged over each outgoing bin, without the flat ground's mirror lobe;
  optional ``brdf_one_bounce`` / ``brdf_two_bounce`` / ``brdf_three_plus`` (+ ``_stderr``);
* ``delta_weight`` (theta_i, phi_i, wavelength): the exact mirror lobe's reflectance
  ``flat_share x R_stack(theta_i, lambda)``; ``albedo`` (+ ``albedo_stderr``) = delta_weight +
  sum(brdf x projected solid angle), the escaping power per unit incident power;
  ``delta_weight_mc`` (+ stderr): the Monte Carlo's own estimate of the mirror lobe (a check);
  ``point_seed`` (theta_i, phi_i): each incidence's seed; ``flat_share`` (scalar);
* attributes ``format = "calidea_mi.brdf/1"``, ``symmetry = "C4v"``, ``stack_json``,
  ``radius_um``, ``period_um``, ``depth_um``, ``triangles_per_cell``, ``rays_per_incidence``,
  ``seed``, ``illumination = "cell"``, ``polarization = "unpolarized"``, ``calidea_mi_version``,
  ``created_utc``.

A bin's projected solid angle is ``0.5 (sin^2 theta_1 - sin^2 theta_0) (phi_1 - phi_0)``.
Directions point away from the surface (the incident one towards the light); the specular
direction of (theta_i, phi_i) is (theta_i, phi_i + 180).

Symmetry
--------
The square lattice is invariant under C4v (rotations by 90 deg, mirrors x, y, x = y), and so
is its BRDF: f(g i, g o) = f(i, o). :func:`fold_azimuth` gives the operation that brings an
incidence azimuth into [0, 45] (phi -> sign * phi + shift); apply the same to phi_o.

The table is built point by point (:func:`brdf_table`); each point is one
:func:`~calidea_mi.multiscale.brdf.brdf` measurement, with its seed from
:func:`calidea_mi.studies.point_seed` (independent of the order and of the other points), saved
whole into a store folder as it finishes (one NetCDF file per incidence, renamed into place),
so an interrupted build resumes where it stopped.
"""
from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path

import numpy as np

from .brdf import FORMAT, BrdfSetup, brdf, setup_with

__all__ = ["brdf_table", "fold_azimuth", "apply_fold", "unapply_fold", "write_brdf", "load_brdf_table",
           "BrdfFileError", "DIMS"]

DIMS = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
#: variables every BRDF file has, with their dims
REQUIRED = {"brdf": DIMS, "brdf_stderr": DIMS, "delta_weight": DIMS[:3], "albedo": DIMS[:3],
            "albedo_stderr": DIMS[:3], "flat_share": ()}


def fold_azimuth(phi_deg, dr=None):
    """(folded, sign, shift): the C4v operation ``phi -> sign * phi + shift`` (mod 360) that
    brings the azimuth ``phi_deg`` into [0, 45] [deg]; the outgoing azimuth maps the same way
    (:func:`apply_fold`). NumPy arrays, or with ``dr`` (the ``drjit`` module) Dr.Jit arrays: one
    definition for the table's NumPy code and the plugin's Dr.Jit code."""
    floor, select = (np.floor, np.where) if dr is None else (dr.floor, dr.select)
    phi = np.asarray(phi_deg, dtype=np.float64) if dr is None else phi_deg
    phi = phi - 360.0 * floor(phi / 360.0)
    k = floor(phi / 90.0)
    lower = phi - 90.0 * k <= 45.0
    sign = select(lower, 1.0, -1.0)
    shift = select(lower, 360.0 - 90.0 * k, 90.0 * (k + 1))
    shift = shift - 360.0 * floor(shift / 360.0)
    return apply_fold(phi, sign, shift, dr), sign, shift


def apply_fold(phi_deg, sign, shift, dr=None):
    """``sign * phi + shift`` wrapped into [0, 360) [deg] (NumPy, or Dr.Jit with ``dr``)."""
    floor = np.floor if dr is None else dr.floor
    x = sign * phi_deg + shift
    return x - 360.0 * floor(x / 360.0)


def unapply_fold(phi_folded_deg, sign, shift, dr=None):
    """The inverse of :func:`apply_fold` (sign is +-1): ``sign * (phi - shift)`` in [0, 360)."""
    floor = np.floor if dr is None else dr.floor
    x = sign * (phi_folded_deg - shift)
    return x - 360.0 * floor(x / 360.0)


def _grid(name: str, values, lo: float, hi: float, hi_open: bool) -> np.ndarray:
    """The sorted grid of ``values`` [deg], each finite, in [lo, hi] (or [lo, hi)), none repeated."""
    given = np.asarray(values, dtype=np.float64).ravel()
    v = np.unique(given)
    if v.size < given.size:
        twice = sorted({float(x) for x in given if np.count_nonzero(given == x) > 1})
        raise ValueError(f"{name} repeats {', '.join(f'{x:g}' for x in twice)}: give each incidence once")
    if v.size == 0 or not np.all(np.isfinite(v)) or v[0] < lo or v[-1] > hi or (hi_open and v[-1] >= hi):
        shown = ", ".join(f"{x:g}" for x in np.asarray(values, dtype=np.float64).ravel())
        raise ValueError(f"{name} must be finite values in [{lo:g}, {hi:g}{')' if hi_open else ']'}, got {shown}")
    return v


def brdf_table(theta_i_deg, phi_i_deg=(0.0,), *, rays: int = 2 ** 20, batches: int = 8, seed: int = 0,
               setup: BrdfSetup | None = None, store=None, on_point=None, components: bool = False,
               **options):
    """The BRDF over a grid of incidences, as one Dataset of the BRDF file (see the module doc).

    Parameters
    ----------
    theta_i_deg : sequence of float
        Incidence polar angles [deg] in [0, 90).
    phi_i_deg : sequence of float
        Incidence azimuths [deg] in C4v's fundamental domain [0, 45] (fold others with
        :func:`fold_azimuth`).
    rays, batches, seed : per incidence (each point's seed is derived from ``seed``).
    setup : BrdfSetup, optional (or its fields as keywords, e.g. ``preset="paper"``)
    store : path, optional
        A folder the points are saved to as they finish; rerunning the same table resumes it;
        a store of another table is refused.
    on_point : callable, optional
        ``on_point(theta_i, phi_i, done, total)`` after each point.
    components : bool
        Keep the per-bounce parts of the lobe.
    """
    from ..studies import point_seed
    from ..validate import whole_number
    setup = setup_with(setup, options)
    if abs(90.0 / setup.phi_step_deg - round(90.0 / setup.phi_step_deg)) > 1e-6:
        raise ValueError(f"phi_step_deg must divide 90 deg (C4v maps the outgoing bins onto each other), "
                         f"got {setup.phi_step_deg!r}")
    thetas = _grid("theta_i_deg", theta_i_deg, 0.0, 90.0, True)
    phis = _grid("phi_i_deg", phi_i_deg, 0.0, 45.0, False)
    batches = whole_number("batches", batches, 2)
    rays = whole_number("rays", rays, batches)
    seed = whole_number("seed", seed, 0)
    ident = _identity(setup, thetas, phis, rays, batches, seed, components, options)
    points = list(itertools.product(range(len(thetas)), range(len(phis))))
    done = {}

    def measure(i, j):
        p = {"incidence_deg": float(thetas[i]), "azimuth_deg": float(phis[j])}
        s = point_seed(seed, p)
        ds = brdf(thetas[i], phis[j], rays=rays, batches=batches, seed=s, setup=setup,
                  components=components, **options)
        ds["point_seed"] = (("theta_i_deg", "phi_i_deg"), np.array([[s]], dtype=np.int64))
        return ds

    if store is None:
        for n, (i, j) in enumerate(points, start=1):
            done[i, j] = measure(i, j)
            if on_point is not None:
                on_point(float(thetas[i]), float(phis[j]), n, len(points))
    else:
        done = _run_in_store(Path(store), ident, points, measure, on_point, thetas, phis)
    return _assemble(done, thetas, phis, seed)


def _identity(setup, thetas, phis, rays, batches, seed, components, options) -> dict:
    """What identifies a table (a store holds one): its settings and grid, and their hash."""
    from ..studies.parameters import canonical_json
    public = {"setup": {f: getattr(setup, f) for f in setup.__dataclass_fields__},
              "theta_i_deg": thetas.tolist(), "phi_i_deg": phis.tolist(), "rays": rays, "batches": batches,
              "seed": seed, "components": components, "options": options}
    text = canonical_json(public)
    return {"id": hashlib.sha256(text.encode()).hexdigest()[:32], "definition": json.loads(text)}


def _run_in_store(path: Path, ident: dict, points, measure, on_point, thetas, phis) -> dict:
    """Measure the points missing from the store folder ``path``, saving each as it finishes."""
    from ..files import OutputError, atomic_write, output_lock
    if path.exists() and not path.is_dir():
        raise OutputError(f"store {str(path)!r} is a file; a BRDF table store is a folder")
    done = {}
    with output_lock(path, "store"):
        path.mkdir(parents=True, exist_ok=True)
        marker = path / "brdf_table.json"
        if marker.exists():
            try:
                old = json.loads(marker.read_text())
            except (ValueError, UnicodeDecodeError):
                old = None
            if not isinstance(old, dict):
                raise OutputError(f"store {str(path)!r}: {marker.name} is not a BRDF table store's record; "
                                  f"choose another folder")
            if old.get("id") != ident["id"]:
                raise OutputError(f"store {str(path)!r} holds another BRDF table; rerun the same table to "
                                  f"resume it, or choose another folder")
        elif any(path.iterdir()):
            raise OutputError(f"store {str(path)!r} exists and is not a BRDF table store; choose another folder")
        else:
            with atomic_write(marker, name="store") as fh:
                json.dump(ident, fh, indent=1, sort_keys=True)
        for n, (i, j) in enumerate(points, start=1):
            point_file = path / f"point_{i:03d}_{j:03d}.nc"
            if not point_file.exists():
                write_brdf(measure(i, j), point_file, overwrite=False, name="store")
            done[i, j] = load_brdf_table(point_file)
            if on_point is not None:
                on_point(float(thetas[i]), float(phis[j]), n, len(points))
    return done


def _assemble(done: dict, thetas, phis, seed: int):
    """One Dataset over (theta_i, phi_i) from the points' one-incidence Datasets."""
    import xarray as xr
    first = done[0, 0]
    data = {}
    for name, var in first.data_vars.items():
        if "theta_i_deg" not in var.dims:
            data[name] = var
            continue
        shape = (len(thetas), len(phis)) + var.shape[2:]
        arr = np.empty(shape, dtype=var.dtype)
        for (i, j), ds in done.items():
            arr[i, j] = ds[name].values[0, 0]
        data[name] = (var.dims, arr)
    coords = {k: v for k, v in first.coords.items() if k not in ("theta_i_deg", "phi_i_deg")}
    coords.update(theta_i_deg=("theta_i_deg", thetas), phi_i_deg=("phi_i_deg", phis))
    attrs = {k: v for k, v in first.attrs.items()
             if not k.startswith("ledger_") and k not in ("wall_s", "partial", "created_utc")}
    import time
    attrs.update(seed=int(seed), created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 wall_s=round(float(sum(ds.attrs.get("wall_s", 0.0) for ds in done.values())), 3))
    return xr.Dataset(data, coords=coords, attrs=attrs)


def write_brdf(ds, path, overwrite: bool = False, name: str = "path") -> Path:
    """Write a BRDF Dataset as NetCDF-4 (``.nc``, h5netcdf, zlib-compressed) or Zarr (``.zarr``),
    atomically; an existing file is refused unless ``overwrite``. Returns the path."""
    from ..files import OutputError, atomic_path
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".nc", ".zarr"):
        raise OutputError(f"{name} must end in .nc (NetCDF) or .zarr, got {str(p)!r}")
    if p.exists() and not overwrite:
        raise OutputError(f"{name} {str(p)!r} exists; choose another name (outputs are never overwritten)")
    if ds.attrs.get("format") != FORMAT:
        raise ValueError(f"not a BRDF Dataset (format {ds.attrs.get('format')!r}, expected {FORMAT!r})")
    _validate(ds, f"{name} {str(p)!r}")       # never write a file that load_brdf_table refuses
    _validate_values(ds, f"{name} {str(p)!r}")
    if suffix == ".zarr":
        _write_zarr(ds, p, overwrite, name)
        return p
    enc = {v: {"zlib": True, "complevel": 4} for v in ds.data_vars if ds[v].ndim >= 3}
    with atomic_path(p, name) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf", encoding=enc, invalid_netcdf=False)
    return p


def _write_zarr(ds, p: Path, overwrite: bool, name: str) -> None:
    """A Zarr folder that appears whole or not at all (:func:`calidea_mi.files.atomic_folder`;
    with ``overwrite`` the old folder is kept until the new one is complete)."""
    from ..files import atomic_folder
    with atomic_folder(p, name, replace=overwrite) as tmp:
        ds.to_zarr(tmp, mode="w", consolidated=False)


class BrdfFileError(ValueError):
    """A missing or invalid BRDF file; the one-line message names the file (and, for a plugin,
    its parameter) and the offending value."""


def load_brdf_table(path, name: str = "BRDF file"):
    """Read a BRDF file (``.nc`` or ``.zarr``) into memory, refusing with a one-line
    :class:`BrdfFileError` (``"{name} '{path}': ..."``) one whose ``format``, variables, dims,
    grids or values are not those of the file format (see the module doc).

    Parameters
    ----------
    path : str or Path
    name : str
        What the file is to the caller, leading each error (a plugin passes
        ``"dimpled_multilayer: parameter 'filename'"``).
    """
    import xarray as xr
    if not isinstance(path, (str, Path)) or not str(path).strip():
        raise TypeError(f"path must be a BRDF file name (.nc or .zarr), got {path!r}")
    p = Path(path)
    where = f"{name} {str(p)!r}"
    if not p.exists():
        raise BrdfFileError(f"{where}: no such file")
    if p.is_dir() != (p.suffix.lower() == ".zarr"):
        raise BrdfFileError(f"{where}: is not a BRDF file (a .zarr one is a folder, a .nc one a file)")
    try:
        if p.suffix.lower() == ".zarr" or p.is_dir():
            with xr.open_zarr(p, consolidated=False) as ds:
                ds = ds.load()
        else:
            with xr.open_dataset(p, engine="h5netcdf") as ds:
                ds = ds.load()
    except Exception as e:   # any reader failure: not a table
        first = (str(e).strip().splitlines() or [""])[0]
        raise BrdfFileError(f"{where}: is not a readable BRDF file ({type(e).__name__}: {first})") from None
    _validate(ds, where)
    _validate_values(ds, where)
    return ds


def _validate(ds, where: str) -> None:
    """Format, variables, dims and grids, or a one-line BrdfFileError."""
    def fail(what):
        raise BrdfFileError(f"{where}: {what}")
    fmt = ds.attrs.get("format")
    if fmt != FORMAT:
        fail(f"is not a {FORMAT} table (format {fmt!r})")
    edges = {"wavelength_nm": "wavelength_edge_nm", "theta_o_deg": "theta_o_edge_deg", "phi_o_deg": "phi_o_edge_deg"}
    missing = [v for v in list(REQUIRED) + list(edges.values()) if v not in ds.variables]
    if missing:
        fail(f"lacks the variable(s) {', '.join(missing)}")
    for var, dims in REQUIRED.items():
        if tuple(ds[var].dims) != dims:
            fail(f"{var} has dims {tuple(ds[var].dims)}, expected {dims}")
    for dim in DIMS:
        c = np.asarray(ds[dim].values, dtype=np.float64)
        if not (np.all(np.isfinite(c)) and np.all(np.diff(c) > 0)):
            fail(f"{dim} must be finite and increasing, got {_shown(c)}")
        if dim in edges:
            e = np.asarray(ds[edges[dim]].values, dtype=np.float64)
            if len(e) != len(c) + 1 or not np.all((e[:-1] < c) & (c < e[1:])):
                fail(f"{edges[dim]} must be the {len(c) + 1} edges around {dim}, got {_shown(e)}")
    for dim, lo, hi in (("theta_i_deg", 0.0, 90.0), ("phi_i_deg", 0.0, 45.0)):
        c = ds[dim].values
        if c.min() < lo or c.max() > hi or (dim == "theta_i_deg" and c.max() >= hi):
            fail(f"{dim} must lie in [{lo:g}, {hi:g}{')' if dim == 'theta_i_deg' else ']'}, got {_shown(c)}")
    for edge, hi, uniform in (("theta_o_edge_deg", 90.0, False), ("phi_o_edge_deg", 360.0, True)):
        e = np.asarray(ds[edge].values, dtype=np.float64)
        if abs(e[0]) > 1e-6 or abs(e[-1] - hi) > 1e-6 or (uniform and np.ptp(np.diff(e)) > 1e-6 * hi):
            fail(f"{edge} must run {'uniformly ' if uniform else ''}from 0 to {hi:g}, got {_shown(e)}")


def _validate_values(ds, where: str) -> None:
    """The lobe, its error bars, the delta weight and the albedo are finite and >= 0 (a NaN or
    negative BRDF would poison every render that reads it); flat_share in [0, 1]; a stack for
    a delta lobe."""
    for var in ("brdf", "brdf_stderr", "delta_weight", "albedo", "albedo_stderr"):
        if var not in ds.variables:
            continue
        v = ds[var].values
        if not np.all(np.isfinite(v)):
            raise BrdfFileError(f"{where}: {var} must be finite and >= 0: it has "
                                f"{int(np.count_nonzero(~np.isfinite(v)))} NaN or infinite values")
        if v.size and float(v.min()) < 0:
            raise BrdfFileError(f"{where}: {var} must be finite and >= 0: it has negative values "
                                f"(min {float(v.min()):g})")
    share = float(ds["flat_share"])
    if not 0 <= share <= 1:
        raise BrdfFileError(f"{where}: flat_share must be in [0, 1], got {share!r}")
    if not ds.attrs.get("stack_json") and np.any(ds["delta_weight"].values > 0):
        raise BrdfFileError(f"{where}: has a delta lobe but no stack_json attribute (the stack to evaluate it)")


def _shown(values) -> str:
    """A short text of a grid for an error line."""
    v = np.asarray(values, dtype=np.float64).ravel()
    text = ", ".join(f"{x:g}" for x in v[:8])
    return f"[{text}{', ...' if v.size > 8 else ''}]"
