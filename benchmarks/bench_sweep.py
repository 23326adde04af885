"""Sweeps: scaling over worker processes, and the per-point overhead of Dask vs in-process.

A 16-point sweep (incidence 0-75 deg every 5 deg; 2^15 rays in 4 batches per point, the
paper's 352-triangle cell, 10-nm bins) timed

* in this process, Dr.Jit on 1 thread (the per-point anchor) and on every core (the default);
* on a spawned process pool of 1 and 2 workers (cold: each sweep starts its pool, so the
  time includes spawning, importing and compiling in every worker);
* on a Dask LocalCluster of 1 and 2 worker processes (steady state: every worker measured one
  warm-up point, as a long-lived cluster would have);
* on a 1-worker Dask LocalCluster whose worker keeps the glibc thresholds Dask starts it with
  (``MALLOC_TRIM_THRESHOLD_=65536``: what the sweep's workers ran with before they lifted them).

The comparison is on equal terms: one Dr.Jit thread per point on both sides, BLAS/OpenMP on
one thread everywhere (Dask sets that in its workers; this script sets it for itself and so
for the pool), every side warmed by one point at 1 deg (not in the grid: the first kernels
compile there). The runs are interleaved twice and the best of each kept (the load of a shared
machine drifts). Besides wall time, the CPU time the measuring processes spent per point (this
process in-process, with its pool's workers for the pool, the workers on Dask; from
``getrusage``) gives an overhead figure that the load of other processes does not blur; on
Dask, what this process spent meanwhile (client, scheduler and nanny) is listed apart.

Printed: wall and CPU times, the 2-vs-1-worker speed-ups (target >= 1.8x; the machine's limit is
its core count), the Dask per-point overhead against in-process on one thread (target <= 5 %),
and what a 1000-point sweep costs at these settings and at measure()'s defaults (2^20 rays,
20 000 triangles, 1-nm bins), and how it divides over N workers.

    .venv/bin/python benchmarks/bench_sweep.py [--quick]
"""
from __future__ import annotations

import os
import sys
import time

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):   # as in Dask's workers
    os.environ[_var] = "1"                                                    # (before NumPy loads)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

QUICK = "--quick" in sys.argv
GRID = {"incidence_deg": [5.0 * i for i in range(16)]}
SETTINGS = dict(rays=2 ** 12 if QUICK else 2 ** 15, batches=4, preset="paper", bin_width_nm=10.0)
WARM = {"incidence_deg": [1.0]}


def timed(fn):
    """Wall time [s] of ``fn()`` and its result."""
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def cpu_s(children: bool = False) -> float:
    """CPU time [s] (user + system) this process has used so far; ``children``: with that of
    its children that ended (a pool's workers, once joined)."""
    import resource
    who = (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN) if children else (resource.RUSAGE_SELF,)
    return sum(r.ru_utime + r.ru_stime for r in map(resource.getrusage, who))


def workers_cpu_s(client) -> float:
    """CPU time [s] the workers of ``client`` have used so far, together."""
    return sum(client.run(cpu_s).values())


def warm_workers(client, keep_dask_malloc: bool = False) -> None:
    """One point at 1 deg on every worker of ``client`` (its first kernels compile there);
    ``keep_dask_malloc``: first stop the worker from lifting glibc's thresholds (the old way)."""
    from calidea_mi.studies import executors
    from calidea_mi.studies.sweep import sweep_definition
    definition = sweep_definition(WARM, **SETTINGS)
    if keep_dask_malloc:
        client.run(lambda: setattr(executors, "_MALLOC_TUNED", True))
    client.run(executors.run_point, definition["settings"], definition["tasks"][0], 1)


def default_point_s() -> float:
    """Wall time [s] of one point at measure()'s defaults, after a compile run."""
    import drjit as dr

    import calidea_mi as cm
    dr.set_thread_count(os.cpu_count() or 1)
    cm.measure(15.0, rays=2 ** 12, batches=2)
    t, _ = timed(lambda: cm.measure(15.0))
    return t


