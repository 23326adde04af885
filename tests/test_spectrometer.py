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
    # without the depth split a cut beam is measured (flat_spectrum, which has none, was refused)
    wl, values = cm.flat_spectrum(PAPER, 7.0, spp=2 ** 12, bin_width_nm=40.0)
    exact = [PAPER.reflectance(np.linspace(c - 20, c + 20, 401), 7.0).mean() for c in wl]
    np.testing.assert_allclose(values, exact, atol=0.02)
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


def test_the_reciprocal_sample_holds_the_beam_near_grazing_incidence(jit):
    """The paper's hexagon lights 200 / cos(theta) um on either side of its target. The
    reciprocal engine's samples were fixed (flat_spectrum's 2-mm square, measure's 10-mm
    square and 7 x 7 patch), and its rays past the edge were lost: 0.393 for 0.698 at 85 deg,
    0.556 +- 0.040 for 0.920 at 89 deg, the dips at 75 deg 4 to 11 error bars low. The flat
    squares and the default patch now hold the footprint; a patch given too small is refused."""
    from calidea_mi.spectrometer.measure import reciprocal_patch
    from calidea_mi.spectrometer.setup import paper_setup
    wl, values = cm.flat_spectrum(PAPER, 85.0, spp=2 ** 12, bin_width_nm=40.0)
    exact = [PAPER.reflectance(np.linspace(c - 20, c + 20, 401), 85.0).mean() for c in wl]
    np.testing.assert_allclose(values, exact, atol=0.02)          # (4096 spp: ~0.005 of noise)
    r = measure(89.0, engine="reciprocal", flat=True, rays=2 ** 14, batches=8, bin_width_nm=40.0)
    z = (r.values - r.flat) / r.stderr                  # (Student's t, 7 dof: E z^2 = 1.4; was ~100)
    assert np.mean(z ** 2) < 3.0, z
    patches = {t: reciprocal_patch(DimpleLattice.paper(), paper_setup(t)[0], 20000).cells for t in (15, 75)}
    assert patches == {15: (7, 7), 75: (17, 7)}, patches            # (the plane of incidence is xz)
    with pytest.raises(ValueError, match=r"at incidence_deg=75 the beam lights x -772.7..937, y -173.2..173.2 um, "
                                         r"beyond the sample's x -465.5..465.5, y -465.5..465.5 um"):
        measure(75.0, engine="reciprocal", cells=7, preset="paper", rays=2 ** 10, bin_width_nm=40.0)
    with pytest.raises(ValueError, match=r"the beam needs more than 31 x 7 cells of 20000 triangles"):
        measure(85.0, engine="reciprocal", rays=2 ** 10, bin_width_nm=40.0)
    # a flat square about the origin holds a beam aimed off it (its half-side had been taken
    # about the target: refused, advising cells=, which a flat sample has none of)
    off = measure(source=Source(incidence_deg=15.0, target_um=(6000.0, 0.0, 0.0)), engine="reciprocal", flat=True,
                  rays=2 ** 13, batches=8, bin_width_nm=50.0)
    assert np.mean(((off.values - off.flat) / off.stderr) ** 2) < 3.0
    # a hexagonal patch's bounds hold half-cell gaps at its rows' ends: a beam there is refused
    hexagonal = DimpleLattice.paper(lattice="hexagonal")
    with pytest.raises(ValueError, match=r"beyond the sample's x -399..465.5, y -383.9..383.9 um"):
        measure(source=Source(incidence_deg=15.0, target_um=(300.0, 0.0, 0.0)), engine="reciprocal", surface=hexagonal,
                cells=7, preset="paper", rays=2 ** 10, bin_width_nm=40.0)


