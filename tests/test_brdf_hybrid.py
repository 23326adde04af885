"""``BrdfSetup(method="hybrid")`` (calidea_mi/multiscale/hybrid.py): the paper's lossless dips
as the closed form's air lobe plus the forward engine's substrate light. Its pieces: the
engine's ``paths`` (the air and substrate parts of one run add up to the whole), the entry
density's warp and weights (importance sampling, unbiased); then the hybrid against the forward
engine alone on the same lossless dips (two methods that must agree), the physics of the
substrate light (near the horizon), and its refusals."""
import numpy as np
import pytest

from brdf_cells import one_per_cell
from student_t import mean_t_squared_bound
from calidea_mi.multiscale import BrdfSetup, brdf
from calidea_mi.multiscale.brdf import engine_for
from calidea_mi.optics import Stack, material
from calidea_mi.spectrometer.rays import EntryDensity

BINS = dict(theta_step_deg=10.0, phi_step_deg=30.0, wavelength_min_nm=400.0, wavelength_max_nm=700.0,
            bin_width_nm=50.0)
BATCHES = 16


def _totals(jit, paths, entry=None, rays=2 ** 15, seed=5):
    engine, _, _ = engine_for(15.0, 0.0, BrdfSetup(**BINS), {"paths": paths})
    if entry is not None:
        engine.entry_density = EntryDensity(entry)
    run = engine.run_binned(rays, 8, seed)
    return np.asarray(run.totals, dtype=np.float64)          # (batches, 4, bins + 1, n_wl)


def test_air_and_substrate_paths_add_up_to_all_of_one_run(jit):
    """Same rays, same trees: each detected path is air or substrate, so the two tallies add up
    to ``paths="all"`` per batch, part and bin; the substrate part is there and lies near the
    horizon (its rays re-enter the air through a neighbour's wall), the air part is most."""
    every, air, sub = (_totals(jit, p) for p in ("all", "air", "substrate"))
    np.testing.assert_allclose(air + sub, every, rtol=2e-6, atol=1e-12)
    n_theta = 9
    per_ring = sub[:, 0, :-1].sum(axis=(0, 2)).reshape(n_theta, -1).sum(axis=1)
    assert 0 < sub[:, 0].sum() < 0.1 * every[:, 0].sum()
    assert per_ring[7:].sum() > 0.5 * per_ring.sum()           # beyond 70 deg


def _trans_per_leaf(tree):
    """Refractions (FLAG_TRANS records) on each leaf's path, followed up its parent chain."""
    from calidea_mi.spectrometer.tree import FLAG_TRANS, NO_RECORD
    flags, parent = (np.asarray(getattr(tree.records, k)).astype(np.int64) for k in ("flags", "parent"))
    cur = np.asarray(tree.leaves.parent).astype(np.int64)
    count = np.zeros(len(cur), dtype=np.int64)
    live = cur != NO_RECORD
    while live.any():
        count[live] += (flags[cur[live]] & FLAG_TRANS) != 0
        cur[live] = parent[cur[live]]
        live = cur != NO_RECORD
    return count


def test_substrate_paths_are_those_refracted_in_and_out(jit):
    """On the traced tree: every substrate leaf's path has two refractions or more (into the
    substrate and back out), every air leaf's none; with the transmitted light switched off no
    path is a substrate one."""
    from calidea_mi.spectrometer.rays import SourceSampler
    from calidea_mi.spectrometer.tree import only_paths
    engine, _, _ = engine_for(15.0, 0.0, BrdfSetup(**BINS), {})
    rays = SourceSampler(engine.source, engine.sample, "cell", 3).next(2 ** 15)
    tree = engine.tracer.trace(rays)
    sub, air = (_trans_per_leaf(only_paths(jit, tree, p, 17)) for p in ("substrate", "air"))
    assert len(sub) > 20 and len(sub) + len(air) == len(tree.leaves)
    assert sub.min() >= 2 and air.max() == 0
    closed, _, _ = engine_for(15.0, 0.0, BrdfSetup(**BINS), {"transmission": False})
    assert len(only_paths(jit, closed.tracer.trace(rays), "substrate", 17).leaves) == 0


def test_a_rays_weight_does_not_change_which_paths_are_traced(jit):
    """The collapse level is relative to a path's own source ray: the same rays weighted 2^-10
    (a cell importance sampling favours 1000-fold; a power of 2 scales float32 exactly) make the
    same tree, leaves and records, every power scaled by the weight (against an absolute level,
    such rays collapsed 1000 times earlier)."""
    import dataclasses
    from calidea_mi.spectrometer.rays import SourceSampler
    engine, _, _ = engine_for(15.0, 0.0, BrdfSetup(**BINS), {"collapse": 1e-4})
    rays = SourceSampler(engine.source, engine.sample, "cell", 3).next(2 ** 14)
    plain = engine.tracer.trace(rays)
    light = engine.tracer.trace(dataclasses.replace(rays, weight=np.full(len(rays), 2.0 ** -10)))
    assert len(light.leaves) == len(plain.leaves) and plain.ledger.counts["collapsed"] > 0
    assert light.ledger.counts == plain.ledger.counts
    np.testing.assert_array_equal(np.asarray(light.leaves.bin), np.asarray(plain.leaves.bin))
    for k, v in plain.ledger.flux.items():
        assert light.ledger.flux[k] == pytest.approx(2.0 ** -10 * v, rel=1e-6, abs=1e-15), k


