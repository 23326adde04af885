"""The macro-scale BSDF ``dimpled_multilayer`` against synthetic BRDF tables whose bin averages,
albedos and delta lobes are known in closed form (tests/macro_tables.py)."""
import math
from pathlib import Path

import numpy as np
import pytest

from calidea_mi.optics import Stack
from conftest import mitsuba_variant
from macro_tables import analytic_brdf, lobe_albedo, write_synthetic, synthetic_dataset

LANES = (450.0, 530.0, 610.0, 690.0)        # path wavelengths: table bin centres
FLAT_SHARE = 0.6


@pytest.fixture(scope="module")
def table_file(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("brdf") / "synthetic.nc", flat_share=FLAT_SHARE)


def _bsdf(mi, path, **extra):
    return mi.load_dict({"type": "dimpled_multilayer", "filename": str(path), **extra})


def _direction(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def _si(mi, wi, n, wavelengths=LANES):
    import drjit as dr
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*[mi.Float(np.full(n, float(c))) for c in wi])
    if mi.is_spectral:
        si.wavelengths = mi.UnpolarizedSpectrum(*(mi.Float(np.full(n, w)) for w in wavelengths))
    return si


def _vec(mi, d):
    d = np.atleast_2d(d)
    return mi.Vector3f(*[mi.Float(d[:, i].astype(np.float64)) for i in range(3)])


def _spec(x):
    return np.array(x, dtype=np.float64)


def _ctx(mi, component=None):
    ctx = mi.BSDFContext()
    if component is not None:
        ctx.component = component
    return ctx


def _sample_weights(mi, bsdf, wi, n, ctx, seed=3):
    import drjit as dr
    si = _si(mi, wi, n)
    rng = mi.PCG32(n, seed)
    bs, w = bsdf.sample(ctx, si, rng.next_float32(), mi.Point2f(rng.next_float32(), rng.next_float32()))
    return bs, _spec(w)


# -------------------------------------------------------------------------------- sampling
@pytest.fixture(scope="module")
def chi2_table_file(tmp_path_factory):
    """Outgoing bins uniform in cos(theta) (6) and 15 deg in phi, so that the chi^2 test's cells
    (1/48 in cos theta, 7.5 deg) never straddle a bin edge: the pdf is smooth in each cell and
    its quadrature there exact enough for a million samples."""
    edges = np.degrees(np.arccos(np.linspace(1.0, 0.0, 7)))
    return write_synthetic(tmp_path_factory.mktemp("brdf") / "chi2.nc", flat_share=FLAT_SHARE,
                           theta_o_edge_deg=edges)


@pytest.mark.parametrize("theta_deg, phi_deg", [(20.0, 0.0), (33.0, 100.0), (52.0, 160.0)])
def test_tabulated_lobe_passes_chi2(chi2_table_file, theta_deg, phi_deg):
    """sample() draws the tabulated lobe with the density pdf() reports (mitsuba.chi2), at a node,
    between nodes after a 90-degree fold, and between nodes after a mirror fold."""
    table_file = chi2_table_file
    with mitsuba_variant("llvm_ad_rgb") as mi:
        from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain
        wi = [float(x) for x in _direction(theta_deg, phi_deg)]
        sample_func, pdf_func = BSDFAdapter("dimpled_multilayer", {"type": "dimpled_multilayer", "filename": str(table_file)}, wi=wi,
                                            ctx=_ctx(mi, 1))
        chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                             sample_dim=3, seed=5, res=96)
        assert chi2.run(), chi2.messages


