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
        ctx = mi.BSDFContext(getattr(mi.TransportMode, mode))
        theta = np.linspace(0.05, 1.5, 16)
        si = _si(mi, theta, back)
        for s1 in (0.01, 0.99):
            bs1, M1 = ours.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
            bs2, M2 = ref.sample(ctx, si, s1, mi.Point2f(0.5, 0.5))
            np.testing.assert_allclose(_arr(bs1.wo), _arr(bs2.wo), atol=1e-6)
            for i in range(4):
                for j in range(4):
                    np.testing.assert_allclose(_arr(M1[i][j]), _arr(M2[i][j]), atol=3e-5,
                                               err_msg=f"Mueller entry {i}{j}, s1={s1}")


@pytest.mark.parametrize("method", ["exact", "table"])
def test_paper_stack_weights_equal_the_optics_core(method):
    """Reflection: weight x pdf = R(lambda) for each lane; transmission: T (x eta^2 in radiance
    transport); from the back side the stack is reversed."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict(multilayer_bsdf(PAPER, method=method))
        for back in (False, True):
            si = _si(mi, THETA, back)
            stack = PAPER.reversed() if back else PAPER
            angles = np.degrees(THETA)
            R = np.array([stack.reflectance(w, angles) for w in LANES])
            T = np.array([stack.transmittance(w, angles) for w in LANES])
            eta = 1.56 if not back else 1 / 1.56
            for s1, lobe in ((1e-6, "R"), (1 - 1e-6, "T")):
                bs, w = bsdf.sample(mi.BSDFContext(), si, s1, mi.Point2f(0.5, 0.5))
                pdf = _arr(bs.pdf)
                value = _arr(w) * pdf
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
                             "int_ior": 1.56, "int_k": 0.5})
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


def test_table_falls_back_to_exact_where_it_cannot_meet_the_bound():
    """From the substrate side R has a kink at the critical angle: that side stays exact."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        bsdf = mi.load_dict(multilayer_bsdf(PAPER, method="table"))
        text = str(bsdf)
        assert "method = table" in text
        si = _si(mi, np.linspace(0.3, 1.0, 50), back=True)   # across the critical angle (0.695 rad)
        bs, w = bsdf.sample(mi.BSDFContext(), si, 1e-6, mi.Point2f(0.5, 0.5))
        R = np.array([PAPER.reversed().reflectance(l, np.degrees(np.linspace(0.3, 1.0, 50))) for l in LANES])
        np.testing.assert_allclose(_arr(w) * _arr(bs.pdf), R, atol=2e-5)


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
    ({"layer_0_index": 1.5, "layer_0_thickness_nm": -5.0}, "'layer_0_thickness_nm' must be >= 0.0, got -5.0"),
    ({"layer_1_index": 1.5, "layer_1_thickness_nm": 5.0}, "numbered 0..0 without gaps"),
    ({"layer_0_index": 1.5, "layer_0_material": "chitin", "layer_0_thickness_nm": 5.0}, "exactly one"),
    ({"layer_0_material": "unobtainium", "layer_0_thickness_nm": 5.0}, "unknown material 'unobtainium'"),
    ({"int_ior": "bk7"}, "'int_ior' must be non-dispersive"),
    ({"int_k": 0.3, "transmission": True}, "'transmission' cannot be true with an absorbing substrate"),
    ({"method": "magic"}, "'method' must be 'table' or 'exact'"),
    ({"repeat": -1}, "'repeat' must be >= 0"),
    ({"stack": "/nonexistent.json"}, "does not exist"),
])
def test_bad_parameters_are_refused_by_name(params, match):
    with mitsuba_variant("llvm_ad_spectral") as mi:
        with pytest.raises(Exception, match=match):
            mi.load_dict({"type": "multilayer", **params})


def test_bad_xml_is_refused_with_the_plugin_name():
    with mitsuba_variant("scalar_spectral") as mi:
        xml = """<bsdf version="3.0.0" type="multilayer">
                   <float name="layer_0_index" value="1.5"/>
                   <float name="layer_0_thickness_nm" value="-1"/>
                 </bsdf>"""
        with pytest.raises(Exception, match="multilayer: parameter 'layer_0_thickness_nm'"):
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
