"""The paper's lossless dips at the issue's resolution (2-deg outgoing bins, 5-nm bins; target:
max relative error <= 2 % wherever f is above 1 % of its peak): ``method="hybrid"`` (the closed
form's air light plus the forward engine's substrate light, entry points drawn where a pilot
found that light) against the forward engine alone, at one incidence, in the same run.

Rows, each with 2^20 rays in 8 batches (``--rays N`` to change), at theta_i = 15 and 45 deg:
- ``monte_carlo``: the forward engine alone (the anchor);
- ``hybrid, uniform entry``: the hybrid with its entry density switched off (every entry point
  alike: what the closed form alone buys);
- ``hybrid``: as shipped (what the entry density adds).
Printed per row: wall time, the worst error bar / f over the bins above 1 % of the peak (and
the 99th percentile), the same below theta_o = 84 deg (the grazing rows, where f is all
substrate light and a bin's projected solid angle is the polar row's), the rays the worst bin
needs for 2 % (error ~ 1 / sqrt(rays)), the time that takes, and the 684-incidence table's
time on 2 cores at that rate (the target is 10 min).

Which bins lie above 1 % of the peak is decided by an independent run (the hybrid with another
seed), not by the row's own estimate: a noisy bin selected by its own upward fluctuation is
also one whose error bar / f is small for it, and a bin pushed above the line by one heavy path
is counted only when it is there. (At 15 deg the grazing rows' true f is below 1 % of the peak:
row means 0.4-0.7 %, every bin of 2^22 rays at most 0.99 %; selected by their own estimates,
their fluctuations at 2^20 rays had decided the worst error bar, 45 %.)

Each incidence runs on one Dr.Jit thread, as a table's worker does (one process per core): two
threads make one incidence only ~1.3x faster, so a wall time on both cores divided by 2 would
promise a table ~1.5x too fast (what this script printed before).

    .venv/bin/python benchmarks/bench_brdf_hybrid.py [--rays N]
    .venv/bin/python benchmarks/bench_brdf_hybrid.py --incidences 0,15,30,45,60,75,85 [--rays N]

``--incidences``: the hybrid alone at each theta_i (phi_i = 0), twice (seeds 1 and 2), each
run's error bars over the bins the other run puts above 1 % of its peak; per incidence the time
to 2 % (the larger of the two), and the table's 36 theta_i rows x 19 azimuths on 2 cores with
each measured theta_i standing for the rows nearest it (the azimuth's effect is not measured).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _timing import load_line, machine_line  # noqa: E402

TARGET_ERROR = 0.02
TARGET_MINUTES = 10.0
TABLE_INCIDENCES = 684
RAYS = int(sys.argv[sys.argv.index("--rays") + 1]) if "--rays" in sys.argv else 2 ** 20
INCIDENCES = ([float(t) for t in sys.argv[sys.argv.index("--incidences") + 1].split(",")]
              if "--incidences" in sys.argv else None)
#: the table's incidence rows [deg] (2.5-deg steps) and azimuths per row (0..45 in 2.5-deg steps)
TABLE_THETAS = np.arange(0.0, 90.0, 2.5)
TABLE_AZIMUTHS = 19


#: the grazing rows begin here [deg]
GRAZING_DEG = 84.0


def strong_bins(reference, share: float = 0.01) -> np.ndarray:
    """(n_wl, n_t, n_p) the bins of an independent ``reference`` run above ``share`` of its peak."""
    f = reference.brdf.values[0, 0]
    return f > share * np.nanmax(f)


def errors(ds, strong, below_deg: float = 90.0):
    """(worst error bar / f, its 99th percentile, where the worst is) over the ``strong`` bins
    with theta_o below ``below_deg`` (where ``ds`` saw nothing, f = 0 +- 0: 100 %, its value unknown
    to its own size)."""
    f, e = ds.brdf.values[0, 0], ds.brdf_stderr.values[0, 0]
    strong = strong & (ds.theta_o_deg.values < below_deg)[None, :, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(strong, np.where(f > 0, e / np.where(f > 0, f, 1.0), 1.0), 0.0)
    at = np.unravel_index(np.argmax(rel), rel.shape)
    where = (float(ds.wavelength_nm[at[0]]), float(ds.theta_o_deg[at[1]]), float(ds.phi_o_deg[at[2]]))
    return float(rel.max()), float(np.quantile(rel[strong], 0.99)), where


def row(name, theta, measure, strong, anchor_s=None):
    t0 = time.perf_counter()
    ds = measure()
    wall = time.perf_counter() - t0
    worst, p99, where = errors(ds, strong)
    low, low_p99, _ = errors(ds, strong, below_deg=GRAZING_DEG)
    need = RAYS * (worst / TARGET_ERROR) ** 2
    at_target = wall * need / RAYS
    table_min = at_target * TABLE_INCIDENCES / 2 / 60
    low_table_min = wall * (low / TARGET_ERROR) ** 2 * TABLE_INCIDENCES / 2 / 60
    ratio = "" if anchor_s is None else f"; {anchor_s / at_target:.1f}x faster to 2 % than the engine alone"
    print(f"{name:<22} theta_i {theta:4.1f}: wall {wall:6.1f} s, worst {worst:6.1%} (99th pct {p99:5.1%}) at "
          f"(nm, theta_o, phi_o) = {where}; 2 % needs ~{need:.1e} rays, {at_target / 60:.0f} min per incidence, "
          f"the table {table_min / 60:.0f} h on 2 cores ({table_min / TARGET_MINUTES:.0f}x the target){ratio}")
    print(f"{'':<22} below theta_o {GRAZING_DEG:g}: worst {low:6.1%} (99th pct {low_p99:5.1%}); the table "
          f"{low_table_min:.0f} min on 2 cores ({low_table_min / TARGET_MINUTES:.1f}x the target)")
    return at_target


def table_estimate(thetas):
    """Print the hybrid's cost to 2 % at each of ``thetas`` (two seeds, cross-selected bins) and
    the whole table's on 2 cores (each theta standing for the table rows nearest it)."""
    from calidea_mi.multiscale import brdf
    minutes = {}
    for theta in thetas:
        runs, walls = [], []
        for seed in (1, 2):
            t0 = time.perf_counter()
            runs.append(brdf(theta, 0.0, method="hybrid", rays=RAYS, batches=8, seed=seed))
            walls.append(time.perf_counter() - t0)
        parts = [errors(runs[k], strong_bins(runs[1 - k])) for k in (0, 1)]
        low = [errors(runs[k], strong_bins(runs[1 - k]), below_deg=GRAZING_DEG)[0] for k in (0, 1)]
        worst = max(p[0] for p in parts)
        minutes[theta] = np.mean(walls) * (worst / TARGET_ERROR) ** 2 / 60
        print(f"hybrid theta_i {theta:4.1f}: wall {np.mean(walls):5.1f} s; worst {parts[0][0]:6.1%} / "
              f"{parts[1][0]:6.1%} "
              f"(99th pct {parts[0][1]:4.1%} / {parts[1][1]:4.1%}; below theta_o {GRAZING_DEG:g}: {low[0]:5.1%} / "
              f"{low[1]:5.1%}), worst at (nm, theta_o, phi_o) = {parts[0][2]} / {parts[1][2]}; "
              f"to 2 %: {minutes[theta]:.0f} min", flush=True)
    measured = np.array(sorted(minutes))
    nearest = measured[np.argmin(np.abs(TABLE_THETAS[:, None] - measured[None, :]), axis=1)]
    total_min = sum(minutes[t] for t in nearest) * TABLE_AZIMUTHS / 2
    print(f"table ({len(TABLE_THETAS)} x {TABLE_AZIMUTHS} incidences) on 2 cores: {total_min / 60:.0f} h "
          f"({total_min / TARGET_MINUTES:.0f}x the {TARGET_MINUTES:g}-min target)")


