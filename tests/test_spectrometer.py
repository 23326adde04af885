"""Rungs 5-7: the spectrometer's two engines, against each other, against closed forms and
conservation laws, and the physics of the paper (Eq. 2, 4, 5)."""
import math

import numpy as np
import pytest

import calidea_mi as cm
from calidea_mi.bragg import bragg_wavelength_nm, double_reflection_wavelength_nm, period_and_mean_index
from calidea_mi.geometry import DimpleLattice
from calidea_mi.spectrometer import (Detector, ForwardEngine, ForwardSample, MeasuredSpectrum, Source,
                                     SpectralBins, measure)
from calidea_mi.spectrometer.forward import PLAIN_SAMPLING, _gauss_legendre_nodes, nodes_per_bin

PAPER = cm.Stack.paper()
BINS5 = SpectralBins.uniform(380, 780, 5)



def _setup(theta, bins=BINS5, **det):
    return Source(incidence_deg=theta), Detector(bins=bins, **det)


def test_flat_sample_gives_R_flat_exactly(jit):
    """All wavelengths share each path, and every ray meets the same flat stack: no noise."""
    for theta in (15.0, 45.0):
        src, det = _setup(theta)
        res = ForwardEngine(ForwardSample.flat(PAPER), src, det).run(rays=4096, batches=4)
        nodes, w = _gauss_legendre_nodes(det.bins, nodes_per_bin(det.bins))
        exact = (PAPER.reflectance(nodes, theta) * w).reshape(-1, nodes_per_bin(det.bins)).sum(1)
        assert np.all(res.stderr == 0)
        np.testing.assert_allclose(res.values, exact, atol=2e-6)
        np.testing.assert_allclose(res.components["one_bounce"], res.values)
        assert res.meta["n_detected"] == 4096


def test_the_flat_reference_is_the_sources_polarization(jit):
    """With an s- or p-polarized source the flat sample measures R_s or R_p (the engine's Stokes
    vectors), and the spectrum's ``flat`` reference is that R, not the unpolarized mean (a
    sweep's flat had read 0.40 beside a measured 0.60 = R_s at 45 deg); with an analyzer the
    reference is not given (None) rather than wrong."""
    theta = 45.0
    nodes, w = _gauss_legendre_nodes(BINS5, nodes_per_bin(BINS5))
    for pol in ("s", "p"):
        src = Source(incidence_deg=theta, polarization=pol)
        res = ForwardEngine(ForwardSample.flat(PAPER), src, Detector(bins=BINS5)).run(rays=4096, batches=4)
        exact = (PAPER.reflectance(nodes, theta, pol) * w).reshape(-1, nodes_per_bin(BINS5)).sum(1)
        # the engine, independently: within its response table's measured interpolation error
        np.testing.assert_allclose(res.values, exact, atol=res.meta["table_error"] + 1e-6)
        np.testing.assert_allclose(res.flat, exact, rtol=1e-12)
    assert np.abs(exact - PAPER.reflectance(nodes, theta).reshape(-1, nodes_per_bin(BINS5)).mean(1)).max() > 0.05
    analyzed = ForwardEngine(ForwardSample.flat(PAPER), Source(incidence_deg=theta, polarization="s"),
                             Detector(bins=BINS5, analyzer_deg=30.0)).run(rays=4096, batches=4)
    assert analyzed.flat is None


def test_perfect_mirror_dimples_conserve_energy_over_the_hemisphere(jit):
    """A lossless plasma substrate (n = 0, k > 0) reflects everything: a detector covering the
    hemisphere collects all the power, through any number of bounces."""
    mirror = cm.Stack([], 1.0, (0.0, 5.0))
    assert np.allclose(mirror.reflectance([400.0, 700.0], [0.0, 60.0]), 1.0)
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), mirror, triangles_per_cell=2000)
    src = Source(incidence_deg=15.0)
    det = Detector(distance_um=1e3, aperture_um=1e9, shape="disk", bins=SpectralBins.uniform(400, 700, 50))
    assert det.half_angle_deg() > 89.9
    res = ForwardEngine(smp, src, det, collapse=0.0, max_bounces=32).run(rays=8192, batches=2)
    lost = res.meta["n_too_many_bounces"] + res.meta["n_lost_down"]
    assert lost == 0
    np.testing.assert_allclose(res.values, 1.0, atol=1e-5)
    # some light really bounced more than once in the dips
    assert res.components["two_bounce"].mean() > 0.01