def test_pdf_of_a_sample_is_the_pdf_of_its_direction_and_integrates_to_the_lobe_share(table_file):
    """bs.pdf of tabulated samples equals pdf(wo), every one of 2^18 at three incidences (a
    tester found 2 in 2^18 drawn on a bin's edge that had rounded into the neighbour, with its
    neighbour's pdf); pdf integrates over the hemisphere to 1 - p_delta (the delta lobe's
    probability a_d / (a_d + a_t), from the closed forms)."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, table_file)
        ctx = _ctx(mi)
        n = 2 ** 18
        for wi in (_direction(20.0, 0.0), _direction(35.0, 22.5), _direction(70.0, 10.0)):
            bs, _ = _sample_weights(mi, bsdf, wi, n, ctx, seed=11)
            glossy = np.array(bs.sampled_component) == 1
            pdf = _spec(bsdf.pdf(ctx, _si(mi, wi, n), bs.wo))
            assert glossy.sum() > n / 2
            np.testing.assert_allclose(_spec(bs.pdf)[glossy], pdf[glossy], rtol=1e-4)
        wi = _direction(20.0, 0.0)
        # midpoint quadrature of pdf over the hemisphere in (cos^2 theta, phi)
        n = 256
        u = (np.arange(n) + 0.5) / n
        c2, ph = np.meshgrid(u, 2 * np.pi * u, indexing="ij")
        ct = np.sqrt(c2.ravel())
        st = np.sqrt(1 - c2.ravel())
        wo = np.stack([st * np.cos(ph.ravel()), st * np.sin(ph.ravel()), ct], axis=1)
        p = _spec(bsdf.pdf(ctx, _si(mi, wi, len(wo)), _vec(mi, wo)))
        integral = np.sum(p / (2 * ct)) * (1.0 / n) * (2 * np.pi / n)    # d omega = d(cos^2) dphi / (2 cos)
        ds = synthetic_dataset(flat_share=FLAT_SHARE)
        wl = ds.wavelength_nm.values
        a_d = FLAT_SHARE * Stack.paper().reflectance(wl, 20.0).mean()
        a_t = lobe_albedo(wl, 20.0).mean()
        assert integral == pytest.approx(a_t / (a_d + a_t), rel=5e-3)


# -------------------------------------------------------------------------------- values
@pytest.mark.parametrize("phi_i_deg", [30.0, 120.0, 150.0, 300.0])
def test_eval_is_the_tables_bin_average_under_c4v_folding(table_file, phi_i_deg):
    """At incidence node (40 deg, 30 deg) reached directly, by a 90-degree rotation (120), by
    a rotation and the x = y mirror (150: folded to 30), or by the x mirror (300 = -60 -> 30
    after rotation... 300 - 270 = 30): f cos(theta_o) at bin centres equals the closed-form
    bin average of the analytic lobe, whose value depends on phi_o - phi_i and 4 phi_o."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, table_file)
        te, pe = np.linspace(0, 90, 10), np.linspace(0, 360, 25)
        tc, pc = 0.5 * (te[1:] + te[:-1]), 0.5 * (pe[1:] + pe[:-1])
        T, P = np.meshgrid(tc, pc, indexing="ij")
        # the world outgoing direction whose folded azimuth is the bin centre pc
        k = np.floor(phi_i_deg / 90.0)
        rot = phi_i_deg - 90 * k
        folded_world = np.where(rot > 45, 90.0 - P, P) + 90 * k
        wo = np.stack([_direction(t, p) for t, p in zip(T.ravel(), folded_world.ravel())])
        f = _spec(bsdf.eval(_ctx(mi), _si(mi, _direction(40.0, phi_i_deg), len(wo)), _vec(mi, wo)))
        expected = analytic_brdf([40.0], [30.0], np.array(LANES), te, pe)[0, 0]      # (n_wl, n_to, n_po)
        expected = expected.reshape(len(LANES), -1) * np.cos(np.radians(T.ravel()))[None, :]
        np.testing.assert_allclose(f, expected, rtol=2e-5, atol=1e-7)


@pytest.fixture(scope="module")
def c6v_table_file(tmp_path_factory):
    """A hexagonal lattice's table: a C6v lobe (cos 6 phi_o), incidence azimuths in [0, 30]."""
    return write_synthetic(tmp_path_factory.mktemp("brdf") / "c6v.nc", flat_share=FLAT_SHARE, order=6,
                           phi_i_deg=(0.0, 10.0, 20.0, 30.0))


