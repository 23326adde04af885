"""Rung 4: the Mitsuba plugins against the optics core and Mitsuba's own built-ins."""
import numpy as np
import pytest

import calidea_mi as cm
from calidea_mi.optics import Layer, Stack
from calidea_mi.scenes import multilayer_bsdf
from conftest import mitsuba_variant

PAPER = Stack.paper()
THETA = np.linspace(0.05, 1.5, 24)           # incidence angles [rad]
LANES = (420.0, 515.0, 560.0, 690.0)         # the 4 wavelengths of a spectral path [nm]


def _si(mi, theta, back=False, wavelengths=LANES):
    import drjit as dr
    n = len(theta)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    z = -np.cos(theta) if back else np.cos(theta)
    si.wi = mi.Vector3f(np.sin(theta), np.zeros(n), z)
    if mi.is_spectral:
        si.wavelengths = mi.UnpolarizedSpectrum(*(mi.Float(np.full(n, w)) for w in wavelengths))
    return si


def _arr(x):
    return np.array(x, dtype=np.float64)


def _sample_mean(mi, bsdf, ctx, si, s1, k):
    """``bsdf.sample`` at every lane of ``si`` for each ``sample2`` of a k x k grid
    ((a + 1/2) / k, (b + 1/2) / k) (k = 1: (0.5, 0.5)): the sample of the first grid point, the
    mean over the grid of weight x pdf (the lobe's value; with stochastic interpolation both
    vary with ``sample2``, their product's mean is the bilinear table's), shaped as the weight
    (spectral: (4, lanes); polarized: (4, 4, 4, lanes)), the mean pdf, and the largest spread
    (max - min over the grid) of weight x pdf."""
    import drjit as dr
    n = dr.width(si.wi)
    idx = mi.UInt32(np.repeat(np.arange(n), k * k))
    wide = dr.gather(type(si), si, idx)
    grid = (np.arange(k) + 0.5) / k
    s2 = mi.Point2f(np.tile(np.repeat(grid, k), n), np.tile(np.tile(grid, k), n))
    bs, w = bsdf.sample(ctx, wide, s1, s2)
    pdf = _arr(bs.pdf)
    value = _arr(w) * pdf
    first = dr.gather(type(bs), bs, mi.UInt32(np.arange(n) * k * k))
    per_grid = value.reshape(value.shape[:-1] + (n, k * k))
    spread = float(np.max(np.ptp(per_grid, axis=-1)))
    return first, per_grid.mean(axis=-1), pdf.reshape(n, k * k).mean(axis=-1), spread


@pytest.mark.parametrize("method", ["exact", "table"])
@pytest.mark.parametrize("mode", ["Radiance", "Importance"])
@pytest.mark.parametrize("back", [False, True])
def test_zero_layers_reproduce_dielectric(method, mode, back):
    with mitsuba_variant("llvm_ad_spectral") as mi:
        ours = mi.load_dict({"type": "multilayer", "int_ior": 1.56, "ext_ior": 1.0, "method": method})
        ref = mi.load_dict({"type": "dielectric", "int_ior": 1.56, "ext_ior": 1.0})
        ctx = mi.BSDFContext(getattr(mi.TransportMode, mode))
        si = _si(mi, THETA, back)
        for s1 in (0.02, 0.5, 0.98):
            bs1, w1 = ours.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
            bs2, w2 = ref.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
            np.testing.assert_allclose(_arr(bs1.wo), _arr(bs2.wo), atol=1e-6)
            np.testing.assert_allclose(_arr(bs1.pdf), _arr(bs2.pdf), atol=2e-5)
            np.testing.assert_allclose(_arr(w1), _arr(w2), rtol=2e-4, atol=2e-5)
            assert np.array_equal(_arr(bs1.sampled_type), _arr(bs2.sampled_type))
            np.testing.assert_allclose(_arr(bs1.eta), _arr(bs2.eta), rtol=1e-6)


