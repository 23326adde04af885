"""Triangle meshes (trimesh) of a :class:`~calidea_mi.geometry.dimples.DimpleLattice`.

One cell is meshed as concentric rings, structured so that the paper's coarse cell and a
1e5-triangle cell come from the same code (Sec. V: "352 triangular sample-surface elements per
unit cell"):

* the dip: a pole vertex at the bottom and rings of constant polar angle on the sphere, spaced
  evenly in arc length, with about one vertex per target edge length along each ring, so the
  triangles are nearly equilateral; every vertex lies exactly on the sphere;
* the rim: the last dip ring, exactly on the circle at z = 0 and shared by the dip and the flat
  part (no crack; with ``smooth_normals`` it is duplicated, bit-identical, see below);
* the flat part: rings graded from the circle to the cell polygon (an even blend along rays from
  the centre), their vertex counts growing linearly from the rim's to the boundary's, so the
  triangles along the circle have the rim's spacing (no slivers);
* the boundary: evenly spaced points on each polygon edge (corners included), mirror-symmetric,
  so the vertices of neighbouring cells coincide and tilings are seamless.

Consecutive rings are stitched by merging their edges by angle (a "zipper"), which gives
``p + q`` triangles between rings of p and q vertices. A cell is then a disc with
``F = 2 V_interior + V_boundary - 2`` triangles (Euler), so the count is set exactly by moving a
few vertices between rings: any even ``triangles_per_cell`` (>= the minimum) is met exactly, an
odd one gives one more. ``preset="paper"`` is 352.

Jittered dips reuse the cell's topology: each vertex keeps its ring coordinates (polar angle or
blend parameter, azimuth) and is placed on its own cell's dip and circle, so every cell has the
same triangles and the boundary is untouched.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import trimesh

from ..validate import boolean, one_of
from .dimples import DimpleLattice, _smootherstep

#: Named resolutions: triangles per cell.
PRESETS = {"paper": 352}
#: the measurements' default mesh (spectrometer, BRDF, sweeps): triangles per cell, with smooth
#: normals (a mesh alone, :func:`build_mesh`, defaults to the paper's 352)
MEASURE_TRIANGLES_PER_CELL = 20000
#: Fewest vertices on a rim.
MIN_RIM_VERTICES = 8

# vertex kinds of the cell template
POLE, DIP_RING, RIM, FLAT_RING, BOUNDARY, RIM_FLAT_COPY = range(6)
#: ``face_part`` labels
FLAT, DIP = 0, 1


def min_triangles_per_cell(lattice: str = "square") -> int:
    """Smallest achievable count: a rim of 8 vertices fanned to the bottom and zipped to the
    polygon's corners (20 on a square lattice, 22 on a hexagonal one)."""
    return 2 * MIN_RIM_VERTICES + (4 if lattice == "square" else 6)


@dataclass(frozen=True)
class CellPlan:
    """The ring structure of one cell's mesh.

    Attributes
    ----------
    sides : int
        Sides of the cell polygon (4 square, 6 hexagonal).
    dip_rings : tuple of int
        Vertex counts of the dip's rings from the bottom outwards (the pole excluded); the last
        ring is the rim.
    flat_rings : tuple of int
        Vertex counts of the flat part's rings strictly between the rim and the boundary.
    edge_segments : int
        Segments along each polygon edge.
    """

    sides: int
    dip_rings: tuple[int, ...]
    flat_rings: tuple[int, ...]
    edge_segments: int

    @property
    def rim_vertices(self) -> int:
        return self.dip_rings[-1]

    @property
    def boundary_vertices(self) -> int:
        return self.sides * self.edge_segments

    @property
    def interior_vertices(self) -> int:
        return 1 + sum(self.dip_rings) + sum(self.flat_rings)

    @property
    def dip_triangles(self) -> int:
        d = self.dip_rings
        return d[0] + sum(p + q for p, q in zip(d[:-1], d[1:]))

    @property
    def triangles(self) -> int:
        """Triangles per cell, ``2 V_interior + V_boundary - 2``."""
        return 2 * self.interior_vertices + self.boundary_vertices - 2


def _check_target(triangles_per_cell, lattice) -> int:
    if isinstance(triangles_per_cell, bool) or not isinstance(triangles_per_cell,
                                                              numbers.Integral):
        raise TypeError(f"triangles_per_cell must be an integer, got {triangles_per_cell!r}")
    t = int(triangles_per_cell)
    lo = min_triangles_per_cell(lattice)
    if t < lo:
        raise ValueError(f"triangles_per_cell must be >= {lo} on a {lattice} lattice, got {t}")
    return t + (t % 2)