def test_power_balance_of_the_ray_tree(jit):
    """A bare chitin interface (R and T flat in wavelength, so band means are exact): detected
    power (hemisphere detector) + power lost into the substrate's depth = source power, with
    every transmitted successor followed through the dips. The identity holds ray by ray for
    the plain estimator; the variance levers (the flat part post-stratified with its exact
    share, thinned, the beam drawn cell by cell) keep it only in the mean, within error bars."""
    bare = cm.Stack([], 1.0, 1.56)
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), bare, triangles_per_cell=2000)
    det = Detector(polar_deg=0.0, distance_um=1e3, aperture_um=1e9, shape="disk",
                   bins=SpectralBins.uniform(400, 700, 50))

    def engine(**kw):
        return ForwardEngine(smp, Source(incidence_deg=15.0), det, collapse=0.0, max_bounces=32, **kw)
    # the tree's bookkeeping carries unpolarized (s/p-mean) powers, so balance them in that mode
    res = engine(polarization="average", **PLAIN_SAMPLING).run(rays=8192, batches=8)
    assert res.meta["transmission"] and res.meta["n_split"] > 8192
    m = res.meta
    balance = res.values + m["lost_down_flux"] + m["missed_detector_flux"] \
        + m["too_many_bounces_flux"] + m["collapsed_flux"] + m["absorbed_flux"]
    np.testing.assert_allclose(balance, 1.0, atol=1e-6)     # float32 intensities, float64 sums
    assert m["absorbed_flux"] < 1e-5           # lossless: only float32 rounding of 1 - R - T
    assert m["missed_detector_flux"] < 1e-6          # the detector covers the hemisphere
    # light refracted into the cuticle re-emerges through the dip walls (more than two events)
    assert res.components["three_plus"].mean() > 0
    levered = engine(polarization="average").run(rays=8192, batches=8, seed=1)
    z = (levered.values - res.values) / np.hypot(levered.stderr, res.stderr)
    assert np.all(np.abs(z) < 4.5), z
    # with polarization tracked, multiply reflected light is partly polarized: a different total
    pol = engine(**PLAIN_SAMPLING).run(rays=8192, batches=8)
    assert abs(pol.values.mean() - res.values.mean()) > 1e-4


def test_one_bounce_escape_from_a_hemisphere_matches_geometry(jit):
    """Normal incidence on a hemispherical dip: a ray meeting the sphere at local angle gamma
    reflects along a chord that leaves through the opening only if gamma < 30 deg (rho < r/2).
    So the one-bounce power is (flat area) R(0) + integral over rho < r/2 of R(gamma(rho))."""
    bare = cm.Stack([], 1.0, 1.56)
    surface = DimpleLattice.paper()
    smp = ForwardSample.from_lattice(surface, bare, triangles_per_cell=20000, smooth_normals=True)
    det = Detector(polar_deg=0.0, distance_um=1e3, aperture_um=1e9, shape="disk",
                   bins=SpectralBins.uniform(500, 520, 20))
    res = ForwardEngine(smp, Source(incidence_deg=0.0), det, polarization="average",
                        illumination="cell").run(rays=2 ** 16, batches=4)
    a, r = 133.0, 44.0
    rho = np.linspace(0, r / 2, 2001)[1:]
    gamma = np.degrees(np.arcsin(rho / r))
    dip = np.trapezoid(bare.reflectance(510.0, gamma) * 2 * np.pi * rho, rho) / a ** 2
    expected = (1 - np.pi * r ** 2 / a ** 2) * bare.reflectance(510.0, 0.0) + dip
    assert res.components["one_bounce"][0] == pytest.approx(expected, rel=2e-3)


