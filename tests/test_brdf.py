"""The goniometric BRDF of the dimpled surface (issue 14): the delta lobe's bookkeeping, energy,
C4v symmetry, Helmholtz reciprocity, the file and the table store (its executors: test_brdf_table.py).

Coarse and fast: the paper's 352-triangle cell, 10 x 30 deg outgoing bins, 50-nm wavelength
bins, 2^14..2^16 rays; tolerances from the reported error bars (8..16 independent batches).
"""
import math

import numpy as np
import pytest

from brdf_cells import one_per_cell, remapped
from calidea_mi.geometry import DimpleLattice
from calidea_mi.multiscale import BrdfSetup, brdf
from calidea_mi.multiscale.table import brdf_table, fold_azimuth, load_brdf_table, write_brdf

COARSE = dict(preset="paper", theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=50.0)


@pytest.fixture(scope="module")
def dimpled15(jit):
    return brdf(15.0, 0.0, rays=2 ** 15, batches=8, **COARSE)


def _R_bins(stack, theta_deg, setup: BrdfSetup):
    """The stack's unpolarized R averaged over each wavelength bin (the engine's node rule)."""
    from calidea_mi.spectrometer.forward import gauss_legendre_nodes, nodes_per_bin
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    return (stack.reflectance(nodes, theta_deg) * w).reshape(-1, nodes_per_bin(setup.spectral_bins())).sum(axis=1)


def test_flat_sample_has_only_the_delta_lobe(jit):
    """No dips: every escaping ray is the flat mirror reflection, so the tabulated lobe is
    exactly zero and the delta weight (and the albedo) is R_stack(theta_i)."""
    ds = brdf(30.0, 20.0, rays=2 ** 12, batches=4, flat=True, **{k: v for k, v in COARSE.items() if k != "preset"})
    setup = BrdfSetup(flat=True, **{k: v for k, v in COARSE.items() if k != "preset"})
    R = _R_bins(setup.stack, 30.0, setup)
    assert float(ds.flat_share) == 1.0
    assert np.all(ds.brdf.values == 0.0) and np.all(ds.brdf_stderr.values == 0.0)
    np.testing.assert_allclose(ds.delta_weight.values[0, 0], R, rtol=1e-12)
    np.testing.assert_allclose(ds.albedo.values[0, 0], R, rtol=1e-12)
    # the Monte Carlo's delta bin got every ray, through the response table (its error bound)
    np.testing.assert_allclose(ds.delta_weight_mc.values[0, 0], R, atol=2e-4)


def test_delta_weight_is_the_flat_share_times_R_and_the_mc_agrees(dimpled15):
    """delta_weight = flat share x R_stack; the flat share is the mesh's (an inscribed polygon
    rim: a little above 1 - pi r^2 / a^2); the goniometer's delta bin, the rays it told apart as
    flat-ground mirror paths, carries the same power within its error bars: no dip path is
    taken for a flat one, no flat one is left in the tabulated lobe."""
    ds = dimpled15
    setup = BrdfSetup(**COARSE)
    share = float(ds.flat_share)
    analytic = 1.0 - math.pi * 44.0 ** 2 / 133.0 ** 2
    assert analytic < share < analytic + 0.01
    R = _R_bins(setup.stack, 15.0, setup)
    np.testing.assert_allclose(ds.delta_weight.values[0, 0], share * R, rtol=1e-12)
    mc, err = ds.delta_weight_mc.values[0, 0], ds.delta_weight_mc_stderr.values[0, 0]
    assert np.all(err > 0)
    assert np.all(np.abs(mc - share * R) <= 5 * err + 2e-4 * share)


def test_albedo_equals_the_escaping_power_for_a_grey_surface(jit):
    """A bare substrate (Fresnel: the same R at every wavelength): the band-mean power ledger is
    then the spectral one, so the albedo (exact delta + sum f x projected solid angle) must
    equal the ledger's detected share (every escaping ray is detected) within the delta's
    Monte Carlo error; nothing escapes undetected. (The ledger multiplies band-mean s/p
    averages per hit, so the comparison is exact for ``polarization="average"`` only.)"""
    from calidea_mi import Stack
    ds = brdf(40.0, 0.0, rays=2 ** 14, batches=8, stack=Stack([], substrate=1.56), polarization="average",
              **COARSE)
    albedo = ds.albedo.values[0, 0]
    assert ds.attrs["ledger_missed_detector"] == 0.0
    assert np.ptp(albedo) < 1e-6
    err = float(ds.delta_weight_mc_stderr.values[0, 0, 0])
    assert abs(albedo.mean() - ds.attrs["ledger_detected"]) <= 5 * err + 1e-6
    # the lobe is there (the dips), well resolved
    assert np.all((albedo - ds.delta_weight.values[0, 0]) > 10 * ds.albedo_stderr.values[0, 0])


def test_albedo_equals_an_all_catching_detector(dimpled15, jit):
    """Energy, spectrally: the table's albedo equals the escaping power measured the classic
    way, by the forward engine's aperture detector made large enough to catch every escaping
    ray (a 1e9-um hexagon 1 mm above the cell), with an independent seed."""
    from calidea_mi.spectrometer.forward import ForwardEngine
    from calidea_mi.spectrometer.setup import Detector, Source
    setup = BrdfSetup(**COARSE)
    sample, _, _ = setup.sample()
    det = Detector(polar_deg=0.0, distance_um=1e3, aperture_um=1e9, bins=setup.spectral_bins())
    eng = ForwardEngine(sample, Source(incidence_deg=15.0, azimuth_deg=0.0), det, illumination="cell")
    res = eng.run(2 ** 15, 8, seed=77)
    a, ea = dimpled15.albedo.values[0, 0], dimpled15.albedo_stderr.values[0, 0]
    z = (a - res.values) / np.hypot(ea, res.stderr)
    assert np.all(np.abs(z) < 5), z


#: a smooth lobe (exact vertex normals; the 352 facets of the paper's cell give a lobe of
#: discrete spikes whose bin averages depend on where the bin edges fall)
SMOOTH = dict(triangles_per_cell=4000, theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=50.0,
              components=False)