def _plan_for_spacing(s: DimpleLattice, h: float) -> CellPlan:
    """A plan with target edge length ``h`` [um] (rings spaced h sqrt(3)/2)."""
    R, th = s.sphere_radius_um, s.opening_angle_rad
    hr = h * math.sqrt(3) / 2
    K = max(1, round(R * th / hr))
    dip = [max(3, round(2 * math.pi * R * math.sin(th * k / K) / h)) for k in range(1, K + 1)]
    dip[-1] = max(dip[-1], MIN_RIM_VERTICES)
    S = s.sides
    edge = s.period_um if S == 4 else s.period_um / math.sqrt(3)
    e = max(1, round(edge / h))
    rim, B = dip[-1], S * e
    flat_area = s.cell_area_um2 - math.pi * s.radius_um ** 2
    gap = flat_area / ((2 * math.pi * s.radius_um + S * edge) / 2)
    J = max(1, round(gap / hr))
    flat = [round(rim + (B - rim) * j / J) for j in range(1, J)]
    return CellPlan(S, tuple(dip), tuple(flat), e)


def _adjust(plan: CellPlan, target: int) -> CellPlan:
    """Move vertices between rings until the plan has exactly ``target`` (even) triangles:
    the change is spread over the rings in proportion to their size (the bottom ring, with its
    ~6-fold fan, is kept unless nothing else can change)."""
    dv = (target - plan.triangles) // 2
    rings = np.array(list(plan.dip_rings) + list(plan.flat_rings), dtype=np.int64)
    nd = len(plan.dip_rings)
    floor = np.full(len(rings), 3)
    floor[nd - 1] = MIN_RIM_VERTICES
    movable = np.ones(len(rings), bool)
    if len(rings) > 1:
        movable[0] = False
    for _ in range(100):
        if dv == 0:
            break
        w = np.where(movable, rings, 0).astype(float)
        if dv < 0:
            w = np.where(rings > floor, w, 0.0)
        if w.sum() == 0:
            if not movable.all():
                movable[:] = True
                continue
            raise ValueError(f"cannot reach {target} triangles per cell from {plan}")
        share = np.floor(abs(dv) * w / w.sum()).astype(np.int64)
        rest = abs(dv) - share.sum()
        for k in np.argsort(-w, kind="stable")[:rest]:
            share[k] += 1
        change = np.sign(dv) * share
        if dv < 0:
            change = np.maximum(change, floor - rings)
        rings += change
        dv -= int(change.sum())
    if dv:  # pragma: no cover - the targets are checked beforehand
        raise ValueError(f"cannot reach {target} triangles per cell from {plan}")
    rings = [int(n) for n in rings]
    return CellPlan(plan.sides, tuple(rings[:nd]), tuple(rings[nd:]), plan.edge_segments)


def plan_cell(surface: DimpleLattice, triangles_per_cell: int) -> CellPlan:
    """The ring plan giving exactly ``triangles_per_cell`` triangles per cell (odd: one more).

    The target edge length is chosen so that the rounded ring counts come closest to the
    target, then the few missing or extra vertices are spread over the largest rings.
    """
    target = _check_target(triangles_per_cell, surface.lattice)
    area = (surface.cell_area_um2 - math.pi * surface.radius_um ** 2
            + 2 * math.pi * surface.sphere_radius_um * surface.dip_depth_um)
    h0 = math.sqrt(area / (target * math.sqrt(3) / 4))
    best = None
    # a coarse scan of the edge length (up to the coarsest plan), then a fine one
    for lo, hi in ((-0.5, 2.5), (-0.01, 0.01)):
        for f in np.exp(np.linspace(lo, hi, 151)):
            p = _plan_for_spacing(surface, h0 * f)
            floors = 3 * (len(p.dip_rings) + len(p.flat_rings) - 1) + MIN_RIM_VERTICES
            if 2 * (1 + floors) + p.boundary_vertices - 2 > target:
                continue  # cannot come down to the target
            score = (abs(p.triangles - target), abs(math.log(f)))
            if best is None or score < best[0]:
                best = (score, p, h0 * f)
        h0 = best[2]
    return _adjust(best[1], target)


