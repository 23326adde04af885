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

Each incidence runs on one Dr.Jit thread, as a table's worker does (one process per core): two
threads make one incidence only ~1.3x faster, so a wall time on both cores divided by 2 would
promise a table ~1.5x too fast (what this script printed before).

    .venv/bin/python benchmarks/bench_brdf_hybrid.py [--rays N]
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


#: the grazing rows begin here [deg]
GRAZING_DEG = 84.0


def errors(ds, share: float = 0.01, below_deg: float = 90.0):
    """(worst error bar / f, its 99th percentile, where the worst is) over the bins above
    ``share`` of the peak with theta_o below ``below_deg``."""
    f, e = ds.brdf.values[0, 0], ds.brdf_stderr.values[0, 0]
    strong = (f > share * np.nanmax(f)) & (ds.theta_o_deg.values < below_deg)[None, :, None]
    rel = np.where(strong, e / np.where(strong, f, 1.0), 0.0)
    at = np.unravel_index(np.argmax(rel), rel.shape)
    where = (float(ds.wavelength_nm[at[0]]), float(ds.theta_o_deg[at[1]]), float(ds.phi_o_deg[at[2]]))
    return float(rel.max()), float(np.quantile(rel[strong], 0.99)), where


def row(name, theta, measure, anchor_s=None):
    t0 = time.perf_counter()
    ds = measure()
    wall = time.perf_counter() - t0
    worst, p99, where = errors(ds)
    low, low_p99, _ = errors(ds, below_deg=GRAZING_DEG)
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


def main():
    import drjit as dr

    from calidea_mi.multiscale import brdf, hybrid
    dr.set_thread_count(1)                              # a table worker's (one process per core)
    print("# calidea_mi BRDF of the paper's lossless dips: method='hybrid' vs the forward engine alone")
    print(machine_line())
    print(load_line("start"))
    print(f"# {RAYS} rays, 8 batches, 2-deg outgoing bins, 5-nm bins, 380-780 nm, one Dr.Jit thread")
    shipped = hybrid.UNIFORM_SHARE
    for theta in (15.0, 45.0):
        anchor = row("monte_carlo", theta, lambda: brdf(theta, 0.0, rays=RAYS, batches=8, seed=1))
        hybrid.UNIFORM_SHARE = 1.0                       # every entry point alike: no importance sampling
        try:
            row("hybrid, uniform entry", theta,
                lambda: brdf(theta, 0.0, method="hybrid", rays=RAYS, batches=8, seed=1), anchor)
        finally:
            hybrid.UNIFORM_SHARE = shipped
        row("hybrid", theta, lambda: brdf(theta, 0.0, method="hybrid", rays=RAYS, batches=8, seed=1), anchor)
    print(load_line("end"))


if __name__ == "__main__":
    main()
