"""The cost of a BRDF table (issue 14): 2.5-deg incidence grid, 2-deg outgoing bins, 5-nm bins,
max relative standard error <= 2 % wherever f is above 1 % of its peak; target <= 10 min on
2 cores. Measured at one incidence (15 deg, phi 0; the paper's stack on the 20000-triangle cell
with smooth normals, ``illumination="cell"``), extrapolated to the table: theta_i in 0..87.5 by
2.5 (36 values) with phi_i = 0, and with phi_i in 0..45 by 2.5 (19 values, the C4v domain).

What it prints, each in CPU seconds of the process (all its threads; the target is then
2 x 600 = 1200 CPU s, both cores busy), levers as ratios against the default timed alternately
in the same run (the machine is shared: wall times drift with the others' load):

1. The cost of one incidence: set-up (mesh, response table, flat part's control) + per ray.
2. The levers, each measured: (a) what controls the error (the noise is geometric: a bin's
   relative error is about the same at all its wavelengths, so the rays a direction bin gets
   set it, and ``wavelengths_per_bin=1`` halves the optics' nodes); (b) the error's exponent
   in the ray count for the scrambled-Sobol entry points over the cell (the forward engine
   draws ``illumination="cell"`` rays so already; the source's ``stratify`` is for a finite
   beam only), measured on 10-deg bins where every bin gets many rays; (c) the mirror of the
   incidence plane (phi_i = 0 or 45: f(phi_o) = f(-phi_o), C4v), averaging each bin with its
   mirror; Helmholtz reciprocity would at most halve again, where the incidence grid falls on
   the outgoing bins' centres; (d) the flat part's rays (their mirror lobe is exact): traced
   1 in 16 by default; 1 in 256 measured.
3. The rays each bin above 1 % of the peak needs for 2 % (from the measured error constant
   ``c = r^2 N f psa``), the table's extrapolated cost with and without the levers, and the floor.

``--quick`` uses fewer rays.
"""
from __future__ import annotations

import os
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

QUICK = "--quick" in sys.argv
TARGET = 0.02
TABLE_THETAS = 36           # 0, 2.5, ..., 87.5
TABLE_PHIS = 19             # 0, 2.5, ..., 45
MINUTES_TARGET = 10.0
#: the target as CPU time: 10 min on 2 cores, both busy
CPU_S_TARGET = 2 * 60 * MINUTES_TARGET


def timed(fn):
    """(CPU seconds of this process, all its threads, and the result of ``fn()``): CPU time,
    not wall time, since the machine is shared and its load drifts."""
    t0 = time.process_time()
    out = fn()
    return time.process_time() - t0, out


def best(fn, repeats: int = 2, keep: bool = False):
    """The best wall time of ``repeats`` calls (and the last result with ``keep``)."""
    times, out = [], None
    for _ in range(repeats):
        t, out = timed(fn)
        times.append(t)
    return (min(times), out) if keep else min(times)


def time_ratio(lever, base, repeats: int = 2) -> float:
    """Best time of ``lever`` over best time of ``base``, run alternately (load drifts)."""
    t_lever, t_base = [], []
    for _ in range(repeats):
        t_base.append(timed(base)[0])
        t_lever.append(timed(lever)[0])
    return min(t_lever) / min(t_base)


def bin_relative_errors(ds, share: float = 0.01):
    """(per-bin relative error: the median over wavelengths of stderr / f, band-mean f, mask of
    the bins whose band-mean f is above ``share`` of its peak, the bins' projected solid angle)."""
    f, e = ds.brdf.values[0, 0].astype(np.float64), ds.brdf_stderr.values[0, 0].astype(np.float64)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # bins that no ray reached
        r = np.nanmedian(np.where(f > 0, e / f, np.nan), axis=0)
    band = f.mean(axis=0)
    s2 = np.sin(np.radians(ds.theta_o_edge_deg.values)) ** 2
    psa = np.outer(0.5 * np.diff(s2), np.diff(np.radians(ds.phi_o_edge_deg.values)))
    return r, band, band > share * band.max(), psa


def exponent(runs) -> tuple:
    """Least-squares slope of log(median relative error) against log(rays), over the bins above
    1 % of the peak at the largest ray count (the same bins at every count), and its spread
    (the per-bin slopes' quartiles between the first and last counts)."""
    r_last, _, mask, _ = bin_relative_errors(runs[-1][1])
    rs = [bin_relative_errors(ds)[0][mask] for _, ds in runs]
    ok = np.all([np.isfinite(r) & (r > 0) for r in rs], axis=0)
    n = np.log([rays for rays, _ in runs])
    med = np.log([np.median(r[ok]) for r in rs])
    alpha = -np.polyfit(n, med, 1)[0]
    per_bin = np.log(rs[0][ok] / rs[-1][ok]) / (n[-1] - n[0])
    return alpha, np.percentile(per_bin, [25, 75]), int(ok.sum()), [float(np.exp(m)) for m in med]


