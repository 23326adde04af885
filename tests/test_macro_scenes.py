"""The whole shield rendered with the macro-scale material (scenes/shield.xml): the colours the
images show against the BRDF table's own spectra for each pixel's directions."""
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import calidea_mi.color as cc
from calidea_mi.optics import Stack
from calidea_mi.render import render_scene
from conftest import mitsuba_variant

SCENES = Path(__file__).resolve().parents[1] / "scenes"
sys.path.insert(0, str(SCENES))
from make_shield import BANDS_MM  # noqa: E402

TOP = dict(view_polar_deg=0.0, view_azimuth_deg=0.0, light_polar_deg=30.0, light_azimuth_deg=90.0)
W, H = 64, 48


def _lamp_position(p):
    t, a = np.radians(p["light_polar_deg"]), np.radians(p["light_azimuth_deg"])
    d = 60.0
    return d * np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


def _geometry(params):
    """Per pixel centre: hit (bool), x [mm], in a band, local directions towards the camera and
    towards the lamp's centre, in the shading frame the BSDF sees."""
    with mitsuba_variant("llvm_ad_spectral") as mi:
        import calidea_mi  # noqa: F401
        scene = mi.load_file(str(SCENES / "shield.xml"), spp=1, width=W, height=H, **params)
        sensor = scene.sensors()[0]
        j, i = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
        pos = mi.Point2f(((i + 0.5) / W).ravel(), ((j + 0.5) / H).ravel())
        ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
        si = scene.ray_intersect(ray)
        p = np.array(si.p).T
        to_lamp = _lamp_position(params)[None, :] - p
        to_lamp /= np.linalg.norm(to_lamp, axis=1, keepdims=True)
        wi = np.array(si.to_local(-ray.d)).T
        wo = np.array(si.to_local(mi.Vector3f(*to_lamp.T.astype(np.float32)))).T
        valid = np.array(si.is_valid()) & (np.abs(p[:, 2]) < 10)
        is_lamp = np.linalg.norm(p - _lamp_position(params)[None, :], axis=1) < 2.0
    band = np.any([(p[:, 0] >= lo - 0.1) & (p[:, 0] <= hi + 0.1) for lo, hi in BANDS_MM], axis=0)
    shape = (H, W)
    return (valid & ~is_lamp).reshape(shape), band.reshape(shape), wi.reshape(H, W, 3), wo.reshape(H, W, 3)


def _table_spectrum(ds, wi, wo):
    """The table's tabulated lobe for one direction pair: the nearest incidence node (the
    incidence azimuth folded into [0, 45] by C4v, the outgoing one mapped alike), the outgoing bin."""
    from calidea_mi.multiscale.table import apply_fold, fold_azimuth
    ti = np.degrees(np.arccos(np.clip(wi[2], -1, 1)))
    pi_, po = np.degrees(np.arctan2(wi[1], wi[0])), np.degrees(np.arctan2(wo[1], wo[0]))
    pi_f, sign, shift = fold_azimuth(pi_)
    po_f = apply_fold(po, sign, shift)
    to = np.degrees(np.arccos(np.clip(wo[2], -1, 1)))
    b = ds.brdf.sel(theta_i_deg=ti, phi_i_deg=pi_f, method="nearest")
    return b.sel(theta_o_deg=to, phi_o_deg=po_f, method="nearest").values


@pytest.fixture(scope="module")
def top_view():
    params = dict(TOP, spp=32, width=W, height=H)
    r = render_scene("shield", params=params, progress=False)
    return r, _geometry(TOP)


