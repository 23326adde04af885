"""``sweep()``: many measurements as one labelled, resumable result, here or on a cluster."""
from __future__ import annotations

import contextlib
import hashlib
import itertools
import uuid

import numpy as np

from .parameters import PARAMETERS, SETTINGS_ONLY, canonical_json, measure_inputs, normalize_value, point_seed

__all__ = ["sweep", "open_sweep", "sweep_definition", "run_points"]


def _check_name(name: str, where: str) -> None:
    if name not in PARAMETERS:
        known = ", ".join(sorted(PARAMETERS))
        raise ValueError(f"{where}: unknown sweep parameter {name!r}; known: {known}")
    if name == "flat":          # (its coordinate would clash with the variable; xarray refused it)
        raise ValueError(f"{where}: flat cannot be swept: every point already holds the flat stack's R as its "
                         f"'flat' variable (give flat=True as a setting to measure the flat stack alone)")


def _grid_axes(grid: dict) -> dict:
    axes = {}
    for name, values in grid.items():
        _check_name(name, "grid")
        vals = [values] if isinstance(values, (str, bytes)) else list(np.asarray(values, dtype=object).ravel())
        if not vals:
            raise ValueError(f"grid {name}: no values")
        vals = [normalize_value(name, v) for v in vals]
        if len(set(vals)) != len(vals):
            raise ValueError(f"grid {name}: repeated values {vals}")
        axes[name] = vals
    return axes


def _point_list(points) -> tuple[list, list]:
    points = list(points)
    if not points or not all(isinstance(p, dict) for p in points):
        raise ValueError("points must be a non-empty list of {parameter: value} dicts")
    names = list(points[0])
    for i, p in enumerate(points):
        if list(p) != names:
            raise ValueError(f"points[{i}] has parameters {sorted(p)}, points[0] {sorted(names)}: give the same ones")
    for n in names:
        _check_name(n, "points")
    out = [{n: normalize_value(n, p[n]) for n in names} for p in points]
    if len({canonical_json(p) for p in out}) != len(out):
        raise ValueError("points: a point is given twice")
    return names, out


def _fixed_settings(settings: dict, swept) -> dict:
    fixed = {}
    for name, value in settings.items():
        if name in swept:
            raise ValueError(f"{name} is both swept and fixed; give it once")
        if name in SETTINGS_ONLY:
            fixed[name] = value
        elif name in PARAMETERS:
            fixed[name] = None if value is None else normalize_value(name, value)
        else:
            raise ValueError(f"unknown sweep setting {name!r}; sweep parameters: {', '.join(sorted(PARAMETERS))}; "
                             f"fixed settings: {', '.join(SETTINGS_ONLY)}")
    from ..validate import finite_number
    fixed["bin_width_nm"] = finite_number("bin_width_nm", fixed.get("bin_width_nm", 1.0), 0.0, strict_min=True)
    return {k: v for k, v in fixed.items() if v is not None}


#: what only a dimpled sample has: with flat=True none of it changes a point
_DIMPLED_ONLY = ("triangles_per_cell", "preset", "cells", "surface")


def _refuse_idle_on_flat(fixed: dict, names) -> None:
    """Refuse, with flat=True, a swept or fixed input of the dimpled surface or its mesh: every
    point would be the same flat stack's, under different labels."""
    if fixed.get("flat") is not True:
        return
    idle = [n for n in [*names, *fixed] if n in _DIMPLED_ONLY or (n in PARAMETERS and PARAMETERS[n].group == "surface")]
    if idle:
        raise ValueError(f"flat=True measures the flat stack: {idle[0]} has no effect on it (drop {idle[0]}, or "
                         f"drop flat=True to measure the dimpled surface)")


