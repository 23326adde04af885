"""``calidea brdf``: the spectral BRDF of the dimpled surface (issue 14), measured by the forward
engine with a goniometer on the infinite lattice, written as the BRDF file (docs/brdf.rst).

One incidence (``--incidence 15``, ``--azimuth 0``) writes ``--out`` (``.nc`` or ``.zarr``) and a
PNG of the outgoing hemisphere in colour beside it; several (``--incidence 0 10 20`` and/or
``--azimuth 0 22.5 45``; every azimuth within [0, 45]: the square lattice's C4v symmetry; [0, 30]
for ``--lattice hexagonal``, C6v) write the table
over incidence in one file (values may also be given comma-separated: ``--incidence 0,15,30``): a
sweep of points run here, on ``--workers N`` local processes or on a Dask ``--scheduler ADDR``,
written point by point into the Zarr ``--store`` if given (rerun to resume).
"""
from __future__ import annotations

import sys

import numpy as np

from .. import _cli_interrupt
from . import _common
from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL
from ..spectral import MAX_BIN_NM
from ..variants import POLARIZATIONS

HELP = "measure the spectral BRDF of the dimpled surface (one incidence or a table) -> .nc + PNG"

#: library parameter -> CLI flag, for errors raised by the measurement
FLAGS = {**_common.GEOMETRY_FLAGS, "flat=True": "--flat",
         "transmission=False; calidea brdf --no-transmission": "--no-transmission",
         "or 'monte_carlo' follows": "or --method monte_carlo follows",
         "incidence_deg": "--incidence", "azimuth_deg": "--azimuth", "theta_step_deg": "--theta-step",
         "phi_step_deg": "--phi-step", "bin_width_nm": "--bin-nm", "triangles_per_cell": "--triangles",
         "phi_i_deg": "--azimuth", "theta_i_deg": "--incidence", "rays": "--rays", "batches": "--batches",
         "workers": "--workers", "scheduler": "--scheduler", "width_nm": "--bin-nm", "method": "--method",
         "preset": "--preset"}


def add_arguments(p) -> None:
    """The flags of ``calidea brdf`` (``calidea brdf -h`` lists them)."""
    _common.add_incidence(p, default=[15.0], what="; several make a table")
    p.add_argument("--azimuth", nargs="+", default=["0"], metavar="DEG",
                   help="incidence azimuth(s) [deg] from +x in [0, 45] (square lattice, C4v) or [0, 30] "
                        "(hexagonal, C6v); default 0")
    p.add_argument("--rays", metavar="N", help="source rays per incidence (default 1e6)")
    p.add_argument("--batches", metavar="N", help="independent batches for the error bars (default 8)")
    p.add_argument("--seed", metavar="N", help="random seed (default 0)")
    p.add_argument("--triangles", metavar="N",
                   help=f"triangles per cell (default {MEASURE_TRIANGLES_PER_CELL}, smooth normals)")
    p.add_argument("--preset", choices=["paper"], help="the paper's 352-triangle faceted cell")
    _common.add_dip_geometry(p)
    p.add_argument("--flat", action="store_true", help="the flat multilayer (a pure delta lobe)")
    p.add_argument("--theta-step", default="2", metavar="DEG", help="outgoing polar bin width [deg] (default 2)")
    p.add_argument("--phi-step", default="2", metavar="DEG", help="outgoing azimuth bin width [deg] (default 2)")
    p.add_argument("--bin-nm", default="5", metavar="NM", help="wavelength bin width [nm] (default 5)")
    p.add_argument("--polarization", choices=list(POLARIZATIONS), default="stokes")
    p.add_argument("--method", choices=["monte_carlo", "analytic", "hybrid"], default="monte_carlo",
                   help="the forward engine on the mesh (default), the dips' closed form (no noise; needs an "
                        "absorbing substrate or --no-transmission), or for a lossless substrate the closed form "
                        "plus the engine's Monte Carlo of the light that went through the substrate")
    p.add_argument("--no-transmission", action="store_true",
                   help="drop the light refracted into the substrate (what comes back out of it is not measured)")
    p.add_argument("--stack", metavar="FILE.json", help="stack JSON file (default: the paper's 12-layer mirror)")
    p.add_argument("--out", default="brdf.nc", metavar="FILE.nc", help="BRDF file, .nc or .zarr (default brdf.nc)")
    p.add_argument("--store", metavar="FOLDER", help="a table's resumable Zarr store (points saved as they finish)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", metavar="N", help="run a table's points on N local worker processes")
    where.add_argument("--scheduler", metavar="ADDR", help="run a table's points on Dask, e.g. tcp://host:8786")
    p.add_argument("--no-plot", action="store_true", help="no PNG")
    p.add_argument("--quiet", action="store_true", help="no progress")


