"""The dimpled surface's spectrum for any stack from one trace: recorded ray paths.

The geometric paths of the forward engine do not depend on the stack, only the Mueller
matrices along them do (the collapse level i_c, a band-mean threshold of 1e-6, is the only
exception, and negligible). :class:`RecordedPaths` traces the engine's ray trees once (fixed
seeds: common random numbers) and keeps what the optics phase reads: per hit its cos theta,
table (stack side), branch and Stokes rotation. The cos values are fixed after the trace, so a
new stack needs its response only at the recorded ones: at each distinct recorded cos (exact,
no interpolation), or, where that would be more points, at the engine's table nodes the paths'
interpolation touches (plus the check each stack then needs: within the table's bound by the
engine's own pilot estimate; a stack whose table would miss the bound is evaluated exactly, as
the forward engine does, or refused when that is too large). One-bounce paths enter as a histogram over
these points (their contribution is linear in the response); multi-bounce paths are summed
path by path, in groups of similar bounce counts, with the engine's per-hit maths
(:mod:`calidea_mi.optics.polarization`, the same Stokes rotations and Mueller matrices).

The rays are traced in the forward engine's independent source batches (scrambled Sobol
sequences of seeds ``seed * 1000003 + b + 1``), each path keeping its batch: every evaluation
gives the spectrum per batch too, whose spread is the model's own Monte Carlo standard error
(the per-batch sums of the same pass; a fit adds it to the data's, :func:`~calidea_mi.fitting.fit`).

Derivatives are exact for the recorded paths: the response's derivatives with respect to all
stack parameters come from the solver's adjoint (:mod:`.ad`, one pass) at the same points,
and the path sums' directional derivatives from Dr.Jit forward AD through the Stokes products
(one-bounce: linear, the histogram): the paths' graph is traced once, each parameter's tangent
pushed through it in turn, and values and tangents evaluated in one kernel per group; scale
and background push no tangent (their response derivative is zero). The response arrays are
channel-major (8, points, nodes); the path kernels read a channel-fastest float32 copy (a hit's
4 channels of one node in one cache line: a channel-major read ran slower).
(Reverse mode through the path sums needs a scatter-add per gathered channel: on the CPU those
kernels ran 10x slower than the forward ones, more than the passes they would save for the few
stack parameters of a dimpled fit; a per-node float64 scatter-add of the intensities inside the
path kernels, instead of NumPy's node sums, also ran slower.) Lattice parameters (dip radius, period,
depth) change the paths: they are fitted by a derivative-free outer loop that re-traces with the
same seeds (:func:`calidea_mi.fitting.geometry.fit_geometry`).
"""
from __future__ import annotations

import math

import numpy as np

from ..optics.polarization import apply_mueller, mueller_coefficients, rotate_stokes
from ..optics.table import ResponseTable, grid_cell, lerp
from ..spectral import interpolation_matrix
from ..spectrometer.tree import NO_RECORD
from .ad import STACK_FREE_EXCLUDED, segments_and_jacobian
from .models import apply_scale_background

__all__ = ["RecordedPaths", "DimpledModel", "MAX_EXACT_POINTS"]

#: multi-bounce paths are summed in groups of bounce counts (kmax[i - 1], kmax[i]]
BUCKETS = (2, 3, 4, 8, 16, 32, 64)
#: most solver points (recorded cos values x wavelength nodes) of one exact evaluation
MAX_EXACT_POINTS = 2 ** 24


def _after_hit(S, channels, c2, s2, polarization: str):
    """The Stokes vector after a hit whose response channels are (|a|^2, |b|^2, Re, Im of
    conj(a) b), its reference axis turned into the hit's s axis by (c2, s2) (NumPy or Dr.Jit)."""
    A, B, re, im = channels
    if polarization == "average":
        return [0.5 * (A + B) * S[0], S[1], S[2], S[3]]
    r1, r2 = rotate_stokes(S[1], S[2], c2, s2)
    return list(apply_mueller(mueller_coefficients(A, B, re, im), S[0], r1, r2, S[3]))


