"""Phase 1 of the forward engine: the paper's tree of rays, traced as a Dr.Jit wavefront.

One event per pass, vectorised over all live rays: intersect the sample (Mitsuba's
``scene.ray_intersect``), wrap rays that leave the periodic cell sideways, test rays that
leave the sample upwards against the detector, and replace each hit ray by its reflected and
(lossless substrates) refracted successors, each carrying its band-mean intensity. A
successor below the paper's collapse level ``i_c`` is not created. The specular directions do
not depend on wavelength, so the tree is wavelength-free: it records per successor only what
the optics phase needs (the local cos, side and branch, and the rotation of the Stokes
reference axis into the hit's s axis).

Where every bit of the source power goes is booked in a :class:`PowerLedger` (band-mean
powers): detected, or lost in one named way. They add up to the source power; the engine checks
that at the end of every run.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from .._cli_interrupt import raise_if_interrupted
from ..jit_arrays import aligned
from ..optics.polarization import rotation_cos_sin
from ..optics.table import snell_cos_squared
from .detection import DetectorFrame

__all__ = ["RayFront", "BounceRecords", "Leaves", "RayTree", "PowerLedger", "TreeTracer",
           "split_lanes", "refracted_cos_squared", "only_paths", "FLAG_BACK", "FLAG_TRANS", "NO_RECORD", "LOSSES",
           "PATHS"]

FLAG_BACK = 1      # hit from inside the substrate
FLAG_TRANS = 2     # refracted (transmission branch)
NO_RECORD = 0xFFFFFFFF

#: Which detected paths a run measures (:func:`only_paths`)
PATHS = ("all", "air", "substrate")
#: Where undetected power goes (band-mean), in the order of :class:`PowerLedger`.
LOSSES = ("lost_down", "missed_sample", "missed_detector", "absorbed", "collapsed",
          "too_many_bounces", "unfinished")
#: The fates of a ray at one event, by the code the event kernel gives it (0: it bounces, 6: it
#: wraps into the cell; neither is booked).
FATE_NAMES = ("", "detected", "missed_detector", "lost_down", "missed_sample", "too_many_bounces", "")


@dataclass
class PowerLedger:
    """Band-mean power, in units of one source ray, and ray counts, per fate."""

    flux: dict = field(default_factory=lambda: {k: 0.0 for k in ("detected",) + LOSSES})
    counts: dict = field(default_factory=lambda: {k: 0 for k in ("detected", "split", "events", "ray_events")
                                                  + LOSSES})

    #: power of the traced source rays (their weights' sum; 0: one per source ray)
    source: float = 0.0

    def add(self, other: "PowerLedger") -> None:
        for k, v in other.flux.items():
            self.flux[k] += v
        for k, v in other.counts.items():
            self.counts[k] += v
        self.source += other.source

    def source_power(self, source_rays: int) -> float:
        """The source power the fluxes add up to: the traced rays' weights, else their count."""
        return self.source if self.source > 0 else float(max(source_rays, 1))

    def unaccounted(self, source_rays: int) -> float:
        """1 - (detected + every loss) / source power: zero up to float rounding; zero where no
        ray was traced at all (a beam drawn cell by cell drops the rays no translate covers:
        a batch of one ray can have none, with nothing to balance)."""
        total = sum(self.flux.values())
        if self.source == 0 and total == 0 and self.counts["events"] == 0:
            return 0.0
        return 1.0 - total / self.source_power(source_rays)


def _take(mi, v, idx):
    """Rows ``idx`` of a 1-D array or a 3-vector array."""
    import drjit as dr
    if dr.size_v(v) == 3:          # Vector3f, Point3f, Normal3f: kept as Vector3f
        return mi.Vector3f(*(dr.gather(mi.Float, c, idx) for c in (v.x, v.y, v.z)))
    return dr.gather(type(v), v, idx)