def error_constant(ds, skip_rings: int = 0) -> tuple:
    """The Monte Carlo constant ``c = r^2 N f psa`` of the well-sampled bins (r < 0.2) and the
    smallest ``f psa`` among the bins above 1 % of the peak: the rays the worst bin needs for
    the target are ``c / (target^2 min(f psa))`` (at exponent 1/2)."""
    r, band, mask, psa = bin_relative_errors(ds)
    mask = mask.copy()
    n = ds.attrs["rays_per_incidence"]
    good = mask & np.isfinite(r) & (r < 0.2)
    c = np.median(r[good] ** 2 * n * band[good] * psa[good])
    fpsa = band * psa
    if skip_rings:
        mask[:skip_rings] = mask[-skip_rings:] = False
    return float(c), float(fpsa[mask].min()), float(np.median(fpsa[mask])), int(mask.sum()), int(good.sum())


def mirror_gain(ds) -> float:
    """Median ratio of a bin's relative error to that of the mean of it and its mirror image
    phi_o -> -phi_o (the incidence plane phi_i = 0 is a mirror of the lattice)."""
    f, e = ds.brdf.values[0, 0], ds.brdf_stderr.values[0, 0]
    mirror = ds.sizes["phi_o_deg"] - 1 - np.arange(ds.sizes["phi_o_deg"])
    fs, es = 0.5 * (f + f[:, :, mirror]), 0.5 * np.hypot(e, e[:, :, mirror])
    band = f.mean(axis=0)
    mask = (band > 0.01 * band.max())[None] & (f > 0) & (fs > 0)
    return float(np.median((e[mask] / f[mask]) / (es[mask] / fs[mask])))


def main():
    from calidea_mi.multiscale import BrdfSetup, brdf
    full = BrdfSetup(theta_step_deg=2.0, phi_step_deg=2.0, bin_width_nm=5.0)
    coarse = BrdfSetup(theta_step_deg=10.0, phi_step_deg=10.0, bin_width_nm=20.0)
    n1, n2 = (2 ** 14, 2 ** 16) if QUICK else (2 ** 15, 2 ** 19)
    print(f"# BRDF benchmark: 15 deg, 2-deg outgoing bins ({len(full.directions)}), 5-nm bins, "
          f"{full.triangles_per_cell} triangles/cell, {os.cpu_count()} cores")
    run = lambda setup, rays, **kw: brdf(15.0, 0.0, rays=rays, batches=8, seed=rays, setup=setup,  # noqa: E731
                                         components=False, **kw)
    run(full, 2 ** 12)                                                      # compile
    t_b8 = best(lambda: run(full, 2 ** 10))
    t_b4 = best(lambda: brdf(15.0, 0.0, rays=2 ** 10, batches=4, seed=1, setup=full, components=False))
    per_batch = max((t_b8 - t_b4) / 4, 0.0)
    t1, ds1 = best(lambda: run(full, n1), keep=True)
    t2, ds2 = best(lambda: run(full, n2), keep=True)
    per_ray = max((t2 - t1) / (n2 - n1), 1e-12)
    overhead = max(t2 - per_ray * n2, 0.0)
    print(f"1. one incidence (CPU s): {t_b8:.1f} s at 2^10 rays in 8 batches, {t_b4:.1f} s in 4: {per_batch:.2f} s per batch "
          f"whatever its rays (dense per-batch sums over {len(full.directions) + 1} direction bins x "
          f"{2 * len(full.spectral_bins())} wavelength nodes); {t1:.1f} s at {n1}, {t2:.1f} s at {n2} rays -> "
          f"{overhead:.1f} s set-up + {per_ray * 1e6:.1f} us/ray ({1 / per_ray:.3g} rays per CPU s); albedo "
          f"{float(ds2.albedo.mean()):.4f}, of it delta {float(ds2.delta_weight.mean()):.4f} (flat share "
          f"{float(ds2.flat_share):.3f})")
    _levers(run, full, coarse, (n1, n2), (t1, ds1, ds2), (per_ray, overhead))


