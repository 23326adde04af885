"""calidea_mi.io: EXR (RGB, spectral), PNG previews, CSV; the ``calidea info`` command; and a
Mitsuba render of a grey plane checked against its closed-form radiance."""
import re
from pathlib import Path

import colour
import matplotlib.image
import numpy as np
import OpenEXR
import pytest
from colour.io.fichet2021 import PATTERN_FICHET2021, match_groups_to_nm
from conftest import mitsuba_variant

import calidea_mi.color as cc
from calidea_mi import cli
from calidea_mi import io as cio


def random_image(rng, shape, scale=1.0):
    """float32 pixels spanning signs and magnitudes (exactly representable by construction)."""
    mag = 10.0 ** rng.uniform(-6, 4, shape)
    return (scale * np.where(rng.random(shape) < 0.2, -mag, mag)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# EXR round trips
# ---------------------------------------------------------------------------------------------

def test_rgb_exr_round_trip_is_exact(tmp_path, rng):
    rgb = random_image(rng, (7, 11, 3))
    path = cio.write_rgb_exr(tmp_path / "rgb.exr", rgb,
                             attributes={"comment": "grey plane", "spp": 64, "exposure": 0.25,
                                         "bands": [1.5, 2.5, 3.5, 4.5], "tags": ["a", "b"]})
    names, arrays, header = cio.read_exr(path)
    assert names == ("B", "G", "R")  # EXR stores channels alphabetically
    for i, c in enumerate("RGB"):
        assert arrays[c].dtype == np.float32 and arrays[c].shape == (7, 11)
        assert np.array_equal(arrays[c], rgb[..., i])  # bit-exact float32
    assert header["comment"] == "grey plane" and header["spp"] == 64
    assert header["exposure"] == 0.25
    np.testing.assert_array_equal(header["bands"], [1.5, 2.5, 3.5, 4.5])
    assert list(header["tags"]) == ["a", "b"]
    assert "channels" not in header
    img = cio.read_exr(path)
    assert np.array_equal(img.rgb(), rgb)
    # the file is a real OpenEXR file for the binding itself
    raw = OpenEXR.File(str(path), separate_channels=True)
    assert raw.channels()["G"].type() == OpenEXR.FLOAT


def test_rgba_and_half_on_request(tmp_path, rng):
    rgba = rng.uniform(0, 1, (4, 5, 4)).astype(np.float32)
    cio.write_rgb_exr(tmp_path / "a.exr", rgba)
    img = cio.read_exr(tmp_path / "a.exr")
    assert img.channel_names == ("A", "B", "G", "R")
    assert np.array_equal(img.arrays["A"], rgba[..., 3])
    cio.write_rgb_exr(tmp_path / "h.exr", rgba[..., :3], alpha=rgba[..., 3], half=True)
    infos = cio.list_channels(tmp_path / "h.exr")
    assert {i.pixel_type for i in infos} == {"HALF"}
    assert [(i.width, i.height) for i in infos] == [(5, 4)] * 4
    np.testing.assert_array_equal(cio.read_exr(tmp_path / "h.exr").arrays["R"],
                                  rgba[..., 0].astype(np.float16))
    assert {i.pixel_type for i in cio.list_channels(tmp_path / "a.exr")} == {"FLOAT"}


def test_generic_channels_and_float64_input(tmp_path, rng):
    depth = rng.uniform(0, 100, (3, 4))  # float64 in, float32 stored
    path = cio.write_exr(tmp_path / "g.exr", {"Z": depth, "mask": np.ones((3, 4), int)},
                         compression="piz")
    img = cio.read_exr(path)
    assert img.channel_names == ("Z", "mask")
    assert np.array_equal(img.arrays["Z"], depth.astype(np.float32))
    assert img.header["compression"] == OpenEXR.PIZ_COMPRESSION
    np.testing.assert_array_equal(img.stack(["mask", "Z"])[..., 0], 1.0)


def test_exr_writer_validation(tmp_path):
    ok = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match="'B' has shape"):
        cio.write_exr(tmp_path / "x.exr", {"A": ok, "B": np.zeros((3, 2))})
    bad = ok.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"channel 'G'.*y=1, x=2"):
        cio.write_rgb_exr(tmp_path / "x.exr", np.stack([ok, bad, ok], axis=-1))
    with pytest.raises(ValueError, match="overflows float32"):
        cio.write_exr(tmp_path / "x.exr", {"Y": np.full((2, 2), 1e300)})
    with pytest.raises(ValueError, match="overflows float16"):
        cio.write_exr(tmp_path / "x.exr", {"Y": np.full((2, 2), 1e5)}, half=True)
    cio.write_exr(tmp_path / "nan.exr", {"Y": bad}, check_finite=False)
    assert np.isnan(cio.read_exr(tmp_path / "nan.exr").arrays["Y"][1, 2])
    with pytest.raises(ValueError, match="compression"):
        cio.write_exr(tmp_path / "x.exr", {"Y": ok}, compression="jpeg")
    with pytest.raises(TypeError, match="channel names"):
        cio.write_exr(tmp_path / "x.exr", {3: ok})
    with pytest.raises(ValueError, match="2-D"):
        cio.write_exr(tmp_path / "x.exr", {"Y": np.zeros(4)})
    with pytest.raises(ValueError, match="rgb must have shape"):
        cio.write_rgb_exr(tmp_path / "x.exr", np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="reserved"):
        cio.write_exr(tmp_path / "x.exr", {"Y": ok}, attributes={"compression": "zip"})
    with pytest.raises(TypeError, match=r"attributes\['d'\]"):
        cio.write_exr(tmp_path / "x.exr", {"Y": ok}, attributes={"d": {"a": 1}})
    with pytest.raises(ValueError, match="non-empty"):
        cio.write_exr(tmp_path / "x.exr", {})