# ---------------------------------------------------------------------- cell template
@dataclass(frozen=True)
class _Template:
    kind: np.ndarray     # (V,) vertex kind
    frac: np.ndarray     # (V,) theta/theta_max on the dip, blend s on the flat part
    phi: np.ndarray      # (V,) azimuth [rad] about the centre
    boundary_xy: np.ndarray  # (V, 2) local position of boundary vertices (NaN elsewhere)
    faces: np.ndarray    # (F, 3) local vertex indices, counter-clockwise seen from +z
    face_part: np.ndarray  # (F,) FLAT or DIP


def _polygon_point(poly, u):
    """Point at arc-length fraction ``u`` in [0, 1) around the (equilateral) polygon."""
    S = len(poly)
    su = np.asarray(u) * S
    k = np.minimum(np.floor(su).astype(int), S - 1)
    t = (su - k)[..., None]
    return poly[k] + t * (poly[(k + 1) % S] - poly[k])


def _ring_angles(phi0, m, offset):
    return phi0 + 2 * np.pi * (np.arange(m) + offset) / m


def _zip(ia, aa, ib, ab):
    """Triangles stitching ring A (inner: indices ia, angles aa) to ring B (outer), both
    counter-clockwise with angles increasing from the same start; ``len(ia) + len(ib)``
    counter-clockwise triangles, edges taken in order of their mid-angle."""
    p, q = len(ia), len(ib)
    ma = 0.5 * (aa + np.append(aa[1:], aa[0] + 2 * np.pi))
    mb = 0.5 * (ab + np.append(ab[1:], ab[0] + 2 * np.pi))
    order = np.argsort(np.concatenate([ma, mb]), kind="stable")
    inner = order < p
    i = np.cumsum(inner) - inner
    j = np.cumsum(~inner) - ~inner
    a_i, b_j = ia[i % p], ib[j % q]
    third = np.where(inner, ia[(i + 1) % p], ib[(j + 1) % q])
    return np.stack([a_i, b_j, third], axis=1)


def _template(surface: DimpleLattice, plan: CellPlan, split_rim: bool) -> _Template:
    poly = surface.cell_polygon_um
    phi0 = math.atan2(poly[0, 1], poly[0, 0])
    kinds, fracs, phis, bxy = [], [], [], []
    count = 0

    def add(kind, frac, phi, xy=None):
        nonlocal count
        n = len(phi)
        kinds.append(np.full(n, kind, np.int8))
        fracs.append(np.broadcast_to(np.asarray(frac, float), (n,)).copy())
        phis.append(np.asarray(phi, float))
        bxy.append(np.full((n, 2), np.nan) if xy is None else xy)
        idx = np.arange(count, count + n)
        count += n
        return idx

    faces, parts = [], []
    pole = add(POLE, 0.0, np.array([0.0]))
    K = len(plan.dip_rings)
    rings = []  # (indices, angles relative to phi0)
    for k, n in enumerate(plan.dip_rings, start=1):
        off = 0.5 * ((K - k) % 2)
        ang = _ring_angles(phi0, n, off)
        idx = add(RIM if k == K else DIP_RING, k / K, ang)
        rings.append((idx, ang - phi0))
    # bottom fan
    i1, _ = rings[0]
    faces.append(np.stack([np.full(len(i1), pole[0]), i1, np.roll(i1, -1)], axis=1))
    for (ia, aa), (ib, ab) in zip(rings[:-1], rings[1:]):
        faces.append(_zip(ia, aa, ib, ab))
    n_dip_faces = sum(len(f) for f in faces)
    parts.append(np.full(n_dip_faces, DIP, np.int8))

    rim_idx, rim_ang = rings[-1]
    if split_rim:  # the flat part's own copy of the rim (for its +z vertex normals)
        rim_idx = add(RIM_FLAT_COPY, 0.0, rim_ang + phi0)
    flat = [(rim_idx, rim_ang)]
    J = len(plan.flat_rings) + 1
    for j, m in enumerate(plan.flat_rings, start=1):
        s = j / J
        u = (np.arange(m) + 0.5 * (j % 2)) / m
        pb = _polygon_point(poly, u)
        phib = phi0 + np.mod(np.arctan2(pb[:, 1], pb[:, 0]) - phi0, 2 * np.pi)
        phib[0] = phi0 if u[0] == 0 else phib[0]
        ang = (1 - s) * (phi0 + 2 * np.pi * u) + s * phib
        flat.append((add(FLAT_RING, s, ang), ang - phi0))
    e = plan.edge_segments
    S = len(poly)
    q = np.arange(e)
    t = (2 * q - e) / (2 * e)                       # exact antisymmetry on opposite edges
    mids = 0.5 * (poly + np.roll(poly, -1, axis=0))
    dirs = np.roll(poly, -1, axis=0) - poly
    pts = (mids[:, None, :] + t[None, :, None] * dirs[:, None, :]).reshape(S * e, 2)
    pts[::e] = poly                                  # corners exactly
    ang = np.mod(np.arctan2(pts[:, 1], pts[:, 0]) - phi0, 2 * np.pi)
    ang[0] = 0.0
    flat.append((add(BOUNDARY, 1.0, ang + phi0, pts), ang))
    for (ia, aa), (ib, ab) in zip(flat[:-1], flat[1:]):
        f = _zip(ia, aa, ib, ab)
        faces.append(f)
        parts.append(np.full(len(f), FLAT, np.int8))
    return _Template(np.concatenate(kinds), np.concatenate(fracs), np.concatenate(phis),
                     np.concatenate(bxy), np.concatenate(faces).astype(np.int64),
                     np.concatenate(parts))


