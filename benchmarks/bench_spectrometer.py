"""Forward engine against issue 13's targets, every ratio measured in this run.

The default 15-degree measurement (``cm.measure(15.0)``: the paper's beam, 20 000-triangle cell
with exact normals, Stokes, transmission on; 1 nm bins over 380-780 nm) is timed phase by phase, against the bare Mitsuba ray cast on the same mesh (the limit of a
per-event cost); then the error against time for both illuminations (the paper's beam and
``illumination="cell"``), as a table and a PNG; time against the mesh size (352 .. 1e5
triangles) and against the ray count; the peak RSS.

    .venv/bin/python benchmarks/bench_spectrometer.py            # ~40 s on 2 idle cores
    .venv/bin/python benchmarks/bench_spectrometer.py --quick    # ~15 s (make device-check)
    .venv/bin/python benchmarks/bench_spectrometer.py --variant cuda_ad_rgb --png out.png

Targets (issue 13): >= 5e5 source rays/s (stretch 1.5e6: per ray-event within 2x the bare cast);
max stderr <= 2e-5 in <= 2 s (stretch 7e-7 in <= 60 s); time linear in rays and flat in the
triangle count; peak RSS bounded by the chunk (fresh processes: benchmarks/bench_memory.py).
The machine is shared: absolute times are noisy, the load is printed before and after.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from _timing import load_line, machine_line  # noqa: E402

TARGET_RATE = 5e5
TARGET_ERR, TARGET_S = 2e-5, 2.0
STRETCH_ERR, STRETCH_S = 7e-7, 60.0


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small ray counts (~15 s)")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba JIT variant (default llvm_ad_rgb)")
    p.add_argument("--png", default=os.path.join(HERE, "out", "bench_spectrometer_error_vs_time.png"),
                   help="where the error-versus-time plot goes")
    return p.parse_args(argv)


def _sample(triangles: int):
    import calidea_mi as cm
    from calidea_mi.geometry import DimpleLattice
    from calidea_mi.spectrometer import ForwardSample
    if triangles == 352:
        return ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")
    return ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), triangles_per_cell=triangles,
                                      smooth_normals=True)


#: the engine without its variance levers (all rays over the beam's cross-section, all traced)
PLAIN = dict(flat_control=False, flat_thinning=1, stratify=False)


def _engine(sample, illumination="source", **options):
    from calidea_mi.spectrometer import Detector, ForwardEngine, SpectralBins, Source
    eng = ForwardEngine(sample, Source(incidence_deg=15.0), Detector(bins=SpectralBins.uniform(380, 780, 1)),
                        illumination=illumination, **options)
    eng.run(rays=2 ** 13, batches=2)                        # compile outside the timing
    return eng


def _cpu_s() -> float:
    """CPU seconds of this process, all threads (Dr.Jit's workers included)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed(eng, rays, seed=1, cpu=False):
    """Wall seconds of one run (and its CPU seconds with ``cpu``) and the run's spectrum."""
    t0, c0 = time.perf_counter(), _cpu_s()
    res = eng.run(rays=rays, batches=8, seed=seed)
    wall, used = time.perf_counter() - t0, _cpu_s() - c0
    return ((wall, used) if cpu else wall), res


def _bare_cast(mi, eng, n):
    """Rays/s of Mitsuba's ``scene.ray_intersect`` alone on the sample, for the source's rays."""
    import drjit as dr
    from calidea_mi.spectrometer.rays import SourceSampler
    rays = SourceSampler(eng.source, eng.sample, "source", 3).next(n)
    o = mi.Point3f(*np.ascontiguousarray(rays.origins_um.T, dtype=np.float32))
    d = mi.Vector3f(*np.ascontiguousarray(rays.directions.T, dtype=np.float32))
    best = np.inf
    for _ in range(4):
        dr.eval(o, d)
        dr.sync_thread()
        t0 = time.perf_counter()
        si = eng.sample.scene.ray_intersect(mi.Ray3f(o + 0.0, d))
        dr.eval(si.t, si.n, si.sh_frame.n)
        dr.sync_thread()
        best = min(best, time.perf_counter() - t0)
    return n / best


def _phases(eng, n):
    """Wall seconds of the phases of one chunk of ``n`` source rays, and its tree's counts."""
    import drjit as dr
    from calidea_mi.spectrometer.rays import SourceSampler
    sampler = SourceSampler(eng.source, eng.sample, eng.illumination, 11, stratify=eng.stratify)
    t0, c0 = time.perf_counter(), _cpu_s()
    rays = sampler.next(n)
    if eng.flat_control is not None:
        rays, _ = eng.flat_control.thin(rays, eng.flat_thinning, 0)
    t1, c1 = time.perf_counter(), _cpu_s()
    tree = eng.tracer.trace(rays)
    dr.sync_thread()
    t2, c2 = time.perf_counter(), _cpu_s()
    eng.optics.binned_spectra(tree, 1)
    t3, c3 = time.perf_counter(), _cpu_s()
    L = np.asarray(tree.leaves.n)
    return ({"source": (t1 - t0, c1 - c0), "tree": (t2 - t1, c2 - c1), "optics": (t3 - t2, c3 - c2)},
            tree.ledger.counts, np.bincount(L, minlength=4))


def throughput(mi, quick):
    print("\n## throughput: cm.measure(15.0) defaults (the paper's beam, 20k smooth, Stokes, transmission)")
    eng = _engine(_sample(20000))
    rays = 2 ** 18 if quick else 2 ** 20
    # a seed of its own: Dr.Jit's on-disk kernel cache must not hide a kernel compiled per chunk
    (dt, cpu), res = _timed(eng, rays, seed=int(time.time()) % 100003 + 7, cpu=True)
    rate = rays / dt
    ev = res.meta["n_ray_events"]
    bare = _bare_cast(mi, eng, 2 ** 18)
    print(f"{rays} rays in {dt:.2f} s wall, {cpu:.2f} s CPU ({cpu / dt:.2f} cores busy): {rate:.3g} source rays/s "
          f"({rate / TARGET_RATE:.2f} x the 5e5 target; {rays / cpu:.3g} per CPU-second); "
          f"{ev / rays:.2f} ray-events per source ray, {ev / dt:.3g} ray-events/s")
    print(f"bare Mitsuba ray cast on the same mesh: {bare:.3g} rays/s; one ray-event costs {bare / (ev / dt):.1f} "
          f"bare casts (stretch: <= 2); source rays/s = {rate / bare:.3f} x the bare cast rate")
    ph, counts, by_n = _phases(eng, 2 ** 18)
    total = sum(w for w, _ in ph.values())
    print(f"phases of one 2^18-ray chunk (wall, CPU): " + ", ".join(f"{k} {w:.2f} s ({w / total:.0%}), {c:.2f} s"
                                                                   for k, (w, c) in ph.items())
          + f"; {counts['events']} events, {counts['ray_events']} ray-events; detected paths by bounces 1/2/3+: "
          f"{by_n[1]}/{by_n[2]}/{by_n[3:].sum()}")
    rays_small = rays // 4
    dt_small, _ = _timed(eng, rays_small, seed=2)
    print(f"linear in rays: {rays_small} rays {dt_small:.2f} s, {rays} rays {dt:.2f} s: time ratio "
          f"{dt / dt_small:.2f} for 4x the rays (target ~4)")
    return {"rate": rate, "bare": bare, "per_event": bare / (ev / dt), "linear": dt / dt_small, "engine": eng}


def triangles(quick, mi):
    """Source rays/s and the cost of one ray-event against the mesh size, best of 3 interleaved
    rounds, beside Mitsuba's bare ray cast on the same mesh (its BVH's own growth). Returns the
    spreads (max / min) of rays/s and of the time per ray-event."""
    print("\n## time against the mesh (the paper's beam, 15 deg; 352 = the paper's faceted cell; best of 3 "
          "interleaved rounds)")
    rays = 2 ** 16 if quick else 2 ** 18
    rows = []
    print(f"{'triangles':>9} {'rays/s':>9} {'events/ray':>10} {'events/s':>9} {'bare casts/s':>12} "
          f"{'us/event':>8} {'us/event - cast':>15}")
    meshes = (352, 2000, 20000, 100000)
    engines = {n: _engine(_sample(n)) for n in meshes}
    runs, bares = {n: [] for n in meshes}, {n: [] for n in meshes}
    for k in range(3):                      # interleaved rounds: a drift of the machine biases no mesh
        for n in meshes:
            runs[n].append(_timed(engines[n], rays, seed=1 + k))
            bares[n].append(_bare_cast(mi, engines[n], rays))
    for n in meshes:
        dt, res = min(runs[n], key=lambda run: run[0])          # the best run, and its own events
        events = res.meta["n_ray_events"]
        bare = max(bares[n])
        per_event = dt / events
        rows.append((n, rays / dt, per_event))
        print(f"{n:>9} {rays / dt:>9.3g} {events / rays:>10.2f} {events / dt:>9.3g} {bare:>12.3g} "
              f"{per_event * 1e6:>8.3f} {(per_event - 1 / bare) * 1e6:>15.3f}")
    rate_spread = max(r for _, r, _ in rows) / min(r for _, r, _ in rows)
    event_spread = max(e for *_, e in rows) / min(e for *_, e in rows)
    print(f"max/min over the meshes: rays/s {rate_spread:.2f}, time per ray-event {event_spread:.2f} (flat = near 1; "
          "the check is on the time per ray-event: the paper's faceted cell has fewer events per ray, "
          "and no normals to interpolate)")
    return rate_spread, event_spread


def error_vs_time(quick, eng_source):
    print("\n## error against time (max over 1 nm bins 380-780 nm; distance = max |value - long reference|;\n"
          "## 'plain' = the paper's beam without the flat control variate, thinning and cell strata)")
    ref_rays = 2 ** 19 if quick else 2 ** 22
    ladder = [2 ** 15, 2 ** 17] if quick else [2 ** 15, 2 ** 17, 2 ** 19, 2 ** 21]
    curves = {}
    print(f"{'illumination':>12} {'rays':>9} {'wall s':>8} {'max stderr':>11} {'distance':>10}")
    refs = {}
    for ill in ("source", "plain", "cell"):
        eng = {"source": lambda: eng_source, "plain": lambda: _engine(eng_source.sample, "source", **PLAIN),
               "cell": lambda: _engine(eng_source.sample, "cell")}[ill]()
        if ill == "plain":
            ref, rows = refs["source"], []       # the same beam, the same reference
        else:
            t_ref, ref = _timed(eng, ref_rays, seed=12345)
            refs[ill] = ref
            print(f"{ill:>12} {ref_rays:>9} {t_ref:>8.2f} {ref.stderr.max():>11.2e} {'(reference)':>10}")
            rows = []
        for rays in ladder:
            dt, res = _timed(eng, rays, seed=rays)
            rows.append((rays, dt, res.stderr.max(), np.abs(res.values - ref.values).max()))
            print(f"{ill:>12} {rays:>9} {dt:>8.2f} {rows[-1][2]:>11.2e} {rows[-1][3]:>10.2e}")
        if ill != "plain":
            rows.append((ref_rays, t_ref, ref.stderr.max(), np.nan))
        curves[ill] = rows
    out = {}
    for ill, rows in curves.items():
        # stderr ~ rays^-q (fitted over every run of the curve, q clamped to [0.4, 1]); the time
        # for the rays a target needs, scaled linearly from the largest run (per-batch overhead
        # makes small runs dear: a fit of time against stderr would extrapolate it away)
        n = np.array([r[0] for r in rows], dtype=float)
        t, e = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
        q = float(np.clip(-np.polyfit(np.log(n), np.log(e), 1)[0], 0.4, 1.0))
        big = int(np.argmax(n))
        need = {x: n[big] * (e[big] / x) ** (1.0 / q) for x in (TARGET_ERR, STRETCH_ERR)}
        out[ill] = tuple(float(t[big] * max(need[x], 1.0) / n[big]) if need[x] > n[big]
                         else float(np.interp(x, e[::-1], t[::-1])) for x in (TARGET_ERR, STRETCH_ERR))
        print(f"{ill:>12}: stderr ~ rays^-{q:.2f}; max stderr 2e-5 needs {need[TARGET_ERR]:.3g} rays, "
              f"{out[ill][0]:.2f} s (target <= 2 s); 7e-7 needs {need[STRETCH_ERR]:.3g} rays, {out[ill][1]:.3g} s "
              f"(stretch <= 60 s)")
    return curves, out


def plot(curves, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from calidea_mi.files import atomic_path, output_folder
    output_folder(os.path.dirname(os.path.abspath(path)), "--png")
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for (ill, rows), colour in zip(curves.items(), ("C0", "C2", "C1")):
        t = [r[1] for r in rows]
        ax.loglog(t, [r[2] for r in rows], "o-", color=colour, label=f"{ill}: max stderr")
        ok = [r for r in rows if r[3] == r[3]]
        ax.loglog([r[1] for r in ok], [r[3] for r in ok], "s--", color=colour, label=f"{ill}: distance to reference")
    ax.axhline(TARGET_ERR, color="grey", lw=0.8)
    ax.axvline(TARGET_S, color="grey", lw=0.8)
    ax.set_xlabel("wall time [s]")
    ax.set_ylabel("max over 1 nm bins")
    ax.set_title("forward engine, paper setup at 15 deg (target: 2e-5 in 2 s)")
    ax.legend(fontsize=8)
    with atomic_path(path, "--png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    print(f"plot: {path}")


def main(argv=None):
    args = _args(argv)
    import mitsuba as mi
    mi.set_variant(args.variant)
    print(f"# forward-engine benchmark (issue 13), variant {args.variant}, {'quick' if args.quick else 'full'}")
    print(machine_line())
    print(load_line("start"))
    t_all = time.perf_counter()
    th = throughput(mi, args.quick)
    rate_spread, event_spread = triangles(args.quick, mi)
    curves, tta = error_vs_time(args.quick, th["engine"])
    plot(curves, args.png)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"\npeak RSS of this process: {rss:.0f} MiB (chunks of 2^18 rays; per ray count in fresh processes: "
          f"benchmarks/bench_memory.py)")
    print(load_line("end"))
    print("\n## targets (issue 13)")
    print(f"{'target':>44} {'measured':>12} {'ratio':>8} {'met':>4}")
    rows = [("source rays/s >= 5e5", th["rate"], th["rate"] / TARGET_RATE, th["rate"] >= TARGET_RATE),
            ("ray-event cost / bare cast <= 2 (stretch)", th["per_event"], th["per_event"] / 2, th["per_event"] <= 2),
            ("time to 2e-5, paper beam <= 2 s", tta["source"][0], tta["source"][0] / TARGET_S,
             tta["source"][0] <= TARGET_S),
            ("time to 2e-5, cell (no target: compared)", tta["cell"][0], tta["cell"][0] / TARGET_S, None),
            ("time to 2e-5: plain / levers (same run)", tta["plain"][0] / tta["source"][0],
             tta["plain"][0] / tta["source"][0], tta["plain"][0] > tta["source"][0]),
            ("time to 7e-7, paper beam <= 60 s (stretch)", tta["source"][1], tta["source"][1] / STRETCH_S,
             tta["source"][1] <= STRETCH_S),
            ("time ratio for 4x rays ~ 4", th["linear"], th["linear"] / 4, 3.2 <= th["linear"] <= 4.8),
            ("time per ray-event max/min, 352..1e5 ~ 1", event_spread, event_spread, event_spread <= 1.5),
            ("rays/s max/min over 352..1e5 triangles", rate_spread, rate_spread, None)]
    for name, val, ratio, ok in rows:
        print(f"{name:>44} {val:>12.3g} {ratio:>8.2f} {'-' if ok is None else 'yes' if ok else 'no':>4}")
    print(f"(total {time.perf_counter() - t_all:.0f} s)")


if __name__ == "__main__":
    main()