@pytest.mark.parametrize("phi_i_deg", [20.0, 80.0, 40.0, 340.0, 160.0])
def test_eval_is_the_tables_bin_average_under_c6v_folding(c6v_table_file, phi_i_deg):
    """A C6v file (symmetry "C6v"): at incidence node (40 deg, 20 deg) reached directly, by a
    60-degree rotation (80), by the mirror at 30 deg (40), by the x mirror (340 = -20) or by
    a rotation and a mirror (160 = 120 + 40), f cos(theta_o) at bin centres equals the closed-form
    bin average of the C6v lobe at (40, 20). The square lattice's fold would take 80 to 10 and
    40 to 40, between other nodes."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, c6v_table_file)
        te, pe = np.linspace(0, 90, 10), np.linspace(0, 360, 25)
        tc, pc = 0.5 * (te[1:] + te[:-1]), 0.5 * (pe[1:] + pe[:-1])
        T, P = np.meshgrid(tc, pc, indexing="ij")
        # the world outgoing direction whose folded azimuth is the bin centre pc: rotate by the
        # whole sectors, and mirror where the incidence lies in a sector's upper half
        k = np.floor(np.mod(phi_i_deg, 360.0) / 60.0)
        upper = np.mod(phi_i_deg, 360.0) - 60 * k > 30
        world = np.where(upper, 60.0 - P, P) + 60 * k
        wo = np.stack([_direction(t, p) for t, p in zip(T.ravel(), world.ravel())])
        f = _spec(bsdf.eval(_ctx(mi), _si(mi, _direction(40.0, phi_i_deg), len(wo)), _vec(mi, wo)))
        expected = analytic_brdf([40.0], [20.0], np.array(LANES), te, pe, order=6)[0, 0]
        expected = expected.reshape(len(LANES), -1) * np.cos(np.radians(T.ravel()))[None, :]
        np.testing.assert_allclose(f, expected, rtol=2e-5, atol=1e-7)


def test_c6v_tabulated_lobe_passes_chi2(tmp_path):
    """sample() draws a C6v table's lobe with the density pdf() reports (mitsuba.chi2), between
    nodes after a rotation and the mirror at 30 deg (phi_i 100 -> 20)."""
    edges = np.degrees(np.arccos(np.linspace(1.0, 0.0, 7)))
    path = write_synthetic(tmp_path / "c6v_chi2.nc", flat_share=FLAT_SHARE, theta_o_edge_deg=edges, order=6,
                           phi_i_deg=(0.0, 15.0, 30.0))
    with mitsuba_variant("llvm_ad_rgb") as mi:
        from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain
        wi = [float(x) for x in _direction(33.0, 100.0)]
        sample_func, pdf_func = BSDFAdapter("dimpled_multilayer", {"type": "dimpled_multilayer",
                                                                   "filename": str(path)}, wi=wi, ctx=_ctx(mi, 1))
        chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                             sample_dim=3, seed=5, res=96)
        assert chi2.run(), chi2.messages


def test_delta_lobe_is_the_flat_share_times_the_stacks_reflectance(table_file):
    """Sampling only the delta lobe (component 0) returns the mirror direction with weight
    flat_share x R_stack(theta_i, lambda), also between incidence nodes (27 deg), from the
    optics core."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, table_file)
        for theta in (20.0, 27.0, 47.5):
            wi = _direction(theta, 10.0)
            bs, w = _sample_weights(mi, bsdf, wi, 16, _ctx(mi, 0))
            np.testing.assert_allclose(_spec(bs.wo)[:, 0], [-wi[0], -wi[1], wi[2]], atol=1e-6)
            R = Stack.paper().reflectance(np.array(LANES), theta)
            np.testing.assert_allclose(w[:, 0], FLAT_SHARE * R, atol=2e-4)


