"""``calidea sweep``: spectra over a grid of incidences (and any other parameters) into a Zarr store,
resumable, in this process, on a local pool (``--workers``) or on Dask (``--scheduler``)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from .. import _cli_interrupt
from . import _common
from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL

HELP = "measure spectra over a grid (incidence x parameters) into a resumable Zarr store"


def add_arguments(p) -> None:
    """The flags of ``calidea sweep`` (``calidea sweep -h`` lists them)."""
    angles = p.add_mutually_exclusive_group(required=True)
    angles.add_argument("--incidence", nargs="+", metavar="DEG",
                        help="incidence angles [deg], space- or comma-separated")
    angles.add_argument("--incidence-range", type=float, nargs=3, metavar=("START", "STOP", "STEP"),
                        help="incidence angles START..STOP (inclusive) every STEP [deg]")
    p.add_argument("--param", action="append", default=[], metavar="NAME=START:STOP:STEP|NAME=V1,V2",
                   help="another swept parameter, e.g. layer_thickness_nm=85:100:5 or radius_um=40,44 "
                        "(repeatable; names: see calidea_mi.studies.PARAMETERS)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a fixed parameter, e.g. azimuth_deg=90 (repeatable)")
    p.add_argument("--rays", help="source rays per point (default 1e6)")
    p.add_argument("--batches", help="independent batches per point (default 8)")
    p.add_argument("--seed", default="0", help="sweep seed (each point's seed derives from it)")
    p.add_argument("--engine", choices=["forward", "reciprocal"], help="default forward")
    p.add_argument("--preset", choices=["paper"], help="the paper's 352-triangle cell")
    p.add_argument("--triangles", help=f"triangles per cell (default {MEASURE_TRIANGLES_PER_CELL})")
    p.add_argument("--bin-nm", type=float, default=5.0, help="detector bin width [nm] (default 5)")
    p.add_argument("--out", default="sweep.zarr", help="Zarr store (folder); rerun to resume (default sweep.zarr)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", help="run on N local worker processes")
    where.add_argument("--scheduler", metavar="ADDR", help="run on a Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_param(flag: str, text: str) -> tuple[str, list]:
    """``NAME=START:STOP:STEP`` or ``NAME=V1,V2,...`` -> (name, values), each value checked
    against the parameter's kind (one-line errors name ``flag`` and ``text``)."""
    from ..studies import PARAMETERS
    from ..studies.parameters import normalize_value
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
        values = _common.grid(f"{flag} {name}", (start, stop, step)).tolist()
    else:
        keep_text = PARAMETERS[name].kind is str          # lattice=square, engine=forward
        values = [v.strip() if keep_text else _value(v.strip()) for v in spec.split(",")]
    try:
        values = [normalize_value(name, v) for v in values]
    except ValueError as e:
        raise ValueError(f"{flag} {text!r}: {e}") from None
    if len(set(values)) != len(values):
        raise ValueError(f"{flag} {text!r}: a value is given twice")
    return name, values


def _grid(args) -> dict:
    if args.incidence is not None:
        angles = [_common.number("--incidence", a, 0.0, 90.0, strict_max=True)
                  for a in _common.split_commas(args.incidence, "--incidence")]
        if len(set(angles)) != len(angles):
            raise ValueError(f"--incidence {' '.join(f'{a:g}' for a in angles)}: an angle is given twice")
    else:
        angles = _common.grid("--incidence-range", args.incidence_range).tolist()
        if angles[0] < 0.0 or angles[-1] >= 90.0:
            raise ValueError(f"--incidence-range: angles must be in [0, 90), got {angles[0]:g} to {angles[-1]:g}")
    grid = {"incidence_deg": angles}
    for text in args.param:
        name, values = parse_param("--param", text)
        if name in grid:
            flag = "--incidence/--incidence-range" if name == "incidence_deg" else "another --param"
            raise ValueError(f"--param {text!r}: {name} is already swept by {flag}")
        grid[name] = values
    return grid


#: parameters with their own flag: (flag, default)
_FLAGS = {"rays": ("--rays", "1e6"), "batches": ("--batches", "8"), "engine": ("--engine", "forward"),
          "triangles_per_cell": ("--triangles", str(MEASURE_TRIANGLES_PER_CELL)), "preset": ("--preset", None)}


