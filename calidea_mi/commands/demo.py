"""``calidea demo``: the main job (README command one): the paper's stack, the dimpled shield
measured at 15 and 45 degrees, a small sweep over incidence (its angle-wavelength map: the
reverse iridescence as a picture), a microscope image of it, and the whole shield rendered with
the macro-scale material (the dimpled surface's BRDF table)."""
from __future__ import annotations

import sys
import time

import numpy as np

from .. import _cli_interrupt
from . import _common

HELP = ("the main job: the paper's stack, spectra at 15 and 45 deg, a sweep over incidence and its "
        "angle-wavelength map, a microscope image and the whole shield (into --out)")

ANGLES_DEG = (15, 45)


def add_arguments(p) -> None:
    """The flags of ``calidea demo`` (``calidea demo -h`` lists them)."""
    p.add_argument("--out", default="out", metavar="FOLDER", help="output folder (default: out)")
    p.add_argument("--rays", default="262144", metavar="N", help="source rays per spectrum (default 2^18)")
    p.add_argument("--spp", metavar="N", help="samples per pixel of the images (default 32)")
    p.add_argument("--no-image", action="store_true", help="skip the microscope and shield images")


def _outputs(out, image: bool) -> dict:
    """Every file the demo writes, checked before any work (naming --out)."""
    from .. import files

    paths = {"stack_csv": out / "paper_stack_R.csv", "sweep_map": out / "sweep_map.png"}
    for theta in ANGLES_DEG:
        paths[f"spectrum_{theta}"] = out / f"spectrum_{theta}deg.csv"
        paths[f"plot_{theta}"] = out / f"spectrum_{theta}deg.png"
    if image:
        paths.update(exr=out / "microscope.exr", spectral_exr=out / "microscope_bands.exr",
                     png=out / "microscope.png", shield_exr=out / "shield.exr", shield_png=out / "shield.png")
    files.check_outputs({f"--out ({p.name})": p for p in paths.values()})
    paths["sweep"] = out / "sweep.zarr"      # a store (a folder): resumed, not overwritten
    return paths


def run(args) -> int:
    """Run ``calidea demo`` on the parsed ``args``; returns the exit status."""
    from . import spectrum, stack
    from .. import files

    rays = _common.rays(args.rays, batches=8, batches_flag="the demo's batches")  # (first: no folder left)
    if args.no_image and args.spp is not None:
        raise ValueError(f"--spp {args.spp}: --no-image renders no image (drop one)")
    spp = _common.count("--spp", "32" if args.spp is None else args.spp, 1, 2 ** 20)
    out = _common.output_folder("--out", args.out)
    paths = _outputs(out, image=not args.no_image)
    meta = _common.settings_meta(args)
    t0 = time.perf_counter()
    print("== 1. the paper's 12-layer Bragg mirror (90 nm, 1.56 / 1.40 on chitin): R(lambda)")
    paper, angles, wl = stack.load_stack(None), [0.0, 15.0, 45.0], np.arange(380.0, 781.0, 20.0)
    with files.output_lock(paths["stack_csv"], "--out"):
        R, peaks = stack.print_table(paper, wl, angles)
        stack.write_csv(paths["stack_csv"], wl, angles, R, peaks, meta=meta)
    settings = spectrum.Settings(rays=rays, engine="forward", batches=8, seed=0,
                                 bin_nm=1.0, polarization="stokes")
    for theta in ANGLES_DEG:
        print(f"\n== 2. the dimpled shield at {theta} deg (forward engine, paper's source and detector)")
        result = spectrum.measure_and_write(theta, paths[f"spectrum_{theta}"], paths[f"plot_{theta}"],
                                            settings, meta=meta, quiet=True)
        if result.partial:           # Ctrl-C inside the measurement: it returned what it had; stop here
            return _cli_interrupt.exit_status()
    _small_sweep(paths)
    if not args.no_image:
        _image(paths, spp)
        _shield(paths, spp)
    print(f"\nall outputs in {out}/ ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


def _image(paths: dict, spp: int) -> None:
    from .. import files
    from ..render import render_scene

    print("\n== 4. microscope image of the dips, lit just off the normal (Sec. III A)")
    with files.output_lock(paths["exr"], "--out"):
        result = render_scene("microscope", spp=spp, progress=False)
        written = result.save(paths["exr"], spectral_exr=paths["spectral_exr"], png=paths["png"])
    for kind, path in written.items():
        print(f"  wrote {kind}: {path}")


def _shield(paths: dict, spp: int) -> None:
    """``scenes/shield.xml`` seen from above (the lamp 30 deg off the view), 320 x 240, with the
    shipped coarse BRDF table: green-blue dips' light between the black bands, the flat ground's
    yellow-green only near the lamp's mirror image."""
    from .. import files
    from ..render import render_scene

    print("\n== 5. the whole shield, macro-scale material from the dips' BRDF table (Fig. 1)")
    view = {"width": 320, "height": 240, "view_polar_deg": 0, "view_azimuth_deg": 0, "light_polar_deg": 30,
            "light_azimuth_deg": 90}
    with files.output_lock(paths["shield_exr"], "--out"):
        result = render_scene("shield", spp=spp, params=view, progress=False)
        written = result.save(paths["shield_exr"], png=paths["shield_png"], exposure_stops=2.0, tonemap="reinhard")
    for kind, path in written.items():
        print(f"  wrote {kind}: {path}")


def _small_sweep(paths: dict) -> None:
    """0-80 deg every 10 deg on the paper's 352-triangle cell, 2^12 rays per point, into
    ``sweep.zarr`` (a rerun finds every point there) and its map ``sweep_map.png``."""
    from .. import files
    from ..studies import sweep
    from ..studies.maps import angle_wavelength_map
    print("\n== 3. a small sweep over incidence (0-80 deg) and its angle-wavelength map")
    ds = sweep({"incidence_deg": [float(a) for a in range(0, 81, 10)]}, seed=0, store=paths["sweep"],
               progress=False, rays=4096, batches=4, preset="paper", bin_width_nm=10.0)
    fig = angle_wavelength_map(ds, title="sweep.zarr")
    with files.atomic_path(paths["sweep_map"], "--out") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    print(f"  wrote {paths['sweep']} and {paths['sweep_map']}")
