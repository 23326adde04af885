"""The BRDF table over incidence, its resumable store and its file (docs/brdf.rst).

The file
--------
One ``xarray.Dataset`` saved as NetCDF-4 (``.nc``, engine h5netcdf) or Zarr (``.zarr``):

* dims ``theta_i_deg`` (incidence polar angles, in [0, 90)), ``phi_i_deg`` (incidence azimuths
  in the lattice's fundamental domain: [0, 45] for the square lattice's C4v symmetry, [0, 30]
  for the hexagonal one's C6v), ``wavelength_nm`` (bin
  centres; ``wavelength_edge_nm`` the edges), ``theta_o_deg`` / ``phi_o_deg`` (outgoing bin
  centres; ``theta_o_edge_deg`` from 0 to 90, ``phi_o_edge_deg`` from 0 to 360);
  ``phi_o_cell_bins`` (theta_o) int32: how many neighbouring azimuth bins make one cell of each
  row; a bin holds its cell's mean (cells near the pole, so that no cell is wider than the
  finer step, tiling the symmetry's sector; files without it: 1);
* ``brdf`` and ``brdf_stderr`` (theta_i, phi_i, wavelength, theta_o, phi_o) float32 [1/sr]: the
  tabulated lobe averaged over each outgoing bin's cell (its bins share one value and one error
  bar: fully correlated), without the flat ground's mirror lobe;
  optional ``brdf_one_bounce`` / ``brdf_two_bounce`` / ``brdf_three_plus`` (+ ``_stderr``);
* ``delta_weight`` (theta_i, phi_i, wavelength): the exact mirror lobe's reflectance
  ``flat_share x R_stack(theta_i, lambda)``; ``albedo`` (+ ``albedo_stderr``) = delta_weight +
  sum(brdf x projected solid angle), the escaping power per unit incident power;
  ``delta_weight_mc`` (+ stderr): the Monte Carlo's own estimate of the mirror lobe (a check;
  Monte Carlo files only); ``paths`` (theta_i, phi_i, theta_o, phi_o) int32: the Monte Carlo's
  detected paths behind each outgoing bin's value, those of its cell (Monte Carlo and hybrid
  files; a hybrid's are its substrate paths): an error bar from a few is unreliable, and a
  bin with none is 0 +- 0 (a hybrid's: its substrate part) because nothing was seen there, not
  because it is dark; ``few_path_bins`` (theta_i, phi_i; a single incidence's: an attribute):
  how many bins above 1 % of the peak the measurement found on fewer than 10 paths counted by
  their weights; ``point_seed`` (theta_i, phi_i): each incidence's seed;
  ``flat_share`` (scalar);
* attributes ``format = "calidea_mi.brdf/1"``, ``symmetry`` (``"C4v"``, or ``"C6v"`` for a
  hexagonal lattice; files without it: C4v), ``lattice``, ``stack_json``,
  ``radius_um``, ``period_um``, ``depth_um``, ``triangles_per_cell``, ``rays_per_incidence``,
  ``seed``, ``illumination = "cell"``, ``polarization = "unpolarized"``, ``method``
  (``"monte_carlo"``; ``"analytic"``: :mod:`~calidea_mi.multiscale.analytic`, no rays, no
  mesh: ``triangles_per_cell = rays_per_incidence = 0``; ``"hybrid"``:
  :mod:`~calidea_mi.multiscale.hybrid`, the closed form plus the Monte Carlo of the substrate
  light), ``error`` (what ``*_stderr`` holds: the standard error over independent batches, the
  closed form's quadrature error estimate, or the two added in quadrature),
  ``calidea_mi_version``, ``created_utc``.

A bin's projected solid angle is ``0.5 (sin^2 theta_1 - sin^2 theta_0) (phi_1 - phi_0)``.
Directions point away from the surface (the incident one towards the light); the specular
direction of (theta_i, phi_i) is (theta_i, phi_i + 180).

Symmetry
--------
The square lattice is invariant under C4v (rotations by 90 deg, mirrors x, y, x = y), the
hexagonal one under C6v (rotations by 60 deg, mirrors every 30 deg), and so is the BRDF:
f(g i, g o) = f(i, o) (:mod:`~calidea_mi.multiscale.symmetry`). :func:`fold_azimuth` gives the
operation that brings an incidence azimuth into [0, 45] (``sector_deg=60``: [0, 30]),
phi -> sign * phi + shift; apply the same to phi_o. The outgoing azimuth step must divide the
sector (90 or 60 deg) or be 360, so that the group maps bins onto bins.

The table is a sweep (:func:`brdf_table`): each incidence is one point, one
:func:`~calidea_mi.multiscale.brdf.brdf` measurement with its seed from
:func:`calidea_mi.studies.point_seed` (independent of the order and of the other points), run by
the studies' executors (here, a process pool, or Dask) and written into the sweep's Zarr store
as it finishes (:mod:`calidea_mi.studies.store`), so an interrupted build resumes where it
stopped and the numbers are the same whatever ran them.
"""
from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path

