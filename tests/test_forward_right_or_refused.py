"""Issue 11, the forward engine's side: right or refused, never quietly wrong.

Each case was a silently wrong answer (or an unbounded cost) before; each test would fail on the
old engine: an empty stack replaced by the paper's, a flat sample smaller than the beam, wraps
that gave up, a response table never held to its bound, memory growing with the ray count.
"""
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import calidea_mi as cm
from calidea_mi.geometry import DimpleLattice
from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, Source, SpectralBins, measure
from calidea_mi.spectrometer.forward import AccuracyWarning, gauss_legendre_nodes, nodes_per_bin

BINS = SpectralBins.uniform(400, 700, 10)



def _flat_truth(stack, theta, bins=BINS):
    """The stack's bin-mean R on the engine's nodes (for the bins, the stack's fringes and its
    resonances)."""
    per_bin = nodes_per_bin(bins, [stack])
    nodes, w = gauss_legendre_nodes(bins, per_bin)
    return (stack.reflectance(nodes, theta) * w).reshape(-1, per_bin).sum(1)


def test_an_empty_stack_is_the_bare_substrate_not_the_paper(jit):
    """Stack([]) is falsy; measure() used to swap in Stack.paper(). A bare metal-like substrate
    (n = 0.05 + 4i) reflects ~0.99 flat in wavelength: nothing like the Bragg peak."""
    metal = cm.Stack([], 1.0, (0.05, 4.0))
    res = measure(15.0, flat=True, stack=metal, rays=4096, batches=4, bin_width_nm=10.0)
    np.testing.assert_allclose(res.values, res.flat, atol=2e-6)
    np.testing.assert_allclose(res.flat, metal.reflectance(res.wavelength_nm, 15.0), atol=1e-4)
    assert res.values.min() > 0.95          # the paper's mirror has R < 0.1 off its band


def test_dispersive_media_measure_or_are_refused_in_one_line(jit):
    """A dispersive absorbing substrate (melanin) is measured (its refracted light is absorbed:
    no refraction index needed; it used to crash inside the engine asking melanin for one
    index): R_flat on the flat sample. A dispersive exterior with the transmitted light on is
    refused, naming transmission."""
    melanin = cm.Stack(cm.Stack.paper().layers, 1.0, cm.material("melanin_stavenga"))
    res = measure(15.0, flat=True, stack=melanin, rays=4096, batches=4, bin_width_nm=10.0)
    nodes, w = gauss_legendre_nodes(SpectralBins.uniform(380.0, 780.0, 10.0), 2)
    truth = (melanin.reflectance(nodes, 15.0) * w).reshape(-1, 2).sum(axis=1)
    np.testing.assert_allclose(res.values, truth, atol=2e-4)
    water = cm.Stack(cm.Stack.paper().layers, cm.material("water_daimon"), 1.56)
    with pytest.raises(ValueError, match="transmission=True needs a non-dispersive exterior") as e:
        ForwardEngine(ForwardSample.flat(water), Source(incidence_deg=15.0), Detector(bins=BINS), transmission=True)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("theta, radius_um", [(15.0, 1e4), (15.0, 2e4), (89.0, 200.0)])
def test_flat_sample_under_any_beam_gives_R_flat(jit, theta, radius_um):
    """The flat sample is infinite: a 10- or 20-mm beam, or a 200-um beam at 89 deg (an 11-mm
    footprint), all meet it (before: 0.18, 0.045 and 0.53 instead of R_flat, stderr 3e-5)."""
    stack = cm.Stack.paper()
    src = Source(incidence_deg=theta, radius_um=radius_um)
    with warnings.catch_warnings():
        warnings.simplefilter("error", AccuracyWarning)
        res = ForwardEngine(ForwardSample.flat(stack), src, Detector(bins=BINS)).run(rays=4096, batches=4)
    np.testing.assert_allclose(res.values, _flat_truth(stack, theta), atol=3e-6)
    assert res.meta["missed_sample_flux"] == 0 and abs(res.meta["unaccounted_flux"]) < 1e-5


