"""Phase 0 of the forward engine: the source's rays (Appendix, "light-source element").

Ray origins are scrambled Sobol points over the source's cross-section (or over one cell of a
periodic sample for ``illumination="cell"``), drawn in chunks from one continuing sequence per
batch, so that the points do not depend on how a batch is cut into chunks. Each ray starts on
the plane z = z_top of the sample, brought into the periodic cell if there is one, with its
polarization as a Stokes vector on its own reference axis (:mod:`calidea_mi.optics.polarization`).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..jit_arrays import aligned
from .sample import ForwardSample
from .setup import Source

__all__ = ["SourceRays", "SourceSampler", "EntryDensity", "ILLUMINATIONS"]

ILLUMINATIONS = ("source", "cell")


@dataclass(frozen=True)
class SourceRays:
    """A chunk of source rays (NumPy, float64): origins on z = z_top, directions, the lattice
    translation already applied to the origins, the reference axis e1 and the normalized
    Stokes parameters (S1, S2) on it (S0 = 1, S3 = 0: the source is linearly polarized or not)."""

    origins_um: np.ndarray
    directions: np.ndarray
    shift_um: np.ndarray
    e1: np.ndarray
    S1: np.ndarray
    S2: np.ndarray
    #: each ray's power in units of one source ray (None: 1), e.g. for a thinned stratum
    weight: np.ndarray | None = None
    #: each ray's number in its batch's sequence (None: unknown), whatever the chunking
    index: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.origins_um)

    @staticmethod
    def concat(parts) -> "SourceRays":
        """One chunk of several chunks' rays, in order (weights 1 where a part has none)."""
        if len(parts) == 1:
            return parts[0]
        w = None
        if any(p.weight is not None for p in parts):
            w = np.concatenate([np.ones(len(p)) if p.weight is None else p.weight for p in parts])
        cat = [np.concatenate([getattr(p, f) for p in parts]) for f in
               ("origins_um", "directions", "shift_um", "e1", "S1", "S2")]
        index = None if any(p.index is None for p in parts) else np.concatenate([p.index for p in parts])
        return SourceRays(*cat, w, index)

    def subset(self, keep, weight=None) -> "SourceRays":
        """The rays where ``keep``, with the given weights (or theirs)."""
        w = weight if weight is not None else (None if self.weight is None else self.weight[keep])
        return SourceRays(self.origins_um[keep], self.directions[keep], self.shift_um[keep], self.e1[keep],
                          self.S1[keep], self.S2[keep], w, None if self.index is None else self.index[keep])


def _wrap(cell, xy):
    """The cell's wrap (NumPy in, NumPy out) through its Dr.Jit kernel where a JIT variant is
    set (~50x faster for a chunk), else NumPy."""
    import drjit as dr
    import mitsuba as mi
    if mi.variant() is None or not dr.is_jit_v(mi.Float64):
        return cell.wrap(xy)
    F = mi.Float64
    out = cell.wrap_drjit(F, F(aligned(xy[:, 0], np.float64)), F(aligned(xy[:, 1], np.float64)))
    dr.eval(out)
    wrapped, shift = np.empty((len(xy), 2)), np.empty((len(xy), 2))
    for col, v in zip((wrapped[:, 0], wrapped[:, 1], shift[:, 0], shift[:, 1]), out):
        col[:] = np.asarray(v, dtype=np.float64)
    return wrapped, shift