def test_exr_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        cio.read_exr(tmp_path / "missing.exr")
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an exr file at all")
    with pytest.raises(ValueError, match="truncated or not an EXR"):
        cio.read_exr(junk)
    cio.write_exr(tmp_path / "y.exr", {"Y": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="part"):
        cio.read_exr(tmp_path / "y.exr", part=1)
    with pytest.raises(ValueError, match=r"\['R'\] not in"):
        cio.read_exr(tmp_path / "y.exr").stack(["R"])
    with pytest.raises(ValueError, match="no spectral channels"):
        cio.read_spectral_exr(tmp_path / "y.exr")


# ---------------------------------------------------------------------------------------------
# spectral EXR
# ---------------------------------------------------------------------------------------------

def test_spectral_channel_names_follow_fichet_2021():
    fichet = re.compile(rf"^(S[0-3]|T)\.*{PATTERN_FICHET2021}$")
    wl = [380.0, 400.0, 555.55, 999.99, 1000.0, 1064.5, 2500.0]
    for kind in ("emissive", "reflective"):
        names = [cio.spectral_channel_name(w, kind) for w in wl]
        assert names == sorted(names)  # alphabetical order == wavelength order
        for w, n in zip(wl, names):
            m = fichet.match(n)  # colour-science's own parser of the layout
            assert m is not None, n
            assert m.group(1) == ("S0" if kind == "emissive" else "T")
            assert match_groups_to_nm(m.group(2), m.group(4) or "", m.group(5)) == \
                pytest.approx(w, abs=1e-9)
            assert cio.parse_spectral_channel_name(n) == (m.group(1), pytest.approx(w, abs=1e-9))
    assert cio.spectral_channel_name(400.0) == "S0.0400,00nm"
    assert cio.parse_spectral_channel_name("S0.0,55um") == ("S0", pytest.approx(550.0))
    assert cio.parse_spectral_channel_name("T.550nm") == ("T", 550.0)
    assert cio.parse_spectral_channel_name("R") is None
    assert cio.parse_spectral_channel_name("S0.nm") is None
    with pytest.raises(ValueError, match="kind"):
        cio.spectral_channel_name(500.0, "absorptive")
    with pytest.raises(ValueError, match="wavelength_nm"):
        cio.spectral_channel_name(-5.0)


def test_spectral_exr_round_trip(tmp_path, rng):
    wl = np.arange(380.0, 781.0, 10.0)
    img = rng.uniform(0, 1, (5, 6, wl.size)).astype(np.float32)
    rgb = rng.uniform(0, 1, (5, 6, 3)).astype(np.float32)
    path = cio.write_spectral_exr(tmp_path / "s.exr", wl, img, rgb=rgb, units="W.m^-2.sr^-1",
                                  attributes={"scene": "flat"})
    spec = cio.read_spectral_exr(path)
    np.testing.assert_array_equal(spec.wavelength_nm, wl)
    assert spec.image.dtype == np.float32 and np.array_equal(spec.image, img)
    assert np.array_equal(spec.rgb, rgb)
    assert spec.component == "S0" and len(spec.channel_names) == wl.size
    assert spec.header["spectralLayoutVersion"] == "1.0"
    assert spec.header["emissiveUnits"] == "W.m^-2.sr^-1" and spec.header["scene"] == "flat"
    np.testing.assert_array_equal(spec.header["wavelengths_nm"], wl.astype(np.float32))
    # reflective layout, unsorted channel order on disk is irrelevant to the reader
    cio.write_spectral_exr(tmp_path / "t.exr", [450.0, 1100.0], img[..., :2], kind="reflective")
    t = cio.read_spectral_exr(tmp_path / "t.exr")
    assert t.component == "T" and t.rgb is None
    np.testing.assert_array_equal(t.wavelength_nm, [450.0, 1100.0])
    assert np.array_equal(t.image, img[..., :2])


def test_spectral_exr_validation(tmp_path):
    img = np.zeros((2, 2, 3))
    with pytest.raises(ValueError, match="image must have shape"):
        cio.write_spectral_exr(tmp_path / "x.exr", [400.0, 500.0], img)
    with pytest.raises(ValueError, match="same channel name"):
        cio.write_spectral_exr(tmp_path / "x.exr", [400.0, 400.001, 500.0], img)
    with pytest.raises(ValueError, match="increasing"):
        cio.write_spectral_exr(tmp_path / "x.exr", [500.0, 400.0, 600.0], img)
    with pytest.raises(ValueError, match="kind"):
        cio.write_spectral_exr(tmp_path / "x.exr", [400.0, 500.0, 600.0], img, kind="xyz")
    with pytest.raises(ValueError, match="units"):
        cio.write_spectral_exr(tmp_path / "x.exr", [400.0, 500.0, 600.0], img,
                               kind="reflective", units="W")
    with pytest.raises(ValueError, match="set by write_spectral_exr"):
        cio.write_spectral_exr(tmp_path / "x.exr", [400.0, 500.0, 600.0], img,
                               attributes={"wavelengths_nm": [1.0]})
    cio.write_exr(tmp_path / "two.exr", {"S0.0500,00nm": img[..., 0], "T.0500,00nm": img[..., 1]})
    with pytest.raises(ValueError, match="several spectral components"):
        cio.read_spectral_exr(tmp_path / "two.exr")
    assert cio.read_spectral_exr(tmp_path / "two.exr", component="T").component == "T"


def test_spectral_exr_integrates_to_srgb(tmp_path):
    """Bands written, read back and converted per pixel by the batch function equal
    colour-science's single-spectrum sd_to_XYZ -> XYZ_to_sRGB, pixel by pixel."""
    wl = np.arange(380.0, 781.0, 5.0)
    centers = np.linspace(430.0, 650.0, 4)
    widths = np.array([10.0, 25.0, 60.0])
    spectra = np.array([[0.9 * np.exp(-0.5 * ((wl - c) / w) ** 2) + 0.02 for c in centers]
                        for w in widths])  # (3, 4, N) float64 truth
    rgb = cc.spectrum_to_srgb(wl, spectra)
    cio.write_spectral_exr(tmp_path / "bands.exr", wl, spectra, kind="reflective", rgb=rgb)
    back = cio.read_spectral_exr(tmp_path / "bands.exr")
    rgb_back = cc.spectrum_to_srgb(back.wavelength_nm, back.image)
    D65 = colour.SDS_ILLUMINANTS["D65"]
    with colour.utilities.suppress_warnings(colour_usage_warnings=True,
                                            colour_runtime_warnings=True):
        white = colour.sd_to_XYZ(colour.SpectralDistribution(np.ones(wl.size), wl),
                                 illuminant=D65) / 100.0
        for idx in np.ndindex(3, 4):
            XYZ = colour.sd_to_XYZ(colour.SpectralDistribution(spectra[idx], wl),
                                   illuminant=D65) / 100.0
            ref = colour.XYZ_to_sRGB(XYZ, illuminant=white[:2] / white.sum(),
                                     apply_cctf_encoding=False)
            np.testing.assert_allclose(rgb_back[idx], ref, atol=2e-7)  # float32 bands
            np.testing.assert_allclose(back.rgb[idx], ref, atol=2e-7)  # stored RGB planes


# ---------------------------------------------------------------------------------------------
# PNG preview, CSV
# ---------------------------------------------------------------------------------------------

def srgb8(x):
    """8-bit IEC 61966-2-1 sRGB code value of a linear value, written out."""
    x = np.clip(np.asarray(x, dtype=float), 0, 1)
    return np.round(255 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055))


