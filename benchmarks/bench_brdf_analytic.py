"""The cost of a BRDF table with ``method="analytic"`` (issue 14's target: 2.5-deg incidence
grid, 2-deg outgoing bins, 5-nm bins, max relative error <= 2 % wherever f is above 1 % of its
peak, <= 10 min on 2 cores), against the forward engine at one incidence in the same run.

The table: theta_i = 0, 2.5, ..., 87.5 (36) x phi_i = 0, 2.5, ..., 45 (19, C4v's domain) = 684
incidences of the paper's dips and stack with the transmitted light switched off (the closed
form has no light coming back out of a lossless substrate; an absorbing one, e.g. melanin, costs
the same), built by :func:`calidea_mi.multiscale.table.brdf_table` on 2 worker processes: the
whole table (about 9 minutes); ``--quick``: four whole rows of it (theta_i = 0, 30, 60, 87.5
with all 19 azimuths: a row's azimuths share four lobes, turned), the table's time
extrapolated from their mean (biased: rows differ in cost). Printed: wall time, the worst error
bar relative to f among the bins above 1 % of their incidence's peak, how many bins exceed 2 %,
and where. Then the error bars' honesty: at three incidences, 20 random bins above 1 % of the
peak against the midpoint rule on cells twice finer than the closed form's finest (the bins off
by more than 3 error bars).

The anchor: :func:`calidea_mi.multiscale.brdf` by the forward engine at 15 deg with 2^20 rays
(8 batches), its wall time and its max relative standard error on the same bins, and the rays
it would need for 2 % (error ~ 1 / sqrt(rays)).

    .venv/bin/python benchmarks/bench_brdf_analytic.py [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _timing import load_line, machine_line  # noqa: E402

FULL = "--quick" not in sys.argv
TARGET_ERROR = 0.02
TARGET_MINUTES = 10.0


def worst_errors(ds, share: float = 0.01):
    """(max relative error bar, bins above 2 %, bins counted, where the worst is) over the bins
    above ``share`` of their own incidence's peak."""
    f, e = ds.brdf.values, ds.brdf_stderr.values
    peak = np.nanmax(f, axis=(2, 3, 4), keepdims=True)
    strong = f > share * peak
    rel = np.where(strong, e / np.where(strong, f, 1.0), 0.0)
    at = np.unravel_index(np.argmax(rel), rel.shape)
    where = (float(ds.theta_i_deg[at[0]]), float(ds.phi_i_deg[at[1]]), float(ds.theta_o_deg[at[3]]),
             float(ds.phi_o_deg[at[4]]))
    return float(rel.max()), int((rel > TARGET_ERROR).sum()), int(strong.sum()), where


def error_bar_check(ds, theta_i_deg, phi_i_deg, n_bins=20, seed=0):
    """Are the error bars honest? ``n_bins`` random bins above 1 % of the peak of the table's
    incidence (theta_i, phi_i), not touching the retro-reflection, against the midpoint rule
    on cells twice finer than the closed form's finest (2 x MAX_PER_AXIS a side), averaged over
    the bin's cell as the file's value is: how many are off by more than 3 error bars (of
    both) and 0.1 %, and the largest distance / f."""
    from calidea_mi.multiscale import BrdfSetup, analytic
    setup = BrdfSetup()
    max_bounces = int(json.loads(ds.attrs["engine_options"])["max_bounces"])   # the table's paths
    it = int(np.argmin(np.abs(ds.theta_i_deg.values - theta_i_deg)))
    ip = int(np.argmin(np.abs(ds.phi_i_deg.values - phi_i_deg)))
    f, e = ds.brdf.values[it, ip], ds.brdf_stderr.values[it, ip]
    peak = np.nanmax(f)
    evaluate = analytic.lobe_evaluator(setup, theta_i_deg, phi_i_deg, max_bounces)
    te, pe = analytic.bin_edges_rad(setup.directions.theta_edges_deg, setup.directions.phi_edges_deg)
    n_p = setup.directions.n_phi
    retro = set(analytic.retro_touching(te, pe, np.radians([theta_i_deg, phi_i_deg])).tolist())
    strong = [k for k in np.nonzero(np.any(f > 0.01 * peak, axis=0).ravel())[0] if k not in retro]
    pick = np.random.default_rng(seed).choice(strong, min(n_bins, len(strong)), replace=False)
    cells = setup.directions.phi_cells()
    off, farthest = 0, 0.0
    for k in pick:
        a, b = divmod(int(k), n_p)
        start = b // cells[a] * cells[a]              # a bin holds its cell's mean: so does the reference
        cell = a * n_p + np.arange(start, start + cells[a])
        mid, corner = analytic._bin_rules(te, pe, cell, 2 * analytic.MAX_PER_AXIS, evaluate)
        ref, ref_err = mid.sum(axis=0).mean(axis=0), np.abs(mid - corner).sum(axis=0).mean(axis=0)
        sel = f[:, a, b] > 0.01 * peak
        dev = np.abs(f[:, a, b] - ref)[sel]
        off += bool(np.any((dev > 3 * (e[:, a, b][sel] + ref_err[sel])) & (dev > 1e-3 * f[:, a, b][sel])))
        farthest = max(farthest, float(np.max(dev / f[:, a, b][sel])))
    return off, len(pick), farthest


