"""calidea_mi.geometry: the analytic dimpled surface and its triangle meshes.

Oracles are analytic (sphere, plane, areas, lattice geometry) or brute force (dense sampling,
nearest-node search); nothing here is a number copied from the code's own output.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from calidea_mi.geometry import (DIP, FLAT, DimpleLattice, build_mesh, geometric_error,
                                 mesh_info, min_triangles_per_cell, plan_cell,
                                 triangle_quality)
from calidea_mi.geometry.corrugation import CORRELATION_PER_KNOT

A, R = 133.0, 44.0


def cell_polygon_contains(surface, p, tol=1e-9):
    """Brute force: which (nominal) cells' Wigner-Seitz polygons contain the xy points p."""
    rel = p[:, None, :] - surface.cell_centers_um[None]
    proj = np.einsum("pkc,sc->pks", rel, surface.edge_normals).max(-1)
    return proj <= surface.period_um / 2 + tol


def lattice_nodes(surface, reach=6):
    a1, a2 = surface.lattice_vectors_um
    i, j = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
    return i.ravel()[:, None] * a1 + j.ravel()[:, None] * a2


def sphere_distance(surface, p):
    """Distance of points p (N, 3) to the analytic surface: to the sphere of the dip whose
    opening they lie over (found with ``locate``, itself checked against brute force below),
    else to the plane z = 0."""
    loc = surface.locate(p[:, 0], p[:, 1])
    C = surface.dip_sphere_centers_um[loc.cell].copy()
    C[:, :2] += loc.shift_um
    rho = np.hypot(p[:, 0] - C[:, 0], p[:, 1] - C[:, 1])
    inside = rho < surface.dip_radii_um[loc.cell]
    d_sph = np.abs(np.linalg.norm(p - C, axis=1) - surface.dip_sphere_radii_um[loc.cell])
    return np.where(inside, d_sph, np.abs(p[:, 2]))


# ============================================================================ the surface
class TestSurface:
    def test_paper_defaults(self):
        s = DimpleLattice.paper()
        assert s == DimpleLattice()
        assert (s.period_um, s.radius_um, s.lattice, s.cells) == (A, R, "square", (1, 1))
        assert s.is_hemisphere and s.sphere_radius_um == R
        assert s.opening_angle_rad == pytest.approx(np.pi / 2)
        np.testing.assert_array_equal(s.cell_polygon_um,
                                      [[A / 2, -A / 2], [A / 2, A / 2], [-A / 2, A / 2],
                                       [-A / 2, -A / 2]])

    def test_hemisphere_height_and_normal(self, rng):
        s = DimpleLattice()
        assert float(s.height_um(0, 0)) == -R
        rho = rng.uniform(0, R * 0.999, 200)
        phi = rng.uniform(0, 2 * np.pi, 200)
        x, y = rho * np.cos(phi), rho * np.sin(phi)
        np.testing.assert_allclose(s.height_um(x, y), -np.sqrt(R * R - rho * rho), atol=1e-12)
        p = np.stack([x, y, s.height_um(x, y)], 1)
        np.testing.assert_allclose(s.normal(x, y), -p / R, atol=1e-12)  # towards the centre
        # the flat part, rim included, is z = 0 with normal +z
        xf = np.array([R, R + 1e-9, 60.0, 66.5, -66.5, 50.0])
        yf = np.array([0.0, 0.0, 30.0, 66.5, 10.0, -50.0])
        np.testing.assert_array_equal(s.height_um(xf, yf), 0.0)
        np.testing.assert_array_equal(s.normal(xf, yf), np.tile([0.0, 0.0, 1.0], (6, 1)))

    def test_spherical_cap(self, rng):
        s = DimpleLattice(depth_um=20.0)
        Rs = (R * R + 20.0 ** 2) / 40.0
        assert s.sphere_radius_um == pytest.approx(Rs)
        assert float(s.height_um(0, 0)) == pytest.approx(-20.0)
        assert float(s.height_um(R * (1 - 1e-12), 0)) == pytest.approx(0.0, abs=1e-9)
        rho = rng.uniform(0, R, 100)
        z = s.height_um(rho, 0 * rho)
        centre = np.array([0, 0, Rs - 20.0])
        p = np.stack([rho, 0 * rho, z], 1)
        np.testing.assert_allclose(np.linalg.norm(p - centre, axis=1), Rs, rtol=1e-12)
        assert np.all(z <= 0)

    @pytest.mark.parametrize("kw", [dict(), dict(depth_um=25.0), dict(lattice="hexagonal"),
                                    dict(corrugation_um=3.0, corrugation_length_um=15.0,
                                         center_jitter_um=6.0, radius_jitter_um=3.0,
                                         cells=(2, 3), lattice="hexagonal", seed=7),
                                    dict(corrugation_um=4.0, center_jitter_um=8.0,
                                         cells=(3, 2), seed=2)])
    def test_normal_is_the_gradient(self, kw, rng):
        """n ~ (-dh/dx, -dh/dy, 1), by central differences away from the rims."""
        s = DimpleLattice(**kw)
        lo, hi = s.bounds_um[0, :2], s.bounds_um[1, :2]
        p = rng.uniform(lo, hi, (3000, 2))
        loc = s.locate(p[:, 0], p[:, 1])
        c = s.dip_centers_um[loc.cell] + loc.shift_um
        rho = np.hypot(*(p - c).T)
        p = p[np.abs(rho - s.dip_radii_um[loc.cell]) > 1.0][:500]
        e = 1e-5
        hx = (s.height_um(p[:, 0] + e, p[:, 1]) - s.height_um(p[:, 0] - e, p[:, 1])) / (2 * e)
        hy = (s.height_um(p[:, 0], p[:, 1] + e) - s.height_um(p[:, 0], p[:, 1] - e)) / (2 * e)
        n_fd = np.stack([-hx, -hy, np.ones_like(hx)], 1)
        n_fd /= np.linalg.norm(n_fd, axis=1, keepdims=True)
        n = s.normal(p[:, 0], p[:, 1])
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(n, n_fd, atol=2e-5)
        assert np.all(n[:, 2] > 0)

    def test_broadcasting(self):
        s = DimpleLattice()
        assert s.height_um(np.zeros((3, 1)), np.zeros(4)).shape == (3, 4)
        assert s.normal(np.zeros((3, 1)), np.zeros(4)).shape == (3, 4, 3)
        assert s.height_um(1.0, 2.0).shape == ()

    @pytest.mark.parametrize("kw, exc, words", [
        (dict(radius_um=70.0), ValueError, ["radius_um", "66.5", "70", "square"]),
        (dict(radius_um=66.5), ValueError, ["radius_um", "66.5"]),
        (dict(radius_um=70.0, lattice="hexagonal"), ValueError, ["radius_um", "hexagonal"]),
        (dict(radius_um=0.0), ValueError, ["radius_um", "> 0"]),
        (dict(radius_um=-3.0), ValueError, ["radius_um"]),
        (dict(period_um=0.0), ValueError, ["period_um"]),
        (dict(period_um=float("nan")), ValueError, ["period_um", "finite"]),
        (dict(radius_um="44"), TypeError, ["radius_um", "real number"]),
        (dict(radius_um=True), TypeError, ["radius_um"]),
        (dict(depth_um=50.0), ValueError, ["depth_um", "44"]),
        (dict(depth_um=0.0), ValueError, ["depth_um"]),
        (dict(lattice="triangular"), ValueError, ["lattice", "square", "hexagonal"]),
        (dict(cells=(0, 2)), ValueError, ["cells"]),
        (dict(cells="3by3"), ValueError, ["cells", "NxM"]),
        (dict(cells=(1.5, 2)), TypeError, ["cells"]),
        (dict(center_jitter_um=-1.0), ValueError, ["center_jitter_um"]),
        (dict(center_jitter_um=20.0, radius_jitter_um=3.0), ValueError,
         ["radius_um + radius_jitter_um + center_jitter_um", "66.5", "67"]),
        (dict(radius_jitter_um=44.0, radius_um=44.0), ValueError, ["radius_jitter_um"]),
        (dict(corrugation_um=-1.0), ValueError, ["corrugation_um"]),
        (dict(corrugation_length_um=0.0), ValueError, ["corrugation_length_um"]),
        (dict(seed=-1), ValueError, ["seed"]),
        (dict(seed=1.5), TypeError, ["seed"]),
    ])
    def test_bad_parameters_refused(self, kw, exc, words):
        with pytest.raises(exc) as info:
            DimpleLattice(**kw)
        for w in words:
            assert w in str(info.value), (w, str(info.value))

    def test_cells_parsing(self):
        assert DimpleLattice(cells="3x2").cells == (3, 2)
        assert DimpleLattice(cells=4).cells == (4, 4)
        assert DimpleLattice(cells=[2, 5]).cells == (2, 5)
        assert DimpleLattice(lattice="HEXAGONAL").lattice == "hexagonal"