@pytest.mark.parametrize("back", [False, True])
@pytest.mark.parametrize("mode", ["Radiance", "Importance"])
def test_zero_layers_reproduce_dielectric_mueller_matrices(back, mode):
    with mitsuba_variant("llvm_ad_spectral_polarized") as mi:
        ours = mi.load_dict({"type": "multilayer", "int_ior": 1.5, "ext_ior": 1.0, "method": "exact"})
        ref = mi.load_dict({"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0})
        _assert_same_mueller_samples(mi, ours, ref, mode, back, atol=3e-5)


def _assert_same_mueller_samples(mi, ours, ref, mode, back, atol):
    """``ours`` and ``ref`` sample the same directions and Mueller matrices (weights) at 16
    angles, for either lobe's choice."""
    ctx = mi.BSDFContext(getattr(mi.TransportMode, mode))
    si = _si(mi, np.linspace(0.05, 1.5, 16), back)
    for s1 in (0.01, 0.99):
        bs1, M1 = ours.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
        bs2, M2 = ref.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
        np.testing.assert_allclose(_arr(bs1.wo), _arr(bs2.wo), atol=1e-6)
        for i in range(4):
            for j in range(4):
                np.testing.assert_allclose(_arr(M1[i][j]), _arr(M2[i][j]), atol=atol,
                                           err_msg=f"{mode} back={back} s1={s1} M{i}{j}")


@pytest.mark.parametrize("interpolation, k", [("bilinear", 1), ("stochastic", 64)])
def test_zero_layer_table_reproduces_dielectric_mueller_values_from_both_sides(interpolation, k):
    """The polarized table (both sides from the front table by reciprocity: the back side's
    r_s* r_p from its own channels, T = 1 - R) gives the dielectric's Mueller values (weight x
    pdf) within the table bound (x eta^2 for radiance through the interface), and the same
    directions: per sample when bilinear; stochastic (cos nodes picked by sample2), as the mean
    over a k x k grid of sample2, within the bound plus the grid's bias (at most a cell's
    change / 2k: measured up to 5e-5 from the bilinear values here)."""
    with mitsuba_variant("llvm_ad_spectral_polarized") as mi:
        ours = mi.load_dict({"type": "multilayer", "int_ior": 1.5, "ext_ior": 1.0, "method": "table",
                             "table_interpolation": interpolation})
        assert ours.response.back_by_reciprocity and ours.response.tables[0].mode == "reciprocal"
        ref = mi.load_dict({"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0})
        for mode in ("Radiance", "Importance"):
            ctx = mi.BSDFContext(getattr(mi.TransportMode, mode))
            for back in (False, True):
                si = _si(mi, np.linspace(0.05, 1.5, 16), back)
                for s1 in (0.01, 0.99):
                    bs1, value, _, spread = _sample_mean(mi, ours, ctx, si, s1, k)
                    # stochastic: the weights do vary with sample2 (from the cos nodes here)
                    assert spread > 1e-4 if interpolation == "stochastic" else spread == 0.0
                    bs2, M2 = ref.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
                    np.testing.assert_allclose(_arr(bs1.wo), _arr(bs2.wo), atol=1e-6)
                    np.testing.assert_allclose(value, _arr(M2) * _arr(bs2.pdf), atol=1e-4 * 1.5 ** 2 + 1e-4,
                                               err_msg=f"{mode} back={back} s1={s1}")


@pytest.mark.parametrize("method, interpolation, k", [("exact", None, 1), ("table", "bilinear", 1),
                                                    ("table", "stochastic", 128)])
def test_paper_stack_weights_equal_the_optics_core(method, interpolation, k):
    """Reflection: weight x pdf = R(lambda) for each lane; transmission: T (x eta^2 in radiance
    transport); from the back side the stack is reversed. Per sample (exact, bilinear table);
    the stochastic table (wavelength rows picked by sample2) as the mean over a k x k grid of
    sample2, within the same 2e-4 (the grid's bias, at most a row's change / 2k: measured up to
    3e-5 from the bilinear values here)."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        extra = {} if interpolation is None else {"table_interpolation": interpolation}
        bsdf = mi.load_dict({**multilayer_bsdf(PAPER, method=method), **extra})
        for back in (False, True):
            si = _si(mi, THETA, back)
            stack = PAPER.reversed() if back else PAPER
            angles = np.degrees(THETA)
            R = np.array([stack.reflectance(w, angles) for w in LANES])
            T = np.array([stack.transmittance(w, angles) for w in LANES])
            eta = 1.56 if not back else 1 / 1.56
            for s1, lobe in ((1e-6, "R"), (1 - 1e-6, "T")):
                bs, value, pdf, spread = _sample_mean(mi, bsdf, mi.BSDFContext(), si, s1, k)
                # stochastic: the weights do vary with sample2 (from the wavelength rows here)
                assert spread > 1e-4 if interpolation == "stochastic" else spread == 0.0
                p_r = R.mean(axis=0)
                if lobe == "R":
                    np.testing.assert_allclose(pdf, p_r, atol=2e-4)
                    np.testing.assert_allclose(value, R, atol=2e-4)
                    # mirror direction in the local frame: (-x, -y, z)
                    np.testing.assert_allclose(_arr(bs.wo), _arr(si.wi) * np.array([[-1], [-1], [1]]), atol=1e-6)
                else:
                    ok = p_r < 1 - 1e-6   # total internal reflection leaves no transmitted lobe
                    np.testing.assert_allclose(value[:, ok], T[:, ok] / eta ** 2, atol=2e-4)
                    assert np.all(_arr(bs.wo)[2][ok] * _arr(si.wi)[2][ok] < 0)


def test_absorbing_substrate_drops_transmission():
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict({"type": "multilayer", "layer_0_index": 1.56, "layer_0_thickness_nm": 90.0,
                             "int_ior": 1.56, "int_k": 0.5, "table_interpolation": "bilinear"})
        assert not mi.has_flag(bsdf.flags(), mi.BSDFFlags.DeltaTransmission)
        si = _si(mi, THETA)
        bs, w = bsdf.sample(mi.BSDFContext(), si, 0.999, mi.Point2f(0.5, 0.5))
        st = Stack([Layer(1.56, 90.0)], 1.0, (1.56, 0.5))
        R = np.array([st.reflectance(l, np.degrees(THETA)) for l in LANES])
        np.testing.assert_allclose(_arr(w), R, atol=2e-4)       # always the reflection, weight R
        np.testing.assert_allclose(_arr(bs.pdf), 1.0)
        si_back = _si(mi, THETA, back=True)
        _, w_back = bsdf.sample(mi.BSDFContext(), si_back, 0.5, mi.Point2f(0.5, 0.5))
        assert np.all(_arr(w_back) == 0)                         # nothing comes out of an absorber


def test_rgb_integrates_the_spectrum_per_channel():
    """RGB weights equal colour-science's sRGB of the reflected spectrum under D65 (normalised
    so that a perfect mirror is white), not R at one wavelength per channel."""
    import colour
    with mitsuba_variant("llvm_ad_rgb") as mi:
        theta = np.array([0.1, 0.6, 1.0])
        for method, tol in (("table", 2e-3), ("exact", 2e-2)):
            bsdf = mi.load_dict(multilayer_bsdf(PAPER, transmission=False, method=method))
            bs, w = bsdf.sample(mi.BSDFContext(), _si(mi, theta), 0.5, mi.Point2f(0.5, 0.5))
            got = _arr(w)
            d65 = colour.SDS_ILLUMINANTS["D65"]
            wl = np.arange(360, 831, 1.0)
            for j, th in enumerate(theta):
                sd = colour.SpectralDistribution(dict(zip(wl, PAPER.reflectance(wl, np.degrees(th)))))
                xyz = colour.sd_to_XYZ(sd, illuminant=d65) / 100
                white = colour.sd_to_XYZ(colour.SpectralDistribution(dict(zip(wl, np.ones_like(wl)))),
                                         illuminant=d65) / 100
                rgb = colour.XYZ_to_RGB(xyz, "sRGB") / colour.XYZ_to_RGB(white, "sRGB")
                np.testing.assert_allclose(got[:, j], rgb, atol=tol)
            # the paper's stack near normal incidence is yellow-green: green > blue
            assert got[1, 0] > got[2, 0]


def test_table_interpolation_error_is_bounded():
    from calidea_mi.optics.table import ResponseTable
    for mode in ("unpolarized", "polarized"):
        err = ResponseTable(PAPER, mode=mode).max_error()
        assert max(err.values()) <= 1e-4, err
        assert min(err.values()) > 0


def test_critical_axis_removes_the_kink():
    """Seen from the substrate, the response has a square-root kink at the critical angle:
    a table uniform in cos theta misses the bound (error ~ sqrt(spacing)), one on the
    CriticalAxis (a node on the critical angle, smooth coordinates on both sides) meets it
    where light gets out, at the same 512 nodes."""
    from calidea_mi.optics.table import CriticalAxis, ResponseTable
    back = PAPER.reversed()
    cos_c = np.sqrt(1 - (1 / 1.56) ** 2)
    axis = CriticalAxis(1 / 1.56, 512)
    u = np.linspace(0, 1, 512)
    assert np.isclose(axis.cos_theta(u[axis.node]), cos_c, atol=1e-12)
    np.testing.assert_allclose(axis.coordinate(axis.cos_theta(u)), u, atol=1e-9)   # inverse
    kw = dict(wavelength_range_nm=(400.0, 430.0), mode="polarized")
    uniform = ResponseTable(back, **kw).max_error(4000, cos_range=(cos_c, cos_c + 0.02))
    table = ResponseTable(back, axis="critical", **kw)
    critical = table.max_error(4000, cos_range=(cos_c, 1.0))
    assert max(uniform.values()) > 1e-3, uniform
    assert max(critical.values()) <= 1e-4, critical
    # both sides in one table (as the plugin looks them up): each keeps its own cos axis
    front = ResponseTable(PAPER, **kw)
    joined = ResponseTable.joined([front, table])
    wl, c = np.linspace(400.0, 430.0, 50), np.linspace(0.0, 1.0, 50)
    np.testing.assert_array_equal(joined.lookup(wl, c, 0), front.lookup(wl, c))
    np.testing.assert_array_equal(joined.lookup(wl, c, 1), table.lookup(wl, c))
    with pytest.raises(ValueError, match="axis='critical'"):
        ResponseTable(PAPER, axis="critical", **kw)           # from air: no critical angle


def _plugin_channels(mi, bsdf, wavelengths, cos, front):
    """The plugin's channels (R, T or the 8 polarized ones) at (wavelength lane, cos), NumPy."""
    resp = bsdf.response
    n = len(cos)
    wl = mi.UnpolarizedSpectrum(*(mi.Float(np.full(n, w)) for w in wavelengths))
    vals = resp.evaluate(wl, mi.Float(cos), mi.Bool(np.full(n, front)))
    return np.stack([_arr(v) for v in vals], axis=-1)            # (lanes, n, channels)


def test_both_sides_meet_the_table_bound_across_the_critical_angle():
    """The plugin's channels (spectral: R, T; polarized: all 8) against the float64 exact
    recursion, from both sides, at angles packed around the critical angle (+-0.02 in cos,
    down to 1e-6 from it) and across [0, 1]: within the 1e-4 bound everywhere. The substrate
    side comes from the front table by reciprocity (polarized: the table's "reciprocal"
    channels) where light gets out; polarized, the exact recursion beyond the critical angle
    (guided modes there turn the phases too fast for a table)."""
    from calidea_mi.optics.table import exact_channels
    cos_c = np.sqrt(1 - (1 / 1.56) ** 2)
    near = cos_c + np.concatenate([np.linspace(-0.02, 0.02, 801), [-1e-6, -1e-5, 1e-6, 1e-5]])
    cos = np.float32(np.concatenate([near, np.linspace(0.0, 1.0, 201)])).astype(np.float64)
    lanes = (361.0, 433.3, 517.9, 829.0)
    for variant, mode in (("llvm_ad_spectral", "unpolarized"), ("llvm_ad_spectral_polarized", "polarized")):
        with mitsuba_variant(variant) as mi:
            bsdf = mi.load_dict(multilayer_bsdf(PAPER, method="table"))
            resp = bsdf.response
            assert resp.back_by_reciprocity and resp.tables[0] is not None
            assert resp.tables[0].mode == ("reciprocal" if mode == "polarized" else mode)
            for front, side in ((True, PAPER), (False, PAPER.reversed())):
                got = _plugin_channels(mi, bsdf, lanes, cos, front)
                ref = exact_channels(side, np.array(lanes)[:, None], cos[None, :], mode)
                err = np.abs(got - ref)
                assert err.max() <= 1e-4, (variant, front, err.max(axis=(0, 1)))
                if not front:
                    beyond = cos < cos_c - 1e-6              # total reflection: R = 1, T = 0
                    R = got[..., 0] if mode == "unpolarized" else 0.5 * (got[..., 0] + got[..., 1])
                    np.testing.assert_allclose(R[:, beyond], 1.0, atol=1e-5)


def test_all_variant_families_render_the_plugin():
    """scalar/LLVM x spectral/polarized and RGB/mono load the plugin and render a lit plane."""
    scene_dict = lambda mi: {
        "type": "scene", "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, -3, 3], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8}, "sampler": {"type": "independent", "sample_count": 4}},
        "plane": {"type": "rectangle", "bsdf": multilayer_bsdf(PAPER)},
        "light": {"type": "constant", "radiance": {"type": "uniform", "value": 1.0}},
    }
    means = {}
    for variant in ("scalar_spectral", "scalar_spectral_polarized", "scalar_rgb", "llvm_ad_spectral",
                    "llvm_ad_spectral_polarized", "llvm_ad_rgb", "llvm_ad_mono"):
        with mitsuba_variant(variant) as mi:
            img = np.array(mi.render(mi.load_dict(scene_dict(mi)), spp=4))
            assert np.all(np.isfinite(img)), variant
            means[variant] = img.mean()
    # a constant unit environment seen through the mirror + the substrate: everything <= 1
    assert all(0 < m <= 1.0 + 1e-3 for m in means.values()), means
    # the rough plugin too, in the scalar variants (it crashed there: ~True is -2 in Python), with
    # the LLVM variant's values; a polarized variant without spectra is refused at load (it loaded,
    # then crashed inside the Mueller maths at the first sample)
    rough = {"type": "rough_multilayer", "alpha": 0.3, "layer_0_index": 2.0, "layer_0_thickness_nm": 100.0}
    values = {}
    for variant in ("scalar_rgb", "llvm_ad_rgb"):
        with mitsuba_variant(variant) as mi:
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(0.6, 0.0, 0.8)
            si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
            bsdf = mi.load_dict(rough)
            values[variant] = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(-0.5, 0.1, 0.86)),
                                       dtype=np.float64).ravel()
    assert values["scalar_rgb"].max() > 0.01
    np.testing.assert_allclose(values["scalar_rgb"], values["llvm_ad_rgb"], rtol=1e-4)
    with mitsuba_variant("llvm_ad_mono_polarized") as mi:
        for plugin in ({"type": "multilayer"}, {"type": "rough_multilayer", "alpha": 0.2}):
            with pytest.raises(Exception, match=r"variant 'llvm_ad_mono_polarized' is not supported: a polarized"):
                mi.load_dict(plugin)


def test_traverse_exposes_layers_and_differentiates():
    import drjit as dr
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict(multilayer_bsdf(PAPER, method="exact", transmission=False))
        params = mi.traverse(bsdf)
        assert "layer_3_thickness_nm" in params and "layer_5_index" in params and "layer_0_k" in params
        si = _si(mi, np.array([0.3]))
        key = "layer_3_thickness_nm"
        dr.enable_grad(params[key])
        params.update()
        _, w = bsdf.sample(mi.BSDFContext(), si, 0.5, mi.Point2f(0.5, 0.5))
        dr.forward(params[key])
        grad = np.array(dr.grad(w)).ravel()
        h = 0.01
        st = lambda d: Stack([Layer(l.material, d if i == 3 else l.thickness_nm) for i, l in enumerate(PAPER.layers)],
                             1.0, 1.56)
        fd = np.array([(st(90 + h).reflectance(l, np.degrees(0.3)) - st(90 - h).reflectance(l, np.degrees(0.3))) / (2 * h)
                       for l in LANES])
        np.testing.assert_allclose(grad, fd, rtol=2e-2, atol=2e-5)
        assert np.max(np.abs(fd)) > 1e-4
        # an update through traverse changes the response
        params[key] = mi.Float(150.0)
        params.update()
        _, w2 = bsdf.sample(mi.BSDFContext(), si, 0.5, mi.Point2f(0.5, 0.5))
        R_new = np.array([st(150.0).reflectance(l, np.degrees(0.3)) for l in LANES])
        np.testing.assert_allclose(np.array(w2).ravel(), R_new, atol=2e-5)


@pytest.mark.parametrize("params,match", [
    ({"colour": 1.0}, "multilayer: unknown parameter 'colour'"),
    ({"layer_0_index": 1.5}, "layer 0 needs 'layer_0_thickness_nm'"),
    ({"layer_0_index": 1.5, "layer_0_thickness_nm": -5.0},
     "parameter 'layer_0_thickness_nm': thickness_nm must be finite and >= 0, got -5.0"),
    ({"layer_0_index": "x", "layer_0_thickness_nm": 5.0}, "parameter 'layer_0_index': unknown material 'x'"),
    ({"layer_1_index": 1.5, "layer_1_thickness_nm": 5.0}, "numbered 0..0 without gaps"),
    ({"layer_0_index": 1.5, "layer_0_material": "chitin", "layer_0_thickness_nm": 5.0}, "exactly one"),
    ({"layer_0_material": "unobtainium", "layer_0_thickness_nm": 5.0}, "unknown material 'unobtainium'"),
    ({"int_ior": "fused_silica"}, "'int_ior' must be non-dispersive"),
    ({"int_ior": "unobtainium"}, "parameter 'int_ior': unknown material 'unobtainium'"),
    ({"stack_json": "{"}, "parameter 'stack_json': stack JSON is malformed"),
    ({"stack_json": "{}", "layer_0_index": 1.5}, "give one of 'stack'.*'stack_json' or inline"),
    ({"layer_0_index": 1.5, "layer_0_thickness_nm": 5.0, "layer_0_k": 0.1, "layer_0_material": "chitin"},
     "exactly one|goes with"),
    ({"int_k": 0.3, "transmission": True}, "'transmission' cannot be true with an absorbing substrate"),
    ({"method": "magic"}, "'method' must be 'table' or 'exact'"),
    ({"table_interpolation": "nearest"}, "'table_interpolation' must be 'stochastic' or 'bilinear', got 'nearest'"),
    ({"repeat": -1}, "'repeat' must be an integer >= 0, got -1"),
    ({"layer_0_index": 1.5, "layer_0_thickness_nm": 5.0, "repeat": 0},          # (a bare interface, unsaid)
     r"'repeat'=0 drops the 1 layer\(s\) given: give repeat >= 1"),
    ({"stack": "/nonexistent.json"}, "does not exist"),
    # a tester's finds: named 'layer_0_index'; "does not exist"; "'utf-8' codec can't decode"
    ({"layer_0_index": 1.5, "layer_0_thickness_nm": 5.0, "layer_0_k": -0.1},
     r"parameter 'layer_0_k' must be a finite number >= 0, got -0.1"),
    ({"stack": "/etc"}, r"stack file '/etc' is a folder"),
    ({"stack": "{scenes}/shield_brdf.nc"}, r"shield_brdf.nc' is not text \(a stack is a JSON file\)"),
])
def test_bad_parameters_are_refused_by_name(params, match):
    from calidea_mi.scenes import SCENES_DIR
    params = {k: v.replace("{scenes}", str(SCENES_DIR)) if isinstance(v, str) else v for k, v in params.items()}
    with mitsuba_variant("llvm_ad_spectral") as mi:
        with pytest.raises(Exception, match=match):
            mi.load_dict({"type": "multilayer", **params})


def test_bad_xml_is_refused_with_the_plugin_name():
    with mitsuba_variant("scalar_spectral") as mi:
        xml = """<bsdf version="3.0.0" type="multilayer">
                   <float name="layer_0_index" value="1.5"/>
                   <float name="layer_0_thickness_nm" value="-1"/>
                 </bsdf>"""
        with pytest.raises(Exception, match="multilayer: layer 0: parameter 'layer_0_thickness_nm'"):
            mi.load_string(xml)
        xml_ok = """<bsdf version="3.0.0" type="multilayer">
                      <float name="layer_0_index" value="1.56"/><float name="layer_0_thickness_nm" value="90"/>
                      <float name="layer_1_index" value="1.40"/><float name="layer_1_thickness_nm" value="90"/>
                      <integer name="repeat" value="6"/><float name="int_ior" value="1.56"/>
                    </bsdf>"""
        bsdf = mi.load_string(xml_ok)
        assert "12 layers" in str(bsdf)


def test_stack_file_parameter(tmp_path):
    path = tmp_path / "s.json"
    PAPER.save(path)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        a = mi.load_dict({"type": "multilayer", "stack": str(path), "transmission": False})
        b = mi.load_dict(multilayer_bsdf(PAPER, transmission=False))
        si = _si(mi, THETA)
        _, wa = a.sample(mi.BSDFContext(), si, 0.5, mi.Point2f(0.5, 0.5))
        _, wb = b.sample(mi.BSDFContext(), si, 0.5, mi.Point2f(0.5, 0.5))
        np.testing.assert_allclose(_arr(wa), _arr(wb), atol=1e-7)


# ---------------------------------------------------------------------------- rough multilayer
def _rough(mi, **kw):
    d = {"type": "rough_multilayer", "alpha": 0.2, "int_ior": 1.5}
    d.update(kw)
    return d


# At several directions (near normal, some oblique) Mitsuba's own roughdielectric (GGX, visible
# normals) fails this adapter's test with statistics identical to ours (our zero-layer lobe equals
# it, see below): its sharp transmission peak is under-resolved. These two pass for both.
@pytest.mark.parametrize("wi", [[0.6, 0.0, 0.8], [0.8, 0.3, -0.52]])
@pytest.mark.parametrize("layers", [{}, {"layer_0_index": 2.0, "layer_0_thickness_nm": 110.0,
                                         "layer_1_index": 1.3, "layer_1_thickness_nm": 200.0}])
def test_rough_lobe_passes_chi2(wi, layers):
    """sample() draws directions with the density that pdf() reports (mitsuba.chi2)."""
    with mitsuba_variant("llvm_ad_rgb") as mi:
        from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain
        wi = [float(x) for x in np.array(wi) / np.linalg.norm(wi)]
        sample_func, pdf_func = BSDFAdapter("rough_multilayer", _rough(mi, **layers), wi=wi)
        chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                             sample_dim=3, seed=2)
        assert chi2.run(), chi2.messages


