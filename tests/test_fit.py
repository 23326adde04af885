"""Fits (calidea_mi.fitting): synthetic recovery with honest error bars, exact derivatives
through the solver and through recorded ray paths, trade-offs and bounds reported."""
import json
import warnings

import numpy as np
import pytest

from calidea_mi.optics import Layer, Stack
from calidea_mi.spectrometer.forward import AccuracyWarning
from calidea_mi.fitting import BoundWarning, CorrelationWarning, Measurement, StackParameters, as_measurements, fit
from calidea_mi.fitting.ad import response_and_jacobian

WL = np.linspace(420.0, 700.0, 141)
TRUE = Stack.paper(thickness_nm=92.0, n_low=1.42)
SIGMA = 0.004


def _noisy(stack, angle, seed, sigma=SIGMA, wl=WL):
    rng = np.random.default_rng(seed)
    return stack.reflectance(wl, angle) + rng.normal(0.0, sigma, wl.shape)


def test_ad_jacobian_equals_finite_differences_of_the_numpy_solver():
    p = StackParameters.build(Stack.paper(), ["period_nm", "n_low", "gradient", "k"])
    x = np.array([183.0, 1.41, 0.03, 0.002])
    _, J = response_and_jacobian(p, x, WL, np.full(WL.shape, np.cos(np.radians(20))))
    for j, h in enumerate((1e-4, 1e-6, 1e-6, 1e-6)):
        up, dn = x.copy(), x.copy()
        up[j] += h
        dn[j] -= h
        fd = (p.stack_at(up).reflectance(WL, 20.0) - p.stack_at(dn).reflectance(WL, 20.0)) / (2 * h)
        np.testing.assert_allclose(J[j, :, 0], fd, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("weighted", [True, False])
def test_flat_recovery_is_within_its_reported_uncertainty(weighted):
    """Over noise draws the true values fall within 1 sigma about 68 % of the time (16 cases),
    all within 4 sigma; without stderr the noise comes from the residuals."""
    pulls = []
    for seed in range(8):
        y = _noisy(TRUE, 15.0, seed)
        m = Measurement(WL, y, np.full(WL.shape, SIGMA) if weighted else None, 15.0)
        r = fit(m, "flat", free="period_nm,n_low")
        pulls += [(r.best["period_nm"] - 184.0) / r.stderr[0], (r.best["n_low"] - 1.42) / r.stderr[1]]
        assert r.weighted is weighted
    pulls = np.abs(pulls)
    assert 0.4 <= np.mean(pulls < 1.0) <= 0.95, pulls
    assert np.all(pulls < 4.0), pulls


def test_a_model_that_misses_the_data_gets_honest_error_bars_and_a_warning():
    """Data with 4x the noise their stderr claims (or a model missing what made them): the
    chi^2 is improbable, so the fit warns and scales the uncertainties by sqrt(reduced chi^2)
    instead of returning error bars 4x too small; the pulls over noise draws then stay sane.
    Honest stderr: no warning, no scaling."""
    from calidea_mi.fitting import FitQualityWarning
    from calidea_mi.fitting.result import uncertainties
    pulls = []
    for seed in range(6):
        m = Measurement(WL, _noisy(TRUE, 15.0, 40 + seed, sigma=4 * SIGMA), np.full(WL.shape, SIGMA), 15.0)
        with pytest.warns(FitQualityWarning, match="scaled by sqrt"):
            r = fit(m, "flat", free="period_nm,n_low")
        assert 10 < r.reduced_chi2 < 25
        pulls += [(r.best["period_nm"] - 184.0) / r.stderr[0], (r.best["n_low"] - 1.42) / r.stderr[1]]
    assert np.all(np.abs(pulls) < 4.0), pulls
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitQualityWarning)
        honest = fit(Measurement(WL, _noisy(TRUE, 15.0, 3), np.full(WL.shape, SIGMA), 15.0), "flat",
                     free="period_nm,n_low")
    assert honest.reduced_chi2 < 2
    J = np.random.default_rng(1).normal(size=(50, 2))
    plain = np.linalg.inv(J.T @ J)
    np.testing.assert_allclose(uncertainties(J, np.full(50, 0.5), True)[0], plain, rtol=1e-9)
    np.testing.assert_allclose(uncertainties(J, np.full(50, 3.0), True)[0], plain * 9 * 50 / 48, rtol=1e-9)


def test_two_angles_fitted_together_and_periods_scanned():
    ms = [Measurement(WL, _noisy(TRUE, a, 10 + i), np.full(WL.shape, SIGMA), a) for i, a in enumerate((15.0, 45.0))]
    r = fit(ms, "flat", free="period_nm,n_low", stack=Stack.paper(n_layers=10), periods=[5, 6, 7])
    assert r.periods == 6
    assert len(r.curves) == 2 and r.curves[1]["incidence_deg"] == 45.0
    assert abs(r.best["period_nm"] - 184.0) < 4 * r.stderr[0]
    assert min(r.meta["period_scan"].values()) == pytest.approx(r.chi2)