@pytest.mark.parametrize("theta_deg, phi_deg", [(20.0, 0.0), (30.0, 200.0)])
def test_sampled_weights_average_to_the_tables_albedo(table_file, theta_deg, phi_deg):
    """E[weight] of sample() = delta_weight + the tabulated lobe's albedo (at 30 deg: the mixture
    of the 20 and 40-degree nodes, weights 1/2), within 5 standard errors."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, table_file)
        n = 1 << 16
        _, w = _sample_weights(mi, bsdf, _direction(theta_deg, phi_deg), n, _ctx(mi))
        mean, err = w.mean(axis=1), w.std(axis=1) / math.sqrt(n)
        lanes = np.array(LANES)
        nodes = [(20.0, 1.0)] if theta_deg == 20.0 else [(20.0, 0.5), (40.0, 0.5)]
        R = Stack.paper().reflectance(lanes, theta_deg)
        shares = sum(wt * FLAT_SHARE * Stack.paper().reflectance(lanes, t).sum() /
                     Stack.paper().reflectance(lanes, t).sum() for t, wt in nodes)
        expected = shares * R + sum(wt * lobe_albedo(lanes, t) for t, wt in nodes)
        assert np.all(np.abs(mean - expected) < 5 * err + 2e-4), (mean, expected, err)


def test_rgb_is_the_spectrum_integrated_per_channel(table_file):
    """The RGB variant's f equals the spectral variant's f (sampled on a 2-nm grid) converted
    by calidea_mi.color.spectrum_to_srgb (D65): the channels integrate the spectrum."""
    from calidea_mi.color import spectrum_to_srgb
    wi, wo = _direction(40.0, 30.0), _direction(25.0, 200.0)
    grid = np.arange(380.0, 781.0, 2.0)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, table_file, delta=False)
        f_spec = []
        for i in range(0, len(grid), 4):
            lanes = tuple(grid[min(i + j, len(grid) - 1)] for j in range(4))
            f_spec.extend(_spec(bsdf.eval(_ctx(mi), _si(mi, wi, 1, lanes), _vec(mi, wo)))[:, 0])
        f_spec = np.array(f_spec[:len(grid)])
    with mitsuba_variant("llvm_ad_rgb") as mi:
        bsdf = _bsdf(mi, table_file, delta=False)
        f_rgb = _spec(bsdf.eval(_ctx(mi), _si(mi, wi, 1), _vec(mi, wo)))[:, 0]
    scale = f_spec.max()
    np.testing.assert_allclose(f_rgb / scale, spectrum_to_srgb(grid, f_spec / scale), atol=0.01)
    assert f_rgb[2] > f_rgb[0]              # at 40 deg the lobe's bump is at 480 nm: blue


def test_back_side_is_black(table_file):
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, table_file)
        up, down = _direction(30.0, 10.0), _direction(150.0, 10.0)
        for wi, wo in ((down, up), (up, down), (down, down)):
            si = _si(mi, wi, 1)
            assert np.all(_spec(bsdf.eval(_ctx(mi), si, _vec(mi, wo))) == 0)
            assert np.all(_spec(bsdf.pdf(_ctx(mi), si, _vec(mi, wo))) == 0)
        bs, w = _sample_weights(mi, bsdf, down, 64, _ctx(mi))
        assert np.all(w == 0) and np.all(_spec(bs.pdf) == 0)


def test_bad_files_are_refused_in_one_line(tmp_path):
    """Missing file, not a table, wrong format, missing variable, negative brdf: one line each,
    naming the plugin and the 'filename' parameter."""
    (tmp_path / "junk.nc").write_text("not netcdf")
    ds = synthetic_dataset()
    ds.assign_attrs(format="other/1").to_netcdf(tmp_path / "format.nc", engine="h5netcdf")
    ds.drop_vars("delta_weight").to_netcdf(tmp_path / "missing.nc", engine="h5netcdf")
    (ds.assign(brdf=-ds.brdf)).to_netcdf(tmp_path / "negative.nc", engine="h5netcdf")
    cases = {"absent.nc": "no such file", "junk.nc": "is not a readable BRDF file",
             "format.nc": "is not a calidea_mi.brdf/1 table", "missing.nc": "lacks the variable.*delta_weight",
             "negative.nc": "brdf must be finite and >= 0"}
    with mitsuba_variant("llvm_ad_spectral") as mi:
        for name, match in cases.items():
            with pytest.raises(Exception, match=f"dimpled_multilayer: parameter 'filename'.*{match}") as e:
                _bsdf(mi, tmp_path / name)
            # Mitsuba wraps the plugin's exception with a traceback; ours is its last line, whole
            assert "dimpled_multilayer: parameter 'filename'" in str(e.value).strip().splitlines()[-1]
        with pytest.raises(Exception, match="dimpled_multilayer: unknown parameter 'alpha'"):
            mi.load_dict({"type": "dimpled_multilayer", "filename": "x.nc", "alpha": 0.1})


def test_plugin_pages_document_every_parameter_and_their_xml_loads(table_file):
    """The dimpled_multilayer and telecentric pages list each parameter the plugins accept, and
    their XML examples load (the table's file name replaced by a real one)."""
    import re
    from calidea_mi.plugins import dimpled_multilayer, telecentric
    for module in (dimpled_multilayer, telecentric):
        for key in module.PARAMETERS:
            assert f"``{key}``" in module.__doc__, (module.__name__, key)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        xml = re.search(r"(<bsdf type=\"dimpled_multilayer\">.*?</bsdf>)", dimpled_multilayer.__doc__, re.S).group(1)
        xml = xml.replace("brdf_table.nc", str(table_file)).replace("<bsdf ", '<bsdf version="3.0.0" ')
        assert "DimpledMultilayerBSDF" in str(mi.load_string(xml))
        xml = re.search(r"(<sensor type=\"telecentric\">.*?</sensor>)", telecentric.__doc__, re.S).group(1)
        sensor = mi.load_string(xml.replace("<sensor ", '<sensor version="3.0.0" '))
        assert "numerical_aperture = 0.25" in str(sensor)


@pytest.mark.parametrize("sector", [90.0, 60.0], ids=["C4v", "C6v"])
def test_fold_is_one_definition_for_numpy_and_drjit(sector):
    """fold_azimuth / apply_fold / unapply_fold give the same operation on NumPy and Dr.Jit
    arrays (the plugin's fold is the table's), land in [0, sector / 2], map a pair of incidences
    related by the group (C4v: 90-deg sectors, C6v: 60) to the same folded azimuth, and
    unapply_fold inverts apply_fold."""
    from calidea_mi.multiscale.symmetry import apply_fold, fold_azimuth, unapply_fold
    rng = np.random.default_rng(5)
    phi_i = np.concatenate([rng.uniform(-400, 400, 2000), np.arange(-360.0, 361.0, sector / 2)])
    phi_o = rng.uniform(0, 360, phi_i.size)
    f_np, s_np, t_np = fold_azimuth(phi_i, sector_deg=sector)
    assert np.all((f_np >= 0) & (f_np <= sector / 2 + 1e-9))
    # an image of the incidence (rotation by one sector, then the x mirror) folds alike
    g = -(phi_i + sector)
    np.testing.assert_allclose(fold_azimuth(g, sector_deg=sector)[0], f_np, atol=1e-9)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        import drjit as dr
        f_dr, s_dr, t_dr = fold_azimuth(mi.Float(phi_i), dr, sector)
        o_dr = apply_fold(mi.Float(phi_o), s_dr, t_dr, dr)
        back = unapply_fold(o_dr, s_dr, t_dr, dr)
        np.testing.assert_allclose(np.array(f_dr), f_np, atol=2e-4)
        np.testing.assert_array_equal(np.array(s_dr), s_np)
        np.testing.assert_allclose(np.array(t_dr), t_np, atol=2e-4)
        np.testing.assert_allclose(np.array(o_dr), apply_fold(phi_o, s_np, t_np), atol=2e-3)
        d = np.mod(np.array(back) - phi_o + 180.0, 360.0) - 180.0
        np.testing.assert_allclose(d, 0.0, atol=2e-3)


# -------------------------------------------------------------------------------- reciprocity
def _eval_pairs(mi, bsdf, wi, wo, wavelengths=LANES):
    """f(wi -> wo) [1/sr] (eval / cos theta_o) for per-row direction pairs (n, 3), per lane."""
    import drjit as dr
    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.wi = _vec(mi, wi)
    si.wavelengths = mi.UnpolarizedSpectrum(*(mi.Float(np.full(len(wi), w)) for w in wavelengths))
    return _spec(bsdf.eval(_ctx(mi), si, _vec(mi, wo))) / wo[:, 2][None, :]


def test_eval_is_reciprocal_for_a_reciprocal_table(tmp_path):
    """A reciprocal, C4v-invariant lobe (closed form, tests/macro_tables.reciprocal_point) tabulated
    with incidence nodes at the outgoing bin centres: f(a -> b) = f(b -> a) through eval, for
    direction pairs at nodes / bin centres in all four quadrants (every fold), within the
    closed-form bin-averaging error of the two entries (and float32)."""
    from macro_tables import reciprocal_brdf, reciprocal_point
    te, pe = np.linspace(0, 90, 10), np.linspace(0, 360, 25)
    tc, pc = 0.5 * (te[1:] + te[:-1]), 0.5 * (pe[1:] + pe[:-1])
    path = write_synthetic(tmp_path / "reciprocal.nc", theta_i_deg=tc, phi_i_deg=(7.5, 22.5, 37.5),
                           n_theta_o=9, n_phi_o=24, flat_share=0.0, reciprocal=True)
    ta, tb, pa, pb = (g.ravel() for g in np.meshgrid(tc, tc, [7.5, 112.5, 217.5, 322.5], pc, indexing="ij"))
    a = np.stack([_direction(t, p) for t, p in zip(ta, pa)])
    b = np.stack([_direction(t, p) for t, p in zip(tb, pb)])
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, path)
        f_ab, f_ba = _eval_pairs(mi, bsdf, a, b), _eval_pairs(mi, bsdf, b, a)
    lanes = np.array(LANES)[:, None]
    def bin_average(t_i, p_i, t_o, p_o):     # the table's entry: the lobe averaged over o's bin
        full = reciprocal_brdf([t_i], [p_i], np.array(LANES), te, pe)[0, 0]
        return full[:, np.searchsorted(te, t_o) - 1, np.searchsorted(pe, p_o % 360) - 1]
    avg_ab = np.stack([bin_average(*x) for x in zip(ta, pa, tb, pb)], axis=-1)
    avg_ba = np.stack([bin_average(*x) for x in zip(tb, pb, ta, pa)], axis=-1)
    exact = reciprocal_point(ta[None], pa[None], lanes, tb[None], pb[None])
    np.testing.assert_allclose(f_ab, avg_ab, rtol=3e-5, atol=1e-8)       # eval reads the right entry
    tol = np.abs(avg_ab - exact) + np.abs(avg_ba - exact) + 3e-5 * exact
    assert np.all(np.abs(f_ab - f_ba) <= tol + 1e-8)
    # the bins are fine enough for this to mean something: below 45 deg, a few per cent
    low = (ta <= 45) & (tb <= 45)
    assert np.median((tol / exact)[:, low]) < 0.05