def _setup(args):
    from ..geometry import DimpleLattice
    from ..multiscale import BrdfSetup
    from .stack import load_stack
    _common.check_preset(args.preset, None if args.triangles is None else "--triangles")
    geometry = _common.dip_geometry(args)
    geometry_flags = [_common.GEOMETRY_FLAGS[k] for k in geometry]
    given = geometry_flags + (["--triangles"] if args.triangles else [])
    if args.flat and (given or args.preset):
        raise ValueError(f"--flat measures the flat stack, without dips or a mesh; drop "
                         f"{', '.join(given + (['--preset'] if args.preset else []))}")
    if args.preset and geometry:
        raise ValueError(f"--preset {args.preset} is the paper's cell (its geometry and mesh); drop "
                         f"{', '.join(geometry_flags)}")
    tri = MEASURE_TRIANGLES_PER_CELL if args.triangles is None else _common.triangles(args.triangles)
    theta = _common.number("--theta-step", args.theta_step, 0, 90, strict_min=True)
    phi = _common.number("--phi-step", args.phi_step, 0, 360, strict_min=True)
    with _common.flag_names(FLAGS):
        surface = DimpleLattice.paper(**geometry) if geometry else None
        return BrdfSetup(stack=load_stack(args.stack) if args.stack else None, surface=surface, flat=args.flat,
                         triangles_per_cell=tri, preset=args.preset, theta_step_deg=theta, phi_step_deg=phi,
                         bin_width_nm=_common.number("--bin-nm", args.bin_nm, 0, MAX_BIN_NM, strict_min=True),
                         polarization=args.polarization, method=args.method)


#: --rays, --batches and --seed when not given (the closed form takes them so, whatever it ignores:
#: a table's store resumes; --rays rounded down to a multiple of --batches)
RAY_DEFAULTS = {"rays": "1e6", "batches": "8", "seed": "0"}


def _no_rays_for_analytic(args, setup) -> None:
    """Refuse --rays, --batches, --seed or --triangles with --method analytic: the closed form
    traces no rays on no mesh, so the value would be ignored (and a store made with another
    value refused to resume over it)."""
    if setup.method != "analytic":
        return
    given = [f for f, v in (("--rays", args.rays), ("--batches", args.batches), ("--seed", args.seed),
                            ("--triangles", args.triangles)) if v is not None]
    if given:
        raise ValueError(f"--method analytic is the dips' closed form: it traces no rays on no mesh; drop "
                         f"{', '.join(given)}")


def _azimuths(values, setup) -> np.ndarray:
    """``--azimuth`` values [deg], each in the domain of ``setup``'s symmetry: [0, 45] for the
    square lattice's C4v, [0, 30] for the hexagonal one's C6v (the error names the folded
    azimuth that gives the same BRDF)."""
    from ..multiscale.symmetry import fold_azimuth, sector_of
    symmetry = setup.symmetry
    sector = sector_of(symmetry)
    phis = np.array([_common.number("--azimuth", a) for a in values]) + 0.0       # (-0 is 0)
    for phi in phis:
        if not 0.0 <= phi <= sector / 2:
            folded = float(fold_azimuth(phi, sector_deg=sector)[0])
            raise ValueError(f"--azimuth must lie in [0, {sector / 2:g}] deg (the {setup.surface.lattice} lattice's "
                             f"{symmetry} domain), got {phi:.12g}: measure {folded:.12g} instead (the same BRDF, "
                             f"outgoing directions mapped)")
    return phis


def _outputs(args, table: bool):
    """(file, PNG or None), checked before any work (naming the flag)."""
    from pathlib import Path
    from .. import files
    out = Path(args.out) if args.out and str(args.out).strip() else None
    if out is None or out.suffix.lower() not in (".nc", ".zarr"):
        raise ValueError(f"--out must end in .nc (NetCDF) or .zarr, got {args.out!r}")
    if out.exists():
        raise ValueError(f"--out {str(out)!r} exists; choose another name (outputs are never overwritten)")
    png = None if args.no_plot or table else out.with_suffix(".png")
    if png is not None and png.exists():
        raise ValueError(f"the plot {str(png)!r} beside --out exists; choose another --out or --no-plot")
    if args.store is not None:          # (before check_outputs, which makes --out's folder)
        if not str(args.store).strip():
            raise ValueError(f"--store must be a folder path, got {args.store!r}")
        store = Path(args.store).resolve()
        if store == out.resolve():
            raise ValueError(f"--store and --out are the same path {str(out)!r}; the store is a folder of "
                             f"points, --out the assembled file: give two names")
        if store in out.resolve().parents:
            raise ValueError(f"--out {str(out)!r} is inside --store {str(args.store)!r}; the store holds only its "
                             f"points: put --out beside it")
        if out.resolve() in store.parents:       # (the .zarr file --out would be made a folder of points)
            raise ValueError(f"--store {str(args.store)!r} is inside --out {str(out)!r}; --out is the assembled "
                             f"file: put the store beside it")
    files.check_outputs({"--out": out, "the plot": png})
    if args.store is not None:
        files.check_output_folder(args.store, "--store")
    return out, png


