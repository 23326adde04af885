"""``calidea sweep``: spectra over a grid of incidences (and any other parameters) into a Zarr store,
resumable, in this process, on a local pool (``--workers``) or on Dask (``--scheduler``)."""
from __future__ import annotations

import sys
import time

import numpy as np

HELP = "measure spectra over a grid (incidence x parameters) into a resumable Zarr store"


def add_arguments(p) -> None:
    """The flags of ``calidea sweep`` (``calidea sweep -h`` lists them)."""
    angles = p.add_mutually_exclusive_group(required=True)
    angles.add_argument("--incidence", type=float, nargs="+", metavar="DEG", help="incidence angles [deg]")
    angles.add_argument("--incidence-range", type=float, nargs=3, metavar=("START", "STOP", "STEP"),
                        help="incidence angles START..STOP (inclusive) every STEP [deg]")
    p.add_argument("--param", action="append", default=[], metavar="NAME=START:STOP:STEP|NAME=V1,V2",
                   help="another swept parameter, e.g. layer_thickness_nm=85:100:5 or radius_um=40,44 "
                        "(repeatable; names: see calidea_mi.studies.PARAMETERS)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a fixed parameter, e.g. azimuth_deg=90 (repeatable)")
    p.add_argument("--rays", default="1e6", help="source rays per point (default 1e6)")
    p.add_argument("--batches", default="8", help="independent batches per point (default 8)")
    p.add_argument("--seed", default="0", help="sweep seed (each point's seed derives from it)")
    p.add_argument("--engine", choices=["forward", "reciprocal"], default="forward")
    p.add_argument("--preset", choices=["paper"], help="the paper's 352-triangle cell")
    p.add_argument("--triangles", default="20000", help="triangles per cell (default 20000)")
    p.add_argument("--bin-nm", type=float, default=5.0, help="detector bin width [nm] (default 5)")
    p.add_argument("--out", default="sweep.zarr", help="Zarr store (folder); rerun to resume (default sweep.zarr)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", help="run on N local worker processes")
    where.add_argument("--scheduler", metavar="ADDR", help="run on a Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def inclusive_range(flag: str, start: float, stop: float, step: float) -> list[float]:
    """START..STOP every STEP, STOP included when it is on the grid (one-line errors name ``flag``)."""
    if not all(np.isfinite([start, stop, step])):
        raise ValueError(f"{flag}: START, STOP and STEP must be finite numbers, got {start:g} {stop:g} {step:g}")
    if step <= 0:
        raise ValueError(f"{flag}: STEP must be > 0, got {step:g}")
    if stop < start:
        raise ValueError(f"{flag}: STOP must be >= START, got {start:g} {stop:g}")
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    if n > 100000:
        raise ValueError(f"{flag}: {n} values; at most 100000")
    return [float(round(start + i * step, 12)) for i in range(n)]


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_param(flag: str, text: str) -> tuple[str, list]:
    """``NAME=START:STOP:STEP`` or ``NAME=V1,V2,...`` -> (name, values)."""
    from ..studies import PARAMETERS
    name, eq, spec = text.partition("=")
    name = name.strip()
    if not eq or not name or not spec.strip():
        raise ValueError(f"{flag} {text!r}: expected NAME=START:STOP:STEP or NAME=V1,V2")
    if name not in PARAMETERS:
        raise ValueError(f"{flag} {text!r}: unknown parameter {name!r}; known: {', '.join(sorted(PARAMETERS))}")
    if ":" in spec:
        parts = spec.split(":")
        try:
            start, stop, step = (float(x) for x in parts)
        except ValueError:
            raise ValueError(f"{flag} {text!r}: START:STOP:STEP must be three numbers") from None
        return name, inclusive_range(f"{flag} {name}", start, stop, step)
    return name, [_value(v.strip()) for v in spec.split(",")]


def _grid(args) -> dict:
    if args.incidence is not None:
        angles = list(args.incidence)
    else:
        angles = inclusive_range("--incidence-range", *args.incidence_range)
    grid = {"incidence_deg": angles}
    for text in args.param:
        name, values = parse_param("--param", text)
        if name in grid:
            raise ValueError(f"--param {text!r}: {name} is swept twice")
        grid[name] = values
    return grid


def _settings(args) -> dict:
    from ..validate import whole_number
    settings = dict(rays=whole_number("--rays", args.rays, 1), batches=whole_number("--batches", args.batches, 2),
                    engine=args.engine, bin_width_nm=args.bin_nm,
                    triangles_per_cell=whole_number("--triangles", args.triangles, 2))
    if args.preset:
        settings["preset"] = args.preset
    for text in args.set:
        name, values = parse_param("--set", text)
        if len(values) != 1:
            raise ValueError(f"--set {text!r}: one value (use --param to sweep)")
        settings[name] = values[0]
    return settings


def _flag_error(e: ValueError, names: dict) -> ValueError:
    """Rename API parameters to the CLI's flags in a message."""
    text = str(e)
    for api, flag in names.items():
        if text.startswith(api + " ") or text.startswith(f"{api}:"):
            return ValueError(flag + text[len(api):])
    return e


def run(args) -> int:
    """Run ``calidea sweep`` on the parsed ``args``; returns the exit status."""
    from ..studies import open_sweep, sweep
    from ..validate import whole_number
    workers = whole_number("--workers", args.workers, 1) if args.workers is not None else None
    grid = _grid(args)
    settings = _settings(args)
    seed = whole_number("--seed", args.seed, 0)
    n_points = int(np.prod([len(v) for v in grid.values()]))
    computed = []
    t0 = time.perf_counter()
    try:
        ds = sweep(grid, seed=seed, store=args.out, workers=workers, scheduler=args.scheduler,
                   progress=not args.quiet, on_point=lambda *a: computed.append(a), **settings)
    except KeyboardInterrupt:
        try:
            done = int(open_sweep(args.out, "--out")["done"].sum())
        except (OSError, ValueError):      # interrupted before the store was made (or it is another's)
            done = 0
        print(f"calidea sweep: interrupted: {done} of {n_points} points are in {args.out}; "
              f"rerun the same command to measure the rest", file=sys.stderr)
        return 130
    except ValueError as e:
        raise _flag_error(e, {"store": "--out", "workers": "--workers", "scheduler": "--scheduler",
                              "seed": "--seed", "bin_width_nm": "--bin-nm"}) from None
    print(f"wrote {args.out}: {n_points} points ({len(computed)} measured now, {n_points - len(computed)} "
          f"already there), {ds.sizes['wavelength_nm']} bins, {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