def concat(mi, parts):
    """Concatenate 1-D (or 3-vector) arrays by scatters at opaque offsets: the kernel's IR does
    not depend on the sizes, so it compiles once (dr.concat bakes offsets in as literals)."""
    import drjit as dr
    if len(parts) == 1:
        return parts[0]
    if dr.size_v(parts[0]) == 3:
        return mi.Vector3f(*(concat(mi, [p[c] for p in parts]) for c in range(3)))
    sizes = [dr.width(p) for p in parts]
    out = dr.empty(type(parts[0]), sum(sizes))
    offset = 0
    for part, size in zip(parts, sizes):
        dr.scatter(out, part, dr.arange(mi.UInt32, size) + dr.opaque(mi.UInt32, offset))
        offset += size
    return out


@dataclass
class RayFront:
    """The live rays of one event: position, direction, Stokes reference axis, lattice shift,
    source ray (root), bounce record of the last hit (parent), bounces so far (k), intensity."""

    o: object
    d: object
    e1: object
    shift: object
    root: object
    parent: object
    k: object
    intensity: object


@dataclass
class BounceRecords:
    """One record per created successor: |cos| at the hit, flags (side, branch, stack << 2),
    cos/sin of twice the rotation of the reference axis into the hit's s axis, parent record."""

    cos: object = None
    flags: object = None
    c2: object = None
    s2: object = None
    parent: object = None


@dataclass
class Leaves:
    """Detected rays: their last record, source ray, bounce count, the rotation of their
    reference axis into the detector's 's' axis, and their direction bin (0 for an aperture)."""

    parent: object = None
    root: object = None
    n: object = None
    c2: object = None
    s2: object = None
    bin: object = None

    def __len__(self) -> int:
        import drjit as dr
        return 0 if self.root is None else dr.width(self.root)


@dataclass
class RayTree:
    """The traced tree of one chunk of source rays."""

    records: BounceRecords
    leaves: Leaves
    S1: np.ndarray
    S2: np.ndarray
    rays: int
    ledger: PowerLedger
    #: each source ray's weight (NumPy), None: all 1
    weight: np.ndarray | None = None
    #: each source ray's number in its batch (NumPy, ``SourceRays.index``), None: unknown
    index: np.ndarray | None = None
    #: the rays cut at ``max_bounces`` (hitting the sample with no bounce left), as leaves
    #: (bin 0): the optics phase gives the power they carried per wavelength (the ledger's
    #: band means understate it where a high-reflectance band meets many bounces)
    truncated: Leaves | None = None


def only_paths(mi, tree: RayTree, which: str, depth: int) -> RayTree:
    """``tree`` with only the leaves of ``which`` paths (:data:`PATHS`): ``"substrate"``, those
    with a refraction among their records (into the substrate: every path back out of it has
    one), ``"air"`` the others, ``"all"`` the tree itself. ``depth``: the longest path (records
    followed from each leaf up to its source ray)."""
    import dataclasses

    import drjit as dr
    if which == "all" or not len(tree.leaves):
        return tree
    U = mi.UInt32
    cur, through = U(tree.leaves.parent), dr.zeros(mi.Bool, len(tree.leaves))
    for _ in range(depth):
        live = cur != NO_RECORD
        flags = dr.gather(U, tree.records.flags, cur, live)
        through |= live & ((flags & FLAG_TRANS) != 0)
        cur = dr.select(live, dr.gather(U, tree.records.parent, cur, live), U(NO_RECORD))
    keep = dr.compress(through if which == "substrate" else ~through)
    leaves = Leaves(**{f.name: dr.gather(type(getattr(tree.leaves, f.name)), getattr(tree.leaves, f.name), keep)
                       for f in fields(Leaves)})
    return dataclasses.replace(tree, leaves=leaves)


def split_lanes(mi, lane, n: int):
    """(lane // n, lane % n): which of back-to-back arrays of ``n`` entries each ``lane``
    (``mi.UInt32``) falls in, and its index there, with ``n`` opaque (one kernel whatever ``n``)
    and no integer division (LLVM has no vector one, and a scalarised one cost 60 ns a lane):
    the quotient is floor((lane + 1/2) / n) in float64, exact for lane < 2^32 (its error,
    < 2^-20 / n, is below the 1 / (2 n) that separates (lane + 1/2) / n from an integer)."""
    import drjit as dr
    U = mi.UInt32
    q = U(dr.floor((mi.Float64(lane) + 0.5) * dr.opaque(mi.Float64, 1.0 / n)))
    return q, lane - q * dr.opaque(U, n)


