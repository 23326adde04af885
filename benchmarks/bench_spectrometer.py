"""Spectrometer: error against wall time, both engines and several mesh resolutions.

The reference is a converged forward run (2^21 rays, 20k triangles/cell, smooth normals).
Printed per configuration: wall time, max standard error over the 1 nm bins (380-780 nm,
15 deg incidence, the paper's setup), max |value - reference|, and the time the other engine
needs for the same error. Targets (issue 5): max stderr <= 2e-5 in <= 10 s, forward >= 10x
faster than reciprocal at equal error.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import calidea_mi as cm  # noqa: E402
from calidea_mi.geometry import DimpleLattice  # noqa: E402
from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, SpectralBins, Source, measure  # noqa: E402

QUICK = "--quick" in sys.argv


def forward_curve(sample, src, det, rays_list, ref):
    eng = ForwardEngine(sample, src, det)
    eng.run(rays=2 ** 12, batches=2)                     # compile outside the timing
    rows = []
    for rays in rays_list:
        t0 = time.perf_counter()
        res = eng.run(rays=rays, batches=8, seed=rays)
        dt = time.perf_counter() - t0
        rows.append((rays, dt, res.stderr.max(), np.abs(res.values - ref).max() if ref is not None else np.nan))
    return rows, eng.setup_s


def main():
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    stack = cm.Stack.paper()
    bins = SpectralBins.uniform(380, 780, 1)
    src = Source(incidence_deg=15.0)
    det = Detector(bins=bins)
    print(f"# spectrometer benchmark: paper setup, 15 deg, 1 nm bins, {os.cpu_count()} cores")
    fine = ForwardSample.from_lattice(DimpleLattice.paper(), stack, triangles_per_cell=20000, smooth_normals=True)
    t0 = time.perf_counter()
    ref_rays = 2 ** 19 if QUICK else 2 ** 21
    ref = ForwardEngine(fine, src, det).run(rays=ref_rays, batches=8, seed=12345)
    print(f"reference: forward, {ref_rays} rays, {time.perf_counter() - t0:.1f} s, max stderr {ref.stderr.max():.2e}")
    rays_list = [2 ** 14, 2 ** 16, 2 ** 18] + ([] if QUICK else [2 ** 20])
    print("\n## forward engine, mesh resolution (error vs the 20k smooth reference)")
    print(f"{'mesh':>22} {'rays':>9} {'wall s':>8} {'max stderr':>11} {'max |dR|':>10}")
    curves = {}
    for label, kw in (("paper 352 (facets)", dict(preset="paper")),
                      ("2000 (facets)", dict(triangles_per_cell=2000)),
                      ("20000 smooth", dict(triangles_per_cell=20000, smooth_normals=True))):
        smp = ForwardSample.from_lattice(DimpleLattice.paper(), stack, **kw)
        rows, setup = forward_curve(smp, src, det, rays_list, ref.values)
        curves[label] = rows
        for rays, dt, se, err in rows:
            print(f"{label:>22} {rays:>9} {dt:>8.2f} {se:>11.2e} {err:>10.2e}")
    print(f"(forward set-up: response tables {setup:.2f} s, once per engine)")
    print("\n## reciprocal engine (Mitsuba path tracer, 7x7-cell patch, 20k smooth), same bins")
    print(f"{'spp x batches':>22} {'wall s':>8} {'max stderr':>11} {'max |dR|':>10}")
    rec_rows = []
    for spp in ([2 ** 12, 2 ** 14] if QUICK else [2 ** 12, 2 ** 14, 2 ** 16]):
        t0 = time.perf_counter()
        res = measure(15.0, engine="reciprocal", rays=spp * 8, batches=8, triangles_per_cell=20000,
                      source=src, detector=det, components=False)
        dt = time.perf_counter() - t0
        rec_rows.append((spp, dt, res.stderr.max(), np.abs(res.values - ref.values).max()))
        print(f"{spp:>15} x 8 {dt:>8.2f} {res.stderr.max():>11.2e} {rec_rows[-1][3]:>10.2e}")
    # Equal-error comparison. The reciprocal engine is plain Monte Carlo: its error falls as
    # t^-1/2, so the time it needs for error e is t_best (e_best / e)^2, anchored at its best
    # measured point. The forward engine's times are measured.
    fwd = [(dt, se) for _, dt, se, _ in curves["20000 smooth"]]
    t_best, e_best = rec_rows[-1][1], rec_rows[-1][2]
    print("\n## equal error: forward (measured) vs reciprocal (t ~ e^-2 from its best point)")
    for dt, se in fwd:
        t_rec = t_best * (e_best / se) ** 2
        print(f"   max stderr {se:.2e}: forward {dt:7.2f} s, reciprocal {t_rec:10.3g} s, ratio {t_rec / dt:9.3g}x"
              f" (target >= 10x)")
    p = np.polyfit(np.log([se for _, se in fwd[1:]]), np.log([dt for dt, _ in fwd[1:]]), 1)
    print(f"## forward time to max stderr 2e-5 (fitted on the 20k mesh): {np.exp(np.polyval(p, np.log(2e-5))):.1f} s"
          f" (target <= 10 s); the paper's 352-triangle cell: see its rows")


if __name__ == "__main__":
    main()
