"""``BrdfSetup(method="analytic")``, the dips' reflection lobe in closed form
(calidea_mi/multiscale/analytic.py), against two independent references: the forward engine on
the 20000-triangle mesh (within the two methods' error bars, per bounce count, for hemispheres
and a shallower cap, with the transmitted light switched off or absorbed by a melanin
substrate), and the tests' own closed forms (/tests/dip_closed_form.py, point by point). Also its
physics (Helmholtz reciprocity point by point), its reuse of a turned incidence, and its refusals.
"""
import math

import numpy as np
import pytest

import dip_closed_form as cf
from brdf_cells import one_per_cell, summed_error
from student_t import mean_t_squared_bound
from calidea_mi.geometry import DimpleLattice
from calidea_mi.multiscale import BrdfSetup, brdf
from calidea_mi.multiscale import analytic
from calidea_mi.optics import Stack, material
from calidea_mi.spectrometer.forward import gauss_legendre_nodes, nodes_per_bin

BINS = dict(theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=50.0)
BATCHES = 16
CAP = DimpleLattice(depth_um=30.0)
MELANIN = Stack(Stack.paper().layers, incident=1.0, substrate=material("melanin_stavenga"))

#: (incidence, azimuth, BrdfSetup fields, engine options) compared with the forward engine
CASES = {
    "hemisphere, normal incidence": (0.0, 0.0, {}, {"transmission": False}),
    "hemisphere, 45 deg off-axis": (45.0, 30.0, {}, {"transmission": False}),
    "cap 30 of 44 um deep": (30.0, 10.0, {"surface": CAP}, {"transmission": False}),
    "melanin substrate": (15.0, 0.0, {"stack": MELANIN}, {}),
}


@pytest.fixture(scope="module", params=list(CASES))
def pair(request, jit):
    """(analytic, Monte Carlo) Datasets of one case."""
    theta, phi, fields, options = CASES[request.param]
    mc = brdf(theta, phi, rays=2 ** 18, batches=BATCHES, seed=3, **BINS, **fields, **options)
    an = brdf(theta, phi, method="analytic", **BINS, **fields, **options)
    return an, mc


def _bound(n):
    """Upper bound on the mean z^2 of n direction bins (Student's t, BATCHES - 1 dof): exceeded
    by chance with probability 1e-4."""
    return mean_t_squared_bound(int(n), BATCHES - 1)


def test_each_bounce_count_agrees_with_the_forward_engine(pair):
    """Per part (one, two, three or more bounces) and direction bin above 5 % of the part's
    peak: z = difference / combined error bar (the engine's standard error, the closed form's
    quadrature estimate), averaged over the bin's wavelengths (the engine's noise is geometric:
    one bin's wavelengths share it), has the t law's mean z^2 at most; each part's albedo
    agrees within 3 combined errors."""
    an, mc = pair
    psa = BrdfSetup(**BINS).directions.projected_solid_angle()
    assert an.attrs["method"] == "analytic" and mc.attrs["method"] == "monte_carlo"
    cells = mc.phi_o_cell_bins.values
    np.testing.assert_array_equal(an.phi_o_cell_bins.values, cells)
    for part in ("one_bounce", "two_bounce", "three_plus"):
        a, ea = an[f"brdf_{part}"].values[0, 0], an[f"brdf_{part}_stderr"].values[0, 0]
        m, em = mc[f"brdf_{part}"].values[0, 0], mc[f"brdf_{part}_stderr"].values[0, 0]
        sel = (a > 0.05 * a.max()) & one_per_cell(cells, a.shape[-1])[None]      # each cell once
        z = np.where(sel, (m - a) / np.where(sel, np.hypot(em, ea), 1.0), 0.0)
        counted = sel.sum(axis=0)
        bins = counted > 0
        if bins.sum() >= 4:                           # (few three-bounce bins at some incidences)
            z_bin = z.sum(axis=0)[bins] / counted[bins]
            assert np.mean(z_bin ** 2) < _bound(bins.sum()), (part, np.mean(z_bin ** 2), bins.sum())
        alb_a, alb_m = (a * psa).sum(axis=(1, 2)), (m * psa).sum(axis=(1, 2))
        err = np.hypot(summed_error(em * psa, cells), (ea * psa).sum(axis=(1, 2)))
        assert np.all(np.abs(alb_a - alb_m) < 3 * err + 1e-6), (part, alb_a, alb_m, err)