class EntryDensity:
    """A piecewise-constant density of entry points over the unit square (a cell's primitive
    parallelogram in its lattice coordinates): ``values`` (G1, G2), >= 0, normalized here.
    :meth:`warp` maps uniform points onto it row by row (the first coordinate picks a row by
    its marginal, the second a column by the row's conditional, each rescaled inside the
    chosen interval: continuous within a row, so low-discrepancy points stay well spread) and
    gives each point the weight uniform / density, so that weighted sums keep the uniform
    expectation (importance sampling)."""

    def __init__(self, values):
        if isinstance(values, EntryDensity):
            values = values.p
        v = np.array(values, dtype=np.float64)
        if v.ndim != 2 or min(v.shape) < 1:
            raise ValueError(f"entry_density must be a 2-D array (G1, G2), got shape {v.shape}")
        bad = np.argwhere(~(np.isfinite(v) & (v >= 0)))
        if len(bad):
            raise ValueError(f"entry_density must be finite and >= 0, got {float(v[tuple(bad[0])])!r} at "
                             f"{tuple(int(i) for i in bad[0])}")
        if not v.sum() > 0:
            raise ValueError("entry_density must be positive somewhere, got all zeros")
        self.p = v / v.sum()
        self.rows = self.p.sum(axis=1)
        self._row_cdf = np.concatenate([[0.0], np.cumsum(self.rows)])
        with np.errstate(invalid="ignore", divide="ignore"):
            cond = np.where(self.rows[:, None] > 0, self.p / self.rows[:, None], 0.0)
        self._col_cdf = np.concatenate([np.zeros((len(v), 1)), np.cumsum(cond, axis=1)], axis=1)

    def warp(self, u01) -> tuple:
        """(points (N, 2) in [0, 1)^2 drawn from the density, their weights 1 / (G1 G2 p))."""
        G1, G2 = self.p.shape
        u, v = u01[:, 0], u01[:, 1]
        i = np.clip(np.searchsorted(self._row_cdf, u, side="right") - 1, 0, G1 - 1)
        i = np.where(self.rows[i] > 0, i, np.argmax(self.rows))     # (u on a zero row's edge)
        x = (i + np.clip((u - self._row_cdf[i]) / self.rows[i], 0.0, np.nextafter(1.0, 0.0))) / G1
        cdf = self._col_cdf[i]
        j = np.clip((cdf <= v[:, None]).sum(axis=1) - 1, 0, G2 - 1)
        pij = self.p[i, j]
        j = np.where(pij > 0, j, np.argmax(self.p[i], axis=1))
        pij = self.p[i, j]
        y = (j + np.clip((v - cdf[np.arange(len(v)), j]) * self.rows[i] / pij, 0.0, np.nextafter(1.0, 0.0))) / G2
        return np.column_stack([x, y]), 1.0 / (G1 * G2 * pij)