def main():
    import drjit as dr

    from calidea_mi.multiscale import brdf, hybrid
    dr.set_thread_count(1)                              # a table worker's (one process per core)
    print("# calidea_mi BRDF of the paper's lossless dips: method='hybrid' vs the forward engine alone")
    print(machine_line())
    print(load_line("start"))
    print(f"# {RAYS} rays, 8 batches, 2-deg outgoing bins, 5-nm bins, 380-780 nm, one Dr.Jit thread")
    if INCIDENCES:
        table_estimate(INCIDENCES)
        print(load_line("end"))
        return
    shipped = hybrid.UNIFORM_SHARE
    for theta in (15.0, 45.0):
        reference = brdf(theta, 0.0, method="hybrid", rays=RAYS, batches=8, seed=2)
        strong = strong_bins(reference)
        grazing = int(strong[:, reference.theta_o_deg.values >= GRAZING_DEG].sum())
        print(f"# theta_i {theta:g}: {int(strong.sum())} (wavelength, direction) bins above 1 % of the peak in an "
              f"independent run (seed 2), {grazing} of them beyond theta_o {GRAZING_DEG:g}")
        anchor = row("monte_carlo", theta, lambda: brdf(theta, 0.0, rays=RAYS, batches=8, seed=1), strong)
        hybrid.UNIFORM_SHARE = 1.0                       # every entry point alike: no importance sampling
        try:
            row("hybrid, uniform entry", theta,
                lambda: brdf(theta, 0.0, method="hybrid", rays=RAYS, batches=8, seed=1), strong, anchor)
        finally:
            hybrid.UNIFORM_SHARE = shipped
        row("hybrid", theta, lambda: brdf(theta, 0.0, method="hybrid", rays=RAYS, batches=8, seed=1), strong,
            anchor)
    print(load_line("end"))


if __name__ == "__main__":
    main()