def test_entry_density_draws_its_cells_and_weights_them_back_to_uniform():
    """Uniform points warped onto a density land in its cells in proportion (chi^2), never in a
    cell of density 0, each weighted 1 / (G1 G2 p) so that the weighted count of any region is
    its area; bad densities are refused in one line."""
    rng = np.random.default_rng(1)
    values = 0.2 + rng.random((4, 6)) ** 2        # (a cell of tiny density: rare, heavy weights)
    values[1, 2] = values[3, :] = 0.0
    d = EntryDensity(values)
    u = rng.random((200_000, 2))
    xy, w = d.warp(u)
    assert np.all((xy >= 0) & (xy < 1))
    i, j = (xy[:, 0] * 4).astype(int), (xy[:, 1] * 6).astype(int)
    counts = np.zeros((4, 6))
    np.add.at(counts, (i, j), 1)
    p = values / values.sum()
    assert counts[1, 2] == 0 and counts[3].sum() == 0
    expect = p * len(u)
    live = expect > 0
    chi2 = ((counts - expect)[live] ** 2 / expect[live]).sum()
    assert chi2 < live.sum() + 6 * np.sqrt(2 * live.sum())
    np.testing.assert_allclose(w, 1.0 / (24 * p[i, j]))
    inside = (xy[:, 0] < 0.3) & (xy[:, 1] > 0.55)        # a region cutting cells, none of density 0
    assert abs(np.sum(w * inside) / len(u) - 0.3 * 0.45) < 0.01
    for bad, message in ((np.zeros((2, 2)), "positive somewhere, got all zeros"),
                         (-np.ones((2, 2)), r"finite and >= 0, got -1.0 at \(0, 0\)"),
                         (np.ones(4), r"a 2-D array \(G1, G2\), got shape \(4,\)"),
                         (np.array([[1.0, np.nan]]), r"finite and >= 0, got nan at \(0, 1\)")):
        with pytest.raises(ValueError, match="entry_density must be " + message):
            EntryDensity(bad)
    np.testing.assert_array_equal(EntryDensity(d).p, d.p)          # a density given as one


def test_importance_sampled_substrate_light_has_the_uniform_expectation(jit):
    """The substrate part with entry points drawn from the pilot's density with only 2 % left
    uniform (weights from ~1/20 where the substrate light starts to 50 elsewhere) agrees with
    the uniform one within their error bars, per wavelength bin; so does a lopsided density
    that follows nothing."""
    from calidea_mi.multiscale.hybrid import substrate_entry_density
    engine, _, _ = engine_for(15.0, 0.0, BrdfSetup(**BINS), {"paths": "substrate"})
    peaked, seen = substrate_entry_density(engine, seed=11, rays=2 ** 15, uniform_share=0.02)
    assert seen > 300                                  # (~2 % of the rays at 15 deg)
    assert peaked.max() > 10 and peaked.min() == pytest.approx(0.02)
    uniform = _totals(jit, "substrate", rays=2 ** 16)
    rng = np.random.default_rng(7)
    lopsided = 0.2 + rng.random((16, 16)) * np.linspace(0.0, 4.0, 16)[:, None]
    for density in (peaked, lopsided):
        _agree(uniform, _totals(jit, "substrate", density, rays=2 ** 16))


def _agree(uniform, weighted):
    """Two runs' substrate albedo per wavelength bin agree (mean z^2 within the t law's)."""
    a, b = uniform[:, 0, :-1].sum(axis=1), weighted[:, 0, :-1].sum(axis=1)       # (batches, n_wl)
    se = np.hypot(a.std(axis=0, ddof=1), b.std(axis=0, ddof=1)) / np.sqrt(len(a))
    z = (a.mean(axis=0) - b.mean(axis=0)) / se
    assert np.mean(z ** 2) < mean_t_squared_bound(len(z), len(a) - 1), z


@pytest.fixture(scope="module")
def pair(jit):
    """(hybrid, forward engine alone) at the paper's 15 deg on its lossless dips."""
    hybrid = brdf(15.0, 0.0, method="hybrid", rays=2 ** 16, batches=BATCHES, seed=3, **BINS)
    mc = brdf(15.0, 0.0, rays=2 ** 18, batches=BATCHES, seed=4, **BINS)
    return hybrid, mc


