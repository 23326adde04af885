"""The dimpled shield of *Calidea panaethiopica* as an analytic, periodic surface.

Paper, Sec. V and Fig. 7: "the repetition of a hemispherical dip over the nodes of a square
lattice", lattice parameter a = 133 um, dip radius r = 44 um. :class:`DimpleLattice` describes
that surface and its realistic variants (spherical caps, a hexagonal lattice, jittered dips, a
random corrugation of the flat part), analytically and periodically:

* ``height_um(x, y)`` and ``normal(x, y)``: the exact height field and unit normal;
* ``intersect(origins, directions)``: exact ray / surface intersection (planes and spheres);
* ``locate`` / ``wrap_xy``: which cell of the supercell holds a point (with
  ``supercell_vectors_um``, ``cell_polygon_um`` and ``bounds_um``); ``periodic_cell()``: the
  patch as the :class:`~calidea_mi.geometry.periodic.PeriodicCell` a tracer wraps rays in;
* the dip centres, radii and depths of every cell of the (super)cell.

Conventions (shared with the mesh, :mod:`calidea_mi.geometry.mesh`)
-------------------------------------------------------------------
* Lengths in micrometres. The flat part lies at z = 0, a dip's bottom at z = -depth.
* One cell is the Wigner-Seitz cell of its lattice node, centred on that node: the square
  ``[-a/2, a/2]^2`` on a square lattice; on a hexagonal lattice (a1 = (a, 0),
  a2 = (a/2, a sqrt(3)/2)) the regular hexagon with flat sides at x = +-a/2 and corners at
  (0, +-a/sqrt(3)). The cell at the origin holds the dip centred at (0, 0).
* Normals point out of the cuticle into the air (the multilayer's incident side): +z on the
  flat part, towards the sphere's centre inside a dip.
* ``cells = (n, m)`` is the supercell: n cells along x and m rows along y (hexagonal rows are
  offset by a/2 on odd rows), indexed ``k = row * n + column``, with the origin's cell in the
  middle for odd n, m. Random realisations (jitter, corrugation) repeat with this supercell, so
  the surface is exactly periodic with the supercell vectors, and the mesh of the supercell tiles
  the plane seamlessly.
* A dip is a spherical cap of opening radius r and depth d <= r (d = r: hemisphere). Its sphere
  has radius R = (r^2 + d^2) / (2 d) and centre at z = R - d above the bottom's axis.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from .corrugation import PeriodicCorrugation

LATTICES = ("square", "hexagonal")
_SQRT3 = math.sqrt(3.0)


def _real(name: str, value, *, allow_none: bool = False) -> float | None:
    """``value`` as a finite float, or a TypeError / ValueError naming ``name``."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r} "
                        f"({type(value).__name__})")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _integer(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    return int(value)


#: most cells of one finite patch (1000 x 1000): more are refused before any per-cell array exists
MAX_CELLS = 10 ** 6
#: the largest lattice period [um] (1 m): beyond it the mesher's arithmetic overflows
MAX_PERIOD_UM = 1e6


def parse_cells(cells) -> tuple[int, int]:
    """``(n, m)`` from an int, a pair or an ``"NxM"`` string; TypeError / ValueError otherwise."""
    given = cells
    if isinstance(cells, str):
        parts = cells.lower().replace("*", "x").split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise ValueError(f"cells must look like 'NxM' (e.g. '3x3'), got {cells!r}")
        cells = (int(parts[0]), int(parts[1]))
    elif isinstance(cells, numbers.Integral) and not isinstance(cells, bool):
        cells = (int(cells), int(cells))
    try:
        n, m = cells
    except (TypeError, ValueError):
        raise TypeError(f"cells must be a pair (n, m) of positive integers, got {cells!r}") \
            from None
    n, m = _integer("cells[0]", n), _integer("cells[1]", m)
    if n < 1 or m < 1:
        raise ValueError(f"cells must be positive, got {given!r}" if isinstance(given, str)
                         else f"cells must be positive, got ({n}, {m})")
    if n * m > MAX_CELLS:  # before the per-cell arrays are allocated (1e5 x 1e5 asked for 149 GiB)
        raise ValueError(f"cells ({n}, {m}) is {n * m:.3g} cells; at most {MAX_CELLS:.3g} (a 1000 x 1000 "
                         f"patch of the paper's 133-um cells is 13 cm wide)")
    return n, m


def _smootherstep(x):
    """C2 ramp 0 -> 1 on [0, 1] and its derivative."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0), 30.0 * x * x * (1.0 - x) * (1.0 - x)


class Location(NamedTuple):
    """Where points fall on the periodic surface (see :meth:`DimpleLattice.locate`)."""
    cell: np.ndarray      #: cell index in the supercell, k = row * n + column (int64)
    shift_um: np.ndarray  #: supercell translation (..., 2) [um]: p - shift lies in the patch


class RayHits(NamedTuple):
    """Result of :meth:`DimpleLattice.intersect` (``t`` is ``inf`` where a ray misses)."""
    t: np.ndarray         #: ray parameter of the hit [units of |direction|]
    points_um: np.ndarray  #: hit points (..., 3) [um] (NaN on a miss)
    normals: np.ndarray   #: unit surface normals (..., 3) at the hits (out of the cuticle)
    cell: np.ndarray      #: cell index of the hit (-1 on a miss)
    in_dip: np.ndarray    #: True where the hit lies on a dip (sphere), False on the flat part


@dataclass(frozen=True)
class DimpleLattice:
    """A lattice of spherical dips in a (possibly corrugated) flat cuticle, in micrometres.

    Parameters
    ----------
    period_um : float
        Lattice parameter a [um], the distance between neighbouring dip centres (paper: 133).
    radius_um : float
        Dip opening radius r [um] (paper: 44). Must satisfy ``0 < r < a/2`` (both lattices).
    depth_um : float or None
        Dip depth d [um], ``0 < d <= r``; ``None`` means ``d = r`` (a hemisphere, the paper).
    lattice : {"square", "hexagonal"}
        Lattice of the dip centres.
    cells : (int, int) or str
        Supercell ``(n, m)`` (or ``"NxM"``): the patch a mesh covers and the period of the
        random realisation. ``(1, 1)``: one cell, exactly periodic with the lattice.
    corrugation_um : float
        RMS height [um] of a smooth random corrugation of the flat part (0: flat), a periodic
        cubic B-spline field (:mod:`~calidea_mi.geometry.corrugation`). The paper estimates the
        bumps' height at 10-20 um; read as a peak-to-valley height, that is an RMS of about
        2-4 um on one cell (peak-to-valley ~ 4-6 x RMS there, growing slowly with the patch;
        ``corrugation_peak_to_valley_um`` reports the realised value).
        The corrugation is tapered to zero (C2) at each rim, over the distance from the rim to
        the nearest cell edge, so the rims stay circles at z = 0.
    corrugation_length_um : float
        Correlation length [um] of the corrugation (autocorrelation 1/e along a lattice axis).
    center_jitter_um : float
        Dip centres are displaced uniformly within a disk of this radius [um].
    radius_jitter_um : float
        Dip radii are uniform in ``[r - j, r + j]`` [um]; each depth scales with its radius
        (constant d / r, so hemispheres stay hemispheres). Jitter must keep every dip inside its
        cell: ``r + radius_jitter + center_jitter < a/2``.
    seed : int
        Seed of the random realisation. Jitter and corrugation draw from independent streams:
        enabling one never changes the other.

    Examples
    --------
    >>> s = DimpleLattice()                      # the paper's cell, a = 133, r = 44
    >>> float(s.height_um(0.0, 0.0))
    -44.0
    >>> s.normal(0.0, 0.0).tolist()
    [0.0, 0.0, 1.0]
    """

    period_um: float = 133.0
    radius_um: float = 44.0
    depth_um: float | None = None
    lattice: str = "square"
    cells: tuple[int, int] = (1, 1)
    corrugation_um: float = 0.0
    corrugation_length_um: float = 25.0
    center_jitter_um: float = 0.0
    radius_jitter_um: float = 0.0
    seed: int = 0

    # ------------------------------------------------------------------ validation
    def __post_init__(self):
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        a = _real("period_um", self.period_um)
        if a <= 0:
            raise ValueError(f"period_um must be > 0, got {a:g}")
        if a > MAX_PERIOD_UM:       # (a tester's 1e300 overflowed to NaN inside the mesher)
            raise ValueError(f"period_um must be <= {MAX_PERIOD_UM:g} (1 m), got {a:g}")
        r = _real("radius_um", self.radius_um)
        if r <= 0:
            raise ValueError(f"radius_um must be > 0, got {r:g}")
        if not isinstance(self.lattice, str) or self.lattice.lower() not in LATTICES:
            raise ValueError(f"lattice must be one of {LATTICES}, got {self.lattice!r}")
        lattice = self.lattice.lower()
        if r >= a / 2:
            raise ValueError(f"radius_um must be < period_um/2 = {a / 2:g} on a {lattice} "
                             f"lattice (neighbouring dips would touch), got {r:g}")
        d = _real("depth_um", self.depth_um, allow_none=True)
        if d is not None and not 0 < d <= r:
            raise ValueError(f"depth_um must be in (0, radius_um = {r:.12g}] (a spherical cap "
                             f"no deeper than a hemisphere), got {d:.12g}")
        cells = parse_cells(self.cells)
        corr = _real("corrugation_um", self.corrugation_um)
        if corr < 0:
            raise ValueError(f"corrugation_um must be >= 0, got {corr:g}")
        length = _real("corrugation_length_um", self.corrugation_length_um)
        if length <= 0:
            raise ValueError(f"corrugation_length_um must be > 0, got {length:g}")
        cj = _real("center_jitter_um", self.center_jitter_um)
        rj = _real("radius_jitter_um", self.radius_jitter_um)
        if cj < 0:
            raise ValueError(f"center_jitter_um must be >= 0, got {cj:g}")
        if rj < 0:
            raise ValueError(f"radius_jitter_um must be >= 0, got {rj:g}")
        if rj >= r:
            raise ValueError(f"radius_jitter_um must be < radius_um = {r:g} (radii stay "
                             f"positive), got {rj:g}")
        if r + rj + cj >= a / 2:
            raise ValueError(
                f"radius_um + radius_jitter_um + center_jitter_um must be < period_um/2 = "
                f"{a / 2:g} (every dip inside its cell), got {r:g} + {rj:g} + {cj:g} = "
                f"{r + rj + cj:g}")
        seed = _integer("seed", self.seed)
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        for k, v in dict(period_um=a, radius_um=r, depth_um=d, lattice=lattice, cells=cells,
                         corrugation_um=corr, corrugation_length_um=length,
                         center_jitter_um=cj, radius_jitter_um=rj, seed=seed).items():
            put(k, v)

    @classmethod
    def paper(cls, **changes) -> "DimpleLattice":
        """The paper's surface (Sec. V, Fig. 7): square lattice, a = 133 um, hemispheres of
        r = 44 um; ``changes`` override fields (e.g. ``cells=(3, 3)``)."""
        return cls(**{**dict(period_um=133.0, radius_um=44.0, depth_um=None,
                             lattice="square"), **changes})

    def replace(self, **changes) -> "DimpleLattice":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ nominal geometry
    @property
    def dip_depth_um(self) -> float:
        """Nominal dip depth d [um] (``depth_um``, or ``radius_um`` for a hemisphere)."""
        return self.radius_um if self.depth_um is None else self.depth_um

    @property
    def is_hemisphere(self) -> bool:
        return self.dip_depth_um == self.radius_um

    @property
    def sphere_radius_um(self) -> float:
        """Radius R = (r^2 + d^2) / (2 d) of the nominal dip's sphere [um]."""
        r, d = self.radius_um, self.dip_depth_um
        return (r * r + d * d) / (2.0 * d)

    @property
    def opening_angle_rad(self) -> float:
        """Polar angle of the rim seen from the sphere's centre, from the bottom [rad]
        (pi/2 for a hemisphere)."""
        R, d = self.sphere_radius_um, self.dip_depth_um
        return math.acos(max(-1.0, min(1.0, (R - d) / R)))

    @property
    def n_cells(self) -> int:
        return self.cells[0] * self.cells[1]

    @property
    def sides(self) -> int:
        """Number of sides of the cell polygon (4 or 6)."""
        return 4 if self.lattice == "square" else 6

    @cached_property
    def lattice_vectors_um(self) -> np.ndarray:
        """Primitive lattice vectors a1, a2 as rows (2, 2) [um]."""
        a = self.period_um
        v = [[a, 0.0], [0.0, a]] if self.lattice == "square" else [[a, 0.0],
                                                                  [a / 2, a * _SQRT3 / 2]]
        return _frozen(np.array(v))

    @cached_property
    def supercell_vectors_um(self) -> np.ndarray:
        """Period vectors (rows, (2, 2)) [um] of the supercell: the surface, with its jitter and
        corrugation, satisfies h(p + A1) = h(p + A2) = h(p). Square: (n a, 0), (0, m a);
        hexagonal: (n a, 0), ((m mod 2) a/2, m a sqrt(3)/2)."""
        n, m = self.cells
        a = self.period_um
        if self.lattice == "square":
            v = [[n * a, 0.0], [0.0, m * a]]
        else:
            v = [[n * a, 0.0], [(m % 2) * a / 2, m * a * _SQRT3 / 2]]
        return _frozen(np.array(v))

    @cached_property
    def cell_polygon_um(self) -> np.ndarray:
        """Corners (S, 2) [um] of the cell centred at the origin, counter-clockwise, starting at
        the lower end of the edge x = +a/2. Opposite corners are exact negatives."""
        h = self.period_um / 2
        if self.lattice == "square":
            v0, v1 = [h, -h], [h, h]
            half = [v0, v1]
        else:
            c = self.period_um / (2 * _SQRT3)
            half = [[h, -c], [h, c], [0.0, 2 * c]]
        half = np.array(half)
        return _frozen(np.concatenate([half, -half]))

    @cached_property
    def edge_normals(self) -> np.ndarray:
        """Outward unit normals (S, 2) of the cell polygon's edges (edge s: corner s -> s+1);
        every edge lies at distance a/2 from the centre."""
        p = self.cell_polygon_um
        e = np.roll(p, -1, axis=0) - p
        n = np.stack([e[:, 1], -e[:, 0]], axis=1)
        return _frozen(n / np.linalg.norm(n, axis=1, keepdims=True))

    @property
    def cell_area_um2(self) -> float:
        """Projected area of one cell [um^2]: a^2 (square) or sqrt(3)/2 a^2 (hexagonal)."""
        a = self.period_um
        return a * a if self.lattice == "square" else _SQRT3 / 2 * a * a

    @cached_property
    def cell_grid(self) -> np.ndarray:
        """Integer (column, row) indices (n_cells, 2) of the supercell's cells."""
        n, m = self.cells
        i0, j0 = -((n - 1) // 2), -((m - 1) // 2)
        j, i = np.meshgrid(np.arange(j0, j0 + m), np.arange(i0, i0 + n), indexing="ij")
        return _frozen(np.stack([i.ravel(), j.ravel()], axis=1))

    def _centre_of(self, i, j):
        a = self.period_um
        if self.lattice == "square":
            return np.stack([i * a, j * a], axis=-1).astype(float)
        return np.stack([(i + (j % 2) / 2.0) * a, j * a * _SQRT3 / 2], axis=-1)

    @cached_property
    def cell_centers_um(self) -> np.ndarray:
        """Nominal dip centres = cell centres (n_cells, 2) [um] (lattice nodes)."""
        g = self.cell_grid
        return _frozen(self._centre_of(g[:, 0], g[:, 1]))

    # ------------------------------------------------------------------ random realisation
    @cached_property
    def _streams(self):
        ss = np.random.SeedSequence(self.seed)
        return [np.random.default_rng(s) for s in ss.spawn(3)]

    @cached_property
    def dip_offsets_um(self) -> np.ndarray:
        """Displacement (n_cells, 2) [um] of each dip centre from its lattice node."""
        k = self.n_cells
        if self.center_jitter_um == 0:
            return _frozen(np.zeros((k, 2)))
        u = self._streams[0].random((k, 2))
        rho = self.center_jitter_um * np.sqrt(u[:, 0])
        phi = 2 * np.pi * u[:, 1]
        return _frozen(np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=1))

    @cached_property
    def dip_centers_um(self) -> np.ndarray:
        """Dip centres (n_cells, 2) [um] (lattice nodes plus jitter)."""
        return _frozen(self.cell_centers_um + self.dip_offsets_um)

    @cached_property
    def dip_radii_um(self) -> np.ndarray:
        """Opening radius (n_cells,) [um] of each dip."""
        k = self.n_cells
        if self.radius_jitter_um == 0:
            return _frozen(np.full(k, self.radius_um))
        u = self._streams[1].random(k)
        return _frozen(self.radius_um + self.radius_jitter_um * (2 * u - 1))

    @cached_property
    def dip_depths_um(self) -> np.ndarray:
        """Depth (n_cells,) [um] of each dip (scales with its radius)."""
        return _frozen(self.dip_radii_um * (self.dip_depth_um / self.radius_um))

    @cached_property
    def dip_sphere_radii_um(self) -> np.ndarray:
        """Sphere radius R_k (n_cells,) [um] of each dip."""
        r, d = self.dip_radii_um, self.dip_depths_um
        return _frozen((r * r + d * d) / (2 * d))

    @cached_property
    def dip_sphere_centers_um(self) -> np.ndarray:
        """Sphere centres (n_cells, 3) [um]: (dip centre, R_k - d_k)."""
        z = self.dip_sphere_radii_um - self.dip_depths_um
        return _frozen(np.column_stack([self.dip_centers_um, z]))

    @cached_property
    def dip_clearances_um(self) -> np.ndarray:
        """Shortest distance (n_cells,) [um] from each rim to its cell's boundary (> 0)."""
        proj = np.abs(self.dip_offsets_um @ self.edge_normals.T).max(axis=1)
        return _frozen(self.period_um / 2 - proj - self.dip_radii_um)

    @cached_property
    def corrugation(self) -> PeriodicCorrugation | None:
        """The corrugation field before tapering (``None`` without corrugation)."""
        if self.corrugation_um == 0:
            return None
        return PeriodicCorrugation.random(self.supercell_vectors_um, self.corrugation_um,
                                          self.corrugation_length_um, self._streams[2])

    @cached_property
    def corrugation_peak_to_valley_um(self) -> float:
        """Peak-to-valley height [um] of the corrugation field over the supercell (sampled at
        8 points per knot spacing), before the taper at the rims; 0 without corrugation."""
        if self.corrugation is None:
            return 0.0
        nu, nv = self.corrugation.coefficients_um.shape
        u, v = np.meshgrid(np.arange(8 * nu) / (8 * nu), np.arange(8 * nv) / (8 * nv),
                           indexing="ij")
        p = np.stack([u.ravel(), v.ravel()], 1) @ self.supercell_vectors_um
        f = self.corrugation(p[:, 0], p[:, 1])
        return float(f.max() - f.min())

    # ------------------------------------------------------------------ derived totals
    @property
    def projected_area_um2(self) -> float:
        """Projected area of the supercell [um^2]."""
        return self.n_cells * self.cell_area_um2

    @property
    def surface_area_um2(self) -> float:
        """Exact surface area of the supercell [um^2]: per cell, the polygon minus the dip's
        opening plus the cap, a_cell - pi r^2 + 2 pi R d (hemisphere: a^2 + pi r^2).

        Raises ``ValueError`` with corrugation (no closed form)."""
        if self.corrugation_um:
            raise ValueError("surface_area_um2 has no closed form with corrugation_um > 0")
        r, d, R = self.dip_radii_um, self.dip_depths_um, self.dip_sphere_radii_um
        return float(np.sum(self.cell_area_um2 - np.pi * r * r + 2 * np.pi * R * d))

    @property
    def bounds_um(self) -> np.ndarray:
        """Axis-aligned bounds ((xmin, ymin, zmin), (xmax, ymax, zmax)) [um] of the supercell's
        patch (the union of its cells), z rigorous."""
        corners = (self.cell_centers_um[:, None, :] + self.cell_polygon_um[None]).reshape(-1, 2)
        zmin, zmax = -float(self.dip_depths_um.max()), 0.0
        if self.corrugation is not None:
            lo, hi = self.corrugation.bounds_um
            zmin, zmax = min(zmin, lo), max(zmax, hi)
        return np.array([[*corners.min(0), zmin], [*corners.max(0), zmax]])

    # ------------------------------------------------------------------ periodicity
    def locate(self, x, y) -> Location:
        """Which cell of the supercell each point (x, y) [um] falls in, on the infinite
        periodic surface, and the supercell translation that brings it into the patch.

        The point ``(x, y) - shift_um`` lies in the Wigner-Seitz cell of
        ``cell_centers_um[cell]`` (ties on a cell edge go to either side). Non-finite points
        get cell 0 and a NaN shift.
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        bad = ~(np.isfinite(x) & np.isfinite(y))
        if bad.any():  # non-finite points: cell 0, NaN shift (so everything downstream is NaN)
            x, y = np.where(bad, 0.0, x), np.where(bad, 0.0, y)
        a = self.period_um
        n, m = self.cells
        if self.lattice == "square":
            i = np.floor(x / a + 0.5).astype(np.int64)
            j = np.floor(y / a + 0.5).astype(np.int64)
        else:  # nearest node of the hexagonal lattice: a corner of the containing rhombus
            v = y / (a * _SQRT3 / 2)
            u = x / a - v / 2
            u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
            best = np.full(x.shape, np.inf)
            i = np.zeros(x.shape, np.int64)
            j = np.zeros(x.shape, np.int64)
            for du in (0, 1):
                for dv in (0, 1):
                    iu, jv = u0 + du, v0 + dv
                    d2 = (x - (iu + jv / 2) * a) ** 2 + (y - jv * a * _SQRT3 / 2) ** 2
                    better = d2 < best
                    best = np.where(better, d2, best)
                    i = np.where(better, iu + jv // 2, i)   # lattice (iu, jv) -> (column, row)
                    j = np.where(better, jv, j)
        i0, j0 = -((n - 1) // 2), -((m - 1) // 2)
        q = np.floor_divide(j - j0, m)
        j1 = j - q * m
        if self.lattice == "square":
            i1 = i
        else:  # row offsets change parity when an odd number of rows is subtracted
            i1 = i + ((j % 2) - q * (m % 2) - (j1 % 2)) // 2
        p = np.floor_divide(i1 - i0, n)
        i2 = i1 - p * n
        cell = (j1 - j0) * n + (i2 - i0)
        A = self.supercell_vectors_um
        shift = q[..., None] * A[1] + p[..., None] * A[0]
        if bad.any():
            cell = np.where(bad, 0, cell)
            shift = np.where(bad[..., None], np.nan, shift)
        return Location(cell, shift)

    def wrap_xy(self, x, y):
        """Points (x, y) [um] brought into the supercell's patch by supercell translations;
        returns ``(xw, yw)``. The surface is identical at (x, y) and (xw, yw)."""
        loc = self.locate(x, y)
        return (np.asarray(x, float) - loc.shift_um[..., 0],
                np.asarray(y, float) - loc.shift_um[..., 1])

    def periodic_cell(self):
        """The patch as the :class:`~calidea_mi.geometry.periodic.PeriodicCell` a tracer wraps
        rays in: one cell's polygon, or the rectangle of a square supercell. (A hexagonal
        supercell's outline zigzags: trace one cell, or a finite tiling, instead.)"""
        from .periodic import PeriodicCell
        if self.n_cells == 1:
            return PeriodicCell(np.asarray(self.cell_polygon_um))
        if self.lattice == "square":
            (x0, y0, _), (x1, y1, _) = self.bounds_um
            return PeriodicCell.rectangle(x0, y0, x1, y1)
        raise ValueError("a periodic hexagonal patch of several cells has a zigzag outline: use one "
                         "cell (cells=(1, 1)) or a finite tiling (periodic=False)")

    # ------------------------------------------------------------------ height and normal
    def _flat_height(self, xw, yw, cell, rho, derivatives=False):
        """Height of the flat part at wrapped points, given their cell and distance ``rho`` to
        that cell's dip centre (corrugation times the rim taper)."""
        if self.corrugation is None:
            z = np.zeros(np.shape(xw))
            return (z, z.copy(), z.copy()) if derivatives else z
        b = self.dip_clearances_um[cell]
        w, dw = _smootherstep((rho - self.dip_radii_um[cell]) / b)
        if not derivatives:
            return self.corrugation(xw, yw) * w
        f, fx, fy = self.corrugation(xw, yw, derivatives=True)
        c = self.dip_centers_um[cell]
        with np.errstate(invalid="ignore", divide="ignore"):
            gx = np.where(rho > 0, (xw - c[..., 0]) / rho, 0.0)
            gy = np.where(rho > 0, (yw - c[..., 1]) / rho, 0.0)
        dw = dw / b
        return f * w, fx * w + f * dw * gx, fy * w + f * dw * gy

    def _dip_coordinates(self, x, y):
        loc = self.locate(x, y)
        xw = np.asarray(x, float) - loc.shift_um[..., 0]
        yw = np.asarray(y, float) - loc.shift_um[..., 1]
        c = self.dip_centers_um[loc.cell]
        dx, dy = xw - c[..., 0], yw - c[..., 1]
        rho2 = dx * dx + dy * dy
        inside = rho2 < self.dip_radii_um[loc.cell] ** 2
        return loc, xw, yw, dx, dy, rho2, inside

    def height_um(self, x, y) -> np.ndarray:
        """Exact surface height z(x, y) [um] (0 on the flat part without corrugation, -d at a
        dip's bottom). Vectorised; x and y broadcast; NaN where they are not finite."""
        loc, xw, yw, dx, dy, rho2, inside = self._dip_coordinates(x, y)
        R = self.dip_sphere_radii_um[loc.cell]
        zc = self.dip_sphere_centers_um[loc.cell, 2]
        z_dip = zc - np.sqrt(np.maximum(R * R - rho2, 0.0))
        if self.corrugation is None:
            z = np.where(inside, z_dip, 0.0)
        else:
            z = np.where(inside, z_dip, self._flat_height(xw, yw, loc.cell, np.sqrt(rho2)))
        return np.where(np.isfinite(rho2), z, np.nan)

    def normal(self, x, y) -> np.ndarray:
        """Exact unit normal (..., 3) at (x, y), pointing out of the cuticle (+z on the flat
        part, towards the sphere's centre in a dip). A point exactly on a rim counts as flat."""
        loc, xw, yw, dx, dy, rho2, inside = self._dip_coordinates(x, y)
        R = self.dip_sphere_radii_um[loc.cell]
        nz_dip = np.sqrt(np.maximum(R * R - rho2, 0.0))
        if self.corrugation is None:
            gx = gy = np.zeros(np.shape(dx))
        else:
            _, gx, gy = self._flat_height(xw, yw, loc.cell, np.sqrt(rho2), derivatives=True)
        flat = np.stack([0.0 - gx, 0.0 - gy, np.ones(np.shape(dx))], axis=-1)  # no -0.0
        flat /= np.linalg.norm(flat, axis=-1, keepdims=True)
        dip = np.stack([0.0 - dx, 0.0 - dy, nz_dip], axis=-1) / R[..., None]
        n = np.where(inside[..., None], dip, flat)
        return np.where(np.isfinite(rho2)[..., None], n, np.nan)

    # ------------------------------------------------------------------ exact ray tracing
    def intersect(self, origins_um, directions, eps_um: float | None = None) -> RayHits:
        """Exact first intersection of rays with the (infinite, periodic) surface.

        Each dip is a sphere and the flat part the plane z = 0, so the hit is a plane or a
        sphere root, found without marching. Rays may start above the surface (z >= 0) or inside
        a dip (e.g. just reflected off it); a ray leaving upwards above the plane escapes.

        Parameters
        ----------
        origins_um : array_like (..., 3)
            Ray origins [um].
        directions : array_like (..., 3)
            Ray directions (need not be unit; ``t`` is in units of their length).
        eps_um : float, optional
            Self-intersection tolerance [um] (default 1e-9 a): hits closer than this to the
            origin are ignored.

        Returns
        -------
        RayHits

        Raises
        ------
        ValueError
            With corrugation (the bumpy flat part has no closed-form intersection: trace the
            mesh instead).
        """
        if self.corrugation is not None:
            raise ValueError("intersect() is exact only without corrugation "
                             f"(corrugation_um = {self.corrugation_um:g}); trace the mesh")
        o, d, eps = self._ray_arrays(origins_um, directions, eps_um)
        shape = o.shape[:-1]
        t_hit = np.full(shape, np.inf)
        cell_hit = np.full(shape, -1, np.int64)
        centre_hit = np.zeros(shape + (3,))
        in_dip = np.zeros(shape, bool)

        # 1. rays starting inside a dip's volume (below the plane, within the rim)
        start_in, ok, t_far, cell, centre = self._exit_from_dip(o, d, eps)
        t_hit = np.where(ok, t_far, t_hit)
        cell_hit = np.where(ok, cell, cell_hit)
        centre_hit = np.where(ok[..., None], centre, centre_hit)
        in_dip |= ok

        # 2. rays from above going down: the plane, or the dip whose opening they cross
        dip_hit, flat_hit, t_dip, t0, cell0, centre0 = self._entry_from_above(o, d, eps, start_in)
        t_hit = np.where(dip_hit, t_dip, np.where(flat_hit, t0, t_hit))
        cell_hit = np.where(dip_hit | flat_hit, cell0, cell_hit)
        centre_hit = np.where(dip_hit[..., None], centre0, centre_hit)
        in_dip |= dip_hit
        return self._ray_hits(o, d, t_hit, cell_hit, centre_hit, in_dip)

    def _ray_arrays(self, origins_um, directions, eps_um):
        """Broadcast (..., 3) origins and directions and the tolerance of :meth:`intersect`;
        non-finite rays are replaced by rays going up from z = 1, so they miss."""
        o = np.asarray(origins_um, dtype=float)
        d = np.asarray(directions, dtype=float)
        o, d = np.broadcast_arrays(o, d)
        if o.shape[-1] != 3:
            raise ValueError(f"origins_um and directions must end in 3 components, got shape "
                             f"{o.shape}")
        eps = 1e-9 * self.period_um if eps_um is None else float(eps_um)
        good = np.isfinite(o).all(-1) & np.isfinite(d).all(-1)
        if not good.all():  # non-finite rays miss: replaced by rays going up from z = 1
            o = np.where(good[..., None], o, [0.0, 0.0, 1.0])
            d = np.where(good[..., None], d, [0.0, 0.0, 1.0])
        return o, d, eps

    def _sphere_centres_um(self, loc: Location) -> np.ndarray:
        """Centres (..., 3) [um] of the located cells' dip spheres, at the points' own periodic
        image (the supercell shift added back)."""
        centre = self.dip_sphere_centers_um[loc.cell].copy()
        centre[..., :2] += loc.shift_um
        return centre

    def _exit_from_dip(self, o, d, eps):
        """Rays starting inside a dip's volume (below the plane, within the rim) meet its sphere
        from inside, at the far root; a root above the plane does not count (the ray leaves
        through the opening). Returns ``(start_in, hit, t, cell, sphere_centre)``."""
        loc, _, _, _, _, _, inside = self._dip_coordinates(o[..., 0], o[..., 1])
        start_in = inside & (o[..., 2] < eps)
        centre = self._sphere_centres_um(loc)
        t_far = _sphere_exit(o, d, centre, self.dip_sphere_radii_um[loc.cell])
        z_far = o[..., 2] + t_far * d[..., 2]
        ok = start_in & (t_far > eps) & (z_far <= eps)
        return start_in, ok, t_far, loc.cell, centre

    def _entry_from_above(self, o, d, eps, start_in):
        """Rays at or above the plane going down (not ``start_in``) cross z = 0 at ``t0``: inside
        a dip's opening they go on to its sphere (far root), elsewhere they hit the plane.
        Returns ``(dip_hit, flat_hit, t_dip, t0, cell, sphere_centre)``."""
        down = ~start_in & (o[..., 2] >= -eps) & (d[..., 2] < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = np.where(down, -o[..., 2] / d[..., 2], np.inf)
        t0 = np.maximum(t0, 0.0)
        p0 = o + np.where(down, t0, 0.0)[..., None] * d
        loc0, _, _, _, _, _, inside0 = self._dip_coordinates(p0[..., 0], p0[..., 1])
        centre0 = self._sphere_centres_um(loc0)
        t_dip = _sphere_exit(o, d, centre0, self.dip_sphere_radii_um[loc0.cell])
        dip_hit = down & inside0
        flat_hit = down & ~inside0 & (t0 > eps)
        return dip_hit, flat_hit, t_dip, t0, loc0.cell, centre0

    def _ray_hits(self, o, d, t_hit, cell_hit, centre_hit, in_dip) -> RayHits:
        """Hit points and normals (the sphere's, towards its centre, in a dip; +z on the plane;
        NaN for a miss) of the parameters found by :meth:`intersect`."""
        hit = np.isfinite(t_hit)
        pts = np.where(hit[..., None], o + np.where(hit, t_hit, 0.0)[..., None] * d, np.nan)
        R = self.dip_sphere_radii_um[np.maximum(cell_hit, 0)]
        n_dip = (centre_hit - pts) / R[..., None]
        normals = np.where(in_dip[..., None], n_dip,
                           np.where(hit[..., None], np.array([0.0, 0.0, 1.0]), np.nan))
        return RayHits(t_hit, pts, normals, cell_hit, in_dip)

    def describe(self) -> str:
        """A one-paragraph human-readable summary."""
        shape = "hemispheres" if self.is_hemisphere else (
            f"spherical caps (depth {self.dip_depth_um:g} um, sphere radius "
            f"{self.sphere_radius_um:g} um)")
        s = (f"{self.lattice} lattice, a = {self.period_um:g} um, r = {self.radius_um:g} um "
             f"{shape}; {self.cells[0]}x{self.cells[1]} cells")
        if self.center_jitter_um or self.radius_jitter_um:
            s += (f"; jitter: centres <= {self.center_jitter_um:g} um, radii +-"
                  f"{self.radius_jitter_um:g} um")
        if self.corrugation_um:
            s += (f"; corrugation RMS {self.corrugation_um:g} um (peak-to-valley "
                  f"{self.corrugation_peak_to_valley_um:.3g} um), correlation length "
                  f"{self.corrugation_length_um:g} um")
        if self.center_jitter_um or self.radius_jitter_um or self.corrugation_um:
            s += f"; seed {self.seed}"
        return s


def _sphere_exit(o, d, centre, R):
    """Larger root t of |o + t d - centre| = R (NaN-free: -inf where the line misses)."""
    oc = o - centre
    A = np.sum(d * d, axis=-1)
    B = np.sum(oc * d, axis=-1)
    C = np.sum(oc * oc, axis=-1) - R * R
    disc = B * B - A * C
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        # numerically stable larger root: q = -(B + sign(B) sq); roots q/A and C/q
        q = -(B + np.copysign(sq, B))
        r1 = np.where(A > 0, q / A, -np.inf)
        r2 = np.where(q != 0, C / q, -np.inf)
    t = np.maximum(r1, r2)
    return np.where(disc >= 0, t, -np.inf)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a
