"""calidea_mi.color against colour-science, closed forms and the ISCC-NBS definitions."""
import math

import colour
import numpy as np
import pytest
from colour.colorimetry import SPECTRAL_SHAPE_DEFAULT, reshape_msds

import calidea_mi.color as cc

OBS2 = "CIE 1931 2 Degree Standard Observer"
OBS10 = "CIE 1964 10 Degree Standard Observer"

GRIDS = {
    "5nm": np.arange(380.0, 781.0, 5.0),
    "10nm_400_700": np.arange(400.0, 701.0, 10.0),
    "20nm": np.arange(380.0, 781.0, 20.0),
    "1nm": np.arange(360.0, 831.0, 1.0),
    "irregular": np.array([400.0, 412.0, 425.0, 450.0, 471.0, 500.0, 532.0, 560.0, 603.0, 650.0,
                           700.0]),
}


def gaussian(wl, center_nm, sigma_nm, peak=1.0):
    return peak * np.exp(-0.5 * ((wl - center_nm) / sigma_nm) ** 2)


def colour_XYZ(wl, values, illuminant="D65", method="ASTM E308", cmfs=None):
    """Oracle: colour.sd_to_XYZ of one spectrum, on colour-science's percent scale / 100."""
    sd = colour.SpectralDistribution(np.asarray(values, dtype=np.float64), wl)
    with colour.utilities.suppress_warnings(colour_usage_warnings=True,
                                            colour_runtime_warnings=True):
        return colour.sd_to_XYZ(sd, cmfs=cmfs, illuminant=colour.SDS_ILLUMINANTS[illuminant],
                                method=method) / 100.0


# ---------------------------------------------------------------------------------------------
# XYZ: batch = colour.sd_to_XYZ spectrum by spectrum
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("grid", sorted(GRIDS))
@pytest.mark.parametrize("illuminant", ["D65", "E", "A"])
def test_batch_XYZ_equals_sd_to_XYZ(grid, illuminant, rng):
    wl = GRIDS[grid]
    values = rng.uniform(0.0, 1.0, (2, 3, wl.size))
    XYZ = cc.spectrum_to_XYZ(wl, values, illuminant)
    assert XYZ.shape == (2, 3, 3)
    method = "Integration" if grid == "irregular" else "ASTM E308"
    for idx in np.ndindex(2, 3):
        np.testing.assert_allclose(XYZ[idx], colour_XYZ(wl, values[idx], illuminant, method),
                                   rtol=1e-12, atol=1e-14)


def test_batch_XYZ_integration_method_and_10deg_observer(rng):
    wl = GRIDS["5nm"]
    values = rng.uniform(0.0, 1.0, (4, wl.size))
    XYZ = cc.spectrum_to_XYZ(wl, values, "D65", method="Integration")
    XYZ10 = cc.spectrum_to_XYZ(wl, values, "D65", observer=OBS10)
    cmfs10 = reshape_msds(colour.MSDS_CMFS[OBS10], SPECTRAL_SHAPE_DEFAULT, copy=False)
    for i in range(4):
        np.testing.assert_allclose(XYZ[i], colour_XYZ(wl, values[i], "D65", "Integration"),
                                   rtol=1e-12)
        np.testing.assert_allclose(XYZ10[i], colour_XYZ(wl, values[i], "D65", cmfs=cmfs10),
                                   rtol=1e-12)
    assert not np.allclose(XYZ, XYZ10, rtol=1e-4)  # the observer matters


def test_single_spectrum_shape_and_linearity(rng):
    wl = GRIDS["10nm_400_700"]
    a, b = rng.uniform(0, 1, wl.size), rng.uniform(0, 1, wl.size)
    Xa, Xb = cc.spectrum_to_XYZ(wl, a), cc.spectrum_to_XYZ(wl, b)
    assert Xa.shape == (3,)
    np.testing.assert_allclose(cc.spectrum_to_XYZ(wl, 2 * a + b), 2 * Xa + Xb, rtol=1e-12)
    np.testing.assert_allclose(cc.spectrum_to_XYZ(wl, a.astype(np.float32)),
                               cc.spectrum_to_XYZ(wl, a.astype(np.float32).astype(float)),
                               rtol=1e-14)


