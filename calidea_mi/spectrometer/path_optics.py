"""Phase 2 of the forward engine: optics over the detected paths, per wavelength node.

Each detected path's Stokes vector, per wavelength node, is rotated into the s/p basis of each
hit and multiplied by that hit's Mueller matrix (:mod:`calidea_mi.optics.polarization`), whose
channels come from the response table (interpolated in cos theta) or, for a stack whose table
cannot meet the error bound, from the exact recursion at the hits' own cos theta.
``polarization="average"`` instead multiplies by (R_s + R_p) / 2 per hit, the shortcut that is
measurably wrong inside a dip (planes of incidence rotate between the two reflections).

Paths with one bounce (most of them) are summed without a per-path loop: their contribution is
linear in the table's cos nodes, so it is a histogram over cos times the table (exactly the
interpolation a per-path evaluation does), or, exact, a sum over the distinct cos values.
"""
from __future__ import annotations

import math

import numpy as np

from ..jit_arrays import to_jit
from ..optics.polarization import apply_mueller, mueller_coefficients, rotate_stokes
from .tree import FLAG_BACK, FLAG_TRANS, NO_RECORD, RayTree, concat, split_lanes

__all__ = ["PathOptics", "fast_exact_channels"]

#: Direction bins up to which the one-bounce histograms are dense matrices (more: sparse).
DENSE_BINS = 64
#: Stacks up to this many layers get their exact channels from an unrolled float64 Dr.Jit
#: kernel (it compiles in about a second, once per stack and session); deeper ones from NumPy.
FAST_EXACT_LAYERS = 32