def test_png_preview_is_srgb_encoded(tmp_path):
    lin = np.zeros((2, 4, 3))
    lin[0] = np.array([0.0, 0.18, 0.5, 1.0])[:, None]
    lin[1] = np.array([2.0, 0.001, np.nan, 0.25])[:, None]
    lin[..., 1] *= 0.5  # not grey: channels stay apart
    cio.write_png_preview(tmp_path / "p.png", lin)
    png = matplotlib.image.imread(tmp_path / "p.png")
    assert png.shape[:2] == (2, 4)
    expected = srgb8(np.nan_to_num(lin, nan=0.0))
    np.testing.assert_array_equal(np.round(png[..., :3] * 255), expected)
    cio.write_png_preview(tmp_path / "e.png", lin, exposure_stops=-1.0)
    png = matplotlib.image.imread(tmp_path / "e.png")
    np.testing.assert_array_equal(np.round(png[..., :3] * 255),
                                  srgb8(np.nan_to_num(lin, nan=0.0) / 2))
    cio.write_png_preview(tmp_path / "r.png", np.full((1, 1, 3), 1.0), tonemap="reinhard")
    png = matplotlib.image.imread(tmp_path / "r.png")
    np.testing.assert_array_equal(np.round(png[0, 0, :3] * 255), srgb8(0.5) * np.ones(3))
    with pytest.raises(ValueError, match="tonemap"):
        cio.write_png_preview(tmp_path / "x.png", lin, tonemap="aces")
    with pytest.raises(ValueError, match="exposure_stops"):
        cio.write_png_preview(tmp_path / "x.png", lin, exposure_stops=np.nan)