def test_weighting_matrix_rows_sum_to_perfect_reflector():
    wl = GRIDS["5nm"]
    W = cc.weighting_matrix(wl, "D65")
    assert W.shape == (wl.size, 3) and not W.flags.writeable
    np.testing.assert_allclose(W.sum(axis=0), colour_XYZ(wl, np.ones(wl.size)), rtol=1e-12)
    np.testing.assert_allclose(cc.white_point("D65", wavelength_nm=wl)[1], 1.0, rtol=1e-12)


@pytest.mark.parametrize("illuminant", ["D65", "D50", "A", "C"])
def test_white_point_matches_tabulated_chromaticity(illuminant):
    XYZ = cc.white_point(illuminant)
    assert XYZ[1] == pytest.approx(1.0, rel=1e-12)
    xy_table = colour.CCS_ILLUMINANTS[OBS2][illuminant]  # published 4-5 digit values
    np.testing.assert_allclose(XYZ[:2] / XYZ.sum(), xy_table, atol=3e-4)


def test_equal_energy_spectrum_under_E_is_one_third():
    wl = GRIDS["1nm"]
    XYZ = cc.spectrum_to_XYZ(wl, np.full(wl.size, 0.3), "E")
    assert XYZ[1] == pytest.approx(0.3, rel=1e-12)  # Y = reflectance for a flat spectrum
    np.testing.assert_allclose(cc.XYZ_to_xy(XYZ), [1 / 3, 1 / 3], atol=2e-4)


def test_line_at_520nm_lies_on_the_spectral_locus():
    wl = GRIDS["1nm"]
    line = (wl == 520.0).astype(float)
    xy = cc.spectrum_to_xy(wl, line)
    cmf_520 = colour.MSDS_CMFS[OBS2][520.0]  # (xbar, ybar, zbar) at 520 nm
    np.testing.assert_allclose(xy, cmf_520[:2] / cmf_520.sum(), atol=1e-10)
    dom = cc.dominant_wavelength(wl, line)
    assert abs(dom.wavelength_nm - 520.0) <= 1.0
    assert not dom.complementary
    assert dom.excitation_purity == pytest.approx(1.0, abs=0.01)


def test_dominant_wavelength_of_bands_and_purples():
    wl = GRIDS["5nm"]
    bands = np.stack([gaussian(wl, c, 15.0) for c in (480.0, 560.0, 600.0)])
    dom = cc.dominant_wavelength(wl, bands)
    assert dom.wavelength_nm.shape == (3,)
    np.testing.assert_allclose(dom.wavelength_nm, [480.0, 560.0, 600.0], atol=12.0)
    assert not dom.complementary.any()
    # <= 1 up to the 1 nm sampling of the spectral locus that colour-science intersects
    assert ((dom.excitation_purity > 0.5) & (dom.excitation_purity <= 1.001)).all()
    magenta = gaussian(wl, 430.0, 15.0) + gaussian(wl, 650.0, 20.0)
    dm = cc.dominant_wavelength(wl, magenta)
    assert dm.complementary                      # on the line of purples
    assert 490.0 < dm.wavelength_nm < 575.0      # the complement of magenta is green
    grey = cc.dominant_wavelength(wl, np.full(wl.size, 0.4))
    assert math.isnan(grey.wavelength_nm) and grey.excitation_purity == 0.0


# ---------------------------------------------------------------------------------------------
# sRGB
# ---------------------------------------------------------------------------------------------

def srgb_oetf(x):
    """IEC 61966-2-1 sRGB encoding, written out."""
    x = np.asarray(x, dtype=float)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.abs(x) ** (1 / 2.4) - 0.055)