def test_rough_zero_layers_equal_roughdielectric():
    import drjit as dr
    with mitsuba_variant("llvm_ad_spectral") as mi:
        ours = mi.load_dict(_rough(mi, alpha=0.3, int_ior=1.56, method="exact"))
        ref = mi.load_dict({"type": "roughdielectric", "alpha": 0.3, "int_ior": 1.56, "ext_ior": 1.0,
                            "distribution": "ggx"})
        rng = np.random.default_rng(4)
        n = 2000
        th = rng.uniform(0, 1.5, n) * np.where(rng.random(n) < 0.5, 1, -1)
        si = _si(mi, np.abs(th))
        si.wi = mi.Vector3f(np.sin(np.abs(th)), np.zeros(n), np.cos(np.abs(th)) * np.sign(th))
        wo = mi.warp.square_to_uniform_sphere(mi.Point2f(rng.random(n), rng.random(n)))
        for mode in (mi.TransportMode.Radiance, mi.TransportMode.Importance):
            ctx = mi.BSDFContext(mode)
            e1, p1 = ours.eval_pdf(ctx, si, wo)
            e2, p2 = ref.eval_pdf(ctx, si, wo)
            np.testing.assert_allclose(_arr(e1), _arr(e2), rtol=1e-3, atol=1e-5)
            np.testing.assert_allclose(_arr(p1), _arr(p2), rtol=1e-3, atol=1e-5)
            s1 = mi.Float(rng.random(n))
            s2 = mi.Point2f(rng.random(n), rng.random(n))
            b1, w1 = ours.sample(ctx, si, s1, s2)
            b2, w2 = ref.sample(ctx, si, s1, s2)
            np.testing.assert_allclose(_arr(b1.wo), _arr(b2.wo), atol=1e-5)
            np.testing.assert_allclose(_arr(w1), _arr(w2), rtol=1e-3, atol=1e-5)