import numpy as np

from .brdf import CELLS, COMPONENTS, FORMAT, PATHS_DIMS, BrdfSetup, brdf, setup_with, with_defaults
from .symmetry import LATTICE_SYMMETRY, SYMMETRIES, apply_fold, domain_of, fold_azimuth, sector_of, unapply_fold

__all__ = ["brdf_table", "table_definition", "run_brdf_point", "fold_azimuth", "apply_fold", "unapply_fold",
           "write_brdf", "load_brdf_table", "BrdfFileError", "DIMS"]

DIMS = ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
#: variables every BRDF file has, with their dims
REQUIRED = {"brdf": DIMS, "brdf_stderr": DIMS, "delta_weight": DIMS[:3], "albedo": DIMS[:3],
            "albedo_stderr": DIMS[:3], "flat_share": ()}


#: the closest two incidences of a table may be [deg]: the plugin interpolates between them in
#: float32 (0 and 1e-300 deg were accepted, and their 1 / step rendered NaN)
MIN_INCIDENCE_STEP_DEG = 1e-3


def _fold_hint(azimuths_deg, domain_hi_deg: float) -> str:
    """" (the lattice's symmetry folds them to ...)": what to measure instead of azimuths
    outside the fundamental domain [0, ``domain_hi_deg``] (the CLI says so; the API had not)."""
    a = np.asarray(azimuths_deg, dtype=np.float64).ravel()
    if not a.size or not np.all(np.isfinite(a)):
        return ""
    from .symmetry import fold_azimuth
    folded = sorted({float(fold_azimuth(float(x), sector_deg=2.0 * domain_hi_deg)[0]) for x in a})
    return (f" (the lattice's symmetry folds them to {', '.join(f'{x:g}' for x in folded)}: measure those; "
            f"calidea_mi.multiscale.symmetry.fold_azimuth)")


def _grid(name: str, values, lo: float, hi: float, hi_open: bool) -> np.ndarray:
    """The sorted grid of ``values`` [deg], each finite, in [lo, hi] (or [lo, hi)), none repeated,
    neighbours at least :data:`MIN_INCIDENCE_STEP_DEG` apart."""
    given = np.asarray(values, dtype=np.float64).ravel()
    v = np.unique(given)
    if v.size < given.size:
        twice = sorted({float(x) for x in given if np.count_nonzero(given == x) > 1})
        raise ValueError(f"{name} repeats {', '.join(f'{x:g}' for x in twice)}: give each incidence once")
    if v.size == 0 or not np.all(np.isfinite(v)) or v[0] < lo or v[-1] > hi or (hi_open and v[-1] >= hi):
        shown = ", ".join(f"{x:g}" for x in given) if given.size else "[] (no values)"
        raise ValueError(f"{name} must be finite values in [{lo:g}, {hi:g}{')' if hi_open else ']'}, got {shown}"
                         + (_fold_hint(given, hi) if name == "phi_i_deg" else ""))
    close = np.flatnonzero(np.diff(v) < MIN_INCIDENCE_STEP_DEG)
    if close.size:
        a, b = v[close[0]], v[close[0] + 1]
        raise ValueError(f"{name} {a:.12g} and {b:.12g} are {b - a:.3g} deg apart; a table's incidences must be "
                         f"at least {MIN_INCIDENCE_STEP_DEG:g} deg apart (its plugin interpolates between them)")
    return v


