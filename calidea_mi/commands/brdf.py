"""``calidea brdf``: sweep the incidence and follow the main peak and the double-reflection
sideband (the paper's reverse iridescence, Eq. 4-5)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HELP = "sweep incidence (0-70 deg): main peak moves blue, double-reflection sideband red (Eq. 2, 5)"


def add_arguments(p) -> None:
    p.add_argument("--incidence", type=float, nargs=3, default=[0.0, 70.0, 10.0], metavar=("START", "STOP", "STEP"))
    p.add_argument("--rays", default="2e5", help="source rays per angle")
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--triangles", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="brdf.csv", help="CSV of peak positions (a PNG plot beside it)")


def sweep(angles, rays, batches, triangles, seed, progress=None):
    from ..bragg import (bragg_wavelength_nm, double_reflection_angle_deg, double_reflection_wavelength_nm,
                         period_and_mean_index)
    from ..optics import Stack
    from ..spectrometer.measure import measure

    stack = Stack.paper()
    a, n = period_and_mean_index(stack)
    rows = []
    for th in angles:
        res = measure(float(th), rays=rays, batches=batches, triangles_per_cell=triangles, seed=seed, bin_width_nm=2.0)
        two = res.components.get("two_bounce")
        side = res.peak_nm("two_bounce") if two is not None and two.max() > 0 else float("nan")
        rows.append((th, res.peak_nm("flat"), res.peak_nm(), side, float(bragg_wavelength_nm(a, n, th)),
                     float(bragg_wavelength_nm(a, n, double_reflection_angle_deg(th))),
                     float(double_reflection_wavelength_nm(a, n, th)), float(two.sum() / max(res.values.sum(), 1e-30))))
        if progress:
            progress(rows[-1])
    names = ("incidence_deg", "flat_peak_nm", "main_peak_nm", "sideband_peak_nm", "eq2_nm",
             "eq2_at_gamma_nm", "eq5_nm", "sideband_fraction")
    return {k: np.array(v) for k, v in zip(names, zip(*rows))}


def run(args) -> int:
    from .. import plots
    from .spectrum import _count

    start, stop, step = args.incidence
    if step <= 0 or stop < start or start < 0 or stop >= 90:
        raise ValueError(f"--incidence needs 0 <= START <= STOP < 90 and STEP > 0, got {args.incidence}")
    angles = np.arange(start, stop + 0.5 * step, step)

    def show(row):
        print(f"theta {row[0]:5.1f} deg: main {row[2]:6.1f} nm (Eq. 2: {row[4]:6.1f}), "
              f"sideband {row[3]:6.1f} nm (Eq. 5: {row[6]:6.1f}), sideband share {row[7]:.3f}", file=sys.stderr)

    table = sweep(angles, _count(args.rays), args.batches, args.triangles, args.seed, progress=show)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(out, np.column_stack(list(table.values())), delimiter=",", header=",".join(table), comments="",
               fmt="%.6g")
    plots.plot_iridescence(table, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}", file=sys.stderr)
    return 0