def test_rough_eval_is_reciprocal():
    """For reflection, f(wi, wo) = f(wo, wi) (a multilayer facet reflects the same both ways)."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict(_rough(mi, alpha=0.25, layer_0_index=1.56, layer_0_thickness_nm=90.0,
                                   layer_1_index=1.4, layer_1_thickness_nm=90.0, repeat=6, int_ior=1.56))
        rng = np.random.default_rng(5)
        n = 1000
        a = mi.warp.square_to_uniform_hemisphere(mi.Point2f(rng.random(n), rng.random(n)))
        b = mi.warp.square_to_uniform_hemisphere(mi.Point2f(rng.random(n), rng.random(n)))
        ctx = mi.BSDFContext()
        si = _si(mi, np.zeros(n))
        si.wi = a
        f_ab = _arr(bsdf.eval(ctx, si, b)) / _arr(mi.Frame3f.cos_theta(b))
        si.wi = b
        f_ba = _arr(bsdf.eval(ctx, si, a)) / _arr(mi.Frame3f.cos_theta(a))
        np.testing.assert_allclose(f_ab, f_ba, rtol=2e-3, atol=1e-6)
        assert np.max(f_ab) > 0.1


@pytest.mark.parametrize("transmission,int_k", [(True, None), (False, None), (False, 0.4)])
def test_rough_white_furnace(transmission, int_k):
    """Mean sampled weight = reflected + transmitted energy: <= 1 always; = 1 for a lossless
    stack with transmission at low roughness (microfacet masking loses a little, as for
    roughdielectric, whose albedo we reproduce)."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        kw = dict(alpha=0.05, layer_0_index=1.56, layer_0_thickness_nm=90.0, layer_1_index=1.4,
                  layer_1_thickness_nm=90.0, repeat=6, int_ior=1.56, transmission=transmission)
        if int_k is not None:
            kw["int_k"] = int_k
        bsdf = mi.load_dict(_rough(mi, **kw))
        rng = np.random.default_rng(6)
        n = 400000
        for theta in (0.2, 0.8, 1.3):
            si = _si(mi, np.full(n, theta))
            # importance transport: weights carry energy (no eta^2 radiance scaling)
            _, w = bsdf.sample(mi.BSDFContext(mi.TransportMode.Importance), si, mi.Float(rng.random(n)),
                               mi.Point2f(rng.random(n), rng.random(n)))
            albedo = _arr(w).mean(axis=1)
            assert np.all(albedo <= 1.0 + 5e-3), albedo
            if transmission:
                np.testing.assert_allclose(albedo, 1.0, atol=1.5e-2)
            else:
                # reflection only: close to the flat stack's R at that angle (smooth limit)
                R = np.array([PAPER.reflectance(l, np.degrees(theta)) if int_k is None else
                              Stack.paper(substrate=(1.56, int_k)).reflectance(l, np.degrees(theta)) for l in LANES])
                np.testing.assert_allclose(albedo, R, atol=0.05)