def _measured(wl=None):
    from calidea_mi.spectrometer.spectrum import MeasuredSpectrum
    wl = np.arange(382.5, 780.0, 5.0) if wl is None else wl
    band = 0.05 + 0.4 * np.exp(-0.5 * ((wl - 540.0) / 20.0) ** 2)
    comps = {"one_bounce": 0.7 * band, "two_bounce": 0.2 * band, "three_plus": 0.1 * band}
    errs = {k: 1e-3 * v for k, v in comps.items()}
    meta = {"engine": "forward", "rays": 4096, "seed": 7, "partial": False, "wall_s": 1.25}
    return MeasuredSpectrum(wl, band, 1e-3 * band, 0.9 * band, comps, meta, errs)


def test_measured_spectrum_csv_round_trip(tmp_path):
    from calidea_mi.spectrometer.spectrum import MeasuredSpectrum
    res = _measured()
    path = res.to_csv(tmp_path / "s.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header[:7] == ["wavelength_nm", "reflectance", "stderr", "flat", "one_bounce",
                          "two_bounce", "three_plus"]
    back = MeasuredSpectrum.from_csv(path)
    np.testing.assert_array_equal(back.wavelength_nm, res.wavelength_nm)
    for got, want in [(back.values, res.values), (back.stderr, res.stderr), (back.flat, res.flat),
                      *[(back.components[k], res.components[k]) for k in res.components],
                      *[(back.component_stderr[k], res.component_stderr[k]) for k in res.components]]:
        np.testing.assert_allclose(got, want, rtol=1e-8)  # 9 significant digits
    assert back.meta == res.meta and back.partial is False  # types come back
    bare = MeasuredSpectrum(res.wavelength_nm, res.values, res.stderr)
    again = MeasuredSpectrum.from_csv(bare.to_csv(tmp_path / "bare.csv"))
    assert again.flat is None and again.components == {} and again.component_stderr == {}


def test_from_csv_refuses_truncated_and_inconsistent_files(tmp_path):
    from calidea_mi.spectrometer.spectrum import MeasuredSpectrum
    data = _measured().to_csv(tmp_path / "s.csv").read_bytes()
    cut = tmp_path / "cut.csv"
    for n in range(0, len(data), 23):
        cut.write_bytes(data[:n])
        with pytest.raises(ValueError, match="cut.csv") as err:
            MeasuredSpectrum.from_csv(cut)
        assert "\n" not in str(err.value)
    lines = data.decode().splitlines(keepends=True)
    first = next(i for i, l in enumerate(lines) if not l.startswith(("#", "wavelength")))
    swapped = lines[:first] + [lines[first + 1], lines[first]] + lines[first + 2:]
    bad = tmp_path / "bad.csv"
    bad.write_text("".join(swapped))
    with pytest.raises(ValueError, match="increasing"):
        MeasuredSpectrum.from_csv(bad)
    holed = lines[:first] + [",".join(lines[first].split(",")[:4] + [""] * 3
                                      + lines[first].split(",")[7:])] + lines[first + 1:]
    bad.write_text("".join(holed))
    with pytest.raises(ValueError, match="filled in some rows only"):
        MeasuredSpectrum.from_csv(bad)