def brdf_table(theta_i_deg, phi_i_deg=(0.0,), *, rays: int = 2 ** 20, batches: int = 8, seed: int = 0,
               setup: BrdfSetup | None = None, store=None, workers: int | None = None, scheduler=None,
               jit_threads: int = 1, on_point=None, components: bool = False, progress: bool = False,
               **options):
    """The BRDF over a grid of incidences, as one Dataset of the BRDF file (see the module doc):
    a sweep (:func:`calidea_mi.studies.sweep.run_points`) whose points are :func:`brdf`
    measurements, the same numbers whatever runs them.

    Parameters
    ----------
    theta_i_deg : sequence of float
        Incidence polar angles [deg] in [0, 90).
    phi_i_deg : sequence of float
        Incidence azimuths [deg] in the lattice's fundamental domain: [0, 45] (square, C4v) or
        [0, 30] (hexagonal, C6v); fold others with :func:`fold_azimuth`. The plugin gives light
        from every azimuth the nearest node's lobe: one azimuth (the default) serves them all,
        and ``dimpled_multilayer`` says so when it loads the file.
    rays, batches, seed : per incidence (each point's seed is derived from ``seed``).
    setup : BrdfSetup, optional (or its fields as keywords, e.g. ``preset="paper"``)
    store : path, optional
        A Zarr folder the points are written to as they finish; rerunning the same table
        resumes it; a store of another table (or sweep) is refused.
    workers, scheduler, jit_threads :
        Where the points run: here (default), a pool of ``workers`` spawned processes, or a
        Dask ``scheduler`` (address or Client); see :func:`calidea_mi.studies.sweep`.
    on_point : callable, optional
        ``on_point(theta_i, phi_i, done, total)`` after each point.
    components : bool
        Keep the per-bounce parts of the lobe.
    """
    from ..studies.sweep import run_points
    definition, setup = table_definition(theta_i_deg, phi_i_deg, rays, batches, seed, setup, components, options)
    together = None
    if setup.method == "analytic":      # (a hybrid's points are Monte Carlo runs: grouped, a row would be serial)
        step = setup.phi_step_deg
        together = lambda task: lobe_of(task, step)       # noqa: E731 (run here, never pickled)
    tick = None
    if on_point is not None:
        def tick(point, done, total):
            on_point(point["incidence_deg"], point["azimuth_deg"], done, total)
    ds = run_points(definition, _template(definition, setup), run_brdf_point, store=store, workers=workers,
                    scheduler=scheduler, jit_threads=jit_threads, progress=progress, on_point=tick,
                    together=together)
    _warn_few_paths(ds, rays, setup.method == "monte_carlo" and not setup.flat)
    return _as_file(ds, definition)


def _warn_few_paths(ds, rays: int, pathless_is_empty: bool) -> None:
    """One warning for a table's points whose strong bins rest on too few Monte Carlo paths
    (:func:`~calidea_mi.multiscale.brdf.check_paths`; each point's own is filtered out), and,
    where ``pathless_is_empty`` (a Monte Carlo of the dips), one for the points that saw none."""
    if "few_path_bins" not in ds.variables:
        return
    import warnings

    from ..spectrometer.forward import AccuracyWarning
    from .brdf import few_paths_message, no_paths_message
    few = np.asarray(ds["few_path_bins"].values)
    if few.any():
        warnings.warn(few_paths_message(f"BRDF table: at {np.count_nonzero(few)} of {few.size} incidences, "
                                        f"{int(few.sum())}", rays), AccuracyWarning, stacklevel=3)
    none = ds["paths"].sum(("theta_o_deg", "phi_o_deg")).values == 0
    if none.any() and pathless_is_empty:
        warnings.warn(no_paths_message(f"BRDF table: at {np.count_nonzero(none)} of {none.size} incidences", rays),
                      AccuracyWarning, stacklevel=3)


def lobe_of(task: tuple, phi_step_deg: float) -> tuple:
    """The closed form's lobe a table point uses: ``(theta_i, r)``, r the remainder of phi_i by
    the outgoing step (the azimuths of one theta_i share a lobe per r, turned: see
    :func:`~calidea_mi.multiscale.analytic.turn`). A table's points of one lobe run in one
    worker (``run_points(together=...)``), which computes it once and finds it kept."""
    from .analytic import turn
    theta, phi = task[1]["incidence_deg"], task[1]["azimuth_deg"]
    return theta, turn(theta, phi, phi_step_deg)[1]