def test_error_bars_shrink_and_cover_the_truth(jit):
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=2000)
    src, det = _setup(15.0)
    eng = ForwardEngine(smp, src, det)
    small = eng.run(rays=2 ** 13, batches=8, seed=1)
    large = eng.run(rays=2 ** 15, batches=8, seed=2)
    ref = eng.run(rays=2 ** 18, batches=8, seed=3)
    ratio = np.median(large.stderr / small.stderr)
    assert ratio < 0.6, ratio          # at least as fast as 1/sqrt(N) (QMC: faster)
    z = np.abs(small.values - ref.values) / np.sqrt(small.stderr ** 2 + ref.stderr ** 2)
    coverage = np.mean(z < 2.0)
    assert 0.75 <= coverage <= 1.0, coverage      # +-2 s.e. with 8 batches: t(7) gives 0.91


def test_periodic_wrapping_agrees_with_a_tiling(jit):
    """One wrapped cell of an infinite lattice = a finite 9 x 9 tiling larger than the beam."""
    src, det = _setup(15.0)
    periodic = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=2000)
    tiled = ForwardSample.from_lattice(DimpleLattice.paper(cells=(9, 9)), PAPER, triangles_per_cell=2000,
                                       periodic=False)
    a = ForwardEngine(periodic, src, det).run(rays=2 ** 16, batches=8)
    b = ForwardEngine(tiled, src, det).run(rays=2 ** 16, batches=8)
    sigma = np.sqrt(a.stderr ** 2 + b.stderr ** 2)
    assert np.max(np.abs(a.values - b.values) / np.maximum(sigma, 1e-6)) < 5
    np.testing.assert_allclose(a.values, b.values, atol=2e-3)
    assert a.meta["n_events"] > b.meta["n_events"] / 4  # the periodic run really wrapped rays


def test_forward_and_reciprocal_engines_agree(jit):
    """The paper's forward Monte Carlo and Mitsuba's path tracer run backwards (distant sensor,
    detector-sized emitter) measure the same finite patch within their error bars."""
    surface = DimpleLattice.paper(cells=(5, 5))
    src = Source(incidence_deg=15.0, radius_um=150.0)
    det = Detector(bins=SpectralBins.uniform(400, 700, 10))
    fwd = measure(15.0, engine="forward", rays=2 ** 16, batches=8, surface=surface, cells=(5, 5),
                  triangles_per_cell=2000, source=src, detector=det)
    rec = measure(15.0, engine="reciprocal", rays=2 ** 18, batches=8, surface=surface, cells=(5, 5),
                  triangles_per_cell=2000, source=src, detector=det, polarization="stokes")
    # the reciprocal estimate is heavy-tailed (rare paths through the transmitted lobe), so a
    # single bin's 8-batch error bar can come out too small: floor it at the median error bar
    rec_err = np.maximum(rec.stderr, np.median(rec.stderr))
    z = (fwd.values - rec.values) / np.sqrt(fwd.stderr ** 2 + rec_err ** 2)
    assert np.mean(np.abs(z) < 3) >= 0.9, z
    assert abs(np.mean(z)) < 1.0, z                  # no systematic offset
    assert np.mean(np.abs(fwd.values - rec.values) < 6e-3) >= 0.9
    assert np.median(rec.stderr) > 2 * np.median(fwd.stderr)   # the forward engine is the quieter one


