"""The BRDF table as a sweep (issue 14): the same BRDF file whatever runs its points (this
process, a spawned pool, a Dask LocalCluster through ``calidea brdf --scheduler``), a killed
build resumes from its Zarr store with only the missing points, and bad ``--workers`` /
``--scheduler`` are refused in one line before anything is made.

Tiny: the paper's 352-triangle cell, 2^10 rays, 30 x 90 deg outgoing bins, 200-nm bins. The
points are the full forward engine's, so equality here is the executors' and the store's.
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

from calidea_mi.multiscale.brdf import brdf
from calidea_mi.multiscale.table import brdf_table, load_brdf_table
from calidea_mi.studies import open_sweep

ROOT = Path(__file__).resolve().parent.parent
THETAS, PHIS = [0.0, 45.0], [0.0, 45.0]
TINY = dict(rays=2 ** 10, batches=2, preset="paper", theta_step_deg=30.0, phi_step_deg=90.0, bin_width_nm=200.0)
CLI_TINY = ["--incidence", "0,45", "--azimuth", "0,45", "--preset", "paper", "--theta-step", "30",
            "--phi-step", "90", "--bin-nm", "200", "--rays", "1024", "--batches", "2", "--quiet"]


@pytest.fixture(scope="module")
def reference(jit):
    """The 2 x 2 table measured in this process, without a store."""
    return brdf_table(THETAS, PHIS, **TINY)


def assert_same_table(ds, ref):
    """The same numbers, grids, seeds and file attributes (not the run's time or command line)."""
    xr.testing.assert_identical(ds.drop_attrs(), ref.drop_attrs())
    for key in ("format", "seed", "triangles_per_cell", "rays_per_incidence", "stack_json", "flat_share"):
        assert ds.attrs.get(key) == ref.attrs.get(key), key


def test_reference_is_a_table_of_distinct_points(reference):
    """Four points, each its own seed, the flat share the mesh's, the error bars finite."""
    assert reference.brdf.shape == (2, 2, 2, 3, 4)
    assert len(np.unique(reference.point_seed.values)) == 4
    assert 0.5 < float(reference.flat_share) < 0.8 and reference.attrs["triangles_per_cell"] == 352
    assert np.all(np.isfinite(reference.brdf_stderr.values))
    # theta_i = 0: phi_i = 0 and 45 are the same incidence, measured with other seeds: not to the bit
    assert not np.array_equal(reference.brdf.values[0, 0], reference.brdf.values[0, 1])


def test_a_pool_into_a_store_gives_the_in_process_table(reference, tmp_path):
    """Two spawned workers, points written to the Zarr store as they finish: the same Dataset;
    a rerun measures nothing and reads the same back; another table's store is refused."""
    store = tmp_path / "t.zarr"
    pooled = brdf_table(THETAS, PHIS, **TINY, workers=2, store=store)
    assert_same_table(pooled, reference)
    assert int(open_sweep(store)["done"].sum()) == 4
    ticks = []
    again = brdf_table(THETAS, PHIS, **TINY, store=store, on_point=lambda *a: ticks.append(a))
    assert ticks == []
    assert_same_table(again, reference)
    with pytest.raises(ValueError, match=r"store .*t\.zarr.* holds another sweep \(differs in: theta_i_deg\)"):
        brdf_table([0.0, 30.0], PHIS, **TINY, store=store)
    # a hemisphere given by its depth is the same lattice (a tester's --depth-um 44 was "another
    # sweep"); another radius is named down to the field
    from calidea_mi.geometry import DimpleLattice
    ticks = []
    brdf_table(THETAS, PHIS, **TINY, store=store, surface=DimpleLattice(depth_um=44.0),
               on_point=lambda *a: ticks.append(a))
    assert ticks == []
    with pytest.raises(ValueError, match=r"differs in: setup\.surface\.radius_um\)"):
        brdf_table(THETAS, PHIS, **TINY, store=store, surface=DimpleLattice(radius_um=40.0))
    # (only the table's id reads d = r as a hemisphere: the lattice keeps its depth when its
    # radius changes)
    assert DimpleLattice(radius_um=40.0, depth_um=40.0).replace(radius_um=42.0).dip_depth_um == 40.0
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "brdf_table.json").write_text("{not json")
    with pytest.raises(ValueError, match="exists and is not a calidea_mi sweep store"):
        brdf_table(THETAS, PHIS, **TINY, store=tmp_path / "other")


def test_cli_on_a_dask_cluster_writes_the_same_file(reference, tmp_path, capsys):
    """``calidea brdf --incidence 0,45 --azimuth 0,45 --scheduler ADDR`` on a two-worker
    LocalCluster (workers spawned with this sys.path: this source tree) writes the same table."""
    from distributed import LocalCluster

    from calidea_mi.cli import main
    out = tmp_path / "t.nc"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert main(["brdf", *CLI_TINY, "--scheduler", cluster.scheduler_address, "--out", str(out)]) == 0
    assert "(4 measured now, 0 already there)" in capsys.readouterr().err
    assert_same_table(load_brdf_table(out), reference)