# ---------------------------------------------------------------------- placement
def _place(surface: DimpleLattice, tpl: _Template):
    """Vertex positions (C, V, 3) and normals (C, V, 3) of every cell of the supercell."""
    a = surface.period_um
    th_max = surface.opening_angle_rad
    C, V = surface.n_cells, len(tpl.kind)
    off = surface.dip_offsets_um                           # (C, 2) local dip centres
    r = surface.dip_radii_um[:, None]
    R = surface.dip_sphere_radii_um[:, None]
    zc = surface.dip_sphere_centers_um[:, 2:3]
    pos = np.empty((C, V, 3))
    nrm = np.zeros((C, V, 3))
    nrm[..., 2] = 1.0
    ex, ey = np.cos(tpl.phi), np.sin(tpl.phi)

    k = np.flatnonzero(tpl.kind == DIP_RING)               # on the sphere, at theta, phi
    theta = tpl.frac[k] * th_max
    st, ct = np.sin(theta), np.cos(theta)
    pos[:, k, 0] = off[:, :1] + R * (st * ex[k])
    pos[:, k, 1] = off[:, 1:] + R * (st * ey[k])
    pos[:, k, 2] = zc - R * ct
    nrm[:, k] = np.stack([-st * ex[k], -st * ey[k], ct], axis=-1)

    k = np.flatnonzero(tpl.kind == POLE)
    pos[:, k, :2] = off[:, None, :]
    pos[:, k, 2] = -surface.dip_depths_um[:, None]

    for kind in (RIM, RIM_FLAT_COPY):                      # exactly on the circle, z = 0
        k = np.flatnonzero(tpl.kind == kind)
        pos[:, k, 0] = off[:, :1] + r * ex[k]
        pos[:, k, 1] = off[:, 1:] + r * ey[k]
        pos[:, k, 2] = 0.0
        if kind == RIM:
            s_t, c_t = math.sin(th_max), math.cos(th_max)
            nrm[:, k] = np.stack([-s_t * ex[k], -s_t * ey[k], np.full(len(k), c_t)], axis=-1)

    k = np.flatnonzero(tpl.kind == FLAT_RING)              # blend circle -> polygon
    normal_angles = np.arctan2(surface.edge_normals[:, 1], surface.edge_normals[:, 0])
    rho_p = (a / 2) / np.max(np.cos(tpl.phi[k, None] - normal_angles), axis=-1)
    sb = tpl.frac[k]
    pos[:, k, 0] = (1 - sb) * (off[:, :1] + r * ex[k]) + sb * rho_p * ex[k]
    pos[:, k, 1] = (1 - sb) * (off[:, 1:] + r * ey[k]) + sb * rho_p * ey[k]
    pos[:, k, 2] = 0.0

    k = np.flatnonzero(tpl.kind == BOUNDARY)
    pos[:, k, :2] = tpl.boundary_xy[k]
    pos[:, k, 2] = 0.0

    pos[..., :2] += surface.cell_centers_um[:, None, :]
    return pos, nrm


