"""The flat part of a periodic dimple lattice, treated exactly: a control variate for the
forward engine.

A source ray whose origin (z = z_top, brought into the cell) lies on the flat part, outside
every dip's opening disk, meets the flat ground first and its reflection leaves at once in the
specular direction: its one-bounce contribution is the same for all such rays, ``v`` (per
wavelength node), the flat stack's polarized response. The number of such rays in a batch
fluctuates (it is most of the noise at the flat stack's reflection peak), but its expectation
is known exactly: the area of the flat part inside the beam's footprint over the footprint's
area (or over the cell's, for ``illumination="cell"``). The engine post-stratifies each batch
with that exact share (:meth:`FlatControl.combine`): the flat part's and the dips' count noise
are gone, whatever the mesh does near the rims (a ratio estimator: its bias is of order 1/N,
far below the error bars). The flat part's rays need tracing only for what their refracted
successors bring back: the engine traces every k-th of them (:meth:`FlatControl.thin`).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["disk_polygon_area", "in_flat_part", "flat_share"]


def _segment_disk_area(a, b, r: float) -> float:
    """Signed area of the disk of radius ``r`` at the origin intersected with the triangle
    (origin, a, b)."""
    def sector(p, q):
        return 0.5 * r * r * math.atan2(p[0] * q[1] - p[1] * q[0], p[0] * q[0] + p[1] * q[1])

    d = b - a
    A, B, C = d @ d, a @ d, a @ a - r * r
    if A == 0.0:
        return 0.0
    disc = B * B - A * C
    if disc <= 0.0:                       # the segment's line misses the disk
        return sector(a, b)
    s = math.sqrt(disc)
    t0, t1 = max(0.0, (-B - s) / A), min(1.0, (-B + s) / A)
    if t0 >= t1:                          # the segment lies outside the disk
        return sector(a, b)
    p, q = a + t0 * d, a + t1 * d         # the part of the segment inside the disk
    return sector(a, p) + 0.5 * (p[0] * q[1] - p[1] * q[0]) + sector(q, b)


def disk_polygon_area(center, radius: float, polygon) -> float:
    """Exact area of a disk intersected with a simple polygon (N, 2), counter-clockwise."""
    P = np.asarray(polygon, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    return sum(_segment_disk_area(P[i], P[(i + 1) % len(P)], float(radius)) for i in range(len(P)))


def in_flat_part(xy, dips) -> np.ndarray:
    """Whether points (N, 2) of the cell lie outside every dip disk (``dips``: (K, 3) x, y, r)."""
    flat = np.ones(len(xy), dtype=bool)
    for x, y, r in dips:
        flat &= (xy[:, 0] - x) ** 2 + (xy[:, 1] - y) ** 2 >= r * r
    return flat


#: the most cells a footprint's exact flat share visits (one by one, in Python: ~1 s); a beam
#: over more (the paper's 200-um beam beyond ~89.997 deg) is sampled without the control variate
MAX_FOOTPRINT_CELLS = 200_000


def flat_share(dips, cell, footprint=None) -> float | None:
    """Exact expected fraction of source rays on the flat part: over the cell (``footprint``
    None, ``illumination="cell"``) or over a convex footprint polygon (N, 2) of true positions,
    the dips repeating with the cell's lattice; None for a footprint over more than
    ``MAX_FOOTPRINT_CELLS`` cells."""
    dips = np.asarray(dips, dtype=np.float64).reshape(-1, 3)
    if footprint is None:
        return _share(1.0 - float(np.sum(math.pi * dips[:, 2] ** 2)) / cell.area_um2)
    from ..geometry.periodic import counter_clockwise
    fp, area = counter_clockwise(footprint)
    # a translated disk meets the footprint only if its centre is within r of it
    translates = cell.translates_near_polygon(fp, _disk_reach(dips, cell), MAX_FOOTPRINT_CELLS)
    if translates is None:
        return None
    lo, hi = fp.min(axis=0), fp.max(axis=0)
    covered = 0.0
    for x0, y0, r in dips:
        centres = translates + (x0, y0)
        near = np.all((lo <= centres + r) & (centres - r <= hi), axis=1)   # the disk's box meets the footprint's
        covered += sum(disk_polygon_area(c, r, fp) for c in centres[near])
    return _share(1.0 - covered / area)


def _disk_reach(dips, cell) -> float:
    """How far from the cell's centre the disks ``dips`` reach (0 without disks)."""
    return float(np.max(np.hypot(dips[:, 0] - cell.center_um[0], dips[:, 1] - cell.center_um[1])
                        + dips[:, 2], initial=0.0))


