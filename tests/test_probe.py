"""The radiance-meter point probe against the optics core along closed-form specular paths.

The expected values come from the hemisphere's geometry, traced here with NumPy (sphere of
radius R = 44 um centred at the origin, normals towards the centre), and Stack.reflectance.
Agreement tests use a fine one-cell mesh (20000 triangles, exact smooth normals): on the
shipped 5 x 5 mesh (2000 triangles per cell) the flat facets displace the hit points by ~0.1 um,
which tilts the normal by ~0.1 deg, visible at a steep band edge (test_shipped_mesh_...).
"""
from __future__ import annotations

import numpy as np
import pytest

from calidea_mi.optics import Stack
from calidea_mi.spectrometer import SpectralBins
from calidea_mi.spectrometer.probe import probe, probe_ray

R_UM = 44.0
STACK = Stack.paper()
BINS = SpectralBins.uniform(400.0, 720.0, 20.0)
SPP, BATCHES = 2 ** 15, 8


@pytest.fixture(scope="module")
def fine_cell():
    """Mitsuba shapes of one cell of the paper's lattice, 20000 triangles, smooth normals."""
    import mitsuba as mi
    import calidea_mi  # noqa: F401
    from calidea_mi.geometry import DimpleLattice, build_mesh, to_mitsuba
    from calidea_mi.scenes import multilayer_bsdf
    mi.set_variant("llvm_ad_spectral")
    mesh = build_mesh(DimpleLattice.paper(cells=(1, 1)), triangles_per_cell=20000, smooth_normals=True)

    def shapes(variant="llvm_ad_spectral"):
        mi.set_variant(variant)
        return {"cell": to_mitsuba(mesh, name="cell", bsdf=multilayer_bsdf(STACK, transmission=False,
                                                                           method="exact"))}
    return shapes


def assert_within_noise(result, expected):
    """Each band within 5 standard errors (8 batches) and the spectrum's mean square z below 3."""
    z = (result.values - expected) / np.maximum(result.stderr, 1e-6)
    assert np.max(np.abs(z)) < 5.0, np.round(z, 2)
    assert np.mean(z ** 2) < 3.0, np.round(z, 2)