@pytest.mark.parametrize("illuminant", ["D65", "E", "A"])
def test_flat_reflectance_is_neutral_srgb(illuminant):
    wl = GRIDS["5nm"]
    r = np.array([0.0, 0.002, 0.18, 0.5, 1.0])
    flat = r[:, None] * np.ones(wl.size)
    # colour-science's sRGB uses IEC 61966-2-1's published 4-decimal XYZ -> RGB matrix, which
    # maps D65 to white within 2e-4 (not exactly): the tolerance below.
    lin = cc.spectrum_to_srgb(wl, flat, illuminant)
    np.testing.assert_allclose(lin, np.repeat(r[:, None], 3, axis=1), rtol=2e-4, atol=1e-12)
    enc = cc.spectrum_to_srgb(wl, flat, illuminant, encoded=True)
    np.testing.assert_allclose(enc, np.repeat(srgb_oetf(r)[:, None], 3, axis=1), rtol=2e-4,
                               atol=1e-12)


def test_srgb_matches_colour_chain_and_clips(rng):
    wl = GRIDS["10nm_400_700"]
    spectra = np.stack([gaussian(wl, c, 25.0, 0.8) for c in (450.0, 530.0, 620.0)])
    lin = cc.spectrum_to_srgb(wl, spectra)
    white = colour_XYZ(wl, np.ones(wl.size))
    for i, s in enumerate(spectra):
        ref = colour.XYZ_to_sRGB(colour_XYZ(wl, s), illuminant=white[:2] / white.sum(),
                                 apply_cctf_encoding=False)
        np.testing.assert_allclose(lin[i], ref, rtol=1e-10, atol=1e-12)
    assert (lin < 0).any()  # saturated bands lie outside the sRGB gamut ...
    clipped = cc.spectrum_to_srgb(wl, spectra, clip=True)
    assert clipped.min() >= 0.0 and clipped.max() <= 1.0  # ... unless clipped
    assert np.argmax(lin, axis=1).tolist() == [2, 1, 0]  # blue, green, red bands