def test_the_reciprocal_engine_measures_through_the_detector_near_normal_incidence(jit):
    """Below ~7 deg the source's beam passes through the paper's 5-cm detector (at 10 cm): the
    reciprocal scene's detector emitter blocked the sensor's rays, and the flat stack measured
    0 +- 0 (its own flat column beside it: 0.04-0.44). The detector is now a null-BSDF emitter
    those rays cross (a path vertex more, so the depth components stay one / two / three
    reflections); a beam the detector's rim cuts (7 deg here) is refused."""
    from calidea_mi.spectrometer.reciprocal import beam_crosses_detector
    from calidea_mi.spectrometer.setup import paper_setup
    assert beam_crosses_detector(*paper_setup(0.0)) and not beam_crosses_detector(*paper_setup(15.0))
    with pytest.raises(ValueError, match=r"incidence_deg=7 the detector's rim cuts the source's beam"):
        measure(7.0, engine="reciprocal", flat=True, rays=2 ** 10, bin_width_nm=40.0)
    for theta in (0.0, 4.0, 15.0):
        r = measure(theta, engine="reciprocal", flat=True, rays=2 ** 14, batches=8, bin_width_nm=40.0,
                    components=True)
        z = (r.values - r.flat) / r.stderr
        assert np.all(r.stderr > 0) and np.mean(z ** 2) < 3.0, (theta, z)
        np.testing.assert_allclose(r.components["one_bounce"], r.values, rtol=1e-6)   # one reflection, flat
        assert r.meta["beam_crosses_detector"] == (theta < 7.0)
    # the dips at normal incidence: the forward engine's spectrum, within the error bars
    fwd = measure(0.0, rays=2 ** 14, batches=8, preset="paper", bin_width_nm=40.0)
    rec = measure(0.0, engine="reciprocal", rays=2 ** 16, batches=8, preset="paper", bin_width_nm=40.0)
    z = (fwd.values - rec.values) / np.hypot(fwd.stderr, np.maximum(rec.stderr, np.median(rec.stderr)))
    assert rec.values.min() > 0.01 and np.mean(z ** 2) < 4.0, z


def test_sideband_moves_the_wrong_way(jit):
    """Eq. 4-5: the double reflection sits on the short side of the main peak at 15 deg and on
    the long side at 45 deg; the main peak follows Eq. 2 (flat Bragg position)."""
    a, n = period_and_mean_index(PAPER)
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=5000, smooth_normals=True)
    bins = SpectralBins.uniform(380, 780, 2)
    peaks = {}
    for theta in (15.0, 45.0):
        res = ForwardEngine(smp, Source(incidence_deg=theta), Detector(bins=bins)).run(rays=2 ** 16, batches=4)
        main, flat_peak, side = res.peak_nm(), res.peak_nm("flat"), res.peak_nm("two_bounce")
        assert abs(main - flat_peak) <= 2.0
        assert abs(main - bragg_wavelength_nm(a, n, theta)) < 8.0
        peaks[theta] = (main, side)
    assert peaks[15.0][1] < peaks[15.0][0] - 20          # blue sideband at 15 deg
    assert peaks[45.0][1] > peaks[45.0][0] + 20          # red sideband at 45 deg
    assert peaks[45.0][1] > peaks[15.0][1]               # it moves red as theta grows (Eq. 5)
    assert abs(peaks[45.0][1] - double_reflection_wavelength_nm(a, n, 45.0)) < 15.0


def test_results_converge_as_the_mesh_is_refined(jit):
    src, det = _setup(15.0)
    runs = {}
    for tri in (352, 2000, 12000, 60000):
        smp = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=tri, smooth_normals=True)
        runs[tri] = ForwardEngine(smp, src, det).run(rays=2 ** 16, batches=4, seed=7)
    ref = runs[60000].values
    err = [np.abs(runs[t].values - ref).max() for t in (352, 2000, 12000)]
    assert err[0] > err[1] > err[2], err
    assert err[2] < 3e-3


def test_stokes_tracking_differs_from_the_sp_average_inside_dips(jit):
    """Between the two reflections of a dip the plane of incidence turns: averaging s and p per
    hit changes the two-bounce part measurably, not the one-bounce part (unpolarized source)."""
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=5000, smooth_normals=True)
    src, det = _setup(15.0)
    st = ForwardEngine(smp, src, det, polarization="stokes").run(rays=2 ** 15, batches=2, seed=4)
    av = ForwardEngine(smp, src, det, polarization="average").run(rays=2 ** 15, batches=2, seed=4)
    np.testing.assert_allclose(st.components["one_bounce"], av.components["one_bounce"], atol=1e-6)
    two_s, two_a = st.components["two_bounce"], av.components["two_bounce"]
    rel = np.abs(two_s - two_a).max() / two_s.max()
    assert rel > 0.01, rel


