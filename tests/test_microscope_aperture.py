"""The ``telecentric`` sensor (a microscope objective with a numerical aperture) and what its
aperture does to the microscope pictures (paper, Sec. III A, Fig. 3)."""
import numpy as np
import pytest

import calidea_mi.color as cc
from calidea_mi.geometry import DimpleLattice
from calidea_mi.render import render_scene
from conftest import mitsuba_variant

LATTICE = DimpleLattice.paper()


def _sensor(mi, kind, **kw):
    T = mi.ScalarTransform4f
    return mi.load_dict({"type": kind, "near_clip": 1.0, **kw,
                         "to_world": T().look_at(origin=[0, 0, 500], target=[0, 0, 0], up=[0, 1, 0]) @ T().scale([200, 200, 1]),
                         "film": {"type": "hdrfilm", "width": 64, "height": 48}})


def _samples(mi, n, seed=1):
    rng = np.random.default_rng(seed)
    return [mi.Point2f(*rng.random((2, n))) for _ in range(2)]


def test_zero_aperture_is_mitsubas_orthographic_camera():
    with mitsuba_variant("llvm_ad_spectral") as mi:
        s2, s3 = _samples(mi, 64)
        r1, w1 = _sensor(mi, "orthographic").sample_ray(0.0, 0.4, s2, s3)
        r2, w2 = _sensor(mi, "telecentric").sample_ray(0.0, 0.4, s2, s3)
        for a, b in ((r1.o, r2.o), (r1.d, r2.d), (r1.wavelengths, r2.wavelengths), (w1, w2)):
            np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-6, atol=1e-4)


def test_a_cropped_film_sees_its_window_as_the_orthographic_camera_does():
    """A tester's find: with a crop window the telecentric sensor squeezed the whole field into
    it (the full image downsampled) where Mitsuba's orthographic sensor shows the window's part
    of the field. Both now give the same rays for a cropped film."""
    crop = {"crop_offset_x": 8, "crop_offset_y": 4, "crop_width": 16, "crop_height": 12}
    with mitsuba_variant("llvm_ad_spectral") as mi:
        s2, s3 = _samples(mi, 64)
        def cropped(kind):
            T = mi.ScalarTransform4f
            return mi.load_dict({"type": kind, "near_clip": 1.0, "film": {"type": "hdrfilm", "width": 64, "height": 48,
                                                                          **crop},
                                 "to_world": T().look_at(origin=[0, 0, 500], target=[0, 0, 0], up=[0, 1, 0])
                                 @ T().scale([200, 200, 1])})
        r1, _ = cropped("orthographic").sample_ray(0.0, 0.4, s2, s3)
        r2, _ = cropped("telecentric").sample_ray(0.0, 0.4, s2, s3)
        np.testing.assert_allclose(np.array(r1.o)[:2], np.array(r2.o)[:2], atol=1e-3)
        full, _ = _sensor(mi, "telecentric").sample_ray(0.0, 0.4, s2, s3)
        assert np.max(np.abs(np.array(full.o)[:2] - np.array(r2.o)[:2])) > 10.0       # (not the whole field)


def test_rays_cross_the_focal_plane_on_the_chief_ray_and_fill_the_pupil():
    """Every ray of a pixel position passes through that position's focal-plane point; the
    directions lie within asin(NA) and fill the pupil uniformly: E[sin^2 theta] = NA^2 / 2,
    the azimuths' mean resultant ~ 0."""
    na = 0.4
    with mitsuba_variant("llvm_ad_spectral") as mi:
        n = 20000
        s2 = mi.Point2f(np.full(n, 0.3), np.full(n, 0.7))
        s3 = _samples(mi, n)[1]
        ray, _ = _sensor(mi, "telecentric", numerical_aperture=na, focus_distance=500.0).sample_ray(0.0, 0.4, s2, s3)
        o, d = np.array(ray.o), np.array(ray.d)
        t = -o[2] / d[2]
        hit = o + d * t[None, :]
        chief, _ = _sensor(mi, "orthographic").sample_ray(0.0, 0.4, mi.Point2f(0.3, 0.7), mi.Point2f(0.5, 0.5))
        target = np.array(chief.o)[:, 0] + np.array(chief.d)[:, 0] * 499.0
        np.testing.assert_allclose(hit[:2], np.broadcast_to(target[:2, None], (2, n)), atol=1e-2)
        sin2 = d[0] ** 2 + d[1] ** 2
        assert sin2.max() <= na ** 2 * (1 + 1e-5)
        assert sin2.mean() == pytest.approx(na ** 2 / 2, rel=4 * np.sqrt(1 / 3 / n) * 2)
        assert abs(np.mean(d[0] + 1j * d[1])) < 5 * na / np.sqrt(2 * n)