#: two outgoing bins (i_theta, i_phi) for reciprocity: 20-30 and 40-50 deg, azimuth 0-30 deg
BIN_A, BIN_B = (2, 0), (4, 0)


def _subpoints(it, ip, theta_step=10.0, phi_step=30.0):
    """2 x 2 directions splitting a bin into four parts of equal projected solid angle
    (midpoints in sin^2 theta and phi)."""
    u0, u1 = (math.sin(math.radians(theta_step * k)) ** 2 for k in (it, it + 1))
    thetas = [math.degrees(math.asin(math.sqrt(u0 + a * (u1 - u0)))) for a in (0.25, 0.75)]
    return [(t, phi_step * (ip + b)) for t in thetas for b in (0.25, 0.75)]


@pytest.fixture(scope="module")
def smooth_runs(jit):
    """BRDFs at the four sub-incidences of bins A and B, and at two C4v images of the first."""
    runs = {}
    for k, (t, p) in enumerate(_subpoints(*BIN_A) + _subpoints(*BIN_B)):
        runs[t, p] = brdf(t, p, rays=2 ** 14, batches=8, seed=k, **SMOOTH)
    t, p = _subpoints(*BIN_A)[0]
    for q in (90.0 - p, 90.0 + p):
        runs[t, q] = brdf(t, q, rays=2 ** 14, batches=16, seed=11, **SMOOTH)
    return runs


def _bin_to_bin(runs, source_bin, target_bin):
    """Mean BRDF from bin ``source_bin`` (incidence averaged over its four parts) into
    ``target_bin``, and its standard error (spectra)."""
    it, ip = target_bin
    sel = [runs[d] for d in _subpoints(*source_bin)]
    f = np.mean([r.brdf.values[0, 0, :, it, ip] for r in sel], axis=0)
    e = np.sqrt(np.sum([r.brdf_stderr.values[0, 0, :, it, ip] ** 2 for r in sel], axis=0)) / len(sel)
    return f, e


@pytest.mark.slow
def test_helmholtz_reciprocity_bin_to_bin(smooth_runs):
    """f(i -> o) = f(o -> i), compared consistently for bins: the BRDF averaged over incidences
    in bin A (four equal-projected-solid-angle parts) and outgoing directions in bin B equals
    the same from B into A, within error bars, at every wavelength."""
    f_ab, e_ab = _bin_to_bin(smooth_runs, BIN_A, BIN_B)
    f_ba, e_ba = _bin_to_bin(smooth_runs, BIN_B, BIN_A)
    assert np.all(f_ab > 5 * e_ab)                          # a real signal, well resolved
    z = (f_ab - f_ba) / np.hypot(e_ab, e_ba)
    assert np.all(np.abs(z) < 4), z
    # and the test can tell: the bins' own backscatter differs from the pair's
    f_aa, e_aa = _bin_to_bin(smooth_runs, BIN_A, BIN_A)
    assert np.any(np.abs(f_aa - f_ab) > 5 * np.hypot(e_aa, e_ab))


@pytest.mark.slow
def test_c4v_unfolded_incidences_agree(smooth_runs):
    """The square lattice's C4v symmetry: incidences at phi_i = 82.5 (mirror x = y) and 97.5
    (rotation by 90) give the BRDF of phi_i = 7.5 on the mapped outgoing grid, within error
    bars (band-integrated per well-resolved direction bin; the mesh itself is C4v-symmetric
    only up to its triangulation, well inside them)."""
    t, p = _subpoints(*BIN_A)[0]
    ref_ds = smooth_runs[t, p]
    # band-integrated; the noise is geometric, the same paths at every wavelength, so the
    # errors add linearly over wavelength (not in quadrature)
    ref = ref_ds.brdf.values[0, 0].sum(axis=0)
    ref_err = ref_ds.brdf_stderr.values[0, 0].sum(axis=0)
    for q in (90.0 - p, 90.0 + p):
        assert float(fold_azimuth(q)[0]) == p
        f, e = remapped(ref_ds, smooth_runs[t, q], q)
        f, e = f.sum(axis=0), e.sum(axis=0)
        # bins reached by few rays per batch have skewed, unreliable error bars: compare the
        # well-resolved ones (relative error below 20 %)
        ok = (ref > 5 * ref_err) & (f > 5 * e) & one_per_cell(ref_ds.phi_o_cell_bins.values, f.shape[-1])
        z = (f - ref)[ok] / np.hypot(ref_err, e)[ok]
        assert ok.sum() >= 20
        assert np.max(np.abs(z)) < 5, (q, np.max(np.abs(z)))
        assert np.mean(z ** 2) < 2.0, (q, np.mean(z ** 2))


def test_file_round_trip_and_refusals(dimpled15, tmp_path):
    """The file holds the documented variables and dims and reads back equal; a file of another
    format, wrong dims or a wrong grid is refused with one line; nothing is overwritten."""
    p = write_brdf(dimpled15, tmp_path / "b.nc")
    back = load_brdf_table(p)
    for v in ("brdf", "brdf_stderr", "delta_weight", "albedo", "albedo_stderr", "flat_share"):
        np.testing.assert_array_equal(back[v].values, dimpled15[v].values)
    assert back.attrs["format"] == "calidea_mi.brdf/1" and back.attrs["symmetry"] == "C4v"
    assert back.brdf.dims == ("theta_i_deg", "phi_i_deg", "wavelength_nm", "theta_o_deg", "phi_o_deg")
    with pytest.raises(ValueError, match="exists"):
        write_brdf(dimpled15, p)
    with pytest.raises(ValueError, match="must end in .nc"):
        write_brdf(dimpled15, tmp_path / "b.h5")
    bad = dimpled15.copy()
    bad.attrs["format"] = "other/1"
    bad.to_netcdf(tmp_path / "bad.nc", engine="h5netcdf")
    with pytest.raises(ValueError, match="format 'other/1'"):
        load_brdf_table(tmp_path / "bad.nc")
    swapped = dimpled15.copy()
    swapped["brdf"] = dimpled15.brdf.transpose("theta_i_deg", "phi_i_deg", "wavelength_nm", "phi_o_deg", "theta_o_deg")
    swapped.to_netcdf(tmp_path / "swapped.nc", engine="h5netcdf")
    with pytest.raises(ValueError, match="brdf has dims"):
        load_brdf_table(tmp_path / "swapped.nc")
    z = write_brdf(dimpled15, tmp_path / "b.zarr")
    np.testing.assert_array_equal(load_brdf_table(z).brdf.values, dimpled15.brdf.values)