def test_flat_spectrum_through_mitsuba_matches_the_optics_core():
    """The acceptance check of the plugin issue: within 0.5 % at 15 and 45 degrees
    (2^16 paths, 5 nm bins, randomized QMC; measured max 0.25 %)."""
    bins = cm.SpectralBins.uniform(380, 780, 5)
    for theta in (15.0, 45.0):
        wl, R = cm.flat_spectrum(PAPER, theta, spp=2 ** 16)
        ref = bins.average(lambda w: PAPER.reflectance(w, theta))
        np.testing.assert_allclose(wl, bins.centers_nm)
        rel = np.abs(R - ref) / ref
        assert rel.max() < 5e-3, rel.max()


# ---------------------------------------------------------------------------- the stack schema
def test_multilayer_bsdf_leaves_no_descriptor_and_no_file(tmp_path, monkeypatch):
    """A dispersive stack goes inline as stack_json: 100 dicts loaded leave nothing behind."""
    import os
    import tempfile
    from calidea_mi.optics import Cauchy
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)        # re-read TMPDIR
    stack = Stack([Layer(Cauchy(1.5, 0.004), 100.0), Layer("chitin", 90.0)] * 3, 1.0, 1.56)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        first = mi.load_dict(multilayer_bsdf(stack, transmission=False, method="exact"))
        fds = len(os.listdir("/proc/self/fd"))
        for _ in range(100):
            d = multilayer_bsdf(stack, transmission=False, method="exact")
            assert "stack_json" in d and "stack" not in d
            bsdf = mi.load_dict(d)
        assert len(os.listdir("/proc/self/fd")) <= fds
        assert os.listdir(tmp_path) == []
        assert bsdf.response.stack == first.response.stack == stack
        si = _si(mi, THETA)
        _, w = bsdf.sample(mi.BSDFContext(), si, 0.5, mi.Point2f(0.5, 0.5))
        R = np.array([stack.reflectance(l, np.degrees(THETA)) for l in LANES])
        np.testing.assert_allclose(_arr(w), R, atol=2e-5)


@pytest.mark.parametrize("names", [{"int_ior": "bk7"}, {"int_ior": "diamond", "ext_ior": "water"},
                                   {"int_ior": "fused quartz", "ext_ior": "Air"}])
def test_named_iors_equal_dielectric(names):
    """Mitsuba's named IORs (as dielectric takes them): zero layers reproduce dielectric."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        ext = {"ext_ior": names.get("ext_ior", "air")}
        ours = mi.load_dict({"type": "multilayer", "method": "exact", **names, **ext})
        ref = mi.load_dict({"type": "dielectric", **names, **ext})
        si = _si(mi, THETA)
        for s1 in (0.02, 0.98):
            bs1, w1 = ours.sample(mi.BSDFContext(), si, s1, mi.Point2f(0.5, 0.5))
            bs2, w2 = ref.sample(mi.BSDFContext(), si, s1, mi.Point2f(0.5, 0.5))
            np.testing.assert_allclose(_arr(bs1.wo), _arr(bs2.wo), atol=1e-6)
            np.testing.assert_allclose(_arr(w1), _arr(w2), rtol=2e-4, atol=2e-5)
            np.testing.assert_allclose(_arr(bs1.eta), _arr(bs2.eta), rtol=1e-6)
        assert abs(_arr(bs1.eta)[0] - 1.0) > 0.3 or names.get("ext_ior") == "water"


# ---------------------------------------------------------------------------- many layers
LAYER_COUNTS = (0, 1, 2, 15, 16, 17, 100, 1000)


def _lobe_values(mi, bsdf, si, s1):
    """weight x pdf of the lobe chosen by s1 (importance transport: no eta^2): R (s1 -> 0) or
    T (s1 -> 1) per channel, 0 where s1 -> 1 still gets the reflection (total internal
    reflection); the Mueller matrix's (0, 0) entry in polarized variants."""
    import drjit as dr
    u = s1 if mi.variant().startswith("scalar") else dr.opaque(mi.Float, s1, dr.width(si.wi))  # one kernel
    bs, w = bsdf.sample(mi.BSDFContext(mi.TransportMode.Importance), si, u, mi.Point2f(0.5, 0.5))
    w = w[0][0] if mi.is_polarized else w
    lobe = mi.BSDFFlags.DeltaReflection if s1 < 0.5 else mi.BSDFFlags.DeltaTransmission
    chosen = np.atleast_1d(_arr(bs.sampled_type)) == int(lobe)
    return np.atleast_2d(_arr(w)) * _arr(bs.pdf) * chosen


@pytest.mark.parametrize("variant", ["scalar_rgb", "scalar_spectral", "llvm_ad_rgb", "llvm_ad_mono",
                                     "llvm_ad_spectral", "llvm_ad_spectral_polarized"])
