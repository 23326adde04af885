"""``calidea fit``: fit a structure to a measured spectrum -> JSON report + PNG (fit and residuals).

``calidea fit measured.csv --model dimpled --free period_nm,n_low --incidence 15 --out fit.json``
"""
from __future__ import annotations

from pathlib import Path

from . import _common
from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL
from ..spectral import MAX_BIN_NM

HELP = "fit a structure (flat stack or dimpled surface) to a measured spectrum -> JSON report + PNG"


def add_arguments(p) -> None:
    """The flags of ``calidea fit`` (``calidea fit -h`` lists them)."""
    p.add_argument("measured", metavar="FILE.csv", nargs="+",
                   help="measured spectrum CSV (wavelength_nm, reflectance[, stderr]); several are fitted together")
    p.add_argument("--model", choices=["flat", "dimpled"], default="flat")
    p.add_argument("--free", default="period_nm", metavar="A,B",
                   help="free parameters, e.g. period_nm,n_low,scale,background (default period_nm)")
    p.add_argument("--incidence", nargs="+", metavar="DEG",
                   help="incidence of each file [deg], space- or comma-separated (default: the file's "
                        "'# incidence_deg=' line)")
    p.add_argument("--stack", metavar="FILE.json", help="start stack (default: the paper's 12-layer mirror)")
    p.add_argument("--periods", metavar="N[,M..]", help="numbers of periods to scan, e.g. 5,6,7")
    p.add_argument("--starts", default="1", metavar="N", help="multi-start: number of starts (default 1)")
    p.add_argument("--rays", metavar="N", help="dimpled: rays traced once per angle (default 2^16)")
    p.add_argument("--seed", metavar="N", help="dimpled: seed of the one trace (default 0)")
    p.add_argument("--bin-nm", metavar="NM", help="model bin width [nm], the measurement's (dimpled: default 5; "
                                                  "flat: default none, R at the file's wavelengths)")
    p.add_argument("--out", default="fit.json", metavar="FILE.json",
                   help="JSON report (a PNG of the fit and residuals is written beside it)")
    p.add_argument("--no-plot", action="store_true")


def _outputs(args):
    """The report and its plot, checked before any work: never a measured file nor --stack."""
    from .. import files
    out = args.out
    if out is None or str(out).strip() == "" or Path(out).suffix.lower() != ".json":
        raise ValueError(f"--out must end in .json (a PNG plot is written beside it), got {out!r}")
    return files.check_outputs({"--out": out, "--out (plot)": Path(out).with_suffix(".png")},
                               inputs={"FILE.csv": list(args.measured), "--stack": args.stack})


def _recorded_bin_nm(paths) -> float | None:
    """The bin width [nm] the measured files record (``# cli.bin_nm=``, a calidea spectrum's),
    said on stderr; None if none records one; refused if they differ: a spectrum of 50-nm bins
    fitted as points gave a period of 181.0 +- 0.66 nm for 180."""
    import sys

    from ..files import csv_lines
    found = {}
    for path in paths:
        try:
            meta = csv_lines(path, complete=False)[1]
            if "cli.bin_nm" in meta:
                found[path] = float(meta["cli.bin_nm"])
        except (OSError, ValueError):
            continue          # (the measurement's own reader names what is wrong with the file)
    widths = set(found.values())
    if len(widths) > 1:
        raise ValueError(f"the measured files record different bins ({', '.join(f'{p}: {w:g} nm' for p, w in found.items())}"
                         f"); fit them separately or give --bin-nm")
    if not widths:
        return None
    width = widths.pop()
    print(f"calidea fit: the model's bins are {width:g} nm, as the files record (cli.bin_nm; --bin-nm sets "
          f"another)", file=sys.stderr)
    return width