def test_a_finite_sample_smaller_than_the_beam_is_reported(jit):
    """A finite patch under a beam wider than it: the run warns, naming the cause, and the
    missed power is booked (the balance still closes)."""
    smp = ForwardSample.flat(cm.Stack.paper(), size_um=500.0)
    with pytest.warns(AccuracyWarning, match="missed the sample"):
        res = ForwardEngine(smp, Source(incidence_deg=15.0, radius_um=1000.0), Detector(bins=BINS)).run(
            rays=4096, batches=4)
    assert 0.5 < res.meta["missed_sample_flux"] < 0.99
    assert abs(res.meta["unaccounted_flux"]) < 1e-5


def test_wrapping_never_gives_up_at_grazing_incidence(jit):
    """At 85 deg a ray crosses tens of cells before it meets the dimpled surface: every source
    ray is accounted for and the one-bounce flat ground reflects as the flat stack does."""
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")
    det = Detector(polar_deg=0.0, distance_um=1e3, aperture_um=1e9, shape="disk", bins=BINS)
    res = ForwardEngine(smp, Source(incidence_deg=85.0), det, polarization="average").run(rays=4096, batches=2)
    assert res.meta["n_unfinished"] == 0 and res.meta["n_missed_sample"] == 0
    assert abs(res.meta["unaccounted_flux"]) < 1e-4
    assert res.meta["n_events"] > 20           # rays really travelled across many cells


@pytest.mark.parametrize("layers", [200, 1000])
def test_thick_stacks_meet_the_table_bound_or_run_exact(jit, layers):
    """200 and 1000 layers: R oscillates too fast in angle for a 2048-node table (before: the
    spectrum was off by 0.011 and 0.17 with stderr 1e-17). The engine now refines the table
    until it meets the bound or, where that would not fit, runs the exact recursion; either way
    the flat spectrum is R_flat."""
    stack = cm.Stack.paper(n_layers=layers)
    bins = SpectralBins.uniform(500, 520, 2)
    if layers == 1000:       # its band-edge resonances are far narrower than 2-nm bins' nodes resolve
        with pytest.raises(ValueError, match="changes faster than .* wavelength nodes per bin resolve"):
            ForwardEngine(ForwardSample.flat(stack), Source(incidence_deg=15.0), Detector(bins=bins),
                          transmission=False)
    # (the angular table is the subject here: the nodes given, the truth on the same nodes)
    eng = ForwardEngine(ForwardSample.flat(stack), Source(incidence_deg=15.0), Detector(bins=bins),
                        transmission=False, wavelengths_per_bin=2)
    assert all(e <= 1e-4 or t in eng.exact_tables for t, e in enumerate(eng.table_errors))
    assert eng.table_error <= 1e-4 and (eng.exact_tables or eng.table.n_cos > 2048)
    res = eng.run(rays=1024, batches=2)
    nodes, w = gauss_legendre_nodes(bins, 2)
    np.testing.assert_allclose(res.values, (stack.reflectance(nodes, 15.0) * w).reshape(-1, 2).sum(1), atol=2e-5)


def test_exact_and_tabulated_optics_agree_on_the_dimpled_cell(jit):
    """The exact-recursion path (a bound no table could meet) and the table give the same
    spectrum on the dimples (the table's error, 3e-6, is far below the noise)."""
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")
    src, det = Source(incidence_deg=15.0), Detector(bins=BINS)
    table = ForwardEngine(smp, src, det)
    exact = ForwardEngine(smp, src, det, table_bound=1e-12)
    assert not table.exact_tables - {1} and exact.exact_tables == {0, 1}
    a, b = table.run(rays=8192, batches=2), exact.run(rays=8192, batches=2)
    np.testing.assert_allclose(a.values, b.values, atol=2e-5)
    np.testing.assert_allclose(a.components["two_bounce"], b.components["two_bounce"], atol=2e-5)
    assert a.components["two_bounce"].max() > 1e-4