def run_all(clients):
    """Every executor, interleaved (twice unless --quick): best wall time, CPU time of that run,
    and the Dataset of each."""
    import drjit as dr

    import calidea_mi as cm
    cores = os.cpu_count() or 1
    d1, d2, d_old = clients

    def on_dask(client):
        return lambda: cm.sweep(GRID, **SETTINGS, scheduler=client)

    runs = {"in-process, Dr.Jit 1 thread": (lambda: cm.sweep(GRID, **SETTINGS), None),
            f"in-process, Dr.Jit {cores} threads": (lambda: cm.sweep(GRID, **SETTINGS), None),
            "pool, 1 worker (cold)": (lambda: cm.sweep(GRID, **SETTINGS, workers=1), None),
            "pool, 2 workers (cold)": (lambda: cm.sweep(GRID, **SETTINGS, workers=2), None),
            "Dask, 1 worker": (on_dask(d1), d1),
            "Dask, 2 workers": (on_dask(d2), d2),
            "Dask, 1 worker, Dask's malloc (before)": (on_dask(d_old), d_old)}
    best, cpu, driver, results = {}, {}, {}, {}
    for _ in range(1 if QUICK else 2):                  # interleaved: the load of a shared machine drifts
        for name, (fn, client) in runs.items():
            dr.set_thread_count(cores if f"{cores} threads" in name else 1)
            c0, h0 = (workers_cpu_s(client) if client is not None else cpu_s(children=True)), cpu_s()
            t, results[name] = timed(fn)
            h = cpu_s() - h0
            c = (workers_cpu_s(client) if client is not None else cpu_s(children=True)) - c0
            if t < best.get(name, float("inf")):
                best[name], cpu[name], driver[name] = t, c, h if client is not None else 0.0
    dr.set_thread_count(cores)
    return best, cpu, driver, results


def main():
    import drjit as dr
    import xarray as xr
    from distributed import Client, LocalCluster

    import calidea_mi as cm
    from _timing import machine_line
    print(machine_line(("numpy", "drjit", "mitsuba", "dask", "distributed", "xarray", "zarr")))
    n = len(GRID["incidence_deg"])
    print(f"16-point sweep: {SETTINGS}; load average at start {os.getloadavg()[0]:.1f}")
    dr.set_thread_count(1)
    cm.sweep(WARM, **SETTINGS)                                                 # compile here first
    t_start, _ = timed(lambda: cm.sweep(WARM, **SETTINGS, workers=1))
    kw = dict(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None)
    with LocalCluster(**kw) as c1, Client(c1) as d1, LocalCluster(**{**kw, "n_workers": 2}) as c2, \
            Client(c2) as d2, LocalCluster(**kw) as c3, Client(c3) as d_old:
        for client in (d1, d2):
            warm_workers(client)
        warm_workers(d_old, keep_dask_malloc=True)
        best, cpu, driver, results = run_all((d1, d2, d_old))
    ref = results["in-process, Dr.Jit 1 thread"]
    for ds in results.values():
        xr.testing.assert_identical(ds, ref)
    print(f"{'executor':42s} {'wall [s]':>9s} {'per point [s]':>14s} {'CPU per point [s]':>18s} "
          f"{'+ driver [s]':>13s}")
    for name, t in best.items():
        print(f"{name:42s} {t:9.2f} {t / n:14.3f} {cpu[name] / n:18.3f} {driver[name] / n:13.3f}")
    anchor, dask1 = "in-process, Dr.Jit 1 thread", "Dask, 1 worker"
    print(f"speed-up 2 vs 1 workers: pool {best['pool, 1 worker (cold)'] / best['pool, 2 workers (cold)']:.2f}x, "
          f"Dask {best[dask1] / best['Dask, 2 workers']:.2f}x (target >= 1.8x)")
    for name in (dask1, "Dask, 1 worker, Dask's malloc (before)"):
        print(f"{name} vs in-process (1 Dr.Jit thread each): wall {100 * (best[name] / best[anchor] - 1):+.1f} %, "
              f"CPU {100 * (cpu[name] / cpu[anchor] - 1):+.1f} % (target <= 5 %)")
    print("all executors gave identical Datasets: yes")
    per = best[anchor] / n
    print(f"a pool's start-up (a 1-point sweep on a fresh pool): {t_start:.1f} s")
    print(f"1000 points at these settings: {1000 * per / 60:.1f} min on 1 worker, {1000 * per / 60:.1f} / N min "
          f"on N workers (N <= cores; + start-up)")
    if not QUICK:
        t_def = default_point_s()
        print(f"one point at measure()'s defaults (2^20 rays, 20 000 triangles, 1-nm bins, all threads): "
              f"{t_def:.1f} s; 1000 points: {1000 * t_def / 3600:.1f} h here, {1000 * t_def / 3600:.1f} / N h "
              f"on N such machines")
    print(f"load average at the end {os.getloadavg()[0]:.1f} (other processes share these cores)")


if __name__ == "__main__":
    main()