class PathOptics:
    """Per-node sums of the detected intensity of a :class:`~calidea_mi.spectrometer.tree.RayTree`.

    Parameters
    ----------
    table : ResponseTable
        Polarized channels at the wavelength nodes, table id = stack * sides + side.
    exact_tables : set of int
        Table ids evaluated by the exact recursion instead of the table.
    sides : int
        2 if back-side (substrate) hits have their own table, 1 if no light gets inside.
    polarization : {"stokes", "average"}
    analyzer_deg : float or None
    node_split : {1, 2}
        2: each multi-bounce path is evaluated at one of the two (equal-weight) nodes of every
        bin (by a hash of its source ray's number, :func:`node_parity`; alternating from bin to
        bin), weighted 2 (unbiased: half the work, a little noise where the two nodes differ).
    max_bounces : int
        The engine's longest path (the unrolled hits of the longest group).
    """

    def __init__(self, mi, table, exact_tables, sides: int, polarization: str, analyzer_deg,
                 chunk_elems: int = 2 ** 23, table_bound: float = 1e-4, node_split: int = 1, max_bounces: int = 64):
        self.mi, self.table = mi, table
        if node_split not in (1, 2) or table.values.shape[1] % node_split:
            raise ValueError(f"node_split must be 1 or 2 and divide the {table.values.shape[1]} wavelength nodes, "
                             f"got {node_split!r}")
        #: multi-bounce paths are evaluated at one node of every ``node_split`` (weighted so)
        self.node_split, self.max_bounces = int(node_split), int(max_bounces)
        self.exact_tables = set(exact_tables)
        self.sides, self.polarization, self.analyzer_deg = sides, polarization, analyzer_deg
        self.n_nodes = table.values.shape[1]
        self.chunk_elems = chunk_elems
        self._fast_exact = table.mode == "polarized"
        #: per exact-evaluated table that could be filled: which cos cells of its (filled)
        #: table miss the bound (the records there stay exact; elsewhere the table serves)
        self.exact_cells = {t: self._fill_table(t, table_bound) for t in sorted(self.exact_tables)
                            if self._fast_exact and len(table.stacks[t].layers) <= FAST_EXACT_LAYERS}
        self.exact_cells = {t: c for t, c in self.exact_cells.items() if c is not None}

    def table_id(self, flags):
        """Table id and branch (0: reflection, 1: transmission) of records' flags."""
        if isinstance(flags, np.ndarray):
            side = np.where((flags & FLAG_BACK) != 0, 1, 0) if self.sides == 2 else 0
            return (flags >> 2).astype(np.int64) * self.sides + side, np.where((flags & FLAG_TRANS) != 0, 1, 0)
        import drjit as dr
        U = self.mi.UInt32
        side = dr.select((flags & FLAG_BACK) != 0, U(1), U(0)) if self.sides == 2 else 0
        return (flags >> 2) * self.sides + side, dr.select((flags & FLAG_TRANS) != 0, U(1), U(0))

    def spectra(self, tree: RayTree) -> np.ndarray:
        """(4, n_nodes): detected intensity per node, total and by bounce count (1, 2, 3+)."""
        return self.binned_spectra(tree, 1)[:, 0]

    def binned_spectra(self, tree: RayTree, direction_bins: int) -> np.ndarray:
        """(4, direction_bins, n_nodes): :meth:`spectra` per direction bin of the leaves
        (``tree.leaves.bin``, from the detector)."""
        totals = np.zeros((4, direction_bins, self.n_nodes))
        if not len(tree.leaves):
            return totals
        L = np.asarray(tree.leaves.n)
        one = np.nonzero(L == 1)[0]
        if len(one):
            bins = np.asarray(tree.leaves.bin)[one].astype(np.int64)
            totals[1] = self._single_bounce(tree, one, bins, direction_bins)
        # paths of similar length together: a kernel runs every path of its group to the
        # group's longest (measured, 2^18 rays of the paper's beam: 2 groups 0.82 s of CPU,
        # these 4 0.47 s, 6 groups 0.53 s)
        for group, lo, hi in ((2, 2, 2), (3, 3, 4), (3, 5, 8), (3, 9, 1 << 30)):
            sel = np.nonzero((L >= lo) & (L <= hi))[0]
            if len(sel):
                totals[group] += self._multi_bounce(tree, to_jit(self.mi.UInt32, sel, np.uint32), direction_bins,
                                                    min(hi, self.max_bounces))
        totals[0] = totals[1] + totals[2] + totals[3]
        return totals

    def exact(self, t: int, wavelength_nm, cos_theta) -> np.ndarray:
        """The exact channels of table ``t`` (shape broadcast + (8,)), float64: through
        :func:`fast_exact_channels` where it serves, else the table's own (NumPy) recursion."""
        if self._fast_exact:
            out = fast_exact_channels(self.table.stacks[t], wavelength_nm, cos_theta)
            if out is not None:
                return out
        return self.table.exact(t, wavelength_nm, cos_theta)

    def _fill_table(self, t: int, bound: float, probes: int = 64, margin: int = 2):
        """Build the skipped table ``t`` (Dr.Jit exact kernel) and flag the cos cells where
        linear interpolation misses ``bound``: measured at the cells' midpoints on ``probes``
        wavelength nodes, and widened by ``margin`` cells (a kink's worst point need not be a
        midpoint). None where the stack cannot be evaluated fast. Done once per table (the
        forward engine's cache shares tables between engines): the result is kept on it."""
        tab = self.table
        filled = tab.__dict__.setdefault("_filled_cells", {})
        key = (t, float(bound), probes, margin)
        if key not in filled:
            filled[key] = self._filled_cells(t, bound, probes, margin)
        return filled[key]

    def _filled_cells(self, t: int, bound: float, probes: int, margin: int):
        tab = self.table
        nodes, grid = tab.wavelength_nm, tab.cos_theta
        values = fast_exact_channels(tab.stacks[t], nodes[:, None], grid[None, :])
        if values is None:
            return None
        sub = np.unique(np.linspace(0, len(nodes) - 1, min(probes, len(nodes))).astype(int))
        mid = 0.5 * (grid[:-1] + grid[1:])
        err = np.abs(self.exact(t, nodes[sub, None], mid[None, :])
                     - 0.5 * (values[sub, :-1] + values[sub, 1:])).max(axis=(0, 2))      # per cell
        bad = err > 0.5 * bound
        for k in range(1, margin + 1):
            bad[k:] |= bad[:-k].copy()
            bad[:-k] |= bad[k:].copy()
        tab.values[t] = values
        tab._drjit.clear()          # the uploaded copy (if any) was the empty table
        return bad

    # ------------------------------------------------------------------ one bounce
    def _one_bounce_coefficients(self, tree: RayTree, sel, r):
        """Per path, the weights of the hit's four channels (|a_s|^2, |a_p|^2, Re, Im of
        conj(a_s) a_p) in the detected intensity (S0 = 1 and S3 = 0 before the hit)."""
        rec, leaves = tree.records, tree.leaves
        root = np.asarray(leaves.root)[sel]
        S1 = np.asarray(tree.S1, dtype=np.float64).ravel()[root]
        S2 = np.asarray(tree.S2, dtype=np.float64).ravel()[root]
        c2 = np.asarray(rec.c2)[r].astype(np.float64)
        s2 = np.asarray(rec.s2)[r].astype(np.float64)
        r1, r2 = rotate_stokes(S1, S2, c2, s2)
        zero = np.zeros_like(r1)
        w = 1.0 if getattr(tree, "weight", None) is None else np.asarray(tree.weight, dtype=np.float64)[root]
        if self.polarization == "average":
            return [zero + 0.5 * w, zero + 0.5 * w, zero, zero]
        if self.analyzer_deg is None:
            return [0.5 * w * (1 + r1), 0.5 * w * (1 - r1), zero, zero]
        fc2 = np.asarray(leaves.c2)[sel].astype(np.float64)
        fs2 = np.asarray(leaves.s2)[sel].astype(np.float64)
        psi = math.radians(self.analyzer_deg)
        cp, sp = math.cos(2 * psi), math.sin(2 * psi)
        # after the hit S0 = m0 + m1 r1, S1 = m1 + m0 r1, S2 = c r2 (S3 = -s r2): the analyzer
        # passes I = (S0 + k1 S1 + k2 S2) / 2, k1, k2 the analyzer's axis in the leaf's basis
        k1 = cp * fc2 - sp * fs2
        k2 = cp * fs2 + sp * fc2
        return [0.25 * w * (1 + k1) * (1 + r1), 0.25 * w * (1 - k1) * (1 - r1), 0.5 * w * k2 * r2, zero]

    def _single_bounce(self, tree: RayTree, sel, bins, n_dir: int) -> np.ndarray:
        """(n_dir, n_nodes) sum over one-bounce leaves in direction bins ``bins``: histograms
        over the cos nodes of each table (or, exact, over each distinct cos)."""
        r = np.asarray(tree.leaves.parent)[sel]
        cos = np.asarray(tree.records.cos)[r].astype(np.float64)
        tid, branch = self.table_id(np.asarray(tree.records.flags)[r])
        coef = self._one_bounce_coefficients(tree, sel, r)
        out = np.zeros((n_dir, self.n_nodes))
        for t in np.unique(tid):
            m = tid == t
            if t not in self.exact_tables and n_dir <= DENSE_BINS:     # both branches in one product
                out += self._grid_histogram(int(t), cos[m], branch[m], [c[m] for c in coef], bins[m], n_dir)
                continue
            for b in np.unique(branch[m]):
                mb = m & (branch == b)
                out += self._weighted_channels(int(t), int(b), cos[mb], [c[mb] for c in coef], bins[mb], n_dir)
        return out

    def _grid_histogram(self, t: int, cos, branch, coef, bins, n_dir: int) -> np.ndarray:
        """(n_dir, n_nodes): :meth:`_weighted_channels` of a table ``t`` lookup for a few
        direction bins, both branches at once: one histogram over (bin, cos node, channel) and
        one product with the table's contiguous (nodes, cos x channels) rows (slicing one
        channel out copied the strided table per channel)."""
        from ..optics.table import grid_cell
        n_cos = self.table.n_cos
        j, w = grid_cell(cos, n_cos)
        size = n_dir * n_cos * 8
        hist = np.zeros(size)
        for c in range(4):
            if np.any(coef[c]):
                base = (bins * n_cos + j) * 8 + 4 * branch + c
                hist += (np.bincount(base, coef[c] * (1 - w), minlength=size)
                         + np.bincount(base + 8, coef[c] * w, minlength=size))
        rows = self.table.values[t].reshape(self.n_nodes, n_cos * 8)
        return (rows @ hist.reshape(n_dir, n_cos * 8).T).T

    def _weighted_channels(self, t: int, branch: int, cos, coef, bins, n_dir: int) -> np.ndarray:
        """(n_dir, n_nodes): sum over the paths of each direction bin of
        sum_c coef_c(path) channel_c(node, cos(path)). Many direction bins (a goniometer's
        hemisphere): the (bin, cos) histograms are sparse matrices (a dense one is n_dir x n_cos
        per channel, whatever the number of paths); a few (the batches and strata of a run
        ride along as bins): dense ones (a sparse product with a strided operand copied it)."""
        out = np.zeros((n_dir, self.n_nodes))
        chans = [c for c in range(4) if np.any(coef[c])]
        if t in self.exact_tables:
            u, inv = np.unique(cos, return_inverse=True)
            if n_dir > DENSE_BINS:
                from scipy.sparse import csc_matrix
                weights = [csc_matrix((coef[c], (bins, inv.ravel())), shape=(n_dir, len(u))) for c in range(4)]
            else:
                key = bins * len(u) + inv.ravel()
                weights = [np.bincount(key, coef[c], minlength=n_dir * len(u)).reshape(n_dir, len(u))
                           for c in range(4)]
            nodes = self.table.wavelength_nm
            step = max(1, 2 ** 22 // self.n_nodes)
            for start in range(0, len(u), step):
                part = slice(start, start + step)
                vals = self.exact(t, nodes[:, None], u[None, part])             # (nodes, U, 8)
                for c in chans:
                    out += weights[c][:, part] @ vals[:, :, 4 * branch + c].T
            return out
        n_cos = self.table.n_cos
        from ..optics.table import grid_cell
        j, w = grid_cell(cos, n_cos)
        values = self.table.values[t]                                          # (nodes, cos, 8)
        if n_dir > DENSE_BINS:
            from scipy.sparse import csr_matrix
            rows, cols = np.concatenate([bins, bins]), np.concatenate([j, j + 1])
            for c in chans:
                hist = csr_matrix((np.concatenate([coef[c] * (1 - w), coef[c] * w]), (rows, cols)),
                                  shape=(n_dir, n_cos))
                out += hist @ values[:, :, 4 * branch + c].T
            return out
        j = bins * n_cos + j
        for c in chans:
            hist = (np.bincount(j, coef[c] * (1 - w), minlength=n_dir * n_cos)
                    + np.bincount(j + 1, coef[c] * w, minlength=n_dir * n_cos))
            out += hist.reshape(n_dir, n_cos) @ values[:, :, 4 * branch + c].T
        return out

    # ------------------------------------------------------------------ two or more bounces
    def _record_chains(self, tree: RayTree, sel, nb):
        """Entry m: per selected leaf, the record m steps back from its last bounce
        (NO_RECORD past the root)."""
        import drjit as dr
        U = self.mi.UInt32
        chain_back = [dr.gather(U, tree.leaves.parent, sel)]
        for _ in range(nb - 1):
            prev = chain_back[-1]
            chain_back.append(dr.gather(U, tree.records.parent, prev, prev != NO_RECORD))
        return chain_back

    def _multi_bounce(self, tree: RayTree, sel, n_dir: int, hi: int) -> np.ndarray:
        """(n_dir, n_nodes) sum over the selected leaves (two or more bounces, at most ``hi``),
        path by path, per chunk of node slots (:meth:`_slots`). Every size, count and offset
        enters the kernels as an opaque value and the unrolled hits as a power of two: the
        kernels compile once per process, not once per chunk (~1 s per chunk before)."""
        import drjit as dr
        mi = self.mi
        U, F = mi.UInt32, mi.Float
        M = dr.width(sel)
        L = dr.gather(U, tree.leaves.n, sel)
        L_max = int(dr.max(L)[0])
        kmax = min(hi, max(2, 1 << (L_max - 1).bit_length()))
        chain = concat(mi, self._record_chains(tree, sel, kmax))   # index m * M + i: m steps back from leaf i
        dr.eval(chain)
        root = dr.gather(U, tree.leaves.root, sel)
        P = self.node_split
        parity = _path_parity(mi, tree, root) if P > 1 else None
        exact = (_ExactRecords(self, tree, np.asarray(chain).reshape(kmax, M),
                               None if parity is None else np.asarray(parity)) if self.exact_tables else None)
        if exact is not None and not len(exact.pairs):
            exact = None
        stokes0 = (dr.gather(F, to_jit(F, tree.S1), root),
                   dr.gather(F, to_jit(F, tree.S2), root))
        leaf_bin = dr.gather(U, tree.leaves.bin, sel) if n_dir > 1 else None
        weight = (None if getattr(tree, "weight", None) is None
                  else dr.gather(F, to_jit(F, tree.weight), root))
        n_slots = self.n_nodes // P
        out = np.zeros((n_dir, self.n_nodes))
        chunk = max(1, min(n_slots, self.chunk_elems // M))
        for start in range(0, n_slots, chunk):
            C = min(chunk, n_slots - start)
            # the lanes: path-major where the sums per node are blocks (one direction bin), else
            # node-major, one path's neighbouring nodes side by side: their record gathers are one
            # address and their table gathers share cache lines (the cos-major table); measured
            # on the hybrid BRDF at 15 deg, 2^20 rays: 13.2 -> 10.3 s with the table
            if n_dir == 1:
                slot, leaf = split_lanes(mi, dr.arange(U, C * M), M)
            else:
                leaf, slot = split_lanes(mi, dr.arange(U, C * M), C)
            # which node of the bin: counted from the first slot of all (not of this chunk), as
            # the exact records' nodes are (_ExactRecords.values)
            side = (dr.gather(U, parity, leaf) + dr.opaque(U, start) + slot) & 1 if P > 1 else None
            node = (dr.opaque(U, start) + slot) * P + (side if P > 1 else 0)
            values = exact.values(start * P, C * P) if exact is not None else None
            I = self._chunk_intensity(tree, sel, (L, leaf, node, dr.opaque(U, start * P)), chain, kmax, C * P, M,
                                      stokes0, exact, values)
            if weight is not None:
                I = I * dr.gather(F, weight, leaf)
            nodes = slice(start * P, (start + C) * P)
            # float64 accumulation: a float32 sum over 1e5 paths would err by ~1e-5
            I = mi.Float64(I) * float(P)
            dr.eval(I)                   # once, whatever the sums below
            if n_dir == 1:
                sums = [np.asarray(dr.block_sum(dr.select(side == q, I, 0.0), M), dtype=np.float64)
                        for q in range(P)] if P > 1 else [np.asarray(dr.block_sum(I, M), dtype=np.float64)]
                out[0, nodes] = np.stack(sums, axis=1).ravel()
                continue
            acc = dr.zeros(mi.Float64, C * P * n_dir)
            dr.scatter_reduce(dr.ReduceOp.Add, acc, I, (node - dr.opaque(U, start * P)) * n_dir + dr.gather(U, leaf_bin, leaf))
            out[:, nodes] = np.asarray(acc, dtype=np.float64).reshape(C * P, n_dir).T
        return out

    def _chunk_intensity(self, tree, sel, lanes, chain, kmax, C, M, stokes0, exact, exact_values):
        """Detected intensity of every (node, path) lane; ``lanes`` = (bounce counts of the
        paths, each lane's path and node, the chunk's first node); ``C`` nodes in the chunk."""
        import drjit as dr
        mi = self.mi
        F, U = mi.Float, mi.UInt32
        L, leaf, node, first = lanes
        Lr = dr.gather(U, L, leaf)
        n = dr.width(leaf)
        S = [dr.full(F, 1.0, n), dr.gather(F, stokes0[0], leaf), dr.gather(F, stokes0[1], leaf), dr.zeros(F, n)]
        rec = tree.records
        Mo = dr.opaque(U, M)
        for b in range(kmax):
            act = b < Lr
            r = dr.gather(U, chain, dr.select(act, Lr - 1 - b, 0) * Mo + leaf, act)
            cos = dr.gather(F, rec.cos, r, act)
            tid, branch = self.table_id(dr.gather(U, rec.flags, r, act))
            A, B, re, im = self.table.lookup_node_drjit(node, cos, tid, range(4), 4 * branch)
            if exact is not None:
                A, B, re, im = exact.replace(r, node - first, dr.opaque(U, C), branch, exact_values, (A, B, re, im), act)
            if self.polarization == "average":
                S[0] = dr.select(act, 0.5 * (A + B) * S[0], S[0])
                continue
            r1, r2 = rotate_stokes(S[1], S[2], dr.gather(F, rec.c2, r, act), dr.gather(F, rec.s2, r, act))
            new = apply_mueller(mueller_coefficients(A, B, re, im), S[0], r1, r2, S[3])
            S = [dr.select(act, x, y) for x, y in zip(new, S)]
        if self.analyzer_deg is None or self.polarization != "stokes":
            return S[0]
        gl = dr.gather(U, sel, leaf)
        r1, r2 = rotate_stokes(S[1], S[2], dr.gather(F, tree.leaves.c2, gl), dr.gather(F, tree.leaves.s2, gl))
        psi = math.radians(self.analyzer_deg)
        return 0.5 * (S[0] + math.cos(2 * psi) * r1 + math.sin(2 * psi) * r2)


def _path_parity(mi, tree: RayTree, root):
    """Per path (source ray ``root``), 0 or 1: which node of the first bin it is evaluated at
    (then alternating from bin to bin). A hash of the source ray's number in its batch where
    the tree has it (the same whatever the chunking), else of the path's place in the group.
    Hashed, not the number's own low bit: the source's Sobol points put every even-numbered
    ray in one half of the cell, which would tie the node to the place."""
    import drjit as dr
    U = mi.UInt32
    index = getattr(tree, "index", None)
    if index is None:
        return to_jit(U, node_parity(np.arange(dr.width(root))), np.uint32)
    return dr.gather(U, to_jit(U, node_parity(np.asarray(index)), np.uint32), root)


def node_parity(index) -> np.ndarray:
    """0 or 1 per integer ``index``: the top bit of MurmurHash3's 32-bit finalizer of
    ``index >> 1``, flipped for odd indices. Each pair (2k, 2k + 1) gets one of each, so a batch's
    rays split evenly between the nodes (a plain hash left the same surplus in every batch, a
    bias no error bar sees), while the hash decides which of the pair gets which."""
    index = np.asarray(index)
    return _murmur_top_bit(index >> 1) ^ (index & 1).astype(np.uint32)


def _murmur_top_bit(index) -> np.ndarray:
    """The top bit of MurmurHash3's 32-bit finalizer (every bit of the index mixed into it)."""
    h = np.asarray(index).astype(np.uint32)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return h >> np.uint32(31)


def fast_exact_channels(stack, wavelength_nm, cos_theta):
    """The table's eight polarized channels by the exact recursion in float64 (shape broadcast
    + (8,)), through one unrolled Dr.Jit kernel (~10x NumPy here, equal to 1e-13), for stacks of
    up to ``FAST_EXACT_LAYERS`` layers; None for deeper stacks or without a usable LLVM."""
    if len(stack.layers) > FAST_EXACT_LAYERS:
        return None
    from ..optics.drjit_backend import evaluate_numpy
    from ..optics.table import CHANNELS
    wl, c = np.broadcast_arrays(np.asarray(wavelength_nm, dtype=np.float64),
                                np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0))
    try:
        return _dr_exact(stack, wl, c, evaluate_numpy, CHANNELS["polarized"])
    except RuntimeError:            # no usable LLVM backend
        return None


#: Sizes of the exact kernel's padded chunks (the recorded kernel replays for one size; two
#: keep the padding under 2^15 evaluations: 2^18 alone padded 74 000 to 262 144). Totals up to
#: 2^12 are one chunk of 2^12.
EXACT_STEPS = (2 ** 18, 2 ** 15)


def _dr_exact(stack, wl, c, evaluate_numpy, names) -> np.ndarray:
    """Exact float64 channels through the Dr.Jit kernel, in padded chunks of the
    :data:`EXACT_STEPS` sizes (the largest that the rest fills, the smallest last)."""
    flat_wl, flat_ang = wl.ravel(), np.degrees(np.arccos(c.ravel()))
    size = flat_wl.size
    out = np.empty((size, len(names)))
    start = 0
    while start < size:
        step = 2 ** 12 if size <= 2 ** 12 else next((s for s in EXACT_STEPS if s <= size - start), EXACT_STEPS[-1])
        n = min(step, size - start)
        pad_wl, pad_ang = np.full(step, flat_wl[start]), np.zeros(step)
        pad_wl[:n], pad_ang[:n] = flat_wl[start:start + n], flat_ang[start:start + n]
        res = evaluate_numpy(stack, pad_wl, pad_ang, double=True, what="channels")
        for i, ch in enumerate(names):
            out[start:start + n, i] = res[ch][:n]
        start += n
    return out.reshape(wl.shape + (len(names),))


class _ExactRecords:
    """Exact channels for the records of exact-evaluated tables that multi-bounce paths use:
    one evaluation per distinct (table, cos), per node chunk; with the paths' node ``parity``
    (``node_split``), only at the nodes the paths through it are evaluated at."""

    def __init__(self, optics: PathOptics, tree: RayTree, chain_np: np.ndarray, parity=None):
        self.optics = optics
        used = np.unique(chain_np[chain_np != NO_RECORD])
        flags = np.asarray(tree.records.flags)[used]
        tid, _ = optics.table_id(flags)
        keep = np.isin(tid, list(optics.exact_tables))
        used, tid = used[keep], tid[keep]
        cos = np.asarray(tree.records.cos)[used].astype(np.float64)
        if optics.exact_cells:      # filled tables: only the records in cells that miss the bound
            from ..optics.table import grid_cell
            j, _ = grid_cell(cos, optics.table.n_cos)
            keep = np.ones(len(used), dtype=bool)
            for t, bad in optics.exact_cells.items():
                keep &= (tid != t) | bad[j]
            used, tid, cos = used[keep], tid[keep], cos[keep]
        pairs, inv = np.unique(np.column_stack([tid, cos]), axis=0, return_inverse=True)
        self.pairs = pairs
        uid = np.full(dr_width(tree.records.cos), NO_RECORD, dtype=np.uint32)
        uid[used] = inv.astype(np.uint32).ravel()
        self.uid = to_jit(optics.mi.UInt32, uid, np.uint32)
        #: per pair, bit q set where a path of parity q goes through it (None: all nodes)
        self.parities = None
        if parity is not None:
            bits = np.zeros(len(uid), dtype=np.uint8)
            for q in (0, 1):
                rec = chain_np[:, parity == q].ravel()
                bits[rec[rec != NO_RECORD]] |= np.uint8(1 << q)
            self.parities = np.zeros(len(pairs), dtype=np.uint8)
            np.bitwise_or.at(self.parities, inv.ravel(), bits[used])

    def values(self, start: int, C: int):
        """Flat Float array (n_pairs, C, 8) of the exact channels at nodes [start, start + C)."""
        nodes = self.optics.table.wavelength_nm[start:start + C]
        out = np.zeros((len(self.pairs), C, 8))
        n = np.arange(start, start + C)
        # the node of slot n // 2 a path of parity q is evaluated at (see PathOptics._multi_bounce)
        cols = [np.arange(C)] if self.parities is None else [np.nonzero((n & 1) == (((n >> 1) + q) & 1))[0]
                                                             for q in (0, 1)]
        for t in np.unique(self.pairs[:, 0]).astype(int):
            rr, cc = [], []                   # the (pair, node) entries to evaluate: one call
            for bits in ((None,) if self.parities is None else (1, 2, 3)):
                rows = np.nonzero((self.pairs[:, 0] == t) & (True if bits is None else self.parities == bits))[0]
                c = cols[0] if bits in (None, 1) else (cols[1] if bits == 2 else np.arange(C))
                r2, c2 = np.meshgrid(rows, c, indexing="ij")
                rr.append(r2.ravel())
                cc.append(c2.ravel())
            rr, cc = np.concatenate(rr), np.concatenate(cc)
            if len(rr):
                out[rr, cc] = self.optics.exact(t, nodes[cc], self.pairs[rr, 1])
        return to_jit(self.optics.mi.Float, out)

    def replace(self, r, node_in_chunk, C, branch, values, table_values, active):
        """The four channels, exact where the record's table is exact-evaluated."""
        import drjit as dr
        mi = self.optics.mi
        u = dr.gather(mi.UInt32, self.uid, r, active)
        use = active & (u != NO_RECORD)
        base = (u * C + node_in_chunk) * 8 + 4 * branch
        return [dr.select(use, dr.gather(mi.Float, values, base + c, use), v) for c, v in enumerate(table_values)]


def dr_width(x) -> int:
    import drjit as dr
    return dr.width(x)