def table_definition(theta_i_deg, phi_i_deg, rays, batches, seed, setup, components, options) -> tuple:
    """(the sweep definition of a table, its BrdfSetup), every input checked before any work:
    ``id`` (SHA-256 of the settings and grid: a store holds one table), ``public``, ``settings``
    (what a worker needs), ``tasks`` ``((i, j), {incidence_deg, azimuth_deg}, seed)``."""
    from ..studies import point_seed
    from ..studies.parameters import canonical_json
    from ..validate import ray_count, whole_number
    from .brdf import _check_engine_options, check_memory
    options = dict(options)
    setup = setup_with(setup, options)
    options = with_defaults(setup, options)
    thetas = _grid("theta_i_deg", theta_i_deg, 0.0, 90.0, True)
    phis = _grid("phi_i_deg", phi_i_deg, 0.0, domain_of(setup.symmetry), False)   # (the step: BrdfSetup's)
    batches = whole_number("batches", batches, 2)
    rays = ray_count("rays", rays, batches, batches=batches)
    seed = whole_number("seed", seed, 0)
    if setup.method == "analytic":
        from .analytic import check_analytic
        check_analytic(setup, options, incidences_deg=thetas)
    elif setup.method == "hybrid":
        from .hybrid import check_hybrid
        check_hybrid(setup, options, batches, thetas)   # (its options and memory: as one incidence's)
    else:
        _check_engine_options(options)
        check_memory(setup, batches, options.get("wavelengths_per_bin"))   # every point's, before any store
    check_table_memory(setup, len(thetas) * len(phis), components)
    _warn_if_faceted(setup)
    public = json.loads(canonical_json({
        # (method left out for the Monte Carlo: a store begun before it existed still resumes)
        "table": "calidea_mi.brdf", "setup": {f: getattr(setup, f) for f in setup.__dataclass_fields__
                                              if not (f == "method" and setup.method == "monte_carlo")},
        "theta_i_deg": thetas.tolist(), "phi_i_deg": phis.tolist(), "rays": rays, "batches": batches,
        "seed": seed, "components": bool(components), "options": options,
        # (a store begun before the files had 'paths' or pooled cells lacks them: refused as an
        # older version's, store.ADDED_KEYS)
        "phi_cells": True, **({} if setup.method == "analytic" else {"paths": True}),
        # (C6v's cells differ from the C4v ones a hexagonal table had before: another table)
        **({} if setup.symmetry == "C4v" else {"symmetry": setup.symmetry})}))
    surface = public["setup"].get("surface")
    if isinstance(surface, dict) and surface.get("depth_um") == surface.get("radius_um"):
        surface["depth_um"] = None       # (a hemisphere given by its depth is the same table: one id)
    tasks = []
    for i, j in itertools.product(range(len(thetas)), range(len(phis))):
        point = {"incidence_deg": float(thetas[i]), "azimuth_deg": float(phis[j])}
        tasks.append(((i, j), point, point_seed(seed, point)))
    settings = {"setup": setup, "rays": rays, "batches": batches, "components": bool(components),
                "options": options}
    definition = {"id": hashlib.sha256(canonical_json(public).encode()).hexdigest()[:32], "public": public,
                  "settings": settings, "tasks": tasks, "theta_i_deg": thetas, "phi_i_deg": phis, "seed": seed}
    return definition, setup


def check_table_memory(setup: BrdfSetup, incidences: int, components: bool) -> None:
    """Refuse, before any work, a table whose lobe arrays (float32 over incidences x wavelengths
    x outgoing bins, each with its error bar) would not fit three times (the store's template,
    the assembled file, its writer) in 80 % of this machine's memory: a 90 x 46-incidence table
    of 0.5-deg bins started, and grew until the system killed it."""
    from .. import resources
    lobe = _variables(components, setup.method)[0]
    n_wl, n_dir = len(setup.spectral_bins()), len(setup.directions)
    need = 4.0 * len(lobe) * incidences * n_wl * n_dir * 3
    have = resources.physical_memory_bytes()
    if need > 0.8 * have:
        raise ValueError(f"theta_i_deg x phi_i_deg ({incidences} incidences) with theta_step_deg "
                         f"{setup.theta_step_deg:g}, phi_step_deg {setup.phi_step_deg:g} and bin_width_nm "
                         f"{setup.bin_width_nm:g} ({n_dir} outgoing bins x {n_wl} wavelengths) give a table of "
                         f"~{need / 2 ** 30:.1f} GiB in memory, more than this machine's {have / 2 ** 30:.0f} GiB "
                         f"allows; use fewer incidences, coarser steps or wider bins")