def test_chunks_do_not_change_the_result(jit):
    """Memory is bounded by the chunk, not the ray count; the Sobol points continue across
    chunks, so the result is the same (to float rounding) whatever the chunk size."""
    smp = ForwardSample.from_lattice(DimpleLattice.paper(), cm.Stack.paper(), preset="paper")
    src, det = Source(incidence_deg=15.0), Detector(bins=BINS)
    whole = ForwardEngine(smp, src, det).run(rays=8192, batches=2, seed=3)
    chunked = ForwardEngine(smp, src, det, chunk_rays=1000).run(rays=8192, batches=2, seed=3)
    np.testing.assert_allclose(chunked.values, whole.values, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(chunked.stderr, whole.stderr, rtol=1e-3, atol=1e-9)
    assert chunked.meta["n_detected"] == whole.meta["n_detected"]


def test_bad_run_arguments_are_refused(jit):
    eng = ForwardEngine(ForwardSample.flat(cm.Stack.paper()), Source(), Detector(bins=BINS))
    for kw, match in [(dict(rays=float("inf")), "rays"), (dict(rays=0), "rays"), (dict(batches=0), "batches"),
                      (dict(rays=1.5), "rays"), (dict(seed=-1), "seed"), (dict(rays=1, batches=2), "rays")]:
        with pytest.raises(ValueError, match=match):
            eng.run(**{"rays": 64, "batches": 2, **kw})


def test_a_table_too_large_for_the_memory_names_the_bin_width(jit, monkeypatch):
    """On a 1-GiB machine, 0.5-nm bins over 380-780 nm (800 bins, 2 x 800 wavelength nodes x
    2048 cos samples, 8 float64 channels, x 2 sides: 0.8 GiB) are refused before the table is
    built, in one line naming the bin width the user chose and the parameter to change; 5-nm
    bins (0.08 GiB) are built."""
    from collections import OrderedDict
    from calidea_mi import resources
    from calidea_mi.spectrometer import forward
    monkeypatch.setattr(resources, "physical_memory_bytes", lambda: 2 ** 30)
    monkeypatch.setattr(forward, "_TABLE_CACHE", OrderedDict())          # no table built before
    with pytest.raises(ValueError) as info:
        measure(15.0, flat=True, bin_width_nm=0.5, rays=4096, batches=2)
    msg = str(info.value)
    assert "\n" not in msg and "bin_width_nm 0.5 gives 800 bins" in msg and "1600 wavelength nodes" in msg
    assert "use wider bins (a larger bin_width_nm)" in msg
    assert "1.0 GiB" in msg      # the machine's memory it was compared with
    ForwardEngine(ForwardSample.flat(cm.Stack.paper()), Source(), Detector(bins=SpectralBins.uniform(380, 780, 5)))


def test_too_few_triangles_are_refused_before_any_work(jit, tmp_path):
    """The mesh's own minimum (20 a cell on a square lattice, 22 on a hexagonal one) is checked
    with the other inputs: a sweep of 5 triangles made its store, then failed at its first
    mesh; the BRDF took 20 on a hexagonal lattice (checked against the square's 20)."""
    from calidea_mi.geometry import DimpleLattice
    from calidea_mi.multiscale import BrdfSetup
    with pytest.raises(ValueError, match="triangles_per_cell must be >= 20, got 0"):
        measure(15.0, triangles_per_cell=0, rays=64, batches=2)
    hexagonal = DimpleLattice.paper(lattice="hexagonal")
    with pytest.raises(ValueError, match="triangles_per_cell must be >= 22, got 20"):
        measure(15.0, surface=hexagonal, triangles_per_cell=20, rays=64, batches=2)
    with pytest.raises(ValueError, match="triangles_per_cell must be >= 22, got 20"):
        BrdfSetup(surface=hexagonal, triangles_per_cell=20)
    with pytest.raises(ValueError, match="triangles_per_cell must be >= 20, got 5"):
        cm.sweep({"incidence_deg": [15.0]}, triangles_per_cell=5, rays=64, batches=2, store=tmp_path / "s.zarr")
    assert not (tmp_path / "s.zarr").exists()


_stacks = st.builds(
    lambda n, d, hi, lo, sub, k: cm.Stack.periodic([(hi, d), (lo, d)], n, 1.0, (sub, k)),
    st.integers(0, 6), st.floats(20, 300), st.floats(1.3, 2.4), st.floats(1.0, 1.6), st.floats(1.0, 2.0),
    st.sampled_from([0.0, 0.0, 0.5]))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(stack=_stacks, theta=st.floats(0.0, 80.0), azimuth=st.floats(0.0, 360.0),
       aperture=st.sampled_from([5e4, 2e5, 1e9]), flat=st.booleans(), radius=st.floats(10.0, 2000.0),
       polarization=st.sampled_from(["stokes", "average"]))
def test_power_balance_and_flat_truth_hold_for_random_setups(jit, stack, theta, azimuth, aperture, flat,
                                                             radius, polarization):
    """Random stacks, sources, detectors and samples: the power balances, nothing is NaN, and
    a flat sample gives R_flat within its error bars (or the run refuses)."""
    src = Source(incidence_deg=theta, azimuth_deg=azimuth, radius_um=radius)
    det = Detector(aperture_um=aperture, shape="disk", bins=SpectralBins.uniform(400, 700, 30))
    smp = ForwardSample.flat(stack) if flat else ForwardSample.from_lattice(DimpleLattice.paper(), stack,
                                                                             preset="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AccuracyWarning)
        res = ForwardEngine(smp, src, det, polarization=polarization).run(rays=2048, batches=2)
    assert np.all(np.isfinite(res.values)) and np.all(np.isfinite(res.stderr))
    assert abs(res.meta["unaccounted_flux"]) < 1e-4
    assert np.all(res.values >= 0) and np.all(res.values <= 1 + 1e-5)
    if flat:
        truth = _flat_truth(stack, theta, det.bins)
        # the engine's response table errs by up to its measured max (meta), within its bound
        np.testing.assert_allclose(res.values, truth, atol=5e-6 + res.meta["table_error"] + 3 * res.stderr.max())


@pytest.mark.parametrize("width_nm", [5.0, 20.0, 50.0, 100.0, 400.0])
def test_wide_bins_get_enough_wavelength_nodes(width_nm):
    """A bin's mean needs nodes no further apart than ~5 nm: the flat paper stack measured on
    bins of 5 to 400 nm equals its bin means by a 2001-point rule to 2e-5 (a tester found the
    BRDF's two nodes 13 % off in a dark 50-nm bin: 0.0472 against 0.0416)."""
    stack = cm.Stack.paper()
    bins = SpectralBins.uniform(380.0, 780.0, width_nm)
    e = bins.edges
    truth = np.array([np.trapezoid(stack.reflectance(np.linspace(a, b, 2001), 15.0), np.linspace(a, b, 2001))
                      / (b - a) for a, b in zip(e[:-1], e[1:])])
    res = measure(15.0, flat=True, rays=64, batches=2, bin_width_nm=width_nm)
    np.testing.assert_allclose(res.values, truth, atol=2e-5)
    if width_nm == 50.0:                  # two nodes a bin, as before: off by far more
        nodes, w = gauss_legendre_nodes(bins, 2)
        assert np.max(np.abs((stack.reflectance(nodes, 15.0) * w).reshape(-1, 2).sum(1) - truth)) > 5e-3


def test_a_lossless_dispersive_substrate_is_refused_not_dropped(jit):
    """A tester's find: Leertouwer's chitin (k = 0, dispersive) under the dips lost all the
    light that comes back out of the cuticle without a word: the forward engine booked it as
    lost (it follows one refraction direction per path) and the closed form took it as
    absorbed, ~2 % of the lobe, all of it beyond 70 deg at 15 deg. Now both refuse, naming
    transmission and the constant index that would follow it; transmission=False leaves that
    light out on purpose; a flat sample (no light comes back) measures as before."""
    chitin = cm.Stack.paper(substrate="chitin_leertouwer")
    kw = dict(theta_step_deg=30.0, phi_step_deg=90.0, bin_width_nm=100.0, stack=chitin)
    for method in ("monte_carlo", "analytic"):
        with pytest.raises(ValueError, match="chitin_leertouwer is lossless but dispersive.*transmission=False") as e:
            cm.brdf(15.0, 0.0, method=method, rays=2 ** 10, batches=2, **kw)
        assert "\n" not in str(e.value) and "constant index (at" in str(e.value)
    with pytest.raises(ValueError, match="method='hybrid' follows .* dispersive"):
        cm.brdf(15.0, 0.0, method="hybrid", rays=2 ** 10, batches=2, **kw)
    with pytest.raises(ValueError, match="lossless but dispersive"):
        measure(15.0, stack=chitin, rays=2 ** 10, batches=2, preset="paper")
    with pytest.raises(ValueError, match="transmission=True needs a substrate of constant index"):
        ForwardEngine(ForwardSample.flat(chitin), Source(incidence_deg=15.0), Detector(bins=BINS), transmission=True)
    melanin = cm.Stack.paper(substrate="melanin_stavenga")
    with pytest.raises(ValueError, match="transmission=True needs a non-absorbing substrate, melanin_stavenga"):
        ForwardEngine(ForwardSample.flat(melanin), Source(incidence_deg=15.0), Detector(bins=BINS), transmission=True)
    left_out = cm.brdf(15.0, 0.0, method="analytic", transmission=False, **kw)
    assert float(left_out.albedo.max()) > 0
    flat = measure(15.0, flat=True, stack=chitin, rays=2 ** 10, batches=2, bin_width_nm=10.0)
    np.testing.assert_allclose(flat.values, flat.flat, atol=2e-4)


def test_thick_layers_fringes_are_averaged_not_aliased(jit):
    """A tester's find: a 20-um layer (n = 2) has fringes ~3 nm apart, which the 5-nm node rule
    aliased: the flat BRDF's albedo came out 39 % off with a zero error bar. The nodes now
    follow the stack's optical thickness: the bin means match a 4001-point rule per bin (the
    incoherent ~0.13), for the engine and the mirror lobe alike; a layer whose fringes would
    need more than 256 nodes a bin is refused in one line."""
    from calidea_mi.spectrometer.forward import fringes_per_bin
    thick = cm.Stack([(2.0, 20000.0)], 1.0, 1.5)
    bins = SpectralBins.uniform(400.0, 700.0, 50.0)
    assert fringes_per_bin(thick, bins) > 20 and fringes_per_bin(cm.Stack.paper(), bins) < 2
    assert nodes_per_bin(bins, [thick]) > 40 and nodes_per_bin(bins, [cm.Stack.paper()]) == nodes_per_bin(bins)
    fine = np.array([thick.reflectance(np.linspace(lo, hi, 4001), 0.0).mean() for lo, hi in
                     zip(bins.edges[:-1], bins.edges[1:])])
    assert np.ptp(fine) < 0.02                               # fringes averaged out: ~flat
    ds = cm.brdf(0.0, 0.0, rays=2 ** 10, batches=2, flat=True, stack=thick, theta_step_deg=30.0,
                 phi_step_deg=90.0, bin_width_nm=50.0, wavelength_min_nm=400.0, wavelength_max_nm=700.0)
    np.testing.assert_allclose(ds.albedo.values[0, 0], fine, atol=2e-3)
    assert ds.attrs["wavelength_nodes_per_bin"] == nodes_per_bin(bins, [thick])
    res = measure(5.0, flat=True, stack=thick, rays=2 ** 10, batches=2, detector=Detector(bins=bins))
    fine5 = np.array([thick.reflectance(np.linspace(lo, hi, 4001), 5.0).mean() for lo, hi in
                      zip(bins.edges[:-1], bins.edges[1:])])
    np.testing.assert_allclose(res.values, fine5, atol=2e-3)
    with pytest.raises(ValueError, match="spans .* interference fringes .* narrower bins") as e:
        nodes_per_bin(bins, [cm.Stack([(2.0, 2e5)], 1.0, 1.5)])
    assert "\n" not in str(e.value)


def test_a_narrow_resonance_gets_the_nodes_it_needs(jit):
    """A tester's Fabry-Perot cavity (5-layer quarter-wave mirrors around a half-wave spacer):
    its ~2-nm resonance at 550 nm fell between the two nodes of the 545-550 nm bin, measured
    0.785 +- 0 against a bin mean of 0.768. The nodes are now checked against a fine rule and
    doubled until the flat stack's bin means agree to BIN_MEAN_TOLERANCE; a resonance that even
    the check's nodes cannot resolve is refused in one line."""
    from calidea_mi.spectrometer.forward import BIN_MEAN_TOLERANCE
    n_h, n_l = 2.3, 1.46
    h, lo = (n_h, 550 / 4 / n_h), (n_l, 550 / 4 / n_l)
    cavity = cm.Stack([h, lo] * 5 + [(n_l, 550 / 2 / n_l)] + [lo, h] * 5, 1.0, 1.52)
    bins = SpectralBins.uniform(380.0, 780.0, 5.0)
    truth = np.array([cavity.reflectance(np.linspace(a, b, 5001), 0.0).mean()
                      for a, b in zip(bins.edges[:-1], bins.edges[1:])])
    assert nodes_per_bin(bins, [cavity]) > 2 and nodes_per_bin(bins, [cm.Stack.paper()]) == 2
    res = measure(0.0, stack=cavity, flat=True, rays=2 ** 10, batches=2, bin_width_nm=5.0)
    at = int(np.argmin(np.abs(res.wavelength_nm - 547.5)))
    assert abs(truth[at] - 0.7677) < 1e-3                     # (the resonance's bin)
    np.testing.assert_allclose(res.values, truth, atol=2 * BIN_MEAN_TOLERANCE)
    np.testing.assert_allclose(res.flat, truth, atol=2 * BIN_MEAN_TOLERANCE)
    with pytest.raises(ValueError, match=r"changes faster than \d+ wavelength nodes per bin resolve .*narrower bins")\
            as e:
        nodes_per_bin(SpectralBins.uniform(380.0, 780.0, 20.0), [cavity])
    assert "\n" not in str(e.value)


def test_one_batch_still_warns_of_truncation(jit):
    """With one batch the error bars are NaN, and every "truncation above the error bars" test
    was False: max_bounces=1 dropped 4.6 % of the power unsaid (and NumPy warned of an all-NaN
    slice). The floor is then the comparison, as with 8 batches' tiny error bars."""
    for batches in (1, 8):
        with pytest.warns(AccuracyWarning, match="truncation dropped more power than the error bars"):
            with warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)
                r = measure(15.0, batches=batches, rays=2 ** 12, preset="paper", bin_width_nm=20.0, max_bounces=1)
        assert np.isnan(r.stderr).all() == (batches == 1)


def test_the_node_check_takes_a_csv_material_from_any_folder(tmp_path, monkeypatch):
    """The check rebuilt the stack from its JSON, whose tabulated material names its CSV as given:
    from another folder it was "no such CSV file" (the engine could not be built)."""
    csv = tmp_path / "m.csv"
    wl = np.arange(350.0, 851.0, 10.0)
    csv.write_text("wavelength_nm,n,k\n" + "".join(f"{w},{1.5 + 1e4 / w ** 2},0\n" for w in wl))
    monkeypatch.chdir(tmp_path)
    stack = cm.Stack([(cm.Tabulated.from_csv("m.csv"), 90.0)] * 6, 1.0, 1.56)
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.chdir(other)
    assert nodes_per_bin(SpectralBins.uniform(400.0, 700.0, 5.0), [stack]) == 2