def test_killed_cli_table_resumes_with_only_the_missing_points(reference, tmp_path, capsys):
    """SIGKILL ``calidea brdf ... --store`` once a point is stored; the rerun measures only the
    others, and the file is the uninterrupted table."""
    from calidea_mi.cli import main
    store, out = tmp_path / "s.zarr", tmp_path / "t.nc"
    cmd = [sys.executable, "-m", "calidea_mi.cli", "brdf", *CLI_TINY, "--store", str(store), "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if (store / "zarr.json").exists() and int(open_sweep(store)["done"].sum()) >= 1:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    before = int(open_sweep(store)["done"].sum())
    assert 1 <= before < 4, f"the table was not caught midway ({before} of 4 points stored)"
    assert not out.exists()
    capsys.readouterr()
    assert main(cmd[3:]) == 0
    assert f"({4 - before} measured now, {before} already there)" in capsys.readouterr().err
    assert_same_table(load_brdf_table(out), reference)


@pytest.mark.parametrize("argv, message", [
    (["--workers", "0"], "--workers must be"),
    (["--workers", "two"], "--workers"),
    (["--scheduler", "tcp://127.0.0.1:9"], "--scheduler 'tcp://127.0.0.1:9': cannot connect"),
    (["--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "not allowed with argument"),
])
def test_cli_refuses_bad_workers_and_scheduler_in_one_line(argv, message, tmp_path, capsys):
    """Bad ``--workers`` / ``--scheduler`` (or both): one line naming the flag, and neither the
    store nor the file is made."""
    from calidea_mi.cli import main
    store, out = tmp_path / "s.zarr", tmp_path / "t.nc"
    assert main(["brdf", *CLI_TINY, *argv, "--store", str(store), "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "warning:" not in line]
    assert len(err) == 1 and message in err[0], err       # (the preset's C4v warning may come first)
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_workers_for_one_incidence(tmp_path, capsys):
    """``--workers`` / ``--scheduler`` run a table's points: with one incidence, one line."""
    from calidea_mi.cli import main
    for flag, value in (("--workers", "2"), ("--scheduler", "tcp://127.0.0.1:9")):
        assert main(["brdf", "--incidence", "10", flag, value, "--out", str(tmp_path / "b.nc"), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"{flag} is for a table" in err, err
    assert list(tmp_path.iterdir()) == []


def test_files_say_which_engine_options_made_them(reference):
    """A tester found that transmission=False (the substrate's light left out of the lobe) left
    no trace in the file: the engine options are now the ``engine_options`` attribute, of a
    table and of one incidence, by every method."""
    import json
    assert json.loads(reference.attrs["engine_options"]) == {"max_bounces": 32}     # (the BRDF's default)
    one = brdf(15.0, 0.0, **TINY, transmission=False, max_bounces=8)
    assert json.loads(one.attrs["engine_options"]) == {"transmission": False, "max_bounces": 8}
    closed = brdf(15.0, 0.0, method="analytic", theta_step_deg=30.0, phi_step_deg=90.0, bin_width_nm=200.0,
                  transmission=False)
    assert json.loads(closed.attrs["engine_options"]) == {"transmission": False, "max_bounces": 32}
    table = brdf_table([15.0], [0.0], **TINY, transmission=False)
    assert json.loads(table.attrs["engine_options"]) == {"transmission": False, "max_bounces": 32}


def test_a_faceted_table_is_warned_and_files_say_their_normals(jit):
    """A tester found the preset's tables far from C4v-symmetric (mirror images at 30 deg: mean
    z^2 836) while the file says C4v and the plugin folds by it: such a table warns, and every
    file says which normals it was measured with."""
    with pytest.warns(UserWarning, match="geometric normals is not C4v-symmetric"):
        table = brdf_table([15.0], [0.0], **TINY)
    assert table.attrs["normals"] == "geometric"
    smooth = brdf(15.0, 0.0, rays=2 ** 10, batches=2, triangles_per_cell=2000, theta_step_deg=30.0,
                  phi_step_deg=90.0, bin_width_nm=200.0)
    assert smooth.attrs["normals"] == "shading"
    import warnings

    from calidea_mi.spectrometer.forward import AccuracyWarning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", AccuracyWarning)     # (a tiny table's bins rest on few paths)
        brdf_table([15.0], [0.0], **{**TINY, "normals": "shading"})


def test_a_table_binned_on_its_own_nodes_loads_and_says_how_many(tmp_path):
    """A reviewer found tables of two nodes a 50-nm bin (the old rule, or wavelengths_per_bin=2)
    refused on load as holding another stack: the check now uses the file's own node count
    (``wavelength_nodes_per_bin``; older files: 2), and a table is checked before it is written."""
    from calidea_mi.multiscale.table import write_brdf
    coarse = dict(TINY, bin_width_nm=50.0)
    for per_bin in (1, 2, None):
        options = {} if per_bin is None else {"wavelengths_per_bin": per_bin}
        table = brdf_table([0.0, 60.0], [0.0], **coarse, **options)
        assert table.attrs["wavelength_nodes_per_bin"] == (per_bin or 10)
        path = write_brdf(table, tmp_path / f"t{per_bin}.nc")
        assert load_brdf_table(path).attrs["wavelength_nodes_per_bin"] == (per_bin or 10)
    old = table.copy()
    old.attrs = {k: v for k, v in table.attrs.items() if k != "wavelength_nodes_per_bin"}   # read as 2
    with pytest.raises(ValueError, match="is not flat_share x the R of its stack_json .* \\(2 wavelength nodes"):
        write_brdf(old, tmp_path / "old.nc")