def sweep_definition(grid=None, points=None, seed: int = 0, **settings) -> dict:
    """What identifies a sweep: its points, fixed settings and seed (``id``: their SHA-256),
    the tasks ``(index, point, seed)`` and the Dataset's attributes."""
    from .. import __version__
    from ..spectrometer.setup import paper_setup
    from ..validate import whole_number
    seed = whole_number("seed", seed, 0)
    if (grid is None) == (points is None):
        raise ValueError("give either grid={parameter: values} or points=[{parameter: value}, ...]")
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise ValueError("grid must be a non-empty {parameter: values} dict")
        axes = _grid_axes(grid)
        names = list(axes)
        combos = itertools.product(*(range(len(v)) for v in axes.values()))
        tasks = [(idx, {n: axes[n][i] for n, i in zip(names, idx)}) for idx in combos]
    else:
        names, plist = _point_list(points)
        tasks = [((i,), p) for i, p in enumerate(plist)]
    fixed = _fixed_settings(settings, names)
    _refuse_idle_on_flat(fixed, names)
    public = {"seed": seed, "sweep": names, **{k: canonical_json(v) if k in ("stack", "surface") else v
                                                for k, v in fixed.items()}}
    public.update(axes if grid is not None else {"points": plist})
    public = _jsonable(public)
    tasks = [(idx, p, point_seed(seed, p)) for idx, p in tasks]
    from ..spectrometer.measure import check_inputs
    for idx, p, s in tasks:             # every point's measure() inputs, before a store is made
        try:
            check_inputs(**measure_inputs(fixed, p, s))
        except (ValueError, TypeError) as e:
            raise ValueError(f"sweep point {p}: {e}") from None
    wl = paper_setup(15.0, bin_width_nm=fixed["bin_width_nm"])[1].bins.centers_nm
    attrs = {k: v for k, v in public.items() if k not in names and k != "points"}
    attrs["calidea_mi_version"] = __version__
    return {"id": hashlib.sha256(canonical_json(public).encode()).hexdigest()[:32], "public": public,
            "mode": "grid" if grid is not None else "points", "dims": names, "names": names,
            "coords": axes if grid is not None else {}, "points": [] if grid is not None else plist,
            "settings": fixed, "tasks": tasks, "wavelength_nm": wl.tolist(), "attrs": attrs}


def _jsonable(obj):
    import json
    return json.loads(canonical_json(obj))


def jobs_of(tasks, together=None) -> list:
    """The tasks as jobs (:mod:`~calidea_mi.studies.executors`): each alone, or those of one
    ``together(task)`` key in one job, in their order (jobs in the order of their first task)."""
    if together is None:
        return [(task,) for task in tasks]
    jobs: dict = {}
    for task in tasks:
        jobs.setdefault(together(task), []).append(task)
    return [tuple(job) for job in jobs.values()]


def _executor(definition, tasks, workers, client, jit_threads, run, together):
    from . import executors
    settings = definition["settings"]
    jobs = jobs_of(tasks, together)
    if client is not None:
        prefix = f"calidea-{definition['id'][:8]}-{uuid.uuid4().hex[:8]}"
        return executors.dask_cluster(settings, jobs, client, jit_threads, key_prefix=prefix, run=run)
    if workers is None:
        return executors.in_process(settings, jobs, run)
    return executors.process_pool(settings, jobs, workers, jit_threads, run)


def sweep(grid: dict | None = None, *, points=None, seed: int = 0, store=None, workers: int | None = None,
          scheduler=None, jit_threads: int = 1, progress: bool = False, on_point=None, **settings):
    """Measure a grid (or a list) of points and return one labelled ``xarray.Dataset``.

    Parameters
    ----------
    grid : dict, optional
        ``{parameter: values}``: every combination, one dimension per parameter (in order),
        e.g. ``{"incidence_deg": range(0, 85, 5), "radius_um": [40, 44]}``. Parameters:
        :data:`calidea_mi.studies.PARAMETERS` (incidence, azimuth, the paper stack's thickness
        and indices, the lattice's radius and period, source/detector settings, engine, ...).
    points : list of dict, optional
        Instead of a grid: the points themselves (one dimension ``point``).
    seed : int
        Sweep seed; each point's seed is a SHA-256 of it and the point's values (``seed``
        variable), so a point's numbers do not depend on the executor or the order.
    store : path, optional
        A Zarr folder the points are written to as they finish; rerunning the same sweep into
        it computes only the missing points; another sweep's store is refused.
    workers : int, optional
        Run on a local pool of that many spawned processes (default: in this process).
    scheduler : str or distributed.Client, optional
        Run on Dask: ``"tcp://host:8786"`` or a ``Client`` (e.g. of a ``LocalCluster``).
    jit_threads : int
        Dr.Jit threads per worker process (pool and Dask; default 1: a process per core).
    on_point : callable, optional
        ``on_point(point, done, total)`` after each point is stored.
    **settings
        Fixed values of any parameter (``rays=2**16, preset="paper"``), and ``bin_width_nm``,
        ``cells``, ``stack`` (a Stack) or ``surface`` (a DimpleLattice).

    Returns
    -------
    xarray.Dataset
        ``reflectance``, ``stderr``, ``flat``, ``one_bounce``, ``two_bounce``, ``three_plus`` and
        their ``*_stderr`` over (swept dims..., ``wavelength_nm``); ``seed`` and ``done`` per
        point; the settings as attributes.
    """
    from .executors import run_point
    from .store import empty_dataset
    _check_where(workers, scheduler)
    definition = sweep_definition(grid, points, seed, **settings)
    return run_points(definition, empty_dataset(definition), run_point, store=store, workers=workers,
                      scheduler=scheduler, jit_threads=jit_threads, progress=progress, on_point=on_point)


