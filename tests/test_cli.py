"""The ``calidea`` command line: every command runs (tiny sizes, in-process), writes what it says,
records its settings, and answers every bad input with one line naming the flag."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calidea_mi import files, resources
from calidea_mi.cli import main
from calidea_mi.commands import _common
from calidea_mi.spectrometer.spectrum import MeasuredSpectrum

ROOT = Path(__file__).resolve().parent.parent
FAST = ["--rays", "4096", "--batches", "2", "--preset", "paper", "--quiet"]


def one_error_line(capsys, command: str) -> str:
    """The stderr of a refused command: exactly one line, no traceback."""
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"calidea {command}: error: "), err
    return err


def peaks_line(text: str) -> list[float]:
    line = next(l for l in text.splitlines() if l.startswith("peak_nm"))
    return [float(v) for v in line.split("(")[0].split()[1:]]


# ----------------------------------------------------------------------------------- stack
def test_stack_table_fine_peaks_and_csv(tmp_path, capsys):
    import pandas as pd
    from calidea_mi.optics import Stack

    csv = tmp_path / "R.csv"
    assert main(["stack", "--incidence", "0", "15", "45", "--csv", str(csv)]) == 0
    peaks = peaks_line(capsys.readouterr().out)
    # brute force, independently of the command: R on a 0.001-nm grid around each peak
    paper = Stack.paper()
    for angle, peak in zip((0.0, 15.0, 45.0), peaks):
        wl = np.arange(peak - 15, peak + 15, 0.001)
        best = wl[np.argmax(paper.reflectance(wl, angle))]
        assert peak == pytest.approx(best, abs=0.006)
    assert peaks[0] == pytest.approx(533.5, abs=0.1) and peaks[2] == pytest.approx(468.6, abs=0.1)
    assert all(p % 20 for p in peaks)  # not the printed 20-nm grid
    table = pd.read_csv(csv, comment="#")
    assert list(table.columns) == ["wavelength_nm", "R_0deg", "R_15deg", "R_45deg"]
    np.testing.assert_allclose(table["wavelength_nm"], np.arange(380, 781, 20.0))
    np.testing.assert_allclose(table["R_15deg"], paper.reflectance(table["wavelength_nm"].to_numpy(), 15.0),
                               rtol=1e-8)
    g = np.genfromtxt(csv, delimiter=",", names=True, comments="#")
    assert len(g) == 21
    _, meta = files.read_table_csv(csv)
    assert meta["cli.incidence"] == "0 15 45" and meta["command"] == "calidea stack"
    assert float(meta["peak_nm_45deg"]) == pytest.approx(peaks[2], abs=0.01)


def test_stack_peak_of_a_quarter_wave_stack_is_its_design_wavelength(tmp_path, capsys):
    design_nm, n_h, n_l = 550.0, 2.3, 1.38
    layers = [{"index": n, "thickness_nm": design_nm / (4 * n)} for n in [n_h, n_l] * 6 + [n_h]]
    path = tmp_path / "qw.json"
    path.write_text(json.dumps({"incident": 1.0, "substrate": 1.52, "layers": layers}))
    # a 40-nm printed grid that misses 550 nm; the peak must not come from it
    assert main(["stack", "--stack", str(path), "--incidence", "0", "--wavelength-range",
                 "400", "700", "40"]) == 0
    out = capsys.readouterr().out
    assert "  560.0 " in out and "  550.0 " not in out
    assert peaks_line(out)[0] == pytest.approx(design_nm, abs=0.002)


def test_ranges_include_stop_on_the_grid(capsys):
    np.testing.assert_allclose(_common.grid("--x", ["0.1", "0.3", "0.1"]), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(_common.grid("--x", ["0", "40", "15"]), [0, 15, 30])
    assert main(["stack", "--incidence-range", "0", "30", "15", "--wavelengths", "500", "530"]) == 0
    out = capsys.readouterr().out
    assert "R(30deg)" in out and "R(45deg)" not in out
    assert len([l for l in out.splitlines() if l.strip().startswith(("500.0", "530.0"))]) == 2


# -------------------------------------------------------------------------------- spectrum
def test_spectrum_writes_csv_plot_and_settings(tmp_path, capsys):
    out = tmp_path / "s.csv"
    assert main(["spectrum", *FAST, "--seed", "3", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv", "s.png"]  # no temp/lock/partial
    res = MeasuredSpectrum.from_csv(out)
    assert len(res.values) == 400 and res.peak_nm() == pytest.approx(res.peak_nm("flat"), abs=3)
    assert res.meta["cli.seed"] == 3 and res.meta["cli.rays"] == 4096
    assert res.meta["cli.preset"] == "paper" and res.meta["command"] == "calidea spectrum"
    err = capsys.readouterr().err
    assert f"wrote {out}" in err and f"wrote {out.with_suffix('.png')}" in err


def test_a_failed_write_leaves_the_old_csv(tmp_path, capsys, monkeypatch):
    """The disk fills once the new CSV's data are in its temporary file (its flush fails): the
    old CSV is left whole, no temporary file stays, and the one line names --out and the file."""
    out = tmp_path / "s.csv"
    out.write_text("old result\n")

    def full(path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files, "_fsync", full)
    assert main(["spectrum", *FAST, "--no-plot", "--out", str(out)]) == 2
    line = one_error_line(capsys, "spectrum")        # (the checkpoint of the first batches is written first)
    assert f"--out {str(tmp_path / 's.partial.csv')!r} could not be written: No space left on device" in line, line
    assert out.read_text() == "old result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv"]


def test_spectrum_several_angles_one_file_each(tmp_path, capsys):
    out = tmp_path / "s.csv"
    assert main(["spectrum", *FAST, "--incidence", "15", "45", "--log", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s_15deg.csv", "s_15deg.png",
                                                        "s_45deg.csv", "s_45deg.png"]
    s15, s45 = (MeasuredSpectrum.from_csv(tmp_path / f"s_{a}deg.csv") for a in (15, 45))
    assert float(s15.meta["incidence_deg"]) == 15 and float(s45.meta["incidence_deg"]) == 45
    assert s45.peak_nm("flat") < s15.peak_nm("flat") - 40  # Bragg's blue shift


def test_flat_sample_never_reports_a_double_reflection_peak(tmp_path, capsys):
    from calidea_mi.commands import spectrum

    flat_fast = [a for a in FAST if a not in ("--preset", "paper")]      # (a flat sample has no mesh)
    assert main(["spectrum", *flat_fast, "--flat", "--out", str(tmp_path / "f.csv")]) == 0
    assert "double-reflection" not in capsys.readouterr().err
    # the reciprocal engine's flat components are noise of both signs, without error bars
    wl = np.arange(380.5, 780, 1.0)
    noise = np.random.default_rng(1).normal(0, 1e-3, wl.size)
    flat = MeasuredSpectrum(wl, np.full(wl.size, 0.3), np.full(wl.size, 0.01), np.full(wl.size, 0.3),
                            {"one_bounce": np.full(wl.size, 0.3), "two_bounce": noise})
    spectrum.report(flat, "f.csv", None, flat=True)
    assert "double-reflection" not in capsys.readouterr().err
    spectrum.report(flat, "f.csv", None, flat=False)  # dimpled: significance rule only
    assert "double-reflection component peaks" in capsys.readouterr().err


def _spectrum(two, two_se=None):
    wl = np.linspace(400, 700, 301)
    comps = {"one_bounce": 0.4 * np.exp(-((wl - 530) / 30) ** 2), "two_bounce": two}
    se = {} if two_se is None else {"two_bounce": two_se}
    return MeasuredSpectrum(wl, comps["one_bounce"] + two, np.full(wl.size, 1e-4),
                            0.45 * np.exp(-((wl - 530) / 30) ** 2), comps, {"incidence_deg": 15}, se)


def test_component_peak_only_when_significant():
    wl = np.linspace(400, 700, 301)
    side = 0.003 * np.exp(-((wl - 470) / 10) ** 2)
    assert _common.component_peak_nm(_spectrum(side, np.full(wl.size, 1e-4)), "two_bounce") == 470
    assert _common.component_peak_nm(_spectrum(side, np.full(wl.size, 2e-3)), "two_bounce") is None
    assert _common.component_peak_nm(_spectrum(side), "two_bounce") == 470  # no stderr: max > 0
    assert _common.component_peak_nm(_spectrum(0 * side), "two_bounce") is None
    assert _common.component_peak_nm(_spectrum(-side), "two_bounce") is None


def test_spectrum_plot_shows_the_sideband_on_a_log_panel(tmp_path):
    from calidea_mi import plots

    wl = np.linspace(400, 700, 301)
    res = _spectrum(0.003 * np.exp(-((wl - 470) / 10) ** 2), np.full(wl.size, 1e-4))
    fig = plots.plot_spectrum(res, tmp_path / "p.png")
    top, parts = fig.axes[:2]
    assert top.get_yscale() == "linear" and parts.get_yscale() == "log"
    lo, hi = parts.get_ylim()
    assert lo < 0.003 / 10 and hi > 0.003  # the sideband spans a visible part of the panel
    assert any(l.get_label() == "two bounce" for l in parts.get_lines())
    assert (tmp_path / "p.png").stat().st_size > 1000
    assert plots.plot_spectrum(res, log=True).axes[0].get_yscale() == "log"


# ----------------------------------------------------------------- iridescence, demo, mesh
def test_iridescence_table(tmp_path, capsys):
    out = tmp_path / "ir.csv"
    assert main(["iridescence", "--incidence", "0", "30", "--rays", "4096", "--batches", "2",
                 "--triangles", "2000", "--out", str(out)]) == 0
    cols, meta = files.read_table_csv(out, required=("incidence_deg", "main_peak_nm", "eq2_nm"))
    np.testing.assert_allclose(cols["incidence_deg"], [0, 30])
    np.testing.assert_allclose(cols["main_peak_nm"], cols["eq2_nm"], atol=3)  # Eq. 2 on 2-nm bins
    assert cols["main_peak_nm"][1] < cols["main_peak_nm"][0] - 20
    assert meta["seed"] == "0" and meta["cli.triangles"] == "2000"
    assert out.with_suffix(".png").exists()
    capsys.readouterr()
    # 'brdf' is the goniometric BRDF now (issue 14): a spectrum's CSV name is refused, by its flag
    assert main(["brdf", "--out", str(tmp_path / "b.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err and ".nc" in err, err


def test_demo_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--rays", "4096", "--no-image", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "paper_stack_R.csv", "spectrum_15deg.csv", "spectrum_15deg.png", "spectrum_45deg.csv",
        "spectrum_45deg.png", "sweep.zarr", "sweep_map.png"]
    text = capsys.readouterr()
    assert peaks_line(text.out)[0] == pytest.approx(533.5, abs=0.1)
    s15 = MeasuredSpectrum.from_csv(out / "spectrum_15deg.csv")
    assert s15.meta["rays"] == 4096 and s15.meta["seed"] == 0 and s15.meta["batches"] == 8
    assert s15.peak_nm() == pytest.approx(525.5, abs=2)


def test_mesh_and_info(tmp_path, capsys):
    import trimesh
    from calidea_mi import io as cio

    ply = tmp_path / "cell.ply"
    assert main(["mesh", "--preset", "paper", "--out", str(ply)]) == 0
    assert len(trimesh.load(ply, process=False).faces) == 352
    assert [p.name for p in tmp_path.iterdir()] == ["cell.ply"]
    exr = tmp_path / "b.exr"
    cio.write_spectral_exr(exr, [450.0, 550.0], np.ones((4, 5, 2), np.float32))
    capsys.readouterr()
    assert main(["info", str(exr)]) == 0
    assert "5 x 4 pixels, 2 channels" in capsys.readouterr().out
    # several files: a bad one is one line on stderr, the others are still described, status 2
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an exr")
    assert main(["info", str(bad), str(exr), str(tmp_path / "none.exr")]) == 2
    out, err = capsys.readouterr()
    assert out.startswith(str(exr)) and "5 x 4 pixels, 2 channels" in out
    assert len(err.splitlines()) == 2 and "bad.exr" in err and "none.exr" in err, err


def test_render_takes_mitsubas_flags(tmp_path, capsys):
    from calidea_mi import io as cio

    exr, png = tmp_path / "r.exr", tmp_path / "r.png"
    assert main(["render", "microscope", "-D", "width=32", "-D", "height=24", "--spp", "4",
                 "-m", "llvm_ad_spectral", "-o", str(exr), "--png", str(png), "--quiet"]) == 0
    img = cio.read_exr(exr)
    assert img.arrays["R"].shape == (24, 32) and img.header["calidea.variant"] == "llvm_ad_spectral"
    assert int(img.header["calidea.spp"]) == 4 and png.exists()


# ---------------------------------------------------------------------------------- errors
@pytest.fixture
def small_memory(monkeypatch):
    """8 GiB available and installed, whatever the machine has (memory refusals must not depend
    on it)."""
    monkeypatch.setattr(resources, "available_memory_bytes", lambda: 8 * 2 ** 30)
    monkeypatch.setattr(resources, "physical_memory_bytes", lambda: 8 * 2 ** 30)


BAD = [  # (argv, words the one-line error must contain)
    (["spectrum", "--triangles", "0"], ["--triangles", ">= 20", "0"]),
    (["spectrum", "--triangles", "1e8"], ["--triangles", "GiB"]),
    (["spectrum", "--rays", "inf"], ["--rays", "inf"]),
    (["spectrum", "--rays", "1e12"], ["--rays", "2**36"]),
    (["spectrum", "--bin-nm", "0"], ["--bin-nm"]),
    # 4e8 bins: refused before their edges are allocated (the process was killed for memory)
    (["spectrum", "--bin-nm", "1e-6"], ["--bin-nm 1e-06 gives 4e+08 bins", "at most 100000"]),
    (["brdf", "--preset", "paper", "--bin-nm", "1e-6", "--out", "{dir}/b.nc"], ["--bin-nm 1e-06 gives 4e+08 bins"]),
    # was a Dr.Jit error: "drjit.minimum(<drjit.llvm.ad.Int>): Could not initialize element ..."
    (["brdf", "--preset", "paper", "--theta-step", "1e-9", "--out", "{dir}/b.nc"],
     ["--theta-step 1e-09 and --phi-step 2 give 1.62e+13 outgoing bins", "at most 1048576"]),
    (["spectrum", "--batches", "1"], ["--batches", ">= 2"]),
    # said "rays must be >= 8, got 4" and "rays must be >= 1000000000, got 4096" (no flag)
    (["spectrum", "--rays", "4"], ["--rays 4 is fewer than --batches 8: every batch needs at least one ray"]),
    (["spectrum", "--batches", "1e9", "--rays", "4096"], ["--rays 4096 is fewer than --batches 1000000000"]),
    # was a Dr.Jit error: "jit_var_loop_end(): loop state variable ... was presumed to be constant"
    (["spectrum", "--engine", "reciprocal", "--preset", "paper", "--rays", "4"], ["--rays 4 is fewer than --batches 8"]),
    (["spectrum", "--out", "{dir}"], ["--out", "is a directory"]),
    (["spectrum", "--out", "{file}/s.csv"], ["--out", "is a file, not a folder"]),
    (["spectrum", "--out", "/proc/s.csv"], ["--out", "not writable"]),
    (["spectrum", "--out", ""], ["--out", "file path"]),
    (["spectrum", "--out", "{dir}/s.png"], ["--out", ".csv"]),
    (["spectrum", "--incidence", "15", "--incidence-range", "0", "30", "10"], ["not allowed with"]),
    # both wrote s_15deg.csv, the second replacing the first, and exited 0
    (["spectrum", "--incidence", "15", "15", "--out", "{dir}/s.csv"], ["--incidence repeats 15"]),
    (["spectrum", "--incidence", "15", "15.000001", "--out", "{dir}/s.csv"],
     ["--incidence 15 and 15.000001 both give the file name 's_15deg.csv'"]),
    # the CSV had the columns R_15deg, R_30deg: one angle silently lost
    (["stack", "--incidence", "15", "15.00001", "30", "--wavelengths", "500", "--csv", "{dir}/b.csv"],
     ["--incidence 15 and 15.00001 both give the CSV column 'R_15deg'"]),
    (["stack", "--incidence-range", "15", "15.0000002", "1e-7", "--wavelengths", "500", "--csv", "{dir}/b.csv"],
     ["--incidence-range 15 and 15.0000001 both give the CSV column 'R_15deg'"]),
    (["iridescence", "--incidence", "95"], ["--incidence", "[0, 90)"]),
    (["stack", "--wavelengths", "500", "520", "1e-9"], ["--wavelengths", "--wavelength-range"]),
    (["stack", "--wavelength-range", "500", "520", "1e-9"], ["--wavelength-range", "149 GiB"]),
    (["stack", "--csv", "{dir}"], ["--csv", "is a directory"]),
    (["stack", "--csv", "{dir}/R.png"], ["--csv must end in .csv", "R.png"]),  # was written as CSV
    (["stack", "--stack", "{dir}"], ["--stack", "is a folder; give a stack JSON file"]),  # said "does not exist"
    (["demo", "--out", "{file}"], ["--out", "is a file"]),
    (["mesh", "--triangles", "1e8", "--out", "{dir}/m.ply"], ["--triangles", "GiB"]),
    (["mesh", "--seed", "-1", "--out", "{dir}/m.ply"], ["--seed must be >= 0, got -1"]),  # said "seed"
    (["render", "microscope", "-p", "width=0", "-o", "{dir}/r.exr"], ["width", ">= 1"]),
    (["render", "microscope", "--out", "/proc/x.exr"], ["--out", "not writable"]),
    (["render", "microscope", "--out", "{dir}/r.exr", "--spectral-exr", "{dir}/r.exr"],
     ["--spectral-exr", "--out", "same file"]),
    (["info", "{truncated}"], ["truncated"]),
    # said "no such EXR file"; a folder is read as a Zarr BRDF file (whatever its name)
    (["info", "{dir}"], ["BRDF file '{dir}': is not a BRDF file"]),
    # said "--method='analytic' uses no mesh: drop --preset" (flag_names rewrote method='analytic')
    (["brdf", "--method", "analytic", "--no-transmission", "--preset", "paper", "--out", "{dir}/a.nc"],
     ["--method analytic uses no mesh: drop --preset"]),
    # 1e13 rays per point was accepted: a run of years
    (["sweep", "--incidence", "0", "--rays", "1e13", "--out", "{dir}/s.zarr"], ["--rays 1e+13 is too many", "2**36"]),
    # an image under another tool's suffix (render -o brdf.nc replaced the BRDF table with an EXR)
    (["render", "microscope", "-o", "{dir}/brdf.nc"], ["--out must end in .exr", "brdf.nc"]),
    (["render", "microscope", "-o", "{dir}/r.png"], ["--out must end in .exr", "r.png'"]),
    (["render", "microscope", "-o", "{dir}/r.exr", "--png", "{dir}/p.exr"], ["--png must end in .png", "p.exr"]),
    (["render", "microscope", "--spectral-exr", "{dir}/s.png"], ["--spectral-exr must end in .exr", "s.png"]),
    (["render", "microscope", "--png", "{dir}/p.png", "--exposure", "1e308"], ["--exposure", "<= 64", "1e+308"]),
    (["render", "microscope", "--png", "{dir}/p.png", "--exposure", "nan"], ["--exposure", "nan"]),
    (["render", "microscope", "-o", "{dir}/r.exr", "--spp", "1e12"], ["--spp", "<= 4294967295", "1e+12"]),
    (["render", "microscope", "-o", "{dir}/r.exr", "-D", "spp=1e12"], ["-D/--param spp", "1e+12"]),
    (["render", "microscope", "-o", "{dir}/r.exr", "--spp", "4", "-D", "spp=64"],   # silently used 4
     ["--spp 4 and -D/--param spp=64 both set the samples per pixel"]),
    # a Zarr folder was written under the name x.nc (read back as a NetCDF file it is not)
    (["sweep", "--incidence", "0", "--out", "{dir}/x.nc"], ["--out must end in .zarr", "x.nc'"]),
    # said "sweep point {'incidence_deg': 0.0, 'radius_um': -1.0}: ..."
    (["sweep", "--incidence", "0", "--param", "radius_um=-1", "--out", "{dir}/s.zarr"],
     ["--param 'radius_um=-1': radius_um must be > 0, got -1"]),
    (["sweep", "--incidence", "0", "--set", "radius_um=-1", "--out", "{dir}/s.zarr"],
     ["--set 'radius_um=-1': radius_um must be > 0, got -1"]),
    (["plot", "{dir}/missing.zarr"], ["store '{dir}/missing.zarr' does not exist"]),  # said "not a sweep store"
    # PNG bytes were written under these names (replacing e.g. a BRDF file)
    (["plot", "{store}", "--out", "{dir}/brdf.nc"], ["--out must end in .png", "brdf.nc"]),
    (["plot", "{store}", "--out", "{dir}/x.pdf"], ["--out must end in .png", "x.pdf"]),
    (["plot", "{store}", "--out", "{dir}/noext"], ["--out must end in .png", "noext"]),
    # said "start value of period_nm = 0 is outside its bounds"
    (["fit", "{csv}", "--stack", "{empty_stack}", "--out", "{dir}/f.json"], ["--stack", "no layers to fit"]),
    (["fit", "{csv}", "--starts", "1e9", "--out", "{dir}/f.json"], ["--starts must be <= 100"]),
    # the library's bound (one bin over 380-780 nm): the CLI had stopped at 100 where cm.fit took 400
    (["fit", "{csv}", "--bin-nm", "500", "--out", "{dir}/f.json"], ["--bin-nm must be <= 400, got 500"]),
    (["fit", "{csv}", "--periods", ",", "--out", "{dir}/f.json"], ["--periods ','"]),
    # the fit report replaced the --stack file it started from (outputs were checked only
    # against each other)
    (["fit", "{csv}", "--stack", "{stack}", "--out", "{stack}"],
     ["--out '{stack}' is the input --stack '{stack}'", "never replaces an input"]),
    (["fit", "{csv}", "--stack", "{dir}/m.png", "--out", "{dir}/m.json"],   # the plot beside it: m.png
     ["--out (plot) '{dir}/m.png' is the input --stack '{dir}/m.png'"]),
    (["spectrum", "--stack", "{dir}/s.png", "--out", "{dir}/s.csv"], ["the plot of s.csv", "is the input --stack"]),
    (["stack", "--stack", "{dir}/R.csv", "--csv", "{dir}/R.csv"], ["--csv '{dir}/R.csv' is the input --stack"]),
    # the same file twice was fitted as two independent measurements (error bars / sqrt(2))
    (["fit", "{csv}", "{dir}/../{dirname}/m.csv", "--out", "{dir}/f.json"],
     ["FILE.csv: the file '{dir}/../{dirname}/m.csv' is given twice"]),
    (["fit", "{csv}", "--periods", "5,6,5", "--out", "{dir}/f.json"], ["--periods repeats 5"]),  # was accepted
    # said "measurement: wavelength_nm must be positive and increasing, values finite"
    (["fit", "{nan_csv}", "--out", "{dir}/f.json"], ["nan.csv: reflectance at line 4 is nan"]),
    # said "could not convert string to float: 'x'"
    (["fit", "{text_csv}", "--out", "{dir}/f.json"], ["text.csv line 5, column reflectance: 'x' is not a number"]),
    # a binary file given as a stack: said "function takes exactly 5 arguments (1 given)"
    (["stack", "--stack", "{binary}"], ["--stack", "bin.json", "is not text (a stack is a JSON file)"]),
    (["fit", "{binary}", "--out", "{dir}/f.json"], ["FILE.csv ", "bin.json: not a CSV text file (UnicodeDecodeError)"]),
    (["fit", "{dir}", "--out", "{dir}/f.json"], ["FILE.csv", "is a folder"]),        # said "does not exist"
    # a file name no codec can write: failed after the work, naming no flag
    (["stack", "--csv", "{dir}/x\udcff.csv"], ["--csv", "is not a valid UTF-8 file name"]),
    # the picture was made into the store it reads
    (["plot", "{store}", "--out", "{store}/x.png"], ["--out", "is inside the input store"]),
    # measured, then the plot failed on the one wavelength bin (the measurement lost)
    (["brdf", "--incidence", "15", "--bin-nm", "400", "--theta-step", "90", "--phi-step", "360", "--out",
      "{dir}/b.nc"], ["--bin-nm 400 leaves 1 wavelength bin", "--no-plot"]),
    # the store's folder was made by the check of --out, then refused as not a store
    (["brdf", "--incidence", "10", "20", "--store", "{dir}/t.zarr", "--out", "{dir}/t.zarr/x.nc"],
     ["--out", "is inside --store"]),
    (["demo", "--out", "{dir}/d", "--rays", "0"], ["--rays must be >= 1"]),            # d/ was left behind
    (["demo", "--out", "{dir}/d", "--rays", "4097"], ["--rays 4097 is not a multiple of the demo's batches 8"]),
    # said "array is too big; ..." (1e-9) or grew past 13 GB (0.01), after NumPy warnings
    (["mesh", "--out", "{dir}/m.ply", "--corrugation-um", "1", "--corrugation-length-um", "0.01"],
     ["--corrugation-length-um 0.01 over a 133-um patch needs", "knots; at most"]),
    (["mesh", "--out", "{dir}/m.ply", "--period-um", "1e300"], ["--period-um must be <= 1e+06"]),  # said NaN
    # argparse took a negative number list or exponent for a flag: "expected at least one argument"
    (["brdf", "--incidence", "-1,20", "--out", "{dir}/b.nc"], ["--incidence angles must be in [0, 90)", "got -1"]),
    (["sweep", "--incidence", "-1e1", "--out", "{dir}/s.zarr"], ["--incidence", "got -10"]),
    (["brdf", "--rays", "-1e3", "--out", "{dir}/b.nc"], ["--rays must be >= 1, got -1000"]),
    (["brdf", "--lattice", "hexagonal", "--azimuth", "-1e1", "--out", "{dir}/b.nc"],
     ["--azimuth must lie in [0, 30] deg", "got -10: measure 10 instead"]),
    (["mesh", "--out", "{dir}/m.ply", "--radius-um", "-4e1"], ["--radius-um must be > 0, got -40"]),
    # after "--" a token is a file name as typed (a reviewer: it got a space before it)
    (["info", "--", "-1e3"], ["no such EXR file: '-1e3'"]),
    (["info", "--part", "-1e0", "{file}"], ["--part: invalid int value: '-1e0'"]),
    # an empty entry was dropped: 10,,20 measured 10 and 20, a value left out unnoticed
    (["brdf", "--azimuth", "10,,20", "--out", "{dir}/b.nc"], ["--azimuth '10,,20' has an empty entry"]),
    (["spectrum", "--incidence", "15,", "--out", "{dir}/s.csv"], ["--incidence '15,' has an empty entry"]),
    (["fit", "{csv}", "--periods", "5,,6", "--out", "{dir}/f.json"], ["--periods '5,,6' has an empty entry"]),
    (["mesh", "--cells", "0x2", "--out", "{dir}/m.ply"], ["--cells must be positive, got '0x2'"]),  # said (0, 2)
    # --rays 65 with 2 batches measured 64, unsaid
    (["spectrum", "--rays", "65", "--batches", "2"], ["--rays 65 is not a multiple of --batches 2", "give 64 or 66"]),
    # the closed form ignored these, and a store then refused to resume over another value
    (["brdf", "--method", "analytic", "--no-transmission", "--rays", "64", "--seed", "3", "--out", "{dir}/a.nc"],
     ["--method analytic is the dips' closed form", "drop --rays, --seed"]),
    # written, and the plugin's 1 / step rendered NaN inside Dr.Jit
    (["brdf", "--incidence", "0", "1e-300", "--out", "{dir}/b.nc"],
     ["--incidence 0 and 1e-300 are 1e-300 deg apart", "at least 0.001 deg apart"]),
    # the whole table was measured, then --out (made a folder by the store) was found to exist
    (["brdf", "--incidence", "0,30", "--store", "{dir}/o.zarr/in", "--out", "{dir}/o.zarr"],
     ["--store '{dir}/o.zarr/in' is inside --out '{dir}/o.zarr'"]),
    (["brdf", "--incidence", "0,30", "--store", "", "--out", "{dir}/o.zarr"], ["--store must be a folder path, got ''"]),
    # started, and grew until the system killed it (one point's memory was checked, not the table's)
    (["brdf", "--theta-step", "0.5", "--phi-step", "0.5", "--bin-nm", "100", "--incidence-range", "0", "89", "1",
      "--azimuth", "0,5,10,15,20,25,30,35,40,45", "--out", "{dir}/big.nc"],
     ["--incidence-range x --azimuth (900 incidences)", "give a table of ~10.4 GiB", "machine's 8 GiB",
      "fewer incidences"]),
    # said "spectral_exr='...': this render has no spectral image", after the render
    (["render", "microscope", "-m", "llvm_ad_rgb", "--spectral-exr", "{dir}/s.exr"],
     ["--spectral-exr needs a spectral variant", "-m llvm_ad_rgb"]),
    # said "got 44" (the value refused, rounded to the limit)
    (["mesh", "--depth-um", "44.0000001", "--out", "{dir}/m.ply"], ["--depth-um must be in (0, --radius-um = 44]",
                                                                   "got 44.0000001"]),
    # said "part must be in [0, 1) ..." (no flag); on a BRDF file --part was ignored
    (["info", "--part", "1", "{full}"], ["--part must be in [0, 1)", "got 1"]),
    (["info", "--part", "1", "{dir}/b.nc"], ["--part 1 is for multi-part EXR files", "b.nc' names BRDF files"]),
    # a sweep of rays 64, 65 in 2 batches stored two identical runs under two labels
    (["sweep", "--incidence", "0", "--param", "rays=64,65", "--batches", "2", "--out", "{dir}/s.zarr"],
     ["--param 'rays=64,65': rays 65 is not a multiple of batches 2", "give 64 or 66"]),
    # an unset shell variable ("$B") measured 15 alone, unsaid
    (["spectrum", "--incidence", "15", "", "--out", "{dir}/s.csv"], ["--incidence '15' has an empty entry"]),
    (["fit", "{csv}", "--periods", "", "--out", "{dir}/f.json"], ["--periods '' has an empty entry"]),  # was ignored
    # said "needs a spectral variant" for a variant Mitsuba does not have
    (["render", "microscope", "-m", "bogus_variant", "--spectral-exr", "{dir}/s.exr"],
     ["-m/--variant 'bogus_variant' is not available"]),
    # drew the last value only, the title saying neither
    (["plot", "{store}", "--sel", "radius_um=40", "--sel", "radius_um=44", "--out", "{dir}/p.png"],
     ["--sel 'radius_um=44': radius_um is selected twice"]),
    (["fit", "{csv}", "--free", "period_nm,,scale", "--out", "{dir}/f.json"],      # was accepted
     ["--free 'period_nm,,scale': free: 'period_nm,,scale' has an empty entry"]),
    # said "leave transmission unset, got False (calidea brdf: no --no-transmission)"
    (["brdf", "--method", "hybrid", "--no-transmission", "--out", "{dir}/b.nc"],
     ["--method hybrid measures the light that comes back", "drop --no-transmission"]),
    # said "(transmission=False; calidea brdf --no-transmission) ... or 'monte_carlo' follows"
    (["brdf", "--method", "analytic", "--out", "{dir}/b.nc"],
     ["switched off (--no-transmission); this stack", "or --method monte_carlo follows"]),
    # settings with no effect were accepted (identical points under two labels, or recorded and ignored)
    (["sweep", "--incidence", "0", "--set", "flat=True", "--param", "radius_um=40,44", "--out", "{dir}/s.zarr"],
     ["flat=True measures the flat stack: radius_um has no effect on it"]),
    (["sweep", "--incidence", "0", "--set", "flat=True", "--triangles", "500", "--out", "{dir}/s.zarr"],
     ["--triangles 500: --set flat=True measures the flat stack, which has no mesh"]),
    (["spectrum", "--flat", "--preset", "paper", "--out", "{dir}/s.csv"],
     ["--preset paper: a flat sample has no mesh (drop it, or drop --flat to measure the dips)"]),
    (["spectrum", "--preset", "paper", "--triangles", "500", "--out", "{dir}/s.csv"],
     ["--preset paper fixes the mesh (352 triangles per cell): drop --triangles 500"]),
    (["demo", "--no-image", "--spp", "8", "--out", "{dir}/d"], ["--spp 8: --no-image renders no image"]),
    (["sweep", "--incidence", "0", "--set", "collapse=2", "--out", "{dir}/s.zarr"], ["collapse must be < 1, got 2"]),
    (["plot", ""], ["the store is empty: give the folder calidea sweep wrote"]),     # said "PosixPath('.') has ..."
    # printed a 300-digit count
    (["render", "microscope", "--bands", "400", "700", "1e-300", "--out", "{dir}/x.exr"], ["give 3e+302 bands"]),
]


@pytest.mark.parametrize("argv, words", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_naming_the_flag(argv, words, tmp_path, capsys, small_memory, monkeypatch):
    import calidea_mi.render

    monkeypatch.setattr(calidea_mi.render, "render_scene", _must_not_run)  # checks come first
    (tmp_path / "afile").write_text("x")
    full = tmp_path / "full.exr"
    from calidea_mi import io as cio
    cio.write_spectral_exr(full, [450.0, 550.0], np.random.default_rng(0).random((64, 64, 2),
                                                                                 dtype=np.float32))
    data = full.read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[:len(data) // 2])
    rows = "# incidence_deg=15\nwavelength_nm,reflectance\n400,0.1\n{}\n420,0.3\n"
    for name, row in (("m.csv", "410,0.2"), ("nan.csv", "410,nan"), ("text.csv", "405,0.1\n410,x")):
        (tmp_path / name).write_text(rows.format(row))
    (tmp_path / "empty.json").write_text('{"incident": 1.0, "substrate": 1.56, "layers": []}')
    for name in ("stack.json", "m.png", "s.png", "R.csv"):  # stack files, whatever their names
        (tmp_path / name).write_text('{"incident": 1.0, "substrate": 1.56, "layers": [{"index": 1.5, '
                                     '"thickness_nm": 100}]}')
    (tmp_path / "st.zarr").mkdir()  # a store's name: the checks of --out come before it is read
    (tmp_path / "bin.json").write_bytes(bytes(range(128, 256)) * 4)
    subs = {"{dir}": str(tmp_path), "{file}": str(tmp_path / "afile"),
            "{truncated}": str(tmp_path / "cut.exr"), "{csv}": str(tmp_path / "m.csv"),
            "{nan_csv}": str(tmp_path / "nan.csv"), "{text_csv}": str(tmp_path / "text.csv"),
            "{empty_stack}": str(tmp_path / "empty.json"), "{store}": str(tmp_path / "st.zarr"),
            "{stack}": str(tmp_path / "stack.json"), "{dirname}": tmp_path.name,
            "{binary}": str(tmp_path / "bin.json"), "{full}": str(full)}
    for key, value in subs.items():
        argv = [a.replace(key, value) for a in argv]
        words = [w.replace(key, value) for w in words]
    before = sorted(p.name for p in tmp_path.iterdir())
    if argv[0] in ("spectrum", "iridescence") and "--rays" not in argv:
        argv = argv + ["--rays", "4096"]
    assert main(argv) == 2
    err = one_error_line(capsys, argv[0])
    for w in words:
        assert w in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_flag_names_read_as_the_user_typed_them():
    """``name='value'`` becomes ``--flag value`` (was ``--flag='value'``), ``name=[a, b]``
    ``--flag a b``; a ``leading`` name is replaced only at the start of the message."""
    def renamed(message, mapping, leading=None):
        with pytest.raises(ValueError) as err, _common.flag_names(mapping, leading):
            raise ValueError(message)
        return str(err.value)

    assert renamed("method='analytic' uses no mesh: drop preset", {"method": "--method", "preset": "--preset"}) \
        == "--method analytic uses no mesh: drop --preset"
    assert renamed("spectral_bands=[400.0, 700.0, 10.0] needs a spectral variant", {"spectral_bands": "--bands"}) \
        == "--bands 400.0 700.0 10.0 needs a spectral variant"
    assert renamed("store 'st.zarr' holds another sweep; a store of this table", {}, {"store": "--store"}) \
        == "--store 'st.zarr' holds another sweep; a store of this table"


def test_brdf_names_the_store_of_another_sweep(tmp_path, capsys):
    """Said "store 'st.zarr' holds another sweep" (no flag)."""
    import zarr
    store = tmp_path / "st.zarr"
    zarr.open_group(str(store), mode="w").attrs.update(sweep_id="another", sweep_definition="{}")
    assert main(["brdf", "--incidence", "0", "10", "--triangles", "2000", "--rays", "64", "--batches", "2",
                 "--store", str(store), "--out", str(tmp_path / "t.nc"), "--quiet"]) == 2
    assert f"--store {str(store)!r} holds another sweep" in one_error_line(capsys, "brdf")
    assert not (tmp_path / "t.nc").exists()


def _must_not_run(*args, **kwargs):
    raise AssertionError("rendered before the outputs were checked")


@pytest.mark.parametrize("command", ["spectrum", "stack", "brdf"])
def test_unknown_options_are_refused_by_their_command(command, capsys):
    """``calidea spectrum --bogus 1`` said ``calidea: error: unrecognized arguments``, naming no
    command; an unknown option before the command is still the top level's."""
    assert main([command, "--bogus", "1"]) == 2
    err = one_error_line(capsys, command)
    assert "unrecognized arguments: --bogus 1" in err and f"calidea {command} -h" in err
    assert main(["--bogus", command]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("calidea: error: unrecognized arguments: --bogus"), err


def test_a_table_too_large_for_the_memory_names_the_bin_flag(monkeypatch, tmp_path, capsys):
    """The forward engine's refusal of a response table over a quarter of the memory names the
    --bin-nm the user chose (a 1-GiB machine, 0.5-nm bins: 0.8 GiB of table); nothing written."""
    from collections import OrderedDict
    from calidea_mi.spectrometer import forward
    monkeypatch.setattr(resources, "physical_memory_bytes", lambda: 2 ** 30)
    monkeypatch.setattr(forward, "_TABLE_CACHE", OrderedDict())
    out = tmp_path / "s.csv"
    assert main(["spectrum", "--flat", "--bin-nm", "0.5", "--rays", "4096", "--batches", "2", "--quiet",
                 "--out", str(out)]) == 2
    err = one_error_line(capsys, "spectrum")
    assert "--bin-nm 0.5 gives 800 bins" in err and "(a larger --bin-nm)" in err, err
    assert list(tmp_path.iterdir()) == []


def test_a_second_writer_of_an_output_is_refused(tmp_path, capsys):
    csv = tmp_path / "R.csv"
    (tmp_path / "R.csv.lock").write_text(str(os.getpid()))  # a live run holds it
    assert main(["stack", "--csv", str(csv)]) == 2
    assert "being written by another run" in one_error_line(capsys, "stack")
    assert main(["spectrum", *FAST, "--out", str(csv)]) == 2
    assert "being written by another run" in one_error_line(capsys, "spectrum")
    assert not csv.exists()


def test_unexpected_errors_are_one_line_with_a_debug_hint(monkeypatch, capsys):
    from calidea_mi.commands import stack

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(stack, "print_table", broken)
    assert main(["stack"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ZeroDivisionError: a bug" in err and "--debug" in err
    with pytest.raises(ZeroDivisionError):
        main(["--debug", "stack"])
    with pytest.raises(ZeroDivisionError):
        main(["stack", "--debug"])

    def drjit_failure(*args, **kwargs):  # Dr.Jit's "see above" wrapper around the real cause
        try:
            raise RuntimeError("jit_var_shr(r0, r409): operands have incompatible sizes!")
        except RuntimeError as e:
            raise RuntimeError("drjit.custom(): error while performing an operation.\n(see above).") from e

    monkeypatch.setattr(stack, "print_table", drjit_failure)
    assert main(["stack"]) == 2
    assert "incompatible sizes" in one_error_line(capsys, "stack")


@pytest.mark.parametrize("command", ["info", "mesh"])
def test_closed_stdout_exits_quietly(command, tmp_path):
    """``calidea info x.exr | head``: the reader goes away; no BrokenPipeError traceback."""
    from calidea_mi import io as cio

    if command == "info":
        exr = tmp_path / "many.exr"
        cio.write_spectral_exr(exr, np.arange(400.0, 700.0, 2.0), np.zeros((2, 2, 150), np.float32))
        argv = ["info", *[str(exr)] * 40]  # ~400 kB of text: more than a pipe holds
    else:
        argv = ["mesh", "--preset", "paper", "--out", str(tmp_path / "c.ply")]
    proc = subprocess.Popen([sys.executable, "-m", "calidea_mi.cli", *argv], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # like `| head` that has already exited
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141
    assert err == "", err


def test_a_warning_is_one_line_naming_the_command(monkeypatch, capsys):
    """A library warning (the fit's FitQualityWarning) reaches a CLI user as one line, not as
    Python's "file:line: Category: message" followed by the source line of the call."""
    import warnings
    from calidea_mi.commands import stack

    def warns(*args, **kwargs):
        warnings.warn("fit: the model misses the data\n  by more than their error bars", UserWarning)

    monkeypatch.setattr(stack, "print_table", warns)
    assert main(["stack"]) == 0
    assert capsys.readouterr().err == ("calidea stack: warning: fit: the model misses the data; by more "
                                      "than their error bars\n")


def test_fit_without_an_incidence_names_the_flag_once(tmp_path, capsys):
    csv = tmp_path / "m.csv"
    csv.write_text("wavelength_nm,reflectance\n400,0.1\n500,0.3\n600,0.1\n")
    assert main(["fit", str(csv), "--no-plot", "--out", str(tmp_path / "f.json")]) == 2
    err = one_error_line(capsys, "fit")
    assert "no '# incidence_deg=' line" in err and err.count("(--incidence)") == 1, err  # was twice
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.csv"]


def test_a_run_that_detects_almost_nothing_says_so(tmp_path, capsys):
    """Two rays, one a batch: the beam's cell strata can drop both, and the run stopped on "a
    bug; please report it" (its power balance had nothing to balance); now it measures, and
    warns that the detector saw too few paths for its error bars."""
    out = tmp_path / "q.csv"
    assert main(["spectrum", "--rays", "2", "--batches", "2", "--preset", "paper", "--bin-nm", "50", "--out",
                 str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "a bug" not in err and "warning: forward engine: the detector saw" in err, err
    assert out.exists() and not (tmp_path / "q.partial.csv").exists()


def test_demo_stops_when_a_measurement_is_interrupted(tmp_path, capsys, monkeypatch):
    """Ctrl-C inside the demo's first spectrum: the measurement returns what it had (partial),
    and the demo stops there with the interrupt's status (it went on and exited 0)."""
    from calidea_mi.commands import spectrum

    class Partial:
        partial = True
    calls = []
    monkeypatch.setattr(spectrum, "measure_and_write", lambda *a, **k: calls.append(a) or Partial())
    assert main(["demo", "--out", str(tmp_path / "d"), "--rays", "64", "--no-image"]) == 130
    assert len(calls) == 1 and not (tmp_path / "d" / "sweep.zarr").exists()


@pytest.mark.parametrize("argv", [
    ["spectrum", "--rays", "4096", "--quiet", "--out", "s.csv"],
    # (its nested atomic write had named a temporary file)
    ["mesh", "--preset", "paper", "--cells", "5x5", "--out", "m.ply"],
    # (HDF5 writing into the limit had crashed the process at exit: status 139, pages of tracebacks)
    ["brdf", "--incidence", "10,20", "--theta-step", "10", "--phi-step", "30", "--bin-nm", "100", "--triangles",
     "2000", "--rays", "1024", "--batches", "2", "--no-plot", "--quiet", "--out", "b.nc"],
])
def test_no_room_for_an_output_names_its_flag(argv, tmp_path):
    """A file size limit (as a full disk) while writing: one line naming --out, exit 2, no
    traceback and nothing left behind (the OS's "File too large" alone named neither)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
    proc = subprocess.run([sys.executable, "-m", "calidea_mi.cli", *argv], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, preexec_fn=limit,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    err = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ""
    assert proc.returncode == 2, proc.stderr
    assert err.startswith(f"calidea {argv[0]}: error: --out ") and "could not be written: File too large" in err, err
    assert "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_list_flag_takes_commas_and_spaces_but_no_empty_entry():
    """``10, 20`` typed unquoted (two words) and ``"0,15 30"`` are lists; ``10,,20`` is refused."""
    assert _common.split_commas(["10,", "20"], "--x") == ["10", "20"]
    assert _common.split_commas(["0,15 30", "45"], "--x") == ["0", "15", "30", "45"]
    assert _common.split_commas(["10", ",20"], "--x") == ["10", "20"]
    for bad in (["10,,20"], [",10"], ["10", ","]):
        with pytest.raises(ValueError, match="--x .* has an empty entry"):
            _common.split_commas(bad, "--x")


def test_a_range_is_the_grid_as_typed():
    """START STOP STEP values to 12 significant digits: 0.1 0.3 0.1 stored 0.30000000000000004,
    and a store of --incidence 0.3 refused to resume over it."""
    assert _common.grid("--x", ("0.1", "0.3", "0.1")).tolist() == [0.1, 0.2, 0.3]
    assert _common.grid("--x", ("15", "15.0000002", "1e-7")).tolist() == [15.0, 15.0000001, 15.0000002]


def test_a_lobe_no_path_reached_is_not_called_flat(tmp_path, capsys):
    """Two rays on the dimpled cell see no path: the command warns, and it and ``info`` say the
    lobe is 0 for want of rays (they said "the delta lobe only" / "a flat sample's")."""
    out = tmp_path / "b.nc"
    assert main(["brdf", "--rays", "2", "--batches", "2", "--theta-step", "30", "--phi-step", "30", "--bin-nm", "100",
                 "--triangles", "2000", "--no-plot", "--quiet", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "none of the 2 rays left the dips" in err and "no Monte Carlo path was seen in 2 rays" in err
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "no Monte Carlo path was seen" in text and "flat sample" not in text


def test_brdf_given_a_sweep_store_says_what_it_holds(tmp_path, capsys):
    """A `calidea sweep` store given to brdf --store: "holds a sweep of spectra" (it listed every
    field as differing, --bin-nm and --incidence among them though given alike)."""
    store = tmp_path / "s.zarr"
    assert main(["sweep", "--incidence", "0", "--rays", "64", "--batches", "2", "--triangles", "2000",
                 "--quiet", "--out", str(store)]) == 0
    capsys.readouterr()
    assert main(["brdf", "--incidence", "0", "10", "--triangles", "2000", "--rays", "64", "--batches", "2",
                 "--store", str(store), "--out", str(tmp_path / "t.nc"), "--quiet"]) == 2
    err = one_error_line(capsys, "brdf")
    assert "holds a sweep of spectra (calidea sweep), not a BRDF table" in err and "differs" not in err


def test_the_default_rays_are_rounded_to_the_batches_a_typed_count_is_not():
    """Left out, --rays is the command's default rounded down to a multiple of --batches (the
    user asked for no exact count: --batches 3 was refused over the 1e6 it never typed); typed,
    a count that does not divide is refused (and no suggestion is over the 2**36 limit)."""
    assert _common.rays(None, batches=3, default="1e6") == 999999
    assert _common.rays(None, batches=8, default="1e6") == 1000000
    with pytest.raises(ValueError, match="--rays 1000000 is not a multiple of --batches 3.*give 999999 or 1000002"):
        _common.rays("1e6", batches=3)
    with pytest.raises(ValueError, match=r"--rays 68719476736 is not a multiple of --batches 3.*give 68719476735$"):
        _common.rays(str(2 ** 36), batches=3)


def test_the_library_refuses_rays_that_batches_do_not_divide():
    """The owner of the rule is the library's ray count: measure() and brdf() refuse before any
    work (rays=65 in 2 batches measured 64)."""
    from calidea_mi.multiscale import brdf
    from calidea_mi.spectrometer.measure import check_inputs
    with pytest.raises(ValueError, match="rays 65 is not a multiple of batches 2"):
        check_inputs(15.0, rays=65, batches=2)
    with pytest.raises(ValueError, match="rays 65 is not a multiple of batches 2"):
        brdf(15.0, rays=65, batches=2)


def test_info_part_is_the_exrs_in_a_mixed_list(tmp_path, capsys):
    """--part with EXR and BRDF files applies to the EXRs (the README's mixed usage failed on the
    BRDF file)."""
    from calidea_mi import io as cio
    exr = tmp_path / "a.exr"
    cio.write_spectral_exr(exr, [450.0, 550.0], np.ones((4, 4, 2), dtype=np.float32))
    shipped = Path(__file__).resolve().parent.parent / "scenes" / "shield_brdf.nc"
    assert main(["info", "--part", "0", str(exr), str(shipped)]) == 0
    capsys.readouterr()
    assert main(["info", "--part", "1", str(exr), str(shipped)]) == 2       # the EXR has one part
    err = capsys.readouterr().err
    assert "--part must be in [0, 1)" in err and "BRDF" not in err


def test_fit_flat_takes_the_measurements_bin_width(tmp_path, capsys):
    """A flat spectrum of 50-nm bins (``spectrum --flat --bin-nm 50``) fitted with ``--bin-nm 50``
    recovers the paper's 180-nm period (the flat model ignored the flag: 181.0 +- 0.66 nm, the
    bins fitted as points); --rays with the flat model is refused (it was ignored)."""
    csv = tmp_path / "flat.csv"
    assert main(["spectrum", "--flat", "--bin-nm", "50", "--incidence", "15", "--rays", "4096", "--batches", "2",
                 "--quiet", "--out", str(csv)]) == 0
    for name, extra in (("given.json", ["--bin-nm", "50"]), ("recorded.json", [])):   # (the file's cli.bin_nm)
        out = tmp_path / name
        assert main(["fit", str(csv), *extra, "--no-plot", "--out", str(out)]) == 0
        report = json.loads(out.read_text())
        period = report["parameters"]["period_nm"]["value"] if "parameters" in report else None
        assert period is not None, json.dumps(report)[:500]
        assert abs(period - 180.0) < 0.01, (name, period)
    assert "the model's bins are 50 nm, as the files record" in capsys.readouterr().err
    assert main(["fit", str(csv), "--rays", "1000", "--no-plot", "--out", str(tmp_path / "g.json")]) == 2
    assert "--model flat traces no rays: drop --rays" in one_error_line(capsys, "fit")


def test_fit_refuses_a_cut_csv_and_a_doubled_column(tmp_path):
    """A calidea CSV cut short (its rows= line says more) and a header naming a column twice (the
    last 'reflectance' was fitted) are refused, as the spectrum reader refuses them."""
    from calidea_mi.fitting.measurement import Measurement
    cut = tmp_path / "cut.csv"
    cut.write_text("wavelength_nm,reflectance\n400,0.1\n410,0.2\n# incidence_deg=15\n# rows=3\n")
    with pytest.raises(ValueError, match="2 table rows, the file says rows=3"):
        Measurement.from_csv(cut)
    twice = tmp_path / "twice.csv"
    twice.write_text("# incidence_deg=15\nwavelength_nm,reflectance,reflectance\n400,0.1,0.9\n410,0.2,0.9\n")
    with pytest.raises(ValueError, match="duplicate column names"):
        Measurement.from_csv(twice)


def test_a_period_scan_refuses_a_stack_that_is_no_repeat(tmp_path, capsys):
    """``fit --periods`` repeats the stack's first two layers: a stack with a third kind of
    layer is refused (its other layers were dropped, unsaid)."""
    stack = tmp_path / "odd.json"
    stack.write_text(json.dumps({"incident": 1.0, "substrate": 1.56, "layers": [
        {"index": 1.56, "thickness_nm": 90}, {"index": 1.4, "thickness_nm": 90}, {"index": 1.56, "thickness_nm": 90},
        {"index": 1.4, "thickness_nm": 90}, {"index": 1.7, "thickness_nm": 50}]}))
    csv = tmp_path / "m.csv"
    csv.write_text("# incidence_deg=0\nwavelength_nm,reflectance\n" +
                   "".join(f"{w},{0.1 + 0.001 * i}\n" for i, w in enumerate(range(400, 700, 10))))
    assert main(["fit", str(csv), "--stack", str(stack), "--periods", "5,6", "--no-plot",
                 "--out", str(tmp_path / "f.json")]) == 2
    assert "--periods: the stack is not a repeat of its first 2 layers (layer 5" in one_error_line(capsys, "fit")


def test_fit_takes_the_dimpled_models_mesh_from_the_measured_files(tmp_path, capsys):
    """calidea fit --model dimpled traced the paper's 352 facets whatever mesh the spectrum was
    measured on: a spectrum of the default 20000-triangle mesh fitted to reduced chi^2 9, a
    scale 2 sigma off, with a warning blaming the model's rays. The model now takes the mesh
    the files record (a calidea spectrum's cli.preset / cli.triangles), says so, and refuses
    files that differ; files that record none keep the model's own."""
    from calidea_mi.commands.fit import _recorded_mesh
    from calidea_mi.geometry.mesh import MEASURE_TRIANGLES_PER_CELL

    def csv(name, *meta):
        path = tmp_path / name
        path.write_text("".join(f"# {m}\n" for m in meta) + "wavelength_nm,reflectance\n400,0.1\n410,0.2\n")
        return str(path)
    default = csv("a.csv", "cli.preset=None", "cli.triangles=None")
    assert _recorded_mesh([default]) == {"preset": None, "triangles_per_cell": MEASURE_TRIANGLES_PER_CELL}
    assert "the model's mesh is 20000 triangles a cell, as the files record" in capsys.readouterr().err
    assert _recorded_mesh([csv("b.csv", "cli.preset=paper", "cli.triangles=None")]) == {"preset": "paper",
                                                                                     "triangles_per_cell": None}
    assert _recorded_mesh([csv("c.csv", "cli.preset=None", "cli.triangles=2000")])["triangles_per_cell"] == 2000
    assert _recorded_mesh([csv("d.csv", "incidence_deg=15")]) == {}
    with pytest.raises(ValueError, match="the measured files record different meshes"):
        _recorded_mesh([default, str(tmp_path / "b.csv")])