def test_thickness_and_index_of_one_layer_trade_off_at_normal_incidence():
    """A 10-nm film (d << lambda) reflects through (n^2 - n_s^2) d alone: d and n trade off
    and are reported so; a 300-nm film (fringes: amplitude fixes n, position n d) is not."""
    def film_fit(thickness_nm):
        film = Stack([(1.5, thickness_nm)], 1.0, 1.5)
        true = Stack([(1.7, thickness_nm)], 1.0, 1.5)
        y = _noisy(true, 0.0, 3, sigma=1e-4)
        return fit(Measurement(WL, y, np.full(WL.shape, 1e-4), 0.0), "flat", free="d0_nm,n0", stack=film,
                   start={"n0": 1.6})
    with pytest.warns(CorrelationWarning, match="d0_nm and n0 trade off.*optical thickness"):
        r = film_fit(10.0)
    assert r.correlated_pairs()[0][:2] == ("d0_nm", "n0")
    assert abs(r.correlation[0, 1]) > 0.9
    with warnings.catch_warnings():
        warnings.simplefilter("error", CorrelationWarning)
        r2 = film_fit(300.0)
    assert r2.correlated_pairs() == [] and abs(r2.correlation[0, 1]) < 0.5
    assert r2.best["n0"] == pytest.approx(1.7, abs=5 * r2.stderr[1])


def test_an_optimum_on_its_bound_warns():
    m = Measurement(WL, _noisy(TRUE, 15.0, 4), np.full(WL.shape, SIGMA), 15.0)
    with pytest.warns(BoundWarning, match="n_low"):
        r = fit(m, "flat", free="period_nm,n_low", bounds={"n_low": (1.30, 1.38)}, start={"n_low": 1.35})
    assert r.on_bound == ["n_low"]
    assert r.best["n_low"] == pytest.approx(1.38)


def test_scale_and_background_are_recovered():
    y = 0.8 * TRUE.reflectance(WL, 15.0) + 0.03 + np.random.default_rng(5).normal(0, SIGMA, WL.shape)
    r = fit((WL, y, np.full(WL.shape, SIGMA)), "flat", free="period_nm,scale,background", incidence_deg=15.0,
            stack=Stack.paper(thickness_nm=91.0, n_low=1.42), starts=3)
    for name, true in (("period_nm", 184.0), ("scale", 0.8), ("background", 0.03)):
        assert abs(r.best[name] - true) < 4 * r.stderr[r.names.index(name)], (name, r.best[name])


def test_report_json_and_png(tmp_path):
    m = Measurement(WL, _noisy(TRUE, 15.0, 6), np.full(WL.shape, SIGMA), 15.0)
    r = fit(m, "flat", free="period_nm,n_low")
    r.save_json(tmp_path / "fit.json")
    r.plot(tmp_path / "fit.png")
    d = json.loads((tmp_path / "fit.json").read_text())
    assert d["parameters"]["period_nm"]["value"] == pytest.approx(r.best["period_nm"])
    assert d["parameters"]["n_low"]["stderr"] == pytest.approx(r.stderr[1])
    assert len(d["curves"][0]["residual"]) == len(WL)
    Stack.from_dict(d["stack"])  # the fitted stack is a valid stack file
    assert (tmp_path / "fit.png").read_bytes()[:4] == b"\x89PNG"


def test_measurement_from_csv_and_bad_inputs(tmp_path):
    from calidea_mi.spectrometer import MeasuredSpectrum
    y = _noisy(TRUE, 15.0, 7)
    MeasuredSpectrum(WL, y, np.full(WL.shape, SIGMA), meta={"incidence_deg": 15.0}).to_csv(tmp_path / "m.csv")
    m = Measurement.from_csv(tmp_path / "m.csv")
    assert m.incidence_deg == 15.0 and np.allclose(m.values, y) and m.stderr is not None
    with pytest.raises(ValueError, match="unknown parameter 'period'"):
        fit(m, "flat", free="period")
    with pytest.raises(ValueError, match="start value of n_low"):
        fit(m, "flat", free="n_low", start={"n_low": 5.0})
    (tmp_path / "bad.csv").write_text("wavelength_nm,foo\n400,1\n410,2\n")
    with pytest.raises(ValueError, match="needs columns wavelength_nm and reflectance"):
        Measurement.from_csv(tmp_path / "bad.csv", 15.0)
    with pytest.raises(ValueError, match="incidence_deg"):
        fit((WL, y), "flat", free="period_nm")


# ---------------------------------------------------------------- dimpled surface, recorded paths
DIMPLED_RAYS = 2 ** 14
BATCHES = 16  # the model's default: its paths are the engine's batches


@pytest.fixture(scope="module")
def dimpled():
    from calidea_mi.fitting.paths import DimpledModel
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return DimpledModel([15.0], Stack.paper(), rays=DIMPLED_RAYS, seed=3, bin_width_nm=10.0)


def _engine_with(engine, stack, **options):
    """The engine of ``engine``'s setup for another stack, plain Monte Carlo like the recorded
    paths (no flat-part control variate, where the engine has one)."""
    import gc
    import inspect
    from calidea_mi.spectrometer import ForwardEngine, ForwardSample
    gc.collect()  # see DimpledModel: no Dr.Jit array may be freed inside the table's dr.freeze recording
    if "flat_control" in inspect.signature(ForwardEngine).parameters:
        options.setdefault("flat_control", False)
    from calidea_mi.spectrometer import forward          # the rays the recorded paths replay
    for key, value in getattr(forward, "PLAIN_SAMPLING", {}).items():
        options.setdefault(key, value)
    s = engine.sample
    sample = ForwardSample(s.scene, [stack], s.z_top_um, s.z_bottom_um, s.cell, s.normals)
    return ForwardEngine(sample, engine.source, engine.detector, **options)