def sphere_path(point_xy, direction):
    """Reflections of a ray aimed at ``point_xy`` inside the hemisphere: list of (incidence_deg,
    normal) until the ray leaves through the opening (z = 0)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    x, y = point_xy
    # the ray enters through the opening at (x, y, 0), inside the sphere: its first hit is the
    # sphere's far intersection
    p = np.array([x, y, 0.0])
    p = p + _sphere_exit(p, d) * d
    hits = []
    for _ in range(10):
        if p[2] >= 0:
            break
        n = -p / R_UM                      # towards the centre: out of the cuticle
        cos_i = -np.dot(d, n)
        hits.append((np.degrees(np.arccos(np.clip(cos_i, -1, 1))), n))
        d = d + 2 * cos_i * n
        t = _sphere_exit(p, d)
        q = p + t * d
        if q[2] >= 0:                       # leaves through the opening first
            break
        p = q
    return hits, d


def _sphere_exit(p, d):
    """The far intersection t > 0 of p + t d with the sphere |x| = R (p inside or outside)."""
    b = np.dot(p, d)
    c = np.dot(p, p) - R_UM ** 2
    return -b + np.sqrt(b * b - c)


def expected_path(hits, polarization="unpolarized"):
    if polarization == "unpolarized":
        return BINS.average(lambda wl: np.prod([STACK.reflectance(wl, a) for a, _ in hits], axis=0))
    rs = BINS.average(lambda wl: np.prod([STACK.reflectance(wl, a, "s") for a, _ in hits], axis=0))
    rp = BINS.average(lambda wl: np.prod([STACK.reflectance(wl, a, "p") for a, _ in hits], axis=0))
    return 0.5 * (rs + rp)


# ---------------------------------------------------------------- geometry of the test oracle
def test_oracle_paths_are_the_papers():
    hits, out = sphere_path((10.0, 0.0), (0, 0, -1))
    assert len(hits) == 1 and hits[0][0] == pytest.approx(np.degrees(np.arcsin(10 / 44)))
    hits, out = sphere_path((R_UM / np.sqrt(2), 0.0), (0, 0, -1))
    assert [round(a, 9) for a, _ in hits] == [45.0, 45.0] and out == pytest.approx([0, 0, 1])


# ---------------------------------------------------------------- agreement
def test_flat_ground_equals_the_flat_stack(fine_cell):
    r = probe(60.0, 60.0, 15.0, 30.0, sample=fine_cell(), z_um=0.0, bins=BINS, spp=SPP, batches=BATCHES,
              polarization="average")
    assert_within_noise(r, BINS.average(lambda wl: STACK.reflectance(wl, 15.0)))


def test_flat_sample_by_name_and_its_flat_column():
    r = probe(5.0, -3.0, 30.0, 120.0, sample="flat", bins=BINS, spp=SPP, batches=BATCHES)
    expected = BINS.average(lambda wl: STACK.reflectance(wl, 30.0))
    assert r.meta["z_um"] == 0.0
    np.testing.assert_allclose(r.flat, expected, rtol=1e-12)
    assert_within_noise(r, expected)


@pytest.mark.parametrize("xy, incidence_deg", [((10.0, 0.0), 0.0), ((0.0, 0.0), 10.0), ((-6.0, 8.0), 0.0)])
def test_dip_bottom_equals_r_at_the_local_incidence(fine_cell, xy, incidence_deg):
    x, y = xy
    z = -np.sqrt(R_UM ** 2 - x * x - y * y)
    origin, direction = probe_ray(x, y, z, incidence_deg)
    hits, _ = sphere_path(_crossing_z0(origin, direction), direction)
    assert len(hits) == 1
    r = probe(x, y, incidence_deg, sample=fine_cell(), z_um=z, bins=BINS, spp=SPP, batches=BATCHES,
              polarization="average")
    assert_within_noise(r, expected_path(hits))
    # a different angle is distinguishable: the test can fail
    assert np.max(np.abs(r.values - BINS.average(lambda wl: STACK.reflectance(wl, hits[0][0] + 5)))) > 0.05


def _crossing_z0(origin, direction):
    t = -origin[2] / direction[2]
    return (origin + t * direction)[:2]


def test_ring_ray_reflects_twice_and_gives_the_product(fine_cell):
    """At rho = R / sqrt(2) a vertical ray reflects twice at 45 deg (paper, Eq. 4, theta = 0):
    the paper's polarization-free model gives the product of the unpolarized R."""
    rho, phi = R_UM / np.sqrt(2), 0.5
    x, y = rho * np.cos(phi), rho * np.sin(phi)
    hits, out = sphere_path((x, y), (0, 0, -1))
    assert len(hits) == 2
    r = probe(x, y, 0.0, sample=fine_cell(), z_um=-rho, bins=BINS, spp=SPP, batches=BATCHES, components=True,
              polarization="average")
    expected = expected_path(hits)
    assert_within_noise(r, expected)
    assert np.max(r.components["two_bounce"]) > 0.2 and np.max(np.abs(r.components["one_bounce"])) == 0
    # not one reflection at 45 deg, and not a reflection at 0 deg
    assert np.max(np.abs(r.values - BINS.average(lambda wl: STACK.reflectance(wl, 45.0)))) > 0.1