def refracted_cos_squared(eta, stack_id, back, cos_abs):
    """cos^2 of the refracted angle of hits at ``cos_abs`` on stack ``stack_id`` (``eta``: its
    (exterior, substrate) indices), from the substrate where ``back``: Snell's
    :func:`~calidea_mi.optics.table.snell_cos_squared` per stack and side (<= 0 beyond the
    critical angle; from the denser side free of float32 cancellation near it)."""
    import drjit as dr
    out = None
    for i, (n_ext, n_sub) in enumerate(eta):
        here = dr.select(back, snell_cos_squared(cos_abs, float(n_sub), float(n_ext)),
                         snell_cos_squared(cos_abs, float(n_ext), float(n_sub)))
        out = here if out is None else dr.select(stack_id == i, here, out)
    return out


def _collect(mi, cls, parts: dict):
    return cls(**{k: (concat(mi, v) if v else None) for k, v in parts.items()})


class TreeTracer:
    """Traces chunks of source rays through ``sample`` (see the module docstring).

    ``band_mean(stack_id, back, cos)`` gives the band-mean (R, T) of hits (the response
    table's band-mean lookup); ``eta`` the (exterior, substrate) indices of each stack;
    ``detector_frame`` follows :class:`~calidea_mi.spectrometer.detection.DetectorFrame`'s
    protocol (an aperture, or a goniometer's direction bins)."""

    def __init__(self, mi, sample, detector_frame: DetectorFrame, band_mean, eta, *, transmission: bool,
                 max_bounces: int, collapse: float, max_events: int):
        self.mi, self.sample, self.det = mi, sample, detector_frame
        self.band_mean, self.eta = band_mean, eta
        self.transmission, self.max_bounces = transmission, max_bounces
        self.collapse = max(float(collapse), 1e-30)
        self._level = None           # per source ray of the chunk being traced (weighted rays)
        self.max_events = max_events
        #: whether the rays cut at max_bounces are kept as ``RayTree.truncated`` (a goniometer's
        #: check of their power per wavelength; an aperture's is the ledger's)
        self.keep_truncated = False
        self._cut = None             # (the cut rays' leaves of the chunk being traced)
        shapes = sample.scene.shapes()
        self._shape_ptrs = [mi.ShapePtr(s) for s in shapes] if len(sample.stacks) > 1 else None

    def trace(self, rays) -> RayTree:
        import drjit as dr
        mi = self.mi
        front = self._front(rays)
        weight = getattr(rays, "weight", None)
        # the collapse level is relative to a path's own source ray: a weighted ray (importance
        # sampling, thinning) collapses where its unweighted twin would, whatever its weight
        self._level = None if weight is None else mi.Float(aligned(self.collapse * weight, np.float32))
        records = {f.name: [] for f in fields(BounceRecords)}
        leaves = {f.name: [] for f in fields(Leaves)}
        self._cut = {f.name: [] for f in fields(Leaves)} if self.keep_truncated else None
        ledger = PowerLedger()
        self._n_records = 0
        while dr.width(front.root) and ledger.counts["events"] < self.max_events:
            raise_if_interrupted()                       # (a Ctrl-C a library swallowed)
            ledger.counts["events"] += 1
            ledger.counts["ray_events"] += dr.width(front.root)
            front = self._event(front, records, leaves, ledger)
            if front is None:
                break
            dr.eval(front, records, leaves)
        if front is not None and dr.width(front.root):
            ledger.counts["unfinished"] += dr.width(front.root)
            ledger.flux["unfinished"] += float(dr.sum(mi.Float64(front.intensity))[0])
        self._level = None
        ledger.source = float(np.sum(weight, dtype=np.float64)) if weight is not None else float(len(rays))
        cut, self._cut = self._cut, None
        cut = None if cut is None else _collect(mi, Leaves, cut)
        return RayTree(_collect(mi, BounceRecords, records), _collect(mi, Leaves, leaves),
                       rays.S1, rays.S2, len(rays), ledger, weight, getattr(rays, "index", None),
                       cut)

    def _front(self, rays) -> RayFront:
        import drjit as dr
        mi = self.mi
        n = len(rays)
        V, U = mi.Vector3f, mi.UInt32

        def vec(a):
            return V(*(mi.Float(aligned(a[:, c], np.float32)) for c in range(3)))

        return RayFront(o=vec(rays.origins_um), d=vec(rays.directions), e1=vec(rays.e1), shift=vec(rays.shift_um),
                        root=dr.arange(U, n), parent=dr.full(U, NO_RECORD, n), k=dr.zeros(U, n),
                        intensity=dr.full(mi.Float, 1.0, n) if getattr(rays, "weight", None) is None
                        else mi.Float(aligned(rays.weight, np.float32)))

    # ------------------------------------------------------------------ one event
    def _event(self, f: RayFront, records, leaves, ledger):
        """One event: intersect, wrap, detect, split; book the fates; the next front.
        One kernel evaluates every per-ray quantity (the intersection included); the fates are
        booked from three arrays on the host, and the successors and wrapped rays are compacted
        by one ``dr.compress`` into one gather kernel (a few kernels per event, not ~170)."""
        import drjit as dr
        mi = self.mi
        s = self.sample
        si = s.scene.ray_intersect(mi.Ray3f(f.o, f.d))
        hit = si.is_valid()
        t_top = dr.select(f.d.z > 0, (s.z_top_um - f.o.z) / f.d.z, dr.inf)
        t_bot = dr.select(f.d.z < 0, (s.z_bottom_um - f.o.z) / f.d.z, dr.inf)
        wrap, o_wrap, T_wrap = dr.zeros(mi.Bool, dr.width(f.root)), None, None
        if s.cell is not None:
            t_wall, T_wrap = s.cell.exit_drjit(mi, f.o, f.d)
            wrap = ~hit & (t_wall < dr.minimum(t_top, t_bot))
            o_wrap = f.o + t_wall * f.d - T_wrap
        escape = ~hit & ~wrap & (f.d.z > 0)
        got, leaf_c2, leaf_s2, leaf_bin = self.det.detect(mi, f.o + f.shift, f.d, f.e1, escape)
        hit_info = self._hit(f, si, hit)
        branches = self._branches(f, si, hit_info)
        down = ~hit & ~wrap & (f.d.z <= 0)
        code, powers = self._fates(f, hit, escape, got, down, hit_info, branches)
        dr.eval(code, powers, got, leaf_c2, leaf_s2, leaf_bin, wrap, o_wrap, T_wrap, hit_info, branches)
        n_wrap = self._book(np.asarray(code), np.asarray(f.intensity), [np.asarray(p) for p in powers], ledger)
        self._leaves(f, got, (leaf_c2, leaf_s2, leaf_bin), leaves)
        if self._cut is not None:
            self._leaves(f, (code & 7) == 5, (leaf_c2, leaf_s2, dr.zeros(mi.UInt32, dr.width(f.root))), self._cut)
        return self._next_front(f, hit_info, branches, (wrap, o_wrap, T_wrap), n_wrap, records)

    def _fates(self, f: RayFront, hit, escape, got, down, h: dict, branches: list):
        """Per ray: a fate code (bits 0-2: :data:`FATE_NAMES` index; bits 3-4: collapsed
        successors; bit 5: split into two successors) and the float32 powers the ledger needs
        (collapsed, absorbed and, without a transmitted lobe, refracted into the substrate)."""
        import drjit as dr
        U = self.mi.UInt32
        bounce = h["bounce"]
        code = dr.select(hit, dr.select(f.k < self.max_bounces, U(0), U(5)), U(6))
        code = dr.select(escape, dr.select(got, U(1), U(2)), code)
        code = dr.select(down, dr.select(f.k > 0, U(3), U(4)), code)
        n_coll = U(0)
        collapsed = 0.0
        for ok, _, w, _, _ in branches:
            lost = bounce & ~ok & (w > 0)
            n_coll += dr.select(lost, U(1), U(0))
            collapsed += dr.select(lost, w, 0.0)
        code |= n_coll << 3
        if self.transmission:
            code |= dr.select(branches[0][0] & branches[1][0], U(32), U(0))
        # light the stack absorbs, and (no transmitted lobe) light refracted into the substrate
        powers = [dr.select(bounce, collapsed, 0.0), dr.select(bounce, f.intensity * (1.0 - h["R"] - h["T"]), 0.0)]
        if not self.transmission:
            powers.append(dr.select(bounce, f.intensity * h["T"], 0.0))
        return code, powers

    def _book(self, code, intensity, powers, ledger) -> int:
        """Book one event's fates (float64 sums on the host); returns the wrapped rays' count."""
        fate = code & 7
        flux = np.bincount(fate, weights=intensity.astype(np.float64), minlength=7)
        count = np.bincount(fate, minlength=7)
        for i, name in enumerate(FATE_NAMES):
            if name:
                ledger.flux[name] += float(flux[i])
                ledger.counts[name] += int(count[i])
        ledger.flux["collapsed"] += float(np.sum(powers[0], dtype=np.float64))
        ledger.flux["absorbed"] += float(np.sum(powers[1], dtype=np.float64))
        if not self.transmission:
            ledger.flux["lost_down"] += float(np.sum(powers[2], dtype=np.float64))
        ledger.counts["collapsed"] += int(np.sum((code >> 3) & 3))
        if self.transmission:
            ledger.counts["split"] += int(np.count_nonzero(code & 32))
        return int(count[6])

    def _hit(self, f: RayFront, si, hit) -> dict:
        """Local frame of each hit: |cos|, side, the rotation into its s axis, and flags."""
        import drjit as dr
        mi = self.mi
        nn = dr.normalize(si.n if self.sample.normals == "geometric" else si.sh_frame.n)
        cos_in = -dr.dot(f.d, nn)
        back = cos_in < 0
        stack_id = self._stack_index(si) if self._shape_ptrs else mi.UInt32(0)
        s_ax = dr.cross(f.d, nn)
        s_len = dr.norm(s_ax)
        s_ax = dr.select(s_len > 1e-7, s_ax / dr.maximum(s_len, 1e-30), f.e1)
        c2, s2 = rotation_cos_sin(dr.dot(s_ax, f.e1), dr.dot(s_ax, dr.cross(f.d, f.e1)))
        flags = mi.UInt32(dr.select(back, FLAG_BACK, 0)) | (stack_id << 2)
        eps = 1e-4 * (1.0 + dr.maximum(dr.maximum(dr.abs(si.p.x), dr.abs(si.p.y)), dr.abs(si.p.z)))
        return dict(bounce=hit & (f.k < self.max_bounces), back=back, n_f=dr.select(back, -nn, nn),
                    cos_abs=dr.abs(cos_in), stack_id=stack_id, s_ax=s_ax, c2=c2, s2=s2, flags=flags,
                    p=si.p, eps=eps)

    def _branches(self, f: RayFront, si, h: dict) -> list:
        """(created mask, direction, intensity, flags, origin, weight before the collapse test)
        of the reflected and (if followed) transmitted successors; also books R, T in ``h``."""
        import drjit as dr
        mi = self.mi
        R, T = self.band_mean(h["stack_id"], h["back"], h["cos_abs"])
        d_r = dr.normalize(f.d + 2 * h["cos_abs"] * h["n_f"])
        int_r = f.intensity * R
        level = self.collapse if self._level is None else dr.gather(mi.Float, self._level, f.root)
        out = [(h["bounce"] & (int_r >= level), d_r, int_r, h["flags"], h["p"] + h["eps"] * h["n_f"])]
        h["R"], h["T"] = R, T
        if self.transmission:
            n_ext = self._per_stack(h["stack_id"], [e[0] for e in self.eta])
            n_sub = self._per_stack(h["stack_id"], [e[1] for e in self.eta])
            eta = dr.select(h["back"], n_sub / n_ext, n_ext / n_sub)
            cos2_t = refracted_cos_squared(self.eta, h["stack_id"], h["back"], h["cos_abs"])
            cos_t = dr.safe_sqrt(cos2_t)
            d_t = dr.normalize(eta * f.d + (eta * h["cos_abs"] - cos_t) * h["n_f"])
            h["T"] = dr.select(cos2_t > 0, T, 0.0)              # none beyond the critical angle
            int_t = f.intensity * h["T"]
            out.append((h["bounce"] & (int_t >= level), d_t, int_t, h["flags"] | FLAG_TRANS,
                        h["p"] - h["eps"] * h["n_f"]))
        return out

    def _leaves(self, f: RayFront, got, detected, leaves: dict) -> None:
        import drjit as dr
        mi = self.mi
        c2, s2, direction_bin = detected
        gi = dr.compress(got)
        if dr.width(gi):
            for key, v in (("parent", f.parent), ("root", f.root), ("n", f.k), ("c2", c2), ("s2", s2),
                           ("bin", direction_bin)):
                leaves[key].append(_take(mi, v, gi))

    def _next_front(self, f: RayFront, h: dict, branches: list, wrapped, n_wrap: int, records: dict):
        """The next front, in the order reflected, transmitted, wrapped (each in ray order):
        one ``dr.compress`` over the rays of every segment, then one gather kernel for the
        front and one for the new bounce records (ids ``n_records + lane``). None if empty."""
        import drjit as dr
        mi = self.mi
        U = mi.UInt32
        wrap, o_wrap, T_wrap = wrapped
        segs = [(ok, o, d, w) for ok, d, w, _, o in branches]
        if o_wrap is not None:
            segs.append((wrap, o_wrap, f.d, f.intensity))
        n = dr.width(f.root)
        lane = dr.arange(U, len(segs) * n)
        seg, i = split_lanes(mi, lane, n)
        mask = dr.gather(mi.Bool, segs[0][0], i)
        for k in range(1, len(segs)):
            mask = dr.select(seg == k, dr.gather(mi.Bool, segs[k][0], i), mask)
        sel = dr.compress(mask)
        m = dr.width(sel)
        if m == 0:
            return None
        n_split = m - (n_wrap if o_wrap is not None else 0)          # successors (new records)
        seg, src = split_lanes(mi, sel, n)
        split = seg < len(branches)

        def pick(k):       # field k (1: origin, 2: direction, 3: intensity) of each lane's segment
            out = _take(mi, segs[0][k], src)
            for j in range(1, len(segs)):
                out = dr.select(seg == j, _take(mi, segs[j][k], src), out)
            return out

        shift = _take(mi, f.shift, src)
        if o_wrap is not None:
            shift = dr.select(split, shift, shift + _take(mi, T_wrap, src))
        ids = dr.opaque(U, self._n_records) + dr.arange(U, m)
        nxt = RayFront(o=pick(1), d=pick(2), e1=dr.select(split, _take(mi, h["s_ax"], src), _take(mi, f.e1, src)),
                       shift=shift, root=_take(mi, f.root, src),
                       parent=dr.select(split, ids, _take(mi, f.parent, src)),
                       k=_take(mi, f.k, src) + dr.select(split, U(1), U(0)), intensity=pick(3))
        if n_split:
            r = dr.gather(U, sel, dr.arange(U, n_split))
            rs, rsrc = split_lanes(mi, r, n)
            trans = dr.select(rs == 1, U(FLAG_TRANS), U(0))
            for key, v in (("cos", _take(mi, h["cos_abs"], rsrc)), ("flags", _take(mi, h["flags"], rsrc) | trans),
                           ("c2", _take(mi, h["c2"], rsrc)), ("s2", _take(mi, h["s2"], rsrc)),
                           ("parent", _take(mi, f.parent, rsrc))):
                records[key].append(v)
            self._n_records += n_split
        return nxt

    # ------------------------------------------------------------------ several stacks
    def _stack_index(self, si):
        import drjit as dr
        idx = self.mi.UInt32(0)
        for i, ptr in enumerate(self._shape_ptrs):
            idx = dr.select(si.shape == ptr, i, idx)
        return idx

    def _per_stack(self, stack_id, values):
        import drjit as dr
        out = self.mi.Float(values[0])
        for i, v in enumerate(values[1:], start=1):
            out = dr.select(stack_id == i, v, out)
        return out