def _node_entries(ds, t_i, p_i, t_o, p_o, j):
    """The plugin's view of one direction pair: the 4 incidence nodes' entries (brdf, stderr)
    in the outgoing bin of the folded frame and their bilinear weights."""
    from calidea_mi.multiscale.table import apply_fold, fold_azimuth
    ti, pi_ = ds.theta_i_deg.values, ds.phi_i_deg.values
    te, pe = ds.theta_o_edge_deg.values, ds.phi_o_edge_deg.values
    f, sign, shift = fold_azimuth(p_i)
    it = np.searchsorted(ti, t_i) - 1
    ip = min(np.searchsorted(pi_, f, side="right") - 1, len(pi_) - 2)
    wt, wp = (t_i - ti[it]) / (ti[it + 1] - ti[it]), (f - pi_[ip]) / (pi_[ip + 1] - pi_[ip])
    bt, bp = np.searchsorted(te, t_o) - 1, np.searchsorted(pe, apply_fold(p_o, sign, shift)) - 1
    cell = (slice(it, it + 2), slice(ip, ip + 2), j, bt, bp)
    w = np.outer([1 - wt, wt], [1 - wp, wp])
    return ds.brdf.values[cell], ds.brdf_stderr.values[cell], w


def test_eval_is_reciprocal_on_the_shipped_table_within_its_error_bars():
    """scenes/shield_brdf.nc through eval: f(a -> b) and f(b -> a), for polar angles at
    outgoing bin centres between incidence nodes and azimuths that every fold keeps at bin
    centres, agree within their error bars (stderr propagated through the plugin's bilinear
    incidence weights) where the table resolves them: f above 1 % of its peak and the incidence
    nodes' entries within 30 % of each other (elsewhere the linear interpolation between nodes
    10 deg apart, not the noise, sets the difference). Gaussian errors: median |z| ~ 0.67."""
    import xarray as xr
    path = Path(__file__).resolve().parent.parent / "scenes" / "shield_brdf.nc"
    ds = xr.load_dataset(path, engine="h5netcdf")
    thetas = (12.5, 27.5, 32.5, 47.5, 52.5, 67.5)
    ta, tb, pb = (g.ravel() for g in np.meshgrid(thetas, thetas, (5.0, 95.0, 185.0, 275.0, 85.0, 175.0),
                                                 indexing="ij"))
    pa = np.full_like(ta, 5.0)
    js = (2, 6, 10, 14)
    lanes = ds.wavelength_nm.values[list(js)]
    a = np.stack([_direction(t, p) for t, p in zip(ta, pa)])
    b = np.stack([_direction(t, p) for t, p in zip(tb, pb)])
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = _bsdf(mi, path, delta=False)
        f_ab, f_ba = _eval_pairs(mi, bsdf, a, b, lanes), _eval_pairs(mi, bsdf, b, a, lanes)
    z, resolved = np.zeros(f_ab.shape), np.zeros(f_ab.shape, bool)
    peak = float(ds.brdf.max())
    for k, j in enumerate(js):
        for n in range(len(ta)):
            v1, s1, w1 = _node_entries(ds, ta[n], pa[n], tb[n], pb[n], j)
            v2, s2, w2 = _node_entries(ds, tb[n], pb[n], ta[n], pa[n], j)
            np.testing.assert_allclose(f_ab[k, n], np.sum(w1 * v1), rtol=1e-4, atol=1e-6 * peak)
            sigma = np.sqrt(np.sum((w1 * s1) ** 2) + np.sum((w2 * s2) ** 2))
            z[k, n] = (f_ab[k, n] - f_ba[k, n]) / sigma
            resolved[k, n] = (min(f_ab[k, n], f_ba[k, n]) > 0.01 * peak
                              and np.ptp(v1) < 0.3 * v1.mean() and np.ptp(v2) < 0.3 * v2.mean())
    zr = np.abs(z[resolved])
    assert zr.size >= 20, zr.size
    assert np.median(zr) < 1.0 and zr.max() < 4.5, (np.median(zr), zr.max())