def test_the_delta_lobe_and_albedo_are_the_exact_ones(pair):
    """delta_weight = (1 - pi r^2 / a^2) R_stack(theta_i) (the nominal circle, not the mesh's
    polygon), and albedo = delta + the lobe's integral."""
    an, mc = pair
    setup = BrdfSetup(**BINS)
    share = float(an.flat_share)
    assert share == pytest.approx(1 - math.pi * 44.0 ** 2 / 133.0 ** 2, rel=1e-12)
    assert abs(share - float(mc.flat_share)) < 2e-3            # the mesh's rim is a polygon
    theta = float(an.theta_i_deg[0])
    stack = MELANIN if "melanin" in an.attrs["stack_json"] else setup.stack
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    R = (stack.reflectance(nodes, theta) * w).reshape(-1, nodes_per_bin(setup.spectral_bins())).sum(axis=1)
    np.testing.assert_allclose(an.delta_weight.values[0, 0], share * R, rtol=1e-12)
    lobe = (an.brdf.values[0, 0] * setup.directions.projected_solid_angle()).sum(axis=(1, 2))
    np.testing.assert_allclose(an.albedo.values[0, 0], share * R + lobe, rtol=1e-6)


def _geometry(surface, theta_i):
    R = surface.sphere_radius_um
    return R, R - surface.dip_depth_um, surface.periodic_cell().area_um2, math.cos(math.radians(theta_i))


def _evaluator(setup, theta_i, phi_i):
    """The lobe's ``evaluate(o, weight, n_sub)`` at one incidence from the tests' own propagation
    and geometry (16 bounces, Stokes powers of ``setup``'s stack and bins)."""
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    powers = analytic.spectral_powers(setup.stack, nodes, w, len(setup.spectral_bins()), 16, "stokes")
    d, geo = cf.propagation(theta_i, phi_i), _geometry(setup.surface, theta_i)
    return lambda o, weight, n_sub: analytic._means(o, weight, n_sub, d, geo, powers)


def _random_up(n, seed):
    rng = np.random.default_rng(seed)
    u, phi = rng.random(n), 2 * math.pi * rng.random(n)
    s = np.sqrt(1 - u ** 2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), u], axis=1)


def test_point_values_are_the_tests_closed_forms():
    """At 4000 random outgoing directions the one- and two-bounce values equal the tests' own
    closed forms (rotations of direction vectors and tests on the hit points, not arcs): to
    1e-4 of the lobe's scale (the module's spectral powers are interpolated on a 0.09-deg grid),
    and a path exists in the same directions but for at most 0.1 % (edges within rounding)."""
    setup = BrdfSetup(**BINS)
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    powers = analytic.spectral_powers(setup.stack, nodes, w, len(setup.spectral_bins()), 16, "stokes")
    for theta, phi in ((15.0, 0.0), (50.0, 70.0)):
        o = _random_up(4000, int(theta))
        d = cf.propagation(theta, phi)
        ours = analytic._means(o, np.ones(len(o)), 1, d, _geometry(setup.surface, theta), powers)
        for bounces in (1, 2):
            ref, exists = cf.lobe(setup.stack, nodes, w, theta, phi, o, 44.0, 133.0, bounces,
                                  per_bin=nodes_per_bin(setup.spectral_bins()))
            got = ours[bounces - 1].T
            scale = np.max(ref)
            close = np.all(np.abs(got - ref) <= 1e-4 * scale, axis=0)
            assert close.mean() > 0.999, (theta, bounces, close.mean())
            assert ((got.max(axis=0) > 0) != exists).mean() < 0.001


@pytest.mark.parametrize("surface", [DimpleLattice(), CAP], ids=["hemisphere", "cap"])
def test_helmholtz_reciprocity_point_by_point(surface):
    """f(i -> o) = f(o -> i) at 2000 random pairs of directions (all bounce counts summed): the
    k-bounce paths reversed, with the same cross-section, angles and visibility."""
    setup = BrdfSetup(surface=surface, **BINS)
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    powers = analytic.spectral_powers(setup.stack, nodes, w, len(setup.spectral_bins()), 16, "stokes")
    a, b = _random_up(2000, 1), _random_up(2000, 2)
    forward = np.empty((2000, len(setup.spectral_bins())))
    backward = np.empty_like(forward)
    for j in range(2000):
        th_a, th_b = (math.degrees(math.acos(v[2])) for v in (a[j], b[j]))
        forward[j] = analytic._means(b[j:j + 1], np.ones(1), 1, -a[j], _geometry(surface, th_a), powers).sum(axis=0)[0]
        backward[j] = analytic._means(a[j:j + 1], np.ones(1), 1, -b[j], _geometry(surface, th_b), powers).sum(axis=0)[0]
    assert np.count_nonzero(forward.max(axis=1)) > 500                 # many pairs have paths
    np.testing.assert_allclose(forward, backward, rtol=1e-9, atol=1e-12 * forward.max())