def test_srgb_encode_decode():
    x = np.linspace(-0.1, 1.5, 33)
    np.testing.assert_allclose(cc.srgb_encode(x[x >= 0]), srgb_oetf(x[x >= 0]), atol=1e-12)
    np.testing.assert_allclose(cc.srgb_decode(cc.srgb_encode(x)), x, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# ISCC-NBS names
# ---------------------------------------------------------------------------------------------

# Central notations of K. L. Kelly, "Central notations for the revised ISCC-NBS color-name
# blocks", J. Res. NBS 61(5), 427 (1958), RP2911: each centroid lies in its own block.
KELLY_1958_CENTROIDS = [
    (1, "1.5R 7/13", "vivid pink"),
    (24, "6.0R 0.9/0.8", "reddish black"),
    (48, "4.5YR 6.6/16", "vivid orange"),
    (97, "9.5Y 7.8/14.5", "vivid greenish yellow"),
    (115, "5.0GY 7.5/14.5", "vivid yellow green"),
    (120, "5.0GY 6.0/5.2", "moderate yellow green"),
    (136, "0.5G 5.5/5.1", "moderate yellowish green"),
    (158, "4.5BG 5.3/15.5", "vivid bluish green"),
    (163, "4.5BG 6.5/5.0", "light bluish green"),
    (167, "4.5B 5.2/13", "vivid greenish blue"),
    (176, "3.0PB 4.2/15", "vivid blue"),
    (194, "8.0PB 2.5/22", "vivid purplish blue"),
    (236, "1.0RP 4/19", "vivid reddish purple"),
    (254, "7.0RP 4/17", "vivid purplish red"),
    (266, "N 3.5/", "dark gray"),
]


@pytest.mark.parametrize("number,notation,name", KELLY_1958_CENTROIDS)
def test_iscc_nbs_category_of_kelly_centroids(number, notation, name):
    cat = cc.iscc_nbs_category(notation)
    assert (cat.number, cat.name) == (number, name)
    spec = colour.notation.munsell.munsell_colour_to_munsell_specification(
        notation.replace("N ", "N"))
    assert cc.iscc_nbs_category(spec).number == number


def test_iscc_nbs_hue_circle_wraps_at_10RP():
    """0.5R, 10RP and 9.5RP lie on the same chart (9RP-1R): same block at equal V/C."""
    names = {cc.iscc_nbs_category(f"{h} 4/15").number for h in ("0.5R", "10RP", "9.5RP")}
    assert len(names) == 1
    assert cc.iscc_nbs_category("0.5R 4/15").basic_name in ("red", "pink")


def test_iscc_nbs_levels_and_bad_notation():
    cat = cc.iscc_nbs_category("5.0GY 7.5/14.5")
    assert (cat.hue_name, cat.basic_name, str(cat)) == ("yellow green", "yellow green",
                                                        "vivid yellow green")
    cat = cc.iscc_nbs_category("4.5BG 5.3/15.5")
    assert (cat.hue_name, cat.basic_name) == ("bluish green", "green")
    with pytest.raises(ValueError, match="munsell"):
        cc.iscc_nbs_category("not a colour")
    with pytest.raises(ValueError, match="munsell"):
        cc.iscc_nbs_category([5.0, 5.0, 10.0])


WL5 = GRIDS["5nm"]


def test_paper_main_band_is_yellow_green():
    """Fig. 4: the main reflection, a broad maximum near 560 nm, is "yellow green"."""
    r = cc.iscc_nbs_name(WL5, gaussian(WL5, 560.0, 30.0, 0.5))
    assert r.hue_name == "yellow green"
    assert r.name.endswith("yellow green")
    assert abs(r.dominant_wavelength_nm - 560.0) < 10.0 and not r.complementary
    assert (r.munsell is None) == (r.method == "dominant_wavelength")


def test_paper_sideband_is_bluish_green():
    """Fig. 4: the sideband near 500 nm is "bluish green"."""
    r = cc.iscc_nbs_name(WL5, gaussian(WL5, 500.0, 25.0, 0.5))
    assert r.hue_name in ("bluish green", "green")
    assert r.basic_name == "green"


@pytest.mark.parametrize("sigma_nm,peak", [(20.0, 0.5), (10.0, 1.0)])
def test_blue_band_is_blue(sigma_nm, peak):
    r = cc.iscc_nbs_name(WL5, gaussian(WL5, 470.0, sigma_nm, peak))
    assert r.basic_name == "blue"
    assert r.method in ("munsell", "dominant_wavelength")
    if r.method == "munsell":
        assert r.munsell is not None and r.munsell_gamut_limit is None
    else:
        assert r.munsell is None and r.munsell_gamut_limit is not None


@pytest.mark.parametrize("reflectance,name", [(0.0, "black"), (0.5, "light gray"),
                                              (1.0, "white")])
def test_neutrals(reflectance, name):
    # Munsell value of Y = 0.5 is 7.5 (ASTM D1535): ISCC-NBS "light gray" spans N 6.5-8.5/.
    r = cc.iscc_nbs_name(WL5, np.full(WL5.size, reflectance))
    assert (r.name, r.method) == (name, "munsell")
    assert r.munsell.startswith("N")


def test_dominant_wavelength_fallback(monkeypatch):
    """Beyond the renotation gamut the name comes from the dominant wavelength."""
    real = cc._try_munsell

    def narrow_gamut(xyY):  # pretend the renotation stops at chroma 6
        spec = real(xyY)
        return None if spec is not None and spec[2] > 6.0 else spec

    monkeypatch.setattr(cc, "_try_munsell", narrow_gamut)
    r = cc.iscc_nbs_name(WL5, gaussian(WL5, 560.0, 30.0, 0.5))
    assert r.method == "dominant_wavelength"
    assert r.munsell is None
    limit = colour.notation.munsell.munsell_colour_to_munsell_specification(
        r.munsell_gamut_limit)
    assert 4.0 < limit[2] <= 6.0 + 1e-9          # bisection stopped at the (fake) gamut edge
    assert r.hue_name == "yellow green"          # same hue family as the direct Munsell path
    assert r.name.startswith("vivid") or r.name.startswith("brilliant") \
        or r.name.startswith("strong")            # the outermost block: most saturated


def test_iscc_nbs_name_validation():
    with pytest.raises(ValueError, match="one spectrum"):
        cc.iscc_nbs_name(WL5, np.full((2, WL5.size), 0.5))
    with pytest.raises(ValueError, match="exceeds 1"):
        cc.iscc_nbs_name(WL5, np.full(WL5.size, 1.5))
    bad = np.full(WL5.size, 0.5)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="values"):
        cc.iscc_nbs_name(WL5, bad)