def test_every_package_csv_loads_in_pandas_and_genfromtxt(tmp_path, capsys):
    """Issue 10.11: ``pd.read_csv(path, comment="#")`` and ``np.genfromtxt(path, delimiter=",",
    names=True, comments="#")`` load the spectrum CSV, the ``calidea stack`` CSV and a sweep
    table, with the column names as written."""
    pd = pytest.importorskip("pandas")
    from calidea_mi.files import read_table_csv, write_table_csv
    res = _measured()
    spectrum = res.to_csv(tmp_path / "spectrum.csv")
    stack = tmp_path / "stack.csv"
    assert cli.main(["stack", "--incidence", "0", "22.5", "--csv", str(stack)]) == 0
    capsys.readouterr()
    sweep = write_table_csv(tmp_path / "sweep.csv", {
        "incidence_deg": [0.0, 15.0, 45.0], "peak_nm": [533.0, 525.5, 468.5],
        "peak_reflectance": [0.49, 0.48, np.nan]}, {"stack": "paper", "seed": 1})
    for path, n_rows, first in [(spectrum, len(res.values), "wavelength_nm"),
                                (stack, 21, "wavelength_nm"), (sweep, 3, "incidence_deg")]:
        df = pd.read_csv(path, comment="#")
        arr = np.genfromtxt(path, delimiter=",", names=True, comments="#")
        assert list(df.columns) == list(arr.dtype.names), path.name
        assert df.columns[0] == first and len(df) == len(arr)
        assert len(df) == n_rows and len(read_table_csv(path)[0][first]) == n_rows
        for name in arr.dtype.names:
            np.testing.assert_allclose(df[name].to_numpy(float), arr[name], equal_nan=True)
    df = pd.read_csv(spectrum, comment="#")
    np.testing.assert_allclose(df["reflectance"], res.values, rtol=1e-8)
    table = pd.read_csv(stack, comment="#")
    assert list(table.columns) == ["wavelength_nm", "R_0deg", "R_22p5deg"]
    assert 0.0 < table["R_22p5deg"].max() < 1.0


def test_to_sd_is_integrated_by_colour_science_as_calidea_does():
    """Issue 10.2: colour.sd_to_XYZ(res.to_sd()) works on the half-nanometre bin centres and,
    under D65, equals calidea_mi's own XYZ of the same spectrum; colour's default illuminant
    is E, which gives another Y."""
    D65 = colour.SDS_ILLUMINANTS["D65"]
    for wl in (np.arange(382.5, 780.0, 5.0), np.arange(380.0, 781.0, 10.0),
               np.array([380.0, 400.5, 450.0, 520.25, 600.0, 700.0, 780.0]),
               np.arange(380.0, 781.0, 2.0),
               np.arange(392.5, 780.0, 25.0), np.arange(387.5, 780.0, 7.0)):   # (colour cannot integrate
        #   these: calidea_mi's linear interpolation, which to_sd had replaced by Sprague, 6 % off in Z)
        res = _measured(wl)
        sd = res.to_sd()
        ours = cc.spectrum_to_XYZ(res.wavelength_nm, res.values)
        np.testing.assert_allclose(colour.sd_to_XYZ(sd, illuminant=D65) / 100.0, ours,
                                   rtol=1e-10, atol=1e-12)
    res = _measured()
    Y_E = colour.sd_to_XYZ(res.to_sd())[1] / 100.0
    Y_D65 = cc.spectrum_to_XYZ(res.wavelength_nm, res.values)[1]
    assert Y_E == pytest.approx(cc.spectrum_to_XYZ(res.wavelength_nm, res.values, "E")[1], rel=1e-10)
    assert abs(Y_E - Y_D65) > 1e-3
    assert np.all(np.diff(res.to_sd().wavelengths) == 1.0)  # whole nanometres


def test_rgb_exrs_carry_srgb_chromaticities(tmp_path, rng):
    """Issue 10.10: R, G, B are linear sRGB, and the header says so (EXR ``chromaticities``:
    sRGB primaries, D65 white, the values colour-science has for sRGB)."""
    srgb = colour.RGB_COLOURSPACES["sRGB"]
    want = np.concatenate([np.ravel(srgb.primaries), srgb.whitepoint])
    rgb = rng.random((2, 3, 3)).astype(np.float32)
    for path in (cio.write_rgb_exr(tmp_path / "rgb.exr", rgb),
                 cio.write_spectral_exr(tmp_path / "s.exr", [500.0, 600.0], rgb[..., :2], rgb=rgb)):
        header = cio.read_exr(path).header
        chroma = header["chromaticities"]
        assert isinstance(chroma, tuple) and len(chroma) == 8  # the EXR chromaticities type
        np.testing.assert_allclose(chroma, want, atol=1e-7)  # stored as float32
    header = cio.read_exr(tmp_path / "s.exr").header
    assert not isinstance(header["wavelengths_nm"], tuple)  # a float vector, another type
    other = (0.7347, 0.2653, 0.0, 1.0, 0.0001, -0.077, 0.32168, 0.33767)  # ACES AP0
    cio.write_rgb_exr(tmp_path / "ap0.exr", rgb, attributes={"chromaticities": other})
    np.testing.assert_allclose(cio.read_exr(tmp_path / "ap0.exr").header["chromaticities"],
                               other, atol=1e-7)
    with pytest.raises(ValueError, match="8 finite numbers"):
        cio.write_rgb_exr(tmp_path / "x.exr", rgb, attributes={"chromaticities": (0.6, 0.3)})