def test_alias_table_gives_each_bin_its_share():
    """The sampling's alias table: bin j's probability, keep_j / n plus (1 - keep_k) / n for
    every k aliased to j, is weight_j / sum, including zero weights and a dominant bin; an
    all-zero row is uniform."""
    from calidea_mi.plugins.dimpled_multilayer import alias_table
    rng = np.random.default_rng(2)
    for w in (rng.random(4050) * (rng.random(4050) > 0.3), np.r_[1e3, np.ones(99) * 1e-3], np.zeros(7)):
        t = alias_table(w)
        n = len(w)
        p = t[:, 0] / n + np.bincount(t[:, 1].astype(int), weights=1.0 - t[:, 0], minlength=n) / n
        expected = w / w.sum() if w.sum() > 0 else np.full(n, 1.0 / n)
        np.testing.assert_allclose(p, expected, rtol=1e-9, atol=1e-12)
        assert np.all((t[:, 0] >= 0) & (t[:, 0] <= 1))


def test_cell_records_hold_each_cells_corner_nodes():
    """A cell record's packets: the 4 corner nodes' sampling masses and the bin's projected solid
    angle, then per wavelength k the corners at k and k + 1, corners (t, p), (t+1, p), (t, p+1),
    (t+1, p+1) clamped at the last node: also for one theta_i node or one phi_i node."""
    from calidea_mi.plugins.dimpled_multilayer import cell_records
    rng = np.random.default_rng(4)
    for n_ti, n_pi in ((3, 2), (1, 3), (2, 1), (1, 1)):
        v, m, psa = rng.random((n_ti, n_pi, 5, 6)), rng.random((n_ti, n_pi, 5)), rng.random(5)
        r = cell_records(v, m, psa)
        assert r.shape == (max(n_ti - 1, 1), max(n_pi - 1, 1), 5, 7, 8) and r.dtype == np.float32
        for t, p, b in np.ndindex(r.shape[:3]):
            t1, p1 = min(t + 1, n_ti - 1), min(p + 1, n_pi - 1)
            corners = [(t, p), (t1, p), (t, p1), (t1, p1)]
            np.testing.assert_allclose(r[t, p, b, 0, :5], [m[c][b] for c in corners] + [psa[b]], rtol=1e-6)
            for k in range(6):
                expected = [v[c][b, min(k + j, 5)] for c in corners for j in (0, 1)]
                np.testing.assert_allclose(r[t, p, b, 1 + k], expected, rtol=1e-6)