def test_analyzer_follows_malus(jit):
    """An s-polarized source on the flat stack: an analyzer along s passes R_s, across it 0."""
    src = Source(incidence_deg=30.0, polarization="s")
    bins = SpectralBins.uniform(450, 650, 20)
    for ang, expect in ((0.0, lambda wl: PAPER.reflectance(wl, 30.0, "s")), (90.0, lambda wl: 0 * wl)):
        det = Detector(bins=bins, analyzer_deg=ang)
        res = ForwardEngine(ForwardSample.flat(PAPER), src, det).run(rays=1024, batches=2)
        nodes, w = _gauss_legendre_nodes(bins, nodes_per_bin(bins))
        np.testing.assert_allclose(res.values, (expect(nodes) * w).reshape(-1, nodes_per_bin(bins)).sum(1), atol=2e-6)


def test_interrupted_run_returns_partial_batches(jit):
    src, det = _setup(15.0)
    eng = ForwardEngine(ForwardSample.flat(PAPER), src, det)

    def stop(i, partial):
        if i == 1:
            raise KeyboardInterrupt

    res = eng.run(rays=4096, batches=8, on_batch=stop)
    assert res.partial and res.meta["batches"] == 2


def test_spectrum_csv_round_trip_and_colour(tmp_path, jit):
    src, det = _setup(15.0)
    res = ForwardEngine(ForwardSample.flat(PAPER), src, det).run(rays=1024, batches=2)
    path = tmp_path / "s.csv"
    res.to_csv(path)
    header = [l for l in path.read_text().splitlines() if not l.startswith("#")][0]
    assert header.startswith("wavelength_nm,reflectance,stderr,flat,one_bounce,two_bounce,three_plus")
    back = MeasuredSpectrum.from_csv(path)
    np.testing.assert_allclose(back.values, res.values, rtol=1e-8)
    np.testing.assert_allclose(back.flat, res.flat, rtol=1e-8)
    sd = res.to_sd()  # whole nanometres between the first and last bin centres
    assert sd.wavelengths[0] == np.ceil(res.wavelength_nm[0]) and sd.wavelengths[-1] == np.floor(res.wavelength_nm[-1])


@pytest.mark.parametrize("make,match", [
    (lambda: Source(incidence_deg=95.0), "incidence_deg must be in \\[0, 90\\)"),
    (lambda: Source(incidence_deg=float("nan")), "incidence_deg must be a finite number"),
    (lambda: Source(radius_um=-1.0), "radius_um must be > 0"),
    (lambda: Source(shape="square"), "shape must be 'hexagon' or 'disk'"),
    (lambda: Source(polarization="circular"), "polarization must be"),
    (lambda: Detector(aperture_um=0.0), "aperture_um must be > 0"),
    (lambda: SpectralBins((500.0, 400.0)), "increasing"),
    (lambda: ForwardEngine(ForwardSample.flat(PAPER), Source(), Detector(), polarization="jones"), "polarization"),
    (lambda: ForwardEngine(ForwardSample.flat(PAPER), Source(), Detector(), max_bounces=0), "max_bounces"),
    (lambda: measure(15.0, engine="raytrace"), "engine must be one of"),
    # 1 spp per batch crashed inside Dr.Jit; rays=0 was run as 1 spp per batch
    (lambda: measure(15.0, engine="reciprocal", rays=8, batches=8), r"spp must be >= 2 .*rays=8, batches=8"),
    (lambda: measure(15.0, engine="reciprocal", rays=0), "rays must be >= 8, got 0"),
    # these were ignored: measured at the source's 15 deg, the detector's 5-nm bins, no callback
    (lambda: measure(45.0, source=_setup(15.0)[0], detector=_setup(15.0)[1]),
     r"incidence_deg=45.0 contradicts the source given \(incidence_deg=15.0\)"),
    (lambda: measure(15.0, detector=_setup(15.0)[1], bin_width_nm=1.0),
     r"bin_width_nm=1.0 contradicts the detector given \(bins \[5.0\] nm wide\)"),
    (lambda: measure(15.0, engine="reciprocal", on_batch=print), "on_batch=.*the reciprocal engine reports neither"),
    (lambda: measure(15.0, engine="reciprocal", progress=True), "progress=True.*the reciprocal engine reports neither"),
    (lambda: measure(15.0, cells=0), r"cells must be positive, got \(0, 0\)"),     # 'int' object is not iterable
    (lambda: measure(15.0, cells=3, flat=True), "cells=3: a flat sample has no cells"),  # was ignored
])
def test_bad_settings_are_refused(make, match, jit):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_measure_reads_cells_as_the_lattice_does(jit):
    """cells="2x2" (refused before) and 2 are the patch (2, 2), as DimpleLattice reads them."""
    kw = dict(rays=1024, batches=2, preset="paper", bin_width_nm=20.0, seed=3)
    ref = measure(15.0, cells=(2, 2), **kw).values
    for cells in ("2x2", 2):
        np.testing.assert_array_equal(measure(15.0, cells=cells, **kw).values, ref)