def _variables(components: bool, method: str) -> tuple:
    """(lobe variables over DIMS, per-wavelength variables over DIMS[:3], per-direction ones
    over PATHS_DIMS) of a table's point (the closed form has no Monte Carlo estimate of the
    mirror lobe, and no paths)."""
    lobe = ["brdf"] + [f"brdf_{c}" for c in COMPONENTS] * bool(components)
    lobe = tuple(v for name in lobe for v in (name, name + "_stderr"))
    mc = ("delta_weight_mc", "delta_weight_mc_stderr") if method == "monte_carlo" else ()
    return lobe, ("delta_weight", "albedo", "albedo_stderr") + mc, () if method == "analytic" else ("paths",)


#: per-point scalars a table's store keeps (the file makes them its scalar and attributes)
POINT_SCALARS = {"flat_share": np.float64, "triangles_per_cell": np.int64, "rays_per_incidence": np.int64,
                 "wall_s": np.float64}


def run_brdf_point(settings: dict, task: tuple):
    """One point of a table: ``task = ((i, j), {incidence_deg, azimuth_deg}, seed)`` -> ``((i, j),
    arrays, seed)``, the point's slice of each variable of the table's store (an executor's
    ``run``, :mod:`calidea_mi.studies.executors`)."""
    import warnings

    from .brdf import FEW_PATHS, NO_PATHS
    index, point, seed = task
    with warnings.catch_warnings():        # (the table warns once for all its points: brdf_table)
        warnings.filterwarnings("ignore", message=f".*{FEW_PATHS}")
        warnings.filterwarnings("ignore", message=f".*{NO_PATHS}")
        ds = brdf(point["incidence_deg"], point["azimuth_deg"], rays=settings["rays"], batches=settings["batches"],
                  seed=seed, setup=settings["setup"], components=settings["components"], **settings["options"])
    if ds.attrs.get("partial"):                 # the forward engine returns what it has on Ctrl-C
        raise KeyboardInterrupt
    lobe, per_wl, per_dir = _variables(settings["components"], settings["setup"].method)
    arrays = {v: ds[v].values[0, 0] for v in lobe + per_wl + per_dir}
    if per_dir:
        arrays["few_path_bins"] = int(ds.attrs["few_path_bins"])
    arrays["flat_share"] = float(ds["flat_share"])
    arrays.update({k: ds.attrs[k] for k in ("triangles_per_cell", "rays_per_incidence", "wall_s")})
    return index, arrays, seed


def _warn_if_faceted(setup: BrdfSetup) -> None:
    """Warn that a table measured on a mesh with geometric (facet) normals is not symmetric,
    whereas its file says so and the plugin folds its incidences by it: the triangulation is
    not, and its flat facets are mirrors (a tester: mirror images of the paper preset's lobe
    at 30 deg differ by mean z^2 836, 20 000 triangles 3.0, shading normals 0.6-1.3)."""
    if setup.method != "analytic" and not setup.flat and setup.mesh_normals == "geometric":
        import warnings
        warnings.warn(f"a BRDF table on {'the ' + setup.preset + ' preset' if setup.preset else 'a mesh'} with "
                      f"geometric normals is not {setup.symmetry}-symmetric, but the plugin folds its incidences as "
                      f"if it were: for a macro material use shading normals (the default mesh)", stacklevel=3)