def _check_where(workers, scheduler):
    """``workers`` as a whole number in [1, MAX_WORKERS_PER_CORE x cores] (or None); refuses
    both given."""
    from .executors import check_workers
    if workers is not None and scheduler is not None:
        raise ValueError("give workers (a local pool) or scheduler (Dask), not both")
    return None if workers is None else check_workers(workers)


def run_points(definition: dict, template, run, *, store=None, workers=None, scheduler=None,
               jit_threads: int = 1, progress: bool = False, on_point=None, name: str = "store",
               together=None):
    """Run the tasks of ``definition`` (``id``, ``public``, ``settings``, ``tasks``: ``(index,
    point, seed)``) with ``run(settings, task) -> (index, arrays, seed)`` (a module-level
    function: workers import it) on the executor that ``workers`` / ``scheduler`` choose
    (see :func:`sweep`), into ``template`` (the result's Dataset, filled in place: every point NaN and its
    ``done`` False; its attributes ``sweep_id`` and ``sweep_definition`` identify a store), or
    into the Zarr ``store`` (resumed where it stopped; another's refused). Tasks of one
    ``together(task)`` key run in one worker, in order (:func:`jobs_of`). Returns the Dataset."""
    from ..files import check_output_folder
    from ..validate import boolean, whole_number
    from .executors import dask_client
    workers = _check_where(workers, scheduler)
    progress, jit_threads = boolean("progress", progress), whole_number("jit_threads", jit_threads, 1)
    if store is not None:
        store = check_output_folder(store, name)      # before connecting: no wait to hear it
    with dask_client(scheduler) as client:      # connected before the store is touched
        if store is None:
            ds = template                  # filled in place
            _run(definition, definition["tasks"], (workers, client, jit_threads, run, together), progress,
                 on_point, lambda index, arrays, s: _fill(ds, index, arrays, s), 0)
            return ds
        return _into_store(definition, template, store, (workers, client, jit_threads, run, together), progress,
                           on_point, name)


def _fill(ds, index, arrays, seed):
    for v, a in arrays.items():
        ds[v].values[index] = a
    ds["seed"].values[index] = seed
    ds["done"].values[index] = True


def _into_store(definition, template, path, where, progress, on_point, name):
    from ..files import output_lock
    from . import store as st
    with output_lock(path, name):
        if not path.exists():
            st.create_store(path, template, name)
        group = st.open_store(path, definition, name)
        done = st.finished_mask(group)
        todo = [t for t in definition["tasks"] if not done[t[0]]]
        _run(definition, todo, where, progress, on_point,
             lambda index, arrays, s: st.write_point(group, index, arrays, s), int(done.sum()))
    return st.read_store(path, name)


def _run(definition, tasks, where, progress, on_point, save, done_before):
    """Run ``tasks`` where ``where = (workers, client, jit_threads, run, together)`` says,
    ``save`` each result as it comes."""
    from tqdm import tqdm
    total = len(definition["tasks"])
    points = {t[0]: t[1] for t in tasks}
    bar = tqdm(total=total, initial=done_before, unit="point", desc="sweep", disable=not progress)
    done = done_before
    try:
        with contextlib.closing(_executor(definition, tasks, *where)) as results:
            for index, arrays, s in results:
                save(tuple(index), arrays, s)
                done += 1
                bar.update(1)
                if on_point is not None:
                    on_point(points[tuple(index)], done, total)
    finally:
        bar.close()


def open_sweep(path, name: str = "store"):
    """The Dataset of a sweep store, finished or not (``done`` marks the measured points)."""
    from .store import read_store
    return read_store(path, name)