def test_layer_counts_in_every_variant_family(variant):
    """0 to 1000 layers: the transmitted lobe from both sides is finite, R + T <= 1 and, in
    spectral variants, R equals the optics core (the 16-layer table fallback used to crash)."""
    with mitsuba_variant(variant) as mi:
        scalar = variant.startswith("scalar")
        theta = np.linspace(0.02, 1.5, 6 if scalar else 240)
        for n in LAYER_COUNTS:
            if scalar and n > 100:
                continue   # one path at a time in Python: 1000 layers cost ~0.1 s per sample here
            stack = Stack.paper(n_layers=n)
            # RGB / mono tables integrate 471 wavelengths x 512 angles in NumPy (10 s for 100
            # layers, ~70 s per side for 1000, with a progress bar): those cases check the exact path.
            # A coarse table grid (16x fewer nodes than the default): each side still takes the
            # table where its measured error meets the bound (few layers) and falls back to the
            # exact recursion where it does not (predicted hopeless: not even built); the default
            # grid's built-then-refused fallback is the render below.
            # bilinear: each sample is the table's value, held to the optics core per sample
            opts = ({"method": "exact", "rgb_wavelengths": 4} if n >= 100 and not mi.is_spectral else
                    {"table_step_nm": 1.0, "table_cos_samples": 128, "table_interpolation": "bilinear"})
            bsdf = mi.load_dict(multilayer_bsdf(stack, **opts))
            for back in (False, True):
                if scalar:
                    R = np.hstack([_lobe_values(mi, bsdf, _scalar_si(mi, t, back), 1e-6).reshape(-1, 1)
                                   for t in theta])
                    T = np.hstack([_lobe_values(mi, bsdf, _scalar_si(mi, t, back), 1 - 1e-6).reshape(-1, 1)
                                   for t in theta])
                else:
                    si = _si(mi, theta, back)
                    R, T = _lobe_values(mi, bsdf, si, 1e-6), _lobe_values(mi, bsdf, si, 1 - 1e-6)
                assert np.all(np.isfinite(R)) and np.all(np.isfinite(T)), (n, back)
                # linear sRGB of a saturated spectrum may leave the gamut (< 0): its luminance may not
                Y = (lambda v: np.array([0.2126, 0.7152, 0.0722]) @ v) if mi.is_rgb else (lambda v: v)
                assert np.all(Y(R) >= -1e-6) and np.all(Y(T) >= -1e-6), (n, back)
                assert np.all(R + T <= 1 + 2e-3), (n, back, np.max(R + T))
                if mi.is_spectral and not mi.is_polarized and not scalar:
                    side = stack.reversed() if back else stack
                    ref = np.array([side.reflectance(l, np.degrees(theta)) for l in LANES])
                    # 1000 layers accumulate ~4000 rad of phase: in float32 its rounding moved the
                    # sharp fringes by up to 2.2e-3 here; such a stack now runs its phases in float64.
                    # What is left is the float32 direction itself: cos theta rounded by 6e-8 at the
                    # back side's band edge (theta 0.02 rad, 515 nm: R 0.946 -> 1 within 6 mrad)
                    # moves R by 6.9e-4 (measured; 1.2e-4 from the front)
                    np.testing.assert_allclose(R, ref, atol=1e-3 if n == 1000 else 3e-4, err_msg=f"{n} layers")
        # a tiny render with a stack like the one that crashed (17 layers; after the loads above,
        # in the same process): the default grid, whose 20-layer front table is built (predicted
        # 9.6e-4, under the hopeless mark), measured (2.6e-4) and refused (exact)
        scene = mi.load_dict(_lit_plane(mi, multilayer_bsdf(Stack.paper(20))))
        if mi.is_spectral and not scalar:
            resp = scene.shapes()[0].bsdf().response
            assert resp.tables[0] is None and resp.table_errors[0] > 1e-4
        img = np.array(mi.render(scene, spp=2))
        assert np.all(np.isfinite(img)) and 0 < img.mean() <= 1.0 + 1e-3, img.mean()


def _scalar_si(mi, theta, back):
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(np.sin(theta), 0.0, -np.cos(theta) if back else np.cos(theta))
    if mi.is_spectral:
        si.wavelengths = mi.UnpolarizedSpectrum(*LANES)
    return si