# ---------------------------------------------------------------------------------------------
# input validation
# ---------------------------------------------------------------------------------------------

def test_validation_errors_name_the_parameter():
    wl = GRIDS["10nm_400_700"]
    good = np.full(wl.size, 0.5)
    with pytest.raises(ValueError, match=r"values.*\(\.\.\., 31\)"):
        cc.spectrum_to_XYZ(wl, good[:-1])
    for bad_value in (np.nan, np.inf, -np.inf):
        v = good.copy()
        v[5] = bad_value
        with pytest.raises(ValueError, match="values must be finite"):
            cc.spectrum_to_XYZ(wl, v)
    with pytest.raises(ValueError, match="'D66'"):
        cc.spectrum_to_XYZ(wl, good, illuminant="D66")
    with pytest.raises(TypeError, match="illuminant"):
        cc.spectrum_to_XYZ(wl, good, illuminant=65)
    with pytest.raises(ValueError, match="observer"):
        cc.spectrum_to_XYZ(wl, good, observer="CIE 1931 3 Degree")
    with pytest.raises(ValueError, match="method"):
        cc.spectrum_to_XYZ(wl, good, method="Riemann")
    with pytest.raises(ValueError, match="strictly increasing"):
        cc.spectrum_to_XYZ(wl[::-1], good)
    with pytest.raises(ValueError, match="wavelength_nm"):
        cc.spectrum_to_XYZ(np.r_[wl[:-1], np.nan], good)
    # strings and booleans were read as numbers (["400", ...] gave an XYZ)
    for not_numbers in ([str(x) for x in wl], [True] + wl[1:].tolist(), None):
        with pytest.raises(TypeError, match="wavelength_nm must be a number or an array of numbers"):
            cc.spectrum_to_XYZ(not_numbers, good)
    with pytest.raises(TypeError, match="values"):
        cc.spectrum_to_XYZ(wl, np.array(["a"] * wl.size))
    with pytest.raises(ValueError, match="XYZ"):
        cc.XYZ_to_srgb(np.ones(2))
    with pytest.raises(ValueError, match="white_xy"):
        cc.XYZ_to_srgb(np.ones(3), white_xy=(0.3, np.nan))
    with pytest.raises(ValueError, match="wavelength_nm"):  # ASTM E308 off its intervals
        cc.spectrum_to_XYZ(np.arange(400.0, 701.0, 7.5), np.ones(41), method="ASTM E308")


def test_custom_illuminant_sd(rng):
    wl = GRIDS["5nm"]
    d65 = colour.SDS_ILLUMINANTS["D65"].copy()
    v = rng.uniform(0, 1, wl.size)
    np.testing.assert_allclose(cc.spectrum_to_XYZ(wl, v, d65), cc.spectrum_to_XYZ(wl, v, "D65"),
                               rtol=1e-12)


