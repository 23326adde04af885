"""Rendering: the bundled scenes, calidea_mi.render, ``calidea render``, and the paper's
microscope picture (Sec. III A) measured on a render."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import calidea_mi as cm
import calidea_mi.color as cc
from calidea_mi import io
from calidea_mi.geometry import DimpleLattice
from calidea_mi.render import band_grid, render_scene, scene_defaults
from calidea_mi.scenes import SCENES_DIR
from conftest import mitsuba_variant

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted(p.stem for p in SCENES_DIR.glob("*.xml"))
EXPECTED_SCENES = {"microscope", "microscope_lateral45", "flat_multilayer", "shield_patch"}
LATTICE = DimpleLattice.paper()

#: ISCC-NBS hue names of the yellow-green family (Kelly & Judd's hue circle, yellow to green)
YELLOW_GREENS = {"greenish yellow", "yellow green", "yellowish green"}
#: ... and of the blue family (the brief allows bluish green)
BLUES = {"blue", "greenish blue", "purplish blue", "bluish green", "violet"}


def tiny(name: str, **extra) -> dict:
    """Small-image overrides for a scene (only the parameters it declares)."""
    d = scene_defaults(name)
    p = {k: v for k, v in dict(width=24, height=16).items() if k in d}
    p.update(extra)
    return p


# --------------------------------------------------------------------------------------------
# the scene files
# --------------------------------------------------------------------------------------------

def test_bundled_scenes_present():
    assert EXPECTED_SCENES <= set(SCENES)


@pytest.mark.parametrize("name", SCENES)
def test_scene_loads_with_mi_load_file(name):
    with mitsuba_variant("llvm_ad_spectral") as mi:
        path = SCENES_DIR / f"{name}.xml"
        scene = mi.load_file(str(path), spp=1, **tiny(name))
        assert len(scene.sensors()) == 1
        emitters = scene.emitters()
        assert len(emitters) >= 1
        bsdfs = [s.bsdf() for s in scene.shapes() if not s.is_emitter()]
        assert bsdfs and all("Multilayer" in str(b) for b in bsdfs)


@pytest.mark.parametrize("name", SCENES)
def test_scene_declares_its_parameters(name):
    d = scene_defaults(name)
    assert "spp" in d
    if name == "flat_multilayer":
        assert "incidence_deg" in d
    elif name == "probe":  # a radiancemeter: one ray, no image
        assert {"x_um", "y_um", "z_um", "incidence_deg", "azimuth_deg"} <= set(d)
    else:
        assert {"width", "height", "light_polar_deg"} <= set(d)


def test_scenes_load_in_a_fresh_interpreter_from_elsewhere(tmp_path):
    """`import calidea_mi` then a user's own mi.load_file on the shipped XML (meshes found next
    to it), from another working directory."""
    files = [str(SCENES_DIR / f"{n}.xml") for n in sorted(EXPECTED_SCENES)]
    code = ("import sys, mitsuba as mi; mi.set_variant('llvm_ad_spectral'); import calidea_mi\n"
            "for f in sys.argv[1:]:\n"
            "    s = mi.load_file(f)\n"
            "    print(f, len(s.shapes()))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code, *files], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == len(files)


def test_shipped_meshes_are_small_and_regenerate_identically(tmp_path):
    sys.path.insert(0, str(SCENES_DIR))
    try:
        import make_meshes
    finally:
        sys.path.remove(str(SCENES_DIR))
    assert make_meshes.main(["--out", str(tmp_path)]) == 0
    for name in make_meshes.MESHES:
        shipped = SCENES_DIR / name
        assert shipped.stat().st_size < 2_000_000
        assert shipped.read_bytes() == (tmp_path / name).read_bytes(), name


# --------------------------------------------------------------------------------------------
# the API
# --------------------------------------------------------------------------------------------

def test_band_grid():
    c, w = band_grid((400, 700, 10))
    assert len(c) == 31 and c[0] == 400 and c[-1] == 700 and np.all(w == 10)
    for bad in [(400, 700, 0), (700, 400, 10), (400, 705, 10), (355, 700, 10), (400, 830, 10), (400, 400, 10),
                (float("nan"), 700, 10)]:
        with pytest.raises(ValueError, match="spectral_bands"):
            band_grid(bad)
    with pytest.raises(TypeError, match="spectral_bands"):
        band_grid("400-700")


@pytest.mark.parametrize("call, match", [
    (lambda: render_scene("no_such_scene"), "no scene 'no_such_scene'"),
    (lambda: render_scene("microscope", params={"colour": 3}), "unknown scene parameter 'colour'"),
    (lambda: render_scene("microscope", params={"width": [3]}), r"params\['width'\]"),
    (lambda: render_scene("microscope", variant="cuda_nope"), "variant 'cuda_nope'"),
    (lambda: render_scene("microscope", variant="llvm_ad_rgb", spectral_bands=(400, 700, 10)),
     "needs a spectral variant"),
    (lambda: render_scene("microscope", spp=0), "spp must be"),
    (lambda: render_scene("microscope", spp=2 ** 32, progress=False), "spp must be <= 4294967295, got 4294967296"),
    (lambda: render_scene("microscope", seed=-1), "seed must be"),
    (lambda: render_scene("microscope", params={"width": "wide"}, progress=False),
     "Mitsuba could not load"),
    (lambda: render_scene("microscope", spp=1, params={"width": 4, "height": 4}, progress=False, polarized="no"),
     "polarized must be True or False, got 'no'"),    # read by its truth: rendered polarized
    (lambda: render_scene("microscope", spp=1, params={"width": 4, "height": 4}, progress="no"),
     "progress must be True or False, got 'no'"),
    # both crashed inside Dr.Jit
    (lambda: render_scene("microscope", spp=4, params={"width": 0, "height": 16}, progress=False),
     r"params width=0, height=16: the film is 0 x 16 pixels; width and height must be >= 1"),
    (lambda: render_scene("microscope", spp=4, params={"width": 10 ** 6, "height": 10 ** 6}, progress=False),
     r"params width=1000000, height=1000000: a film of 1000000 x 1000000 pixels .* more than the"),
    # a one-sample polarized pass crashed in Dr.Jit's loop recording (2 x 1 pixels, or spp 2, render)
    (lambda: render_scene("microscope", spp=1, params={"width": 1, "height": 1}, polarized=True, progress=False),
     r"a polarized render of 1 x 1 pixels at spp=1 is one sample a pass"),
    # both rendered a black image without a word (a light of no area; a sensor of no width)
    (lambda: render_scene("microscope", spp=1, params={"width": 4, "height": 4, "light_radius_um": 0},
                          progress=False), r"the light on shape 'light' has an area of 0: it emits nothing "
                                           r"\(params: width=4, height=4, light_radius_um=0, spp=1\)"),
    (lambda: render_scene("microscope", spp=1, params={"width": 4, "height": 4, "half_width_um": 0},
                          progress=False), r"the sensor's to_world collapses the view .*half_width_um=0"),
    # a plugin's own refusal names the scene parameter the caller set (the plugin's key is internal)
    (lambda: render_scene("microscope", spp=1, params={"width": 4, "height": 4, "layer_thickness_nm": -3},
                          progress=False), r"layer_0_thickness_nm.*got -3.0 \(params: .*layer_thickness_nm=-3, spp=1\)"),
])
def test_render_scene_errors_name_the_parameter(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()


def test_a_render_that_no_light_reached_says_so():
    """A light placed below the sample (facing away): Mitsuba renders zeros; the render warns,
    naming the parameters, and a lit render does not warn."""
    import warnings
    with pytest.warns(UserWarning, match=r"every pixel is black.*light_distance_um=-100000"):
        dark = render_scene("microscope", spp=1, params={"width": 4, "height": 4, "light_distance_um": -100000},
                            progress=False)
    assert not np.any(dark.rgb)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lit = render_scene("microscope", spp=1, params={"width": 4, "height": 4}, progress=False)
    assert np.all(np.isfinite(lit.rgb)) and np.any(lit.rgb > 0)


def test_spectral_render_matches_mitsuba_rgb_variant_on_single_reflections():
    """Independent check of the band -> sRGB path: in llvm_ad_rgb the plugin integrates R over
    each channel with D65 x the sRGB matching functions, which for one reflection (the ground
    and the dip's centre) is what spectrum_to_srgb of the band means gives."""
    params = dict(width=48, height=48, half_width_um=100)
    spec = render_scene("microscope", spp=16, params=params, progress=False)
    rgb = render_scene("microscope", spp=4, params=params, variant="llvm_ad_rgb", progress=False)
    assert spec.spectral is not None and rgb.spectral is None
    rho = _rho_um(48, 100.0)
    ground = rho > 52
    a, b = spec.rgb[ground].mean(0), rgb.rgb[ground].mean(0)
    np.testing.assert_allclose(a, b, atol=0.01 * float(np.abs(b).max()) + 2e-3)


def test_passes_merge_and_progress_shows(monkeypatch, capfd):
    import calidea_mi.render as cr
    one = render_scene("microscope", spp=8, params=tiny("microscope"), progress=False)
    monkeypatch.setattr(cr, "PASS_PATHS", 24 * 16 * 2)  # 2 spp per pass -> 4 passes
    four = render_scene("microscope", spp=8, params=tiny("microscope"), progress=True)
    assert one.metadata["passes"] == 1 and four.metadata["passes"] == 4
    assert four.metadata["spp"] == 8
    out = capfd.readouterr().out
    assert "Rendering microscope [" in out and "ETA" in out
    # same estimator, other samples: the image means agree to noise
    assert abs(float(one.rgb[..., 1].mean()) - float(four.rgb[..., 1].mean())) < 0.05


def test_a_rounding_sampler_says_so_once_and_the_render_reports_what_it_took(monkeypatch, capfd):
    """flat_multilayer.xml's ldsampler takes square powers of two: asked for 10 spp it takes 16.
    Mitsuba said so in two coloured log lines while the render reported 10; now one warning,
    the metadata's spp is the 16 rendered, and every pass is a count the sampler takes (4 passes
    of 4 when a pass holds at most 5)."""
    import calidea_mi.render as cr
    with pytest.warns(UserWarning, match=r"sampler \(ldsampler\) takes 16 samples per pixel, not the 10 asked"):
        r = render_scene("flat_multilayer", spp=10, progress=False)
    assert r.metadata["spp"] == 16 and r.metadata["passes"] == 1
    assert "LowDiscrepancySampler" not in capfd.readouterr().err
    monkeypatch.setattr(cr, "PASS_PATHS", 5)
    with pytest.warns(UserWarning, match="takes 16"):
        split = render_scene("flat_multilayer", spp=10, progress=False)
    assert split.metadata["spp"] == 16 and split.metadata["passes"] == 4
    assert "LowDiscrepancySampler" not in capfd.readouterr().err
    with pytest.warns(UserWarning, match="takes 64 samples per pixel, not the 17"):     # -D spp=17 alike
        assert render_scene("flat_multilayer", params={"spp": "17"}, progress=False).metadata["spp"] == 64
    assert "LowDiscrepancySampler" not in capfd.readouterr().err
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert render_scene("flat_multilayer", spp=64, progress=False).metadata["spp"] == 64


def test_polarized_variant_renders():
    r = render_scene("microscope", spp=8, polarized=True, params=dict(width=32, height=32,
                                                                      half_width_um=100),
                     progress=False)
    assert r.metadata["variant"] == "llvm_ad_spectral_polarized"
    assert np.all(np.isfinite(r.rgb)) and r.spectral.shape == (32, 32, 41)
    ground = _rho_um(32, 100.0) > 52
    assert r.rgb[ground][:, 1].mean() > 0.2     # near-normal: s = p, the bright green-yellow


@pytest.mark.parametrize("incidence", [3.0, 15.0, 45.0])
def test_flat_multilayer_scene_gives_the_reciprocal_engine_numbers(incidence):
    """flat_multilayer.xml is calidea_mi.spectrometer.reciprocal's setup as a file (at 3 deg
    the beam crosses the detector, which had blocked it: a black image)."""
    from calidea_mi.spectrometer import SpectralBins
    spp = 1 << 16
    r = render_scene("flat_multilayer", spp=spp, params={"incidence_deg": incidence},
                     progress=False)
    assert r.spectral.shape == (1, 1, 80)
    np.testing.assert_allclose(r.wavelength_nm, 382.5 + 5 * np.arange(80))
    np.testing.assert_allclose(r.band_width_nm, 5.0)
    ours = r.spectral[0, 0].astype(float)
    wl, theirs = cm.flat_spectrum(cm.Stack.paper(), incidence, spp=spp)
    tmm = SpectralBins.uniform(380, 780, 5).average(
        lambda w: cm.Stack.paper().reflectance(w, incidence))
    np.testing.assert_allclose(wl, r.wavelength_nm)
    assert np.abs(ours - theirs).max() < 2e-3
    assert np.abs(ours - tmm).max() < 2e-3


# --------------------------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------------------------

def test_cli_render_writes_exr_spectral_exr_and_png(tmp_path):
    import matplotlib.image
    from calidea_mi.cli import main
    exr, sexr, png = tmp_path / "img.exr", tmp_path / "bands.exr", tmp_path / "img.png"
    rc = main(["render", str(SCENES_DIR / "microscope.xml"), "--spp", "4", "--out", str(exr),
               "--spectral-exr", str(sexr), "--png", str(png), "--bands", "400", "700", "10",
               "--param", "width=32", "--param", "height=24", "--param", "half_width_um=100",
               "--quiet"])
    assert rc == 0
    img = io.read_exr(exr)
    assert set(img.channel_names) == {"R", "G", "B"}
    assert all(img.arrays[c].dtype == np.float32 and img.arrays[c].shape == (24, 32) for c in "RGB")
    assert img.header["calidea.variant"] == "llvm_ad_spectral"
    assert int(img.header["calidea.spp"]) == 4
    assert [c.pixel_type for c in io.list_channels(exr)] == ["FLOAT"] * 3

    sp = io.read_spectral_exr(sexr)
    assert sp.component == "T" and sp.image.shape == (24, 32, 31)  # reflection factors
    np.testing.assert_allclose(sp.wavelength_nm, np.arange(400, 701, 10.0))
    assert sp.image.dtype == np.float32
    # the bands integrate (through calidea_mi.color) to the sRGB EXR
    rgb = cc.spectrum_to_srgb(sp.wavelength_nm, sp.image.astype(np.float64))
    np.testing.assert_allclose(rgb, img.rgb(), atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(sp.rgb, img.rgb())

    pix = matplotlib.image.imread(str(png))
    assert pix.shape[:2] == (24, 32)

    from calidea_mi.commands.info import describe
    text = describe(sexr, stats=False)
    assert "spectral: 31 bands (T), 400 .. 700 nm" in text


@pytest.mark.parametrize("argv, message", [
    (["--out", "x.exr", "--param", "width"], "--param expects KEY=VALUE"),
    (["--out", "x.exr", "--param", "nosuch=1"], "unknown scene parameter 'nosuch'"),
    (["--out", "x.exr", "--bands", "400", "700", "0"], "--bands must have finite start <= stop and step > 0"),
    # said "wavelength_nm must be a 1-D array of at least 2 wavelengths" after rendering the image
    (["--out", "x.exr", "--bands", "400", "400", "10"], "--bands [400.0, 400.0, 10.0] give one band; at least 2"),
    # said "spectral_bands=[400.0, 700.0, 10.0] needs a spectral variant"
    (["--out", "x.exr", "-m", "llvm_ad_rgb", "--bands", "400", "700", "10"],
     "--bands 400.0 700.0 10.0 needs a spectral variant"),
    ([], "nothing to write"),
])
def test_cli_render_errors(tmp_path, capsys, argv, message):
    from calidea_mi.cli import main
    argv = [str(tmp_path / a) if a.endswith(".exr") else a for a in argv]
    rc = main(["render", "microscope", "--quiet", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.exr").exists()


def test_cli_lists_scene_parameters(capsys):
    from calidea_mi.cli import main
    assert main(["render", "microscope", "--list-params"]) == 0
    out = capsys.readouterr().out
    assert "light_polar_deg = 3" in out and "spp = 64" in out


# --------------------------------------------------------------------------------------------
# THE ACCEPTANCE TEST: the paper's microscope picture (Sec. III A)
# --------------------------------------------------------------------------------------------

def _rho_um(n: int, half_width_um: float) -> np.ndarray:
    """Distance [um] of each pixel centre of an n x n orthographic view of half-width
    ``half_width_um`` centred on a dip to the nearest dip centre (the lattice nodes).

    The orthographic camera maps the film's [-1, 1] to [-half_width, half_width] along x and y;
    the masks are radial about lattice nodes, so they do not depend on the image's flips.
    """
    a = LATTICE.period_um
    px = 2.0 * half_width_um / n
    c = (np.arange(n) + 0.5) * px - half_width_um
    X, Y = np.meshgrid(c, c)
    return np.hypot(X - a * np.round(X / a), Y - a * np.round(Y / a))


@pytest.fixture(scope="module")
def microscope_render():
    n, hw = 160, 100.0          # 1.25 um pixels over 1.5 cells, centred on a dip
    r = render_scene("microscope", spp=64, params=dict(width=n, height=n, half_width_um=hw),
                     progress=False)
    return r, _rho_um(n, hw)


def _measure(r, mask):
    s = r.spectral[mask].astype(np.float64).mean(axis=0)
    wl = r.wavelength_nm
    return s, cc.spectrum_to_XYZ(wl, s)[1], cc.dominant_wavelength(wl, s)


def test_microscope_near_normal_dark_disks_yellow_spot_blue_ring(microscope_render):
    """Near-normal light: yellow(-green) ground, dark disks with a yellow(-green) central spot
    and an annular cloud of blue light (paper, Sec. III A)."""
    r, rho = microscope_render
    wl = r.wavelength_nm
    R = LATTICE.radius_um
    regions = {
        "centre": rho < 2.5,                      # the spot: R sin(delta / 2) ~ 3.8 um
        "annulus": (rho > 8) & (rho < 40),        # between the spot and the rim
        "ground": rho > R + 6,                    # the flat part between the dips
        "disk": rho < R,
    }
    m = {k: _measure(r, mask) for k, mask in regions.items()}
    for k, mask in regions.items():
        assert mask.sum() >= 10, k
    Y = {k: v[1] for k, v in m.items()}

    # the scene's mirror has the insect's 95-nm layers (SEM, Sec. IV): the paper's names,
    # "yellow green" (measured peak ~560 nm) for the spot and the ground
    for k in ("centre", "ground"):
        s, y, dom = m[k]
        assert not dom.complementary and 550.0 <= dom.wavelength_nm <= 575.0, (k, dom)
        name = cc.iscc_nbs_name(wl, np.clip(s, 0, None))
        assert name.hue_name == "yellow green", (k, str(name))
    assert Y["centre"] > 0.5 * Y["ground"]        # the spot is as bright as the ground

    s, y, dom = m["annulus"]
    assert not dom.complementary and dom.wavelength_nm < 505.0, dom
    # its hue, named at a lightness where ISCC-NBS has hues (the mean is nearly black)
    name = cc.iscc_nbs_name(wl, np.clip(s, 0, None) * (0.1 / y))
    assert name.hue_name in BLUES, str(name)
    assert Y["annulus"] < 0.1 * Y["ground"]      # darker than the ground
    assert Y["disk"] < 0.1 * Y["ground"]         # the dark disk

    # the blue light is the double reflection at 45 deg: brightest ring at rho = R / sqrt(2)
    XYZ = cc.spectrum_to_XYZ(wl, r.spectral.astype(np.float64))
    edges = np.arange(8.0, 43.0, 1.0)
    profile = [XYZ[..., 1][(rho >= lo) & (rho < lo + 1)].mean() for lo in edges]
    peak = edges[int(np.argmax(profile))] + 0.5
    assert abs(peak - R / np.sqrt(2)) < 3.0, (peak, R / np.sqrt(2))
