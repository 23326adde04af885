"""``calidea iridescence``: sweep the specular incidence and follow the main peak and the
double-reflection sideband (the paper's reverse iridescence, Eq. 2 and Eq. 4-5).

Not a BRDF: every angle is a specular measurement (source and detector mirrored), and the table
holds peak wavelengths against incidence.
"""
from __future__ import annotations

import sys

import numpy as np

from . import _common
from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL

HELP = "sweep the specular incidence: main peak moves blue, double-reflection sideband red (Eq. 2, 5)"

COLUMNS = ("incidence_deg", "flat_peak_nm", "main_peak_nm", "sideband_peak_nm", "eq2_nm",
           "eq2_at_gamma_nm", "eq5_nm", "sideband_fraction")


def add_arguments(p) -> None:
    """The flags of ``calidea iridescence`` (``calidea iridescence -h`` lists them)."""
    _common.add_incidence(p, default=[], range_default=[0.0, 70.0, 10.0])
    p.add_argument("--rays", metavar="N", help="source rays per angle (default 2e5)")
    p.add_argument("--batches", default="4", metavar="N", help="independent batches per angle (default 4)")
    p.add_argument("--triangles", default=str(MEASURE_TRIANGLES_PER_CELL), metavar="N",
                   help=f"triangles per cell (default {MEASURE_TRIANGLES_PER_CELL})")
    p.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    p.add_argument("--out", default="iridescence.csv", metavar="FILE.csv",
                   help="CSV of peak positions, .csv (a PNG plot beside it; default iridescence.csv)")


def peak_row(result, angle_deg: float, stack) -> tuple:
    """One row of the table (:data:`COLUMNS`) from a measured spectrum; the sideband peak is
    NaN unless the two-bounce component is significantly above zero."""
    from ..bragg import (bragg_wavelength_nm, double_reflection_angle_deg,
                         double_reflection_wavelength_nm, period_and_mean_index)

    a, n = period_and_mean_index(stack)
    two = result.components.get("two_bounce")
    side = _common.component_peak_nm(result, "two_bounce")
    share = float(two.sum() / max(result.values.sum(), 1e-30)) if two is not None else float("nan")
    return (float(angle_deg), result.peak_nm("flat"), result.peak_nm(),
            float("nan") if side is None else side, float(bragg_wavelength_nm(a, n, angle_deg)),
            float(bragg_wavelength_nm(a, n, double_reflection_angle_deg(angle_deg))),
            float(double_reflection_wavelength_nm(a, n, angle_deg)), share)


#: the detector's bins [nm] of the table's spectra (the CSV records it)
BIN_WIDTH_NM = 2.0


def iridescence_table(angles_deg, rays: int, batches: int, triangles: int, seed: int,
                      progress=None) -> dict:
    """Peak positions against incidence (:data:`COLUMNS` -> arrays) for the paper's shield,
    measured with the forward engine in 2-nm bins; ``progress(row)`` after each angle."""
    from ..optics import Stack
    from ..spectrometer.measure import measure

    stack = Stack.paper()
    rows = []
    for th in angles_deg:
        res = measure(float(th), rays=rays, batches=batches, triangles_per_cell=triangles, seed=seed,
                      bin_width_nm=BIN_WIDTH_NM)
        rows.append(peak_row(res, th, stack))
        if progress:
            progress(rows[-1])
    return {k: np.array(v) for k, v in zip(COLUMNS, zip(*rows))}


def _show(row) -> None:
    side = "not significant" if np.isnan(row[3]) else f"{row[3]:6.1f} nm"
    print(f"theta {row[0]:5.1f} deg: main {row[2]:6.1f} nm (Eq. 2: {row[4]:6.1f}), "
          f"sideband {side} (Eq. 5: {row[6]:6.1f}), sideband share {row[7]:.3f}", file=sys.stderr)


def run(args) -> int:
    """Run ``calidea iridescence`` on the parsed ``args``; returns the exit status."""
    from .. import files, plots

    angles = _common.incidence_angles(args)
    batches = _common.count("--batches", args.batches, 2)
    rays = _common.rays(args.rays, batches=batches, default="2e5")
    args.rays = args.rays or str(rays)
    triangles = _common.triangles(args.triangles)
    seed = _common.seed(args.seed)
    csv, png = _common.csv_with_plot("--out", args.out)
    files.check_outputs({"--out": csv, "the plot of --out": png})
    with files.output_lock(csv, "--out"):
        table = iridescence_table(angles, rays, batches, triangles, seed, progress=_show)
        meta = {**_common.settings_meta(args), "seed": seed, "bin_width_nm": BIN_WIDTH_NM}
        files.write_table_csv(csv, table, meta=meta, name="--out")
        plots.plot_iridescence(table, png)
    print(f"wrote {csv} and {png}", file=sys.stderr)
    return 0