def test_a_source_that_would_start_inside_the_sample_is_refused(jit, tmp_path):
    """At 89.9 deg the paper's beam (200 um at 10 cm) tilts 26 um below the ground: its rays
    started inside the sample and the flat stack read 0.982 +- 0 for 0.9917 (1 % lost, booked
    only as missed_detector_flux). Refused, naming a distance that works; that distance then
    measures R exactly. A flat specular measurement that loses light past a detector smaller
    than the beam warns."""
    for engine in ("forward", "reciprocal"):
        with pytest.raises(ValueError, match=r"incidence_deg=89.9: the source's beam .* reaches 2\d.\d um below the "
                                             r"sample's top.*distance_um > 1.1\d+e\+05"):
            measure(89.9, engine=engine, flat=True, rays=2 ** 10, batches=2, bin_width_nm=50.0)
    # a sweep refuses it before it makes its store (it had made it, then failed at the point)
    with pytest.raises(ValueError, match=r"sweep point \{'incidence_deg': 89.9\}: incidence_deg=89.9: the source's"):
        cm.sweep({"incidence_deg": [89.9]}, flat=True, rays=64, batches=2, bin_width_nm=100.0,
                 store=tmp_path / "s.zarr")
    assert not (tmp_path / "s.zarr").exists()
    _, det = _setup(89.9, SpectralBins.uniform(400, 700, 50), distance_um=1.2e5)
    r = ForwardEngine(ForwardSample.flat(PAPER), Source(incidence_deg=89.9, distance_um=1.2e5), det).run(2 ** 10, 2)
    np.testing.assert_allclose(r.values, r.flat, atol=1e-5)
    small = Detector(bins=SpectralBins.uniform(400, 700, 50), aperture_um=100.0)
    from calidea_mi.spectrometer.forward import AccuracyWarning
    with pytest.warns(AccuracyWarning, match="missed the specular detector"):
        ForwardEngine(ForwardSample.flat(PAPER), Source(incidence_deg=15.0), small).run(2 ** 10, 2)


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
    # ignored too: the flat stack has no mesh, and a preset fixes it (its 352 triangles were measured)
    (lambda: measure(15.0, flat=True, preset="paper"), "preset='paper': a flat sample has no mesh"),
    (lambda: measure(15.0, flat=True, triangles_per_cell=500), "triangles_per_cell=500: a flat sample has no mesh"),
    (lambda: measure(15.0, preset="paper", triangles_per_cell=500),
     r"preset='paper' fixes the mesh \(352 triangles per cell\): drop triangles_per_cell=500"),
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
                                         sampler="ldsampler", seed=11 if mode == "stochastic" else 23,
                                         variant="llvm_ad_spectral")
    a, b = runs["stochastic"], runs["bilinear"]
    z = (a.values - b.values) / np.hypot(a.stderr, b.stderr)
    assert np.all(np.abs(z) < 5), z
    assert abs(np.mean(z)) * math.sqrt(len(z)) < 4, z
    # unless told, the engine models polarization as every measurement does (Stokes vectors: it
    # ran the s/p average's variant, 17 % low on a dip's blue sideband at 45 deg)
    assert reciprocal_spectrum(sample, source, detector, spp=4, batches=2).meta["variant"] == \
        "llvm_ad_spectral_polarized"


def test_the_legendre_rule_is_one_rule_whatever_its_size():
    """Beyond 100 nodes the Gauss-Legendre rule comes from SciPy's O(n) solution (NumPy's
    eigenvalues took 40 s for the 6000 nodes a 300-nm bin's fine rule has): the same nodes and
    weights as NumPy's where both run, and a 6000-node rule integrates x^2 exactly."""
    from calidea_mi.spectrometer.forward import _legendre_rule
    for n in (100, 101, 400):
        x, w = _legendre_rule(n)
        x0, w0 = np.polynomial.legendre.leggauss(n)
        np.testing.assert_allclose(x, x0, atol=1e-14)
        np.testing.assert_allclose(w, w0, rtol=1e-10, atol=1e-16)
    x, w = _legendre_rule(6000)
    # (a sum of 6000 float64 terms rounds by up to ~6000 x 1.1e-16 = 7e-13)
    assert abs(np.sum(w * x ** 2) - 2.0 / 3.0) < 1e-11 and abs(w.sum() - 2.0) < 1e-11


def test_polarization_settings_a_model_would_ignore_are_refused(jit):
    """The reciprocal engine (an unpolarized sensor, an emitter for the detector) read the
    unpolarized R for an s beam and under a crossed analyzer alike; the forward engine's s/p
    average did the same, next to a flat column of R_s. Each is refused by name; Stokes vectors
    measure them (R_s, and 0 through the crossed analyzer)."""
    import dataclasses
    from calidea_mi.spectrometer.setup import paper_setup
    src, det = paper_setup(30.0, bin_width_nm=50.0)
    s_beam, crossed = dataclasses.replace(src, polarization="s"), dataclasses.replace(det, analyzer_deg=90.0)
    for kw, match in ((dict(engine="reciprocal", source=s_beam, detector=det), "source polarization 's'"),
                      (dict(engine="reciprocal", source=src, detector=crossed), "analyzer_deg=90"),
                      (dict(polarization="average", source=s_beam, detector=det), "source polarization 's'")):
        with pytest.raises(ValueError, match=match + " would be ignored"):
            measure(flat=True, rays=2 ** 10, batches=2, **kw)
    r = measure(flat=True, source=s_beam, detector=det, rays=2 ** 10, batches=2)
    edges = det.bins.edges
    s_exact = [PAPER.reflectance(np.linspace(a, b, 2001), 30.0, "s").mean() for a, b in zip(edges[:-1], edges[1:])]
    np.testing.assert_allclose(r.values, s_exact, atol=1e-4)          # (the nodes' bound on bin means)
    assert np.all(measure(flat=True, source=s_beam, detector=crossed, rays=2 ** 10, batches=2).values < 1e-9)


