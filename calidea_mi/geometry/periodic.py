"""Lattice periodicity for tracers, one owner: a cell that tiles the plane, wrapping points into
it and stepping rays across its sides (NumPy and Dr.Jit).

A :class:`PeriodicCell` is a centrally symmetric convex polygon (a rectangle patch, a hexagonal
Wigner-Seitz cell) that tiles the plane by the translations between its opposite edges; it is
then the Voronoi cell of that lattice, so bringing a point into the cell is a nearest-lattice-
point problem with an exact, loop-free answer (:meth:`PeriodicCell.wrap`), however far away the
point is. :class:`calidea_mi.geometry.DimpleLattice` gives its patch's cell
(:meth:`~calidea_mi.geometry.DimpleLattice.periodic_cell`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PeriodicCell", "signed_area_um2", "counter_clockwise"]


def signed_area_um2(polygon_um) -> float:
    """The shoelace area of a polygon (N, 2): positive when counter-clockwise."""
    x, y = np.asarray(polygon_um, dtype=np.float64).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def counter_clockwise(polygon_um) -> tuple[np.ndarray, float]:
    """(the polygon (N, 2) in counter-clockwise order, its area)."""
    p = np.asarray(polygon_um, dtype=np.float64)
    area = signed_area_um2(p)
    return (p, area) if area >= 0 else (p[::-1], -area)


@dataclass(frozen=True)
class PeriodicCell:
    """A centrally symmetric convex cell in the xy-plane, ``polygon_um`` (N, 2), counter-
    clockwise. A ray leaving through edge e re-enters through the opposite edge, shifted by
    ``2 (h_e - n_e . c) n_e`` (n_e: outward normal, h_e: the edge's offset, c: the centroid)."""

    polygon_um: np.ndarray

    def __post_init__(self):
        p = np.asarray(self.polygon_um, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) not in (4, 6) or not np.all(np.isfinite(p)):
            raise ValueError(f"polygon_um must be a finite (4 or 6, 2) array (a parallelogram or a "
                             f"hexagon), got shape {p.shape}")
        object.__setattr__(self, "polygon_um", p)
        n, h, T = self.edges()
        half = len(p) // 2
        if not np.allclose(T[:half], -T[half:], atol=1e-9 * np.abs(p).max()):
            raise ValueError("the cell polygon must be centrally symmetric (opposite edges parallel and equal)")

    @classmethod
    def rectangle(cls, x0: float, y0: float, x1: float, y1: float) -> "PeriodicCell":
        return cls(np.array([[x1, y0], [x1, y1], [x0, y1], [x0, y0]]))

    def edges(self):
        """(outward normals (N, 2), offsets h (N,), translations (N, 2)) of the edges."""
        cached = self.__dict__.get("_edges")
        if cached is not None:
            return cached
        out = self._edges_of_polygon()
        object.__setattr__(self, "_edges", out)
        return out

    def _edges_of_polygon(self):
        p = self.polygon_um
        t = np.roll(p, -1, axis=0) - p
        n = np.stack([t[:, 1], -t[:, 0]], axis=1)            # outward for counter-clockwise order
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        h = np.einsum("ij,ij->i", n, p)
        depth = h - n @ self.center_um
        if np.any(depth <= 0):
            raise ValueError("the cell polygon must be convex and counter-clockwise")
        return n, h, 2 * depth[:, None] * n

    @property
    def center_um(self) -> np.ndarray:
        return self.polygon_um.mean(axis=0)

    @property
    def lattice_vectors_um(self) -> np.ndarray:
        """Two independent translations (2, 2) that generate the lattice of the cell."""
        _, _, T = self.edges()
        a1 = T[0]
        for a2 in T[1:]:
            if abs(a1[0] * a2[1] - a1[1] * a2[0]) > 1e-9 * (a1 @ a1):
                return np.array([a1, a2])
        raise ValueError("degenerate cell")  # pragma: no cover - excluded by the checks above

    @property
    def area_um2(self) -> float:
        return signed_area_um2(self.polygon_um)

    def translates_within(self, point_um, reach_um: float) -> np.ndarray:
        """Every lattice translation t (M, 2) that brings the cell's centre within ``reach_um``
        of ``point_um`` (|c + t - point| <= reach), lattice index i-major then j. One owner for
        the searches over neighbouring cells: the index ranges follow from the inverse lattice
        (|k_i - k0_i| <= reach |column i of A^-1|), exact for skewed (hexagonal) lattices too."""
        A = self.lattice_vectors_um
        inv = np.linalg.inv(A)
        rel = np.asarray(point_um, dtype=np.float64) - self.center_um
        k0 = rel @ inv
        span = float(reach_um) * np.linalg.norm(inv, axis=0)
        lo, hi = np.floor(k0 - span).astype(int), np.ceil(k0 + span).astype(int)
        i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1.0), np.arange(lo[1], hi[1] + 1.0), indexing="ij")
        t = np.column_stack([i.ravel(), j.ravel()]) @ A
        return t[np.linalg.norm(t - rel, axis=1) <= reach_um]

    def translates_near_polygon(self, polygon_um, margin_um: float, limit: int) -> np.ndarray | None:
        """The lattice translations t (M, 2) whose cell centre c + t lies within ``margin_um``
        of the convex polygon ``polygon_um`` (N, 2) (a superset: its edges moved out by the
        margin), row by row of the lattice (the paper's beam at 89.99 deg: a footprint 17 000
        cells long, 44 000 of them, where the disk around it holds 2.3e8); None when there
        would be more than ``limit``."""
        p, _ = counter_clockwise(polygon_um)
        e = np.roll(p, -1, axis=0) - p
        n = np.column_stack([e[:, 1], -e[:, 0]]) / np.hypot(e[:, 0], e[:, 1])[:, None]   # outward
        h = np.einsum("ij,ij->i", n, p) + float(margin_um) - n @ self.center_um
        A = self.lattice_vectors_um
        k = (p - self.center_um) @ np.linalg.inv(A)
        span = float(margin_um) * np.linalg.norm(np.linalg.inv(A), axis=0)
        rows = np.arange(np.floor(k[:, 0].min() - span[0]), np.ceil(k[:, 0].max() + span[0]) + 1.0)
        a1, a2 = n @ A[0], n @ A[1]                  # edge e: a1 i + a2 j <= h
        rhs = h[None, :] - rows[:, None] * a1[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / a2[None, :]
        flat = np.abs(a2) < 1e-12 * np.abs(A).max()
        lo = np.max(np.where(a2 < 0, bound, -np.inf)[:, ~flat], axis=1, initial=-np.inf)
        hi = np.min(np.where(a2 > 0, bound, np.inf)[:, ~flat], axis=1, initial=np.inf)
        ok = np.all(rhs[:, flat] >= 0, axis=1) & np.isfinite(lo) & np.isfinite(hi)
        lo, hi = np.ceil(np.where(ok, lo, 0.0)), np.floor(np.where(ok, hi, -1.0))
        count = np.maximum(hi - lo + 1, 0).astype(np.int64)
        if count.sum() > limit:
            return None
        i = np.repeat(rows, count)
        j = np.repeat(lo, count) + (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
        return np.column_stack([i, j]) @ A

    def contains(self, xy) -> np.ndarray:
        n, h, _ = self.edges()
        return np.all(np.asarray(xy) @ n.T <= h[None, :] + 1e-9, axis=-1)

    def wrap(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 2) brought into the cell by lattice translations: ``(wrapped, shift)``
        with ``wrapped + shift = xy``. Exact for any distance (nearest lattice point, found
        from the rounded lattice coordinates and their neighbours)."""
        xy = np.asarray(xy, dtype=np.float64)
        A = self.lattice_vectors_um                         # rows a1, a2
        rel = xy - self.center_um
        base = np.floor(rel @ np.linalg.inv(A))
        # the 16 lattice points around the parallelogram holding each point, all at once
        steps = np.array([(i, j) for i in (-1.0, 0.0, 1.0, 2.0) for j in (-1.0, 0.0, 1.0, 2.0)]) @ A
        near = (base @ A)[..., None, :] + steps                                     # (..., 16, 2)
        diff = rel[..., None, :] - near
        best = np.argmin(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1], axis=-1)
        shift = np.take_along_axis(near, best[..., None, None], axis=-2)[..., 0, :]
        return xy - shift, shift

    def wrap_drjit(self, Float64, x, y):
        """:meth:`wrap` in a Dr.Jit kernel (``Float64`` arrays ``x``, ``y``): the wrapped
        coordinates and the shift, ``(wx, wy, sx, sy)``."""
        import drjit as dr
        A = self.lattice_vectors_um
        inv = np.linalg.inv(A)
        cx, cy = (float(c) for c in self.center_um)
        rx, ry = x - cx, y - cy
        fi = dr.floor(rx * float(inv[0, 0]) + ry * float(inv[1, 0]))
        fj = dr.floor(rx * float(inv[0, 1]) + ry * float(inv[1, 1]))
        bx = fi * float(A[0, 0]) + fj * float(A[1, 0])
        by = fi * float(A[0, 1]) + fj * float(A[1, 1])
        best, sx, sy = dr.full(Float64, dr.inf, dr.width(x)), dr.zeros(Float64, dr.width(x)), dr.zeros(Float64, dr.width(x))
        for di in (-1.0, 0.0, 1.0, 2.0):
            for dj in (-1.0, 0.0, 1.0, 2.0):
                tx, ty = bx + float(di * A[0, 0] + dj * A[1, 0]), by + float(di * A[0, 1] + dj * A[1, 1])
                d2 = dr.square(rx - tx) + dr.square(ry - ty)
                better = d2 < best
                best, sx, sy = dr.select(better, d2, best), dr.select(better, tx, sx), dr.select(better, ty, sy)
        return x - sx, y - sy, sx, sy

    def exit_drjit(self, mi, o, d):
        """Where rays (Dr.Jit ``Vector3f`` origins inside the cell, directions) leave the
        vertical prism over the cell: ``(t_wall, translation)``, the translation being the
        lattice vector that brings the exit point back in (0 and inf for vertical rays)."""
        import drjit as dr
        F = mi.Float
        t_wall = dr.full(F, dr.inf, dr.width(o.x))
        tx, ty = dr.zeros(F, dr.width(o.x)), dr.zeros(F, dr.width(o.x))
        for (nx, ny), h, (Tx, Ty) in zip(*(np.asarray(e).tolist() for e in self.edges())):
            dn = d.x * nx + d.y * ny
            t = (h - (o.x * nx + o.y * ny)) / dn
            better = (dn > 0) & (t < t_wall)
            t_wall = dr.select(better, t, t_wall)
            tx, ty = dr.select(better, Tx, tx), dr.select(better, Ty, ty)
        return t_wall, mi.Vector3f(tx, ty, 0.0)