@pytest.mark.parametrize("surface", [DimpleLattice(), DimpleLattice(lattice="hexagonal"), CAP],
                         ids=["square", "hexagonal", "cap"])
def test_a_perfect_mirror_sends_back_all_the_light_entering_the_dips(surface):
    """With R = 1 at every bounce (64 of them), every ray entering a dip's opening leaves it:
    the lobe's integral is the dips' share of the cell, pi r^2 / a_cell (0.344 square, 0.397
    hexagonal), within its error bars plus the grazing paths of more than 64 bounces (< 0.1 %).
    A wrong cross-section, visibility or cell area would show here."""
    setup = BrdfSetup(surface=surface, theta_step_deg=5.0, phi_step_deg=10.0, bin_width_nm=50.0, method="analytic")
    powers = np.ones((64, analytic.THETA_NODES, 1))
    dirs = setup.directions
    psa = dirs.projected_solid_angle()
    share = math.pi * surface.radius_um ** 2 / surface.periodic_cell().area_um2
    for theta in (0.0, 35.0, 70.0):
        d = cf.propagation(theta, 10.0)
        geo = _geometry(surface, theta)
        evaluate = lambda o, w, n: analytic._means(o, w, n, d, geo, powers)  # noqa: E731
        retro = (math.radians(theta), math.radians(10.0)) if theta > 0 else None
        f, err, _ = analytic._adaptive(np.asarray(dirs.theta_edges_deg), np.asarray(dirs.phi_edges_deg),
                                       evaluate, retro)
        total = float((f.sum(axis=0)[0] * psa).sum())
        bar = float((err.sum(axis=0)[0] * psa).sum())
        assert abs(total - share) <= bar + 1e-3 * share, (theta, total, share, bar)


def test_a_turned_incidence_is_the_turned_lobe():
    """phi_i = 62.6 deg is 25 outgoing steps of 2.5 deg plus 0.1: the lobe reused from phi_i =
    0.1 (rolled by 25 bins) equals the lobe computed at 62.6 itself (one 90-deg row, whose
    2.5-deg bins span 1.8 deg of arc at its middle: every bin is its own cell, so a roll off by
    one bin would show)."""
    setup = BrdfSetup(theta_step_deg=90.0, phi_step_deg=2.5, bin_width_nm=50.0)
    assert np.all(setup.directions.phi_cells() == 1)
    analytic._LOBES.clear()
    reused, err, _ = analytic._lobe(setup, 30.0, 62.6, 16)
    key = next(iter(analytic._LOBES))
    assert key[-2] == pytest.approx(0.1)                                # computed once, at r
    dirs, evaluate = setup.directions, _evaluator(setup, 30.0, 62.6)
    direct, direct_err, _ = analytic._adaptive(np.asarray(dirs.theta_edges_deg), np.asarray(dirs.phi_edges_deg),
                                               evaluate, (math.radians(30.0), math.radians(62.6)))
    np.testing.assert_allclose(reused, direct, rtol=1e-6, atol=1e-9 * direct.max())


def test_a_turned_incidence_is_pooled_after_its_turn():
    """On a grid whose rows pool (10 x 2 deg: the first two, in 9s and 3s), the reused lobe is pooled after the
    roll: it equals the lobe computed at 62.5 deg itself, then pooled (pooling before the roll
    would shift the cells by 31 bins, off their quadrant-tiling places)."""
    setup = BrdfSetup(theta_step_deg=10.0, phi_step_deg=2.0, bin_width_nm=100.0)
    dirs = setup.directions
    assert list(dirs.phi_cells()[:3]) == [9, 3, 1]
    analytic._LOBES.clear()
    reused, _, _ = analytic._lobe(setup, 30.0, 62.5, 16)
    direct, _, _ = analytic._adaptive(np.asarray(dirs.theta_edges_deg), np.asarray(dirs.phi_edges_deg),
                                      _evaluator(setup, 30.0, 62.5), (math.radians(30.0), math.radians(62.5)))
    np.testing.assert_allclose(reused, dirs.pooled(direct), rtol=1e-6, atol=1e-9 * direct.max())
    assert np.abs(dirs.pooled(direct) - direct).max() > 1e-3 * direct.max()     # (the pooling shows)