def test_half_integer_band_centres_integrate():
    """5-nm band centres (382.5, 387.5, ...) that colour-science cannot interpolate directly are
    integrated through their linear interpolation on whole nanometres: a flat spectrum keeps
    its value, and a band spectrum matches the same spectrum sampled on the 1 nm grid."""
    centres = np.arange(382.5, 780.0, 5.0)
    xyz = cc.spectrum_to_XYZ(centres, np.full(centres.size, 0.5))
    assert xyz[1] == pytest.approx(0.5, abs=2e-3)
    f = lambda w: np.exp(-0.5 * ((w - 530.0) / 30.0) ** 2)
    fine = np.arange(383.0, 778.0, 1.0)
    np.testing.assert_allclose(cc.spectrum_to_XYZ(centres, f(centres)), cc.spectrum_to_XYZ(fine, f(fine)), atol=3e-3)


@pytest.mark.parametrize("kwargs", [dict(encoded="no"), dict(clip="no")])
def test_srgb_flags_must_be_booleans(kwargs):
    """A string was read by its truth: encoded="no" encoded."""
    wl = GRIDS["10nm_400_700"]
    name = next(iter(kwargs))
    with pytest.raises(TypeError, match=f"{name} must be True or False, got 'no'"):
        cc.XYZ_to_srgb(np.ones(3), **kwargs)
    with pytest.raises(TypeError, match=f"{name} must be True or False, got 'no'"):
        cc.spectrum_to_srgb(wl, np.full(wl.size, 0.5), **kwargs)


@pytest.mark.parametrize("name", ["FL11", "HP1", "A"])
def test_an_illuminant_given_as_an_sd_is_integrated_as_colour_science_does(name):
    """An SD object was rebuilt from its values, losing its interpolator (FL11's linear one
    became Sprague): XYZ up to 7e-4 off colour-science's, while the same illuminant by name
    matched. Both now match colour.sd_to_XYZ exactly."""
    illuminant = colour.SDS_ILLUMINANTS[name]
    wl = np.arange(380.0, 781.0, 10.0)
    v = 0.1 + 0.6 * np.exp(-0.5 * ((wl - 530.0) / 25.0) ** 2)
    truth = colour.sd_to_XYZ(colour.SpectralDistribution(v, wl), illuminant=illuminant) / 100.0
    np.testing.assert_allclose(cc.spectrum_to_XYZ(wl, v, illuminant), truth, atol=1e-12)
    np.testing.assert_allclose(cc.spectrum_to_XYZ(wl, v, name), truth, atol=1e-12)


def test_a_black_spectrum_has_no_dominant_wavelength():
    """XYZ = 0 has xy (0, 0) in colour-science, which gave 477 nm at excitation purity 1.48
    (above the spectral locus's 1): no light has no hue, NaN; a lit spectrum beside it keeps its."""
    wl = np.arange(380.0, 781.0, 5.0)
    dark = cc.dominant_wavelength(wl, np.zeros_like(wl))
    assert math.isnan(dark.wavelength_nm) and math.isnan(dark.excitation_purity) and not dark.complementary
    both = cc.dominant_wavelength(wl, np.stack([np.zeros_like(wl), np.exp(-0.5 * ((wl - 530.0) / 20.0) ** 2)]))
    assert np.isnan(both.wavelength_nm[0]) and 525.0 < both.wavelength_nm[1] < 540.0
    assert 0.0 < both.excitation_purity[1] <= 1.0


def test_a_spectrum_the_observer_cannot_see_is_refused_in_one_line():
    """900-1000 nm raised an IndexError 12 frames inside colour-science."""
    with pytest.raises(ValueError, match=r"spans 900-1000 nm, outside what the observer sees \(360-7[0-9]0 nm\)"):
        cc.spectrum_to_XYZ(np.arange(900.0, 1001.0, 10.0), np.ones(11))