_WL, _V, _SE = np.array([400.0, 500.0, 600.0]), np.array([0.1, 0.3, 0.2]), np.full(3, 0.01)


@pytest.mark.parametrize("args, kwargs, match", [     # all were accepted, failing later and cryptically
    ((np.array(500.0), np.array(0.1), np.array(0.01)), {}, r"wavelength_nm must be a 1-d array, got shape \(\)"),
    ((_WL, _V, -_SE), {}, "stderr must be non-negative"),
    ((_WL[::-1], _V, _SE), {}, r"wavelength_nm must be finite, positive and increasing, got \[600, 500, 400\]"),
    ((_WL, np.r_[0.1, np.nan, 0.2], _SE), {}, "values must be finite, got"),
    ((np.r_[-500.0, 0.0, 0.6], _V, _SE), {}, r"wavelength_nm must be finite, positive and increasing"),  # (accepted)
    ((_WL, _V, _SE), dict(flat=_V[:2]), r"flat must be shape \(3,\)"),
    ((_WL, _V, _SE), dict(components={"one_bounce": _V[:2]}), r"components\['one_bounce'\] must be shape \(3,\)"),
])
def test_measured_spectrum_checks_its_columns(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        MeasuredSpectrum(*args, **kwargs)


def test_peak_nm_names_the_parts_it_has():
    m = MeasuredSpectrum(_WL, _V, np.full(3, np.nan), components={"one_bounce": _V})   # NaN stderr: one batch
    assert m.peak_nm() == m.peak_nm("one_bounce") == 500.0
    for which in ("two-bounce", "flat"):      # a bare KeyError; a NoneType error
        with pytest.raises(ValueError, match=f"which='{which}' is not a part of this spectrum; it has: 'one_bounce'"):
            m.peak_nm(which)
    with pytest.raises(ValueError, match=r"window_nm=\(700, 800\) holds no bin centre"):
        m.peak_nm(window_nm=(700, 800))


def test_cli_spectrum_writes_csv_and_plot(tmp_path, jit):
    from calidea_mi.cli import main
    out = tmp_path / "s.csv"
    rc = main(["spectrum", "--incidence", "15", "--rays", "4096", "--batches", "2", "--bin-nm", "5",
               "--triangles", "2000", "--out", str(out), "--quiet"])
    assert rc == 0 and out.exists() and out.with_suffix(".png").exists()
    res = MeasuredSpectrum.from_csv(out)
    assert len(res.values) == 80 and res.peak_nm() == pytest.approx(res.peak_nm("flat"), abs=5)
    assert main(["spectrum", "--rays", "many", "--out", str(out)]) == 2


def test_disk_polygon_area_and_the_flat_share_are_exact():
    """The flat part's expected share, the control variate's mean: closed forms for a disk in a
    square, and the share of the paper's 15-degree footprint against 4e6 random points."""
    from matplotlib.path import Path
    from calidea_mi.spectrometer.flat_part import disk_polygon_area, flat_share, in_flat_part
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert disk_polygon_area((0.5, 0.5), 0.3, sq) == pytest.approx(math.pi * 0.09, rel=1e-12)
    assert disk_polygon_area((0.0, 0.0), 0.3, sq) == pytest.approx(math.pi * 0.09 / 4, rel=1e-12)
    assert disk_polygon_area((0.5, 0.5), 2.0, sq) == pytest.approx(1.0, rel=1e-12)
    segment = 0.09 * math.acos(0.1 / 0.3) - 0.1 * math.sqrt(0.08)      # a chord 0.1 from the centre
    assert disk_polygon_area((0.5, -0.1), 0.3, sq) == pytest.approx(segment, rel=1e-12)
    cell = DimpleLattice.paper().periodic_cell()
    assert flat_share([(0, 0, 44)], cell) == pytest.approx(1 - math.pi * 44 ** 2 / 133 ** 2, rel=1e-12)
    a = np.arange(6) * math.pi / 3
    fp = np.column_stack([np.cos(a) / math.cos(math.radians(15)), np.sin(a)]) * 200 + [3.0, 7.0]
    share = flat_share([(0, 0, 44)], cell, fp)
    p = np.random.default_rng(0).random((4_000_000, 2)) * (fp.max(0) - fp.min(0)) + fp.min(0)
    p = p[Path(fp).contains_points(p)]
    mc = in_flat_part(cell.wrap(p)[0], [(0, 0, 44)]).mean()
    assert abs(share - mc) < 4 * math.sqrt(mc * (1 - mc) / len(p))
    assert abs(share - flat_share([(0, 0, 44)], cell)) > 0.01       # the beam is not the cell average
    # a footprint inside the dip: no flat part, and never a negative share (rounding gave -2.2e-16)
    for centre in ([1.0, 2.0], [-3.0, 5.0], [10.0, -7.0]):
        small = np.column_stack([np.cos(a), np.sin(a)]) * 10.0 + centre
        assert 0.0 <= flat_share([(0, 0, 44)], cell, small) < 1e-12
    # the share subtracts the disks' areas: only disjoint disks (lattice images included) qualify
    from calidea_mi.spectrometer.flat_part import disks_overlap
    assert not disks_overlap([(0, 0, 44)], cell) and not disks_overlap([(0, 0, 66.4)], cell)
    assert disks_overlap([(0, 0, 66.6)], cell)                     # touches its neighbours' images
    assert disks_overlap([(0, 0, 20), (30, 0, 15)], cell) and not disks_overlap([(0, 0, 20), (40, 0, 15)], cell)


def test_a_beam_inside_one_dip_gives_no_negative_spectrum(jit):
    """A 10-um beam at 65 degrees lands inside one dip: the flat part's exact share is 0, so
    its control variate adds nothing, and no bin is negative (found by the random-setup test:
    a share of -2.2e-16 made every bin -4e-17)."""
    stack = cm.Stack.periodic([(2.0, 20.0), (1.0, 20.0)], 0, 1.0, (2.0, 0.0))
    src = Source(incidence_deg=65.0625, azimuth_deg=1.0, radius_um=10.0)
    det = Detector(aperture_um=5e4, shape="disk", bins=SpectralBins.uniform(400, 700, 30))
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), stack, preset="paper")
    res = ForwardEngine(smp, src, det).run(rays=2048, batches=2)
    assert 0.0 <= res.meta["flat_share"] < 1e-12
    assert np.all(res.values >= 0)