def test_cell_records_and_node_values_are_one_lobe(table_file, monkeypatch):
    """The spectral lobe from cell records (packet gathers) and from one value per node (the
    layout of tables too large for records): the same eval, pdf and sampled weights between
    incidence nodes and after a mirror fold; eval_pdf is eval and pdf together."""
    from calidea_mi.plugins import dimpled_multilayer as dm
    rng = np.random.default_rng(6)
    n = 512
    wo = rng.normal(size=(n, 3))
    wo[:, 2] = np.abs(wo[:, 2])
    wo /= np.linalg.norm(wo, axis=1)[:, None]
    with mitsuba_variant("llvm_ad_spectral") as mi:
        records = _bsdf(mi, table_file)
        monkeypatch.setattr(dm, "CELLS_MAX", 0)
        nodes = _bsdf(mi, table_file)
        assert isinstance(records.lobes.values, dm._CellRecords) and isinstance(nodes.lobes.values, dm._NodeValues)
        ctx, si = _ctx(mi), _si(mi, _direction(33.0, 100.0), n)
        out = {}
        for name, bsdf in (("records", records), ("nodes", nodes)):
            f, pdf = bsdf.eval_pdf(ctx, si, _vec(mi, wo))
            np.testing.assert_array_equal(_spec(f), _spec(bsdf.eval(ctx, si, _vec(mi, wo))))
            np.testing.assert_array_equal(_spec(pdf), _spec(bsdf.pdf(ctx, si, _vec(mi, wo))))
            bs, w = _sample_weights(mi, bsdf, _direction(33.0, 100.0), n, ctx)
            out[name] = (_spec(f), _spec(pdf), w, _spec(bs.wo), _spec(bs.pdf))
        assert out["records"][0].max() > 0 and out["records"][1].min() > 0
        for a, b in zip(out["records"], out["nodes"]):
            np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-7)


@pytest.mark.parametrize("variant", ["llvm_ad_spectral_polarized", "scalar_spectral"])
def test_polarized_and_scalar_variants_are_refused_in_one_line(table_file, variant):
    """As the plugin page says (JIT variants only, not polarized: the table is unpolarized): loading
    it in a polarized or a scalar variant fails with one line naming the plugin and the variant."""
    with mitsuba_variant(variant) as mi:
        import calidea_mi.plugins as plugins
        plugins.register(mi.variant())
        with pytest.raises(Exception) as e:
            _bsdf(mi, table_file)
        last = str(e.value).strip().splitlines()[-1]
        assert f"dimpled_multilayer: variant '{mi.variant()}' is not supported" in last, last


