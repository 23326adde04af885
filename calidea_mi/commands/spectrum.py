"""``calidea spectrum``: the reflection spectrum of the dimpled shield (paper Sec. V, Figs. 8-9)."""
from __future__ import annotations

import sys
from pathlib import Path

HELP = "measure the reflection spectrum of the dimpled shield (or the flat stack) -> CSV + PNG"


def _count(text: str) -> int:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--rays must be a number like 1e6, got {text!r}") from None
    if not (value >= 1 and value == int(value)):
        raise ValueError(f"--rays must be a positive integer, got {text!r}")
    return int(value)


def add_arguments(p) -> None:
    p.add_argument("--incidence", type=float, default=15.0, metavar="DEG", help="incidence angle (default 15)")
    p.add_argument("--rays", default="1e6", help="source rays (forward) or samples (reciprocal), e.g. 1e7")
    p.add_argument("--engine", choices=["forward", "reciprocal"], default="forward")
    p.add_argument("--flat", action="store_true", help="the flat multilayer instead of the dimpled surface")
    p.add_argument("--batches", type=int, default=8, help="independent batches for the error bars (default 8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--triangles", type=int, default=20000, help="triangles per cell (default 20000)")
    p.add_argument("--preset", choices=["paper"], help="the paper's 352-triangle cell")
    p.add_argument("--bin-nm", type=float, default=1.0, help="detector bin width [nm] (default 1)")
    p.add_argument("--polarization", choices=["stokes", "average"], default="stokes")
    p.add_argument("--stack", help="stack JSON file (default: the paper's 12-layer mirror)")
    p.add_argument("--out", default="spectrum.csv", help="CSV path (a PNG plot is written beside it)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from .. import plots
    from ..optics import Stack
    from ..spectrometer.measure import measure

    rays = _count(args.rays)
    if args.batches < 2:
        raise ValueError(f"--batches must be >= 2 for error bars, got {args.batches}")
    stack = Stack.load(args.stack) if args.stack else None
    out = Path(args.out)
    kwargs = dict(engine=args.engine, rays=rays, batches=args.batches, seed=args.seed, flat=args.flat,
                  stack=stack, triangles_per_cell=args.triangles, preset=args.preset, bin_width_nm=args.bin_nm,
                  polarization=args.polarization)
    partial_path = out.with_suffix(".partial.csv")

    def save_partial(i, result):
        result.to_csv(partial_path)

    if args.engine == "forward":
        kwargs.update(progress=not args.quiet, on_batch=save_partial)
    result = measure(args.incidence, **kwargs)
    result.to_csv(out)
    if partial_path.exists():
        partial_path.unlink()
    status = " (PARTIAL: interrupted)" if result.partial else ""
    print(f"wrote {out}{status}: {len(result.wavelength_nm)} bins, peak {result.peak_nm():.1f} nm "
          f"(flat {result.peak_nm('flat'):.1f} nm), max stderr {result.stderr.max():.2e}, "
          f"{result.meta.get('wall_s')} s", file=sys.stderr)
    if "two_bounce" in result.components and result.components["two_bounce"].any():
        print(f"double-reflection component peaks at {result.peak_nm('two_bounce'):.1f} nm", file=sys.stderr)
    if not args.no_plot:
        png = out.with_suffix(".png")
        plots.plot_spectrum(result, png)
        print(f"wrote {png}", file=sys.stderr)
    return 130 if result.partial else 0