def test_ring_ray_polarized_keeps_s_and_p_apart(fine_cell):
    """Both reflections share the meridian plane: s stays s, so the unpolarized light gives
    (Rs1 Rs2 + Rp1 Rp2) / 2, not the product of the averages (larger by ~25 % at the peak).
    That is the probe's default (a tester found the default had been the s/p average, 200
    standard errors low at the blue sideband)."""
    rho = R_UM / np.sqrt(2)
    hits, _ = sphere_path((0.0, rho), (0, 0, -1))
    r = probe(0.0, rho, 0.0, sample=fine_cell("llvm_ad_spectral_polarized"), z_um=-rho, bins=BINS, spp=SPP,
              batches=BATCHES)
    assert r.meta["variant"] == "llvm_ad_spectral_polarized"
    assert_within_noise(r, expected_path(hits, "stokes"))
    unpolarized = expected_path(hits)
    assert np.max(r.values - unpolarized) > 20 * np.max(r.stderr)


@pytest.mark.parametrize("variant, polarization", [("llvm_ad_spectral", "average"),
                                                   ("llvm_ad_spectral_polarized", "stokes")])
def test_probe_equals_the_forward_engine_with_a_pencil_beam(fine_cell, variant, polarization):
    """The forward engine (the paper's method) with a 0.05-um beam aimed at the ring point: every
    ray follows the probe's path backwards (reciprocity), so both give the same spectrum."""
    from calidea_mi.geometry import DimpleLattice
    from calidea_mi.spectrometer import Detector, ForwardEngine, ForwardSample, Source
    rho = R_UM / np.sqrt(2)
    point = (rho * np.cos(2.0), rho * np.sin(2.0), -rho)
    r = probe(*point[:2], 0.0, sample=fine_cell(variant), z_um=point[2], bins=BINS, spp=SPP,
              batches=BATCHES, variant=variant, polarization=polarization)
    sample = ForwardSample.from_lattice(DimpleLattice.paper(cells=(1, 1)), STACK, triangles_per_cell=20000,
                                        smooth_normals=True)
    source = Source(incidence_deg=0.0, azimuth_deg=0.0, radius_um=0.05, target_um=point)
    engine = ForwardEngine(sample, source, Detector(bins=BINS), polarization=polarization,
                           wavelengths_per_bin=16)
    forward = engine.run(rays=2 ** 10, batches=2)
    assert np.max(forward.components["two_bounce"]) > 0.2
    assert_within_noise(r, forward.values)


def test_oblique_ring_ray_on_the_lateral_side(fine_cell):
    """A ray at 20 deg into the far side of the dip: the path (number of reflections, angles)
    comes from the sphere oracle, whatever it is."""
    x, y, inc = -25.0, 5.0, 20.0
    z = -np.sqrt(R_UM ** 2 - x * x - y * y)
    origin, direction = probe_ray(x, y, z, inc)
    hits, out = sphere_path(_crossing_z0(origin, direction), direction)
    assert len(hits) >= 1 and out[2] > 0
    r = probe(x, y, inc, sample=fine_cell(), z_um=z, bins=BINS, spp=SPP, batches=BATCHES, polarization="average")
    assert_within_noise(r, expected_path(hits))


# ---------------------------------------------------------------- XML and the shipped mesh
def test_xml_scene_equals_the_api_on_the_shipped_mesh():
    import mitsuba as mi
    import calidea_mi  # noqa: F401
    from calidea_mi.scenes import scene_path
    mi.set_variant("llvm_ad_spectral")
    bins10 = SpectralBins.uniform(380.0, 780.0, 10.0)
    rho = R_UM / np.sqrt(2)
    scene = mi.load_file(str(scene_path("probe")), x_um=rho, z_um=-rho)
    runs = np.array([np.asarray(mi.render(scene, seed=s)).reshape(-1) / 10.0 for s in range(4)])
    xml = runs.mean(axis=0)
    xml_err = runs.std(axis=0, ddof=1) / 2
    api = probe(rho, 0.0, 0.0, bins=bins10, spp=2 ** 16, batches=4, seed=5, polarization="average")
    assert api.meta["z_um"] == pytest.approx(-rho)
    z = (xml - api.values) / np.maximum(np.hypot(xml_err, api.stderr), 1e-6)
    assert np.max(np.abs(z)) < 5.0
    # the shipped mesh (2000 triangles per cell) is within 0.01 of the exact hemisphere
    hits, _ = sphere_path((rho, 0.0), (0, 0, -1))
    exact = bins10.average(lambda wl: STACK.reflectance(wl, 45.0) ** 2)
    assert len(hits) == 2 and np.max(np.abs(xml - exact)) < 0.01