def test_normal_incidence_repeats_one_column_of_azimuth_bins():
    """Lit along its axis a dip is a body of revolution: every azimuth bin of a theta row has the
    same mean, so the lobe computes one column and repeats it. That equals the lobe computed
    over every bin, to 1e-5 (a bin whose error bar sits at TOLERANCE may be refined once more
    in some columns than in others, by rounding at its edges: 2e-6 seen on the 2-deg grid), and
    the error bars within 10 % (such a bin's moved by 2 %)."""
    setup = BrdfSetup(theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=50.0)
    analytic._LOBES.clear()
    column, column_err, _ = analytic._lobe(setup, 0.0, 0.0, 16)
    dirs, evaluate = setup.directions, _evaluator(setup, 0.0, 0.0)
    full, full_err, _ = analytic._adaptive(np.asarray(dirs.theta_edges_deg), np.asarray(dirs.phi_edges_deg),
                                           evaluate, None)
    assert column.shape == full.shape and full.max() > 0
    np.testing.assert_allclose(full, np.broadcast_to(full[..., :1], full.shape), rtol=1e-5, atol=1e-9 * full.max())
    np.testing.assert_allclose(column, full, rtol=1e-5, atol=1e-9 * full.max())
    np.testing.assert_allclose(column_err.sum(axis=0), full_err.sum(axis=0), rtol=0.1, atol=1e-6 * full.max())


def test_the_grazing_retro_reflection_bin_agrees_with_an_independent_rule():
    """At 87.5 deg (2-deg bins) the lobe peaks in the retro-reflection bin. Near that apex a
    path's plane, and so its existence, depends on the direction of approach only, so its edges
    run along Duffy's u and the rule is refined along v. Its value must agree with the midpoint
    rule on 1024 x 1024 cells, Richardson-extrapolated from 512 (that rule converges as h
    there), within its error bar plus a quarter of the midpoint rule's last change; the error
    bar must meet TOLERANCE. Duffy's 16 x 16 squares alone were 3 % off at 410-460 nm, with a
    0.2 % error bar (the change from 8 x 8: both grids cut the same edges)."""
    theta, phi = 87.5, 1.5
    setup = BrdfSetup(theta_step_deg=2.0, phi_step_deg=2.0, bin_width_nm=50.0)
    dirs, evaluate = setup.directions, _evaluator(setup, theta, phi)
    te, pe = analytic.bin_edges_rad(dirs.theta_edges_deg, dirs.phi_edges_deg)
    retro = (math.radians(theta), math.radians(phi))
    (b,) = analytic.retro_touching(te, pe, retro)
    f, err = (a.sum(axis=0) for a in analytic._retro_bin(te, pe, b, retro, evaluate, 1e-300))
    mid_512, mid_1024 = (analytic._bin_rules(te, pe, np.array([b]), n, evaluate)[0].sum(axis=0)[0]
                         for n in (512, 1024))
    extrapolated, change = 2 * mid_1024 - mid_512, np.abs(mid_1024 - mid_512)
    assert np.all(np.abs(f - extrapolated) <= err + 0.25 * change), (f, extrapolated, err, change)
    assert np.all(err <= analytic.TOLERANCE * f), err / f