def test_table_store_resumes_and_refuses_another_table(tmp_path, jit, monkeypatch):
    """A table over (theta_i, phi_i) built into a store: a rerun measures nothing again and
    returns the same numbers; the points' seeds differ; another table's store is refused."""
    import calidea_mi.multiscale.table as table
    kw = dict(rays=2 ** 10, batches=2, theta_step_deg=30.0, phi_step_deg=90.0, bin_width_nm=200.0,
              preset="paper", store=tmp_path / "st")
    ds = brdf_table([45.0], [0.0, 45.0], **kw)
    assert ds.brdf.shape == (1, 2, 2, 3, 4)
    assert len(np.unique(ds.point_seed.values)) == 2
    calls = []
    monkeypatch.setattr(table, "brdf", lambda *a, **k: calls.append(a))
    again = brdf_table([45.0], [0.0, 45.0], **kw)
    assert calls == []
    np.testing.assert_array_equal(again.brdf.values, ds.brdf.values)
    with pytest.raises(ValueError, match="holds another sweep"):
        brdf_table([0.0, 30.0], [0.0], **kw)
    with pytest.raises(ValueError, match=r"phi_i_deg must be finite values in \[0, 45\], got 60 \(the lattice's "
                                         r"symmetry folds them to 30: measure those"):   # (the CLI said; the API not)
        brdf_table([10.0], [60.0], **{**kw, "store": None})
    # the store is not the file (a tester's info on it said "flat_share has dims ...")
    # (complete: "rerun the same command to finish it" read as if points were missing)
    with pytest.raises(ValueError, match="/st': is a BRDF table's store of points .*command \\(all its points are "
                                         "done\\) to write it, and its --out is the file"):
        load_brdf_table(tmp_path / "st")


@pytest.mark.parametrize("phi, folded, sign, shift", [
    (10.0, 10.0, 1, 0), (80.0, 10.0, -1, 90), (100.0, 10.0, 1, 270), (190.0, 10.0, 1, 180),
    (350.0, 10.0, -1, 0), (-30.0, 30.0, -1, 0), (45.0, 45.0, 1, 0), (135.0, 45.0, 1, 270), (260.0, 10.0, -1, 270)])
def test_fold_azimuth(phi, folded, sign, shift):
    """fold_azimuth gives a C4v operation (phi -> sign phi + shift) landing in [0, 45]."""
    f, s, t = fold_azimuth(phi)
    assert (float(f), float(s), float(t)) == (folded, sign, shift)