def test_hybrid_agrees_with_the_forward_engine_alone(pair):
    """Per direction bin above 1 % of the lobe's peak, z (difference over the combined error
    bar, averaged over the bin's wavelengths) has the t law's mean z^2 at most; the albedo per
    wavelength bin agrees within 3 combined errors; the delta lobe is the closed form's."""
    hybrid, mc = pair
    assert hybrid.attrs["method"] == "hybrid" and hybrid.attrs["rays_per_incidence"] == 2 ** 16
    h, eh = hybrid.brdf.values[0, 0], hybrid.brdf_stderr.values[0, 0]
    m, em = mc.brdf.values[0, 0], mc.brdf_stderr.values[0, 0]
    sel = (h > 0.01 * h.max()) & one_per_cell(hybrid.phi_o_cell_bins.values, h.shape[-1])[None]   # each cell once
    z = np.where(sel, (m - h) / np.where(sel, np.hypot(em, eh), 1.0), 0.0)
    counted = sel.sum(axis=0)
    bins = counted > 0
    z_bin = z.sum(axis=0)[bins] / counted[bins]
    assert np.mean(z_bin ** 2) < mean_t_squared_bound(int(bins.sum()), BATCHES - 1), np.mean(z_bin ** 2)
    err = np.hypot(hybrid.albedo_stderr.values[0, 0], mc.albedo_stderr.values[0, 0])
    diff = hybrid.albedo.values[0, 0] - mc.albedo.values[0, 0]
    assert np.all(np.abs(diff) < 3 * err), (diff, err)      # (without the substrate light: 7e-4, 40 errors)


def test_hybrid_minus_the_closed_form_is_the_substrate_light_near_the_horizon(pair):
    """The hybrid less the closed form without transmission: positive light, 1-5 % of the
    lobe's albedo at 15 deg (measured 2.3 %), most of it beyond 70 deg, where the closed form
    alone has almost none."""
    hybrid, _ = pair
    closed = brdf(15.0, 0.0, method="analytic", transmission=False, **BINS)
    psa = BrdfSetup(**BINS).directions.projected_solid_angle()
    extra = ((hybrid.brdf - closed.brdf).values[0, 0] * psa).sum(axis=(0, 2))     # per theta_o ring
    lobe = (closed.brdf.values[0, 0] * psa).sum(axis=(0, 2))
    assert 0.01 < extra.sum() / lobe.sum() < 0.05
    assert extra[7:].sum() > 0.5 * extra.sum() and extra[7:].sum() > 5 * lobe[7:].sum()


def test_too_few_rays_for_the_substrate_light_are_said(jit):
    """A pilot that sees under MIN_PILOT_PATHS substrate paths warns that the substrate part's
    error bars are unreliable (at 2^9 rays its bins are 0 +- 0 where the light is)."""
    from calidea_mi.spectrometer.forward import AccuracyWarning
    with pytest.warns(AccuracyWarning, match=r"of the pilot's 512 rays, \d+ only brought back substrate light"):
        brdf(15.0, 0.0, method="hybrid", rays=2 ** 9, batches=4, **BINS)


def test_a_hybrid_table_from_the_cli_is_written_and_read_back(tmp_path, jit, capsys):
    """``calidea brdf --method hybrid`` over two azimuths: the BRDF file of the hybrid (its
    error attribute, no Monte Carlo delta estimate), the same numbers as ``brdf()`` point by
    point."""
    from calidea_mi.cli import main
    from calidea_mi.multiscale.table import load_brdf_table
    out = tmp_path / "h.nc"
    argv = ["brdf", "--incidence", "15", "--azimuth", "0", "10", "--method", "hybrid", "--rays", "16384",
            "--batches", "4", "--theta-step", "10", "--phi-step", "30", "--bin-nm", "100", "--quiet", "--no-plot",
            "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    ds = load_brdf_table(out)
    assert ds.attrs["method"] == "hybrid" and "added in quadrature" in ds.attrs["error"]
    assert "delta_weight_mc" not in ds and ds.sizes["phi_i_deg"] == 2
    one = brdf(15.0, 10.0, method="hybrid", rays=16384, batches=4, seed=int(ds.point_seed.values[0, 1]),
               theta_step_deg=10.0, phi_step_deg=30.0, bin_width_nm=100.0)
    np.testing.assert_array_equal(ds.brdf.values[0, 1], one.brdf.values[0, 0])


@pytest.mark.parametrize("kwargs, error, message", [
    ({"stack": Stack(Stack.paper().layers, incident=1.0, substrate=material("melanin_stavenga"))}, ValueError,
     "absorbs it: use method='analytic'"),
    ({"flat": True}, ValueError, "the flat stack sends none back"),
    ({"transmission": False}, ValueError, "leave transmission unset, got False"),
    ({"paths": "air"}, TypeError, "sets paths itself"),
    ({"preset": "paper"}, ValueError, "drop preset"),
    ({"triangles_per_cell": 500}, ValueError, "triangles_per_cell must be >= 2000"),
    ({"stack": Stack(Stack.paper().layers, incident=1.0, substrate=material("bk7"))}, ValueError,
     "is dispersive"),
    ({"max_bounces": 0}, ValueError, "max_bounces"),
    ({"collapse_typo": 1e-6}, TypeError, "unknown or fixed option 'collapse_typo'"),
])
def test_hybrid_refusals_are_one_line(kwargs, error, message):
    with pytest.raises(error, match=message) as e:
        brdf(15.0, 0.0, method="hybrid", rays=2 ** 10, **BINS, **kwargs)
    assert "\n" not in str(e.value)