def test_files_that_contradict_themselves_are_refused(tmp_path):
    """A tester's edited files all loaded: a symmetry the plugin does not fold by, an unknown
    method, an albedo that is not delta + the lobe's integral, a surface sending back more light
    than it receives, and a stack_json that is not the stack the delta lobe was measured with
    (the plugin then evaluated the mirror lobe of another stack) or not a stack at all."""
    from calidea_mi.multiscale.table import load_brdf_table
    ds = synthetic_dataset()
    other = Stack.paper(thickness_nm=120.0).to_json(indent=None)
    cells = np.array([3] + [1] * (ds.sizes["theta_o_deg"] - 1), dtype=np.int32)
    cases = {"C2v": (ds.assign_attrs(symmetry="C2v"), "symmetry must be one of C4v, C6v"),
             "magic": (ds.assign_attrs(method="magic"), "method must be one of monte_carlo"),
             "albedo": (ds.assign(albedo=2 * ds.albedo), "albedo .* is not delta_weight \\+ sum"),
             "bright": (ds.assign(brdf=100 * ds.brdf, albedo=ds.delta_weight + 100 * (ds.albedo - ds.delta_weight)),
                        "sends back more light than it receives"),
             "stack": (ds.assign_attrs(stack_json=other), "is not flat_share x the R of its stack_json"),
             "junk": (ds.assign_attrs(stack_json="{layers"), "stack_json is not a stack"),
             "nodes": (ds.assign_attrs(wavelength_nodes_per_bin=0), r"wavelength_nodes_per_bin must be .* got 0$"),
             # a C6v file folds into [0, 30], and its cells must tile a 60-deg sector (4 of its 24
             # bins): the polar row's 3-bin cells tile a C4v quadrant (6 bins), not that
             "C6v_phi": (ds.assign_attrs(symmetry="C6v"), r"phi_i_deg must lie in \[0, 30\], got \[0, 15, 30, 45\]"),
             # 0 and 1e-300 deg were written, and the plugin's 1 / step rendered NaN
             "close": (ds.assign_coords(phi_i_deg=[0.0, 1e-5, 30.0, 45.0]),
                       r"phi_i_deg has neighbours closer than 0.001 deg"),
             "C6v_cells": (ds.sel(phi_i_deg=[0.0, 15.0, 30.0]).assign_attrs(symmetry="C6v").assign_coords(
                 phi_o_cell_bins=("theta_o_deg", cells)), "tile a 60-deg sector's 4 azimuth bins")}
    assert load_brdf_table(_write(ds, tmp_path / "good.nc")).attrs["format"] == "calidea_mi.brdf/1"
    three = ds.assign_coords(phi_o_cell_bins=("theta_o_deg", cells))       # (valid for C4v)
    assert load_brdf_table(_write(three, tmp_path / "three.nc")).attrs["symmetry"] == "C4v"
    for name, (bad, match) in cases.items():
        with pytest.raises(ValueError, match=match) as e:
            load_brdf_table(_write(bad, tmp_path / f"{name}.nc"))
        assert "\n" not in str(e.value)


def _write(ds, path):
    ds.to_netcdf(path, engine="h5netcdf")
    return path


def test_a_table_that_stops_short_of_grazing_says_that_it_clamps(tmp_path):
    """Beyond a file's last incidence node a path takes that node's lobe: a tester's 0 / 15 /
    60-deg table gave the 60-deg lobe at 88 deg, with no word. The plugin now warns at load
    where the nodes stop short of grazing (or of the azimuth domain) by more than 2.5 deg or
    their finest step; a table reaching 87.5 deg in 30-deg steps loads silently."""
    import warnings
    from calidea_mi.spectrometer.forward import AccuracyWarning
    short = write_synthetic(tmp_path / "short.nc", theta_i_deg=(0.0, 15.0, 60.0))
    one_azimuth = write_synthetic(tmp_path / "azimuth.nc", theta_i_deg=(0.0, 30.0, 60.0, 87.5), phi_i_deg=(0.0,))
    full = write_synthetic(tmp_path / "full.nc", theta_i_deg=(0.0, 30.0, 60.0, 87.5))
    with mitsuba_variant("llvm_ad_spectral") as mi:
        with pytest.warns(AccuracyWarning, match=r"short.nc' has incidences theta_i 0-60 deg of 0-90: light "
                                                 r"arriving beyond them takes the nearest node's lobe \(clamped\)"):
            _bsdf(mi, short)
        with pytest.warns(AccuracyWarning, match=r"azimuth.nc' has incidences phi_i 0-0 deg of 0-45"):
            _bsdf(mi, one_azimuth)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _bsdf(mi, full)