def _lit_plane(mi, bsdf):
    return {"type": "scene", "integrator": {"type": "path", "max_depth": 3},
            "sensor": {"type": "perspective", "fov": 30,
                       "to_world": mi.ScalarTransform4f().look_at([0, -3, 3], [0, 0, 0], [0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 8, "height": 8},
                       "sampler": {"type": "independent", "sample_count": 2}},
            "plane": {"type": "rectangle", "bsdf": bsdf},
            "light": {"type": "constant", "radiance": {"type": "uniform", "value": 1.0}}}


def test_huge_stacks_are_refused_before_allocation():
    import time
    with mitsuba_variant("llvm_ad_spectral") as mi:
        t0 = time.perf_counter()
        with pytest.raises(Exception, match=r"multilayer: parameter 'repeat'=1000000000 makes 2000000000 layers, "
                                            r"more than the \d+ that fit"):
            mi.load_dict({"type": "multilayer", "layer_0_index": 1.56, "layer_0_thickness_nm": 90.0,
                          "layer_1_index": 1.4, "layer_1_thickness_nm": 90.0, "repeat": 10 ** 9})
        with pytest.raises(Exception, match=r"multilayer: method='table' with 'table_step_nm'=0.001 and "
                                            r"'table_cos_samples'=100000 would need about \d+"):
            mi.load_dict({"type": "multilayer", "table_step_nm": 1e-3, "table_cos_samples": 100000})
        assert time.perf_counter() - t0 < 5.0


# ---------------------------------------------------------------------------- differentiation
def _film_scene(mi, thickness_nm, integrator="path"):
    return mi.load_dict({
        "type": "scene", "integrator": {"type": integrator, "max_depth": 2},
        "sensor": {"type": "perspective", "fov": 20,
                   "to_world": mi.ScalarTransform4f().look_at([0, -2, 2], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 8}},
        "plane": {"type": "rectangle", "bsdf": {"type": "multilayer", "layer_0_index": 2.0,
                                                "layer_0_thickness_nm": thickness_nm, "int_ior": 1.5,
                                                "transmission": False}},     # default method="table"
        "light": {"type": "constant", "radiance": {"type": "uniform", "value": 1.0}}})


def test_thickness_is_recovered_by_gradient_descent():
    """A 90-nm film rendered as the reference; from 80 nm, dr.backward + Adam through the
    default method="table" (a parameter with gradients switches the plugin to the exact recursion)."""
    import drjit as dr
    with mitsuba_variant("llvm_ad_spectral") as mi:
        ref = mi.render(_film_scene(mi, 90.0), spp=64, seed=0)
        scene = _film_scene(mi, 80.0)
        params = mi.traverse(scene)
        key = "plane.bsdf.layer_0_thickness_nm"
        assert scene.shapes()[0].bsdf().response.active_method == "table"
        opt = mi.ad.Adam(lr=1.0)
        opt[key] = params[key]
        params.update(opt)
        assert scene.shapes()[0].bsdf().response.active_method == "exact"
        history = []
        for it in range(40):
            img = mi.render(scene, params, spp=8, seed=it + 1)
            loss = dr.mean(dr.square(img - ref), axis=None)
            dr.backward(loss)
            opt.step()
            opt[key] = dr.clip(opt[key], 1.0, 200.0)
            params.update(opt)
            history.append(float(params[key][0]))
        assert abs(np.mean(history[-5:]) - 90.0) < 1.0, history
        assert abs(history[0] - 81.0) < 1e-3     # Adam's first step is lr in the right direction


def test_plugin_pages_document_every_parameter_and_their_examples_load():
    """Each plugin docstring lists every parameter it accepts, and its XML and load_dict
    examples load."""
    import re
    import textwrap
    from calidea_mi.plugins import multilayer, rough_multilayer
    from calidea_mi.plugins._common import COMMON_PARAMETERS
    for module, extra in ((multilayer, {}), (rough_multilayer, rough_multilayer.EXTRA)):
        doc = module.__doc__
        for key in list(COMMON_PARAMETERS) + list(extra):
            assert f"``{key}``" in doc, (module.__name__, key)
        assert "Differentiation" in doc and "<bsdf type=" in doc and "mi.load_dict(" in doc
    with mitsuba_variant("llvm_ad_spectral") as mi:
        xml = re.search(r"(<bsdf type=\"multilayer\">.*?</bsdf>)", multilayer.__doc__, re.S).group(1)
        bsdf = mi.load_string(xml.replace('<bsdf type="multilayer">', '<bsdf version="3.0.0" type="multilayer">'))
        assert "12 layers" in str(bsdf)
        for module in (multilayer, rough_multilayer):
            code = textwrap.dedent(module.__doc__.split("``load_dict``")[1].split("::", 1)[1])
            exec(code, {})


# ---------------------------------------------------------------------------- reciprocal engine
def test_reciprocal_components_are_non_negative_estimates_with_errors():
    """Depth-limited passes share seeds with the full pass (same path prefixes): a flat sample's
    light is all one-bounce, the other components are zero within their errors (they used to
    go negative in ~200 bins), and on the dimpled patch the components add up to the total."""
    flat = cm.measure(15.0, engine="reciprocal", flat=True, rays=2 ** 14, batches=4, bin_width_nm=10.0)
    c, e = flat.components, flat.component_stderr
    assert set(e) == set(c) == {"one_bounce", "two_bounce", "three_plus"}
    np.testing.assert_allclose(c["one_bounce"], flat.values, atol=1e-6)
    np.testing.assert_allclose(e["one_bounce"], flat.stderr, atol=1e-6)
    assert flat.values.max() > 0.3 and np.all(flat.stderr > 0)
    for name in ("two_bounce", "three_plus"):
        assert np.all(c[name] >= 0), name
        assert np.all(c[name] <= 3 * e[name] + 1e-7), name
    patch = cm.measure(15.0, engine="reciprocal", rays=2 ** 14, batches=4, bin_width_nm=10.0, preset="paper")
    c, e = patch.components, patch.component_stderr
    assert all(np.all(v >= 0) for v in c.values())
    np.testing.assert_allclose(sum(c.values()), patch.values, atol=1e-6)
    assert all(np.all(np.isfinite(v)) and v.shape == patch.values.shape for v in e.values())
    # the dips' second reflections are light the flat stack does not have
    assert c["two_bounce"].sum() > 0 and np.all(c["one_bounce"] < flat.values + 3 * flat.stderr + 0.05)


@pytest.mark.parametrize("variant", ["llvm_ad_spectral", "llvm_ad_spectral_polarized", "scalar_spectral"])
def test_thick_layers_keep_their_phase(variant):
    """A 1-mm film (optical thickness 1.5e6 nm, fringes 0.08 nm apart): the plugin's R at normal
    incidence (exact inputs) equals the float64 optics core at the same float32 wavelengths. In
    float32 its phase (2e4 rad) rounded to errors of 5.8e-4 (1e-2 at 1 cm); the recursion now runs
    in float64 above DOUBLE_PHASE_OPTICAL_NM. Also through the default table method (not built
    for such fringes), and differentiably."""
    import drjit as dr
    rng = np.random.default_rng(3)
    n = 8 if variant.startswith("scalar") else 512
    wl = rng.uniform(360.0, 830.0, (4, n)).astype(np.float32).astype(np.float64)
    stack = Stack([(1.5, 1e6)], 1.0, 1.33)
    ref = stack.reflectance(wl, 0.0)
    with mitsuba_variant(variant) as mi:
        for method in ("exact", "table"):
            bsdf = mi.load_dict(multilayer_bsdf(stack, method=method, transmission=False))
            assert bsdf.response.double_phase
            if variant.startswith("scalar"):
                got = []
                for k in range(n):
                    si = _scalar_si(mi, 0.0, False)
                    si.wavelengths = mi.UnpolarizedSpectrum(*wl[:, k].tolist())
                    got.append(_lobe_values(mi, bsdf, si, 1e-6).ravel())
                got = np.array(got).T
            else:
                si = _si(mi, np.zeros(n))
                si.wavelengths = mi.UnpolarizedSpectrum(*(mi.Float(w) for w in wl))
                got = _lobe_values(mi, bsdf, si, 1e-6)
            np.testing.assert_allclose(got, ref, atol=1e-6, err_msg=method)
        if variant == "llvm_ad_spectral":
            params = mi.traverse(bsdf)
            key = "layer_0_thickness_nm"
            dr.enable_grad(params[key])
            params.update()
            _, w = bsdf.sample(mi.BSDFContext(), si, 1e-6, mi.Point2f(0.5, 0.5))
            dr.forward(params[key])
            h = 1e-3
            fd = (Stack([(1.5, 1e6 + h)], 1.0, 1.33).reflectance(wl, 0.0)
                  - Stack([(1.5, 1e6 - h)], 1.0, 1.33).reflectance(wl, 0.0)) / (2 * h)
            np.testing.assert_allclose(_arr(dr.grad(w)), fd, atol=2e-5 * np.abs(fd).max())
    # the paper's stack (1.8 um optical) keeps the float32 kernels
    with mitsuba_variant("llvm_ad_spectral") as mi:
        assert not mi.load_dict(multilayer_bsdf(PAPER)).response.double_phase


def test_a_layer_beyond_float64_phase_is_refused():
    """1e300 nm reached the plugin's table predictor as an OverflowError (a raw traceback in a
    render), and 1e11 nm rendered R = 25 (Dr.Jit's float64 sin and cos beyond their range); a
    layer is now at most MAX_THICKNESS_NM (1 m), refused by name everywhere, and the plugin
    matches the optics core up to it."""
    with pytest.raises(ValueError, match=r"thickness_nm must be <= 1e\+09 .*got 1e\+300"):
        Layer(1.5, 1e300)
    thickest = Stack([(1.5, 1e9)], 1.0, 1.3)
    wl = np.float32([420.0, 515.0, 560.0, 690.0]).astype(np.float64)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        with pytest.raises(Exception, match=r"multilayer: .*layer_0_thickness_nm.*<= 1e\+09.*got 100000000000.0"):
            mi.load_dict({"type": "multilayer", "layer_0_index": 1.5, "layer_0_thickness_nm": 1e11})
        bsdf = mi.load_dict(multilayer_bsdf(thickest, transmission=False))
        si = _si(mi, np.zeros(1), wavelengths=tuple(wl))
        np.testing.assert_allclose(_lobe_values(mi, bsdf, si, 1e-6).ravel(), thickest.reflectance(wl, 0.0), atol=1e-6)


@pytest.mark.parametrize("substrate, incident", [(1.8, 1.0), (1.5, 1.33), ((0.2, 3.4), 1.0)])
def test_a_bare_interface_in_stack_json_keeps_its_media(substrate, incident):
    """A Stack with no layers was falsy (it has __len__): the plugins' stack_json read back air
    on chitin (a bare 1.8 interface reflected as 1.56's, 0.051 instead of 0.085 at 35 deg). Now
    the media come back, and the plugin's R equals the optics core's (a Fresnel interface); a
    dispersive medium, which the plugins do not take, is refused (gold_jc had become chitin:
    R 0.05 instead of 0.41-0.97)."""
    with pytest.raises(ValueError, match=r"'int_ior' must be non-dispersive .*got material 'gold_jc'"):
        Stack.from_plugin_properties({"stack_json": Stack([], 1.0, "gold_jc").to_json()})
    bare = Stack([], incident, substrate)
    assert bare
    back = Stack.from_plugin_properties({"stack_json": bare.to_json()})
    assert back.incident.name == bare.incident.name and back.substrate.name == bare.substrate.name
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict({"type": "multilayer", "stack_json": bare.to_json(), "method": "exact",
                             "transmission": False})
        theta = np.radians(np.array([10.0, 35.0, 60.0]))
        R = _lobe_values(mi, bsdf, _si(mi, theta), 1e-6)
    ref = np.array([bare.reflectance(l, np.degrees(theta)) for l in LANES])
    np.testing.assert_allclose(R, ref, atol=2e-6)


@pytest.mark.parametrize("method", ["exact", "table"])
def test_a_refused_update_leaves_the_last_accepted_stack(method):
    """``params["layer_0_thickness_nm"] = -30`` and ``params.update()`` was refused, but the exact
    recursion went on reading -30 (R 0.122 instead of 0.103 for the 100-nm film): a caller who
    caught the error rendered the refused stack. The traversed values now go back too."""
    import drjit as dr
    film = Stack([(2.0, 100.0)], 1.0, 1.56)
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict(multilayer_bsdf(film, method=method, transmission=False))
        params = mi.traverse(bsdf)
        si = _si(mi, np.array([0.0]))
        key = "layer_0_thickness_nm"
        if method == "table":
            dr.enable_grad(params[key])                   # (gradients: the exact recursion, as in a fit)
            params.update()
        before = _lobe_values(mi, bsdf, si, 1e-6)
        params[key] = mi.Float(-30.0)
        with pytest.raises(Exception, match=r"thickness_nm must be finite and >= 0, got -30.0 \(the update is undone\)"):
            params.update()
        assert dr.grad_enabled(params[key]) == (method == "table")   # (gradients kept where they were on)
        np.testing.assert_allclose(_lobe_values(mi, bsdf, si, 1e-6), before, atol=1e-7)
        np.testing.assert_allclose(before, [[film.reflectance(l, 0.0)] for l in LANES], atol=2e-5)
        assert float(np.array(params[key]).ravel()[0]) == 100.0
        params[key] = mi.Float(120.0)       # a later update still takes effect (a value without gradients:
        params.update()                     # the table again, within its bound between its nodes)
        np.testing.assert_allclose(_lobe_values(mi, bsdf, si, 1e-6),
                                   [[Stack([(2.0, 120.0)], 1.0, 1.56).reflectance(l, 0.0)] for l in LANES],
                                   atol=2e-5 if method == "exact" else 2e-4)


def test_rgb_channels_hold_at_the_critical_angle_and_exact_equals_table():
    """RGB / mono channels against the spectrum integrated on 0.5 nm (the plugin's own channel
    weights), from both sides, on angles crowding the substrate's critical angle (39.87 deg).
    A tester found the substrate side's table 0.07 off there (a cos axis across the kink; it is
    now a critical axis), and the exact recursion (used under gradients) 7e-3 off everywhere
    (16 wavelengths; now 64): the colour changed when gradients were switched on."""
    from calidea_mi.plugins._common import rgb_channel_weights
    wl = np.arange(360.0, 831.0, 0.5)
    denser_outside = Stack([(2.0, 100.0), (1.38, 150.0)], 1.5, 1.0)     # (its front side has the kink)
    for variant in ("llvm_ad_rgb", "llvm_ad_mono"):
        with mitsuba_variant(variant) as mi:
            W = rgb_channel_weights(wl, mono=mi.is_monochromatic)
            for stack, method in ((PAPER, "table"), (PAPER, "exact"), (denser_outside, "table")):
                bsdf = mi.load_dict(multilayer_bsdf(stack, method=method))
                crit = np.arcsin(1.0 / 1.5) if stack is denser_outside else np.arcsin(1.0 / 1.56)
                # (up to 2e-4 rad of the critical angle: at it, R steps to 1 within the float32 rounding of cos)
                theta = np.concatenate([np.radians(np.linspace(1.0, 89.0, 60)),
                                        np.linspace(crit - 0.016, crit - 2e-4, 40)])
                for back in (False, True):
                    side = stack.reversed() if back else stack
                    ref = np.array([W @ side.reflectance(wl, np.degrees(t)) for t in theta]).T
                    got = _lobe_values(mi, bsdf, _si(mi, theta, back), 1e-6)
                    np.testing.assert_allclose(got, ref, atol=1e-4, err_msg=f"{variant} {method} back={back} {stack}")


def test_a_coarse_rgb_table_is_measured_and_left_for_the_exact_recursion():
    """The RGB / mono tables were used as built: a tester's 300-nm film with 16 cos nodes erred
    by 0.009 in R at 75 deg (3 nodes: 0.46), with no word, where a spectral table is measured
    and refused. Now the table is measured between its nodes; past 1e-4 the plugin is exact
    and its channels match the spectrum integrated on 0.5 nm, on both sides. The default 512
    nodes keep the table. Two nodes (a critical axis needs three) are refused by name."""
    from calidea_mi.plugins._common import rgb_channel_weights
    wl = np.arange(360.0, 831.0, 0.5)
    film = Stack([(2.0, 300.0)], 1.0, 1.5)
    theta = np.radians(np.linspace(2.0, 88.0, 30))
    for variant in ("llvm_ad_rgb", "llvm_ad_mono"):
        with mitsuba_variant(variant) as mi:
            W = rgb_channel_weights(wl, mono=mi.is_monochromatic)
            for nodes, method in ((16, "exact"), (512, "table")):
                bsdf = mi.load_dict({**multilayer_bsdf(film), "table_cos_samples": nodes})
                assert f"method = {method}" in str(bsdf), (variant, nodes, str(bsdf))
                for back in (False, True):
                    side = film.reversed() if back else film
                    ref = np.array([W @ side.reflectance(wl, np.degrees(t)) for t in theta]).T
                    got = _lobe_values(mi, bsdf, _si(mi, theta, back), 1e-6)
                    np.testing.assert_allclose(got, ref, atol=1e-4, err_msg=f"{variant} {nodes} back={back}")
            with pytest.raises(Exception, match=r"multilayer: parameter 'table_cos_samples' must be >= 3, got 2"):
                mi.load_dict({**multilayer_bsdf(film), "table_cos_samples": 2})