def main():
    from calidea_mi.multiscale import brdf
    from calidea_mi.multiscale.table import brdf_table
    print("# calidea_mi BRDF table by the closed form (method='analytic') vs the forward engine")
    print(machine_line())
    print(load_line("start"))
    thetas = np.arange(0.0, 90.0, 2.5) if FULL else np.array([0.0, 30.0, 60.0, 87.5])
    phis = np.arange(0.0, 45.1, 2.5)
    t0 = time.perf_counter()
    ds = brdf_table(thetas, phis, method="analytic", transmission=False, workers=2)
    wall = time.perf_counter() - t0
    worst, over, counted, where = worst_errors(ds)
    n = len(thetas) * len(phis)
    print(f"\n## table: {len(thetas)} x {len(phis)} = {n} incidences, {ds.sizes['theta_o_deg']} x "
          f"{ds.sizes['phi_o_deg']} outgoing bins, {ds.sizes['wavelength_nm']} wavelength bins, 2 workers")
    print(f"wall {wall:.1f} s ({wall / n:.2f} s per incidence); worst error bar / f where f > 1 % of its "
          f"incidence's peak: {worst:.2%} at (theta_i, phi_i, theta_o, phi_o) = {where}; "
          f"{over} of {counted} bin values above {TARGET_ERROR:.0%}")
    scale = 684 / n
    print(f"the full table (684 incidences): {wall * scale / 60:.1f} min" + ("" if FULL else " (extrapolated from the rows)"))
    from calidea_mi.multiscale.analytic import MAX_PER_AXIS
    print(f"\n## error bars against the midpoint rule on {2 * MAX_PER_AXIS} x {2 * MAX_PER_AXIS} cells (random "
          f"bins above 1 % of the peak, not the retro-reflection's)")
    for theta_i, phi_i in ((30.0, 0.0), (60.0, 2.5), (87.5, 5.0)):
        t0 = time.perf_counter()
        off, checked, farthest = error_bar_check(ds, theta_i, phi_i)
        print(f"theta_i {theta_i:4.1f}, phi_i {phi_i:3.1f}: {off} of {checked} bins off by more than 3 error bars "
              f"(and 0.1 %); largest distance / f {farthest:.2%} ({time.perf_counter() - t0:.0f} s)")
    t0 = time.perf_counter()
    mc = brdf(15.0, 0.0, rays=2 ** 20, batches=8, transmission=False)
    mc_wall = time.perf_counter() - t0
    mc_worst, mc_over, mc_counted, mc_where = worst_errors(mc)
    need = 2 ** 20 * (mc_worst / TARGET_ERROR) ** 2
    print(f"\n## anchor: forward engine, 15 deg, 2^20 rays: wall {mc_wall:.1f} s, worst stderr / f "
          f"{mc_worst:.1%} at {mc_where}; 2 % needs ~{need:.1e} rays, ~{mc_wall * need / 2 ** 20 / 60:.0f} min "
          f"for that one incidence (the closed form: {wall / n:.2f} s per incidence, table average)")
    minutes = wall * scale / 60
    met = minutes <= TARGET_MINUTES and worst <= TARGET_ERROR
    print(f"\n## Target: the table in <= {TARGET_MINUTES:g} min on 2 cores with max error <= {TARGET_ERROR:.0%}: "
          f"{minutes:.1f} min, max {worst:.2%} -> {'MET' if met else 'MISSED'}")
    print(load_line("end"))


if __name__ == "__main__":
    main()