@pytest.mark.parametrize("theta,phi,theta_edges,phi_edges", [
    (87.5, 1.5, (86.0, 88.0), (64.0, 66.0, 68.0, 70.0, 72.0)),
    (60.0, 0.0, (54.0, 56.0), (10.0, 12.0)),
    (60.0, 0.0, (68.0, 70.0), (88.0, 90.0)),
], ids=["grazing, 87.5 deg", "60 deg, error fell 65x", "60 deg, error fell 19x"])
def test_error_bars_cover_the_error_where_the_rules_agree_by_chance(theta, phi, theta_edges, phi_edges):
    """Features of many-bounce paths can hide from both rules on a coarse grid:
    * at 87.5 deg near the horizon, at 16 cells a side the rules agreed to 6e-5 while 0.9 %
      off (error bar 51x too small; 13x two bins away);
    * at 60 deg, the error bar fell from 3.7e-2 to 5.7e-4 on halving the cells to 8 a side
      (and from 7e-2 to 4e-3 in the other bin), while 0.9 % (1.7 %) off: 20x (13x).
    The error bars (the rules' distance or a third of the change from n / 2; a bin settles only
    where its error bar fell at most MAX_FALL in a halving; bins this grazing refined to 16 cells
    at least; the widest relative error bar over the wavelengths) must cover the distance to
    the midpoint rule on 512 x 512 cells within 3 of them (plus that rule's own, and 1e-4 of the
    value), at each wavelength above 1 % of these bins' peak. (At 87.5 deg the bin at
    phi_o 72-74 deg was still 3.1 error bars off, 1.5 %, before MAX_FALL.)"""
    evaluate = _evaluator(BrdfSetup(), theta, phi)
    theta_edges, phi_edges = np.array(theta_edges), np.array(phi_edges)
    f, err, _ = analytic._adaptive(theta_edges, phi_edges, evaluate, None)
    f, err = f.sum(axis=0)[:, 0], err.sum(axis=0)[:, 0]                       # (n_wl, bins)
    te, pe = analytic.bin_edges_rad(theta_edges, phi_edges)
    mid, corner = analytic._bin_rules(te, pe, np.arange(len(pe)), 512, evaluate)
    ref, ref_err = mid.sum(axis=0).T, np.abs(mid - corner).sum(axis=0).T
    counted = f > 0.01 * f.max()
    assert counted.sum() > 20
    deviation = np.abs(f - ref)
    bar = 3 * (err + ref_err) + 1e-4 * f              # (1e-4: the reference's accuracy, 512 against 1024)
    assert np.all(deviation[counted] <= bar[counted]), np.max((deviation / bar)[counted])
    assert np.max(deviation[counted] / f[counted]) > 1e-4          # (the bins have an error worth covering)


def test_an_existence_edge_on_the_first_grid_points_is_caught():
    """At normal incidence an edge of the hemisphere's rim paths meets the 4-cell grid's points
    in the bin theta_o 12-14 deg: there the rules' difference said 0.5 % while the value was
    1.9 % off (which side the tied points count on is rounding). Every bin goes to MIN_PER_AXIS
    cells, where the fall of its error bar is checked: the value must be within 3 error bars
    (and 1e-4) of the midpoint rule on 997 x 997 cells (a prime: no point on the same edge)."""
    evaluate = _evaluator(BrdfSetup(), 0.0, 0.0)
    f, err, finest = analytic._adaptive(np.array([12.0, 14.0]), np.array([0.0, 2.0]), evaluate, None)
    f, err = f.sum(axis=0)[:, 0, 0], err.sum(axis=0)[:, 0, 0]
    mid, _ = analytic._bin_rules(np.radians([[12.0, 14.0]]), np.radians([[0.0, 2.0]]), np.array([0]), 997, evaluate)
    ref = mid.sum(axis=0)[0]
    assert finest >= analytic.MIN_PER_AXIS
    assert np.max(np.abs(f - ref) / ref) > 1e-3                   # (an error worth covering)
    assert np.all(np.abs(f - ref) <= 3 * err + 1e-4 * ref), np.max(np.abs(f - ref) / err)


def test_bins_near_the_horizon_are_refined_even_where_every_first_error_bar_is_small():
    """Bins reaching beyond GRAZING_DEG go to GRAZING_PER_AXIS cells a side at least, also when
    no bin of the grid asks for refinement (a lone lit bin at theta_o 80-86 deg, 75 deg
    incidence: its first error bar is below TOLERANCE)."""
    lobe, calls = _evaluator(BrdfSetup(), 75.0, 1.0), []
    evaluate = lambda o, w, n: calls.append(n) or lobe(o, w, n)  # noqa: E731
    f, _, finest = analytic._adaptive(np.array([80.0, 86.0]), np.array([200.0, 206.0]), evaluate, None)
    assert f.max() > 0
    assert finest >= analytic.GRAZING_PER_AXIS
    assert max(calls) >= analytic.GRAZING_PER_AXIS ** 2