def _recorded_mesh(paths) -> dict:
    """The dimpled model's mesh as the measured files record it (a calidea spectrum's
    ``cli.preset`` and ``cli.triangles``: the preset, a count, or neither, the measurement's
    default), said on stderr; {} (the model's own, the paper's 352 facets) if none records it;
    refused if they differ. A spectrum of the 20000-triangle default fitted on the 352 facets
    gave reduced chi^2 9 and a scale 2 sigma off, blamed on the model's rays."""
    import sys

    from ..files import csv_lines
    found = {}
    for path in paths:
        try:
            meta = csv_lines(path, complete=False)[1]
        except (OSError, ValueError):
            continue          # (the measurement's own reader names what is wrong with the file)
        if "cli.preset" not in meta:
            continue
        if meta["cli.preset"] not in ("", "None"):
            found[path] = (meta["cli.preset"], None)
        else:
            count = meta.get("cli.triangles", "None")
            found[path] = (None, MEASURE_TRIANGLES_PER_CELL if count in ("", "None") else int(float(count)))
    meshes = set(found.values())
    if len(meshes) > 1:
        raise ValueError(f"the measured files record different meshes ({', '.join(f'{p}: {m}' for p, m in found.items())}"
                         f"); fit them separately")
    if not meshes:
        return {}
    preset, count = meshes.pop()
    print(f"calidea fit: the model's mesh is {'the ' + preset + ' preset' if preset else f'{count} triangles a cell'}, "
          f"as the files record (cli.preset, cli.triangles)", file=sys.stderr)
    return {"preset": preset, "triangles_per_cell": count}


def _options(args) -> dict:
    from ..fitting.solve import MAX_PERIODS, MAX_STARTS
    from .stack import load_stack
    incidence = None
    if args.incidence:
        incidence = [_common.number("--incidence", a, 0, 90, strict_max=True)
                     for a in _common.split_commas(args.incidence, "--incidence")]
        if len(incidence) != len(args.measured):
            raise ValueError(f"--incidence: {len(incidence)} angles for {len(args.measured)} files")
    periods = None
    if args.periods is not None:
        periods = [_common.count("--periods", v, 1, MAX_PERIODS)
                   for v in _common.split_commas([args.periods], "--periods")]
    stack = load_stack(args.stack)
    if not stack.layers:
        raise ValueError(f"--stack {args.stack!r}: the stack has no layers to fit")
    opts = dict(free=args.free, stack=stack, periods=periods,
                starts=_common.count("--starts", args.starts, 1, MAX_STARTS),
                incidence_deg=incidence if incidence is None or len(incidence) > 1 else incidence[0])
    given = [f for f, v in (("--rays", args.rays), ("--seed", args.seed)) if v is not None]
    if given and args.model == "flat":    # (they were ignored: the flat model is a transfer matrix, no rays)
        raise ValueError(f"--model flat traces no rays: drop {', '.join(given)}")
    bin_nm = (_recorded_bin_nm(args.measured) if args.bin_nm is None
              else _common.number("--bin-nm", args.bin_nm, 0, MAX_BIN_NM, strict_min=True))
    if args.model == "dimpled":
        opts.update(rays=_common.rays(args.rays or "65536"), seed=_common.seed(args.seed or "0"),
                    bin_width_nm=5.0 if bin_nm is None else bin_nm, **_recorded_mesh(args.measured))
        return opts
    if bin_nm is not None:  # (ignored before: a spectrum of 50-nm bins fitted as points, 181 nm for 180)
        opts["bin_width_nm"] = bin_nm
    return opts


def run(args) -> int:
    """Run ``calidea fit`` on the parsed ``args``; returns the exit status."""
    from ..fitting import fit
    from ..fitting.measurement import as_measurements
    for f in args.measured:
        if Path(f).is_dir():
            raise ValueError(f"FILE.csv {f!r} is a folder; give a measured spectrum's CSV file")
        if not Path(f).is_file():
            raise ValueError(f"FILE.csv {f!r} does not exist")
    paths = _outputs(args)
    opts = _options(args)
    try:
        meas = as_measurements([str(f) for f in args.measured], opts.pop("incidence_deg"), name="FILE.csv")
    except ValueError as e:       # (a file's own error begins with its path: named as the argument)
        text = f"FILE.csv {e}" if any(str(e).startswith(str(Path(f))) for f in args.measured) else str(e)
        raise ValueError(text + ("" if "incidence" not in text or "--incidence" in text
                                 else " (--incidence)")) from None
    try:
        result = fit(meas, args.model, **opts)
    except ValueError as e:
        msg = str(e)
        if msg.startswith("free:") or "not in free" in msg or "start value" in msg:
            raise ValueError(f"--free {args.free!r}: {msg}") from None
        if msg.startswith(("periods ", "periods:")):     # the API's checks (repeats, a periodic stack)
            raise ValueError(f"--{msg}") from None
        raise
    with _common.locks({"--out": paths["--out"]}):
        result.save_json(paths["--out"], name="--out")
        if not args.no_plot:
            result.plot(paths["--out (plot)"], name="--out")
    print(result.summary())
    print(f"wrote {paths['--out']}" + ("" if args.no_plot else f" and {paths['--out (plot)']}"))
    return 0