class SourceSampler:
    """Draws the rays of one batch chunk by chunk (``next(n)``), from the batch's seed;
    ``entry`` (an :class:`EntryDensity`, ``illumination="cell"`` only) warps the entry points
    and weights the rays."""

    def __init__(self, source: Source, sample: ForwardSample, illumination: str, seed: int,
                 stratify: bool = False, entry: EntryDensity | None = None):
        from scipy.stats import qmc
        self.source, self.sample, self.illumination = source, sample, illumination
        self.entry = entry if illumination == "cell" else None
        self.strata = _CellStrata.of(source, sample) if stratify and illumination == "source" else None
        self._sobol = qmc.Sobol(2 if self.strata is None else 3, scramble=True, seed=int(seed))
        self._drawn = 0

    def next(self, n: int) -> SourceRays:
        """The next ``n`` points of the batch's sequence as rays (numbered, ``SourceRays.index``)."""
        with warnings.catch_warnings():
            # Sobol's balance is best for power-of-2 batches; other sizes are still valid QMC
            warnings.filterwarnings("ignore", message="The balance properties of Sobol")
            u01 = self._sobol.random(n)
        index = np.arange(self._drawn, self._drawn + n, dtype=np.int64)
        self._drawn += n
        if self.strata is not None:
            return self._stratified_rays(u01, index)
        weight = None
        if self.entry is not None:
            u01, weight = self.entry.warp(u01)
        if self.illumination == "cell":
            p, d = self._cell_rays(u01)
        else:
            p, d = self._beam_rays(u01)
        shift = np.zeros((n, 3))
        cell = self.sample.cell
        if cell is not None:
            p[:, :2], shift[:, :2] = _wrap(cell, p[:, :2])
        if self.illumination == "cell" or self.source.focus_um is None:
            _, e1, S1, S2 = self._collimated(n)
        else:
            e1 = self._reference_axes(d)
            S1, S2 = self._stokes(d, e1)
        return SourceRays(p, d, shift, e1, S1, S2, weight, index)

    def _stratified_rays(self, u01, index) -> SourceRays:
        """The beam's rays drawn cell by cell (see :class:`_CellStrata`)."""
        xy, _ = _wrap(self.sample.cell, self._cell_rays(u01)[0][:, :2])
        shift, weight = self.strata.translate(xy, u01[:, 2])
        keep = weight > 0
        xy, shift, weight, index = xy[keep], shift[keep], weight[keep], index[keep]
        n = len(xy)
        p = np.empty((n, 3))
        p[:, :2], p[:, 2] = xy, self.sample.z_top_um
        s3 = np.zeros((n, 3))
        s3[:, :2] = shift
        d, e1, S1, S2 = self._collimated(n)
        return SourceRays(p, d, s3, e1, S1, S2, weight, index)

    def _collimated(self, n: int):
        """Directions, reference axes and (S1, S2) of ``n`` rays of the collimated beam: one
        ray's, broadcast (read-only views: every ray of the beam has the same)."""
        d = self.source.beam_direction[None, :].astype(np.float64)
        e1 = self._reference_axes(d)
        S1, S2 = self._stokes(d, e1)
        return (np.broadcast_to(d, (n, 3)), np.broadcast_to(e1, (n, 3)), np.broadcast_to(S1, (n,)),
                np.broadcast_to(S2, (n,)))

    def _cell_rays(self, u01):
        """Uniform over a primitive parallelogram of the lattice (it covers the cell once)."""
        a1, a2 = self.sample.cell.lattice_vectors_um
        p = np.empty((len(u01), 3))
        p[:, :2] = self.sample.cell.center_um + (u01[:, :1] - 0.5) * a1 + (u01[:, 1:2] - 0.5) * a2
        p[:, 2] = self.sample.z_top_um
        return p, np.broadcast_to(self.source.beam_direction.astype(np.float64), (len(u01), 3))

    def _beam_rays(self, u01):
        """Over the source's hexagon or disk, collimated or aimed at the focal point, then
        carried to the plane z = z_top."""
        src = self.source
        u, v, _ = src.frame()
        if src.shape == "hexagon":
            k = np.minimum((u01[:, 0] * 3).astype(int), 2)
            f = u01[:, 0] * 3 - k
            ang = np.pi / 3 * (2 * k)
            c0 = np.stack([np.cos(ang), np.sin(ang)], 1)
            c2 = np.stack([np.cos(ang + 2 * np.pi / 3), np.sin(ang + 2 * np.pi / 3)], 1)
            loc = src.radius_um * (f[:, None] * c0 + u01[:, 1:] * c2)
        else:
            r = src.radius_um * np.sqrt(u01[:, 0])
            phi = 2 * np.pi * u01[:, 1]
            loc = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
        pts = src.center_um[None, :] + loc[:, :1] * u[None, :] + loc[:, 1:] * v[None, :]
        if src.focus_um is None:
            d = np.broadcast_to(src.beam_direction, (len(u01), 3)).copy()
        else:
            focal = src.center_um + src.focus_um * src.beam_direction
            d = focal[None, :] - pts if src.focus_um > 0 else pts - focal[None, :]
            d /= np.linalg.norm(d, axis=1, keepdims=True)
        if np.any(d[:, 2] >= 0):
            raise ValueError("some source rays do not travel towards the sample (focus_um too close?)")
        t = (self.sample.z_top_um - pts[:, 2]) / d[:, 2]
        return pts + t[:, None] * d, d

    def _reference_axes(self, d):
        """The source's 's' direction, made perpendicular to each ray."""
        _, v, _ = self.source.frame()
        e1 = v[None, :] - np.einsum("ij,j->i", d, v)[:, None] * d
        return e1 / np.linalg.norm(e1, axis=1, keepdims=True)

    def _stokes(self, d, e1):
        """(S1, S2) / S0 of the Appendix's two polarization vectors, averaged (incoherent).
        Unpolarized light is (0, 0) on every ray: the central ray's s and p vectors projected
        onto a focused ray's transverse plane lose different lengths (an "unpolarized" cone
        had been partly s-polarized: 2.3 % high on a flat stack at 40 deg)."""
        if isinstance(self.source.polarization, str) and self.source.polarization == "unpolarized":
            z = np.zeros(len(d))                               # (d: (n, 3) directions)
            return z, z.copy()
        a, b = self.source.polarization_vectors()
        e2 = np.cross(d, e1)
        a1, a2 = e1 @ a, e2 @ a
        b1, b2 = e1 @ b, e2 @ b
        j11 = 0.5 * (a1 * a1 + b1 * b1)
        j22 = 0.5 * (a2 * a2 + b2 * b2)
        j12 = 0.5 * (a1 * a2 + b1 * b2)
        s0 = j11 + j22
        return (j11 - j22) / s0, 2 * j12 / s0


#: Beams over more cells than this are drawn over their cross-section (the strata's translate
#: search grows with the footprint); above KERNEL_TRANSLATES the search runs in NumPy (one
#: unrolled Dr.Jit kernel per translate list: large lists made LLVM crash).
MAX_TRANSLATES = 400
KERNEL_TRANSLATES = 64