def _share(x: float) -> float:
    """``x`` as a share in [0, 1]: a footprint inside one dip gave 1 - covered / area =
    -2.2e-16, and the control variate then made the whole spectrum negative. Anything beyond
    rounding is a bug, not clipped (overlapping disks are refused before: :func:`disks_overlap`)."""
    if not -1e-9 <= x <= 1.0 + 1e-9:
        raise RuntimeError(f"flat share {x!r} outside [0, 1] (internal error)")
    return min(max(x, 0.0), 1.0)


def disks_overlap(dips, cell) -> bool:
    """Whether any two of the disks ``dips`` (K, 3: x, y, r), repeated with the cell's lattice,
    overlap: the flat share subtracts their areas, so it holds only for disjoint disks."""
    dips = np.asarray(dips, dtype=np.float64).reshape(-1, 3)
    shifts = cell.translates_within(cell.center_um, 2.0 * _disk_reach(dips, cell))
    for a in range(len(dips)):
        for b in range(len(dips)):
            d = np.hypot(*(dips[b, :2] + shifts - dips[a, :2]).T)
            if a == b:
                d = d[np.any(shifts != 0.0, axis=1)]                  # its own images only
            if np.any(d < dips[a, 2] + dips[b, 2]):
                return True
    return False


def _flat_point(dips, cell) -> np.ndarray:
    """A point of the cell as far from every dip rim and cell side as a 64 x 64 grid finds."""
    lo, hi = cell.polygon_um.min(axis=0), cell.polygon_um.max(axis=0)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 64), np.linspace(lo[1], hi[1], 64)), -1).reshape(-1, 2)
    n, h, _ = cell.edges()
    clear = np.min(h[None, :] - g @ n.T, axis=1)
    for x, y, r in dips:
        clear = np.minimum(clear, np.hypot(g[:, 0] - x, g[:, 1] - y) - r)
    return g[np.argmax(clear)]


