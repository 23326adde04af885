"""Sweeps (calidea_mi.studies): labelled Datasets, per-point seeds, merging runs, resumable stores,
the same numbers in-process, on a spawned pool and on a Dask LocalCluster, and the CLI.

Tiny ray counts, the paper's 352-triangle cell and 20-nm bins keep it quick; the numbers of a
point still come from the full forward engine.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import calidea_mi as cm
from calidea_mi.studies import PARAMETERS, SweepStoreError, open_sweep, point_seed, sweep

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = dict(rays=2048, batches=4, preset="paper", bin_width_nm=20.0)
GRID = {"incidence_deg": [10.0, 40.0], "layer_thickness_nm": [85.0, 95.0]}
SCIENCE = ("reflectance", "stderr", "flat", "one_bounce", "two_bounce", "three_plus",
           "one_bounce_stderr", "two_bounce_stderr", "three_plus_stderr", "seed", "done")


@pytest.fixture(scope="module")
def reference():
    """The 2 x 2 sweep measured in this process, without a store."""
    return sweep(GRID, **SETTINGS)


@pytest.fixture(scope="module")
def pool_store(tmp_path_factory):
    """The same sweep on a pool of two spawned processes, into a Zarr store."""
    path = tmp_path_factory.mktemp("pool") / "sweep.zarr"
    return path, sweep(GRID, **SETTINGS, store=path, workers=2)


def test_dataset_is_labelled_with_units_and_settings(reference):
    ds = reference
    assert dict(ds.sizes) == {"incidence_deg": 2, "layer_thickness_nm": 2, "wavelength_nm": 20}
    assert ds["incidence_deg"].attrs["units"] == "deg" and ds["layer_thickness_nm"].attrs["units"] == "nm"
    assert ds["wavelength_nm"].attrs["units"] == "nm"
    assert ds.attrs["rays"] == 2048 and ds.attrs["preset"] == "paper" and ds.attrs["bin_width_nm"] == 20.0
    assert ds["done"].all() and len(np.unique(ds["seed"].values)) == 4
    # the forward engine's total is the sum of its bounce components
    parts = ds["one_bounce"] + ds["two_bounce"] + ds["three_plus"]
    np.testing.assert_allclose(ds["reflectance"], parts, rtol=1e-12, atol=1e-15)
    assert (ds["stderr"] > 0).all() and (ds["two_bounce_stderr"] >= 0).all()
    # Eq. 2 in the flat reference: the Bragg peak moves blue with angle and red with thickness
    peak = ds["flat"].idxmax("wavelength_nm")
    assert (peak.sel(incidence_deg=40.0) < peak.sel(incidence_deg=10.0)).all()
    assert (peak.sel(layer_thickness_nm=95.0) > peak.sel(layer_thickness_nm=85.0)).all()


def test_a_point_is_measure_with_its_seed(reference):
    """The point (40 deg, 95 nm) is exactly measure() of that stack with the stored seed."""
    point = reference.sel(incidence_deg=40.0, layer_thickness_nm=95.0)
    direct = cm.measure(40.0, rays=2048, batches=4, preset="paper", bin_width_nm=20.0,
                        stack=cm.Stack.paper(thickness_nm=95.0), seed=int(point["seed"]))
    one = direct.to_xarray()
    assert one["wavelength_nm"].attrs["units"] == "nm" and one.attrs["engine"] == "forward"
    for var in ("reflectance", "stderr", "flat", "two_bounce", "two_bounce_stderr"):
        np.testing.assert_array_equal(point[var].values, one[var].values)
    np.testing.assert_array_equal(one["stderr"].values, direct.stderr)
    np.testing.assert_array_equal(one["three_plus_stderr"].values, direct.component_stderr["three_plus"])


def test_point_seeds_do_not_depend_on_order_or_process(reference):
    pts = [{"incidence_deg": 40.0, "layer_thickness_nm": 95.0}, {"incidence_deg": 10.0, "layer_thickness_nm": 85.0}]
    listed = sweep(points=pts, **SETTINGS)
    for i, p in enumerate(pts):
        np.testing.assert_array_equal(listed["reflectance"].isel(point=i), reference["reflectance"].sel(p))
        assert int(listed["seed"][i]) == int(reference["seed"].sel(p))
    assert point_seed(1, pts[0]) != point_seed(0, pts[0]) != point_seed(0, pts[1])
    # in other processes, whose str-hash salt differs from this one's: see the Dask test


def test_derived_seeds_are_valid_seeds_of_both_engines():
    """Point seeds use 31 bits (no reduction to the 4295 seeds the reciprocal engine took before:
    a seed from 4295 up crashed inside Mitsuba, whose render seed is 32 bits, and 4295 seeds
    repeat within a few hundred points). The largest one runs on the reciprocal engine."""
    seeds = [point_seed(0, {"incidence_deg": float(a)}) for a in range(90)]
    assert len(set(seeds)) == 90 and max(seeds) < 2 ** 31 and max(seeds) > 2 ** 30
    m = cm.measure(30.0, engine="reciprocal", flat=True, seed=2 ** 31 - 1, rays=64, batches=2,
                   bin_width_nm=50.0, components=False)
    assert m.meta["seed"] == 2 ** 31 - 1 and np.isfinite(m.values).all() and (m.values >= 0).all()
    assert (m.stderr > 0).all()
    with pytest.raises(ValueError, match="seed must be >= 0"):
        cm.measure(30.0, engine="reciprocal", flat=True, seed=-1, rays=64, batches=2, components=False)


@pytest.fixture(scope="module")
def dask_client():
    """A real distributed.LocalCluster of 2 worker processes (and a Client of it), started
    once for the tests that need one. Its workers are spawned with this process's sys.path,
    so they import this source tree."""
    from distributed import Client, LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        yield client


def test_pool_and_dask_cluster_give_the_in_process_dataset(reference, pool_store, dask_client):
    xr.testing.assert_identical(pool_store[1], reference)
    workers = dask_client.run(os.getpid)
    assert len(set(workers.values())) == 2 and os.getpid() not in workers.values()
    # by address, as `calidea sweep --scheduler ADDR` does: a Client of its own, closed after
    on_dask = sweep(GRID, **SETTINGS, scheduler=dask_client.scheduler.address)
    xr.testing.assert_identical(on_dask, reference)
    # a point's seed is the same in processes with another str-hash salt (Dask's workers: 6640)
    point = {"incidence_deg": 40.0, "layer_thickness_nm": 95.0}
    salts = dask_client.run(hash, "calidea")
    assert hash("calidea") not in salts.values()
    assert set(dask_client.run(point_seed, 0, point).values()) == {point_seed(0, point)}
    ran = dask_client.run(lambda: __import__("calidea_mi.studies.executors").studies.executors.__file__)
    assert {os.path.dirname(f) for f in ran.values()} == {str(ROOT / "calidea_mi" / "studies")}
    assert len(dask_client.scheduler_info()["workers"]) == 2      # our Client is untouched by the other's close
    # a Client given: used as it is (and left open)
    on_client = sweep(points=[{"incidence_deg": 40.0, "layer_thickness_nm": 85.0}], **SETTINGS, scheduler=dask_client)
    np.testing.assert_array_equal(on_client["reflectance"].isel(point=0),
                                  reference["reflectance"].sel(incidence_deg=40.0, layer_thickness_nm=85.0))
    assert dask_client.status == "running"


def _pid_of_worker(settings, task):
    """A run of the executors (imported by name in a spawned worker): the worker's pid, after a
    pause long enough for the other worker to take the next job."""
    time.sleep(0.05)
    return task[0], os.getpid(), task[2]


def test_a_jobs_tasks_run_in_one_worker_in_order():
    """Tasks of one ``together`` key form one job, run by one pool worker; handed out one by
    one, two workers would each take half of them (the closed form's lobes computed twice)."""
    from calidea_mi.studies.executors import process_pool
    from calidea_mi.studies.sweep import jobs_of
    tasks = [((i,), {}, 0) for i in range(12)]
    jobs = jobs_of(tasks, lambda t: t[0][0] % 3)
    assert [[t[0][0] for t in job] for job in jobs] == [[0, 3, 6, 9], [1, 4, 7, 10], [2, 5, 8, 11]]
    assert jobs_of(tasks) == [(t,) for t in tasks]
    ran = list(process_pool({}, jobs, 2, run=_pid_of_worker))
    assert sorted(index for index, _, _ in ran) == [(i,) for i in range(12)]
    pid = dict((index, p) for index, p, _ in ran)
    for job in jobs:
        assert len({pid[t[0]] for t in job}) == 1
    assert len(set(pid.values())) == 2                   # both workers took jobs


def _warning_point(settings, task):
    """A run that warns (imported by name in a spawned worker)."""
    import warnings
    warnings.warn(f"point {task[0][0]} is odd", UserWarning)
    return task[0], os.getpid(), task[2]


def test_a_workers_warnings_are_raised_again_in_the_driver():
    """A worker's warnings come back with its results and are raised in the driver, where the
    caller's filters and format apply (the CLI's one line): none is lost in the worker's stderr."""
    import warnings

    from calidea_mi.studies.executors import process_pool
    jobs = [(((i,), {}, 0),) for i in range(3)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ran = list(process_pool({}, jobs, 2, run=_warning_point))
    assert sorted(index for index, _, _ in ran) == [(0,), (1,), (2,)]
    assert sorted(str(w.message) for w in caught if w.category is UserWarning) == [
        "point 0 is odd", "point 1 is odd", "point 2 is odd"]
    assert all(pid != os.getpid() for _, pid, _ in ran)


def test_interrupted_sweep_resumes_with_only_the_missing_points(reference, tmp_path):
    """Two of the reference's points (point seeds depend on the point only): stopped after the
    first, the rerun measures only the second, and the result is the uninterrupted one."""
    store, grid = tmp_path / "s.zarr", {"incidence_deg": [10.0, 40.0], "layer_thickness_nm": [95.0]}

    def stop_after_one(point, done, total):
        if done == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep(grid, **SETTINGS, store=store, on_point=stop_after_one)
    partial = open_sweep(store)
    assert int(partial["done"].sum()) == 1
    assert np.isnan(partial["reflectance"].where(~partial["done"])).all()
    missing = [{k: float(partial[k][i]) for k, i in zip(grid, idx)} for idx in np.argwhere(~partial["done"].values)]
    computed = []
    resumed = sweep(grid, **SETTINGS, store=store, on_point=lambda p, *_: computed.append(p))
    assert computed == missing and len(missing) == 1
    for var in SCIENCE:
        xr.testing.assert_equal(resumed[var], reference[var].sel(layer_thickness_nm=[95.0]))


def _sweep_killed_after_one_point(cmd, store) -> int:
    """Run the CLI sweep ``cmd`` and SIGKILL it once one point is stored; the points stored."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            # a point's done flag is its last write, one Zarr chunk per point (a stat, not an
            # open of the store: fast enough to fall between two points on a loaded machine)
            if list(store.glob("done/c/*/*")):
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    return int(open_sweep(store)["done"].sum())


def test_killed_cli_sweep_resumes(reference, tmp_path, capsys):
    """SIGKILL the CLI once the first of two points is stored; the rerun measures only the other.
    (A loaded machine may finish both points between two polls: then it is tried again.)"""
    for attempt in range(3):
        store = tmp_path / f"cli{attempt}.zarr"
        cmd = [sys.executable, "-m", "calidea_mi.cli", "sweep", "--incidence", "10", "40",
               "--param", "layer_thickness_nm=85", "--rays", "2048", "--batches", "4", "--preset", "paper",
               "--bin-nm", "20", "--out", str(store), "--quiet"]
        before = _sweep_killed_after_one_point(cmd, store)
        if before == 1:
            break
    assert before == 1, "the sweep was not caught midway"
    from calidea_mi.cli import main                  # the rerun here: no second start-up to wait for
    capsys.readouterr()
    assert main(cmd[3:]) == 0
    assert "(1 measured now, 1 already there)" in capsys.readouterr().err
    done = open_sweep(store)
    for var in SCIENCE:
        xr.testing.assert_equal(done[var], reference[var].sel(layer_thickness_nm=[85.0]))


def test_store_of_another_sweep_is_refused(tmp_path):
    store = tmp_path / "s.zarr"
    with pytest.raises(KeyboardInterrupt):
        sweep({"incidence_deg": [10.0, 20.0]}, **SETTINGS, store=store,
              on_point=lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(SweepStoreError, match=r"holds another sweep \(differs in: rays\)"):
        sweep({"incidence_deg": [10.0, 20.0]}, **{**SETTINGS, "rays": 4096}, store=store)
    with pytest.raises(SweepStoreError, match=r"differs in: incidence_deg"):
        sweep({"incidence_deg": [10.0, 30.0]}, **SETTINGS, store=store)
    (tmp_path / "other").mkdir()
    with pytest.raises(SweepStoreError, match="not a calidea_mi sweep store"):
        sweep({"incidence_deg": [10.0]}, **SETTINGS, store=tmp_path / "other")
    assert int(open_sweep(store)["done"].sum()) == 1      # the refused runs changed nothing


def _engine():
    from calidea_mi.geometry import DimpleLattice
    sample = cm.ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")
    src, det = cm.paper_setup(30.0, bin_width_nm=20.0)
    return cm.ForwardEngine(sample, src, det)


def test_merge_of_k_runs_is_one_run_of_k_times_the_rays():
    engine = _engine()
    k, n = 4, 1024
    m = cm.MeasuredSpectrum.merge(*(engine.run(n, 4, seed=1 + i) for i in range(k)))
    big = engine.run(k * n, 4 * k, seed=999)
    assert m.meta["rays"] == k * n and m.meta["batches"] == 4 * k and m.meta["merged"] == k
    np.testing.assert_array_equal(m.flat, big.flat)
    z = (m.values - big.values) / np.hypot(m.stderr, big.stderr)
    assert np.mean(np.abs(z)) < 2.5, z
    # two estimates of the same error bar (16 batches each); one not shrunk by sqrt(k) is 2x
    assert 0.6 < np.median(m.stderr / big.stderr) < 1.6, m.stderr / big.stderr
    parts = m.components["one_bounce"] + m.components["two_bounce"] + m.components["three_plus"]
    np.testing.assert_allclose(parts, m.values, rtol=1e-12)
    assert 0.6 < np.median(m.component_stderr["one_bounce"] / big.component_stderr["one_bounce"]) < 1.6


def test_merged_error_bar_is_the_spread_of_repeated_merges(rng):
    """Runs of 1, 2 and 5 units of rays (batch means with a known spread): the merged stderr
    matches the spread of 2000 repeated merges, bin by bin."""
    wl, truth, sigma = np.linspace(400, 700, 40), np.linspace(0.1, 0.5, 40), np.linspace(0.01, 0.05, 40)
    sizes = (1, 2, 5)

    def run(units):
        batches = truth + sigma / np.sqrt(units) * rng.standard_normal((8, len(wl)))
        return cm.MeasuredSpectrum(wl, batches.mean(0), batches.std(0, ddof=1) / np.sqrt(8), meta={"rays": units})

    merges = [cm.MeasuredSpectrum.merge(*(run(u) for u in sizes)) for _ in range(2000)]
    spread = np.std([x.values for x in merges], axis=0, ddof=1)
    bar = np.sqrt(np.mean([x.stderr ** 2 for x in merges], axis=0))
    np.testing.assert_allclose(spread / bar, 1.0, atol=0.1)
    np.testing.assert_allclose(bar, sigma / np.sqrt(8 * sum(sizes)), rtol=0.05)
    assert abs(np.mean([x.values for x in merges]) - truth.mean()) < 1e-3


def test_merge_refuses_different_points():
    a = cm.MeasuredSpectrum([500.0, 520.0], [0.1, 0.2], [0.01, 0.01], flat=[0.3, 0.3], meta={"rays": 10})
    b = cm.MeasuredSpectrum([500.0, 520.0], [0.3, 0.2], [0.01, 0.03], flat=[0.5, 0.3], meta={"rays": 30})
    with pytest.raises(ValueError, match="different flat references"):
        cm.MeasuredSpectrum.merge(a, b)
    c = cm.MeasuredSpectrum([500.0, 520.0], [0.3, 0.2], [0.01, 0.03], flat=[0.3, 0.3], meta={"rays": 30})
    m = cm.MeasuredSpectrum.merge(a, c)
    np.testing.assert_allclose(m.values, [0.25, 0.2])                      # weighted by rays 10 : 30
    np.testing.assert_allclose(m.stderr, np.hypot([0.0025, 0.0025], [0.0075, 0.0225]))
    d = cm.MeasuredSpectrum([500.0, 510.0], [0.3, 0.2], [0.01, 0.03], meta={"rays": 30})
    with pytest.raises(ValueError, match="wavelength grids"):
        cm.MeasuredSpectrum.merge(a, d)


def test_merge_refuses_what_its_flat_reference_cannot_tell_apart():
    """A tester merged a 352-triangle run with a 2000-triangle one, Stokes with the s/p average,
    a merge with one of its own runs (counted twice: a too small error bar) and reciprocal runs
    that did not record their rays (weighted 1 : 1 whatever their samples): all refused now;
    runs of the same point (15 and 15.0, other seeds, rays, timings) still merge."""
    def run(seed, rays=100, **meta):
        return cm.MeasuredSpectrum([500.0, 520.0], [0.1, 0.2], [0.01, 0.01], flat=[0.3, 0.3],
                                   meta={"engine": "forward", "sample": "352 triangles", "polarization": "stokes",
                                         "incidence_deg": 15, "seed": seed, "rays": rays, "wall_s": seed,
                                         "n_detected": seed, "detected_flux": 0.1 * seed, **meta})
    a, b = run(1), run(2, incidence_deg=15.0, rays=300)
    m = cm.MeasuredSpectrum.merge(a, b)
    assert m.meta["rays"] == 400 and m.meta["seeds"] == "1 2"
    for other, what in ((run(3, sample="2000 triangles"), "sample='352 triangles' against '2000 triangles'"),
                        (run(3, polarization="average"), "polarization="),
                        (run(3, incidence_deg=15.5), "incidence_deg="),
                        (run(3, engine="reciprocal"), "engine=")):
        with pytest.raises(ValueError, match=f"measured different points: {what}"):
            cm.MeasuredSpectrum.merge(a, other)
    with pytest.raises(ValueError, match=r"same seed.*\['1', '2', 1\]"):
        cm.MeasuredSpectrum.merge(m, a)
    no_rays = run(3)
    del no_rays.meta["rays"]
    with pytest.raises(ValueError, match="record its rays"):
        cm.MeasuredSpectrum.merge(a, no_rays)


def test_reciprocal_runs_merge_by_their_samples():
    """The reciprocal engine records rays = spp x batches, so a run of 4x the samples weighs
    4x (it had none: both weighed 1; a tester's 256- and 4096-sample runs merged to an error
    bar of 0.0040 against 0.0014)."""
    kw = dict(engine="reciprocal", flat=True, batches=2, bin_width_nm=20.0, components=False)
    small, big = cm.measure(30.0, rays=256, seed=1, **kw), cm.measure(30.0, rays=1024, seed=2, **kw)
    assert (small.meta["rays"], big.meta["rays"]) == (256, 1024)
    m = cm.MeasuredSpectrum.merge(small, big)
    np.testing.assert_allclose(m.values, 0.2 * small.values + 0.8 * big.values, rtol=1e-12)
    with pytest.raises(ValueError, match="seed must be <= 4294967295, got 4294967296"):
        cm.measure(30.0, rays=256, seed=2 ** 32, **kw)       # it was folded onto seed 0


@pytest.mark.parametrize("kwargs, message", [
    (dict(grid={"thickness": [90.0]}), "unknown sweep parameter 'thickness'"),
    (dict(grid={"incidence_deg": [10.0]}, incidence_deg=20.0), "incidence_deg is both swept and fixed"),
    (dict(grid={"incidence_deg": [10.0, 95.0]}), r"sweep point \{'incidence_deg': 95.0\}: incidence_deg must be in \[0, 90\)"),
    (dict(grid={"incidence_deg": [10.0, 10.0]}), "repeated values"),
    (dict(grid={"radius_um": [40.0, 80.0]}), "radius_um must be < period_um/2"),
    (dict(grid={"layer_thickness_nm": [90.0]}, stack=cm.Stack.paper()), "cannot be combined with a given stack"),
    (dict(grid={"incidence_deg": [10.0]}, workers=2, scheduler="tcp://127.0.0.1:1"), "not both"),
    (dict(grid={"incidence_deg": [10.0]}, workers=0), "workers must be >= 1"),
    # a tester's 100000 would have spawned as many processes (a JIT each)
    (dict(grid={"incidence_deg": [10.0]}, workers=4 * (os.cpu_count() or 1) + 1), "workers must be at most"),
    (dict(grid={"incidence_deg": [10.0]}, frobnicate=1), "unknown sweep setting 'frobnicate'"),
    (dict(grid={"flat": [True, False]}), "grid: flat cannot be swept: every point already holds"),  # xarray crashed
    (dict(points=[{"flat": True}]), "points.*flat cannot be swept"),
])
def test_bad_sweeps_are_refused_in_one_line(kwargs, message):
    with pytest.raises(ValueError, match=message) as info:
        sweep(**{**SETTINGS, **kwargs})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("argv, flag", [
    (["--incidence-range", "0", "80", "0"], "--incidence-range START STOP STEP needs STEP > 0, got 0"),
    (["--incidence", "10", "--param", "thick=1:2:1"], "--param 'thick=1:2:1': unknown parameter 'thick'"),
    (["--incidence", "10", "--param", "radius_um=40:30:1"],
     "--param radius_um START STOP STEP needs START <= STOP, got 40 > 30"),
    (["--incidence", "10", "--rays", "many"], "--rays must be a whole number"),
    (["--incidence", "10", "--workers", "0"], "--workers must be >= 1"),
    (["--incidence", "10", "--bin-nm", "-1"], "--bin-nm must be > 0"),
    (["--incidence", "10", "--param", "layer_thickness_nm=85,a"],
     "--param 'layer_thickness_nm=85,a': layer_thickness_nm must be a finite number, got 'a'"),
    (["--incidence", "10", "--param", "n_layers=2.5,3"], "--param 'n_layers=2.5,3': n_layers must be a whole number"),
    (["--incidence", "10", "--param", "radius_um=40,44,40"], "--param 'radius_um=40,44,40': a value is given twice"),
    (["--incidence", "10", "--param", "incidence_deg=20,30"], "incidence_deg is already swept by --incidence"),
    (["--incidence", "10", "--rays", "64", "--param", "rays=64,128"], "--rays 64: rays is also swept by --param"),
    (["--incidence", "10", "--rays", "64", "--set", "rays=128"], "--set 'rays=128': rays is also given by --rays"),
    (["--incidence", "10", "--set", "incidence_deg=20"], "--set 'incidence_deg=20': incidence_deg is swept by --incidence"),
    (["--incidence", "10", "--set", "azimuth_deg=east"], "--set 'azimuth_deg=east': azimuth_deg must be a finite number"),
    (["--incidence", "nan"], "--incidence must be a finite number, got nan"),
    (["--incidence", "10", "95"], "--incidence must be < 90, got 95.0"),
    (["--incidence", "10", "10"], "--incidence 10 10: an angle is given twice"),
    # said "rays must be >= 8, got 4" (no flag) after making the store
    (["--incidence", "10", "--rays", "4"], "--rays 4 is fewer than --batches 8: every batch needs at least one ray"),
    (["--incidence", "10", "--set", "rays=4"], "--set rays 4 is fewer than --batches 8"),
    # accepted, the count recorded in the store and ignored (spectrum and brdf refuse it)
    (["--incidence", "10", "--preset", "paper", "--triangles", "5000"],
     "--preset paper fixes the mesh (352 triangles per cell); drop --triangles"),
    (["--incidence", "10", "--set", "preset=paper", "--set", "triangles_per_cell=5000"],
     "--set preset paper fixes the mesh (352 triangles per cell); drop --set triangles_per_cell"),
    (["--incidence", "10", "--workers", "100000"], "--workers must be at most"),
    (["--incidence", "10,95"], "--incidence must be < 90, got 95"),
    (["--incidence", "10,x"], "--incidence must be a number, got 'x'"),
    (["--incidence-range", "0", "90", "30"], "--incidence-range: angles must be in [0, 90), got 0 to 90"),
    (["--incidence-range", "-10", "20", "10"], "--incidence-range: angles must be in [0, 90), got -10 to 20"),
])
def test_cli_sweep_errors_name_the_flag(argv, flag, tmp_path, capsys):
    from calidea_mi.cli import main
    assert main(["sweep", *argv, "--out", str(tmp_path / "x.zarr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calidea sweep: error: ") and flag in err and "\n" not in err, err
    assert not (tmp_path / "x.zarr").exists()


def test_cli_lists_take_commas_or_spaces(tmp_path, capsys):
    """``--incidence 10,20`` is ``--incidence 10 20`` for every command (brdf took only commas,
    sweep only spaces: a newcomer's 'invalid float value: 10,20')."""
    from calidea_mi.cli import main
    for name, angles in (("commas", ["10,20"]), ("spaces", ["10", "20"]), ("quoted", ["10 20"])):
        assert main(["sweep", "--incidence", *angles, "--rays", "64", "--batches", "2", "--quiet",
                     "--out", str(tmp_path / f"{name}.zarr")]) == 0
    a, b, c = (xr.open_zarr(tmp_path / f"{n}.zarr") for n in ("commas", "spaces", "quoted"))
    np.testing.assert_array_equal(a.incidence_deg.values, [10.0, 20.0])
    for other in (b, c):
        np.testing.assert_array_equal(a.incidence_deg.values, other.incidence_deg.values)
        xr.testing.assert_identical(a.reflectance.load(), other.reflectance.load())
    capsys.readouterr()
    assert main(["info", str(tmp_path / "commas.zarr")]) == 2     # (a tester: "format None")
    assert "is a sweep store of spectra, not a calidea_mi.brdf/1 table (calidea plot draws it)" in \
        capsys.readouterr().err


@pytest.mark.parametrize("out, message", [
    ("", "--out must be a folder path, got ''"),
    ("a_file/s.zarr", "--out '{tmp}/a_file/s.zarr' is under the file '{tmp}/a_file'; give a folder"),
    ("a_file", "--out '{tmp}/a_file' is a file; give a folder"),
    ("/proc/s.zarr", "--out '/proc/s.zarr': the folder '/proc' is not writable"),
])
def test_cli_sweep_refuses_an_out_it_cannot_write(out, message, tmp_path, capsys):
    from calidea_mi.cli import main
    (tmp_path / "a_file").write_text("not a store")
    out = out if out in ("", "/proc/s.zarr") else str(tmp_path / out)
    assert main(["sweep", "--incidence", "10", "--out", out, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calidea sweep: error: ") and message.format(tmp=tmp_path) in err and "\n" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_cli_flag_defaults_give_way_to_a_swept_parameter():
    """--param rays=... replaces --rays' default (no "both swept and fixed"), --set replaces a
    flag's default, and the other flags keep theirs."""
    from calidea_mi.cli import build_parser
    from calidea_mi.commands.sweep import _grid, _settings
    args = build_parser().parse_args(["sweep", "--incidence", "10", "--param", "rays=1e3,2e3",
                                      "--param", "engine=forward,reciprocal", "--set", "batches=4"])
    grid = _grid(args)
    settings = _settings(args, grid)
    assert grid == {"incidence_deg": [10.0], "rays": [1000, 2000], "engine": ["forward", "reciprocal"]}
    assert settings == {"batches": 4, "triangles_per_cell": 20000, "bin_width_nm": 5.0}


def test_cli_sweep_records_the_presets_mesh_not_a_default_count():
    """--preset paper recorded triangles_per_cell=20000 (the flag's default) beside the
    352-triangle preset it measured."""
    from calidea_mi.cli import build_parser
    from calidea_mi.commands.sweep import _grid, _settings
    for flags in (["--preset", "paper"], ["--set", "preset=paper"]):
        args = build_parser().parse_args(["sweep", "--incidence", "10", *flags])
        settings = _settings(args, _grid(args))
        assert settings == {"rays": 1000000, "batches": 8, "engine": "forward", "preset": "paper",
                            "bin_width_nm": 5.0}, flags


def test_a_selection_on_a_map_without_other_dimensions_says_so():
    """Said "(fixable: )": an empty list."""
    from calidea_mi.studies.maps import select_map
    ds = xr.Dataset(coords={"incidence_deg": [0.0, 10.0], "wavelength_nm": [500.0, 510.0]})
    with pytest.raises(ValueError, match=r"^--sel x=1: not a swept dimension to fix \(its dimensions are "
                                         r"incidence_deg, wavelength_nm, the map's axes: nothing to fix\)$"):
        select_map(ds, {"x": 1}, "--sel")


def test_a_map_of_one_incidence_draws_its_column(reference):
    """A sweep of one incidence drew four empty panels (matplotlib's "nearest" shading cannot
    size a single column) and the command said it wrote the map. The column is now 2 deg wide
    and holds the sweep's values."""
    from calidea_mi.studies.maps import angle_wavelength_map
    one = reference.isel(incidence_deg=[0]).sel(layer_thickness_nm=reference["layer_thickness_nm"].values[0])
    fig = angle_wavelength_map(one)
    mesh = fig.axes[0].collections[0]
    theta = float(one["incidence_deg"].values[0])
    np.testing.assert_allclose(mesh.get_array().reshape(-1), one["reflectance"].values.reshape(-1))
    np.testing.assert_allclose(mesh.get_coordinates()[0, :, 0], [theta - 1.0, theta + 1.0])


def test_cli_plot_draws_the_map(pool_store, tmp_path, capsys):
    from calidea_mi.cli import main
    path, _ = pool_store
    png = tmp_path / "map.png"
    assert main(["plot", str(path), "--out", str(png)]) == 2
    assert "fix it with --sel layer_thickness_nm=85.0" in capsys.readouterr().err
    assert main(["plot", str(path), "--out", str(png), "--sel", "layer_thickness_nm=95"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = tmp_path / "brdf.nc"                     # PNG bytes replaced a BRDF file of that name
    table.write_bytes(b"CDF\x01 a BRDF table")
    assert main(["plot", str(path), "--out", str(table), "--sel", "layer_thickness_nm=95"]) == 2
    assert f"--out must end in .png (the map is a PNG image), got {str(table)!r}" in capsys.readouterr().err
    assert table.read_bytes() == b"CDF\x01 a BRDF table"
    assert main(["plot", str(tmp_path / "nothing.zarr")]) == 2
    assert f"store {str(tmp_path / 'nothing.zarr')!r} does not exist" in capsys.readouterr().err


def test_every_parameter_has_a_unit_in_its_name():
    for name, p in PARAMETERS.items():
        for suffix, unit in (("_deg", "deg"), ("_nm", "nm"), ("_um", "um")):
            if name.endswith(suffix):
                assert p.units == unit, name
        if p.units:
            assert name.endswith("_" + p.units), name


def test_parameters_reach_the_source_surface_detector_and_stack():
    from calidea_mi.studies.parameters import measure_inputs
    point = {"azimuth_deg": 90.0, "radius_um": 40.0, "period_um": 120.0, "aperture_um": 1e4,
             "n_high": 1.6, "layer_thickness_nm": 80.0, "source_polarization": "s", "incidence_deg": 30.0,
             "max_bounces": 4, "analyzer_deg": 10.0}
    kw = measure_inputs({"bin_width_nm": 20.0}, point, seed=7)
    assert kw["source"].azimuth_deg == 90.0 and kw["source"].polarization == "s"
    assert kw["source"].incidence_deg == 30.0 and kw["incidence_deg"] == 30.0
    assert kw["surface"].radius_um == 40.0 and kw["surface"].period_um == 120.0
    assert kw["detector"].aperture_um == 1e4 and kw["detector"].analyzer_deg == 10.0
    assert len(kw["detector"].bins) == 20 and kw["seed"] == 7 and kw["max_bounces"] == 4
    layers = kw["stack"].layers
    assert layers[0].thickness_nm == 80.0 and complex(layers[0].material.nk(550.0)).real == 1.6
    # the detector stays specular for the swept azimuth: mirror image of the source
    src, det = kw["source"], kw["detector"]
    np.testing.assert_allclose(det.axis(src), src.axis * [-1, -1, 1], atol=1e-12)


def test_worker_setup_undoes_dasks_pinned_mmap_threshold():
    """Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536, which pins glibc's mmap
    threshold at 128 KiB: each 1-MiB NumPy temporary is mapped afresh and its 256 pages fault
    in again (the forward engine ran 1.6x the CPU time per point). After the worker set-up
    freed buffers are reused: no page faults."""
    code = ("import importlib.util, resource, sys, numpy as np\n"       # the module alone: no Mitsuba to import
            "spec = importlib.util.spec_from_file_location('executors', sys.argv[1])\n"
            "executors = importlib.util.module_from_spec(spec); spec.loader.exec_module(executors)\n"
            "_keep_freed_memory = executors._keep_freed_memory\n"
            "def faults():\n"
            "    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
            "    for _ in range(100):\n"
            "        np.ones(2 ** 17)\n"
            "    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0\n"
            "before = faults(); changed = _keep_freed_memory(); faults()\n"
            "print(before, changed, faults(), _keep_freed_memory())\n")
    env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="65536")
    module = ROOT / "calidea_mi" / "studies" / "executors.py"
    out = subprocess.run([sys.executable, "-c", code, str(module)], env=env, capture_output=True, text=True, check=True)
    before, changed, after, again = out.stdout.split()[-4:]
    assert int(before) > 100 * 200 and changed == "True", out.stdout     # ~256 faults per array
    assert int(after) < 100 and again == "False", out.stdout             # reused; tuned once


def test_unreachable_scheduler_is_one_line_and_leaves_no_store(tmp_path, capsys):
    from calidea_mi.cli import main
    store = tmp_path / "s.zarr"
    with pytest.raises(ValueError, match=r"^scheduler 'tcp://127.0.0.1:1': cannot connect \(Connection refused\)$"):
        sweep({"incidence_deg": [10.0]}, **SETTINGS, store=store, scheduler="tcp://127.0.0.1:1")
    for address, reason in (("tcp://127.0.0.1:1", "Connection refused"), ("nonsense", "missing port number"),
                            ("http://host:8786", "unknown address scheme 'http'")):
        assert main(["sweep", "--incidence", "10", "--scheduler", address, "--out", str(store), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"calidea sweep: error: --scheduler {address!r}: cannot connect (") \
            and reason in err and "\n" not in err, err
    assert list(tmp_path.iterdir()) == []           # no store, no lock, no temporary folder
    with pytest.raises(ValueError, match=r"^scheduler must be a Dask scheduler address .* got 8786$"):
        sweep({"incidence_deg": [10.0]}, **SETTINGS, scheduler=8786)


def test_cli_runs_merge_with_each_other_and_with_an_in_memory_run(tmp_path):
    """The README's merge of runs of one point: two `calidea spectrum` CSVs of other seeds (their
    command lines differ: refused by the first version of the point check), and an in-memory run
    with a CSV (its 9-digit flat reference: refused at rtol 1e-9 before)."""
    from calidea_mi.cli import main
    args = ["spectrum", "--flat", "--rays", "2000", "--batches", "2", "--bin-nm", "50", "--no-plot", "--quiet"]
    for seed in (1, 2):
        assert main(args + ["--seed", str(seed), "--out", str(tmp_path / f"s{seed}.csv")]) == 0
    a, b = (cm.MeasuredSpectrum.from_csv(tmp_path / f"s{seed}.csv") for seed in (1, 2))
    m = cm.MeasuredSpectrum.merge(a, b)
    assert m.meta["rays"] == 4000 and m.meta["seeds"] == "1 2"
    live = cm.measure(15.0, flat=True, rays=2000, batches=2, bin_width_nm=50.0, seed=3)
    assert cm.MeasuredSpectrum.merge(live, a).meta["seeds"] == "3 1"
    other = cm.measure(15.0, flat=True, rays=2000, batches=2, bin_width_nm=50.0, seed=4, polarization="average")
    with pytest.raises(ValueError, match="measured different points: polarization='stokes' against 'average'"):
        cm.MeasuredSpectrum.merge(a, other)


def test_a_sweep_of_a_given_stack_reads_its_stack_back():
    """The stack attribute is the Stack's own JSON (a raw dataclass dump had been stored, and
    every plot of such a sweep failed: "unknown material type ''")."""
    from calidea_mi.studies.maps import sweep_stack
    stack = cm.Stack.paper(thickness_nm=100.0)
    ds = sweep({"incidence_deg": [0.0, 30.0]}, **SETTINGS, stack=stack)
    back = sweep_stack(ds)
    np.testing.assert_array_equal(back.reflectance([500.0, 600.0], 15.0), stack.reflectance([500.0, 600.0], 15.0))


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(progress="no"), TypeError, "progress must be True or False, got 'no'"),   # read by its truth
    (dict(jit_threads="x"), ValueError, "jit_threads must be a whole number such as 1e6, got 'x'"),  # ignored
])
def test_sweep_run_options_are_checked(kwargs, error, message):
    with pytest.raises(error, match=message):
        sweep({"incidence_deg": [15.0]}, **SETTINGS, **kwargs)


@pytest.mark.parametrize("bad, message", [
    (dict(rays=0), "rays must be >= 4, got 0"),
    (dict(rays=1e15), "rays 1e\\+15 is too many"),
    (dict(engine="fwd"), "engine must be one of 'forward', 'reciprocal', got 'fwd'"),
    (dict(polarization="x"), "polarization must be one of .*got 'x'"),
])
def test_bad_measure_settings_are_refused_before_the_store(tmp_path, bad, message):
    """They were refused by the first point, after the store was made: the corrected rerun was
    then refused as another sweep."""
    store = tmp_path / "sw.zarr"
    with pytest.raises(ValueError, match=r"sweep point \{'incidence_deg': 15.0\}: " + message):
        sweep({"incidence_deg": [15.0]}, store=store, **{**SETTINGS, **bad})
    assert not store.exists()


def test_measure_and_its_checks_take_the_same_arguments():
    import inspect
    from calidea_mi.spectrometer.measure import check_inputs
    a, b = inspect.signature(cm.measure), inspect.signature(check_inputs)
    assert list(a.parameters.values()) == list(b.parameters.values())


def test_a_bin_width_that_does_not_divide_the_range_sweeps():
    """A reviewer found every bin_width_nm not dividing 400 nm refused (the last bin is narrower
    and the check compared every bin with the width)."""
    ds = sweep({"incidence_deg": [10.0]}, rays=256, batches=2, preset="paper", bin_width_nm=30.0)
    assert ds.sizes["wavelength_nm"] == 14 and np.all(np.isfinite(ds.reflectance.values))


def test_an_option_the_engine_does_not_take_is_refused_before_the_store(tmp_path):
    """A reciprocal sweep with max_bounces failed at its first point ("unexpected keyword
    argument"), after its store was made: the corrected command was then refused by it."""
    from calidea_mi.spectrometer.measure import check_inputs
    with pytest.raises(ValueError, match="engine='reciprocal' takes no option 'max_bounces'; its options: max_depth"):
        check_inputs(15.0, engine="reciprocal", rays=64, batches=2, max_bounces=3)
    with pytest.raises(ValueError, match="engine='forward' takes no option 'max_depth'"):
        check_inputs(15.0, rays=64, batches=2, max_depth=3)
    check_inputs(15.0, rays=64, batches=2, max_bounces=3, collapse=1e-4)          # the forward engine's own
    store = tmp_path / "s.zarr"
    with pytest.raises(ValueError, match="takes no option 'max_bounces'"):
        sweep(grid={"incidence_deg": [0.0]}, engine="reciprocal", rays=64, batches=2, max_bounces=3, store=store)
    assert not store.exists()


@pytest.mark.parametrize("option, match", [
    ({"collapse": 2}, r"collapse must be < 1, got 2"),
    ({"max_bounces": 0}, r"max_bounces must be >= 1, got 0"),
    ({"wavelengths_per_bin": 0}, r"wavelengths_per_bin must be >= 1, got 0"),
    ({"illumination": "everywhere"}, r"illumination must be"),
])
def test_a_bad_engine_option_value_is_refused_before_the_store(tmp_path, option, match):
    """``collapse=2`` was checked only by the engine, at a sweep's first point, after its store
    existed (and the store then refused the corrected command). The forward engine's checks
    are one function (check_engine_options) that the sweep, the BRDF table and the engine run."""
    store = tmp_path / "s.zarr"
    with pytest.raises(ValueError, match=match):
        sweep(grid={"incidence_deg": [0.0]}, rays=64, batches=2, store=store, **option)
    assert not store.exists()
    if "illumination" in option:
        return                                            # (a BRDF sets it itself)
    with pytest.raises(ValueError, match=match):
        cm.brdf_table(theta_i_deg=[0.0], phi_i_deg=[0.0], rays=64, batches=2, store=tmp_path / "t.zarr", **option)
    assert not (tmp_path / "t.zarr").exists()


def test_every_engine_option_has_its_check():
    """check_engine_options knows every option the engine takes (a new option without a check
    would reach a store unchecked); ``directions`` is an object the engine checks on use."""
    from calidea_mi.spectrometer.forward import check_engine_options, engine_options
    import inspect
    src = inspect.getsource(check_engine_options)
    missing = [k for k in engine_options() if k != "directions" and f'"{k}"' not in src]
    assert not missing, missing