def _merge_close(points: np.ndarray, tol: float) -> np.ndarray:
    """Representative index (the smallest) of each point among the points within ``tol``
    (two offset quantisation grids, so no pair straddles a grid line in both)."""
    n = len(points)
    label = np.arange(n)
    keys = [np.floor(points / tol + o).astype(np.int64) for o in (0.5, 0.0)]
    groups = [np.unique(k, axis=0, return_inverse=True)[1].ravel() for k in keys]
    while True:
        old = label
        for inv in groups:
            m = np.full(inv.max() + 1, n, np.int64)
            np.minimum.at(m, inv, label)
            label = m[inv]
        if np.array_equal(label, old):
            return label


def _corrugate(surface, pos, nrm, cell, flat_mask, boundary_mask):
    """Heights and exact normals of the flat part's vertices, in place. ``cell``: the cell of
    each vertex (its taper); boundary vertices get the untapered field (they are beyond every
    taper), so vertices shared by two cells get one height."""
    x, y = pos[flat_mask, 0], pos[flat_mask, 1]
    cell = cell[flat_mask]
    lx = x - surface.dip_centers_um[cell, 0]
    ly = y - surface.dip_centers_um[cell, 1]
    rho = np.hypot(lx, ly)
    f, fx, fy = surface.corrugation(x, y, derivatives=True)   # periodic: no wrapping needed
    b = surface.dip_clearances_um[cell]
    w, dw = _smootherstep((rho - surface.dip_radii_um[cell]) / b)
    on_boundary = boundary_mask[flat_mask]
    w = np.where(on_boundary, 1.0, w)
    dw = np.where(on_boundary, 0.0, dw) / b
    hx = fx * w + f * dw * lx / rho
    hy = fy * w + f * dw * ly / rho
    n = np.stack([-hx, -hy, np.ones_like(hx)], axis=1)
    pos[flat_mask, 2] = f * w
    nrm[flat_mask] = n / np.linalg.norm(n, axis=1, keepdims=True)


def _resolve_surface(surface, surface_fields: dict) -> DimpleLattice:
    """The surface :func:`build_mesh` meshes: ``surface`` (default: a new
    :class:`DimpleLattice`) with ``surface_fields`` applied."""
    if surface is None:
        return DimpleLattice(**surface_fields)
    if not isinstance(surface, DimpleLattice):
        raise TypeError(f"surface must be a DimpleLattice, got {type(surface).__name__}")
    return surface.replace(**surface_fields) if surface_fields else surface


def _resolve_triangles(preset: str | None, triangles_per_cell: int | None):
    """Triangles per cell asked of :func:`build_mesh`: a preset's, the given count (checked
    by :func:`plan_cell`), or the paper's by default."""
    if preset is not None:
        one_of("preset", preset, sorted(PRESETS))
        if triangles_per_cell is not None:
            raise ValueError("give either preset or triangles_per_cell, not both")
        return PRESETS[preset]
    return PRESETS["paper"] if triangles_per_cell is None else triangles_per_cell


def _tile(surface: DimpleLattice, tpl: _Template):
    """The template placed in every cell of the supercell, as flat arrays: positions and
    normals (C V, 3), vertex kind and cell (C V,), faces (C F, 3) with global indices."""
    pos, nrm = _place(surface, tpl)                       # (C, V, 3)
    C, V = pos.shape[:2]
    F = len(tpl.faces)
    pos = pos.reshape(C * V, 3)
    nrm = nrm.reshape(C * V, 3)
    kind = np.tile(tpl.kind, C)
    cell_of_vertex = np.repeat(np.arange(C), V)
    faces = (tpl.faces[None] + (np.arange(C) * V)[:, None, None]).reshape(C * F, 3)
    return pos, nrm, kind, cell_of_vertex, faces


def _weld_boundary(surface: DimpleLattice, plan: CellPlan, pos: np.ndarray,
                   boundary: np.ndarray) -> np.ndarray:
    """Boundary vertices that neighbouring cells share (within a small fraction of an edge
    segment) get the position of their representative, in place, so the tiling is seamless.
    Returns each vertex's representative index (itself if not shared)."""
    rep = np.arange(len(pos))
    if surface.n_cells > 1:
        bidx = np.flatnonzero(boundary)
        tol = 1e-6 * surface.period_um / max(plan.edge_segments, 1)
        rep[bidx] = bidx[_merge_close(pos[bidx, :2], tol)]
        pos[bidx] = pos[rep[bidx]]
    return rep