def test_flat_control_keeps_the_spectrum_and_cuts_the_one_bounce_noise(jit):
    """The flat part treated exactly (a control variate of known mean) moves the spectrum only
    within its error bars and cuts the one-bounce noise at the flat stack's peak; tracing only
    every 16th flat-part ray (weighted 16) keeps the spectrum and the power balance."""
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=2000, smooth_normals=True)
    src, det = _setup(15.0, SpectralBins.uniform(500, 560, 10))
    runs = {(fc, k): ForwardEngine(smp, src, det, flat_control=fc, flat_thinning=k, cos_samples=256).run(
        rays=2 ** 14, batches=8, seed=5) for fc, k in ((False, 1), (True, 1), (True, 16))}
    off, on, thin = runs[False, 1], runs[True, 1], runs[True, 16]
    assert off.meta["flat_share"] is None and 0.6 < on.meta["flat_share"] < 0.65
    assert np.all(np.abs(on.values - off.values) <= 4 * off.stderr + 1e-9)
    ratio = on.component_stderr["one_bounce"].max() / off.component_stderr["one_bounce"].max()
    assert ratio < 0.6, ratio
    assert on.meta["n_detected"] == off.meta["n_detected"]          # the same rays were traced
    assert thin.meta["n_detected"] < 0.5 * on.meta["n_detected"]    # most flat-part rays were not
    assert np.all(np.abs(thin.values - on.values) <= 3 * np.hypot(thin.stderr, on.stderr) + 1e-9)
    assert abs(thin.meta["unaccounted_flux"]) < 1e-5