@pytest.mark.parametrize("kwargs,message", [
    (dict(), "no light coming back out of the substrate"),
    (dict(transmission=False, collapse=1e-3), "takes no option 'collapse'"),
    (dict(transmission=False, max_bounces=0), "max_bounces"),
])
def test_refusals_name_what_is_wrong_before_any_work(kwargs, message, monkeypatch):
    """The paper's lossless substrate without transmission=False (its light would be missing),
    engine options that have no meaning without rays, a bad bounce limit: one-line errors."""
    monkeypatch.setattr(analytic, "_adaptive", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises((ValueError, TypeError), match=message) as e:
        brdf(15.0, 0.0, method="analytic", **BINS, **kwargs)
    assert "\n" not in str(e.value)


def test_cli_method_analytic_refuses_the_lossless_substrate_and_writes_with_no_transmission(tmp_path, capsys):
    from calidea_mi.cli import main
    out = tmp_path / "a.nc"
    assert main(["brdf", "--method", "analytic", "--out", str(out), "--quiet", "--no-plot"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("calidea brdf: error: --method analytic has no light coming back")
    assert "--no-transmission" in err and len(err.splitlines()) == 1 and not out.exists()
    assert main(["brdf", "--method", "analytic", "--no-transmission", "--out", str(out), "--quiet", "--no-plot",
                 "--theta-step", "10", "--phi-step", "30", "--bin-nm", "50"]) == 0
    from calidea_mi.multiscale.table import load_brdf_table
    ds = load_brdf_table(out)
    assert ds.attrs["method"] == "analytic" and "quadrature" in ds.attrs["error"]
    assert "quadrature error" in capsys.readouterr().err
    assert main(["brdf", "--method", "analytic", "--no-transmission", "--preset", "paper", "--out",
                 str(tmp_path / "b.nc"), "--quiet", "--no-plot"]) == 2
    assert "drop --preset" in capsys.readouterr().err


def test_the_flat_sample_is_the_delta_lobe_alone(jit):
    """flat=True: no dips, so nothing comes back into the lobe even over a lossless substrate
    (no refusal); the lobe is 0 and the delta weight, R_stack itself."""
    ds = brdf(30.0, 0.0, method="analytic", flat=True, **BINS)
    setup = BrdfSetup(**BINS)
    nodes, w = gauss_legendre_nodes(setup.spectral_bins(), nodes_per_bin(setup.spectral_bins()))
    R = (setup.stack.reflectance(nodes, 30.0) * w).reshape(-1, nodes_per_bin(setup.spectral_bins())).sum(axis=1)
    assert float(ds.flat_share) == 1.0 and np.all(ds.brdf.values == 0)
    np.testing.assert_allclose(ds.delta_weight.values[0, 0], R, rtol=1e-12)


def test_a_grazing_incidences_lobe_in_its_thin_band_is_found(jit):
    """At 89.9 deg the whole lobe lies within ~0.3 deg of the horizon: 10-deg bins on 16 cells a
    side saw none of it (55 % of the lobe missed, with a 0.5 % error bar); the grazing bins' cells
    now follow the band, and the lobe's albedo agrees with the forward engine's. Where no grid
    of MAX_PER_AXIS cells can, the incidence is refused in one line before any work."""
    coarse = dict(theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=100.0, wavelength_min_nm=400.0,
                  wavelength_max_nm=700.0)
    psa = BrdfSetup(**coarse).directions.projected_solid_angle()
    an = brdf(89.9, 0.0, method="analytic", transmission=False, **coarse)
    mc = brdf(89.9, 0.0, rays=2 ** 16, batches=BATCHES, seed=2, transmission=False, **coarse)
    a, ea = ((an[v].values[0, 0] * psa).sum(axis=(1, 2)) for v in ("brdf", "brdf_stderr"))
    m = (mc.brdf.values[0, 0] * psa).sum(axis=(1, 2))
    em = np.sqrt(((mc.brdf_stderr.values[0, 0] * psa) ** 2).sum(axis=(1, 2)))
    assert np.all(np.abs(a - m) < 3 * np.hypot(ea, em)) and np.all(m > 0.005), (a, ea, m, em)
    assert analytic.grazing_cells(89.9, 10.0) == 256                      # 0.05-deg cells
    assert analytic.grazing_cells(87.5, 2.0) == analytic.GRAZING_PER_AXIS   # the table: as before
    with pytest.raises(ValueError, match=r"incidence_deg 89.99 is too grazing .* use theta_step_deg 2.5 \(or a "
                                         r"smaller divisor of 90\) or incidence_deg <= 89.9609") as e:
        brdf(89.99, 0.0, method="analytic", transmission=False, **coarse)
    assert "\n" not in str(e.value)
    analytic.grazing_cells(89.99, 2.5)                 # what it suggests works
    analytic.grazing_cells(89.9609, 10.0)


def test_a_rows_azimuths_run_as_one_job_per_lobe():
    """The 19 azimuths of a row share 4 lobes (remainders 0, 0.5, 1, 1.5 of phi_i by the 2-deg
    step): 4 jobs, each the points of one remainder; normal incidence is one lobe, one job."""
    from calidea_mi.multiscale.table import lobe_of
    from calidea_mi.studies.sweep import jobs_of
    tasks = [((i, j), {"incidence_deg": t, "azimuth_deg": p}, 0)
             for i, t in enumerate((0.0, 30.0)) for j, p in enumerate(np.arange(0.0, 45.1, 2.5))]
    jobs = jobs_of(tasks, lambda t: lobe_of(t, 2.0))
    assert sorted(t[0] for job in jobs for t in job) == sorted(t[0] for t in tasks)
    assert len(jobs) == 5 and len(jobs[0]) == 19 and {t[1]["incidence_deg"] for t in jobs[0]} == {0.0}
    for job in jobs[1:]:
        assert len({t[1]["azimuth_deg"] % 2.0 for t in job}) == 1
    assert sorted(len(job) for job in jobs[1:]) == [4, 5, 5, 5]


def test_spectral_powers_are_kept_per_stack_and_model():
    """The powers are computed once per process and reused by every lobe: a second stack, a
    second model or another bounce count gets its own, and each equals a fresh computation."""
    from calidea_mi.multiscale.analytic import _spectral_powers, spectral_powers
    nodes, weights = np.array([450.0, 460.0, 540.0, 550.0]), np.array([0.5, 0.5, 0.5, 0.5])
    paper, thin = Stack.paper(), Stack.paper(n_layers=4)
    cases = [(paper, 3, "stokes"), (thin, 3, "stokes"), (paper, 3, "average"), (paper, 2, "stokes")]
    got = [spectral_powers(s, nodes, weights, 2, k, m) for s, k, m in cases]
    again = [spectral_powers(s, nodes, weights, 2, k, m) for s, k, m in cases]
    for (s, k, m), a, b in zip(cases, got, again):
        assert a is b                                            # served from the cache
        np.testing.assert_array_equal(a, _spectral_powers(s, nodes, weights, 2, k, m))
        assert not a.flags.writeable
    assert not np.allclose(got[0], got[1]) and not np.allclose(got[0][1:], got[2][1:])
    assert got[3].shape[0] == 2 and np.array_equal(got[3], got[0][:2])


@pytest.mark.parametrize("depth_um, theta", [(1.0, 70.0), (0.5, 60.0)])
def test_a_bin_whose_midpoints_all_miss_the_light_is_refined(depth_um, theta):
    """On a shallow cap the lobe is a thin band: with 10 x 30-deg bins every midpoint of a bin
    could miss it while its corners saw it, and the bin was called settled at 0 (a tester's
    1-um cap at 70 deg: its two brightest bins 0 +- 1.25 against the engine's 0.85, half the
    lobe missing; 0.5 um at 60 deg: a lobe of 0). A perfect mirror's lobe must integrate to the
    openings' share of the cell, pi r^2 / a_cell, within its error bars."""
    surface = DimpleLattice.paper(depth_um=depth_um)
    setup = BrdfSetup(surface=surface, theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=400.0, method="analytic")
    dirs = setup.directions
    powers = np.ones((64, analytic.THETA_NODES, 1))
    d = cf.propagation(theta, 0.0)
    geo = _geometry(surface, theta)
    evaluate = lambda o, w, n: analytic._means(o, w, n, d, geo, powers)  # noqa: E731
    f, err, _ = analytic._adaptive(np.asarray(dirs.theta_edges_deg), np.asarray(dirs.phi_edges_deg), evaluate,
                                   (math.radians(theta), 0.0))
    psa = dirs.projected_solid_angle()
    total, bar = float((f.sum(axis=0)[0] * psa).sum()), float((err.sum(axis=0)[0] * psa).sum())
    share = math.pi * float(surface.dip_radii_um.max()) ** 2 / surface.periodic_cell().area_um2
    assert abs(total - share) <= bar + 1e-3 * share and bar < 0.05 * share, (total, share, bar)