def _detected(S, leaf_c2, leaf_s2, analyzer_deg, polarization: str):
    """The detected intensity of a leaf's Stokes vector (through the analyzer, if any)."""
    if analyzer_deg is None or polarization != "stokes":
        return S[0]
    r1, r2 = rotate_stokes(S[1], S[2], leaf_c2, leaf_s2)
    psi = math.radians(analyzer_deg)
    return 0.5 * (S[0] + math.cos(2 * psi) * r1 + math.sin(2 * psi) * r2)


class _Bucket:
    """Multi-bounce paths with at most ``kmax`` hits: per hit (kmax, M) table id, branch, cos,
    Stokes rotation, in order from the source; per path its bounce count and Stokes data."""

    def __init__(self, kmax: int):
        self.kmax, self.parts, self.M = kmax, [], 0

    def finish(self, mi) -> None:
        """Concatenate the chunks' parts (hits padded to ``kmax``) and upload what the kernel reads."""
        self.M = sum(p["L"].size for p in self.parts)
        if self.M:
            def hits(key):
                return np.concatenate([np.pad(p[key], ((0, self.kmax - p[key].shape[0]), (0, 0)))
                                       for p in self.parts], axis=1)

            def leaf(key):
                return np.concatenate([p[key] for p in self.parts])

            F, U = mi.Float, mi.UInt32
            self.L = leaf("L")
            self.batch = leaf("batch")          # non-decreasing: the batches are traced in order
            self.active = np.arange(self.kmax)[:, None] < self.L[None, :]
            self.tid, self.cos = hits("tid"), hits("cos").astype(np.float64)
            self.branch = U(hits("branch").astype(np.uint32).ravel())
            self.c2, self.s2 = (F(hits(k).astype(np.float32).ravel()) for k in ("c2", "s2"))
            self.dL = U(self.L.astype(np.uint32))
            self.S1, self.S2, self.lc2, self.ls2 = (F(leaf(k).astype(np.float32)) for k in ("S1", "S2", "lc2", "ls2"))
        self.parts = None

    @property
    def row(self) -> int:
        """The spectrum component: 2 (two bounces) or 3 (three or more)."""
        return 2 if self.kmax == 2 else 3


class _Layout:
    """The evaluation points (table, cos) of one choice of per-table modes ("exact": the
    recorded cos values; "grid": the engine's table nodes they interpolate between), the
    one-bounce histogram over them, and per multi-bounce hit its two points and weight."""

    def __init__(self, paths: "RecordedPaths", modes):
        self.modes = tuple(modes)
        self.interpolated = "grid" in self.modes
        self.n_cos = paths.engine.table.n_cos
        grid = paths.engine.table.cos_theta
        table, cos, self._where = [], [], []
        offset = 0
        for t, mode in enumerate(self.modes):
            used = paths.cos_used[t]
            if mode == "exact":
                keys = pts = used
            else:
                j, _ = grid_cell(used, self.n_cos)
                keys = np.unique(np.concatenate([j, j + 1]))          # grid node indices
                pts = grid[keys]
            self._where.append((offset, keys, mode))
            table.append(np.full(len(pts), t))
            cos.append(pts)
            offset += len(pts)
        self.table, self.cos, self.n_points = np.concatenate(table), np.concatenate(cos), offset
        self.hist = np.zeros((paths.batches, offset, 2, 4))           # per source batch
        one = paths.one
        for t in range(len(self.modes)):
            m = one["tid"] == t
            lo, hi, w = self.locate(t, one["cos"][m])
            b, br = one["batch"][m], one["branch"][m]
            for c in range(4):
                np.add.at(self.hist[..., c], (b, lo, br), one["coef"][m, c] * (1 - w))
                np.add.at(self.hist[..., c], (b, hi, br), one["coef"][m, c] * w)
        self.hits = [self._bucket_points(paths.mi, b) for b in paths.buckets]

    def locate(self, t: int, cos):
        """Points below and above recorded cos values of table ``t``, and the lerp weight."""
        offset, keys, mode = self._where[t]
        if mode == "exact":
            i = offset + np.searchsorted(keys, cos)
            return i, i, np.zeros(len(cos))
        j, w = grid_cell(cos, self.n_cos)
        return offset + np.searchsorted(keys, j), offset + np.searchsorted(keys, j + 1), w

    def _bucket_points(self, mi, b: _Bucket):
        """Per hit of a bucket: (lo, hi, w) as Dr.Jit arrays (inactive hits: point 0)."""
        lo, hi, w = np.zeros(b.tid.shape, np.int64), np.zeros(b.tid.shape, np.int64), np.zeros(b.tid.shape)
        for t in range(len(self.modes)):
            m = b.active & (b.tid == t)
            lo[m], hi[m], w[m] = self.locate(t, b.cos[m])
        U = mi.UInt32
        return U(lo.astype(np.uint32).ravel()), U(hi.astype(np.uint32).ravel()), mi.Float(w.astype(np.float32).ravel())


