"""``calidea spectrum``: the reflection spectrum of the dimpled shield (paper Sec. V, Figs. 8-9).

One angle writes ``--out`` (CSV) and a PNG plot beside it; several angles (``--incidence 15 45``
or ``--incidence-range``) write one CSV + PNG per angle, named ``s_15deg.csv``, ``s_45deg.csv``.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from .. import _cli_interrupt
from . import _common
from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL
from ..spectral import MAX_BIN_NM
from ..variants import POLARIZATIONS

HELP = "measure the reflection spectrum of the dimpled shield (or the flat stack) -> CSV + PNG"

#: library parameter -> CLI flag, for errors raised by measure() and its parts
FLAGS = {"flat=True": "--flat", "width_nm": "--bin-nm", "bin_width_nm": "--bin-nm",
         "triangles_per_cell": "--triangles", "preset": "--preset", "incidence_deg": "--incidence"}


def add_arguments(p) -> None:
    """The flags of ``calidea spectrum`` (``calidea spectrum -h`` lists them)."""
    _common.add_incidence(p, default=[15.0], what="; several write one CSV per angle")
    p.add_argument("--rays", metavar="N", help="source rays (forward) or samples (reciprocal) per "
                                                 "angle, e.g. 1e7 (default 1e6)")
    p.add_argument("--engine", choices=["forward", "reciprocal"], default="forward")
    p.add_argument("--flat", action="store_true", help="the flat multilayer instead of the dimpled surface")
    p.add_argument("--batches", default="8", metavar="N", help="independent batches for the error bars (default 8)")
    p.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    p.add_argument("--triangles", metavar="N", help=f"triangles per cell (default {MEASURE_TRIANGLES_PER_CELL})")
    p.add_argument("--preset", choices=["paper"], help="the paper's 352-triangle cell")
    p.add_argument("--bin-nm", default="1", metavar="NM", help="detector bin width [nm] (default 1)")
    p.add_argument("--polarization", choices=list(POLARIZATIONS), default="stokes")
    p.add_argument("--stack", metavar="FILE.json", help="stack JSON file (default: the paper's 12-layer mirror)")
    p.add_argument("--out", default="spectrum.csv", metavar="FILE.csv",
                   help="CSV path, .csv (a PNG plot is written beside it; default spectrum.csv)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--log", action="store_true", help="plot the total on a log axis too "
                                                     "(the components' panel is always log)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@dataclass(frozen=True)
class Settings:
    """Checked settings of one measurement (what :func:`measure_and_write` passes to measure)."""

    rays: int = 2 ** 20
    engine: str = "forward"
    flat: bool = False
    batches: int = 8
    seed: int = 0
    triangles: int | None = None     # (the measurement's default mesh; none with a preset or flat)
    preset: str | None = None
    bin_nm: float = 1.0
    polarization: str = "stokes"
    stack: object = None


def settings_from_args(args) -> Settings:
    """Check the CLI values (each error names its flag)."""
    from .stack import load_stack

    from ..spectrometer.measure import check_mesh
    cells = 1 if args.engine == "forward" else 49  # the reciprocal engine's 7 x 7 patch
    tri = None if args.triangles is None else _common.triangles(args.triangles, cells=cells)
    with _common.flag_names(FLAGS):
        check_mesh(args.flat, tri, args.preset)        # (the measurement's rule, before any work)
    batches = _common.count("--batches", args.batches, 2)
    rays = _common.rays(args.rays, batches=batches, default="1e6")
    args.rays = args.rays or str(rays)             # (the CSV's cli.rays: what was measured)
    return Settings(rays=rays, engine=args.engine, flat=args.flat,
                    batches=batches,
                    seed=_common.seed(args.seed), triangles=tri,
                    preset=args.preset,
                    bin_nm=_common.number("--bin-nm", args.bin_nm, 0, MAX_BIN_NM, strict_min=True),
                    polarization=args.polarization,
                    stack=load_stack(args.stack) if args.stack else None)


def outputs(out, angles_deg, plot: bool = True, flag: str = "--incidence",
            inputs: dict | None = None) -> list[tuple[float, Path, Path | None]]:
    """(angle, CSV, PNG or None) of each angle; refused (naming --out, or ``flag`` for angles
    whose file names collide) if they collide, are one of ``inputs`` (``{flag: path}``) or
    cannot be written. One angle writes ``out`` itself, several ``out`` with ``_<angle>deg``."""
    from .. import files

    csv, _ = _common.csv_with_plot("--out", out)
    if len(angles_deg) > 1:
        _common.distinct_angles(flag, angles_deg, lambda a: _common.per_angle(csv, a).name, "file name")
    plan, check = [], {}
    for a in angles_deg:
        path = csv if len(angles_deg) == 1 else _common.per_angle(csv, a)
        png = path.with_suffix(".png") if plot else None
        plan.append((float(a), path, png))
        check[f"--out ({path.name})" if len(angles_deg) > 1 else "--out"] = path
        check[f"the plot of {path.name}"] = png
        check[f"the partial file of {path.name}"] = partial_path(path)
    files.check_outputs(check, inputs)
    return plan


def partial_path(csv: Path) -> Path:
    """Where the batches finished so far are kept while a forward run goes on."""
    return csv.with_name(csv.stem + ".partial.csv")


def _write_csv(result, path: Path) -> None:
    result.to_csv(path, name="--out")          # (atomically: write_table_csv)


def measure_and_write(angle_deg: float, csv: Path, png: Path | None, settings: Settings,
                      meta: dict | None = None, quiet: bool = True, log: bool = False):
    """Measure one spectrum, write its CSV (``meta`` added to its header) and plot, print a
    summary on stderr; returns the MeasuredSpectrum."""
    from .. import files, plots
    from ..spectrometer.measure import measure

    s = settings
    kwargs = dict(engine=s.engine, rays=s.rays, batches=s.batches, seed=s.seed, flat=s.flat,
                  stack=s.stack, triangles_per_cell=s.triangles, preset=s.preset,
                  bin_width_nm=s.bin_nm, polarization=s.polarization)
    partial = partial_path(csv)
    extra = dict(meta or {}, seed=s.seed)

    def save_partial(i, result):
        result.meta.update(extra)
        _write_csv(result, partial)

    if s.engine == "forward":
        kwargs.update(progress=not quiet, on_batch=save_partial)
    with files.output_lock(csv, "--out"), _common.flag_names(FLAGS):
        try:
            result = measure(float(angle_deg), **kwargs)
        except Exception:
            partial.unlink(missing_ok=True)     # (a checkpoint of a run that failed: nothing to resume)
            raise
        result.meta.update(extra)
        _write_csv(result, csv)
        partial.unlink(missing_ok=True)
        if png is not None:
            plots.plot_spectrum(result, png, log=log)
    report(result, csv, png, flat=s.flat)
    return result


def report(result, csv, png, flat: bool) -> None:
    """The summary lines: peaks (a component's only if significant), errors, files."""
    status = f" (PARTIAL: {_cli_interrupt.what()})" if result.partial else ""
    flat_peak = f" (flat {result.peak_nm('flat'):.1f} nm)" if result.flat is not None else ""
    print(f"wrote {csv}{status}: {len(result.wavelength_nm)} bins, peak {result.peak_nm():.1f} nm"
          f"{flat_peak}, max stderr {result.stderr.max():.2e}, {result.meta.get('wall_s')} s",
          file=sys.stderr)
    side = None if flat else _common.component_peak_nm(result, "two_bounce")
    if side is not None:
        print(f"double-reflection component peaks at {side:.1f} nm", file=sys.stderr)
    if png is not None:
        print(f"wrote {png}", file=sys.stderr)


def run(args) -> int:
    """Run ``calidea spectrum`` on the parsed ``args``; returns the exit status."""
    angles = _common.incidence_angles(args)
    settings = settings_from_args(args)
    plan = outputs(args.out, angles, plot=not args.no_plot, flag=_common.incidence_flag(args),
                   inputs={"--stack": args.stack})
    meta = _common.settings_meta(args)
    partial = False
    for angle, csv, png in plan:
        result = measure_and_write(angle, csv, png, settings, meta=meta,
                                   quiet=args.quiet, log=args.log)
        partial = partial or result.partial
        if result.partial:
            break
    return _cli_interrupt.exit_status() if partial else 0