def test_shield_highlight_is_the_delta_lobe_yellow_green_and_the_dips_are_bluer(top_view):
    """Top view, lamp 30 deg off the vertical. The dome pixel whose mirror direction points at
    the lamp (within 2 deg; 10 x brighter than the dome's median): its colour is the flat ground's delta lobe, R_stack at that pixel's local incidence
    (dominant wavelength within 8 nm of R_stack's, yellow-green: 515-575 nm); pixels away from
    the mirror direction (> 15 deg) show the table's tabulated lobe for their directions
    (median |dominant wavelength - the table's| < 12 nm), bluer than the highlight by > 20 nm.
    The black bands are darker than the iridescent dome."""
    r, (valid, band, wi, wo) = top_view
    ds = xr.load_dataset(SCENES / "shield_brdf.nc")
    stack = Stack.from_json(ds.attrs["stack_json"])
    wl = r.wavelength_nm
    spec = r.spectral.astype(np.float64)
    Y = cc.spectrum_to_XYZ(wl, spec)[..., 1]
    dome = valid & ~band & (wi[..., 2] > 0.2) & (wo[..., 2] > 0.2)
    mirror = wi * np.array([-1.0, -1.0, 1.0])
    off = np.degrees(np.arccos(np.clip(np.sum(mirror * wo, axis=-1), -1, 1)))
    iy, ix = np.unravel_index(np.argmin(np.where(dome, off, 180.0)), Y.shape)
    assert off[iy, ix] < 2.0 and Y[iy, ix] > 10 * np.median(Y[dome]), (off[iy, ix], Y[iy, ix])
    theta_local = np.degrees(np.arccos(wi[iy, ix, 2]))
    got = cc.dominant_wavelength(wl, spec[iy, ix])
    want = cc.dominant_wavelength(wl, stack.reflectance(wl, theta_local))
    assert not got.complementary and abs(got.wavelength_nm - want.wavelength_nm) < 8.0, (got, want, theta_local)
    assert 515.0 <= got.wavelength_nm <= 575.0, got

    away = dome & (off > 15.0) & (Y > np.percentile(Y[dome], 30))
    assert away.sum() >= 30, away.sum()
    diffs, doms = [], []
    twl = ds.wavelength_nm.values
    for y, x in zip(*np.nonzero(away)):
        d = cc.dominant_wavelength(wl, spec[y, x])
        p = cc.dominant_wavelength(twl, _table_spectrum(ds, wi[y, x], wo[y, x]))
        if d.complementary or p.complementary:
            continue
        diffs.append(abs(d.wavelength_nm - p.wavelength_nm))
        doms.append(d.wavelength_nm)
    assert len(diffs) >= 20 and np.median(diffs) < 12.0, (len(diffs), np.median(diffs))
    assert np.median(doms) < got.wavelength_nm - 20.0, (np.median(doms), got)
    assert np.median(Y[valid & band]) < 0.5 * np.median(Y[dome])


def test_shield_scene_states_three_viewpoints_and_rgb_matches_spectral():
    """The scene's header lists the viewpoints; the default (oblique) view rendered in an RGB
    variant (the plugin integrates the table's spectra per channel) has the colour of the
    spectral render converted by calidea_mi.color: the dome's mean linear sRGB agrees within
    5 % of its brightest channel (measured: 3 %)."""
    text = (SCENES / "shield.xml").read_text()
    for name in ("top", "oblique", "side"):
        assert f"    {name} " in text
    params = dict(spp=16, width=32, height=24)
    rgb = render_scene("shield", variant="llvm_ad_rgb", params=params, progress=False).rgb.astype(np.float64)
    spec = render_scene("shield", params=params, progress=False).rgb.astype(np.float64)
    assert rgb.shape == spec.shape == (24, 32, 3)
    # the lamp's few-pixel mirror image (sub-pixel, noisy at 16 spp) is left out: the dome's
    # pixels below the 95th percentile of luminance
    Y = spec.sum(axis=-1)
    m = (Y > 0) & (Y < np.percentile(Y[Y > 0], 95))
    assert m.sum() > 100
    a, b = rgb[m].mean(axis=0), spec[m].mean(axis=0)
    assert b.max() > 0 and np.all(np.abs(a - b) < 0.05 * b.max()), (a, b)
    assert b[2] > b[0]          # seen 40 deg off the vertical the dips' light is blue


def test_cli_shows_a_plugins_load_error_as_its_own_one_line(tmp_path, capsys):
    """`calidea render` of a scene whose dimpled_multilayer names a missing table: exit 2 and one
    stderr line ending with the plugin's message, without Mitsuba's traceback fragments."""
    from calidea_mi.cli import main
    scene = tmp_path / "bad.xml"
    scene.write_text('<scene version="3.0.0"><shape type="rectangle"><bsdf type="dimpled_multilayer">'
                     '<string name="filename" value="absent.nc"/></bsdf></shape><sensor type="perspective">'
                     '<film type="hdrfilm"><integer name="width" value="4"/><integer name="height" value="4"/>'
                     '</film></sensor></scene>')
    rc = main(["render", str(scene), "--out", str(tmp_path / "x.exr"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert err.endswith("dimpled_multilayer: parameter 'filename' 'absent.nc': no such file")
    assert "Traceback" not in err and "File " not in err and "PluginError" not in err
    assert not (tmp_path / "x.exr").exists()