class FlatControl:
    """The flat part's control variate of one engine (see the module docstring): the exact
    ``share`` of source rays on the flat part and their one-bounce contribution ``v``
    (direction bins, wavelength nodes)."""

    def __init__(self, dips, share: float, v: np.ndarray):
        self.dips, self.share, self.v = np.asarray(dips, dtype=np.float64).reshape(-1, 3), float(share), v

    def flat(self, rays) -> np.ndarray:
        """Which source rays of a chunk start on the flat part."""
        return in_flat_part(rays.origins_um[:, :2], self.dips)

    def thin(self, rays, k: int, offset: int):
        """Every k-th flat-part ray of a batch (counting from ``offset``, random in [0, k):
        the flat rays of earlier chunks included, so chunking changes nothing), weighted k;
        the others all kept. Unbiased (each flat ray is kept with probability 1/k): the flat
        rays' contribution beyond the exact one-bounce ``v`` (their refracted successors,
        rarely detected) is then estimated from fewer rays. Returns (rays, new offset)."""
        flat = self.flat(rays)
        if k <= 1 or not len(self.dips) or not np.any(flat):
            return rays, offset
        keep_flat = (np.cumsum(flat) + offset) % k == 0
        offset = int((offset + np.count_nonzero(flat)) % k)
        keep = ~flat | (flat & keep_flat)
        weight = np.where(flat, float(k), 1.0) * (1.0 if rays.weight is None else rays.weight)
        return rays.subset(keep, weight[keep]), offset

    def combine(self, totals, power, n: int) -> np.ndarray:
        """A batch's estimate per source ray (4, direction bins, nodes) from its totals per
        stratum (4, bins, [dips, flat], nodes) and the strata's traced power (weights' sums):
        post-stratified with the exact share, the flat part's one-bounce ``v`` exact,
        ``share (v + mean_flat(f - v)) + (1 - share) mean_dips(f)``. (A perfect mirror gives
        exactly 1.) Where a stratum got no ray, the control-variate form
        ``mean(f) - (n_flat / n - share) v`` instead."""
        s, (p_dip, p_flat) = self.share, power
        if p_flat > 0 and (p_dip > 0 or s >= 1.0):
            # share (v + mean_flat(f - v)) = share mean_flat(f): written so, no cancellation
            # (the difference form gave -1e-16 where f = 0)
            # (two passes over the (4, bins, nodes) arrays: a goniometer's are ~40 MB)
            out = totals[:, :, 1] * (s / p_flat)
            if p_dip > 0:
                out += totals[:, :, 0] * ((1.0 - s) / p_dip)
            return out
        one = np.zeros_like(totals[:, :, 0])
        one[0], one[1] = self.v, self.v
        return (totals.sum(axis=2) - (p_flat - n * s) * one) / n

    @classmethod
    def build(cls, engine) -> "FlatControl | None":
        """For a periodic sample with a known flat part, a collimated hexagonal beam (or
        ``illumination="cell"``) and one stack; None otherwise, or where rays on the flat part
        would not all contribute the same (a detector edge near the specular direction)."""
        from .rays import SourceRays, SourceSampler
        from .tree import TreeTracer
        smp, src = engine.sample, engine.source
        dips = getattr(smp, "flat_dips_um", None)
        if dips is None or smp.cell is None or len(smp.stacks) != 1:
            return None
        footprint = None
        if engine.illumination == "source":
            if src.focus_um is not None or src.shape != "hexagon":
                return None
            footprint = src.footprint_um(smp.z_top_um)
            true_xy = np.vstack([footprint, footprint.mean(axis=0)])
        else:
            true_xy = smp.cell.polygon_um
        # the flat part the rays meet: outside the rims by the rays' sideways travel from
        # z_top down to the ground (the indicator need not match the mesh; a margin keeps
        # the rays it counts exactly flat)
        d = src.beam_direction
        margin = 1.01 * max(smp.z_top_um, 0.0) * math.hypot(d[0], d[1]) / abs(d[2]) + 1e-3
        dips = np.asarray(dips, dtype=np.float64).reshape(-1, 3) + [0.0, 0.0, margin]
        if disks_overlap(dips, smp.cell):          # the rims (with the margin) touch: no exact share
            return None
        share = flat_share(dips, smp.cell, footprint)
        if share is None:                          # a footprint over too many cells
            return None
        y = _flat_point(dips, smp.cell)
        _, shift = smp.cell.wrap(true_xy - y + smp.cell.center_um)
        k = len(shift)
        dirs = np.tile(src.beam_direction, (k, 1))
        sampler = SourceSampler(src, smp, engine.illumination, 0)
        e1 = sampler._reference_axes(dirs)
        S1, S2 = sampler._stokes(dirs, e1)
        origins = np.column_stack([np.tile(y, (k, 1)), np.full(k, smp.z_top_um)])
        probe = TreeTracer(engine.mi, smp, engine.directions, engine._band_mean, engine.tracer.eta,
                           transmission=False, max_bounces=1, collapse=engine.collapse, max_events=8)
        n_dir = engine.directions.direction_bins
        vs = []
        for i in range(k):
            rays = SourceRays(origins[i:i + 1], dirs[i:i + 1], np.column_stack([shift[i:i + 1], [0.0]]),
                              e1[i:i + 1], S1[i:i + 1], S2[i:i + 1])
            vs.append(engine.optics.binned_spectra(probe.trace(rays), n_dir)[1])
        v = vs[0]
        if not all(np.allclose(x, v, rtol=1e-5, atol=1e-9) for x in vs[1:]):
            return None
        return cls(dips, share, v)