def test_xml_flat_ground_default_parameters():
    import mitsuba as mi
    import calidea_mi  # noqa: F401
    from calidea_mi.scenes import scene_path
    mi.set_variant("llvm_ad_spectral")
    scene = mi.load_file(str(scene_path("probe")), x_um=60, y_um=60, z_um=0, incidence_deg=15, azimuth_deg=30)
    values = np.asarray(mi.render(scene)).reshape(-1) / 10.0
    expected = SpectralBins.uniform(380.0, 780.0, 10.0).average(lambda wl: STACK.reflectance(wl, 15.0))
    assert np.max(np.abs(values - expected)) < 0.02          # one render: ~1e-2 noise at the peak
    assert np.argmax(values) == np.argmax(expected)


# ---------------------------------------------------------------- input checks
@pytest.mark.parametrize("kwargs, match", [
    (dict(incidence_deg=90.0), "incidence_deg must be <= 89"),
    (dict(incidence_deg=float("nan")), "incidence_deg"),
    (dict(sample="sphere"), "sample must be one of"),
    (dict(spp=0), "spp must be >= 1, got 0"),
    (dict(spp=10 ** 13), "spp must be <= 4294967295, got 1e"),       # Mitsuba's multi-line parser error
    (dict(max_depth=2.5), "max_depth must be a whole number, got 2.5"),
    (dict(max_depth=-1), "max_depth must be >= 2, got -1"),
    (dict(max_depth=1), "max_depth must be >= 2, got 1"),             # 0 and 1 returned zeros
    (dict(batches=0), "batches must be >= 1, got 0"),
    (dict(spp=1), "spp must be >= 2 in the polarized variant"),   # crashed inside Dr.Jit
    (dict(variant="llvm_ad_rgb"), "spectral Mitsuba variant"),
    (dict(seed=5000 * 10 ** 6), "seed must be <= 4294967295"),     # beyond 4294 it crashed in Mitsuba
    (dict(seed=-1), "seed must be >= 0"),
    (dict(x_um=1e30), "x_um must be"),
    (dict(polarization="linear"), "polarization must be one of"),
    (dict(variant="llvm_ad_spectral"), "does not model polarization='stokes'.*llvm_ad_spectral_polarized"),
    (dict(variant="llvm_ad_spectral_polarized", polarization="average"), "does not model polarization='average'"),
])
def test_bad_probe_parameters_are_refused(kwargs, match):
    args = dict(x_um=0.0, y_um=0.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        probe(**args)


@pytest.mark.parametrize("kwargs, match", [
    (dict(stack="paper"), "stack must be a Stack .*got 'paper'"),                  # AttributeError
    (dict(bins=(380, 780, 5)), r"bins must be a SpectralBins .*got \(380, 780, 5\)"),   # AttributeError
])
def test_probe_stack_and_bins_types(kwargs, match):
    with pytest.raises(TypeError, match=match):
        probe(0.0, 0.0, spp=16, batches=1, **kwargs)


def test_probe_components_must_be_a_boolean():
    with pytest.raises(TypeError, match="components must be True or False, got 'no'"):   # read by its truth
        probe(0.0, 0.0, spp=16, batches=1, components="no")


def test_a_point_beyond_the_shipped_patch_is_the_same_point_of_the_lattice():
    """The paper's lattice is periodic: aiming three cells out (399 um) probes the dip's bottom
    as (0, 0) does (it had traced the 5 x 5 patch as given, missed it and reported the sky, 1.0);
    a ray that misses a custom sample is refused rather than measured."""
    import mitsuba as mi
    near = probe(0.0, 0.0, 15.0, bins=BINS, spp=2 ** 10, batches=2)
    far = probe(399.0, -133.0 * 7, 15.0, bins=BINS, spp=2 ** 10, batches=2)
    np.testing.assert_allclose(far.values, near.values, rtol=1e-6)     # the same ray, to float32 rounding
    assert far.meta["x_um"] == 399.0 and np.max(near.values) < 0.6
    mi.set_variant("llvm_ad_spectral_polarized")
    small = {"patch": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(10.0),
                       "bsdf": {"type": "diffuse"}}}
    assert probe(5.0, 0.0, 0.0, sample=small, z_um=0.0, bins=BINS, spp=64, batches=2).meta["x_um"] == 5.0
    with pytest.raises(ValueError, match=r"aimed at \(x_um, y_um, z_um\) = \(50.0, 0.0, 0.0\) misses"):
        probe(50.0, 0.0, 0.0, sample=small, z_um=0.0, bins=BINS, spp=64, batches=2)