class RecordedPaths:
    """The ray trees of one trace of ``engine`` (``rays`` source rays in ``batches`` batches
    with the engine's seeds for ``seed``), reduced to what the optics phase needs.

    ``spectra(V, layout)`` is then the engine's spectrum summed over the chunks, for the
    response values ``V`` (8, points, nodes) of any stack at the layout's points."""

    def __init__(self, engine, rays: int, seed: int = 0, batches: int = 16):
        from ..spectrometer.rays import SourceSampler
        from ..validate import whole_number
        rays = whole_number("rays", rays, 1)
        self.batches = min(whole_number("batches", batches, 1), rays)   # fewer rays: fewer batches
        self.per_batch = rays // self.batches
        self.engine, self.mi, self.rays = engine, engine.mi, self.per_batch * self.batches
        self.n_nodes, self.n_tables = len(engine.nodes), engine.table.values.shape[0]
        if self.n_tables != engine.sides:
            raise ValueError("recorded paths need a sample of one stack")
        self.optics = engine.optics
        self._one, self.buckets = [], [_Bucket(k) for k in BUCKETS]
        self.detected = 0
        for b in range(self.batches):  # the forward engine's batches: independent scramblings
            sampler = SourceSampler(engine.source, engine.sample, engine.illumination, seed * 1000003 + b + 1)
            for start in range(0, self.per_batch, engine.chunk_rays):
                self._add(engine.tracer.trace(sampler.next(min(engine.chunk_rays, self.per_batch - start))), b)
        self.one = _reduce_one_bounce(self._one)
        self._one = None
        for b in self.buckets:
            b.finish(self.mi)
        self.buckets = [b for b in self.buckets if b.M]
        self.cos_used = [np.unique(np.concatenate([self.one["cos"][self.one["tid"] == t]]
                                                  + [b.cos[b.active & (b.tid == t)] for b in self.buckets]))
                         for t in range(self.n_tables)]
        self.modes = self._trace_modes()
        self._layouts = {}

    def _trace_modes(self) -> tuple:
        """Per table: "exact" where the engine evaluates it exactly or where the recorded cos
        values are no more points than the grid nodes their interpolation touches plus the
        per-stack bound check the grid needs (the engine's pilot estimate: 8 wavelengths x
        (2 n_cos - 1) points), else "grid"."""
        n = self.engine.table.n_cos
        pilot = min(8, self.n_nodes) * (2 * n - 1) / self.n_nodes
        modes = []
        for t, used in enumerate(self.cos_used):
            j, _ = grid_cell(used, n)
            grid_points = len(np.unique(np.concatenate([j, j + 1])))
            exact = t in self.engine.exact_tables or len(used) <= grid_points + pilot
            modes.append("exact" if exact else "grid")
        return tuple(modes)

    def layout(self, modes) -> _Layout:
        """The (cached) evaluation points of per-table ``modes``; refuses an exact evaluation
        of more than :data:`MAX_EXACT_POINTS` solver points."""
        modes = tuple(modes)
        exact = sum(len(u) for u, m in zip(self.cos_used, modes) if m == "exact")
        if exact * self.n_nodes > MAX_EXACT_POINTS:
            raise ValueError(f"recorded paths: a response table of this stack would miss its error bound, and an "
                             f"exact evaluation at the {exact} recorded cos values x {self.n_nodes} wavelength nodes "
                             f"exceeds {MAX_EXACT_POINTS} points: use fewer rays or wider bins")
        if modes not in self._layouts:
            self._layouts[modes] = _Layout(self, modes)
        return self._layouts[modes]

    # ------------------------------------------------------------------ trace
    def _add(self, tree, batch: int) -> None:
        """Keep one chunk's detected paths (of source batch ``batch``): one-bounce reduced to
        weights, the rest per hit."""
        if not len(tree.leaves):
            return
        L = np.asarray(tree.leaves.n)
        self.detected += len(L)
        data = {"cos": np.asarray(tree.records.cos), "flags": np.asarray(tree.records.flags),
                "c2": np.asarray(tree.records.c2), "s2": np.asarray(tree.records.s2),
                "parent": np.asarray(tree.records.parent), "leaf_parent": np.asarray(tree.leaves.parent),
                "root": np.asarray(tree.leaves.root), "S1": np.asarray(tree.S1).ravel(),
                "S2": np.asarray(tree.S2).ravel(), "lc2": np.asarray(tree.leaves.c2), "ls2": np.asarray(tree.leaves.s2)}
        one = np.nonzero(L == 1)[0]
        if len(one):
            self._one.append(self._one_bounce(data, one, batch))
        bucket = np.searchsorted(BUCKETS, L)
        for k, b in enumerate(self.buckets):
            sel = np.nonzero((L >= 2) & (bucket == k))[0]
            if len(sel):
                b.parts.append(self._multi(data, sel, L[sel]) | {"batch": np.full(len(sel), batch)})

    def _one_bounce(self, data, sel, batch: int) -> dict:
        """One-bounce paths: per (table, branch, cos) the weights of the hit's four channels in
        the detected intensity (the intensity is linear in them: evaluated at unit channels)."""
        r = data["leaf_parent"][sel]
        tid, branch = self.optics.table_id(data["flags"][r])
        root = data["root"][sel]
        S = [1.0, data["S1"][root].astype(np.float64), data["S2"][root].astype(np.float64), 0.0]
        c2, s2 = (data[k][r].astype(np.float64) for k in ("c2", "s2"))
        lc2, ls2 = (data[k][sel].astype(np.float64) for k in ("lc2", "ls2"))
        pol, analyzer = self.optics.polarization, self.optics.analyzer_deg
        coef = np.stack([np.broadcast_to(_detected(_after_hit(S, np.eye(4)[c], c2, s2, pol), lc2, ls2, analyzer, pol),
                                         sel.shape) for c in range(4)], axis=-1)
        return _reduce_one_bounce([{"tid": tid, "branch": branch, "cos": data["cos"][r], "coef": coef,
                                    "batch": np.full(len(sel), batch)}])

    def _multi(self, data, sel, L) -> dict:
        """Per hit (from the source) of the selected leaves: record data, (kmax, m) arrays."""
        parent = data["parent"]
        kmax = int(L.max())
        back = [data["leaf_parent"][sel]]
        for _ in range(kmax - 1):
            prev = back[-1]
            back.append(np.where(prev != NO_RECORD, parent[np.minimum(prev, len(parent) - 1)], NO_RECORD))
        back = np.array(back)                                  # (kmax, M): m steps back from the leaf
        b = np.arange(kmax)[:, None]
        rec = np.take_along_axis(back, np.clip(L[None, :] - 1 - b, 0, kmax - 1), axis=0)
        rec = np.where(b < L[None, :], rec, 0).astype(np.int64)
        tid, branch = self.optics.table_id(data["flags"][rec])
        root = data["root"][sel]
        return {"tid": tid, "branch": branch, "cos": data["cos"][rec], "c2": data["c2"][rec], "s2": data["s2"][rec],
                "L": L, "S1": data["S1"][root], "S2": data["S2"][root], "lc2": data["lc2"][sel], "ls2": data["ls2"][sel]}

    # ------------------------------------------------------------------ evaluation
    def spectra(self, V: np.ndarray, layout: _Layout, dV: np.ndarray | None = None):
        """Per-node detected intensity per source ray, (4, nodes): total, 1, 2, 3+ bounces, for
        the response ``V`` (8, points, nodes) at ``layout``'s points; its derivatives (P, 4,
        nodes) along ``dV`` (P entries, each (8, points, nodes), or None for a zero derivative,
        skipped; Dr.Jit forward AD, one kernel per group of paths for the values and every
        nonzero tangent); and the same spectra per source batch (batches, 4, nodes): their mean
        is the first, their spread its Monte Carlo error."""
        n, P, B = self.n_nodes, 0 if dV is None else len(dV), self.batches
        out, dout = np.zeros((B, 4, n)), np.zeros((P, 4, n))
        live = [j for j in range(P) if dV[j] is not None]
        # one-bounce paths: linear in the response (einsum, not BLAS: OpenBLAS threads left
        # spinning after a matmul slow the path kernels that follow on a 2-core machine)
        hist = np.moveaxis(layout.hist.reshape(B, layout.n_points, 8), 2, 1).reshape(B, -1)
        out[:, 1] = np.einsum("bk,kn->bn", hist, V.reshape(8 * layout.n_points, n))
        total_hist = hist.sum(axis=0)
        for j in live:
            dout[j, 1] = np.einsum("k,kn->n", total_hist, dV[j].reshape(8 * layout.n_points, n))
        flat = self.mi.Float(_channel_fastest(V))
        tangents = [self.mi.Float(_channel_fastest(dV[j])) for j in live]
        for b, hits in zip(self.buckets, layout.hits):
            o, d = self._bucket_sum(b, hits, flat, tangents, layout.interpolated)
            out[:, b.row] += o
            dout[live, b.row] += d
        out[:, 0] = out[:, 1:].sum(axis=1)
        dout[:, 0] = dout[:, 1:].sum(axis=1)
        return out.sum(axis=0) / self.rays, dout / self.rays, out / self.per_batch

    def _bucket_sum(self, b: _Bucket, hits, flat, tangents, interpolated: bool):
        """Per-node sums over one bucket's paths, per source batch (batches, n), and their
        directional derivatives (P, n) along the response tangents (flat arrays like ``flat``)."""
        import drjit as dr
        dr.eval()  # pending work of others must not merge into (and re-key) these kernels
        out, dout = np.zeros((self.batches, self.n_nodes)), np.zeros((len(tangents), self.n_nodes))
        chunk = max(1, min(self.n_nodes, 2 ** 22 // b.M))
        bounds = np.searchsorted(b.batch, np.arange(self.batches + 1))     # paths of each batch

        def node_sums(I, C):
            # float64 accumulation: a float32 sum over 1e5 paths would err by ~1e-5
            per_path = np.asarray(I).reshape(b.M, C)
            return np.stack([per_path[lo:hi].sum(axis=0, dtype=np.float64) for lo, hi in zip(bounds, bounds[1:])])

        for start in range(0, self.n_nodes, chunk):
            C = min(chunk, self.n_nodes - start)
            part = slice(start, start + C)
            if not tangents:
                I = self._intensity(b, hits, flat, start, C, interpolated)
                dr.eval(I)
                out[:, part] = node_sums(I, C)
            if tangents:
                # the paths' graph traced once, each tangent pushed through it in turn (edges
                # kept), values and every tangent evaluated in one kernel: the primal once
                V = self.mi.Float(flat)
                dr.enable_grad(V)
                I = self._intensity(b, hits, V, start, C, interpolated)
                keep = dr.ADFlag.ClearInput | dr.ADFlag.ClearInterior
                dI = []
                for tangent in tangents:
                    dr.set_grad(V, tangent)
                    dr.forward_to(I, flags=keep)
                    dI.append(dr.grad(I))
                    dr.clear_grad(I)
                I = dr.detach(I)
                dr.eval(I, *dI)
                out[:, part] = node_sums(I, C)
                for j, g in enumerate(dI):
                    dout[j, part] = node_sums(g, C).sum(axis=0)
        return out, dout

    def _intensity(self, b: _Bucket, hits, V, start: int, C: int, interpolated: bool):
        """Detected intensity of every (path, node in [start, start + C)) pair (Float, node
        fastest: neighbouring lanes read, and in reverse add to, neighbouring addresses)."""
        import drjit as dr
        mi = self.mi
        F, U = mi.Float, mi.UInt32
        M, n = b.M, self.n_nodes
        lo, hi, w = hits
        idx = dr.arange(U, C * M)
        leaf = idx // C
        node = dr.opaque(U, start) + idx % C
        Lr = dr.gather(U, b.dL, leaf)
        S = [dr.full(F, 1.0, C * M), dr.gather(F, b.S1, leaf), dr.gather(F, b.S2, leaf), dr.zeros(F, C * M)]
        pol = self.optics.polarization
        always = int(b.L.min())
        for k in range(b.kmax):
            act = True if k < always else k < Lr
            h = k * M + leaf
            br = dr.gather(U, b.branch, h, act)
            base = (dr.gather(U, lo, h, act) * n + node) * 8 + 4 * br
            vals = [dr.gather(F, V, base + c, act) for c in range(4)]
            if interpolated:
                top = (dr.gather(U, hi, h, act) * n + node) * 8 + 4 * br
                wk = dr.gather(F, w, h, act)
                vals = [lerp(v, dr.gather(F, V, top + c, act), wk) for c, v in enumerate(vals)]
            new = _after_hit(S, vals, dr.gather(F, b.c2, h, act), dr.gather(F, b.s2, h, act), pol)
            S = new if k < always else [dr.select(act, x, y) for x, y in zip(new, S)]
        return _detected(S, dr.gather(F, b.lc2, leaf), dr.gather(F, b.ls2, leaf), self.optics.analyzer_deg, pol)


def _channel_fastest(V) -> np.ndarray:
    """(8, points, nodes) as float32 (points, nodes, 8), flat: what the path kernels gather (a
    hit's 4 channels of one node in one cache line)."""
    out = np.empty(V.shape[1:] + V.shape[:1], dtype=np.float32)
    out[...] = np.moveaxis(V, 0, -1)
    return out.ravel()


def _reduce_one_bounce(parts) -> dict:
    """One-bounce weights summed per distinct (batch, table, branch, cos) (cos as recorded,
    float32)."""
    if not parts:
        return {"tid": np.zeros(0, np.int64), "branch": np.zeros(0, np.int64), "cos": np.zeros(0),
                "coef": np.zeros((0, 4)), "batch": np.zeros(0, np.int64)}
    tid, branch, batch = (np.concatenate([p[k] for p in parts]).astype(np.uint64) for k in ("tid", "branch", "batch"))
    cos = np.concatenate([p["cos"] for p in parts]).astype(np.float32)
    coef = np.concatenate([p["coef"] for p in parts])
    # batch (< 2^20), table (< 2^11) and branch above the cos bits
    key = ((((batch << np.uint64(11)) + tid) * 2 + branch) << np.uint64(32)) | cos.view(np.uint32).astype(np.uint64)
    u, inv = np.unique(key, return_inverse=True)
    sums = np.stack([np.bincount(inv.ravel(), coef[:, c], minlength=len(u)) for c in range(4)], axis=-1)
    tb = (u >> np.uint64(32)).astype(np.int64)
    cos_u = (u & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.float32)
    return {"tid": (tb // 2) % 2048, "branch": tb % 2, "cos": cos_u.astype(np.float64), "coef": sums,
            "batch": tb // 4096}


class DimpledModel:
    """The dimpled surface at one or more incidences, each through paths traced once.

    Parameters
    ----------
    incidences_deg : sequence of float
        Source incidences (one trace each).
    stack : Stack
        The stack of the trace (its thicknesses only steer the collapse test).
    surface : DimpleLattice, optional
        Default ``DimpleLattice.paper()`` (one periodic cell).
    rays, seed : int
        Source rays per incidence and the seed (fixed: common random numbers).
    batches : int
        Independent source batches the rays are traced in (the forward engine's): their
        spread is the model's own Monte Carlo error (:meth:`evaluate` with ``stderr=True``).
    bin_width_nm, wavelength_range_nm : the detector bins of the model spectra.
    preset, triangles_per_cell : the mesh (``preset="paper"``: 352 triangles).
    """

    kind = "dimpled"
    has_batches = True   # evaluate(..., batches=True): its own Monte Carlo error, from the source batches

    def __init__(self, incidences_deg, stack, surface=None, rays: int = 2 ** 16, seed: int = 0, batches: int = 16,
                 bin_width_nm: float = 5.0, wavelength_range_nm=(380.0, 780.0), preset: str | None = "paper",
                 triangles_per_cell: int | None = None, polarization: str = "stokes", **engine_options):
        import gc
        import inspect
        from ..geometry import DimpleLattice
        from ..spectrometer import ForwardEngine, ForwardSample, paper_setup
        # Engines hold reference cycles (engine <-> tracer); collected in the middle of the
        # response table's dr.freeze recording (optics/drjit_backend.py), their Dr.Jit arrays
        # abort the process. Collect them now, before building new engines.
        gc.collect()
        from ..spectrometer.setup import Detector, SpectralBins
        self.surface = DimpleLattice.paper() if surface is None else surface
        sample = ForwardSample.from_lattice(self.surface, stack, triangles_per_cell=triangles_per_cell, preset=preset,
                                            periodic=True, smooth_normals=preset is None)
        self.incidences = [float(a) for a in incidences_deg]
        self.bins = SpectralBins.uniform(wavelength_range_nm[0], wavelength_range_nm[1], bin_width_nm)
        self.engines, self.paths = [], []
        if "flat_control" in inspect.signature(ForwardEngine).parameters:
            engine_options.setdefault("flat_control", False)   # the recorded paths are plain Monte Carlo
        for inc in self.incidences:
            src, det = paper_setup(inc)
            det = Detector(distance_um=det.distance_um, aperture_um=det.aperture_um, shape=det.shape, bins=self.bins)
            eng = ForwardEngine(sample, src, det, polarization=polarization, **engine_options)
            self.engines.append(eng)
            self.paths.append(RecordedPaths(eng, rays, seed, batches))
        self.batches = self.paths[0].batches
        self.meta = {"rays": self.paths[0].rays, "seed": int(seed), "batches": self.batches, "triangles": sample.meta.get("triangles"),
                     "bin_width_nm": float(bin_width_nm), "incidences_deg": self.incidences,
                     "detected_paths": [p.detected for p in self.paths],
                     "table_modes": [list(p.modes) for p in self.paths]}
        self.measurements = None

    @classmethod
    def for_measurements(cls, measurements, stack, **options) -> "DimpledModel":
        """A model at the measurements' incidences, its bins covering their wavelengths, centred
        on them where they are spaced by the bin width (a spectrometer's bins: compared bin for
        bin; bins offset by half a width would compare the data's bin means with interpolated
        ones, a systematic error of ~3e-4 for the paper's 5-nm bins, reduced chi^2 15)."""
        lo = min(m.wavelength_nm[0] for m in measurements)
        hi = max(m.wavelength_nm[-1] for m in measurements)
        w = float(options.pop("bin_width_nm", 5.0))
        options.setdefault("wavelength_range_nm", (max(lo - 0.5 * w, 360.0), hi + 0.5 * w))
        model = cls(sorted({m.incidence_deg for m in measurements}), stack, bin_width_nm=w, **options)
        model.measurements = measurements
        return model

    @property
    def centers_nm(self) -> np.ndarray:
        return np.asarray(self.bins.centers_nm)

    def bin_spectra(self, params, x, jacobian: bool = True, incidence_index: int = 0, modes=None,
                    per_batch: bool = False):
        """Per-bin spectra (4, bins) (total, 1, 2, 3+ bounces) of one incidence and their
        derivatives (P, 4, bins), before scale and background; with ``per_batch`` also those
        of each source batch (batches, 4, bins). ``modes`` (per table, "exact" or "grid")
        overrides :meth:`modes`."""
        eng, paths = self.engines[incidence_index], self.paths[incidence_index]
        self._check_nodes(params.stack_at(x), eng)
        layout = paths.layout(self.modes(params, x, incidence_index) if modes is None else modes)
        V, dV = self._response(params, x, eng, layout, jacobian)
        nodes, dnodes, batch_nodes = paths.spectra(V, layout, dV)
        k = eng.per_bin
        w = eng.node_weights

        def binned(a):
            return (a * w).reshape(a.shape[:-1] + (len(self.bins), k)).sum(axis=-1)

        out = binned(nodes), (binned(dnodes) if jacobian else None)
        return out + (binned(batch_nodes),) if per_batch else out

    def _check_nodes(self, stack, eng) -> None:
        """Warn (once per model) where the stack at the fit's point has fringes finer than the
        model's wavelength nodes resolve (:func:`~calidea_mi.spectrometer.forward.nodes_per_bin`:
        its bin means would alias them); the nodes are the engine's, chosen for the start."""
        from ..spectrometer.forward import AccuracyWarning, fringes_per_bin, nodes_per_bin
        if getattr(self, "_warned_nodes", False):
            return
        try:      # (the fringe rule alone: the fine check, per evaluation, had doubled a fit's time)
            need = nodes_per_bin(self.bins, [stack], resolve=False)
        except ValueError:
            need = float("inf")
        if need > eng.per_bin:
            import warnings
            self._warned_nodes = True
            warnings.warn(f"the stack at this fit point spans {fringes_per_bin(stack, self.bins):.1f} interference "
                          f"fringes per bin: its bin means need {need} or more wavelength nodes, the model has "
                          f"{eng.per_bin} (chosen for the starting stack); they alias here: use narrower bins or "
                          f"bounds that keep the layers thinner", AccuracyWarning, stacklevel=3)

    def modes(self, params, x, incidence_index: int = 0) -> tuple:
        """Per table, how the paths get the response of the stack at ``x``: "exact" at the
        recorded cos values, or "grid" (interpolated in the engine's table nodes) where the
        engine's pilot estimate keeps that table within the engine's bound for this stack."""
        eng, paths = self.engines[incidence_index], self.paths[incidence_index]
        modes = list(paths.modes)
        for t, mode in enumerate(modes):
            if mode == "grid":
                stack = params.stack_at(x)
                stack = stack.reversed() if t % eng.sides else stack
                if ResponseTable.pilot_error(stack, eng.nodes, eng.table.n_cos) > eng.table_bound:
                    modes[t] = "exact"
        return tuple(modes)

    @staticmethod
    def _response(params, x, engine, layout, jacobian: bool):
        """Response (8, points, nodes) of the stack at ``x`` at the layout's points and its
        derivatives, per parameter (8, points, nodes) or None where it is zero (the solver's
        adjoint, :mod:`.ad`), or None."""
        nodes = engine.nodes
        n = len(nodes)
        # the layout's points are grouped by table, in table order: one segment per table
        segments = [(np.tile(nodes, int(np.sum(layout.table == t))), np.repeat(layout.cos[layout.table == t], n),
                     bool(t % engine.sides)) for t in np.unique(layout.table)]
        v, J = segments_and_jacobian(params, x, segments, "polarized", jacobian=jacobian)
        V = v.reshape(8, layout.n_points, n)
        dV = None
        if jacobian:  # None for scale and background: their response derivative is zero
            dV = [None if f in STACK_FREE_EXCLUDED else J[j].reshape(8, layout.n_points, n)
                  for j, f in enumerate(params.free)]
        return V, dV

    def evaluate(self, params, x, jacobian: bool = True, batches: bool = False):
        """Model and Jacobian at the measurements' wavelengths (linear interpolation of the
        bins); with ``batches`` also the model of each source batch (batches, n) from the same
        pass: their spread is the model's own Monte Carlo error, correlated across wavelengths
        (most of it a common scale: the share of the rays each facet receives)."""
        ys, Js, bs = [], [], []
        for m in self.measurements:
            i = self.incidences.index(m.incidence_deg)
            s, ds, sb = self.bin_spectra(params, x, jacobian, i, per_batch=True)
            A = interpolation_matrix(m.wavelength_nm, self.centers_nm)
            ys.append(A @ s[0])
            Js.append(ds[:, 0] @ A.T if ds is not None else np.zeros((len(params.free), len(m.wavelength_nm))))
            bs.append(sb[:, 0] @ A.T)
        out, J = apply_scale_background(params, x, np.concatenate(ys), np.concatenate(Js, axis=1))
        result = out, (J if jacobian else None)
        if not batches:
            return result
        p = params.named(x)
        return result + (p.get("scale", 1.0) * np.concatenate(bs, axis=1) + p.get("background", 0.0),)