class TestPeriodicity:
    @pytest.mark.parametrize("lattice", ["square", "hexagonal"])
    @pytest.mark.parametrize("cells", [(1, 1), (2, 3), (3, 2), (4, 1)])
    def test_locate_is_the_nearest_node(self, lattice, cells, rng):
        """Against a brute-force nearest-node search over the lattice."""
        s = DimpleLattice(lattice=lattice, cells=cells)
        p = rng.uniform(-4 * A, 4 * A, (2000, 2))
        nodes = lattice_nodes(s, reach=14)
        nearest = nodes[np.argmin(((p[:, None] - nodes[None]) ** 2).sum(-1), axis=1)]
        loc = s.locate(p[:, 0], p[:, 1])
        np.testing.assert_allclose(s.cell_centers_um[loc.cell] + loc.shift_um, nearest,
                                   atol=1e-9)
        # the shift is a supercell translation: integer coordinates in the supercell basis
        k = np.linalg.solve(s.supercell_vectors_um.T, loc.shift_um.T).T
        np.testing.assert_allclose(k, np.round(k), atol=1e-9)
        # wrapped points lie in the patch, in the polygon of their cell
        xw, yw = s.wrap_xy(p[:, 0], p[:, 1])
        inside = cell_polygon_contains(s, np.stack([xw, yw], 1), tol=1e-9)
        assert inside[np.arange(len(p)), loc.cell].all()

    @pytest.mark.parametrize("kw", [dict(),
                                    dict(lattice="hexagonal"),
                                    dict(cells=(2, 3), center_jitter_um=7.0,
                                         radius_jitter_um=2.0, corrugation_um=3.0, seed=3),
                                    dict(lattice="hexagonal", cells=(3, 3),
                                         center_jitter_um=5.0, corrugation_um=2.0, seed=5)])
    def test_surface_is_periodic(self, kw, rng):
        s = DimpleLattice(**kw)
        p = rng.uniform(-200, 200, (1000, 2))
        base = s.height_um(p[:, 0], p[:, 1])
        nb = s.normal(p[:, 0], p[:, 1])
        for i, j in [(1, 0), (0, 1), (-2, 1), (3, -2)]:
            t = i * s.supercell_vectors_um[0] + j * s.supercell_vectors_um[1]
            np.testing.assert_allclose(s.height_um(p[:, 0] + t[0], p[:, 1] + t[1]), base,
                                       atol=1e-9)
            np.testing.assert_allclose(s.normal(p[:, 0] + t[0], p[:, 1] + t[1]), nb,
                                       atol=1e-9)
        if s.n_cells == 1 and not s.corrugation_um:
            a1, a2 = s.lattice_vectors_um
            np.testing.assert_allclose(s.height_um(*(p + a1 - a2).T), base, atol=1e-9)

    def test_hexagonal_geometry(self):
        s = DimpleLattice(lattice="hexagonal", cells=(4, 4))
        c = s.cell_centers_um
        d = np.linalg.norm(c[:, None] - c[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        assert d.min() == pytest.approx(A)
        # the supercell's nodes: every node has 6 neighbours at distance a in the periodic
        # lattice (images included)
        A1, A2 = s.supercell_vectors_um
        imgs = np.concatenate([c + i * A1 + j * A2 for i in (-1, 0, 1) for j in (-1, 0, 1)])
        dd = np.linalg.norm(c[:, None] - imgs[None], axis=-1)
        assert np.all(np.sum(np.abs(dd - A) < 1e-9, axis=1) == 6)
        poly = s.cell_polygon_um
        assert len(poly) == 6
        np.testing.assert_allclose(np.linalg.norm(poly, axis=1), A / np.sqrt(3))
        assert s.cell_area_um2 == pytest.approx(np.sqrt(3) / 2 * A * A)
        # hexagon area by the shoelace formula
        x, y = poly.T
        assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == \
            pytest.approx(s.cell_area_um2)


class TestRealism:
    def test_seeds_reproducible_and_independent(self):
        kw = dict(cells=(3, 3), center_jitter_um=8.0, radius_jitter_um=3.0)
        a = DimpleLattice(**kw, seed=11)
        b = DimpleLattice(**kw, seed=11)
        c = DimpleLattice(**kw, seed=12)
        np.testing.assert_array_equal(a.dip_centers_um, b.dip_centers_um)
        np.testing.assert_array_equal(a.dip_radii_um, b.dip_radii_um)
        assert not np.allclose(a.dip_centers_um, c.dip_centers_um)
        # enabling the corrugation does not change the jitter realisation
        d = DimpleLattice(**kw, seed=11, corrugation_um=3.0)
        np.testing.assert_array_equal(a.dip_centers_um, d.dip_centers_um)
        np.testing.assert_array_equal(a.dip_radii_um, d.dip_radii_um)
        e = DimpleLattice(**kw, seed=11, corrugation_um=3.0)
        np.testing.assert_array_equal(d.corrugation.coefficients_um,
                                      e.corrugation.coefficients_um)
        m1 = build_mesh(d, triangles_per_cell=600)
        m2 = build_mesh(e, triangles_per_cell=600)
        np.testing.assert_array_equal(m1.vertices, m2.vertices)
        np.testing.assert_array_equal(m1.faces, m2.faces)

    def test_jitter_distribution(self):
        s = DimpleLattice(cells=(20, 20), center_jitter_um=10.0, radius_jitter_um=4.0, seed=1)
        off = s.dip_offsets_um
        rad = np.linalg.norm(off, axis=1)
        assert rad.max() <= 10.0 and rad.max() > 9.0
        # uniform in a disk: P(rho < 10/sqrt(2)) = 1/2
        assert abs(np.mean(rad < 10.0 / np.sqrt(2)) - 0.5) < 0.08
        assert np.all(np.abs(s.dip_radii_um - R) <= 4.0)
        assert np.ptp(s.dip_radii_um) > 7.0
        np.testing.assert_allclose(s.dip_depths_um, s.dip_radii_um)  # hemispheres stay
        assert np.all(s.dip_clearances_um > 0)
        cap = DimpleLattice(depth_um=22.0, radius_jitter_um=4.0, cells=3)
        np.testing.assert_allclose(cap.dip_depths_um / cap.dip_radii_um, 0.5)

    @pytest.mark.parametrize("lattice, cells", [("square", (1, 1)), ("hexagonal", (2, 3))])
    def test_corrugation_rms_by_sampling(self, lattice, cells):
        """The exact (Gram-matrix) normalisation against a dense sum over one period."""
        s = DimpleLattice(lattice=lattice, cells=cells, corrugation_um=3.0,
                          corrugation_length_um=20.0, seed=4)
        f = s.corrugation
        nu, nv = f.coefficients_um.shape
        k = 12
        u, v = np.meshgrid((np.arange(k * nu) + 0.5) / (k * nu),
                           (np.arange(k * nv) + 0.5) / (k * nv), indexing="ij")
        p = np.stack([u.ravel(), v.ravel()], 1) @ s.supercell_vectors_um
        z = f(p[:, 0], p[:, 1])
        assert abs(z.mean()) < 1e-3 * 3.0
        assert np.sqrt(np.mean(z * z)) == pytest.approx(3.0, rel=1e-3)
        assert s.corrugation_peak_to_valley_um > 3.0
        lo, hi = f.bounds_um
        assert lo <= z.min() and z.max() <= hi

    def test_correlation_constant(self):
        """CORRELATION_PER_KNOT: the 1/e point of the degree-7 B-spline M7 (autocorrelation of a
        cubic B-spline field with i.i.d. control points), from its explicit formula."""
        def m7(x):
            return sum((-1) ** k * math.comb(8, k) * max(x + 4 - k, 0.0) ** 7
                       for k in range(9)) / math.factorial(7)
        assert m7(CORRELATION_PER_KNOT) / m7(0.0) == pytest.approx(np.exp(-1), abs=1e-12)

    def test_corrugation_vanishes_at_rims(self, rng):
        s = DimpleLattice(cells=(2, 2), corrugation_um=4.0, center_jitter_um=5.0, seed=9)
        phi = rng.uniform(0, 2 * np.pi, 400)
        k = rng.integers(0, 4, 400)
        c, r = s.dip_centers_um[k], s.dip_radii_um[k]
        r = r * (1 + 1e-12)  # just outside, on the flat side
        x, y = c[:, 0] + r * np.cos(phi), c[:, 1] + r * np.sin(phi)
        np.testing.assert_allclose(s.height_um(x, y), 0, atol=1e-9)
        # and the flat part is really corrugated away from them
        z = s.height_um(*rng.uniform(-60, 200, (2, 2000)))
        assert np.std(z[z != 0]) > 1.0


# ============================================================================ exact tracing
class TestIntersect:
    @pytest.mark.parametrize("kw", [dict(), dict(depth_um=25.0),
                                    dict(lattice="hexagonal", cells=(3, 2),
                                         center_jitter_um=6.0, radius_jitter_um=3.0, seed=1)])
    def test_vertical_rays(self, kw, rng):
        s = DimpleLattice(**kw)
        xy = rng.uniform(-300, 300, (2000, 2))
        o = np.column_stack([xy, np.full(len(xy), 10.0)])
        hits = s.intersect(o, [0.0, 0.0, -1.0])
        assert np.all(np.isfinite(hits.t))
        np.testing.assert_allclose(hits.points_um[:, 2], s.height_um(*xy.T), atol=1e-9)
        np.testing.assert_allclose(hits.normals, s.normal(*xy.T), atol=1e-9)
        np.testing.assert_allclose(hits.t, 10.0 - hits.points_um[:, 2], atol=1e-9)

    @pytest.mark.parametrize("kw", [dict(), dict(depth_um=30.0),
                                    dict(lattice="hexagonal", cells=(2, 2),
                                         center_jitter_um=8.0, radius_jitter_um=3.0, seed=2)])
    def test_oblique_rays_hit_first_crossing(self, kw, rng):
        """The hit lies on the surface and the path before it stays above (dense sampling),
        for rays from above and for the rays reflected off the first hits."""
        s = DimpleLattice(**kw)
        n = 1500
        o = np.column_stack([rng.uniform(-150, 150, (n, 2)), rng.uniform(0, 60, n)])
        th = np.radians(rng.uniform(0, 80, n))
        ph = rng.uniform(0, 2 * np.pi, n)
        d = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
        for bounce in range(3):
            h = s.intersect(o, d)
            hit = np.isfinite(h.t)
            if bounce == 0:
                assert hit.all()
            p = h.points_um[hit]
            # on the surface: z = height(x, y) (away from the vertical walls' rims) or on the
            # sphere of its dip
            assert np.all(sphere_distance(s, p) < 1e-7)
            # no earlier crossing: sampled points of the path are above the surface
            tt = np.linspace(0, 1, 400)[1:-1]
            seg = o[hit, None, :] + (h.t[hit, None] * tt)[..., None] * d[hit, None, :]
            z = s.height_um(seg[..., 0], seg[..., 1])
            assert np.all(seg[..., 2] >= z - 1e-7)
            # escaping rays go up and stay above the plane
            if (~hit).any():
                assert np.all(d[~hit, 2] > 0)
            nrm = h.normals[hit]
            dd = d[hit]
            o = p
            d = dd - 2 * np.sum(dd * nrm, 1, keepdims=True) * nrm
            assert np.all(np.sum(d * nrm, 1) >= -1e-12)  # reflected into the air

    def test_double_reflection_keeps_the_local_angle(self, rng):
        """Inside a sphere a chord meets both ends at the same angle: the paper's two
        symmetric reflections (Fig. 6) at gamma, for vertical incidence at rho = r sin(gamma)."""
        s = DimpleLattice()
        gamma = np.radians(rng.uniform(30.5, 44.5, 200))  # the 2nd hit is in the dip for >= 30
        phi = rng.uniform(0, 2 * np.pi, 200)
        o = np.column_stack([R * np.sin(gamma) * np.cos(phi), R * np.sin(gamma) * np.sin(phi),
                             np.full(200, 5.0)])
        d = np.array([0.0, 0.0, -1.0])
        h1 = s.intersect(o, d)
        cos1 = -h1.normals @ d
        np.testing.assert_allclose(cos1, np.cos(gamma), atol=1e-12)
        d2 = d - 2 * (h1.normals @ d)[:, None] * h1.normals
        h2 = s.intersect(h1.points_um, d2)
        assert h2.in_dip.all()
        np.testing.assert_allclose(-np.sum(h2.normals * d2, 1), np.cos(gamma), atol=1e-9)
        # below 30 deg the chord's far end (polar angle 180 - 3 gamma) is above the rim: the
        # ray leaves through the opening
        g = np.radians(29.0)
        h1 = s.intersect([[R * np.sin(g), 0.0, 5.0]], d)
        d2 = d - 2 * (h1.normals @ d)[:, None] * h1.normals
        assert np.isinf(s.intersect(h1.points_um, d2).t).all()

    def test_misses_and_errors(self):
        s = DimpleLattice()
        h = s.intersect([[0, 0, 5], [10, 3, 1]], [[0, 0, 1], [1, 0, 0]])
        assert np.all(np.isinf(h.t)) and np.all(h.cell == -1)
        assert np.all(np.isnan(h.points_um))
        with pytest.raises(ValueError, match="corrugation"):
            DimpleLattice(corrugation_um=1.0).intersect([0, 0, 1], [0, 0, -1])
        with pytest.raises(ValueError, match="3 components"):
            s.intersect([0, 0], [0, -1])


# ============================================================================ the mesh
def edges_of(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return e


def boundary_edges(faces):
    e = edges_of(faces)
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    assert cnt.max() <= 2, "an edge shared by more than two triangles"
    return e[cnt[inv.ravel()] == 1], cnt


def merged_by_position(mesh):
    """Faces with vertices identified by exact position (undoes the smooth-normal split)."""
    _, inv = np.unique(mesh.vertices, axis=0, return_inverse=True)
    return inv.ravel()[mesh.faces]


class TestCounts:
    def test_paper_preset_is_exactly_352(self):
        m = build_mesh(preset="paper")
        assert len(m.faces) == 352
        assert mesh_info(m)["triangles_per_cell"] == 352
        assert len(build_mesh(triangles_per_cell=352).faces) == 352
        assert len(build_mesh(preset="paper", cells=(3, 2)).faces) == 6 * 352
        assert len(build_mesh(preset="paper", smooth_normals=True).faces) == 352

    @pytest.mark.parametrize("lattice", ["square", "hexagonal"])
    def test_any_even_target_is_met(self, lattice):
        lo = min_triangles_per_cell(lattice)
        s = DimpleLattice(lattice=lattice)
        for t in list(range(lo, lo + 40, 2)) + [100, 352, 1000, 1234, 5000, 33334, 200000]:
            assert plan_cell(s, t).triangles == t
        assert plan_cell(s, 1001).triangles == 1002
        cap = DimpleLattice(lattice=lattice, depth_um=15.0)
        assert len(build_mesh(cap, triangles_per_cell=2468).faces) == 2468

    @pytest.mark.parametrize("kw, exc, words", [
        (dict(triangles_per_cell=0), ValueError, ["triangles_per_cell", ">= 20", "got 0"]),
        (dict(triangles_per_cell=-4), ValueError, ["triangles_per_cell"]),
        (dict(triangles_per_cell=19), ValueError, ["triangles_per_cell", "20"]),
        (dict(triangles_per_cell=21, lattice="hexagonal"), ValueError, ["22", "hexagonal"]),
        (dict(triangles_per_cell=3.5), TypeError, ["triangles_per_cell", "integer"]),
        (dict(preset="fine"), ValueError, ["preset", "paper"]),
        (dict(preset="paper", triangles_per_cell=400), ValueError, ["preset",
                                                                    "triangles_per_cell"]),
        (dict(radius_um=80.0), ValueError, ["radius_um", "66.5"]),
    ])
    def test_bad_mesh_parameters(self, kw, exc, words):
        with pytest.raises(exc) as info:
            build_mesh(**kw)
        for w in words:
            assert w in str(info.value)

    def test_surface_type_checked(self):
        with pytest.raises(TypeError, match="DimpleLattice"):
            build_mesh({"period_um": 133})


class TestTopology:
    @pytest.mark.parametrize("kw", [dict(), dict(lattice="hexagonal"), dict(depth_um=20.0),
                                    dict(triangles_per_cell=20), dict(triangles_per_cell=5000)])
    def test_single_cell_is_a_clean_disc(self, kw):
        kw = {"triangles_per_cell": 352, **kw}
        m = build_mesh(**kw)
        s = mesh_info(m)["surface"]
        bnd, cnt = boundary_edges(m.faces)
        V, E, F = len(m.vertices), len(cnt), len(m.faces)
        assert V - E + F == 1                     # a disc
        assert len(np.unique(m.faces)) == V       # no unused vertex
        assert m.is_winding_consistent
        # the boundary is the cell polygon: every boundary edge lies on one of its sides
        mid = m.vertices[bnd].mean(1)[:, :2]
        on_side = np.abs(mid @ s.edge_normals.T - A / 2).min(1)
        assert on_side.max() < 1e-9
        length = np.linalg.norm(np.diff(m.vertices[bnd][:, :, :2], axis=1), axis=-1).sum()
        perimeter = 4 * A if s.lattice == "square" else 6 * A / np.sqrt(3)
        assert length == pytest.approx(perimeter, rel=1e-12)
        # out of the cuticle: +z everywhere (a height field), into the dips' spheres there
        n = m.face_normals
        assert np.all(n[:, 2] > 0)
        part = mesh_info(m)["face_part"]
        flat = part == FLAT
        np.testing.assert_allclose(n[flat], np.tile([0, 0, 1.0], (flat.sum(), 1)), atol=1e-12)
        cen = m.triangles_center[~flat]
        C = s.dip_sphere_centers_um[0]
        assert np.all(np.sum(n[~flat] * (C - cen), 1) > 0)

    def test_no_degenerate_triangles(self):
        """Angles bounded away from 0 and 180 deg at every resolution (no slivers): the dips'
        near-equilateral rings and the graded flat rings."""
        for lattice in ("square", "hexagonal"):
            for t in (352, 1000, 4000, 20000):
                m = build_mesh(lattice=lattice, triangles_per_cell=t)
                part = mesh_info(m)["face_part"]
                q_dip = triangle_quality(m, part == DIP)
                q_flat = triangle_quality(m, part == FLAT)
                assert q_dip.min_angle_deg > 35 and q_dip.max_angle_deg < 100
                assert q_flat.min_angle_deg > 18 and q_flat.max_angle_deg < 135
                mean_area = m.area / len(m.faces)
                assert min(q_dip.min_area_um2, q_flat.min_area_um2) > 0.1 * mean_area

    @pytest.mark.parametrize("smooth", [False, True])
    def test_rim_on_the_circle_and_shared(self, smooth):
        m = build_mesh(triangles_per_cell=3000, smooth_normals=smooth)
        info = mesh_info(m)
        part = info["face_part"]
        dip_v = np.unique(m.faces[part == DIP])
        flat_v = np.unique(m.faces[part == FLAT])
        rim = dip_v[m.vertices[dip_v, 2] == 0]
        assert len(rim) == info["plan"].rim_vertices
        np.testing.assert_allclose(np.hypot(*m.vertices[rim, :2].T), R, rtol=1e-15, atol=1e-13)
        flat_rim = flat_v[np.abs(np.hypot(*m.vertices[flat_v, :2].T) - R) < 1e-9]
        if smooth:   # duplicated, bit-identical positions
            assert not set(rim) & set(flat_rim)
            a = m.vertices[rim][np.lexsort(m.vertices[rim].T)]
            b = m.vertices[flat_rim][np.lexsort(m.vertices[flat_rim].T)]
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_array_equal(np.sort(rim), np.sort(flat_rim))
        # geometrically crack-free either way: identified by position, a clean disc
        f = merged_by_position(m)
        bnd, cnt = boundary_edges(f)
        assert len(np.unique(f)) - len(cnt) + len(f) == 1

    @pytest.mark.parametrize("lattice, cells", [("square", (3, 2)), ("hexagonal", (3, 3)),
                                                ("hexagonal", (2, 1))])
    def test_tiling_is_seamless(self, lattice, cells):
        one = build_mesh(lattice=lattice, triangles_per_cell=500)
        m = build_mesh(lattice=lattice, triangles_per_cell=500, cells=cells)
        s = mesh_info(m)["surface"]
        k = cells[0] * cells[1]
        assert len(m.faces) == k * 500
        bnd, cnt = boundary_edges(m.faces)
        assert len(np.unique(m.faces)) - len(cnt) + len(m.faces) == 1  # still one disc
        assert m.is_winding_consistent
        # every boundary edge is on the patch's outline: just outside it there is no cell
        d = np.diff(m.vertices[bnd][:, :, :2], axis=1)[:, 0]
        outward = np.stack([d[:, 1], -d[:, 0]], 1) / np.linalg.norm(d, axis=1)[:, None]
        probe = m.vertices[bnd].mean(1)[:, :2] + 1e-3 * outward
        assert not cell_polygon_contains(s, probe, tol=0).any()
        # the tiling is the unit cell, translated
        cell = mesh_info(m)["face_cell"]
        for c in range(k):
            moved = one.vertices[one.faces] + np.r_[s.cell_centers_um[c], 0.0]
            np.testing.assert_allclose(m.vertices[m.faces[cell == c]], moved, atol=1e-9)
        assert m.area == pytest.approx(k * one.area, rel=1e-12)

    @pytest.mark.parametrize("lattice", ["square", "hexagonal"])
    def test_jittered_cells(self, lattice):
        # near the limit r + rj + cj < a/2: a 2 um gap left in the worst case
        s = DimpleLattice(lattice=lattice, cells=(4, 4), center_jitter_um=15.0,
                          radius_jitter_um=5.5, seed=3)
        m = build_mesh(s, triangles_per_cell=800)
        info = mesh_info(m)
        assert np.all(m.face_normals[:, 2] > 0)           # no fold-over anywhere
        assert m.is_winding_consistent
        bnd, cnt = boundary_edges(m.faces)
        assert len(np.unique(m.faces)) - len(cnt) + len(m.faces) == 1
        part, cell = info["face_part"], info["face_cell"]
        for c in range(s.n_cells):
            f = m.faces[(part == DIP) & (cell == c)]
            v = m.vertices[np.unique(f)]
            C, Rk = s.dip_sphere_centers_um[c], s.dip_sphere_radii_um[c]
            np.testing.assert_allclose(np.linalg.norm(v - C, axis=1), Rk, rtol=1e-12)
            rim = v[v[:, 2] == 0]
            np.testing.assert_allclose(np.hypot(*(rim[:, :2] - C[:2]).T), s.dip_radii_um[c],
                                       rtol=1e-12)
        err = geometric_error(m)
        assert err.area_rel_error < 0 and abs(err.area_rel_error) < 5e-3

    def test_corrugated_mesh(self):
        s = DimpleLattice(cells=(1, 1), corrugation_um=3.0, corrugation_length_um=20.0, seed=8)
        m = build_mesh(s, triangles_per_cell=4000, smooth_normals=True)
        v = m.vertices
        part = mesh_info(m)["face_part"]
        flat_v = np.unique(m.faces[part == FLAT])
        rim = np.abs(np.hypot(v[flat_v, 0], v[flat_v, 1]) - R) < 1e-9
        assert np.all(v[flat_v[rim], 2] == 0)
        flat_v = flat_v[~rim]  # (on the rim height_um sees the vertical wall)
        np.testing.assert_allclose(v[flat_v, 2], s.height_um(v[flat_v, 0], v[flat_v, 1]),
                                   atol=1e-9)
        np.testing.assert_allclose(m.vertex_normals[flat_v],
                                   s.normal(v[flat_v, 0], v[flat_v, 1]), atol=1e-9)
        assert np.std(v[flat_v, 2]) > 0.5
        # periodic edges: the right edge is the left edge moved by a (heights included)
        right = v[np.abs(v[:, 0] - A / 2) < 1e-12]
        left = v[np.abs(v[:, 0] + A / 2) < 1e-12]
        right, left = right[np.argsort(right[:, 1])], left[np.argsort(left[:, 1])]
        np.testing.assert_allclose(right[:, 1:], left[:, 1:], atol=1e-9)
        # tiled, still seamless with the corrugation continuing across cells
        t = build_mesh(s.replace(cells=(2, 2)), triangles_per_cell=1000)
        bnd, cnt = boundary_edges(t.faces)
        assert len(np.unique(t.faces)) - len(cnt) + len(t.faces) == 1


class TestConvergence:
    Ts = (500, 2000, 8000, 32000)

    @staticmethod
    def slope(n, err):
        return np.polyfit(np.log(n), np.log(err), 1)[0]

    @pytest.mark.parametrize("kw", [dict(), dict(depth_um=22.0), dict(lattice="hexagonal")])
    def test_error_orders(self, kw):
        """Sphere distance ~ h^2 ~ 1/N, face-normal error ~ h ~ N^-1/2, area error ~ 1/N."""
        errs = [geometric_error(build_mesh(triangles_per_cell=t, **kw)) for t in self.Ts]
        dist = [e.max_distance_um for e in errs]
        nerr = [e.max_normal_error_deg for e in errs]
        area = [-e.area_rel_error for e in errs]
        assert all(a > 0 for a in area)           # inscribed: the mesh is always smaller
        assert self.slope(self.Ts, dist) == pytest.approx(-1.0, abs=0.12)
        assert self.slope(self.Ts, nerr) == pytest.approx(-0.5, abs=0.08)
        assert self.slope(self.Ts, area) == pytest.approx(-1.0, abs=0.12)

    def test_distance_bounded_by_edge_length(self):
        """Independent bound: a triangle inscribed in a sphere with longest edge l is within
        R - sqrt(R^2 - l^2/3) of it; the exact metric must respect it."""
        m = build_mesh(triangles_per_cell=3000)
        dip = mesh_info(m)["face_part"] == DIP
        v = m.vertices[m.faces[dip]]
        lmax = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2).max()
        bound = R - np.sqrt(R * R - lmax * lmax / 3)
        err = geometric_error(m)
        assert 0.3 * bound < err.max_distance_um <= bound

    def test_exact_metric_against_sampling(self, rng):
        """geometric_error's closed forms against brute-force sampling of the triangles."""
        m = build_mesh(triangles_per_cell=600, depth_um=30.0)
        s = mesh_info(m)["surface"]
        v = m.vertices[m.faces]
        k = 60
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
        keep = i + j <= k
        w = np.stack([i[keep], j[keep], k - i[keep] - j[keep]], 1) / k
        p = np.einsum("sk,fkc->fsc", w, v).reshape(-1, 3)
        brute = sphere_distance(s, p).max()
        err = geometric_error(m)
        assert err.max_distance_um == pytest.approx(brute, rel=2e-3)
        # face normals against the true normals at the (radially projected) vertices
        dip = mesh_info(m)["face_part"] == DIP
        C = s.dip_sphere_centers_um[0]
        nt = C - v[dip]
        nt /= np.linalg.norm(nt, axis=2, keepdims=True)
        cosang = np.einsum("fc,fkc->fk", m.face_normals[dip], nt)
        brute_n = np.degrees(np.arccos(np.clip(cosang.min(), -1, 1)))
        assert err.max_normal_error_deg == pytest.approx(brute_n, rel=1e-6)

    def test_smooth_normals_are_exact(self):
        m = build_mesh(triangles_per_cell=2000, smooth_normals=True, depth_um=30.0)
        s = mesh_info(m)["surface"]
        part = mesh_info(m)["face_part"]
        dip_v = np.unique(m.faces[part == DIP])
        C = s.dip_sphere_centers_um[0]
        np.testing.assert_allclose(m.vertex_normals[dip_v],
                                   (C - m.vertices[dip_v]) / s.sphere_radius_um, atol=1e-12)
        flat_v = np.unique(m.faces[part == FLAT])
        np.testing.assert_array_equal(m.vertex_normals[flat_v],
                                      np.tile([0.0, 0.0, 1.0], (len(flat_v), 1)))
        # on a sphere, the normal is linear in position: interpolated normals are exact
        assert geometric_error(m).max_smooth_normal_error_deg < 1e-5

    def test_fine_cell_below_0p1_um(self):
        """Acceptance: the 1e5-triangle cell is within 0.1 um of the true hemispheres."""
        m = build_mesh(triangles_per_cell=100_000)
        assert len(m.faces) == 100_000
        err = geometric_error(m)
        assert err.max_distance_um < 0.1
        assert abs(err.area_rel_error) < 1e-4
        coarse = geometric_error(build_mesh(preset="paper"))
        # the paper's cell: sagitta ~ l^2 / (6 R) with l ~ 12-14 um edges
        assert 0.3 < coarse.max_distance_um < 1.5
        assert coarse.max_distance_um / err.max_distance_um > 100

    def test_area_against_analytic(self):
        for kw, exact in [(dict(), A * A + np.pi * R * R),
                          (dict(depth_um=20.0),
                           A * A - np.pi * R * R + 2 * np.pi * (R * R + 400) / 40 * 20),
                          (dict(lattice="hexagonal"), np.sqrt(3) / 2 * A * A + np.pi * R * R)]:
            s = DimpleLattice(**kw)
            assert s.surface_area_um2 == pytest.approx(exact, rel=1e-12)
            m = build_mesh(s, triangles_per_cell=50_000)
            assert m.area == pytest.approx(exact, rel=1e-4)
            assert m.area < exact
        with pytest.raises(ValueError, match="corrugation"):
            DimpleLattice(corrugation_um=1.0).surface_area_um2


def test_bounds_contain_the_mesh():
    for kw in (dict(), dict(lattice="hexagonal", cells=(3, 2)),
               dict(cells=(2, 2), corrugation_um=3.0, center_jitter_um=6.0, seed=4)):
        s = DimpleLattice(**kw)
        m = build_mesh(s, triangles_per_cell=2000)
        lo, hi = s.bounds_um
        assert np.all(m.bounds[0] >= lo - 1e-9) and np.all(m.bounds[1] <= hi + 1e-9)
        np.testing.assert_allclose(m.bounds[:, :2], s.bounds_um[:, :2], atol=1e-9)
        assert s.describe().startswith(s.lattice)


def test_docstring_examples():
    import doctest

    import calidea_mi.geometry as g
    from calidea_mi.geometry import dimples, mesh
    for mod in (g, dimples, mesh):
        res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
        assert res.failed == 0, mod.__name__


@pytest.mark.parametrize("kw", [dict(), dict(lattice="hexagonal", corrugation_um=2.0)])
def test_non_finite_inputs_give_nan_without_warnings(kw):
    import warnings
    s = DimpleLattice(**kw)
    x = np.array([np.nan, np.inf, -np.inf, 1.0, 3.0])
    y = np.array([0.0, 0.0, 0.0, np.nan, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        z = s.height_um(x, y)
        n = s.normal(x, y)
        xw, yw = s.wrap_xy(x, y)
        assert np.isnan(z[:4]).all() and np.isfinite(z[4])
        assert np.isnan(n[:4]).all() and np.isfinite(n[4]).all()
        assert np.isnan(xw[:4]).all() and xw[4] == 3.0
        if not s.corrugation_um:
            h = s.intersect([[np.nan, 0, 1], [0, 0, np.inf], [0, 0, 1], [0, 0, 1]],
                            [[0, 0, -1], [0, 0, -1], [np.nan, 0, -1], [0, 0, -1]])
            assert np.isinf(h.t[:3]).all() and h.t[3] == pytest.approx(1 + R)


@pytest.mark.parametrize("lattice, cells", [("square", (1, 1)), ("hexagonal", (1, 1)), ("square", (3, 2))])
def test_periodic_cell_wraps_exactly_however_far(lattice, cells, rng):
    """The tracer's cell and the lattice's own description agree: a point wrapped into the
    PeriodicCell (even 1e6 um away, where an edge-by-edge wrap gives up) lies inside it, moved
    by a lattice translation, at a point of the same surface height."""
    from calidea_mi.geometry.periodic import PeriodicCell
    s = DimpleLattice(lattice=lattice, cells=cells)
    cell = s.periodic_cell()
    p = rng.uniform(-1e6, 1e6, (4000, 2))
    w, shift = cell.wrap(p)
    assert cell.contains(w).all()
    np.testing.assert_allclose(w + shift, p, atol=1e-6)
    k = shift @ np.linalg.inv(s.supercell_vectors_um)
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)      # a supercell translation
    np.testing.assert_allclose(s.height_um(w[:, 0], w[:, 1]), s.height_um(p[:, 0], p[:, 1]), atol=1e-6)
    inside = rng.uniform(-20, 20, (50, 2))
    np.testing.assert_array_equal(cell.wrap(inside)[1], 0.0)
    with pytest.raises(ValueError, match="centrally symmetric"):
        PeriodicCell(np.array([[1.0, 0], [1, 1], [0, 2], [-1, 0]]))


def test_periodic_cell_refuses_a_zigzag_patch():
    with pytest.raises(ValueError, match="zigzag"):
        DimpleLattice(lattice="hexagonal", cells=(3, 2)).periodic_cell()


@pytest.mark.parametrize("polygon", [
    [[66.5, -66.5], [66.5, 66.5], [-66.5, 66.5], [-66.5, -66.5]],                # square
    [[76.8, 0], [38.4, 66.5], [-38.4, 66.5], [-76.8, 0], [-38.4, -66.5], [38.4, -66.5]],  # hexagon
    [[60.0, -10.0], [140.0, 40.0], [-60.0, 10.0], [-140.0, -40.0]],               # a thin skewed one
])
def test_periodic_cell_translates_within_finds_every_neighbour(polygon, rng):
    """The lattice translations within a reach, against brute force over a wide index range:
    none missing, none beyond the reach, for skewed lattices too (where a bound on the index
    from the shortest lattice vector alone is too small)."""
    from calidea_mi.geometry.periodic import PeriodicCell
    cell = PeriodicCell(np.array(polygon, dtype=float))
    A = cell.lattice_vectors_um
    ij = np.array([(i, j) for i in range(-80, 81) for j in range(-80, 81)], dtype=float)
    every = ij @ A
    for _ in range(12):
        point, reach = rng.uniform(-400, 400, 2), rng.uniform(0, 900)
        t = cell.translates_within(point, reach)
        want = every[np.linalg.norm(cell.center_um + every - point, axis=1) <= reach]
        assert sorted(map(tuple, np.round(t, 6))) == sorted(map(tuple, np.round(want, 6)))
    assert cell.translates_within(cell.center_um, 0.0).tolist() == [[0.0, 0.0]]


@pytest.mark.parametrize("polygon", [
    [[66.5, -66.5], [66.5, 66.5], [-66.5, 66.5], [-66.5, -66.5]],                # square
    [[76.8, 0], [38.4, 66.5], [-38.4, 66.5], [-76.8, 0], [-38.4, -66.5], [38.4, -66.5]],  # hexagon
])
def test_periodic_cell_translates_near_a_polygon_are_every_neighbour_within_the_margin(polygon, rng):
    """Lattice translations within a margin of a convex polygon (grazing footprints: long thin
    hexagons at any azimuth, clockwise or not), against brute force: none within the margin
    missing, none beyond the edges moved out by it; None above the limit."""
    from matplotlib.path import Path
    from calidea_mi.geometry.periodic import PeriodicCell
    cell = PeriodicCell(np.array(polygon, dtype=float))
    ij = np.array([(i, j) for i in range(-70, 71) for j in range(-70, 71)], dtype=float)
    every = ij @ cell.lattice_vectors_um + cell.center_um
    a = np.arange(6) * np.pi / 3
    for length, azimuth, margin, turn in ((1.0, 0.0, 0.0, 1), (40.0, 0.0, 90.0, 1), (25.0, 0.7, 60.0, -1),
                                          (3.0, 2.0, 150.0, 1), (1.0, 0.3, 400.0, -1)):
        fp = np.column_stack([np.cos(a) * length, np.sin(a)]) * 200.0
        fp = fp @ np.array([[np.cos(azimuth), np.sin(azimuth)], [-np.sin(azimuth), np.cos(azimuth)]])
        fp = (fp + rng.uniform(-300, 300, 2))[::turn]
        got = cell.translates_near_polygon(fp, margin, 10 ** 6) + cell.center_um
        inside = Path(fp).contains_points(every)
        dist = np.min([_segment_distance(every, p, q) for p, q in zip(fp, np.roll(fp, -1, axis=0))], axis=0)
        want = every[inside | (dist <= margin)]
        got_set, want_set = set(map(tuple, np.round(got, 6))), set(map(tuple, np.round(want, 6)))
        assert want_set <= got_set, (length, azimuth, margin)
        # and none beyond the edges moved out: a corner of interior angle A moves by margin / sin(A / 2)
        u = np.roll(fp, -1, axis=0) - fp
        v = np.roll(fp, 1, axis=0) - fp
        angle = np.arccos(np.einsum("ij,ij->i", u, v) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1))
        reach = margin / np.sin(angle.min() / 2) + 1e-6
        far = {t for t, d, i in zip(map(tuple, np.round(every, 6)), dist, inside) if d > reach and not i}
        assert not (got_set & far) and len(got) == len(got_set)
        assert cell.translates_near_polygon(fp, margin, len(got) - 1) is None


def _segment_distance(points, p, q):
    d = q - p
    t = np.clip(((points - p) @ d) / (d @ d), 0.0, 1.0)
    return np.linalg.norm(points - (p + t[:, None] * d), axis=1)


def test_build_mesh_smooth_normals_must_be_a_boolean():
    """smooth_normals="no" was read by its truth (smooth normals)."""
    with pytest.raises(TypeError, match="smooth_normals must be True or False, got 'no'"):
        build_mesh(preset="paper", smooth_normals="no")