@pytest.fixture(scope="module")
def smooth():
    """A smooth-normal mesh: its recorded cos values are many, so the front side goes through
    the engine's table nodes ("grid"), the substrate side (a critical-angle kink) exactly."""
    from calidea_mi.fitting.paths import DimpledModel
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return DimpledModel([15.0], Stack.paper(), rays=DIMPLED_RAYS, seed=3, bin_width_nm=5.0, preset=None,
                            triangles_per_cell=600)


def test_recorded_paths_give_the_engine_spectrum_of_another_stack(dimpled):
    """Traced once with the paper's stack, the paths reproduce a full engine run (same seed)
    for a different stack: total and every bounce component."""
    p = StackParameters.build(Stack.paper(), ["period_nm", "n_low"])
    x = [176.0, 1.36]
    spectra, _ = dimpled.bin_spectra(p, x, jacobian=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = _engine_with(dimpled.engines[0], p.stack_at(x)).run(DIMPLED_RAYS, batches=BATCHES, seed=3)
    np.testing.assert_allclose(spectra[0], run.values, rtol=1e-4, atol=1e-7)
    _, _, per_batch = dimpled.bin_spectra(p, x, jacobian=False, per_batch=True)
    np.testing.assert_allclose(per_batch[:, 0].std(axis=0, ddof=1) / np.sqrt(BATCHES), run.stderr, rtol=1e-3, atol=1e-8)
    for k, name in ((1, "one_bounce"), (2, "two_bounce"), (3, "three_plus")):
        np.testing.assert_allclose(spectra[k], run.components[name], rtol=1e-4, atol=1e-7)
    assert spectra[2].max() > 1e-3  # the two-bounce sideband is there to compare


def test_gradient_through_recorded_paths_equals_finite_differences_of_full_reruns(dimpled):
    p = StackParameters.build(Stack.paper(), ["period_nm", "n_low"])
    x0 = np.array(p.start)
    _, d = dimpled.bin_spectra(p, x0)
    for j, h in ((0, 0.2), (1, 0.001)):
        runs = []
        for sign in (1, -1):
            x = x0.copy()
            x[j] += sign * h
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                runs.append(_engine_with(dimpled.engines[0], p.stack_at(x)).run(DIMPLED_RAYS, batches=BATCHES, seed=3).values)
        fd = (runs[0] - runs[1]) / (2 * h)
        np.testing.assert_allclose(d[j, 0], fd, atol=3e-3 * np.abs(fd).max())


def test_recorded_paths_interpolate_only_within_the_table_bound_else_evaluate_exactly(smooth):
    """Through the table nodes where the pilot estimate keeps the table within its bound (the
    paper's stack), at the recorded cos values where it would not (a 20-um top layer: angular
    fringes far finer than the cos grid), as the forward engine does: both reproduce an engine
    run with the same seed (held exact for the thick layer), and the interpolated table would
    not have for the thick layer."""
    paper = StackParameters.build(Stack.paper(), ["period_nm"])
    thick = StackParameters.build(Stack.paper(), ["d0_nm"])
    assert smooth.meta["table_modes"] == [["grid", "exact"]]
    assert smooth.modes(paper, paper.start) == ("grid", "exact")
    assert smooth.modes(thick, [20000.0]) == ("exact", "exact")
    eng = smooth.engines[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = _engine_with(eng, paper.stack_at(paper.start)).run(DIMPLED_RAYS, batches=BATCHES, seed=3)
        # (on the model's own nodes: the engine alone gives a 20-um layer's fringes more)
        exact = _engine_with(eng, thick.stack_at([20000.0]), table_bound=1e-12, wavelengths_per_bin=eng.per_bin)
        run_thick = exact.run(DIMPLED_RAYS, batches=BATCHES, seed=3)
    assert exact.exact_tables == {0, 1}
    np.testing.assert_allclose(smooth.bin_spectra(paper, paper.start, jacobian=False)[0][0], run.values,
                               rtol=1e-4, atol=1e-7)
    with pytest.warns(AccuracyWarning, match="fringes .* more wavelength nodes"):
        got = smooth.bin_spectra(thick, [20000.0], jacobian=False)[0][0]
    np.testing.assert_allclose(got, run_thick.values, rtol=1e-6, atol=1e-12)   # the same exact arithmetic
    interpolated = smooth.bin_spectra(thick, [20000.0], jacobian=False, modes=("grid", "exact"))[0][0]
    # the interpolated table misses the engine by several times the tolerance of the paper stack
    assert np.max(np.abs(interpolated - run_thick.values)) > 3 * (1e-4 * run_thick.values.max() + 1e-7)


def test_recorded_paths_refuse_an_exact_evaluation_too_large(smooth, monkeypatch):
    from calidea_mi.fitting import paths
    monkeypatch.setattr(paths, "MAX_EXACT_POINTS", 1000)
    thick = StackParameters.build(Stack.paper(), ["d0_nm"])
    with pytest.raises(ValueError, match="would miss its error bound.*exact evaluation at the .* recorded cos values"):
        smooth.bin_spectra(thick, [20000.0], jacobian=False)


def test_dimpled_recovery_from_a_spectrum_of_another_seed_and_mesh(dimpled):
    """Data: the engine on a 600-triangle smooth-normal mesh, seed 11, noise added; the fit:
    the 352-triangle paper mesh traced once with seed 3. Period and scale within 3 sigma."""
    from calidea_mi.spectrometer import measure
    true = Stack.paper(thickness_nm=92.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = measure(15.0, rays=2 ** 15, batches=4, seed=11, stack=true, triangles_per_cell=600, bin_width_nm=10.0)
    rng = np.random.default_rng(0)
    sigma = np.maximum(data.stderr, 0.005)
    m = Measurement(data.wavelength_nm, data.values + rng.normal(0, 0.005, data.values.shape), sigma, 15.0)
    dimpled.measurements = [m]
    r = fit(m, dimpled, free="period_nm,scale")
    assert abs(r.best["period_nm"] - 184.0) < 3 * r.stderr[0] + 0.5, (r.best, r.stderr)
    assert r.stderr[0] < 2.0
    assert abs(r.best["scale"] - 1.0) < 3 * r.stderr[1] + 0.03


def test_an_unweighted_dimpled_fit_warns_that_the_models_error_is_not_in_the_weights(dimpled):
    """Without the data's stderr the model's covariance cannot enter the weights, and the
    residuals' white scatter understates a mostly-common-scale error: the fit says so."""
    from calidea_mi.fitting import FitQualityWarning
    wl = dimpled.centers_nm
    m = Measurement(wl, 0.05 + 0.2 * np.exp(-0.5 * ((wl - 560.0) / 20.0) ** 2), None, 15.0)
    dimpled.measurements = [m]
    with pytest.warns(FitQualityWarning, match="no stderr"):
        fit(m, dimpled, free="scale")
    weighted = Measurement(m.wavelength_nm, m.values, np.full(m.values.shape, 1e-3), 15.0)
    dimpled.measurements = [weighted]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit(weighted, dimpled, free="scale")
    assert not any("no stderr" in str(w.message) for w in caught)


def test_a_models_bins_are_the_measurements_bins():
    """A spectrometer's 5-nm bins centred at 382.5 ... 777.5 nm: the model's bins are the same
    (compared bin for bin, not bin means interpolated half a bin away)."""
    from calidea_mi.fitting.paths import DimpledModel
    wl = np.arange(382.5, 780.0, 5.0)
    m = Measurement(wl, np.full(wl.shape, 0.1), np.full(wl.shape, 0.01), 15.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = DimpledModel.for_measurements([m], Stack.paper(), rays=2 ** 8, bin_width_nm=5.0)
    np.testing.assert_allclose(model.centers_nm, wl)


def test_dimpled_fit_weighs_the_models_own_monte_carlo_error():
    """Data far less noisy than the model (2^17 rays against the model's 2^11, same mesh): with
    the model's error covariance from its source batches in the weights, chi^2 pooled over
    five draws (a new trace seed and data noise each) lies within the chi^2 law of its dof, and the
    true values within the reported uncertainties (the pulls' sum of squares within the chi^2
    law of their number). The model's stderr is the spread of its batches, as the engine's."""
    from calidea_mi.fitting.paths import DimpledModel
    from calidea_mi.spectrometer import measure
    from scipy.stats import chi2 as chi2_law
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = measure(15.0, rays=2 ** 17, batches=8, seed=11, stack=Stack.paper(thickness_nm=92.0), preset="paper",
                       bin_width_nm=20.0)
    chi2, dof, pulls = 0.0, 0, []
    for seed in range(5):
        noise = 1e-4
        y = data.values + np.random.default_rng(seed).normal(0.0, noise, data.values.shape)
        m = Measurement(data.wavelength_nm, y, np.hypot(data.stderr, noise), 15.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = DimpledModel([15.0], Stack.paper(), rays=2 ** 11, seed=seed, bin_width_nm=20.0)
        model.measurements = [m]
        r = fit(m, model, free="period_nm,scale")
        assert r.meta["model_error_in_weights"]
        assert np.median(r.curves[0]["model_stderr"] / m.stderr) > 2.5   # the model's error dominates
        chi2, dof = chi2 + r.chi2, dof + r.dof
        pulls += [(r.best["period_nm"] - 184.0) / r.stderr[0], (r.best["scale"] - 1.0) / r.stderr[1]]
    assert chi2_law.ppf(1e-3, dof) < chi2 < chi2_law.ppf(1 - 1e-3, dof), (chi2, dof)
    pulls = np.array(pulls)
    assert np.all(np.abs(pulls) < 4.0), pulls
    assert chi2_law.ppf(1e-3, len(pulls)) < np.sum(pulls ** 2) < chi2_law.ppf(1 - 1e-3, len(pulls)), pulls


def test_cli_fit_writes_report_and_plot_and_names_bad_flags(tmp_path, capsys):
    from calidea_mi.cli import main
    from calidea_mi.spectrometer import MeasuredSpectrum
    y = _noisy(TRUE, 15.0, 8)
    MeasuredSpectrum(WL, y, np.full(WL.shape, SIGMA), meta={"incidence_deg": 15.0}).to_csv(tmp_path / "m.csv")
    out = tmp_path / "fit.json"
    assert main(["fit", str(tmp_path / "m.csv"), "--free", "period_nm,n_low", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert abs(d["parameters"]["period_nm"]["value"] - 184.0) < 4 * d["parameters"]["period_nm"]["stderr"]
    assert (tmp_path / "fit.png").is_file()
    capsys.readouterr()
    assert main(["fit", str(tmp_path / "m.csv"), "--free", "period,n_low", "--out", str(tmp_path / "b.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calidea fit: error: --free") and "\n" not in err
    assert main(["fit", str(tmp_path / "m.csv"), "--incidence", "15", "45"]) == 2
    assert "--incidence" in capsys.readouterr().err


# ---------------------------------------------------------------- features and design
def test_feature_fit_inverts_the_closed_forms_and_predicts_the_45_degree_sideband_on_the_long_side():
    from calidea_mi.bragg import bragg_wavelength_nm, double_reflection_wavelength_nm
    from calidea_mi.fitting import fit_features
    a, n = 180.0, 1.48
    f = fit_features(bragg_wavelength_nm(a, n, 15.0), double_reflection_wavelength_nm(a, n, 15.0), 15.0)
    assert f.period_nm == pytest.approx(a, rel=1e-8) and f.n_mean == pytest.approx(n, rel=1e-8)
    assert f.correlation < -0.9  # period and index trade off along the bands' positions
    paper = fit_features(560.0, 500.0, 15.0)  # the paper's measured 15-degree spectrum
    at45 = paper.predict(45.0)
    assert paper.predict(15.0)["sideband_side"] == "short" and at45["sideband_side"] == "long"
    assert at45["sideband_nm"] - at45["main_nm"] > 3 * np.hypot(at45["sideband_stderr"], at45["main_stderr"])


def test_spectral_features_find_sub_bin_peaks():
    from calidea_mi.fitting import spectral_features
    wl = np.arange(400.0, 700.0, 5.0)
    total = 0.3 * np.exp(-0.5 * ((wl - 561.3) / 15) ** 2) + 0.02 * np.exp(-0.5 * ((wl - 498.0) / 10) ** 2)
    f = spectral_features(wl, total)
    assert f["main_nm"] == pytest.approx(561.3, abs=0.6) and f["sideband_nm"] == pytest.approx(498.0, abs=1.5)
    assert f["ratio"] == pytest.approx(0.02 / 0.3, rel=0.1)


def test_design_reaches_reachable_colour_targets():
    """Targets made by a known stack (period 176 nm) are met from the paper's start (184 nm)."""
    from calidea_mi import color
    from calidea_mi.fitting import design
    wl = np.arange(380.0, 781.0, 5.0)
    goal = Stack.paper(thickness_nm=88.0)
    rgb = {a: color.XYZ_to_srgb(goal.reflectance(wl, a) @ color.weighting_matrix(wl), chromatic_adaptation=None)
           for a in (15.0, 45.0)}
    r = design("period_nm", target_srgb=rgb)
    assert r["x"]["period_nm"] == pytest.approx(176.0, abs=0.2)
    dom = {a: color.dominant_wavelength(wl, goal.reflectance(wl, a)).wavelength_nm for a in (15.0, 45.0)}
    r2 = design("period_nm", target_dominant_nm=dom)
    for a in (15.0, 45.0):
        assert abs(r2["achieved"][f"dominant@{a:g}"] - dom[a]) <= 2.0
    # what design reports is what color reads off its stack (its white had been on colour's 1-nm
    # grid: a 400-nm goal reported met, 398 nm by color.dominant_wavelength)
    r3 = design("period_nm", target_dominant_nm={0: 400.0})
    read = color.dominant_wavelength(r3["wavelength_nm"], r3["stack"].reflectance(r3["wavelength_nm"], 0.0))
    assert abs(read.wavelength_nm - r3["achieved"]["dominant@0"]) < 0.05, (read, r3["achieved"])


# ---------------------------------------------------------------- refusals of bad input
@pytest.mark.parametrize("text, message", [
    ("400,0.1\n410,nan\n420,0.3\n", r"bad\.csv: reflectance at line 3 is nan"),
    ("400,0.1\n410,x\n", r"bad\.csv line 3, column reflectance: 'x' is not a number"),
    ("400,0.1\n400,0.2\n", r"bad\.csv: wavelength_nm at line 3 is 400, not above the 400 before it"),
    ("410,0.1\n400,0.2\n", r"bad\.csv: wavelength_nm at line 3 is 400, not above the 410"),
    ("nan,0.1\n400,0.2\n", r"bad\.csv: wavelength_nm at line 2 is nan"),
    ("400,0.1\n410\n", r"bad\.csv line 3: 1 cells, but the header has 2 columns"),
])
def test_a_bad_measurement_csv_names_the_file_line_and_column(tmp_path, text, message):
    (tmp_path / "bad.csv").write_text("wavelength_nm,reflectance\n" + text)
    with pytest.raises(ValueError, match=message):
        Measurement.from_csv(tmp_path / "bad.csv", 15.0)


def test_a_measurement_csv_is_read_as_every_calidea_csv(tmp_path):
    """One reader of CSV text (files.csv_lines): a binary file is refused in one line (it
    raised a UnicodeDecodeError), a user's file without a final newline is still read, and the
    ``# key = value`` lines give the incidence."""
    (tmp_path / "bin.csv").write_bytes(bytes(range(128, 256)))
    with pytest.raises(ValueError, match=r"bin\.csv: not a CSV text file \(UnicodeDecodeError\)"):
        Measurement.from_csv(tmp_path / "bin.csv", 15.0)
    (tmp_path / "m.csv").write_text("# incidence_deg = 30\nwavelength_nm,reflectance\n400,0.1\n410,0.2")
    m = Measurement.from_csv(tmp_path / "m.csv")
    assert m.incidence_deg == 30.0 and m.values.tolist() == [0.1, 0.2]


def test_bad_measurement_arrays_name_the_array_and_index():
    from calidea_mi.fitting import as_measurements
    with pytest.raises(ValueError, match=r"measurement: values at index 2 is inf"):
        Measurement([400, 410, 420], [0.1, 0.2, np.inf], None, 15.0)
    with pytest.raises(ValueError, match=r"measurement: wavelength_nm at index 1 is nan"):
        Measurement([400, np.nan], [0.1, 0.2], None, 15.0)
    with pytest.raises(ValueError, match=r"measurement: stderr at index 0 is -1\.0"):
        Measurement([400, 410], [0.1, 0.2], [-1, 0.1], 15.0)
    with pytest.raises(ValueError, match=r"a dict needs keys wavelength_nm and values .*missing values in "
                                         r"\['reflectance', 'wavelength_nm'\]"):
        as_measurements({"wavelength_nm": [400, 410], "reflectance": [0.1, 0.2]}, 15.0)   # was KeyError: 'values'


def test_a_measurement_given_twice_is_refused(tmp_path, monkeypatch):
    """The same file (however spelled) or object twice was fitted as two independent
    measurements: error bars 1/sqrt(2) too small."""
    import calidea_mi.fitting.solve as solve
    monkeypatch.setattr(solve, "least_squares_fit", _must_not_fit)
    path = tmp_path / "m.csv"
    path.write_text("# incidence_deg=15\nwavelength_nm,reflectance\n400,0.1\n410,0.2\n420,0.3\n")
    again = tmp_path / "sub" / ".." / "m.csv"
    with pytest.raises(ValueError, match=r"^measurement: the file '.*/sub/\.\./m.csv' is given twice"):
        fit([str(path), again])
    m = Measurement(WL, np.full(WL.shape, 0.1), None, 15.0)
    with pytest.raises(ValueError, match=r"^measurement: item 1 \(the same object as an earlier one\) is given twice"):
        fit([m, m])
    assert len(as_measurements([str(path), m])) == 2


def test_an_incidence_other_than_the_files_is_warned(tmp_path):
    """A tester fitted a file whose header says 15 deg at --incidence 45, silently: the given
    incidence is still used (the README documents the override), with a warning that says so;
    the same incidence, or a file without one, is quiet."""
    import warnings
    path = tmp_path / "m.csv"
    path.write_text("# incidence_deg=15\nwavelength_nm,reflectance\n400,0.1\n410,0.2\n420,0.3\n")
    with pytest.warns(UserWarning, match=r"m.csv records incidence_deg=15; fitting it at the incidence given, 45 deg"):
        assert Measurement.from_csv(path, 45.0).incidence_deg == 45.0
    from calidea_mi.spectrometer import MeasuredSpectrum
    spectrum = MeasuredSpectrum(WL, np.full(WL.shape, 0.1), np.full(WL.shape, 0.01), meta={"incidence_deg": 15})
    with pytest.warns(UserWarning, match="the spectrum records incidence_deg=15"):
        Measurement.from_spectrum(spectrum, 30.0)
    bare = tmp_path / "bare.csv"
    bare.write_text("wavelength_nm,reflectance\n400,0.1\n410,0.2\n420,0.3\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Measurement.from_csv(path, 15.0), Measurement.from_csv(bare, 45.0), Measurement.from_spectrum(spectrum, 15)


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(model="dimpled", rays=1e15), ValueError, r"rays 1e\+15 is too many for one run: at most 2\*\*36"),
    (dict(starts=10 ** 9), ValueError, "starts must be <= 100, got 1000000000"),   # the CLI's --starts limit
    (dict(free=42), TypeError, r"^free must be a parameter name.*got 42$"),
    (dict(free=["period_nm", 3]), TypeError, r"^free must be .*got \('period_nm', 3\)$"),
    (dict(periods=[0]), ValueError, r"periods must be >= 1, got 0"),
    (dict(periods=[5, 6, 5]), ValueError, r"^periods repeats 5: give each number of periods once"),  # was accepted
    (dict(stack=Stack([], 1.0, 1.56)), ValueError, r"stack: it has no layers to fit"),
    (dict(bin_width_nm=0), ValueError, r"bin_width_nm must be > 0, got 0"),         # 0 and NaN were taken
    (dict(bin_width_nm=float("nan")), ValueError, r"bin_width_nm must be a finite number"),
])
def test_fit_refuses_bad_options_before_any_work(kwargs, error, message, monkeypatch):
    import calidea_mi.fitting.solve as solve
    monkeypatch.setattr(solve, "least_squares_fit", _must_not_fit)   # refused before any fit
    m = Measurement(WL, np.full(WL.shape, 0.1), None, 15.0)
    with pytest.raises(error, match=message):
        fit(m, **{"model": "flat", **kwargs})


def _must_not_fit(*args, **kwargs):
    raise AssertionError("fitted before the options were checked")


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(target_dominant_nm={15: np.nan}), ValueError, r"^target_dominant_nm\[15\] must be a finite number, got nan$"),
    (dict(target_dominant_nm={15: "550"}), ValueError, r"^target_dominant_nm\[15\] must be a finite number, got '550'$"),
    (dict(target_dominant_nm={15: 1000}), ValueError, r"^target_dominant_nm\[15\] must be <= 830"),
    (dict(target_srgb={15: [1, 2]}), ValueError, r"^target_srgb\[15\] must be three finite numbers .*got \[1, 2\]$"),
    (dict(target_srgb={95: [0.1, 0.2, 0.3]}), ValueError, r"^target_srgb: incidence 95 must be < 90"),
    (dict(target_srgb=[0.1, 0.2, 0.3]), TypeError, r"^target_srgb must be a dict"),
    # was a MemoryError (4e8 points): the grid is capped like spectral.SpectralBins' bins
    (dict(target_dominant_nm={15: 550}, wavelength_nm=np.arange(380, 780, 1e-3)), ValueError,
     r"^wavelength_nm has 4e\+05 points; at most 100000"),
    (dict(target_dominant_nm={15: 550}, wavelength_nm=[500.0, 400.0]), ValueError,
     r"^wavelength_nm must be two or more increasing"),
    (dict(target_dominant_nm={15: 550}, free=42), TypeError, r"^free must be a parameter name.*got 42$"),
])
def test_design_refuses_bad_targets_before_any_work(kwargs, error, message, monkeypatch):
    import scipy.optimize
    from calidea_mi.fitting import design
    monkeypatch.setattr(scipy.optimize, "least_squares", _must_not_fit)
    with pytest.raises(error, match=message):
        design(**{"free": "period_nm", **kwargs})


@pytest.mark.parametrize("model, match", [
    ("flat", r"unknown option\(s\) bogus for model='flat'; it takes: none"),          # was ignored
    ("dimpled", r"unknown option\(s\) bogus for model='dimpled'; it takes: .*rays"),   # refused after the mesh
])
def test_unknown_model_options_are_refused(model, match):
    with pytest.raises(TypeError, match=match):
        fit((WL, _noisy(TRUE, 15.0, 7)), model, "period_nm", incidence_deg=15, bogus=3)


def test_the_models_bin_width_is_used_and_wide_bins_are_averaged_well(monkeypatch):
    """A tester found fit(..., "dimpled", bin_width_nm=...) ignored (the dimpled model kept its
    own 5 nm), and the flat model averaged a bin over two nodes: a 50-nm bin 13 % off at a steep
    edge. The flat model's bin means now match a 2001-point rule; the dimpled model gets the
    width."""
    from calidea_mi.fitting.models import FlatModel
    import calidea_mi.fitting.paths as paths
    stack = Stack.paper()
    wl = np.array([405.0, 455.0, 505.0, 555.0, 605.0])
    model = FlatModel([Measurement(wl, np.full(wl.shape, 0.1), None, 15.0)], bin_width_nm=50.0)
    params = StackParameters.build(stack, ["period_nm"], None, None)
    got = model.evaluate(params, params.start, jacobian=False)[0]
    truth = [np.trapezoid(stack.reflectance(np.linspace(c - 25, c + 25, 2001), 15.0), dx=50 / 2000) / 50 for c in wl]
    np.testing.assert_allclose(got, truth, atol=2e-5)
    seen = {}

    class Built(Exception):
        pass

    def built(cls, meas, st, **kw):
        seen.update(kw)
        raise Built
    monkeypatch.setattr(paths.DimpledModel, "for_measurements", classmethod(built))
    with pytest.raises(Built):
        fit(Measurement(wl, np.full(wl.shape, 0.1), None, 15.0), "dimpled", ["period_nm"], bin_width_nm=20.0)
    assert seen["bin_width_nm"] == 20.0


def test_an_incidence_line_that_is_no_number_is_named(tmp_path):
    """``# incidence_deg=abc`` said "could not convert string to float: 'abc'"; given at the
    command line (--incidence) the file's line is not needed."""
    path = tmp_path / "m.csv"
    path.write_text("# incidence_deg=abc\nwavelength_nm,reflectance\n400,0.1\n410,0.2\n420,0.3\n")
    with pytest.raises(ValueError, match=r"m.csv: its '# incidence_deg=' line gives 'abc', not a number; .*--incidence"):
        Measurement.from_csv(path)
    assert Measurement.from_csv(path, 20.0).incidence_deg == 20.0


def test_more_free_parameters_than_data_points_is_refused():
    """Two points and three free parameters returned finite error bars (0.03, 0.012, 0.16) with
    dof 1: the SVD of a 2 x 3 Jacobian drops the direction the data cannot see. Refused now;
    as many points as parameters still fits."""
    wl = np.array([500.0, 600.0])
    y = Stack.paper().reflectance(wl, 15.0) + 0.01
    with pytest.raises(ValueError, match=r"^free: 3 free parameters \(period_nm, n_low, scale\) for 2 data point"):
        fit((wl, y, [0.01, 0.01]), "flat", free="period_nm,n_low,scale", incidence_deg=15.0)
    r = fit((wl, y, [0.01, 0.01]), "flat", free="period_nm,scale", incidence_deg=15.0)
    assert np.all(np.isfinite(r.values))


def test_a_free_parameter_must_act_on_the_stack_as_named():
    """A free index or k on a dispersive layer replaced its material by one constant (n at 550
    nm): noise-free data made by that very stack fitted to chi^2 31, k on its bound. A parameter
    that sets no layer (n_low / d_low_nm of a one-layer stack) raised an IndexError; a gradient
    of one layer failed deep in the solver. Each is refused naming the parameter; the same
    stack's thicknesses still fit its own data exactly."""
    wl = np.arange(400.0, 701.0, 10.0)
    dispersive = Stack.periodic([Layer("chitin_leertouwer", 90.0), Layer(1.40, 90.0)], 6, 1.0, "chitin_leertouwer")
    data = (wl, dispersive.reflectance(wl, 15.0), np.full(wl.shape, 1e-3))
    for free in ("k_high", "n_high", "k"):
        with pytest.raises(ValueError, match=rf"free: {free} sets one constant index for layer 0, whose material "
                                             rf"chitin_leertouwer is dispersive"):
            fit(data, "flat", free=free, stack=dispersive, incidence_deg=15.0)
    exact = fit(data, "flat", free="d_low_nm", stack=dispersive, incidence_deg=15.0, start={"d_low_nm": 92.0})
    assert abs(exact.best["d_low_nm"] - 90.0) < 1e-3 and exact.reduced_chi2 < 1e-6, exact.best
    one = Stack([Layer(1.5, 300.0)], 1.0, 1.0)
    for free, why in (("n_low", "it sets the odd layers"), ("d_low_nm", "it sets the odd layers"),
                      ("gradient", "a gradient needs two layers")):
        with pytest.raises(ValueError, match=rf"free: {free} sets no layer of this 1-layer stack \({why}"):
            fit((wl, one.reflectance(wl, 0.0)), "flat", free=free, stack=one, incidence_deg=0.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(main_nm=np.nan), "main_nm must be a finite number, got nan"),       # scipy: "initial guess ..."
    (dict(tolerance_nm=0.0), r"tolerance_nm must be > 0, got 0.0"),            # scipy: "residuals not finite"
    (dict(incidence_deg=-30.0), r"incidence_deg must be >= 0, got -30.0"),     # returned a = 178 nm
])
def test_fit_features_refuses_bad_positions_by_name(kwargs, match):
    from calidea_mi.fitting import fit_features
    from calidea_mi.fitting.features import bragg_wavelength_nm, double_reflection_wavelength_nm
    with pytest.raises(ValueError, match=match):
        fit_features(**kwargs)
    main, side = bragg_wavelength_nm(180.0, 1.48, 15.0), double_reflection_wavelength_nm(180.0, 1.48, 15.0)
    assert fit_features(main, side, 15.0).period_nm == pytest.approx(180.0, rel=1e-6)    # (round trip)


def test_a_spectrum_in_micrometres_is_warned():
    """A tester fitted wavelengths in um as nm: the fit ran, warning only of its chi^2."""
    wl = np.linspace(0.4, 0.7, 31)
    with pytest.warns(UserWarning, match=r"wavelength_nm spans 0.4-0.7: micrometres\? .* in nm"):
        Measurement(wl, np.full(wl.shape, 0.1), None, 15.0)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Measurement(wl * 1000.0, np.full(wl.shape, 0.1), None, 15.0)


def test_the_seed_reaches_the_dimpled_models_trace():
    """fit(..., "dimpled", seed=s) seeded only the multi-start points: the model's one trace
    kept seed 0, so fits repeated over seeds (to check their error bars) met one realisation
    of the model's noise (a tester's five fits: the same scale, 2 sigma off). Each seed now
    traces its own rays, as the CLI's --seed says."""
    from calidea_mi.spectrometer import measure
    m = measure(15.0, rays=2 ** 12, batches=4, preset="paper", bin_width_nm=20.0, seed=5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fits = [fit(m, "dimpled", free="scale", rays=2 ** 12, seed=s, bin_width_nm=20.0) for s in (0, 1)]
    assert [f.meta["model_meta"]["seed"] for f in fits] == [0, 1]
    assert fits[0].values[0] != fits[1].values[0]


def test_a_fits_warnings_reach_its_result():
    """The data's missing stderr (with the dimpled model, whose own error is then not in the
    weights) was said on the console but not in the result, its summary or its JSON report:
    a scale 4 sigma off came with warnings only about trade-offs. Every warning raised while
    fitting is in FitResult.warnings now, and still raised."""
    from calidea_mi.spectrometer import measure
    m = measure(15.0, rays=2 ** 12, batches=4, preset="paper", bin_width_nm=20.0, seed=5)
    with pytest.warns(UserWarning, match="the data carry no stderr"):
        r = fit((m.wavelength_nm, m.values), "dimpled", free="scale", incidence_deg=15.0, rays=2 ** 12,
                bin_width_nm=20.0)
    assert any("the data carry no stderr" in w for w in r.warnings), r.warnings
    assert "the data carry no stderr" in r.summary() and "the data carry no stderr" in json.dumps(r.to_dict())


def test_design_names_a_target_angle_its_model_has_no_trace_at():
    """A dimpled model traced at 15 deg with a 45-deg target failed with a bare "45.0 is not in
    list" from deep inside design."""
    from calidea_mi.fitting import design
    from calidea_mi.fitting.paths import DimpledModel
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = DimpledModel([15.0], Stack.paper(), rays=2 ** 10, bin_width_nm=20.0)
    with pytest.raises(ValueError, match=r"design: a target at 45 deg, where the model has no trace \(its "
                                         r"incidences: 15\)"):
        design("period_nm", target_dominant_nm={45: 480.0}, model=model)
