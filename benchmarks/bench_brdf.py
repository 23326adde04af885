"""The cost of a BRDF table (issue 14): 2.5-deg incidence grid, 2-deg outgoing bins, 5-nm bins,
max relative standard error <= 2 % wherever f is above 1 % of its peak; target <= 10 min on
2 cores.

Measured at one incidence (15 deg, phi 0; the paper's stack on the 20000-triangle cell with
smooth normals), at two ray counts: wall time, the worst relative stderr over the
(wavelength, direction) entries with f > 1 % of the peak, the same over band-integrated
direction bins, and the exponent of its decrease with rays; from those, the rays and the time
one incidence needs for 2 %, extrapolated to the table: theta_i in 0..87.5 by 2.5 (36 values)
with phi_i = 0, and with phi_i in 0..45 by 2.5 (19 values, the C4v domain). The anchor, timed
in the same run: the forward engine's ordinary specular-aperture measurement with the same rays
(what a binned run costs over it). ``--quick`` uses fewer rays.
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

QUICK = "--quick" in sys.argv
TARGET = 0.02
TABLE_THETAS = 36           # 0, 2.5, ..., 87.5
TABLE_PHIS = 19             # 0, 2.5, ..., 45


def relative_errors(ds) -> dict:
    """stderr / f over the entries with f > 1 % of the peak, per (wavelength, direction) entry
    and per band-integrated direction bin: quantiles, and the share already within the target.
    (A maximum of 1 is a bin lit in one batch only: it says nothing about the rays needed.)"""
    f, e = ds.brdf.values[0, 0], ds.brdf_stderr.values[0, 0]
    m = f > 0.01 * f.max()
    r = e[m] / f[m]
    fb, eb = f.sum(axis=0), e.sum(axis=0)        # geometric noise: the same paths at every wavelength
    mb = fb > 0.01 * fb.max()
    rb = eb[mb] / fb[mb]
    return {"max": float(r.max()), "p50": float(np.median(r)), "p90": float(np.percentile(r, 90)),
            "ok": float(np.mean(r <= TARGET)), "band_p50": float(np.median(rb)),
            "band_p90": float(np.percentile(rb, 90)), "band_ok": float(np.mean(rb <= TARGET)),
            "entries": int(m.sum()), "bins": int(mb.sum())}


def rays_for(target, n1, r1, n2, r2):
    """Rays for relative error ``target`` from two measurements, error ~ rays^-alpha (alpha
    from them, at least the Monte Carlo 0.5 when they do not resolve it: a maximum that sits
    at 1 is a bin lit in one batch only)."""
    alpha = math.log(r1 / r2) / math.log(n2 / n1) if r1 > r2 > 0 else 0.0
    alpha = max(alpha, 0.5)
    return n2 * (r2 / target) ** (1.0 / alpha), alpha


def main():
    from calidea_mi.multiscale import BrdfSetup, brdf
    from calidea_mi.spectrometer import measure
    setup = BrdfSetup(theta_step_deg=2.0, phi_step_deg=2.0, bin_width_nm=5.0)
    rays_list = (2 ** 14, 2 ** 16) if QUICK else (2 ** 16, 2 ** 18)
    print(f"# BRDF benchmark: 15 deg, 2-deg outgoing bins ({len(setup.directions)}), 5-nm bins, "
          f"{setup.triangles_per_cell} triangles/cell, {os.cpu_count()} cores")
    brdf(15.0, 0.0, rays=2 ** 12, batches=2, setup=setup, components=False)           # compile
    rows = []
    for rays in rays_list:
        t0 = time.perf_counter()
        ds = brdf(15.0, 0.0, rays=rays, batches=8, seed=rays, setup=setup, components=False)
        dt = time.perf_counter() - t0
        t1 = time.perf_counter()
        measure(15.0, rays=rays, batches=8, seed=rays, bin_width_nm=5.0)
        anchor = time.perf_counter() - t1
        rel = relative_errors(ds)
        rows.append((rays, dt, rel))
        print(f"rays {rays:>8d}: {dt:7.1f} s (aperture anchor {anchor:6.1f} s, ratio {dt / anchor:4.2f}); "
              f"albedo {float(ds.albedo.mean()):.4f}")
        print(f"   rel. stderr where f > 1% of peak: {rel['entries']} entries: median {rel['p50']:.3f}, p90 "
              f"{rel['p90']:.3f}, max {rel['max']:.3f}, {rel['ok']:.1%} within {TARGET:.0%}; {rel['bins']} "
              f"band-integrated bins: median {rel['band_p50']:.3f}, p90 {rel['band_p90']:.3f}, "
              f"{rel['band_ok']:.1%} within {TARGET:.0%}")
    (n1, t1_, e1), (n2, t2, e2) = rows
    per_ray = max((t2 - t1_) / (n2 - n1), 1e-12)
    overhead = max(t2 - per_ray * n2, 0.0)
    print(f"cost: {overhead:.1f} s setup + {per_ray * 1e6:.1f} us/ray per incidence")
    for key, what in (("p50", "half the entries"), ("p90", "90 % of the entries"),
                      ("band_p90", "90 % of the band-integrated bins")):
        need, alpha = rays_for(TARGET, n1, e1[key], n2, e2[key])
        t_need = overhead + per_ray * need
        print(f"{TARGET:.0%} for {what}: error ~ rays^-{alpha:.2f} -> {need:.3g} rays, {t_need:.3g} s per "
              f"incidence; table of {TABLE_THETAS} incidences (phi_i = 0): {TABLE_THETAS * t_need / 60:.3g} min, "
              f"of {TABLE_THETAS * TABLE_PHIS} (phi_i 0..45): {TABLE_THETAS * TABLE_PHIS * t_need / 3600:.3g} h "
              f"(target 10 min)")

if __name__ == "__main__":
    main()
