"""``calidea demo``: the main job (README command one): the paper's stack, the dimpled shield
measured at 15 and 45 degrees, and a microscope image of it."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "the main job: the paper's stack, spectra at 15 and 45 deg, a microscope image (into --out)"


def add_arguments(p) -> None:
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--rays", default="262144", help="source rays per spectrum (default 2^18)")
    p.add_argument("--spp", type=int, default=32, help="samples per pixel of the image (default 32)")
    p.add_argument("--no-image", action="store_true", help="skip the microscope image")


def run(args) -> int:
    from . import spectrum as spectrum_cmd
    from . import stack as stack_cmd

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print("== 1. the paper's 12-layer Bragg mirror (90 nm, 1.56 / 1.40 on chitin): R(lambda)")
    stack_cmd.run(argparse.Namespace(stack=None, incidence=[0.0, 15.0, 45.0], wavelengths=[380.0, 780.0, 20.0],
                                     polarization="unpolarized", csv=str(out / "paper_stack_R.csv")))
    for theta in (15, 45):
        print(f"\n== 2. the dimpled shield at {theta} deg (forward engine, paper's source and detector)")
        spectrum_cmd.run(argparse.Namespace(
            incidence=float(theta), rays=args.rays, engine="forward", flat=False, batches=8, seed=0,
            triangles=20000, preset=None, bin_nm=1.0, polarization="stokes", stack=None,
            out=str(out / f"spectrum_{theta}deg.csv"), no_plot=False, quiet=True))
    if not args.no_image:
        from ..render import render_scene
        print("\n== 3. microscope image of the dips, lit just off the normal (Sec. III A)")
        result = render_scene("microscope", spp=args.spp, progress=False)
        written = result.save(out / "microscope.exr", spectral_exr=out / "microscope_bands.exr",
                              png=out / "microscope.png")
        for kind, path in written.items():
            print(f"  wrote {kind}: {path}")
    print(f"\nall outputs in {out}/ ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0