def _template(definition: dict, setup: BrdfSetup):
    """The table's Dataset with every point NaN and not ``done`` (the skeleton of its store)."""
    import xarray as xr
    from .brdf import file_attrs, file_coords
    thetas, phis = definition["theta_i_deg"], definition["phi_i_deg"]
    coords = file_coords(setup, thetas, phis)
    n = (len(thetas), len(phis))
    shape = n + tuple(len(coords[d][1]) for d in DIMS[2:])
    lobe, per_wl, per_dir = _variables(definition["settings"]["components"], setup.method)
    data = {v: (DIMS, np.full(shape, np.nan, dtype=np.float32)) for v in lobe}
    data.update({v: (DIMS[:3], np.full(shape[:3], np.nan)) for v in per_wl})
    data.update({v: (PATHS_DIMS, np.zeros(n + shape[3:], dtype=np.int32)) for v in per_dir})
    if per_dir:            # per point, the bins check_paths found resting on too few paths
        data["few_path_bins"] = (DIMS[:2], np.zeros(n, dtype=np.int64))
    data.update({k: (DIMS[:2], np.zeros(n, dtype=t)) for k, t in POINT_SCALARS.items()})
    data["seed"] = (DIMS[:2], np.zeros(n, dtype=np.int64))
    data["done"] = (DIMS[:2], np.zeros(n, dtype=bool))
    attrs = {**file_attrs(setup, definition["settings"]["options"]), "sweep_id": definition["id"],
             "sweep_definition": json.dumps(definition["public"], sort_keys=True)}
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _as_file(ds, definition: dict):
    """The BRDF file's Dataset of a finished table sweep: per-point seeds as ``point_seed``, the
    flat share as the scalar it is, the mesh and ray count as attributes; no store encodings."""
    import time
    from .brdf import file_attrs
    if not bool(ds["done"].all()):
        raise RuntimeError("the BRDF table has unmeasured points")   # run_points raised before
    first = {k: ds[k].values.flat[0] for k in POINT_SCALARS}
    attrs = {k: v for k, v in ds.attrs.items() if k not in ("sweep_id", "sweep_definition", "created_utc")}
    attrs.update(engine_options=file_attrs(definition["settings"]["setup"], definition["settings"]["options"])
                 ["engine_options"],           # (a store made before the attribute resumes without it)
                 seed=int(definition["seed"]), triangles_per_cell=int(first["triangles_per_cell"]),
                 rays_per_incidence=int(first["rays_per_incidence"]),
                 wall_s=round(float(ds["wall_s"].sum()), 3),
                 created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    # (few_path_bins stays: per incidence, the bins the measurement found on too few paths by
    # their weights, which the file's raw 'paths' cannot tell; calidea info reports it)
    out = ds.drop_vars(["done", *POINT_SCALARS]).rename({"seed": "point_seed"})
    out["flat_share"] = ((), float(first["flat_share"]))
    out.attrs = attrs
    for v in out.variables.values():
        v.encoding = {}
    return out


def write_brdf(ds, path, overwrite: bool = False, name: str = "path") -> Path:
    """Write a BRDF Dataset as NetCDF-4 (``.nc``, h5netcdf, zlib-compressed) or Zarr (``.zarr``),
    atomically; an existing file is refused unless ``overwrite``. Returns the path."""
    from ..files import OutputError, atomic_write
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
    _validate_physics(ds, f"{name} {str(p)!r}")
    if suffix == ".zarr":
        _write_zarr(ds, p, overwrite, name)
        return p
    import io
    enc = {v: {"zlib": True, "complevel": 4} for v in ds.data_vars if ds[v].ndim >= 3}
    # built in memory, then written as plain bytes: HDF5 writing into a full disk (or past
    # ulimit -f) left its handles broken, and the process crashed at exit (a tester: exit 139)
    buf = io.BytesIO()
    ds.to_netcdf(buf, engine="h5netcdf", encoding=enc, invalid_netcdf=False)
    with atomic_write(p, "wb", name=name) as fh:
        fh.write(buf.getbuffer())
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
    """Read a BRDF file (``.nc``, or a Zarr folder: ``.zarr`` or whatever its name) into memory,
    refusing with a one-line :class:`BrdfFileError` (``"{name} '{path}': ..."``) one whose
    ``format``, variables, dims, grids or values are not those of the file format (see the
    module doc).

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
    zarr_folder = p.is_dir() and (p.suffix.lower() == ".zarr" or any((p / f).exists() for f in ZARR_MARKERS))
    if p.is_dir() != zarr_folder or (p.suffix.lower() == ".zarr" and not p.is_dir()):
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
    _validate_physics(ds, where)
    return ds


#: files that make a folder a Zarr store, whatever its name (a table's --store is one)
ZARR_MARKERS = ("zarr.json", ".zgroup", ".zattrs")


def _validate(ds, where: str) -> None:
    """Format, variables, dims and grids, or a one-line BrdfFileError."""
    def fail(what):
        raise BrdfFileError(f"{where}: {what}")
    fmt = ds.attrs.get("format")
    if fmt != FORMAT:
        if ds.attrs.get("title") == "calidea_mi sweep":          # (a tester gave info a sweep store)
            fail(f"is a sweep store of spectra, not a {FORMAT} table (calidea plot draws it)")
        fail(f"is not a {FORMAT} table (format {fmt!r})")
    if "done" in ds.variables and "sweep_id" in ds.attrs:       # (a tester gave info a table's --store)
        todo = "to finish it" if not bool(np.all(ds["done"].values)) else "(all its points are done) to write it"
        fail(f"is a BRDF table's store of points (calidea brdf --store), not its file: rerun the same command "
             f"{todo}, and its --out is the file")
    symmetry = ds.attrs.get("symmetry", "C4v")
    if symmetry not in SYMMETRIES:       # (folded by it: the plugin, and the checks below)
        fail(f"symmetry must be one of {', '.join(SYMMETRIES)} (the square or hexagonal lattice's, which its "
             f"incidences are folded by), got {symmetry!r}")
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
    for dim, lo, hi in (("theta_i_deg", 0.0, 90.0), ("phi_i_deg", 0.0, domain_of(symmetry))):
        c = ds[dim].values
        if c.min() < lo or c.max() > hi or (dim == "theta_i_deg" and c.max() >= hi):
            fail(f"{dim} must lie in [{lo:g}, {hi:g}{')' if dim == 'theta_i_deg' else ']'}, got {_shown(c)}"
                 + (_fold_hint(c, hi) if dim == "phi_i_deg" else ""))
        if np.any(np.diff(c) < MIN_INCIDENCE_STEP_DEG):
            fail(f"{dim} has neighbours closer than {MIN_INCIDENCE_STEP_DEG:g} deg, got {_shown(c)}")
    for edge, hi, uniform in (("theta_o_edge_deg", 90.0, False), ("phi_o_edge_deg", 360.0, True)):
        e = np.asarray(ds[edge].values, dtype=np.float64)
        if abs(e[0]) > 1e-6 or abs(e[-1] - hi) > 1e-6 or (uniform and np.ptp(np.diff(e)) > 1e-6 * hi):
            fail(f"{edge} must run {'uniformly ' if uniform else ''}from 0 to {hi:g}, got {_shown(e)}")
    order = int(round(360.0 / sector_of(symmetry)))
    n_phi = ds.sizes["phi_o_deg"]
    if n_phi % order and n_phi != 1 and ds.attrs.get("sample") != "flat":
        fail(f"has {n_phi} azimuth bins: a {symmetry} file needs a multiple of {order} (its step dividing "
             f"{360 // order} deg, so that the fold maps bins onto bins) or one bin")
    lattice = ds.attrs.get("lattice")
    if lattice is not None and ds.attrs.get("sample") != "flat" and LATTICE_SYMMETRY.get(lattice) != symmetry:
        fail(f"says lattice {lattice!r} but symmetry {symmetry!r}: a {lattice} lattice's is "
             f"{LATTICE_SYMMETRY.get(lattice, 'unknown')}")
    if CELLS in ds.variables:
        k = ds[CELLS]
        sector = n_phi // order if n_phi % order == 0 else 1       # (a cell of more bins must tile a sector)
        if (tuple(k.dims) != ("theta_o_deg",) or not np.issubdtype(k.dtype, np.integer) or int(k.min()) < 1
                or np.any(sector % k.values)):
            fail(f"{CELLS} must be whole numbers >= 1 that tile a {360 // order}-deg sector's {sector} azimuth bins "
                 f"(the {symmetry} mirrors then map cells onto cells), one per theta_o_deg, got {_shown(k.values)}")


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
    if "paths" in ds.variables:
        p = ds["paths"]
        if tuple(p.dims) != PATHS_DIMS or not np.issubdtype(p.dtype, np.integer) or (p.size and int(p.min()) < 0):
            raise BrdfFileError(f"{where}: paths must be whole numbers >= 0 over {PATHS_DIMS}, got {p.dtype} over "
                                f"{tuple(p.dims)}")
    share = float(ds["flat_share"])
    if not 0 <= share <= 1:
        raise BrdfFileError(f"{where}: flat_share must be in [0, 1], got {share!r}")
    if not ds.attrs.get("stack_json") and np.any(ds["delta_weight"].values > 0):
        raise BrdfFileError(f"{where}: has a delta lobe but no stack_json attribute (the stack to evaluate it)")


#: how far a file's delta lobe may lie from flat_share x its stack's bin-mean R on the file's own
#: wavelength nodes (``wavelength_nodes_per_bin``; files before it: 2), relative to the largest:
#: room for a table averaged by another rule (the shipped 20-nm table, the tests' 201-point
#: one: ~5e-4 of R), far below another stack's (a tester's 120-nm layers: 0.28 against 0.04)
DELTA_TOLERANCE = 0.01
#: the smallest albedo error bar the check "at most 1" allows for (two batches' error bars
#: ranged from 1.8e-5 to 5.9e-3 at one albedo of 0.954)
ALBEDO_ERROR_FLOOR = 1e-3


def _validate_physics(ds, where: str) -> None:
    """What the plugin relies on and a file could get wrong (a tester's edits all loaded): a
    known method, an albedo that is the delta lobe plus the lobe's
    integral and at most 1 (within its error bar), and a stack_json that is the stack whose
    reflectance the delta lobe holds (the plugin evaluates it at every path's wavelength)."""
    from .brdf import METHODS
    from .goniometer import projected_solid_angle

    def fail(what):
        raise BrdfFileError(f"{where}: {what}")
    if ds.attrs.get("method", METHODS[0]) not in METHODS:
        fail(f"method must be one of {', '.join(METHODS)}, got {ds.attrs['method']!r}")
    psa = projected_solid_angle(ds["theta_o_edge_deg"].values, ds["phi_o_edge_deg"].values)
    brdf = ds["brdf"].transpose(*DIMS).values.astype(np.float64)
    total = ds["delta_weight"].transpose(*DIMS[:3]).values + np.einsum("abwtp,tp->abw", brdf, psa)
    if "albedo" in ds.variables:
        albedo = ds["albedo"].transpose(*DIMS[:3]).values
        k = np.unravel_index(np.argmax(np.abs(albedo - total)), total.shape)
        if abs(albedo[k] - total[k]) > 1e-4 * max(abs(total[k]), 1e-3):
            fail(f"albedo {albedo[k]:.6g} is not delta_weight + sum(brdf x projected solid angle) "
                 f"{total[k]:.6g} at {_where(ds, k)}")
    err = ds["albedo_stderr"].transpose(*DIMS[:3]).values if "albedo_stderr" in ds.variables else 0.0
    err = np.maximum(np.broadcast_to(err, total.shape), ALBEDO_ERROR_FLOOR)
    k = np.unravel_index(np.argmax(total - 5 * err), total.shape)
    if total[k] - 5 * err[k] > 1.0:
        fail(f"sends back more light than it receives: albedo {total[k]:.6g} at {_where(ds, k)}")
    _validate_delta_stack(ds, fail)


def _validate_delta_stack(ds, fail) -> None:
    """stack_json reads as a stack, and the delta lobe is flat_share x its bin-mean R."""
    from ..optics import Stack
    from ..spectral import SpectralBins
    from ..spectrometer.forward import bin_mean_reflectance
    text = ds.attrs.get("stack_json")
    if not text:
        return
    try:
        stack = Stack.from_json(text)
    except (ValueError, TypeError, KeyError) as e:
        fail(f"stack_json is not a stack ({(str(e).splitlines() or [''])[0]})")
    delta = ds["delta_weight"].transpose(*DIMS[:3]).values
    if not np.any(delta > 0):
        return
    bins = SpectralBins(tuple(ds["wavelength_edge_nm"].values))
    from ..spectrometer.forward import MAX_NODES_PER_BIN
    per_bin = ds.attrs.get("wavelength_nodes_per_bin", 2)
    if isinstance(per_bin, (bool, np.bool_)) or not (isinstance(per_bin, (int, np.integer))
                                                       and 1 <= per_bin <= MAX_NODES_PER_BIN):
        shown = per_bin.item() if isinstance(per_bin, np.generic) else per_bin
        fail(f"wavelength_nodes_per_bin must be a whole number in [1, {MAX_NODES_PER_BIN}], got {shown!r}")
    R = np.array([bin_mean_reflectance(stack, bins, t, per_bin) for t in ds["theta_i_deg"].values])
    want = float(ds["flat_share"]) * R[:, None, :]
    k = np.unravel_index(np.argmax(np.abs(delta - want)), delta.shape)
    if abs(delta[k] - want[k]) > DELTA_TOLERANCE * float(np.max(want)) + 1e-6:
        fail(f"delta_weight {delta[k]:.6g} is not flat_share x the R of its stack_json {want[k]:.6g} at "
             f"{_where(ds, k)} ({per_bin} wavelength nodes a bin): stack_json is not the stack it was "
             f"measured with, or its wavelength_nodes_per_bin not the count it was binned with")


def _where(ds, k) -> str:
    """An incidence-wavelength index as text."""
    return (f"theta_i {float(ds['theta_i_deg'][k[0]]):g}, phi_i {float(ds['phi_i_deg'][k[1]]):g} deg, "
            f"{float(ds['wavelength_nm'][k[2]]):g} nm")


def _shown(values) -> str:
    """A short text of a grid for an error line."""
    v = np.asarray(values, dtype=np.float64).ravel()
    text = ", ".join(f"{x:g}" for x in v[:8])
    return f"[{text}{', ...' if v.size > 8 else ''}]"