def test_cli_brdf_writes_the_file_and_the_picture_and_refuses_bad_input(tmp_path, jit, capsys):
    """``calidea brdf``: one incidence -> a valid BRDF file + a PNG beside it; a second run
    does not overwrite them; bad flags get one line naming the flag, before any work."""
    from calidea_mi.cli import main
    out = tmp_path / "b.nc"
    fast = ["--preset", "paper", "--theta-step", "15", "--phi-step", "45", "--bin-nm", "100",
            "--rays", "4096", "--batches", "2", "--quiet"]
    assert main(["brdf", "--incidence", "20", "--azimuth", "30", "--out", str(out)] + fast) == 0
    ds = load_brdf_table(out)
    assert ds.theta_i_deg.values.tolist() == [20.0] and ds.phi_i_deg.values.tolist() == [30.0]
    assert ds.sizes["theta_o_deg"] == 6 and ds.sizes["phi_o_deg"] == 8
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    for argv, flag in ((["--out", str(out)], "--out"), (["--out", str(tmp_path / "x.csv")], "--out"),
                       (["--theta-step", "7", "--out", str(tmp_path / "y.nc")], "--theta-step"),
                       (["--incidence", "10", "20", "--azimuth", "60", "--out", str(tmp_path / "t.nc")], "--azimuth"),
                       (["--incidence", "95", "--out", str(tmp_path / "z.nc")], "--incidence")):
        assert main(["brdf"] + fast + argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and flag in err, err
    assert not (tmp_path / "y.nc").exists() and not (tmp_path / "t.nc").exists()


def test_write_refuses_what_the_reader_refuses(dimpled15, tmp_path):
    """write_brdf checks the file's contract before writing (a writer must not produce a file
    load_brdf_table refuses): an incidence azimuth outside [0, 45], a missing variable; the
    reader refuses NaN or negative lobes (a render would be poisoned), and so does the writer."""
    outside = dimpled15.assign_coords(phi_i_deg=[100.0])
    with pytest.raises(ValueError, match=r"phi_i_deg must lie in \[0, 45\]"):
        write_brdf(outside, tmp_path / "phi.nc")
    with pytest.raises(ValueError, match="lacks the variable.*brdf_stderr"):
        write_brdf(dimpled15.drop_vars("brdf_stderr"), tmp_path / "nostd.nc")
    for value, what in ((np.nan, "NaN or infinite"), (-1.0, "negative")):
        bad = dimpled15.copy(deep=True)
        bad["brdf"].values[0, 0, 0, 0, 0] = value
        with pytest.raises(ValueError, match=f"brdf must be finite and >= 0: it has .*{what}"):
            write_brdf(bad, tmp_path / "bad.nc")
        bad.to_netcdf(tmp_path / "bad.nc", engine="h5netcdf")
        with pytest.raises(ValueError, match=f"brdf must be finite and >= 0: it has .*{what}"):
            load_brdf_table(tmp_path / "bad.nc")
        (tmp_path / "bad.nc").unlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.parametrize("azimuth, folded", [("400", "40"), ("-10", "10"), ("50", "40")])
def test_cli_brdf_refuses_an_azimuth_outside_the_c4v_domain(tmp_path, capsys, azimuth, folded):
    """One incidence too: the file holds phi_i in [0, 45], so ``--azimuth 400`` is refused
    before any work, in one line naming the flag, the value and the folded azimuth to use."""
    from calidea_mi.cli import main
    out = tmp_path / "b.nc"
    assert main(["brdf", "--incidence", "20", "--azimuth", azimuth, "--rays", "64", "--quiet",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--azimuth" in err and azimuth in err, err
    assert f"measure {folded} instead" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kwargs, message", [
    (dict(rays=0), "rays must be >= 8, got 0"), (dict(rays=1, batches=2), "rays must be >= 2, got 1"), (dict(batches=1), "batches must be >= 2, got 1"),
    (dict(seed=-1), "seed must be >= 0, got -1"), (dict(setup="paper"), "setup must be a BrdfSetup, got str"),
    (dict(flat="no"), "flat must be True or False, got 'no'"), (dict(preset="papr"), "preset must be one of 'paper'"),
    (dict(wavelength_min_nm="a"), "wavelength_min_nm must be a finite number, got 'a'"),
    (dict(wavelength_max_nm=300.0), "wavelength_max_nm must be > 380, got 300"),
    (dict(incidence_deg=90.0), r"incidence_deg must be < 90, got 90"),
    (dict(frobnicate=3), "unknown or fixed option 'frobnicate'"),
    (dict(illumination="source"), "unknown or fixed option 'illumination'"),
    (dict(surface=DimpleLattice(133.0, 44.0, 0.03)), "dips 0.03 um deep .* are too shallow"),
    # ignored: the preset's 352 triangles were measured; a flat sample has no mesh
    (dict(preset="paper", triangles_per_cell=500), "preset='paper' fixes the mesh: drop triangles_per_cell=500"),
    (dict(flat=True, preset="paper"), "preset='paper': a flat sample has no mesh"),
    (dict(flat=True, triangles_per_cell=500), "triangles_per_cell=500: a flat sample has no mesh")])
def test_brdf_refuses_bad_arguments_before_any_work(kwargs, message, monkeypatch):
    """cm.brdf checks its arguments up front, one line naming the parameter and the value:
    before, rays / batches / seed were checked only by the engine after the mesh was built
    (``batches=1`` even ran, giving NaN error bars), ``flat="no"`` measured the flat stack and
    ``setup="paper"`` failed with an AttributeError, an unknown keyword failed in the engine
    after the mesh was built. No work starts (the mesh is never built)."""
    import importlib
    module = importlib.import_module("calidea_mi.multiscale.brdf")
    monkeypatch.setattr(module, "_measure", lambda *a, **k: pytest.fail("work started"))
    kwargs = {"rays": 2 ** 10, **kwargs}
    with pytest.raises((ValueError, TypeError), match=message):
        brdf(**kwargs)


def test_brdf_refuses_bins_whose_spectra_would_not_fit_in_memory(monkeypatch):
    """0.25-deg outgoing bins at 1 nm ask ~74 GiB of per-batch spectra: before, the process was
    killed for memory (exit 137) after the mesh was built; now one line before any work. A
    machine with 1 GiB refuses 1-deg bins (measured peak 2.3 GiB) and takes the default 2-deg
    ones (0.8 GiB)."""
    import importlib
    module = importlib.import_module("calidea_mi.multiscale.brdf")
    resources = importlib.import_module("calidea_mi.resources")
    monkeypatch.setattr(module, "_measure", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(ValueError, match=r"theta_step_deg 0.25 and phi_step_deg 0.25 with bin_width_nm 1 give "
                                         r"518401 outgoing bins x 800 wavelength nodes"):
        brdf(rays=2 ** 10, theta_step_deg=0.25, phi_step_deg=0.25, bin_width_nm=1.0)
    monkeypatch.setattr(resources, "physical_memory_bytes", lambda: 2 ** 30)
    with pytest.raises(ValueError, match="of this machine's 1 GiB"):
        module.check_memory(BrdfSetup(theta_step_deg=1.0, phi_step_deg=1.0), 8)
    module.check_memory(BrdfSetup(), 8)


def test_load_refuses_folders_truncated_and_foreign_files_in_one_line(dimpled15, tmp_path):
    """load_brdf_table: a folder that is not a .zarr store (h5py's message ran over several
    lines), a .zarr name that is a file, a truncated file, an empty one, another NetCDF, no
    path at all: each one line naming the file (or the parameter)."""
    import xarray as xr
    good = write_brdf(dimpled15, tmp_path / "b.nc")
    data = good.read_bytes()
    (tmp_path / "cut.nc").write_bytes(data[: len(data) // 2])
    (tmp_path / "empty.nc").write_bytes(b"")
    (tmp_path / "file.zarr").write_text("x")
    (tmp_path / "folder.nc").mkdir()
    xr.Dataset({"a": ("x", np.arange(3.0))}).to_netcdf(tmp_path / "other.nc", engine="h5netcdf")
    for name, what in (("folder.nc", "not a BRDF file"), ("file.zarr", "not a BRDF file"),
                       ("cut.nc", "not a readable BRDF file"), ("empty.nc", "not a readable BRDF file"),
                       ("other.nc", "format None")):
        with pytest.raises(ValueError, match=what) as e:
            load_brdf_table(tmp_path / name)
        assert len(str(e.value).splitlines()) == 1 and name in str(e.value), str(e.value)
    with pytest.raises(TypeError, match="path must be a BRDF file name"):
        load_brdf_table(None)


def test_cli_brdf_leaves_nothing_when_the_plot_fails(tmp_path, jit, capsys, monkeypatch):
    """The file and its PNG are written both or neither: a plot that fails (here: made to)
    leaves no BRDF file behind (before, the .nc was already written, and a rerun was refused
    because it existed), and the error is one line."""
    import calidea_mi.multiscale.plot as plot
    from calidea_mi.cli import main

    def broken(ds, path, title=None):
        raise RuntimeError("matplotlib failed")
    monkeypatch.setattr(plot, "plot_hemisphere", broken)
    out = tmp_path / "b.nc"
    fast = ["--preset", "paper", "--theta-step", "30", "--phi-step", "90", "--bin-nm", "200",
            "--rays", "1024", "--batches", "2", "--quiet"]
    assert main(["brdf", "--incidence", "20", "--out", str(out)] + fast) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "matplotlib failed" in err, err
    assert list(tmp_path.iterdir()) == []


def test_cli_brdf_interrupted_says_partial_and_exits_130(tmp_path, jit, capsys, monkeypatch):
    """Ctrl-C during a measurement: the engine returns the batches it finished (``partial``);
    the CLI writes them, says so on its summary line and exits 130, as ``calidea spectrum`` does
    (it said nothing and exited 0)."""
    import calidea_mi.multiscale as multiscale
    from calidea_mi.cli import main
    measure = multiscale.brdf

    def interrupted(*args, **kwargs):
        ds = measure(*args, **kwargs)
        ds.attrs["partial"] = 1
        return ds
    monkeypatch.setattr(multiscale, "brdf", interrupted)
    out = tmp_path / "b.nc"
    fast = ["--preset", "paper", "--theta-step", "30", "--phi-step", "90", "--bin-nm", "200",
            "--rays", "1024", "--batches", "2", "--quiet", "--no-plot"]
    assert main(["brdf", "--incidence", "20", "--out", str(out)] + fast) == 130
    err = capsys.readouterr().err
    assert f"wrote {out} (PARTIAL: interrupted, 1024 rays)" in err and out.exists(), err


@pytest.mark.parametrize("theta_step, phi_step", [(2.0, 2.0), (10.0, 30.0), (30.0, 90.0)])
def test_projected_solid_angle_is_the_integral_of_cos_theta(theta_step, phi_step):
    """A bin's projected solid angle is the integral of cos(theta) sin(theta) dtheta dphi over
    it (midpoint rule, independent of the closed form); the hemisphere's adds up to pi."""
    from calidea_mi.multiscale import HemisphereBins
    bins = HemisphereBins(theta_step, phi_step)
    psa = bins.projected_solid_angle()
    n = 2000
    for i in (0, bins.n_theta // 2, bins.n_theta - 1):
        t0, t1 = np.radians(bins.theta_edges_deg[i:i + 2])
        t = t0 + (np.arange(n) + 0.5) * (t1 - t0) / n
        integral = np.sum(np.cos(t) * np.sin(t)) * (t1 - t0) / n * math.radians(phi_step)
        np.testing.assert_allclose(psa[i], integral, rtol=1e-5)
    assert psa.shape == (bins.n_theta, bins.n_phi)
    assert abs(psa.sum() - math.pi) < 1e-12


def _divisors(n):
    return [k for k in range(1, n + 1) if n % k == 0]


@pytest.mark.parametrize("theta_step, phi_step", [(2.0, 2.0), (10.0, 30.0), (5.0, 10.0), (1.0, 3.0), (2.0, 2.4),
                                                  (2.0, 1.0), (10.0, 1.0), (90.0, 30.0)])
def test_phi_cells_are_no_wider_than_the_finer_step_and_the_mirrors_map_them_onto_cells(theta_step, phi_step):
    """Each row's cell is the most azimuth bins whose arc at the row's middle fits in the finer
    of the theta step and the azimuth step (or one bin, wider or not), among those that tile a
    quadrant; the square lattice's mirrors (phi -> -phi, phi -> 90 - phi) and its quarter turn
    map every cell onto one cell (so C4v-equivalent entries of a table stay equal). A step that
    does not divide 90 deg gets no cells; an azimuth grid finer than the theta grid keeps its
    bins near the horizon (a reviewer: 2 x 1 deg had pooled 2 bins even there)."""
    from calidea_mi.multiscale import HemisphereBins
    bins = HemisphereBins(theta_step, phi_step)
    cells = bins.phi_cells()
    per_quadrant = 90.0 / phi_step
    if abs(per_quadrant - round(per_quadrant)) > 1e-9:
        assert np.all(cells == 1)
        return
    q, n = int(round(per_quadrant)), bins.n_phi
    arc = lambda k, t: k * math.radians(phi_step) * math.sin(math.radians(t))  # noqa: E731
    for k, t in zip(cells, bins.theta_deg):
        widest = math.radians(min(theta_step, phi_step))
        assert q % k == 0 and (k == 1 or arc(k, t) <= widest * (1 + 1e-9))
        bigger = [d for d in _divisors(q) if d > k]
        assert not bigger or arc(bigger[0], t) > widest
        label = np.arange(n) // k
        for image in (n - 1 - np.arange(n), (q - 1 - np.arange(n)) % n, (np.arange(n) + q) % n):
            for c in range(n // k):
                assert len(set(label[image[label == c]])) == 1
    assert cells[-1] == 1                                   # the horizon does not pool
    assert cells[0] > 1 or bins.n_theta == 1                # the polar row does (unless it is the hemisphere)
    if (theta_step, phi_step) == (2.0, 2.0):
        assert list(cells[:11]) == [45, 15, 9, 5, 5, 5, 3, 3, 3, 3, 1] and np.all(cells[10:] == 1)


def test_pooled_bins_hold_their_cells_mean_and_keep_each_rows_power():
    from calidea_mi.multiscale import HemisphereBins
    bins = HemisphereBins(10.0, 30.0)
    x = np.random.default_rng(1).random((3, bins.n_theta, bins.n_phi))
    mean, total = bins.pooled(x), bins.pooled(x, total=True)
    np.testing.assert_allclose(mean.sum(axis=-1), x.sum(axis=-1), rtol=1e-12)
    for i, k in enumerate(bins.phi_cells()):
        cells = x[:, i].reshape(3, -1, k)
        np.testing.assert_allclose(mean[:, i].reshape(3, -1, k), np.broadcast_to(cells.mean(-1, keepdims=True),
                                                                                   cells.shape), rtol=1e-12)
        np.testing.assert_allclose(total[:, i], k * mean[:, i], rtol=1e-12)
    assert bins.phi_cells()[0] == 3          # (10 x 30 deg: the polar row's 12 bins make 4 cells)
    inplace = x.copy()
    assert bins.pooled(inplace, out=inplace) is inplace
    np.testing.assert_array_equal(inplace, mean)


def test_polar_bins_rest_on_their_cells_paths(jit):
    """At 2 x 2 deg a polar bin spans 0.03 deg of arc. A Monte Carlo bin holds its cell's mean,
    so in the polar row every bin is lit and its relative error bar is no worse than at 25
    deg, where each bin is its own cell and f is alike (a polar bin alone would be 6.7x worse,
    and mostly 0 +- 0); the file's ``paths`` count the cell's paths. (The closed form pools
    alike: test_brdf_analytic compares the two per bin, cells included.)"""
    kw = dict(theta_step_deg=2.0, phi_step_deg=2.0, bin_width_nm=100.0, transmission=False)
    mc = brdf(15.0, 0.0, rays=2 ** 16, batches=8, seed=5, **kw)
    assert list(mc.phi_o_cell_bins.values[:3]) == [45, 15, 9]
    f, e = mc.brdf.values[0, 0], mc.brdf_stderr.values[0, 0]
    rel = lambda row: np.median(e[:, row] / f[:, row])  # noqa: E731
    assert (f[:, 0] > 0).all() and rel(0) < rel(12), (rel(0), rel(12))     # (25 deg: single bins)
    polar = mc.paths.values[0, 0, 0].reshape(4, 45)
    assert np.all(polar == polar[:, :1]) and polar.min() > 0         # one count per cell, all seen


def test_a_repeated_incidence_is_refused_not_dropped(tmp_path, capsys):
    """``--incidence 10 10`` (or brdf_table([10, 10])) used to be merged silently into one
    point, and the table then had no PNG: a repeated value is refused, naming it and the flag."""
    from calidea_mi.cli import main
    with pytest.raises(ValueError, match="theta_i_deg repeats 10: give each incidence once"):
        brdf_table([10.0, 20.0, 10.0], rays=64, batches=2)
    with pytest.raises(ValueError, match=r"theta_i_deg must be finite values in \[0, 90\), got \[\] \(no values\)$"):
        brdf_table([], [0.0])                                       # said "..., got " (blank)
    assert main(["brdf", "--incidence", "10", "10", "--rays", "64", "--quiet", "--out", str(tmp_path / "t.nc")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--incidence repeats 10" in err, err
    assert list(tmp_path.iterdir()) == []


def test_a_folder_that_is_not_a_table_store_is_refused_in_one_line(tmp_path, monkeypatch):
    """A store folder holding something else (a damaged record, another tool's files) is refused
    naming the store, and nothing is measured or written there."""
    import calidea_mi.multiscale.table as table
    monkeypatch.setattr(table, "brdf", lambda *a, **k: pytest.fail("measured"))
    for text in ("{not json", "[1, 2]"):
        store = tmp_path / f"st{len(text)}"
        store.mkdir()
        (store / "zarr.json").write_text(text)
        with pytest.raises(ValueError, match=r"store .*st\d+.* exists and is not a calidea_mi sweep store"):
            brdf_table([10.0, 20.0], rays=64, batches=2, store=store)
        assert [p.name for p in store.iterdir()] == ["zarr.json"]


def test_cli_brdf_refuses_a_store_that_is_the_output(tmp_path, capsys):
    """``--store t.zarr --out t.zarr`` created the store folder at --out's path, then refused
    with "being written by another run" (the run's own lock on --out) and left the empty
    folder behind: now one line saying the two are the same path, and nothing created."""
    from calidea_mi.cli import main
    same = str(tmp_path / "t.zarr")
    assert main(["brdf", "--incidence", "10", "20", "--rays", "64", "--quiet", "--store", same, "--out", same]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--store and --out are the same path" in err, err
    assert list(tmp_path.iterdir()) == []


def test_paths_count_every_detected_path_in_its_batch_and_bin(jit):
    """Batches traced together in one chunk (their bins carry the batch and the flat stratum)
    count their paths as each batch traced alone does, bin by bin; a Monte Carlo file's
    ``paths`` is nonzero exactly where its lobe is: a bin with light saw paths, one without saw
    none (0 +- 0 there is 'nothing seen')."""
    from calidea_mi.multiscale.brdf import engine_for
    from calidea_mi.variants import require_jit_variant, use_variant
    setup = BrdfSetup(**COARSE)
    with use_variant(require_jit_variant()):
        engine, _, _ = engine_for(15.0, 0.0, setup, {})
        assert engine.flat_control is not None             # two strata ride along in the bins
        together = engine.run_binned(2 ** 12, 4, 3)
        alone = [engine._batches(2 ** 10, [3 * 1000003 + b + 1], None)[1] for b in range(4)]
    assert together.paths.shape == (4, len(setup.directions) + 1)
    np.testing.assert_array_equal(together.paths, np.concatenate([a[0] for a in alone]))
    np.testing.assert_allclose(together.path_weights, np.concatenate([a[1] for a in alone]), rtol=1e-12)
    assert len(np.unique(together.paths.sum(axis=1))) > 1       # the batches differ
    ds = brdf(15.0, 0.0, rays=2 ** 12, batches=4, seed=3, **COARSE)
    paths = ds.paths.values[0, 0]
    assert ds.paths.dims == ("theta_i_deg", "phi_i_deg", "theta_o_deg", "phi_o_deg")
    lit = (ds.brdf.values[0, 0] > 0).any(axis=0)
    assert lit.any() and (~lit).any()
    np.testing.assert_array_equal(paths > 0, lit)


def test_effective_paths_count_by_weight():
    """Equal weights count as many as they are; one heavy path among light ones counts ~one."""
    from calidea_mi.spectrometer.forward import effective_paths

    class Run:       # (batch, sum w / sum w^2, bin): bins 0 and 1 ten paths of weight 1 over two
        # batches (5 + 5); bin 2 one of weight 10 and nine of 0.01 (5 + 4); bin 3 none
        path_weights = np.array([[[5.0, 5.0, 10.05, 0.0], [5.0, 5.0, 100.0005, 0.0]],
                                 [[5.0, 5.0, 0.04, 0.0], [5.0, 5.0, 0.0004, 0.0]]])
    eff = effective_paths(Run.path_weights.sum(axis=0))
    np.testing.assert_allclose(eff[:2], 10.0)
    assert 1.0 < eff[2] < 1.02 and eff[3] == 0.0


def test_hybrid_paths_are_its_substrate_paths(jit):
    """A hybrid file counts its Monte Carlo part's paths, those through the substrate: a bin
    without any holds the closed form's lobe alone."""
    kw = dict(theta_step_deg=5.0, phi_step_deg=10.0, bin_width_nm=100.0, triangles_per_cell=2000)
    hyb = brdf(15.0, 0.0, method="hybrid", rays=2 ** 13, batches=4, seed=2, **kw)
    paths = hyb.paths.values[0, 0]
    closed = brdf(15.0, 0.0, method="analytic", transmission=False, **kw)
    assert "paths" not in closed
    substrate = hyb.brdf.values[0, 0] - closed.brdf.values[0, 0]
    assert paths.sum() > 0
    assert (paths == 0).any()
    np.testing.assert_allclose(substrate[:, paths == 0], 0.0, atol=1e-6)
    assert np.abs(substrate[:, paths > 0]).max() > 1e-3


def test_few_paths_warn_where_one_path_matters():
    """The rule for unreliable error bars, bin by bin: above 1 % of the peak, fewer than 10
    paths, and one path (the bin's own mean, or with none the run's mean path) moving f by more
    than 1 %."""
    from calidea_mi.multiscale.brdf import check_paths
    from calidea_mi.multiscale.goniometer import HemisphereBins
    from calidea_mi.spectrometer.forward import AccuracyWarning
    psa = HemisphereBins(90.0, 72.0)            # one row of 5 bins, each its own cell (72 does not divide 90)
    f = np.array([[[1.0, 1.0, 1.0, 1.0, 0.005]]])             # the last bin: below 1 % of the peak
    paths = np.array([[3, 12, 0, 3, 1]])
    mc = np.array([[[1.0, 1.0, 0.0, 0.001, 0.005]]])           # bin 3: its 3 paths make 1e-3 of f
    # the run's mean path: (sum mc x psa) / paths -> f of 2.006 / 19 = 0.106 in a bin (equal bins)
    with pytest.warns(AccuracyWarning, match="2 .wavelength, direction. bins above 1% of the peak"):
        assert check_paths(f, mc, paths, psa, 15.0, 0.0, 100) == 2      # bins 0 (3 paths) and 2 (none)
    many = paths + 10
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_paths(f, mc, many, psa, 15.0, 0.0, 100) == 0
        # a path that moves the empty bin by under 1 %: a closed form's bin the Monte Carlo barely reaches
        assert check_paths(f, np.array([[[0.0, 0.0, 0.0, 0.0, 0.0]]]) + [[[1e-4, 0, 0, 0, 0]]],
                           np.array([[12, 12, 0, 12, 12]]), psa, 15.0, 0.0, 100) == 0


def test_a_file_with_bad_paths_is_refused(dimpled15, tmp_path):
    """``paths`` round-trips through the file; negative or fractional counts are refused."""
    back = load_brdf_table(write_brdf(dimpled15, tmp_path / "b.nc"))
    np.testing.assert_array_equal(back.paths.values, dimpled15.paths.values)
    for bad_values, name in ((dimpled15.paths.values - 10 ** 6, "neg"), (dimpled15.paths.values + 0.5, "frac")):
        bad = dimpled15.copy()
        bad["paths"] = (dimpled15.paths.dims, bad_values)
        with pytest.raises(ValueError, match="paths must be whole numbers >= 0"):
            write_brdf(bad, tmp_path / f"{name}.nc")


def test_a_file_with_bad_cells_is_refused(dimpled15, tmp_path):
    """``phi_o_cell_bins`` round-trips; cells that do not tile a quadrant, or are below 1, are
    refused (a reader could not tell which bins share a value, or the C4v fold would mix cells)."""
    back = load_brdf_table(write_brdf(dimpled15, tmp_path / "b.nc"))
    np.testing.assert_array_equal(back.phi_o_cell_bins.values, dimpled15.phi_o_cell_bins.values)
    assert dimpled15.phi_o_cell_bins.values[0] == 3
    for bad_values, name in (([5] + [1] * 8, "five"), ([0] * 9, "zero"), ([4] + [1] * 8, "four")):
        # (4 divides the 12 azimuth bins, but cells of 4 are not mapped onto cells by phi -> 90 - phi)
        bad = dimpled15.assign_coords(phi_o_cell_bins=("theta_o_deg", np.array(bad_values, dtype=np.int32)))
        with pytest.raises(ValueError,
                           match="phi_o_cell_bins must be whole numbers >= 1 that tile a 90-deg sector's 3"):
            write_brdf(bad, tmp_path / f"{name}.nc")


def test_a_table_warns_once_for_all_its_points_and_an_old_store_is_named(tmp_path, jit):
    """A table's points do not each warn of bins on too few paths: the table warns once, with
    their count; a store begun before tables counted paths is refused as an older version's,
    not as 'another sweep' (the same call would have been told to rerun the same sweep)."""
    import json
    import warnings

    import zarr

    from calidea_mi.spectrometer.forward import AccuracyWarning
    kw = dict(rays=2 ** 10, batches=2, theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=200.0,
              preset="paper", store=tmp_path / "st")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        brdf_table([0.0, 30.0, 60.0], [0.0], **kw)
    few = [str(w.message) for w in caught if issubclass(w.category, AccuracyWarning) and "rest on fewer" in str(w.message)]
    assert len(few) == 1 and few[0].startswith("BRDF table: at ") and "of 3 incidences" in few[0]
    group = zarr.open_group(str(tmp_path / "st"), mode="r+")
    old = json.loads(group.attrs["sweep_definition"])
    for key, says in (("phi_cells", "pooled the azimuth bins near the pole"), ("paths", "counted")):
        del old[key]          # (a store begun before its points were pooled holds single bins)
        group.attrs["sweep_definition"] = json.dumps(old, sort_keys=True)
        group.attrs["sweep_id"] = "0" * 32
        with pytest.raises(ValueError, match=f"begun by an older calidea_mi, before BRDF tables {says}"):
            brdf_table([0.0, 30.0, 60.0], [0.0], **kw)


def test_error_bars_are_never_below_one_paths_share():
    """A tester's find: 3 paths in each of 8 quasi-random batches gave a bin 0.00254 +- 4.5e-6
    (truth 0.00279): the floor raises such a bar to one path's share of the mean, leaves bars
    already above it, and bins without paths (nothing to floor) alone."""
    from calidea_mi.multiscale.brdf import floor_by_paths
    mean = np.array([[[0.00254, 1.0, 0.0, 2.0]]])
    err = np.array([[[4.5e-6, 0.2, 0.0, 1e-9]]], dtype=np.float32)
    out = floor_by_paths({"brdf": (mean, err)}, np.array([[24.0, 24.0, 0.0, 0.0]]))["brdf"]
    np.testing.assert_allclose(out[1][0, 0], [0.00254 / 24, 0.2, 0.0, 1e-9], rtol=1e-6)
    assert out[1].dtype == np.float32 and out[0] is mean


def test_light_cut_at_max_bounces_is_checked_per_wavelength(jit):
    """A tester's find: a mirror of R > 0.99998 in its stop band lost 2e-3 of the power at
    470 nm to max_bounces=16 (the albedo 4-12 errors low) while the ledger's band means
    booked 1.3e-4, below the error bars: no warning. The goniometer now weighs the cut rays
    per wavelength: 16 warns, naming the wavelength, and 64 (which moves the albedo up by
    more than its error bars) does not."""
    import warnings

    from calidea_mi.optics import Stack
    from calidea_mi.spectrometer.forward import AccuracyWarning
    mirror = Stack.periodic([(2.4, 55.0), (1.46, 90.0)], 15, 1.0, 1.5)
    kw = dict(rays=2 ** 14, batches=4, theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=20.0,
              wavelength_min_nm=460.0, wavelength_max_nm=580.0, stack=mirror)
    with pytest.warns(AccuracyWarning, match=r"cut at max_bounces=16 carried .* at 4[67]\d"):
        short = brdf(0.0, 0.0, max_bounces=16, **kw)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        long = brdf(0.0, 0.0, max_bounces=64, **kw)
    assert not [w for w in caught if "cut at max_bounces" in str(w.message)]
    gain = long.albedo.values[0, 0] - short.albedo.values[0, 0]
    assert np.max(gain / np.hypot(long.albedo_stderr.values[0, 0], short.albedo_stderr.values[0, 0])) > 3


def test_a_monte_carlo_brdf_follows_paths_to_its_own_default_length(jit):
    """The BRDF's default max_bounces (32: the engine's 16 cut 1.3e-4 of the paper's power near
    395 nm, 3.7 albedo errors) is what runs and what the file records, by every method."""
    import json

    from calidea_mi.multiscale.brdf import MAX_BOUNCES
    ds = brdf(15.0, 0.0, rays=2 ** 10, batches=2, **COARSE)
    assert MAX_BOUNCES == 32 and json.loads(ds.attrs["engine_options"]) == {"max_bounces": 32}
    given = brdf(15.0, 0.0, rays=2 ** 10, batches=2, max_bounces=16, **COARSE)
    assert json.loads(given.attrs["engine_options"]) == {"max_bounces": 16}
    closed = brdf(15.0, 0.0, method="analytic", transmission=False, theta_step_deg=10.0, phi_step_deg=30.0,
                  bin_width_nm=100.0)
    assert closed.attrs["max_bounces"] == 32 and json.loads(closed.attrs["engine_options"])["max_bounces"] == 32


def test_cli_info_describes_a_brdf_file(dimpled15, tmp_path, capsys):
    """``calidea info`` on a BRDF file: its grids and cells, what it was measured from, its
    albedo range, and its error bars against the 2 % target (computed here from the file's own
    variables); the shipped table, made before cells, says so; a damaged file is one line."""
    from pathlib import Path

    from calidea_mi.cli import main
    path = write_brdf(dimpled15, tmp_path / "b.nc")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{path}: BRDF file (calidea_mi.brdf/1), method monte_carlo, 1 incidence"), out
    assert ("outgoing: 9 x 12 bins (10 x 30 deg); each bin its cell's mean: 3 azimuth bins a cell in the polar "
            "row") in out
    a = dimpled15.albedo.values
    assert f"albedo {a.min():.4g} .. {a.max():.4g}" in out
    f, e = dimpled15.brdf.values[0, 0], dimpled15.brdf_stderr.values[0, 0]
    strong = f > 0.01 * f.max()
    rel = e[strong] / f[strong]
    assert f"worst {rel.max():.2%}" in out and f"{int((rel > 0.02).sum())} above 2 %" in out
    few = int((strong & (dimpled15.paths.values[0, 0][None] < 10)).sum())
    assert f"Monte Carlo paths: {few} of those bin values have fewer than 10" in out
    # and the measurement's own count, by the paths' weights (a tester: warned of 5, info said 0)
    assert f"the measurement warned of {dimpled15.attrs['few_path_bins']} bin values" in out
    shipped = Path(__file__).resolve().parents[1] / "scenes" / "shield_brdf.nc"
    assert main(["info", str(shipped)]) == 0
    assert "each bin its cell's mean: 9, 3 azimuth bins a cell in the first 2 rows" in capsys.readouterr().out
    old = write_brdf(dimpled15.drop_vars("phi_o_cell_bins"), tmp_path / "old.nc")    # (a file before cells)
    assert main(["info", str(old)]) == 0
    assert "single bins (made before cells)" in capsys.readouterr().out
    bad = tmp_path / "bad.nc"
    bad.write_text("not a table")
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"calidea info: error: BRDF file '{bad}': is not a readable BRDF file") and "\n" not in err