def _settings(args, grid: dict) -> dict:
    """The fixed settings: the flags (their defaults where not given), then ``--set``; a
    parameter given twice (a flag and --param or --set) is refused naming both."""
    from ..validate import whole_number
    given = {name: getattr(args, flag[2:]) for name, (flag, _) in _FLAGS.items()}
    fixed = {}
    for text in args.set:
        name, values = parse_param("--set", text)
        if len(values) != 1:
            raise ValueError(f"--set {text!r}: one value (use --param to sweep)")
        if name in grid:
            by = "--incidence" if name == "incidence_deg" else "--param"
            raise ValueError(f"--set {text!r}: {name} is swept by {by}; give it once")
        if name in fixed:
            raise ValueError(f"--set {text!r}: {name} is set twice")
        if given.get(name) is not None:
            raise ValueError(f"--set {text!r}: {name} is also given by {_FLAGS[name][0]}; give it once")
        fixed[name] = values[0]
    if fixed.get("flat") is True:
        _common.refuse_mesh_on_flat("--set flat=True", {_FLAGS[n][0]: given[n] for n in ("triangles_per_cell", "preset")})
    preset = given["preset"] or fixed.get("preset")
    if preset:                  # the preset's mesh: a triangle count would be recorded and ignored
        tri = next((f for f, on in (("--triangles", given["triangles_per_cell"] is not None),
                                    ("--set triangles_per_cell", "triangles_per_cell" in fixed),
                                    ("--param triangles_per_cell", "triangles_per_cell" in grid)) if on), None)
        _common.check_preset(preset, tri, "--preset" if given["preset"] else "--set preset")
    for name, (flag, default) in _FLAGS.items():
        if name in grid and given[name] is not None:
            raise ValueError(f"{flag} {given[name]}: {name} is also swept by --param; give it once")
        if name in grid or name in fixed or (given[name] or default) is None:
            continue
        if name == "triangles_per_cell" and (preset or (fixed.get("flat") is True and given[name] is None)):
            continue            # (no default mesh: the preset's own, or none for the flat stack)
        value = given[name] or default
        if name == "rays":
            value = _common.rays(value, flag)  # at most 2**36 per point, as every command
        elif name in ("batches", "triangles_per_cell"):
            value = whole_number(flag, value, {"batches": 2, "triangles_per_cell": 2}[name])
        fixed[name] = value
    if isinstance(fixed.get("rays"), int) and isinstance(fixed.get("batches"), int):
        by = {name: f"--set {name}" if any(t.partition("=")[0].strip() == name for t in args.set) else _FLAGS[name][0]
              for name in ("rays", "batches")}
        typed = given["rays"] is not None or by["rays"].startswith("--set")
        fixed["rays"] = _common.rays(fixed["rays"] if typed else None, by["rays"], fixed["batches"], by["batches"],
                                     default=fixed["rays"])   # (the default: rounded to a multiple)
    return {**fixed, "bin_width_nm": args.bin_nm}


def _flag_error(e: ValueError, names: dict) -> ValueError:
    """Rename API parameters to the CLI's flags in a message."""
    text = str(e)
    for api, flag in names.items():
        if text.startswith(api + " ") or text.startswith(f"{api}:"):
            return ValueError(flag + text[len(api):])
    return e


def _store(out):
    """``--out``: a Zarr store folder named ``*.zarr`` (a store under another tool's suffix,
    ``x.nc``, reads as a file it is not). An empty path or a file is left to the store's own
    check (:func:`calidea_mi.files.check_output_folder`: "is a file; give a folder")."""
    if out is None or not str(out).strip() or Path(str(out)).is_file():
        return out
    if Path(str(out)).suffix.lower() != ".zarr" or not Path(str(out)).stem:
        raise ValueError(f"--out must end in .zarr (a Zarr store folder; rerun to resume), got {str(out)!r}")
    return str(out)


def _check_params(args, grid: dict, settings: dict, seed: int) -> None:
    """Each ``--set`` and ``--param`` checked alone at the first incidence (cheap: no mesh, no
    JIT), so that a bad value is refused naming its flag, not a point of the grid."""
    from ..studies.sweep import sweep_definition
    first = {"incidence_deg": grid["incidence_deg"][:1]}
    names = {text: text.partition("=")[0].strip() for text in args.set}
    flags_only = {k: v for k, v in settings.items() if k not in names.values()}
    checks = [("--set", text, first, {**flags_only, name: settings[name]}) for text, name in names.items()]
    checks += [("--param", text, {**first, text.partition("=")[0].strip(): grid[text.partition("=")[0].strip()]},
                settings) for text in args.param]
    sweep_definition(first, seed=seed, **flags_only)       # the flags alone
    for flag, text, points, fixed in checks:
        try:
            sweep_definition(points, seed=seed, **fixed)
        except ValueError as e:
            raise ValueError(f"{flag} {text!r}: {str(e).partition('}: ')[2] or e}") from None


def run(args) -> int:
    """Run ``calidea sweep`` on the parsed ``args``; returns the exit status."""
    from ..studies import open_sweep, sweep
    from ..validate import whole_number
    workers = whole_number("--workers", args.workers, 1) if args.workers is not None else None
    args.out = _store(args.out)
    grid = _grid(args)
    settings = _settings(args, grid)
    seed = whole_number("--seed", args.seed, 0)
    try:
        _check_params(args, grid, settings, seed)
    except ValueError as e:
        raise _flag_error(e, {"seed": "--seed", "bin_width_nm": "--bin-nm"}) from None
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
        print(f"calidea sweep: {_cli_interrupt.what()}: {done} of {n_points} points are in {args.out}; "
              f"rerun the same command to measure the rest", file=sys.stderr)
        return _cli_interrupt.exit_status()         # (130 after Ctrl-C, 143 after SIGTERM)
    except ValueError as e:
        raise _flag_error(e, {"store": "--out", "workers": "--workers", "scheduler": "--scheduler",
                              "seed": "--seed", "bin_width_nm": "--bin-nm"}) from None
    print(f"wrote {args.out}: {n_points} points ({len(computed)} measured now, {n_points - len(computed)} "
          f"already there), {ds.sizes['wavelength_nm']} bins, {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