@pytest.mark.parametrize("x_um, incidence_deg", [(0.0, 85.0), (0.0, 88.0), (30.0, 60.0)])
def test_a_point_hidden_from_the_incidence_is_refused(x_um, incidence_deg):
    """A reviewer found that the dip's bottom probed from 85 deg gave 0 +- 0: the ray passed
    under the 5 x 5 patch's edge into a wall's back. The bottom is hidden from there (the ray
    descends 44 um over 503 um of ground), so the probe now refuses it, naming where the ray
    meets the surface first; a point the ray does reach still measures (the far wall at 60 deg:
    the probe looks from +x)."""
    with pytest.raises(ValueError, match=r"meets the sample first at .*hidden from this incidence_deg"):
        probe(x_um, 0.0, incidence_deg, bins=BINS, spp=64, batches=2)
    seen = probe(-30.0, 0.0, 60.0, bins=BINS, spp=256, batches=2)
    assert np.max(seen.values) > 0.05


def test_shapes_of_another_variant_and_scalar_variants():
    """Shapes made in llvm_ad_spectral given to the (polarized) default were dropped by Mitsuba:
    now one line naming both variants. A scalar variant measures as the JIT one does."""
    import mitsuba as mi
    mi.set_variant("llvm_ad_spectral")
    shapes = {"patch": mi.load_dict({"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(100.0),
                                     "bsdf": {"type": "diffuse"}})}
    with pytest.raises(ValueError, match="sample 'patch' was made in Mitsuba variant 'llvm_ad_spectral', the probe "
                                         "runs in 'llvm_ad_spectral_polarized'"):
        probe(5.0, 0.0, 0.0, sample=shapes, z_um=0.0, bins=BINS, spp=64, batches=2)
    scalar = probe(60.0, 60.0, 15.0, sample="flat", bins=BINS, spp=256, batches=4, variant="scalar_spectral_polarized")
    assert_within_noise(scalar, scalar.flat)             # (it raised an IndexError in the ray check)


def test_a_custom_sample_without_a_height_measures_where_the_ray_meets_it():
    """Without z_um a custom sample's height is unknown: the probe measures where the ray
    meets it (a reviewer found it refused as hidden; before the check it had worked). The
    shipped mesh given as custom shapes then equals the named sample, down to the dip's bottom."""
    import mitsuba as mi
    from calidea_mi.scenes import SCENES_DIR, multilayer_bsdf
    named = probe(0.0, 0.0, 0.0, bins=BINS, spp=256, batches=2)
    mi.set_variant("llvm_ad_spectral_polarized")
    shapes = {"mesh": {"type": "ply", "filename": str(SCENES_DIR / "dimples_5x5.ply"),
                       "bsdf": multilayer_bsdf(STACK, transmission=False, method="exact")}}
    custom = probe(0.0, 0.0, 0.0, sample=shapes, bins=BINS, spp=256, batches=2)
    np.testing.assert_allclose(custom.values, named.values, rtol=1e-5)