def test_the_analyzer_axis_at_normal_incidence_is_the_oblique_frames_limit(jit):
    """Along the normal the detector's frame fell back to +x while the source's took its
    azimuth: an s beam from azimuth 90 through an analyzer at 0 read R_s at 0.01 deg and 0 at
    0 deg. Both now read R_s."""
    import dataclasses
    from calidea_mi.spectrometer.setup import paper_setup
    values = []
    for theta in (0.0, 0.01):
        src, det = paper_setup(theta, bin_width_nm=50.0)
        src, det = dataclasses.replace(src, polarization="s", azimuth_deg=90.0), dataclasses.replace(det, analyzer_deg=0.0)
        values.append(measure(flat=True, source=src, detector=det, rays=2 ** 10, batches=2).values)
    np.testing.assert_allclose(values[0], values[1], rtol=1e-6)
    assert values[0].min() > 0.02             # (R_s >= 0.025 here: it had read 0)


def test_a_focused_unpolarized_beam_is_unpolarized_on_every_ray(jit):
    """A focused cone's rays took the central ray's s and p vectors projected onto their own
    transverse planes, which shortened p: an "unpolarized" cone on a flat stack at 40 deg read
    0.12106 against 0.11840 (each ray's unpolarized R, integrated over the disk here), at
    ~7000 error bars."""
    import dataclasses
    from calidea_mi.spectrometer.setup import paper_setup
    src, det = paper_setup(40.0, bin_width_nm=50.0)
    src = dataclasses.replace(src, distance_um=400.0, focus_um=400.0, shape="disk")
    det = dataclasses.replace(det, aperture_um=1.9e5)
    r = measure(flat=True, source=src, detector=det, rays=2 ** 14, batches=4)
    # every ray aims at the focus, the target: its incidence is its angle to the normal there
    rho = np.sqrt((np.arange(200) + 0.5) / 200)[:, None] * src.radius_um          # (equal-area rings)
    phi = 2 * np.pi * (np.arange(256) + 0.5) / 256
    u, v, w = src.frame()
    start = src.center_um + rho[..., None] * (np.cos(phi)[None, :, None] * u + np.sin(phi)[None, :, None] * v)
    d = -start / np.linalg.norm(start, axis=-1, keepdims=True)
    theta = np.degrees(np.arccos(-d[..., 2])).ravel()
    wl = np.linspace(380.0, 430.0, 21)
    exact = np.mean([PAPER.reflectance(wl, t).mean() for t in theta[::16]])
    assert abs(r.values[0] - exact) < 1e-3, (r.values[0], exact)


def test_a_random_surface_is_measured_as_its_own_realisation(jit):
    """The reciprocal engine's default patch redrew a jittered surface on 7 x 7 cells (other
    dips: 9.6 error bars off the forward engine on the surface given). A random surface is now
    its own cells: refused where they cannot hold the beam, measured as given where they can.
    The forward engine's illumination="cell" uses no source position: not refused at 89.95 deg."""
    from calidea_mi.spectrometer.setup import paper_setup
    src, det = paper_setup(30.0, bin_width_nm=50.0)
    with pytest.raises(ValueError, match=r"use a surface of more cells than its 3 x 3 \(its realisation is drawn"):
        measure(engine="reciprocal", source=src, detector=det, rays=2 ** 10, preset="paper",
                surface=DimpleLattice(radius_jitter_um=10.0, cells=(3, 3)))
    surface = DimpleLattice(radius_jitter_um=10.0, cells=(7, 7))
    fwd = measure(source=src, detector=det, rays=2 ** 14, batches=8, preset="paper", surface=surface)
    rec = measure(engine="reciprocal", source=src, detector=det, rays=2 ** 16, batches=8, preset="paper",
                  surface=surface, components=False)
    z = (fwd.values - rec.values) / np.hypot(fwd.stderr, np.maximum(rec.stderr, np.median(rec.stderr)))
    assert np.mean(z ** 2) < 4.0, z
    assert measure(89.95, rays=2 ** 10, batches=2, preset="paper", illumination="cell", bin_width_nm=50.0).values[0] > 0