def run(args) -> int:
    """Run ``calidea brdf`` on the parsed ``args``; returns the exit status."""
    from .. import files
    from ..multiscale import brdf
    from ..multiscale.table import brdf_table
    from ..studies.executors import check_workers
    args.azimuth = _common.split_commas(args.azimuth, "--azimuth")
    thetas = _common.incidence_angles(args)
    setup = _setup(args)
    phis = _azimuths(args.azimuth, setup)
    table = len(thetas) > 1 or len(phis) > 1
    _no_rays_for_analytic(args, setup)
    for key in ("batches", "seed"):                    # (as recorded in the file's cli.* attributes)
        if getattr(args, key) is None:
            setattr(args, key, RAY_DEFAULTS[key])
    batches = _common.count("--batches", args.batches, 2)
    rays = _common.rays(args.rays, batches=batches, default=RAY_DEFAULTS["rays"])
    args.rays = args.rays or str(rays)
    seed = _common.count("--seed", args.seed, 0, 2 ** 31 - 1)
    workers = None if args.workers is None else check_workers(_common.count("--workers", args.workers, 1),
                                                              "--workers")
    for flag, given in (("--store", args.store), ("--workers", args.workers), ("--scheduler", args.scheduler)):
        if given is not None and not table:
            raise ValueError(f"{flag} is for a table (several --incidence or --azimuth values)")
    out, png = _outputs(args, table)
    flags = {**FLAGS, "theta_i_deg": _common.incidence_flag(args)}     # (--incidence-range if given so)
    with _common.flag_names(flags):
        n_wl = len(setup.spectral_bins())
    if png is not None and n_wl < 2:
        raise ValueError(f"--bin-nm {setup.bin_width_nm:g} leaves {n_wl} wavelength bin: the picture's colours need two or "
                         f"more; use narrower bins or --no-plot")
    if args.no_transmission and setup.method == "hybrid":
        raise ValueError("--method hybrid measures the light that comes back out of the substrate: drop "
                         "--no-transmission, or use --method analytic with it")
    engine = {"transmission": False} if args.no_transmission else {}
    with files.output_lock(out, "--out"), _common.flag_names(flags, leading={"store": "--store"}):
        measured = []
        if table:
            def tick(t, p, done, total):
                measured.append((t, p))
                if not args.quiet:
                    print(f"point {done}/{total}: theta_i {t:g}, phi_i {p:g} deg", file=sys.stderr)
            ds = brdf_table(thetas, phis, rays=rays, batches=batches, seed=seed, setup=setup,
                            store=args.store, workers=workers, scheduler=args.scheduler, on_point=tick, **engine)
        else:
            ds = brdf(float(thetas[0]), float(phis[0]), rays=rays, batches=batches, seed=seed, setup=setup,
                      progress=not args.quiet and args.method != "analytic", **engine)
        ds.attrs.update({k: str(v) for k, v in _common.settings_meta(args).items()})
        _write(ds, out, png)
    partial = bool(int(ds.attrs.get("partial", 0)))       # Ctrl-C: the batches measured so far
    _report(ds, out, png, len(measured) if table else None, partial)
    return _cli_interrupt.exit_status() if partial else 0


def _write(ds, out, png) -> None:
    """The BRDF file and its PNG, both or neither: the PNG is drawn first (into a temporary file,
    renamed into place only after the file is written), so a failing plot leaves no file."""
    from .. import files
    from ..multiscale.table import write_brdf
    if png is None:
        write_brdf(ds, out, name="--out")
        return
    from ..multiscale.plot import plot_hemisphere
    with files.atomic_path(png, "the plot") as tmp:
        plot_hemisphere(ds, tmp)
        write_brdf(ds, out, name="--out")


def _report(ds, out, png, measured_now=None, partial: bool = False) -> None:
    """Summary lines: the grid (for a table: how many points were measured now, the rest came
    from the store), albedo and delta share, the worst error bar, files."""
    from ..multiscale.brdf import STRONG_SHARE, empty_lobe_text, relative_errors
    rel = relative_errors(ds)
    worst = (f"max rel. {{}} where f > {STRONG_SHARE:.0%} of its incidence's peak: {rel.max():.1%}" if rel.size
             else empty_lobe_text(ds))
    points = ds.sizes["theta_i_deg"] * ds.sizes["phi_i_deg"]
    now = "" if measured_now is None else f" ({measured_now} measured now, {points - measured_now} already there)"
    kind = {"analytic": "quadrature error", "hybrid": "error"}.get(ds.attrs.get("method"), "stderr")
    status = f" (PARTIAL: {_cli_interrupt.what()}, {ds.attrs.get('rays_per_incidence')} rays)" if partial else ""
    print(f"wrote {out}{status}: {ds.sizes['theta_i_deg']} x {ds.sizes['phi_i_deg']} incidences{now}, "
          f"{ds.sizes['wavelength_nm']} wavelengths, {ds.sizes['theta_o_deg']} x {ds.sizes['phi_o_deg']} "
          f"outgoing bins; albedo {float(ds.albedo.mean()):.4f} (delta {float(ds.delta_weight.mean()):.4f}, "
          f"flat share {float(ds.flat_share):.4f}); " + worst.format(kind),
          file=sys.stderr)
    if png is not None:
        print(f"wrote {png}", file=sys.stderr)