def test_bad_aperture_is_refused_by_name():
    with mitsuba_variant("llvm_ad_spectral") as mi:
        with pytest.raises(Exception, match=r"telecentric: parameter 'numerical_aperture' must be a number in \[0, 1\), got 1.2"):
            _sensor(mi, "telecentric", numerical_aperture=1.2)
        with pytest.raises(Exception, match=r"telecentric: parameter 'far_clip' must be > near_clip \(1\), got 1"):
            _sensor(mi, "telecentric", far_clip=1.0)          # (near_clip 1: a black image, loaded)


# -------------------------------------------------------------------------------- pictures
def _rho_um(n, half_width_um):
    a = LATTICE.period_um
    c = (np.arange(n) + 0.5) * (2.0 * half_width_um / n) - half_width_um
    X, Y = np.meshgrid(c, c)
    return np.hypot(X - a * np.round(X / a), Y - a * np.round(Y / a))


def _ring_width_um(r, rho):
    """The blue ring's radial spread: the standard deviation of rho weighted by luminance Y
    over 22 < rho < 37 um (around R / sqrt(2) = 31 um, short of the violet three-bounce ring at
    ~38 um), its mean, and the dominant wavelength there."""
    wl = r.wavelength_nm
    Y = cc.spectrum_to_XYZ(wl, r.spectral.astype(np.float64))[..., 1]
    m = (rho > 22) & (rho < 37)
    w = Y[m]
    mean = np.sum(w * rho[m]) / w.sum()
    dom = cc.dominant_wavelength(wl, r.spectral[m].astype(np.float64).mean(axis=0))
    return float(np.sqrt(np.sum(w * (rho[m] - mean) ** 2) / w.sum())), mean, dom


def test_near_normal_ring_becomes_an_annular_cloud_with_the_aperture():
    """microscope.xml lit through the objective (the light's angular radius delta = asin(NA)):
    the double-reflection ring at R / sqrt(2) is thin through a nearly closed aperture and spreads
    into the paper's "annular cloud" as the NA grows (its radial width ~ R cos 45 / 4 x the
    combined angular spread, Eq. 4 differentiated); it stays at R / sqrt(2) and stays blue."""
    n, hw = 96, 48.0
    rho = _rho_um(n, hw)
    widths = {}
    for delta_deg, na in ((5.0, 0.0), (10.0, np.sin(np.radians(10.0))), (20.0, np.sin(np.radians(20.0)))):
        params = dict(width=n, height=n, half_width_um=hw, numerical_aperture=float(na),
                      light_radius_um=float(1e5 * np.tan(np.radians(delta_deg))))
        r = render_scene("microscope", spp=8, params=params, progress=False)
        widths[na], mean, dom = _ring_width_um(r, rho)
        assert abs(mean - LATTICE.radius_um / np.sqrt(2)) < 3.0, (na, mean)
        assert not dom.complementary and dom.wavelength_nm < 505.0, (na, dom)
    w = list(widths.values())
    assert w[0] * 1.25 < w[1] and w[1] * 1.25 < w[2], widths


def test_lateral_light_with_the_aperture_and_the_bumpy_cuticle_shows_fig3():
    """microscope_lateral45.xml with its NA 0.3 objective on the corrugated, jittered patch
    (mesh=shield_7x5.ply): the paper's Fig. 3 as described: a yellow(-green) spot at the dip
    centre, bluer light over the rest of the disk, and a yellow(-green) ground, brighter than the
    disk's blue (the bumps tilt facets towards the objective)."""
    n, hw = 96, 100.0
    r = render_scene("microscope_lateral45", spp=8, params=dict(width=n, height=n, half_width_um=hw,
                                                               mesh="shield_7x5.ply"), progress=False)
    rho = _rho_um(n, hw)
    wl = r.wavelength_nm
    spec = r.spectral.astype(np.float64)
    out = {}
    for name, m in (("centre", rho < 10), ("disk", (rho > 22) & (rho < 40)), ("ground", rho > 52)):
        s = spec[m].mean(axis=0)
        out[name] = (cc.dominant_wavelength(wl, s), cc.spectrum_to_XYZ(wl, s)[1])
    for name in ("centre", "ground"):
        dom = out[name][0]
        assert not dom.complementary and 540.0 <= dom.wavelength_nm <= 580.0, (name, dom)
    disk = out["disk"][0]
    assert not disk.complementary and disk.wavelength_nm < out["centre"][0].wavelength_nm - 30.0, out
    assert out["ground"][1] > 2 * out["disk"][1], out