def _drop_welded(rep: np.ndarray, faces: np.ndarray, pos: np.ndarray, nrm: np.ndarray,
                 kind: np.ndarray):
    """The duplicates of welded vertices (``rep`` not their own index) removed and ``faces``
    re-indexed onto the vertices kept; returns ``(faces, pos, nrm, kind)``."""
    keep = rep == np.arange(len(rep))
    if keep.all():  # one cell: nothing welded
        return faces, pos, nrm, kind
    new_index = np.cumsum(keep) - 1
    return new_index[rep][faces], pos[keep], nrm[keep], kind[keep]


def build_mesh(surface: DimpleLattice | None = None, *, triangles_per_cell: int | None = None,
               preset: str | None = None, smooth_normals: bool = False,
               **surface_fields) -> trimesh.Trimesh:
    """Triangle mesh of the supercell (one cell or an n x m tiling) of a dimpled surface.

    Parameters
    ----------
    surface : DimpleLattice, optional
        The surface (default: the paper's). ``surface_fields`` (any :class:`DimpleLattice`
        field: ``period_um``, ``radius_um``, ``depth_um``, ``lattice``, ``cells``,
        ``corrugation_um``, ``corrugation_length_um``, ``center_jitter_um``,
        ``radius_jitter_um``, ``seed``) build or modify it.
    triangles_per_cell : int, optional
        Triangles per cell, met exactly when even (odd: one more); from the minimum (20 square,
        22 hexagonal) up to 1e6 and beyond. Default: the ``"paper"`` preset, 352.
    preset : {"paper"}, optional
        A named resolution: ``"paper"`` = 352 triangles per cell (Sec. V). Exclusive with
        ``triangles_per_cell``.
    smooth_normals : bool
        Store exact vertex normals: the sphere's own inside the dips, the flat part's (+z, or the
        corrugation's) elsewhere. The rim vertices are then duplicated (bit-identical positions:
        still geometrically crack-free) so the crease at the rim stays sharp.

    Returns
    -------
    trimesh.Trimesh
        Positions in um; faces counter-clockwise seen from above, so face normals point out of
        the cuticle (+z on the flat part). ``mesh.metadata["calidea"]`` holds: ``surface``,
        ``plan`` (:class:`CellPlan`), ``triangles_per_cell``, ``smooth_normals``,
        ``face_part`` (0 flat, 1 dip), ``face_cell`` (cell index), ``boundary_vertices``
        (indices on the patch's cell edges).

    Examples
    --------
    >>> m = build_mesh(preset="paper")
    >>> len(m.faces)
    352
    >>> m9 = build_mesh(cells=(3, 3), triangles_per_cell=2000, smooth_normals=True)
    """
    smooth_normals = boolean("smooth_normals", smooth_normals)
    surface = _resolve_surface(surface, surface_fields)
    plan = plan_cell(surface, _resolve_triangles(preset, triangles_per_cell))
    tpl = _template(surface, plan, split_rim=smooth_normals)
    pos, nrm, kind, cell_of_vertex, faces = _tile(surface, tpl)
    boundary = kind == BOUNDARY
    rep = _weld_boundary(surface, plan, pos, boundary)
    if surface.corrugation is not None:
        flat_mask = np.isin(kind, (FLAT_RING, BOUNDARY))
        _corrugate(surface, pos, nrm, cell_of_vertex, flat_mask, boundary)
    faces, pos, nrm, kind = _drop_welded(rep, faces, pos, nrm, kind)

    C, F = surface.n_cells, len(tpl.faces)
    mesh = trimesh.Trimesh(vertices=pos, faces=faces,
                           vertex_normals=nrm if smooth_normals else None,
                           process=False, validate=False)
    mesh.metadata["calidea"] = dict(
        surface=surface, plan=plan, triangles_per_cell=plan.triangles,
        smooth_normals=bool(smooth_normals),
        face_part=np.tile(tpl.face_part, C), face_cell=np.repeat(np.arange(C), F),
        boundary_vertices=np.flatnonzero(kind == BOUNDARY))
    return mesh


def mesh_info(mesh: trimesh.Trimesh) -> dict:
    """The ``metadata["calidea"]`` dict of a mesh made by :func:`build_mesh` (KeyError if
    the mesh was not)."""
    try:
        return mesh.metadata["calidea"]
    except KeyError:
        raise KeyError("this mesh was not made by calidea_mi.geometry.build_mesh") from None