def test_drjit_wrap_matches_numpy(jit):
    """The source's lattice wrap in a Dr.Jit kernel = the NumPy nearest-lattice-point wrap."""
    import mitsuba as mi
    xy = np.random.default_rng(2).normal(size=(4096, 2)) * 500
    for lattice in ("square", "hexagonal"):
        cell = DimpleLattice(lattice=lattice).periodic_cell()
        w, s = cell.wrap(xy)
        out = [np.asarray(v) for v in cell.wrap_drjit(mi.Float64, mi.Float64(xy[:, 0]), mi.Float64(xy[:, 1]))]
        np.testing.assert_allclose(np.column_stack(out[2:]), s, atol=1e-9)
        np.testing.assert_allclose(np.column_stack(out[:2]), w, atol=1e-9)
        assert np.all(cell.contains(w))


def test_beam_drawn_cell_by_cell_is_the_same_beam_with_less_noise(jit):
    """The paper's beam drawn cell by cell (weights = how often the footprint covers each
    point of the cell) measures the same spectrum as rays over the beam's cross-section, with
    smaller error bars; the weights average to one and the power still balances."""
    from calidea_mi.spectrometer.rays import SourceSampler
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), PAPER, triangles_per_cell=2000, smooth_normals=True)
    src, det = _setup(15.0, SpectralBins.uniform(440, 640, 20))
    rays = SourceSampler(src, smp, "source", 1, stratify=True).next(2 ** 14)
    assert abs(rays.weight.mean() - 1.0) < 2e-3 and len(np.unique(rays.weight)) > 2
    plain, strat = (ForwardEngine(smp, src, det, stratify=s, cos_samples=256).run(rays=2 ** 15, batches=8, seed=2)
                    for s in (False, True))
    assert strat.meta["stratified"] and not plain.meta["stratified"]
    assert np.all(np.abs(strat.values - plain.values) <= 4 * np.hypot(strat.stderr, plain.stderr))
    assert strat.stderr.max() < 0.8 * plain.stderr.max()
    assert abs(strat.meta["unaccounted_flux"]) < 1e-5


def test_ldsampler_leaves_the_stochastic_table_unbiased():
    """flat_spectrum's reciprocal form runs ``ldsampler`` (much quieter there), and the plugin's
    stochastic table draws its rows from sample2: those dimensions must not be tied to the
    wavelength sample (``ldsampler`` ties the 1D ones: the lobe choice was once 15 % off). The
    same measurement with the bilinear table agrees within its error bars, bin by bin (z from
    4 batches) and in the mean over all bins."""
    from calidea_mi.scenes import multilayer_bsdf
    from calidea_mi.spectrometer.reciprocal import reciprocal_spectrum
    from calidea_mi.variants import use_variant
    source = Source(incidence_deg=15.0, radius_um=200.0, distance_um=1e5)
    detector = Detector(distance_um=1e5, aperture_um=5e4, bins=SpectralBins.uniform(500, 600, 5))
    runs = {}
    for mode in ("stochastic", "bilinear"):
        bsdf = {**multilayer_bsdf(PAPER, transmission=False, method="table"), "table_interpolation": mode}
        with use_variant("llvm_ad_spectral") as mi:
            sample = {"sample": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(1000.0), "bsdf": bsdf}}
        runs[mode] = reciprocal_spectrum(sample, source, detector, spp=2 ** 14, batches=4, max_depth=3,
                                         sampler="ldsampler", seed=11 if mode == "stochastic" else 23)
    a, b = runs["stochastic"], runs["bilinear"]
    z = (a.values - b.values) / np.hypot(a.stderr, b.stderr)
    assert np.all(np.abs(z) < 5), z
    assert abs(np.mean(z)) * math.sqrt(len(z)) < 4, z