def test_polarized_and_reflective_exrs_read_by_colour_science(tmp_path, rng):
    """Issue 10.10: a polarized spectral EXR carries S0..S3 per band, a reflective one T.;
    colour-science's own Fichet (2021) reader (through OpenImageIO) gets them back exactly and
    classifies them as the layout says."""
    pytest.importorskip("OpenImageIO")
    from colour.io import read_spectral_image_Fichet2021
    wl = np.arange(400.0, 701.0, 50.0)
    s0 = rng.uniform(0.5, 1.0, (3, 4, wl.size)).astype(np.float32)
    pol = (s0[None] * rng.uniform(-0.5, 0.5, (3, 3, 4, wl.size))).astype(np.float32)
    path = cio.write_spectral_exr(tmp_path / "pol.exr", wl, s0, polarization=pol,
                                  rgb=rng.random((3, 4, 3)))
    comps, spec = read_spectral_image_Fichet2021(path, additional_data=True)
    assert set(comps) == {"S0", "S1", "S2", "S3"} and spec.is_emissive and spec.is_polarised
    for k, want in enumerate([s0, *pol]):
        np.testing.assert_array_equal(comps[f"S{k}"][0], wl)
        np.testing.assert_array_equal(comps[f"S{k}"][1], want)
    header = cio.read_exr(path).header
    assert header["polarisationHandedness"] == "right" and header["spectralLayoutVersion"] == "1.0"
    fichet = re.compile(rf"^(S[0-3]|T)\.*{PATTERN_FICHET2021}$")
    bands = [n for n in cio.read_exr(path).channel_names if n not in "RGB"]
    assert len(bands) == 4 * wl.size and all(fichet.match(n) for n in bands)
    for k in range(4):  # our reader too, one component at a time
        got = cio.read_spectral_exr(path, component=f"S{k}")
        np.testing.assert_array_equal(got.image, [s0, *pol][k])
    ref = cio.write_spectral_exr(tmp_path / "t.exr", wl, s0 / 2, kind="reflective")
    comps, spec = read_spectral_image_Fichet2021(ref, additional_data=True)
    assert set(comps) == {"T"} and not spec.is_emissive and not spec.is_polarised
    np.testing.assert_array_equal(comps["T"][1], s0 / 2)
    with pytest.raises(ValueError, match="needs kind='emissive'"):
        cio.write_spectral_exr(tmp_path / "x.exr", wl, s0, kind="reflective", polarization=pol)
    with pytest.raises(ValueError, match=r"polarization must have shape \(3, height"):
        cio.write_spectral_exr(tmp_path / "x.exr", wl, s0, polarization=pol[:2])