def _levers(run, full, coarse, counts_full, measured, cost):
    """Part 2 and 3 of the printout (see the module doc)."""
    (n1, n2), (t1, ds1, ds2) = counts_full, measured
    r, band, mask, _ = bin_relative_errors(ds2)
    f, e = ds2.brdf.values[0, 0], ds2.brdf_stderr.values[0, 0]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanpercentile(np.where(f > 0, e / f, np.nan)[:, mask], [10, 90], axis=0)
    ratio = float(np.nanmedian(spread[1] / spread[0]))
    t_one = time_ratio(lambda: run(full, n1, wavelengths_per_bin=1), lambda: run(full, n1))
    print(f"2a. error: a bin's relative error over its 80 wavelengths varies by p90/p10 = {ratio:.2f} (median over "
          f"bins): geometric; wavelengths_per_bin=1 costs {t_one:.2f}x the default 2 at {n1} rays")
    counts = (2 ** 12, 2 ** 14, 2 ** 16) if QUICK else (2 ** 14, 2 ** 16, 2 ** 18)
    runs = [(n, run(coarse, n)) for n in counts]
    alpha, quart, nb, meds = exponent(runs)
    print(f"2b. exponent on {nb} 10-deg bins (20-nm): median rel. error {', '.join(f'{m:.4f}' for m in meds)} at "
          f"{', '.join(str(n) for n in counts)} rays -> error ~ rays^-{alpha:.2f} (per-bin quartiles "
          f"{quart[0]:.2f}..{quart[1]:.2f}; plain Monte Carlo: 0.5)")
    gain = mirror_gain(ds2)
    print(f"2c. mirror phi_o -> -phi_o at phi_i = 0: relative error / {gain:.2f} (rays / {gain ** (1 / alpha):.2f} at "
          f"exponent {alpha:.2f}); only phi_i = 0 and 45 have it (2 of {TABLE_PHIS} azimuths; theta_i = 0: 8 ops); "
          f"reciprocity: at most / 2 more, where an incidence falls on an outgoing bin centre")
    t_thin = time_ratio(lambda: run(full, n1, flat_thinning=256), lambda: run(full, n1))
    ds_thin = run(full, n1, flat_thinning=256)
    r_thin = bin_relative_errors(ds_thin)[0]
    r_one = bin_relative_errors(ds1)[0]
    both = mask & np.isfinite(r_thin) & np.isfinite(r_one)
    print(f"2d. flat part traced 1 in 256 (default 16): {t_thin:.2f}x the time, median rel. error "
          f"{np.median(r_thin[both]) / np.median(r_one[both]):.2f}x at {n1} rays (share {float(ds2.flat_share):.2f})")
    _extrapolate(ds2, alpha, gain, t_one * t_thin, *cost)


def _extrapolate(ds, alpha, mirror, node_factor, per_ray, overhead):
    """Part 3: the rays the worst bin needs, and the table's cost with and without the levers."""
    c, fpsa_min, fpsa_med, bins, good = error_constant(ds)
    need_worst = c / (TARGET ** 2 * fpsa_min)
    need_median = c / (TARGET ** 2 * fpsa_med)
    print(f"3. {bins} of {ds.sizes['theta_o_deg'] * ds.sizes['phi_o_deg']} direction bins above 1 % of the peak "
          f"(peak f {float(ds.brdf.values.mean(axis=2).max()):.3g} /sr); error constant c = r^2 N f psa = {c:.3g} "
          f"(from {good} well-sampled bins): 2 % needs {need_median:.3g} rays for the median bin, {need_worst:.3g} "
          f"for the worst (f psa {fpsa_min:.3g} sr/sr)")
    polar = error_constant(ds, skip_rings=1)[1]
    print(f"   without the polar and grazing rings (theta_o < 2 or > 88 deg: the grid's smallest projected solid "
          f"angles), the worst bin needs "
          f"{c / (TARGET ** 2 * polar):.3g} rays")
    afford = CPU_S_TARGET / TABLE_THETAS
    for label, rays in (("worst bin", need_worst), ("median bin", need_median)):
        plain = overhead + per_ray * rays
        for n_inc, mirrored, what in ((TABLE_THETAS, 1.0, "phi_i = 0"),
                                      (TABLE_THETAS * TABLE_PHIS, 2 / TABLE_PHIS, "phi_i 0..45")):
            share = mirrored / mirror ** 2 + (1 - mirrored)        # rays left after the mirror (2c)
            levered = node_factor * (overhead + per_ray * rays * share)
            print(f"   {label}, {n_inc} incidences ({what}): {n_inc * plain / 3600:.3g} CPU h plain, "
                  f"{n_inc * levered / 3600:.3g} CPU h with the levers 2a + 2c + 2d: "
                  f"{n_inc * levered / CPU_S_TARGET:.3g}x the target ({CPU_S_TARGET:.0f} CPU s)")
    rqmc = ds.attrs["rays_per_incidence"] * (1.0 / TARGET) ** (1.0 / alpha)
    print(f"   at exponent {alpha:.2f} from a bin at 100 % error now: {rqmc:.3g} rays; in 10 min a 36-incidence table "
          f"affords {afford:.1f} CPU s per incidence: {max(afford - overhead, 0) / per_ray:.3g} rays after the "
          f"set-up at {1 / per_ray:.3g} rays per CPU s")


if __name__ == "__main__":
    main()