class _CellStrata:
    """A collimated beam on a periodic sample, drawn cell by cell: a point y uniform over the
    cell (low-discrepancy there, where the sample's structure is), one of the n(y) lattice
    translates t with y + t in the beam's footprint picked uniformly, and the weight
    n(y) A_cell / A_footprint. The same expectation as rays uniform over the footprint (the
    footprint folds onto the cell with density n(y)); the paper's beam covers ~6 cells, so
    drawing over the footprint leaves the cell's structure poorly stratified."""

    def __init__(self, footprint, cell):
        from ..geometry.periodic import counter_clockwise
        fp, self.area = counter_clockwise(footprint)
        edge = np.roll(fp, -1, axis=0) - fp
        self.normals = np.column_stack([edge[:, 1], -edge[:, 0]])
        self.offsets = np.einsum("ij,ij->i", self.normals, fp)
        reach = np.max(np.linalg.norm(fp - fp.mean(axis=0), axis=1)) + 2 * np.max(np.linalg.norm(cell.polygon_um
                                                                                                 - cell.center_um, axis=1))
        self.translates = cell.translates_within(fp.mean(axis=0), reach)
        self.cell_area = cell.area_um2

    @classmethod
    def of(cls, source, sample):
        """The strata of a collimated hexagonal beam on a periodic sample at least a cell wide;
        None otherwise (such beams are drawn over their cross-section)."""
        if sample.cell is None or source.focus_um is not None or source.shape != "hexagon":
            return None
        dips = getattr(sample, "flat_dips_um", None)
        if dips is not None and len(dips) == 0:        # all flat: every ray gives the same
            return None
        d = source.beam_direction
        corners = source.outline_um()
        footprint = (corners + ((sample.z_top_um - corners[:, 2]) / d[2])[:, None] * d)[:, :2]
        from ..geometry.periodic import signed_area_um2
        if abs(signed_area_um2(footprint)) > MAX_TRANSLATES * sample.cell.area_um2:
            return None        # more cells than translates allowed (89.9 deg: ~900; their search took 1 s)
        strata = cls(footprint, sample.cell)
        if not sample.cell.area_um2 <= strata.area or len(strata.translates) > MAX_TRANSLATES:
            return None        # a beam narrower than a cell, or one over very many cells
        return strata

    def translate(self, xy, u):
        """Per cell point, the picked translate (N, 2) and the weight (N,) (0: none covers it),
        in one Dr.Jit kernel (float64) where a JIT variant is set, else NumPy."""
        import drjit as dr
        import mitsuba as mi
        nt = self.translates @ self.normals.T                                # (T, edges)
        if mi.variant() is not None and dr.is_jit_v(mi.Float64) and len(nt) <= KERNEL_TRANSLATES:
            F, I = mi.Float64, mi.Int32
            x, y = F(aligned(xy[:, 0], np.float64)), F(aligned(xy[:, 1], np.float64))
            u = F(aligned(u, np.float64))
            sl = [float(h) - (x * float(a) + y * float(b)) for h, (a, b) in zip(self.offsets, self.normals)]
            count = I(0)
            for row in nt:
                count += dr.select(_inside(sl, row), 1, 0)
            pick = dr.minimum(I(u * F(count)), dr.maximum(count - 1, 0))
            seen, sx, sy = I(0), F(0.0), F(0.0)
            for row, t in zip(nt, self.translates):
                ins = _inside(sl, row)
                take = ins & (seen == pick)
                sx, sy = dr.select(take, float(t[0]), sx), dr.select(take, float(t[1]), sy)
                seen += dr.select(ins, 1, 0)
            dr.eval(count, sx, sy)
            shift = np.column_stack([np.asarray(sx), np.asarray(sy)])
            count = np.asarray(count)
        else:
            slack = self.offsets[None, :] - xy @ self.normals.T              # (N, edges)
            inside = [np.all(row <= slack, axis=1) for row in nt]
            count = np.sum(inside, axis=0)
            pick = np.minimum((u * count).astype(np.int64), np.maximum(count - 1, 0))
            shift, seen = np.zeros_like(xy), np.zeros(len(xy), dtype=np.int64)
            for t, ins in zip(self.translates, inside):
                shift[ins & (seen == pick)] = t
                seen += ins
        return shift, count * (self.cell_area / self.area)


def _inside(slack, row):
    """Whether the translate (its edge projections ``row``) puts the point inside the footprint."""
    ins = slack[0] >= float(row[0])
    for e in range(1, len(row)):
        ins &= slack[e] >= float(row[e])
    return ins