def test_truncated_exr_is_one_clear_line(tmp_path, capfd):
    """Issue 11.8: an EXR cut inside its pixels: one line "truncated or not an EXR", from the
    reader and from ``calidea info``, and none of the OpenEXR library's own messages."""
    wl = np.arange(400.0, 701.0, 10.0)
    path = cio.write_spectral_exr(tmp_path / "full.exr", wl, np.ones((64, 64, wl.size)))
    data = path.read_bytes()
    capfd.readouterr()
    for n in (len(data) // 2, len(data) - 8, 40):
        cut = tmp_path / "cut.exr"
        cut.write_bytes(data[:n])
        for reader in (cio.read_exr, cio.exr_info, cio.list_channels, cio.read_spectral_exr):
            with pytest.raises(ValueError, match="truncated or not an EXR") as err:
                reader(cut)
            assert "\n" not in str(err.value)
        assert capfd.readouterr() == ("", "")
        assert cli.main(["info", str(cut)]) == 2
        out, errtext = capfd.readouterr()
        assert "truncated or not an EXR" in errtext and len(errtext.strip().splitlines()) == 1
        assert "Traceback" not in errtext and "EXR_ERR" not in out


def test_image_and_mesh_writes_are_atomic(tmp_path):
    """A failure midway (``ulimit -f`` in a child) leaves the old EXR, PNG, PLY and OBJ as they
    were and no temporary file beside them."""
    import subprocess
    import sys
    import textwrap
    names = ["a.exr", "b.png", "c.ply", "d.obj"]
    for name in names:
        (tmp_path / name).write_bytes(b"old " + name.encode())
    root = str(Path(__file__).resolve().parents[1])
    script = textwrap.dedent(f"""
        import resource, sys, numpy as np, trimesh
        sys.path.insert(0, {root!r})
        from calidea_mi import io as cio
        from calidea_mi.geometry.mitsuba_mesh import export_mesh
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
        rng = np.random.default_rng(1)
        img = rng.random((256, 256, 3))
        v = rng.random((20000, 3)); f = rng.integers(0, 20000, (20000, 3))
        mesh = trimesh.Trimesh(v, f, process=False)
        writers = [lambda p: cio.write_rgb_exr(p, img), lambda p: cio.write_png_preview(p, img),
                   lambda p: export_mesh(mesh, p), lambda p: export_mesh(mesh, p)]
        failed = 0
        for name, write in zip({names!r}, writers):
            try:
                write({str(tmp_path)!r} + "/" + name)
            except Exception:
                failed += 1
        print("failed", failed)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert "failed 4" in proc.stdout, proc.stdout + proc.stderr
    for name in names:
        assert (tmp_path / name).read_bytes() == b"old " + name.encode()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)


# ---------------------------------------------------------------------------------------------
# calidea info
# ---------------------------------------------------------------------------------------------

def test_info_command(tmp_path, capsys):
    ramp = np.linspace(0.0, 1.0, 12, dtype=np.float32).reshape(3, 4)
    wl = [450.0, 550.0]
    cio.write_spectral_exr(tmp_path / "i.exr", wl, np.stack([ramp, 2 * ramp], axis=-1),
                           attributes={"comment": "ramp"})
    assert cli.main(["info", str(tmp_path / "i.exr")]) == 0
    out = capsys.readouterr().out
    assert "4 x 3 pixels, 2 channels" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines()
            if line.startswith("  S0.")}
    assert set(rows) == {"S0.0450,00nm", "S0.0550,00nm"}
    name, ptype, size, lo, hi, mean = rows["S0.0550,00nm"]
    assert (ptype, size) == ("FLOAT", "4x3")
    assert (float(lo), float(hi)) == (0.0, 2.0)
    assert float(mean) == pytest.approx(float((2 * ramp).mean()), rel=1e-5)
    assert "comment = ramp" in out and "spectral: 2 bands (S0), 450 .. 550 nm" in out
    assert cli.main(["info", str(tmp_path / "nope.exr")]) == 2
    assert "no such EXR file" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Render check: a grey Lambertian plane under a constant environment
# ---------------------------------------------------------------------------------------------

def test_rendered_grey_plane_has_analytic_radiance(tmp_path):
    """Constant environment L = 1, diffuse albedo rho = 0.5, nothing above the plane: the
    reflected radiance is rho * L = 0.5 in every direction (in expectation)."""
    rho, L = 0.5, 1.0
    with mitsuba_variant("scalar_rgb") as mi:
        T = mi.ScalarTransform4f()
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 4},
            "sensor": {"type": "orthographic",
                       "to_world": T.look_at(origin=[0, 0, 1], target=[0, 0, 0], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 32, "height": 32,
                                "pixel_format": "rgb", "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": 64}},
            "plane": {"type": "rectangle", "to_world": T.scale(2.0),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}},
            "light": {"type": "constant", "radiance": {"type": "rgb", "value": L}},
        })
        image = np.array(mi.render(scene, seed=7))
        mi.Bitmap(image).write(str(tmp_path / "mitsuba.exr"))  # Mitsuba's own EXR writer
    assert image.shape == (32, 32, 3)
    path = cio.write_rgb_exr(tmp_path / "plane.exr", image, attributes={"spp": 64})
    img = cio.read_exr(path)
    rgb = img.rgb()
    assert np.array_equal(rgb, image.astype(np.float32))
    # per-pixel noise ~0.015 over 1024 pixels: the mean is rho * L within ~5e-4
    np.testing.assert_allclose(rgb.mean(axis=(0, 1)), rho * L, atol=3e-3)
    assert abs(float(np.median(rgb)) - rho * L) < 0.02
    # the reader also reads an independent writer's file, bit for bit
    other = cio.read_exr(tmp_path / "mitsuba.exr")
    assert set("RGB") <= set(other.channel_names)
    assert np.array_equal(other.rgb(), image.astype(np.float32))


# ---------------------------------------------------------------------------------------------
# Polarized spectral render: Stokes S0..S3 per band (issue 10.10)
# ---------------------------------------------------------------------------------------------

BREWSTER_XML = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="3"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="2"/>
    <transform name="to_world"><lookat origin="0, {y}, {z}" target="0, 0, 0" up="0, 0, 1"/></transform>
    <film type="hdrfilm"><integer name="width" value="6"/><integer name="height" value="6"/>
      <rfilter type="box"/></film>
    <sampler type="independent"><integer name="sample_count" value="16"/></sampler>
  </sensor>
  <shape type="rectangle"><transform name="to_world"><scale value="10"/></transform>
    <bsdf type="conductor"><spectrum name="eta" value="1.5"/><spectrum name="k" value="0"/></bsdf>
  </shape>
  <emitter type="constant"><spectrum name="radiance" value="1"/></emitter>
</scene>
"""


def _fresnel_s_p(theta_deg, n):
    ci = np.cos(np.radians(theta_deg))
    ct = np.sqrt(1.0 - (np.sin(np.radians(theta_deg)) / n) ** 2)
    rs = (ci - n * ct) / (ci + n * ct)
    rp = (n * ci - ct) / (n * ci + ct)
    return rs ** 2, rp ** 2


@pytest.fixture(scope="module")
def brewster_scene(tmp_path_factory):
    theta = np.degrees(np.arctan(1.5))  # Brewster's angle of glass n = 1.5
    path = tmp_path_factory.mktemp("brewster") / "brewster.xml"
    path.write_text(BREWSTER_XML.format(y=-3 * np.sin(np.radians(theta)),
                                        z=3 * np.cos(np.radians(theta))))
    return path, theta


def test_polarized_render_gives_stokes_per_band(brewster_scene, tmp_path):
    """Glass seen at Brewster's angle (its reflection only: Mitsuba's ``conductor`` with
    eta = 1.5, k = 0 is the dielectric's Fresnel reflection): the reflection is s-polarized,
    i.e. E horizontal in the image (the plane of incidence is vertical): S0 = (Rs + Rp)/2 and
    S1 = +S0 in every band, S2 = S3 = 0. S1..S3 come from the same paths as S0, so the degree
    of polarization never exceeds 1 pixel by pixel."""
    from calidea_mi.render import render_scene
    path, theta = brewster_scene
    res = render_scene(path, spp=256, polarized=True, spectral_bands=(420.0, 660.0, 40.0),
                       progress=False)
    assert res.stokes is not None and res.stokes.shape == (4, 6, 6, 7)
    np.testing.assert_array_equal(res.stokes[0], res.spectral)
    s0, s1, s2, s3 = (res.stokes[k].astype(np.float64) for k in range(4))
    rs, rp = _fresnel_s_p(theta, 1.5)
    # the bands' wavelength sampling is the noise (~1.5 % on an image mean); pixels span +-1 deg
    np.testing.assert_allclose(s0.mean(axis=(0, 1)), (rs + rp) / 2, rtol=0.05)
    assert np.all(s1 / s0 > 0.99)
    # off-axis rays see the plane of incidence tilted against the image's vertical by up to
    # ~1 deg: S2/S0 = sin(2 tilt), mirror-antisymmetric about the image's vertical centre line
    q = s2 / s0
    left, right = q[:, :3].mean(), q[:, 3:].mean()
    assert np.abs(q).max() < 0.035 and abs(left) > 3e-3 and left == pytest.approx(-right, abs=2e-3)
    assert np.all(np.hypot(s1, s2) / s0 > 0.995) and np.abs(s3).max() < 1e-6
    assert np.all(np.sqrt(s1 ** 2 + s2 ** 2 + s3 ** 2) <= s0 * (1 + 1e-5))
    # saved as S0..S3 channels (emissive: Stokes radiance), read back per component
    written = res.save(None, spectral_exr=tmp_path / "pol.exr")
    for k in range(4):
        back = cio.read_spectral_exr(written["spectral_exr"], component=f"S{k}")
        np.testing.assert_array_equal(back.image, res.stokes[k])
        np.testing.assert_allclose(back.wavelength_nm, np.arange(420.0, 661.0, 40.0))
    header = cio.read_exr(written["spectral_exr"]).header
    assert header["polarisationHandedness"] == "right" and "calidea.stokes_frame" in header


def test_unpolarized_render_saves_reflective_bands(brewster_scene, tmp_path):
    """Band means relative to unit emitters are reflection factors: T. channels; the outputs
    are checked before any is written."""
    from calidea_mi.files import OutputError
    from calidea_mi.render import render_scene
    path, theta = brewster_scene
    res = render_scene(path, spp=256, spectral_bands=(420.0, 660.0, 40.0), progress=False)
    assert res.stokes is None
    with pytest.raises(OutputError, match="png and path_exr are the same file"):
        res.save(tmp_path / "a.exr", png=tmp_path / "a.exr")
    assert list(tmp_path.iterdir()) == []
    written = res.save(tmp_path / "a.exr", spectral_exr=tmp_path / "bands.exr",
                       png=tmp_path / "a.png")
    bands = cio.read_spectral_exr(written["spectral_exr"])
    assert bands.component == "T" and np.array_equal(bands.image, res.spectral)
    rs, rp = _fresnel_s_p(theta, 1.5)
    np.testing.assert_allclose(bands.image.mean(axis=(0, 1)), (rs + rp) / 2, rtol=0.05)
    assert cio.read_exr(written["exr"]).header["chromaticities"][6:] == pytest.approx(
        (0.3127, 0.3290), abs=1e-7)
