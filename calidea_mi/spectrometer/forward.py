"""The forward engine: the paper's multiscale method (Appendix) as a Dr.Jit wavefront tracer.

Rays leave the source (:mod:`.rays`), are traced through the sample as the paper's tree of
rays (:mod:`.tree`: Mitsuba's ``scene.ray_intersect``, the multilayer's reflected and
refracted successors at each hit, periodic wrapping, the detector's aperture from
:mod:`.detection`), and the detected paths go on to the optics phase (:mod:`.path_optics`:
Stokes vectors per wavelength node through each hit's Mueller matrix). Every wavelength of a
path shares its geometry, so the noise is geometric only, and ray origins are randomised
quasi-Monte Carlo points (scrambled Sobol): a flat sample gives R_flat exactly, and each of
``batches`` independent scramblings gives one estimate for the standard error.

Variance, not just speed (each lever unbiased, each can be switched off): the flat part of a
dimple lattice is a control variate of known mean (:mod:`.flat_part`: its rays' one-bounce
contribution is exact, their count's noise is subtracted), only every ``flat_thinning``-th of
its rays is traced (weighted; what their refracted successors bring back is still estimated),
and the paper's beam is drawn cell by cell (``stratify``: low-discrepancy over the cell,
weighted by the footprint's coverage). Source rays then carry weights (``SourceRays.weight``),
which the tree's intensities, the optics and the power ledger all follow.

Right or refused: the response table is held to a bound (refined, or replaced by the exact
recursion for a stack it cannot serve), each batch is traced in chunks of bounded size (memory
does not grow with the ray count), and every run balances its power (detected + every loss =
source power) before it returns; truncations larger than the error bars are reported loudly.
"""
from __future__ import annotations

import functools
import math
import sys
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .. import resources
from ..optics.table import TABLE_TOLERANCE, ResponseTable
from ..validate import boolean, finite_number, one_of, ray_count, whole_number
from ..variants import POLARIZATIONS
from .detection import DetectorFrame
from .flat_part import FlatControl
from .path_optics import PathOptics, fast_exact_channels
from .rays import ILLUMINATIONS, EntryDensity, SourceRays, SourceSampler
from .sample import ForwardSample
from .setup import Detector, Source, check_polarization
from .spectrum import MeasuredSpectrum, merge_batches
from .tree import LOSSES, PATHS, PowerLedger, TreeTracer, only_paths

__all__ = ["ForwardEngine", "BinnedRun", "forward_spectrum", "AccuracyWarning", "gauss_legendre_nodes", "PLAIN_SAMPLING"]

#: Source rays traced at once: bounds the engine's memory whatever the ray count.
CHUNK_RAYS = 2 ** 18
#: Largest unaccounted share of the source power (float32 intensities, float64 sums).
BALANCE_TOLERANCE = 1e-4
#: Widest bin [nm] whose two wavelength nodes ``split_nodes`` shares out between multi-bounce
#: paths (0.6 nm apart they are nearly one; 10-nm bins: +6 % error bars at the same rays).
SPLIT_MAX_BIN_NM = 2.0
#: Response tables kept per process (read-only once built; each up to a few hundred MB).
TABLE_CACHE_SIZE = 2
_TABLE_CACHE: OrderedDict = OrderedDict()


#: Options that make a run the plain sum over ``SourceSampler``'s rays, every ray traced (no flat
#: control variate, thinning or cell strata): what a replay of the sampler's rays (e.g. the
#: recorded paths of :mod:`calidea_mi.fitting.paths`) reproduces to float rounding.
PLAIN_SAMPLING = {"flat_control": False, "flat_thinning": 1, "stratify": False, "split_nodes": False}


#: a spectrometer run whose detector saw fewer paths warns (its batches' spread says little)
MIN_DETECTED_PATHS = 10


class AccuracyWarning(UserWarning):
    """A result whose truncations or losses may exceed its error bars."""


@dataclass
class BinnedRun:
    """What :meth:`ForwardEngine.run_binned` traced: ``totals[batch, component, direction bin,
    wavelength bin]``, the detected intensity per source ray (components: total, 1, 2, 3+
    bounces), bin-averaged over each wavelength bin; the power ledger over all batches."""

    totals: np.ndarray
    ledger: PowerLedger
    rays: int
    partial: bool
    meta: dict
    #: ``paths[batch, direction bin]``: how many detected paths each bin's totals sum (of the
    #: run's ``paths``: all, air or substrate); a bin's batch error from a few is unreliable,
    #: and from none (0 +- 0) it says nothing was seen, not that the bin is dark
    paths: np.ndarray | None = None
    #: ``truncated[batch, wavelength bin]``: the power per source ray of the rays cut at
    #: ``max_bounces``, per wavelength (the ledger books band means)
    truncated: np.ndarray | None = None
    #: ``path_weights[batch, k, direction bin]``: the sum of those paths' source-ray weights
    #: (k = 0) and of their squares (k = 1): importance sampling's weights make a bin's
    #: effective number of paths (sum w)^2 / sum w^2 (:func:`effective_paths`)
    path_weights: np.ndarray | None = None


def effective_paths(weights) -> np.ndarray:
    """The effective number of paths (sum w)^2 / sum w^2 of ``weights`` (2, ...): the sums of
    the paths' source-ray weights (k = 0) and of their squares (k = 1) per bin, e.g. a run's
    ``path_weights`` summed over its batches: the count itself where every ray weighs the same;
    ten paths of which one outweighs the rest count about one."""
    sw = np.asarray(weights, dtype=np.float64)
    return np.where(sw[1] > 0, sw[0] ** 2 / np.where(sw[1] > 0, sw[1], 1.0), 0.0)


#: the widest spacing [nm] of a bin's wavelength nodes: the paper's stack's bin means are within
#: 2e-5 of a 2001-point rule at 10-nm spacing, but 7e-3 off (13 % of a dark bin) at 25 nm, two
#: nodes in a 50-nm bin (a tester's find: the BRDF had always used two)
NODE_SPACING_NM = 5.0


#: the most nodes a bin may have (a 400-nm bin at the default spacing has 80)
MAX_NODES_PER_BIN = 256


#: a bin spanning this many of a stack's interference fringes (or more) gets
#: ceil(2 fringes + 4) nodes: the mean of a unit sinusoid then within ~1e-3 (5 fringes: 14
#: nodes, 2e-6); fewer fringes are resolved by the spacing rule (the paper's stack: 0.13 in a
#: 5-nm bin, 1.3 in a 50-nm one)
FRINGES_RESOLVED = 0.5


#: how far a flat stack's bin mean of R may lie from a fine rule's with the nodes chosen
#: (:func:`nodes_per_bin`): the forward engine's agreement with its independent reference
BIN_MEAN_TOLERANCE = 1e-4
#: incidences [deg] at which the bin means are checked (a dip's walls see every angle; a
#: cavity's resonance moves to shorter wavelengths with the angle; not beyond 75 deg, where a
#: cavity's s resonance narrows further and R tends to 1 whatever the stack)
NODE_CHECK_ANGLES_DEG = (0.0, 45.0, 75.0)
#: the fine rule's node spacing [nm] (and at least 16 nodes a bin, and 4x the count it checks):
#: resonances down to ~0.1 nm wide (a quality factor of ~5000 at 550 nm) are resolved by it
REFERENCE_SPACING_NM = 0.05
#: the most layer x node x angle evaluations the check may take (~10 s here: 1.2e-7 s each); a
#: larger stack's nodes keep the fringe rule, with a warning
NODE_CHECK_BUDGET = 8e7


def nodes_per_bin(bins, stacks=(), resolve: bool = True) -> int:
    """Gauss-Legendre nodes per wavelength bin: 2 (exact for cubic variation), more where the
    widest bin would space them beyond ``NODE_SPACING_NM`` (20-nm bins: 4, 50 nm: 10), and more
    where a bin spans ``FRINGES_RESOLVED`` or more of a stack's fringes (:func:`fringes_per_bin`:
    a tester's 20-um layer aliased on 5-nm nodes, 63 % off with a zero error bar); then, with
    ``resolve``, doubled until every flat stack's bin means of R_s and R_p at
    ``NODE_CHECK_ANGLES_DEG`` lie within ``BIN_MEAN_TOLERANCE`` of a fine rule's (a tester's
    Fabry-Perot cavity: a 5-nm bin 0.785 against 0.768, with a zero error bar: its 2-nm wide
    resonance fell between the two nodes). One count per stack and bins, whatever the
    incidence (the engines of one stack share their response table). ValueError beyond
    ``MAX_NODES_PER_BIN``."""
    n = nodes_for_width(float(np.max(bins.widths_nm)))
    fringes = max([fringes_per_bin(s, bins) for s in stacks] or [0.0])
    if fringes >= FRINGES_RESOLVED:
        n = max(n, math.ceil(2.0 * fringes + 4.0))
    if n > MAX_NODES_PER_BIN:
        raise ValueError(f"a wavelength bin spans {fringes:.0f} interference fringes of the stack (its layers' "
                         f"optical thickness): {n} nodes per bin, more than {MAX_NODES_PER_BIN}; use narrower bins")
    for stack in stacks if resolve else ():
        cost = _check_cost(stack, bins, _fine_nodes(bins, n))
        if cost > NODE_CHECK_BUDGET:
            warnings.warn(f"the bin means of this {len(stack.layers)}-layer stack were not checked against a fine "
                          f"rule (~{cost / NODE_CHECK_BUDGET * 10:.0f} s): {n} nodes per bin from its fringes; give "
                          f"wavelengths_per_bin to choose them", AccuracyWarning, stacklevel=2)
            continue
        n = max(n, _resolved_nodes(stack, bins, n))
    return n


def _check_cost(stack, bins, fine: int) -> float:
    """Layer x node x angle evaluations of a check whose fine rule has ``fine`` nodes a bin
    (the fine rule's and about as many again for the counts it checks)."""
    return max(len(stack.layers), 1) * len(bins) * 2 * fine * len(NODE_CHECK_ANGLES_DEG)


def _fine_nodes(bins, n: int) -> int:
    """Nodes per bin of the fine rule that checks a count ``n``."""
    return max(16, 4 * n, math.ceil(float(np.max(bins.widths_nm)) / REFERENCE_SPACING_NM))


#: (stack JSON, bin edges, first count) -> :func:`_resolved_nodes`'s count: a sweep or a BRDF
#: table asks again for the same stack (bounded: a fit's stacks are all new)
_RESOLVED: "OrderedDict[tuple, int]" = OrderedDict()


def _resolved_nodes(stack, bins, n: int) -> int:
    """The fewest nodes from ``n`` on (doubling) whose bin means of the stack's R_s and R_p, at
    ``NODE_CHECK_ANGLES_DEG``, lie within ``BIN_MEAN_TOLERANCE`` of a rule of at least 4x as
    many nodes, ``REFERENCE_SPACING_NM`` apart or closer."""
    key = (stack.to_json(indent=None), tuple(np.asarray(bins.edges, dtype=np.float64).tolist()), n)
    if key in _RESOLVED:
        _RESOLVED.move_to_end(key)
        return _RESOLVED[key]
    fine = _fine_nodes(bins, n)
    reference = _bin_means(stack, bins, fine)
    while True:
        worst = float(np.max(np.abs(_bin_means(stack, bins, n) - reference)))
        if worst <= BIN_MEAN_TOLERANCE:
            break
        if 2 * n > MAX_NODES_PER_BIN:
            raise ValueError(f"the stack's reflectance changes faster than {n} wavelength nodes per bin resolve (its "
                             f"bin means move by {worst:.2g} against {fine} nodes'): use narrower bins, or give "
                             f"wavelengths_per_bin")
        n *= 2
        if _fine_nodes(bins, n) > fine:
            fine = _fine_nodes(bins, n)
            cost = _check_cost(stack, bins, fine)
            if cost > NODE_CHECK_BUDGET:         # (known off at n / 2; checking n would take too long)
                raise ValueError(f"the stack's reflectance changes faster than {n // 2} wavelength nodes per bin "
                                 f"resolve (its bin means move by {worst:.2g}), and checking more would take "
                                 f"~{cost / NODE_CHECK_BUDGET * 10:.0f} s: use narrower bins, or give "
                                 f"wavelengths_per_bin")
            reference = _bin_means(stack, bins, fine)
    _RESOLVED[key] = n
    while len(_RESOLVED) > 256:
        _RESOLVED.popitem(last=False)
    return n


def _bin_means(stack, bins, per_bin: int) -> np.ndarray:
    """(bins, angles, 2) bin means of R_s and R_p at ``NODE_CHECK_ANGLES_DEG`` on ``per_bin``
    Gauss-Legendre nodes."""
    nodes, weights = gauss_legendre_nodes(bins, per_bin)
    angles = np.asarray(NODE_CHECK_ANGLES_DEG)
    resp = stack.amplitudes(nodes[:, None], angles[None, :])
    R = np.stack([resp.R_s, resp.R_p], axis=-1)
    return (R * weights[:, None, None]).reshape(len(bins), per_bin, len(angles), 2).sum(axis=1)


def fringes_per_bin(stack, bins) -> float:
    """The most interference fringes a wavelength bin spans: width x 2 sum(n d) / lambda^2 at
    the bin's short edge (normal incidence, where the fringes are densest; n the largest real
    index of each layer over the bins)."""
    edges = np.asarray(bins.edges, dtype=np.float64)
    optical_nm = sum(float(np.max(np.real(l.material.nk(edges)))) * l.thickness_nm for l in stack.layers)
    return float(np.max(np.diff(edges) * 2.0 * optical_nm / edges[:-1] ** 2))


def nodes_for_width(width_nm: float) -> int:
    """:func:`nodes_per_bin` of a bin ``width_nm`` wide."""
    return max(2, math.ceil(float(width_nm) / NODE_SPACING_NM - 1e-9))


@functools.lru_cache(maxsize=32)
def _legendre_rule(n: int):
    """Gauss-Legendre nodes and weights on [-1, 1]: NumPy's eigenvalue solution (O(n^3)) for
    few nodes, SciPy's asymptotic one beyond (the node check's fine rule of a 300-nm bin has
    6000 nodes: 40 s by NumPy, 1.4 s by SciPy); read-only, kept per count."""
    if n <= 100:
        x, w = np.polynomial.legendre.leggauss(n)
    else:
        from scipy.special import roots_legendre
        x, w = roots_legendre(n)
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


def gauss_legendre_nodes(bins, per_bin: int):
    """Wavelength nodes [nm] and weights so that sum_j w_j f(l_j) over a bin = the bin mean."""
    x, w = _legendre_rule(int(per_bin))
    e = bins.edges
    lo, hi = e[:-1, None], e[1:, None]
    nodes = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x[None, :]
    return nodes.ravel(), np.tile(0.5 * w, len(bins))


_gauss_legendre_nodes = gauss_legendre_nodes  # the name the tests have used


def bin_mean_reflectance(stack, bins, incidence_deg: float, per_bin: int | None = None,
                         polarization: str = "unpolarized") -> np.ndarray:
    """The stack's R (unpolarized, or of s or p light) at ``incidence_deg`` averaged over each
    wavelength bin (``per_bin`` Gauss-Legendre nodes, the engine's; default
    :func:`nodes_per_bin`): the flat stack's spectrum, the weight of a BRDF's mirror lobe per
    unit flat share."""
    per_bin = nodes_per_bin(bins, [stack]) if per_bin is None else per_bin
    nodes, weights = gauss_legendre_nodes(bins, per_bin)
    R = stack.reflectance(nodes, incidence_deg, polarization)
    return (R * weights).reshape(len(bins), per_bin).sum(axis=1)


def engine_options(fixed=()) -> list[str]:
    """The keyword options of :class:`ForwardEngine` a caller may pass through, less ``fixed``
    (those the caller sets itself; the sample, source and detector always): one list for the
    measurement's and the BRDF's checks of unknown options."""
    import inspect
    return [k for k in inspect.signature(ForwardEngine).parameters
            if k not in ("sample", "source", "detector", *fixed)]


def check_engine_options(options: dict) -> dict:
    """``options`` of :class:`ForwardEngine` (a subset, by name) checked as the engine checks
    them, with no sample and no JIT: a sweep or a BRDF table refuses ``collapse=2`` before it
    makes its store (it failed at the first point, and the store it left refused the corrected
    command). Returns them normalized; the engine's own checks are these."""
    checks = {
        "polarization": lambda v: one_of("polarization", v, POLARIZATIONS),
        "transmission": lambda v: None if v is None else boolean("transmission", v),
        "max_bounces": lambda v: whole_number("max_bounces", v, 1, 64),
        "collapse": lambda v: finite_number("collapse", v, 0.0, 1.0, strict_max=True),
        "wavelengths_per_bin": lambda v: None if v is None else whole_number("wavelengths_per_bin", v, 1,
                                                                            MAX_NODES_PER_BIN),
        "cos_samples": lambda v: whole_number("cos_samples", v, 2),
        "illumination": lambda v: one_of("illumination", v, ILLUMINATIONS),
        "max_events": lambda v: whole_number("max_events", v, 1),
        "table_bound": lambda v: finite_number("table_bound", v, 0.0, strict_min=True),
        "chunk_rays": lambda v: whole_number("chunk_rays", v, 1),
        "flat_thinning": lambda v: whole_number("flat_thinning", v, 1),
        "paths": lambda v: one_of("paths", v, PATHS),
        "entry_density": lambda v: None if v is None else EntryDensity(v),
        **{k: (lambda name: lambda v: boolean(name, v))(k)
           for k in ("flat_control", "stratify", "split_nodes", "progress")},
    }
    return {k: checks[k](v) if k in checks else v for k, v in options.items()}


class ForwardEngine:
    """The paper's forward Monte Carlo, source -> sample -> detector.

    Parameters
    ----------
    sample : ForwardSample
    source : Source
    detector : Detector
    polarization : {"stokes", "average"}
        Track the Stokes vector per wavelength (default), or use the s/p average per hit.
    transmission : bool or None
        Follow refracted rays (the paper's transmitted successors). Default: when the
        substrate is lossless. Light refracted into an absorbing substrate is booked as lost.
    max_bounces : int
        Longest path kept (reflections + refractions).
    collapse : float
        The paper's i_c: a ray whose band-mean intensity falls below it is suppressed.
    wavelengths_per_bin : int or None
        Gauss-Legendre nodes per detector bin (2 is exact for cubic variation in a bin); default
        :func:`nodes_per_bin`, 2 for bins up to 10 nm, more for wider ones.
    cos_samples : int
        Nodes of the response table in cos(theta); refined automatically where the table
        cannot meet ``table_bound`` (``meta['table_error']``), exact recursion where that
        would not fit in memory.
    illumination : {"source", "cell"}
        Rays from the source's cross-section (default), or uniformly over one cell of a
        periodic sample (an infinitely wide beam).
    max_events : int
        Most tracing events (hits, wraps) per chunk; rays still alive then are booked as
        ``unfinished``.
    directions : object or None
        Replaces the detector's aperture test: an object with ``direction_bins`` and
        ``detect(mi, x, d, e1, escaping) -> (got, cos 2 phi, sin 2 phi, bin)`` (the protocol of
        :class:`~calidea_mi.spectrometer.detection.DetectorFrame`), e.g. a goniometer's
        hemisphere of outgoing-direction bins; ``detector`` still gives the wavelength bins
        and the analyzer. Measure with :meth:`run_binned`.
    flat_control : bool
        Subtract the flat part's count noise exactly (:mod:`.flat_part`: a control variate
        with a known mean, unbiased) where the sample and beam allow it (``meta['flat_share']``).
    flat_thinning : int
        With ``flat_control``: trace only every k-th ray that starts on the flat part of a
        dimpled sample, weighted k (their one-bounce part is exact; what their refracted
        successors bring back is estimated from the traced ones, unbiased). 1: trace all.
    stratify : bool
        Draw a collimated hexagonal beam on a periodic sample cell by cell (low-discrepancy
        over the cell, weighted by how often the footprint covers each point: the same
        expectation, :class:`~calidea_mi.spectrometer.rays.SourceSampler`); else over the
        beam's cross-section.
    split_nodes : bool
        With two wavelength nodes per bin and bins up to ``SPLIT_MAX_BIN_NM`` wide: evaluate
        each multi-bounce path at one of them (by its source ray), weighted 2 (unbiased; half
        the multi-bounce optics, error bars the same to 1e-4 at 1-nm bins).
    paths : {"all", "air", "substrate"}
        Which detected light is measured: all of it (default), only the paths that stayed in
        the exterior medium, or only those that went through the substrate (a refraction on
        the way). The two parts of one run's rays add up to ``"all"``; the power ledger is the
        whole trace's. ``method="hybrid"`` BRDFs measure ``"substrate"`` beside the closed form.
    entry_density : array (G1, G2) or None
        With ``illumination="cell"``: draw the rays' entry points from this density over the
        cell's primitive parallelogram (G1 x G2 equal cells in its lattice coordinates, values
        >= 0, positive somewhere; normalized here), each ray weighted by the uniform density
        over it: the same expectation, less noise where the density follows what is measured
        (importance sampling; a cell of density 0 is never measured: give every cell some).
    """

    def __init__(self, sample: ForwardSample, source: Source, detector: Detector, *,
                 polarization: str = "stokes", transmission: bool | None = None, max_bounces: int = 16,
                 collapse: float = 1e-6, wavelengths_per_bin: int | None = None, cos_samples: int = 2048,
                 illumination: str = "source", max_events: int = 4096, table_bound: float = TABLE_TOLERANCE,
                 chunk_rays: int = CHUNK_RAYS, directions=None, flat_control: bool = True, flat_thinning: int = 16,
                 stratify: bool = True, split_nodes: bool = True, paths: str = "all", entry_density=None,
                 progress: bool = False):
        import mitsuba as mi
        o = check_engine_options(dict(
            polarization=polarization, transmission=transmission, max_bounces=max_bounces, collapse=collapse,
            wavelengths_per_bin=wavelengths_per_bin, cos_samples=cos_samples, illumination=illumination,
            max_events=max_events, table_bound=table_bound, chunk_rays=chunk_rays, flat_control=flat_control,
            flat_thinning=flat_thinning, stratify=stratify, split_nodes=split_nodes, paths=paths,
            entry_density=entry_density, progress=progress))
        self.polarization, self.illumination, self.paths = o["polarization"], o["illumination"], o["paths"]
        self.entry_density = o["entry_density"]
        if self.entry_density is not None and illumination != "cell":
            raise ValueError("entry_density needs illumination='cell' (entry points over one cell of the lattice)")
        if illumination == "cell" and sample.cell is None:
            raise ValueError("illumination='cell' needs a periodic sample (ForwardSample.cell)")
        self.max_bounces, self.collapse = o["max_bounces"], o["collapse"]
        self.per_bin = (nodes_per_bin(detector.bins, sample.stacks) if wavelengths_per_bin is None
                        else o["wavelengths_per_bin"])
        self.max_events, self.chunk_rays, self.table_bound = o["max_events"], o["chunk_rays"], o["table_bound"]
        transmission, flat_control, stratify = o["transmission"], o["flat_control"], o["stratify"]
        split_nodes, progress, flat_thinning = o["split_nodes"], o["progress"], o["flat_thinning"]
        self.mi = mi
        self.sample, self.source, self.detector = sample, source, detector
        if illumination == "source":
            source.check_above(sample.z_top_um)
        check_polarization("forward", source, detector, o["polarization"])
        self.transmission = substrate_light_followed(sample.stacks, detector.bins, transmission, sample.is_flat,
                                                     sample.substrate_path_um)
        if len(sample.stacks) not in (1, len(sample.scene.shapes())):
            raise ValueError(f"{len(sample.stacks)} stacks for {len(sample.scene.shapes())} shapes: give one, "
                             f"or one per shape")
        self.nodes, self.node_weights = gauss_legendre_nodes(detector.bins, self.per_bin)
        self.sides = 2 if self.transmission else 1
        t0 = time.perf_counter()
        self._build_table(int(cos_samples), progress)
        self.setup_s = time.perf_counter() - t0
        if self.transmission and not all(s.incident.is_constant() for s in sample.stacks):
            raise ValueError("transmission=True needs a non-dispersive exterior medium (one refraction direction "
                             "per path); a dispersive one: transmission=False")
        # refraction indices, for the transmitted successors only (dispersive media need none)
        eta = [(s.incident.n, s.substrate.n) for s in sample.stacks] if self.transmission else None
        #: the detector protocol the tracer tests escaping rays with (aperture or direction bins)
        self.directions = DetectorFrame(mi, detector, source) if directions is None else directions
        whole_number("directions.direction_bins", self.directions.direction_bins, 1)
        self.tracer = TreeTracer(mi, sample, self.directions, self._band_mean, eta,
                                 transmission=self.transmission, max_bounces=self.max_bounces,
                                 collapse=self.collapse, max_events=self.max_events)
        self.tracer.keep_truncated = self.directions.direction_bins > 1     # (:meth:`_check_cut`)
        self.split_nodes = (bool(split_nodes) and self.per_bin == 2
                            and float(np.max(np.diff(detector.bins.edges))) <= SPLIT_MAX_BIN_NM)
        self.optics = PathOptics(mi, self.table, self.exact_tables, self.sides, self.polarization,
                                 detector.analyzer_deg, table_bound=self.table_bound,
                                 node_split=2 if self.split_nodes else 1, max_bounces=self.max_bounces)
        self.flat_control = FlatControl.build(self) if flat_control else None
        if self.flat_control is not None and self.paths == "substrate":
            self.flat_control.v = np.zeros_like(self.flat_control.v)    # the flat part's mirror light is air light
        self.flat_thinning = flat_thinning
        self.stratify = stratify

    # ------------------------------------------------------------------ response table
    def _build_table(self, cos_samples: int, progress: bool) -> None:
        """The response table, its measured errors and band means: from the process's cache
        when an engine with the same stacks, sides, wavelength nodes and bound built it (an
        incidence sweep, a notebook's angles), else built (:meth:`_new_table`)."""
        key = self._table_key(cos_samples)
        cached = _TABLE_CACHE.get(key) if key is not None else None
        if cached is None:
            self._new_table(cos_samples, progress)
            cached = (self.table, self.table_errors, frozenset(self.exact_tables), self.table_error, self.band)
            if key is not None:
                _TABLE_CACHE[key] = cached
                while len(_TABLE_CACHE) > TABLE_CACHE_SIZE:
                    _TABLE_CACHE.popitem(last=False)
        else:
            _TABLE_CACHE.move_to_end(key)
        self.table, self.table_errors, exact, self.table_error, self.band = cached
        self.exact_tables = set(exact)

    def _table_key(self, cos_samples: int):
        """What the response table depends on, or None where a stack has no JSON form."""
        try:
            stacks = tuple(st.to_json(indent=None) for st in self.sample.stacks)
        except (NotImplementedError, TypeError, ValueError):
            return None
        return stacks, self.sides, self.nodes.tobytes(), int(cos_samples), float(self.table_bound)

    def _new_table(self, cos_samples: int, progress: bool) -> None:
        """The polarized response at the wavelength nodes, per (stack, side), held to the bound:
        built as fine as the pilot estimate asks where memory and time allow, the exact recursion
        for tables that could not, or that still miss it."""
        stacks = [s for st in self.sample.stacks for s in ((st, st.reversed()) if self.sides == 2 else (st,))]
        n_layers = max(len(s.layers) for s in stacks)
        points = len(stacks) * len(self.nodes) * cos_samples
        need = points * 8 * 8 * 2
        have = resources.physical_memory_bytes()
        if need > have / 4:
            raise ValueError(self._table_too_large(len(stacks), cos_samples, need, have))
        if progress and points * max(n_layers, 1) > 2e8:
            print(f"forward: building the response table ({len(stacks)} stacks x {len(self.nodes)} nodes x "
                  f"{cos_samples} cos x {n_layers} layers)...", file=sys.stderr, flush=True)
        cos_samples, skip = self._plan_table(stacks, cos_samples)
        # tables of shallow stacks are filled by the Dr.Jit kernel (~10x the NumPy recursion)
        table = ResponseTable(stacks, cos_samples=cos_samples, mode="polarized", wavelength_nodes_nm=self.nodes,
                              skip=set(range(len(stacks))))
        for t, st in enumerate(stacks):
            if t not in skip:
                values = fast_exact_channels(st, self.nodes[:, None], table.cos_theta[None, :])
                table.values[t] = values if values is not None else table.exact(t, self.nodes[:, None],
                                                                                 table.cos_theta[None, :])
        table.skipped = frozenset(skip)
        errors = table.max_errors()
        self.table, self.table_errors = table, errors
        self.exact_tables = {t for t, e in enumerate(errors) if e > self.table_bound}
        #: the worst interpolation error among the tables actually used (exact ones: 0)
        self.table_error = max([e for t, e in enumerate(errors) if t not in self.exact_tables], default=0.0)
        # band means over all nodes, for the tree's intensities (collapse and power bookkeeping);
        # for stacks without a table, over at most 64 nodes of the exact recursion
        self.band = table.weighted(np.full((1, len(self.nodes)), 1.0 / len(self.nodes)))
        sub = self.nodes[np.unique(np.linspace(0, len(self.nodes) - 1, 16).astype(int))]
        coarse = np.linspace(0.0, 1.0, 256)
        for t in table.skipped:
            mean = table.exact(t, sub[:, None], coarse[None, :]).mean(axis=0)          # (256, 8)
            self.band.values[t, 0] = np.stack([np.interp(table.cos_theta, coarse, mean[:, c])
                                               for c in range(mean.shape[1])], axis=-1)

    def _table_too_large(self, n_stacks: int, cos_samples: int, need: float, have: float) -> str:
        """The refusal of a response table over a quarter of the memory, naming the detector's
        bin width the user chose (``bin_width_nm``: the CLI shows its ``--bin-nm``)."""
        widths = self.detector.bins.widths_nm
        lo, hi = float(np.min(widths)), float(np.max(widths))
        width = f"bin_width_nm {lo:g}" if math.isclose(lo, hi, rel_tol=1e-9) else f"bins {lo:g}-{hi:g} nm wide"
        return (f"the response table needs {need / 2 ** 30:.1f} GiB, more than a quarter of this machine's "
                f"{have / 2 ** 30:.1f} GiB: {width} gives {len(widths)} bins x {self.per_bin} wavelengths_per_bin "
                f"= {len(self.nodes)} wavelength nodes, x {cos_samples} cos_samples, in {n_stacks} (stack, side) "
                f"tables; use wider bins (a larger bin_width_nm), fewer wavelengths_per_bin or fewer cos_samples")

    def _plan_table(self, stacks, cos_samples: int, max_bytes: float = 2 ** 28, max_work: float = 2e8):
        """cos nodes that let every stack meet the bound (pilot estimate, error ~ spacing^2)
        within ``max_bytes`` of table and ``max_work`` layer-evaluations to build it, and the
        stacks no affordable table can serve (left to the exact recursion)."""
        need = {}
        for t, st in enumerate(stacks):
            if _fringes_need(st, self.nodes, self.table_bound) * len(self.nodes) * len(st.layers) > max_work:
                need[t] = 2 ** 62        # the angular fringes alone rule a table out: no pilot
                continue
            err = ResponseTable.pilot_error(st, self.nodes, cos_samples)
            if err <= self.table_bound:
                need[t] = cos_samples
                continue
            # the error's order of convergence from a 4x finer pilot: 2 for smooth channels,
            # ~0.5 across a kink (the critical angle), where no affordable table will do
            finer = ResponseTable.pilot_error(st, self.nodes, 4 * cos_samples)
            order = math.log(max(err, 1e-300) / max(finer, 1e-300)) / math.log(4.0)
            need[t] = (int(1.2 * cos_samples * (err / self.table_bound) ** (1.0 / order))
                       if order > 1.5 else 2 ** 62)
        bytes_per_cos = len(stacks) * len(self.nodes) * 8 * 4
        skip = {t for t, n in need.items() if n * bytes_per_cos > max_bytes
                or n * len(self.nodes) * max(1, len(stacks[t].layers)) > max_work}
        served = [n for t, n in need.items() if t not in skip]
        return max(served, default=cos_samples), skip

    def _band_mean(self, stack_id, back, cos_abs):
        """Band-mean unpolarized (R, T) of hits, looked up in the band-mean table."""
        import drjit as dr
        if self.sides == 2:
            tid = stack_id * 2 + dr.select(back, self.mi.UInt32(1), self.mi.UInt32(0))
        else:
            tid = stack_id
        R_s, R_p, T_s, T_p = self.band.lookup_node_drjit(self.mi.UInt32(0), cos_abs, tid, (0, 1, 4, 5))
        R, T = 0.5 * (R_s + R_p), 0.5 * (T_s + T_p)
        if self.sides == 1:  # nothing gets inside without a transmitted lobe: a back hit absorbs
            R, T = dr.select(back, 0.0, R), dr.select(back, 0.0, T)
        return R, T

    # ------------------------------------------------------------------ public
    def run(self, rays: int = 2 ** 20, batches: int = 8, seed: int = 0, progress: bool = False,
            on_batch=None) -> MeasuredSpectrum:
        """Measure with ``rays`` rays in ``batches`` independent batches (standard error from
        their spread). ``on_batch(i, partial_spectrum)`` is called after each batch; a
        ``KeyboardInterrupt`` returns the batches finished so far, marked ``partial``."""
        if self.directions.direction_bins != 1:
            raise ValueError(f"run() measures one detector; this engine has {self.directions.direction_bins} "
                             f"direction bins: use run_binned()")
        t0 = time.perf_counter()

        def report(b, results, per_batch, ledger):
            on_batch(b, self._assemble([r[:, 0] for r in results], per_batch, t0, ledger, seed, partial=True))

        run = self.run_binned(rays, batches, seed, progress, report if on_batch is not None else None)
        detected = int(np.asarray(run.paths).sum())
        if detected < MIN_DETECTED_PATHS:
            warnings.warn(f"forward engine: the detector saw {detected} paths of {run.rays} source rays: the error "
                          f"bars of so few are unreliable (0 +- 0 where none came); use more rays",
                          AccuracyWarning, stacklevel=2)
        return self._assemble([r[:, 0] for r in run.totals], run.rays // len(run.totals), t0, run.ledger, seed,
                              run.partial)

    def run_binned(self, rays: int = 2 ** 20, batches: int = 8, seed: int = 0, progress: bool = False,
                   on_batch=None, error_floor: float = 0.0, albedo_floor=None) -> "BinnedRun":
        """Trace ``rays`` rays in ``batches`` independent batches and keep the detected
        intensity per batch, component and direction bin (see :class:`BinnedRun`): the raw
        material of :meth:`run` (one bin) and of a goniometer (many). The power balance is
        checked. ``on_batch(i, results, per_batch, ledger)`` is called after each batch.
        ``error_floor``: a bin's error bar (power per source ray) the result will carry at
        least, where this run is one part of it (a hybrid BRDF's closed form has its own):
        truncations are reported above 3 x the larger of it and this run's standard errors;
        ``albedo_floor`` (per wavelength bin) likewise the escaping power's error bar of the
        whole result where this run is a part (the goniometer's check of the rays cut at
        max_bounces, :meth:`_check_cut`)."""
        batches = whole_number("batches", batches, 1)
        rays = ray_count("rays", rays, batches, batches=batches)
        seed = whole_number("seed", seed, 0)
        progress = boolean("progress", progress)
        per_batch = rays // batches
        t0 = time.perf_counter()
        import drjit as dr
        dr.eval()          # the caller's pending work must not merge into (and re-key) the engine's kernels
        results, paths, weights, cut, ledger, partial = [], [], [], [], PowerLedger(), False
        bar = _progress_bar(progress, per_batch * batches)
        n_dir, n_bins = self.directions.direction_bins, len(self.detector.bins)
        try:
            for group in self._batch_groups(batches, per_batch):
                outs, (counts, sums, cuts), led = self._batches(per_batch, [seed * 1000003 + b + 1 for b in group],
                                                                bar)
                ledger.add(led)
                for b, totals, count, w, c in zip(group, outs, counts, sums, cuts):
                    paths.append(count)
                    weights.append(w)
                    cut.append((c / per_batch * self.node_weights).reshape(n_bins, self.per_bin).sum(axis=1))
                    results.append((totals / per_batch * self.node_weights).reshape(
                        4, n_dir, n_bins, self.per_bin).sum(axis=3))
                    if on_batch is not None:
                        on_batch(b, results, per_batch, ledger)
        except KeyboardInterrupt:
            partial = True
            if not results:
                raise
        finally:
            if bar is not None:
                bar.close()
        n_rays = len(results) * per_batch
        truncated = np.array(cut[:len(results)])
        self._check_power(ledger, n_rays, np.maximum(merge_batches(np.array(results)[:, 0])[1], error_floor))
        if n_dir > 1 and truncated.size:
            self._check_cut(truncated, np.array(results)[:, 0].sum(axis=1), albedo_floor)
        return BinnedRun(np.array(results), ledger, n_rays, partial,
                         self._meta(len(results), n_rays, seed, t0, ledger, partial),
                         paths=np.array(paths[:len(results)]), path_weights=np.array(weights[:len(results)]),
                         truncated=truncated)

    def _batch_groups(self, batches: int, per_batch: int, max_bins: int = 64) -> list:
        """Batches traced together: as many as fit in one chunk (a wavefront's ~40 events of
        kernel launches are then paid once for all of them; each batch's sums stay its own,
        its index riding along as one more bin) while the bins stay few (``max_bins``)."""
        strata = 1 if self.flat_control is None else 2
        together = min(self.chunk_rays // max(per_batch, 1), max_bins // (self.directions.direction_bins * strata))
        together = max(1, together)
        return [list(range(i, min(batches, i + together))) for i in range(0, batches, together)]

    def _chunks(self, n: int, groups: int) -> list:
        """Chunks of (batch in the group, rays): one batch over several chunks, or several
        batches in one."""
        if groups == 1:
            return [[(0, min(self.chunk_rays, n - start))] for start in range(0, n, self.chunk_rays)]
        return [[(g, n) for g in range(groups)]]

    def _batches(self, n: int, seeds: list, bar):
        """Batches of ``n`` rays (one per seed): per batch the per-node totals (4, direction
        bins, n_nodes), per batch the detected paths per direction bin and the sums of their
        weights and squared weights (2, direction bins), and their power ledger, traced in
        bounded chunks."""
        samplers = [SourceSampler(self.source, self.sample, self.illumination, s, stratify=self.stratify,
                                  entry=self.entry_density) for s in seeds]
        n_dir, fc, G = self.directions.direction_bins, self.flat_control, len(seeds)
        S = 1 if fc is None else 2     # per stratum (0: dips, 1: flat part) where the flat part is exact
        totals = np.zeros((G, 4, n_dir, S, len(self.nodes)))
        power = np.zeros((G, 2))
        paths = np.zeros((G, n_dir), dtype=np.int64)
        path_w = np.zeros((G, 2, n_dir))
        cut = np.zeros((G, len(self.nodes)))
        offsets = [int(np.random.default_rng(s).integers(self.flat_thinning)) for s in seeds]
        ledger = PowerLedger()
        for chunk in self._chunks(n, G):
            parts, labels = [], []
            for g, count in chunk:
                rays = samplers[g].next(count)
                label = np.zeros(len(rays), dtype=np.uint32)
                if fc is not None:
                    rays, offsets[g] = fc.thin(rays, self.flat_thinning, offsets[g])
                    flat = fc.flat(rays)
                    w = np.ones(len(rays)) if rays.weight is None else rays.weight
                    power[g] += (np.sum(w[~flat]), np.sum(w[flat]))
                    label = flat.astype(np.uint32)
                parts.append(rays)
                labels.append(label + np.uint32(S * len(labels)))
            tree = only_paths(self.mi, self.tracer.trace(SourceRays.concat(parts)), self.paths, self.max_bounces + 1)
            L = len(parts)
            if L * S > 1 and len(tree.leaves):      # stratum and batch ride along as more bin indices
                import drjit as dr
                U = self.mi.UInt32
                tree.leaves.bin = tree.leaves.bin * (L * S) + dr.gather(U, U(np.concatenate(labels)), tree.leaves.root)
            part = self.optics.binned_spectra(tree, n_dir * L * S).reshape(4, n_dir, L, S, len(self.nodes))
            seen, w_sums = self._paths_per_bin(tree, n_dir, L, S)
            cut_part = self._truncated_spectra(tree, np.concatenate(labels), L, S)
            for i, (g, count) in enumerate(chunk):
                totals[g] += part[:, :, i]
                paths[g] += seen[:, i]
                path_w[g] += w_sums[:, :, i]
                cut[g] += cut_part[i]
                if bar is not None:
                    bar.update(count)
            ledger.add(tree.ledger)
        if fc is None:
            return [t[:, :, 0] for t in totals], (paths, path_w, cut), ledger
        return [n * fc.combine(t, p, n) for t, p in zip(totals, power)], (paths, path_w, cut), ledger

    def _truncated_spectra(self, tree, labels, L: int, S: int) -> np.ndarray:
        """(L, nodes): the power per node of a chunk's rays cut at ``max_bounces``, per batch of
        the chunk (the optics phase on the cut rays as leaves; ``labels`` each source ray's
        batch * S + stratum)."""
        import dataclasses

        import drjit as dr
        cut = tree.truncated
        if cut is None or not len(cut):
            return np.zeros((L, len(self.nodes)))
        U = self.mi.UInt32
        cut.bin = dr.gather(U, U(np.asarray(labels, dtype=np.uint32)), cut.root)
        part = self.optics.binned_spectra(dataclasses.replace(tree, leaves=cut), L * S)[0]
        return part.reshape(L, S, len(self.nodes)).sum(axis=1)

    @staticmethod
    def _paths_per_bin(tree, n_dir: int, L: int, S: int) -> tuple:
        """A chunk's detected paths per (direction bin, batch of the chunk), (n_dir, L), and the
        sums of their source rays' weights and squared weights, (2, n_dir, L); the leaves' bins
        carry the batch and stratum (``bin * L * S + batch * S + stratum``)."""
        if not len(tree.leaves):
            return np.zeros((n_dir, L), dtype=np.int64), np.zeros((2, n_dir, L))
        b = np.asarray(tree.leaves.bin, dtype=np.int64)
        size = n_dir * L * S
        count = np.bincount(b, minlength=size)
        if tree.weight is None:
            w_sums = np.stack([count, count]).astype(np.float64)
        else:
            w = np.asarray(tree.weight, dtype=np.float64)[np.asarray(tree.leaves.root, dtype=np.int64)]
            w_sums = np.stack([np.bincount(b, w, minlength=size), np.bincount(b, w * w, minlength=size)])
        return (count.reshape(n_dir, L, S).sum(axis=2),
                w_sums.reshape(2, n_dir, L, S).sum(axis=3))

    def _assemble(self, results, per_batch, t0, ledger: PowerLedger, seed, partial):
        """The :class:`MeasuredSpectrum` of per-batch (4, n_bins) results (power already
        checked by :meth:`run_binned`)."""
        bins = self.detector.bins
        arr = np.array(results)                         # (batches, 4, n_bins)
        values, stderr = merge_batches(arr[:, 0])
        names = ("one_bounce", "two_bounce", "three_plus")
        parts = [merge_batches(arr[:, i + 1]) for i in range(3)]
        n_rays = len(results) * per_batch
        meta = self._meta(len(results), n_rays, seed, t0, ledger, partial)
        flat = self._flat_reference(bins)
        return MeasuredSpectrum(bins.centers_nm, values, stderr, flat, {k: p[0] for k, p in zip(names, parts)},
                                meta, {k: p[1] for k, p in zip(names, parts)})

    def _flat_reference(self, bins):
        """The flat stack's R in this source's polarization (unpolarized, s or p), bin means; None
        where the source is given by two vectors or the detector has an analyzer (a sweep's
        ``flat`` had been the unpolarized R whatever the source: 0.40 against R_s 0.60)."""
        pol = self.source.polarization
        if self.detector.analyzer_deg is not None or not isinstance(pol, str):
            return None
        return bin_mean_reflectance(self.sample.stacks[0], bins, self.source.incidence_deg, self.per_bin, pol)

    def _meta(self, n_batches, n_rays, seed, t0, ledger: PowerLedger, partial) -> dict:
        meta = {"engine": "forward", "rays": n_rays, "batches": n_batches, "seed": seed,
                "polarization": self.polarization, "transmission": self.transmission,
                "incidence_deg": self.source.incidence_deg, "illumination": self.illumination,
                "collapse": self.collapse, "max_bounces": self.max_bounces,
                "sample": self.sample.description, "wall_s": round(time.perf_counter() - t0, 3),
                "setup_s": round(self.setup_s, 3), "table_error": float(f"{self.table_error:.3g}"),
                "exact_tables": len(self.exact_tables), "partial": partial,
                "flat_share": None if self.flat_control is None else self.flat_control.share,
                "split_nodes": self.split_nodes, "paths": self.paths,
                "entry_density": self.entry_density is not None,
                "stratified": self.stratify and SourceSampler(self.source, self.sample, self.illumination, 0,
                                                              stratify=True).strata is not None}
        meta.update({f"n_{k}": v for k, v in ledger.counts.items()})
        meta.update({f"{k}_flux": v / ledger.source_power(n_rays) for k, v in ledger.flux.items()})
        meta["unaccounted_flux"] = ledger.unaccounted(n_rays)
        return meta

    def _check_cut(self, truncated, escaping, albedo_floor=None) -> None:
        """A goniometer (every escaping ray detected): warn where the rays cut at max_bounces
        carried more power at a wavelength bin than the error bar of the escaping power there
        (``truncated``, ``escaping``: per batch and bin, per source ray). The ledger's band
        means hide it where a high-reflectance band meets many bounces (a tester's mirror of
        R > 0.99998 at normal incidence: 1.3e-4 booked, 2e-3 cut at 470 nm, the albedo 4-12
        errors low). An aperture's check stays the ledger's: most cut light, bouncing at
        grazing angles, never reaches it (the paper's setup: 1.4e-4 cut at the peak, the
        spectrum 1.5e-8 from max_bounces=32's)."""
        cut = truncated.mean(axis=0)
        bar = np.maximum(3 * merge_batches(escaping)[1], 1e-6)
        if albedo_floor is not None:
            bar = np.maximum(bar, 3 * np.asarray(albedo_floor, dtype=np.float64))
        worst = int(np.argmax(cut - bar))
        if cut[worst] > bar[worst]:
            centre = float(self.detector.bins.centers_nm[worst])
            warnings.warn(f"forward engine: the rays cut at max_bounces={self.max_bounces} carried {cut[worst]:.2g} of "
                          f"the power at {centre:g} nm, more than 3 error bars of the escaping power there "
                          f"({bar[worst]:.2g}): raise max_bounces", AccuracyWarning, stacklevel=3)

    def _check_power(self, ledger: PowerLedger, n_rays: int, stderr) -> None:
        """Refuse a run whose power does not balance; warn when the truncations (collapse,
        max_bounces, max_events) or a beam larger than a finite sample exceed the error bars."""
        unaccounted = ledger.unaccounted(n_rays)
        if not abs(unaccounted) <= BALANCE_TOLERANCE:
            raise RuntimeError(f"forward engine: {unaccounted:.3g} of the source power is unaccounted for "
                               f"(detected + losses != 1): a bug; please report it with the settings")
        flux = {k: ledger.flux[k] / ledger.source_power(n_rays) for k in LOSSES}
        known = np.asarray(stderr, dtype=np.float64)
        known = known[np.isfinite(known)]            # (one batch: no error bars, NaN; then the floor)
        noise = max(3 * float(known.max()) if known.size else 0.0, 1e-6)
        if flux["missed_sample"] > 1e-3:
            warnings.warn(f"forward engine: {flux['missed_sample']:.1%} of the beam missed the sample (the beam's "
                          f"footprint is larger than the finite sample): use a periodic sample or a larger patch",
                          AccuracyWarning, stacklevel=3)
        specular = self.detector.polar_deg is None and self.detector.azimuth_deg is None
        if self.sample.is_flat and specular and flux["missed_detector"] > noise:
            warnings.warn(f"forward engine: {flux['missed_detector']:.2g} of the power, reflected by the flat sample, "
                          f"missed the specular detector (more than the error bars, {noise:.2g}): the reflected "
                          f"beam is wider than the detector (aperture_um {self.detector.aperture_um:g}); widen it",
                          AccuracyWarning, stacklevel=3)
        # truncated light would have reached the detector as often as escaping light does
        escaping = ledger.flux["detected"] + ledger.flux["missed_detector"]
        p_det = ledger.flux["detected"] / escaping if escaping > 0 else 1.0
        truncated = {k: flux[k] for k in ("collapsed", "too_many_bounces", "unfinished") if flux[k] * p_det > noise}
        if truncated:
            what = ", ".join(f"{k} {v:.2g}" for k, v in truncated.items())
            warnings.warn(f"forward engine: truncation dropped more power than the error bars ({noise:.2g}): "
                          f"{what}; lower collapse, raise max_bounces or max_events", AccuracyWarning, stacklevel=3)


#: the most power the light refracted into an absorbing substrate may keep over the shortest
#: path on which it could come back out (the dips' gap) for the engines to book it as lost
ABSORBED_KEPT = 1e-4


def substrate_kind(material, bins, path_um: float | None = None) -> str:
    """What a substrate does with the light refracted into it over ``bins`` (SpectralBins):
    ``"absorbing"`` (k > 0 across the bins, keeping at most ABSORBED_KEPT of the power over
    ``path_um``, the shortest path on which it could return; None: not checked): lost there;
    ``"weak"`` (k > 0 somewhere, but k = 0 at some wavelength or more power kept over
    ``path_um``: neither lost nor followed; a tester's k = 1e-9, an absorption length of 40 m,
    had dropped all the light returning from the substrate); ``"dispersive"`` (lossless, its
    index varying: the engine follows one refraction direction per path, so not this) or
    ``"lossless"`` (a constant real index: followed)."""
    wl = np.asarray(bins.centers_nm, dtype=np.float64)          # (the edges may lie past its range)
    k = np.imag(material.nk(wl))
    if np.any(k > 0):
        return "weak" if np.any(k <= 0) or np.max(kept_power(material, wl, path_um)) > ABSORBED_KEPT else "absorbing"
    return "lossless" if material.is_constant() else "dispersive"


def kept_power(material, wavelength_nm, path_um: float | None) -> np.ndarray:
    """exp(-4 pi k L / lambda): the power a ray keeps over ``path_um`` in ``material`` (zeros
    where ``path_um`` is None: not checked)."""
    wl = np.asarray(wavelength_nm, dtype=np.float64)
    if path_um is None:
        return np.zeros_like(wl)
    return np.exp(-4.0 * np.pi * np.imag(material.nk(wl)) * float(path_um) * 1e3 / wl)


def _refuse_weak(material, bins, path_um) -> None:
    """The one-line refusal of a "weak" substrate (:func:`substrate_kind`)."""
    wl = np.asarray(bins.centers_nm, dtype=np.float64)          # (the edges may lie past its range)
    k = np.imag(material.nk(wl))
    if np.any(k <= 0):
        why = f"it absorbs at some wavelengths and not at others (k = 0 at {wl[np.argmax(k <= 0)]:g} nm)"
    else:
        kept = kept_power(material, wl, path_um)
        why = (f"it absorbs too weakly for that light to count as lost: over the {path_um:.3g} um between the dips "
               f"it keeps {kept.max():.2g} of its power at {wl[np.argmax(kept)]:g} nm")
    raise ValueError(f"the substrate {material.name}: {why}; the engines follow the light refracted into a "
                     f"substrate only where it is lossless (k = 0 everywhere) and book it as lost where it absorbs "
                     f"(keeping < {ABSORBED_KEPT:g}): give it k = 0 or a stronger absorption, or pass "
                     f"transmission=False to leave that light out")


def substrate_light_followed(stacks, bins, transmission: bool | None, flat: bool,
                             path_um: float | None = None) -> bool:
    """Whether the light refracted into the stacks' substrates is followed (the engine's
    transmitted successors), or refuse what would be silently wrong (one owner, for the
    forward engine and the closed form). ``transmission`` None (the default): followed into a
    lossless substrate of constant index. Refracted into an absorbing one, it is lost there.
    A lossless but dispersive substrate (a glass, Leertouwer's chitin) sends it back out of a
    non-flat sample, yet the engine follows one refraction direction per path, so it is
    refused unless ``transmission=False`` says to leave that light out (booked as lost);
    ``transmission=True`` needs a lossless constant-index substrate. A "weak" absorber (see
    :func:`substrate_kind`; ``path_um`` the shortest path on which light could come back out)
    is refused on a non-flat sample unless that light is left out."""
    nodes = np.asarray(bins.centers_nm, dtype=np.float64)        # (bins: SpectralBins)
    kinds = [(s.substrate, substrate_kind(s.substrate, bins, path_um)) for s in stacks]
    absorbing = [m for m, kind in kinds if kind in ("absorbing", "weak")]
    dispersive = [m for m, kind in kinds if kind == "dispersive"]
    if transmission is not None and not transmission:
        return False
    weak = [m for m, kind in kinds if kind == "weak"]
    if weak and not flat:
        _refuse_weak(weak[0], bins, path_um)
    if absorbing:
        if transmission:
            raise ValueError(f"transmission=True needs a non-absorbing substrate, {absorbing[0].name} absorbs "
                             f"(light refracted into an absorber is lost there)")
        return False
    if dispersive:
        m = dispersive[0]
        mid = float(np.median(nodes))
        if transmission:
            raise ValueError(f"transmission=True needs a substrate of constant index (one refraction direction per "
                             f"path), {m.name} is dispersive: give it a constant index (at {mid:g} nm it is "
                             f"{np.real(m.nk(mid)):.4f}) or pass transmission=False")
        if not flat:
            raise ValueError(f"the substrate {m.name} is lossless but dispersive: the light refracted into it comes "
                             f"back out of the dips, but the engine follows one refraction direction per path (a "
                             f"constant-index substrate); give it a constant index (at {mid:g} nm it is "
                             f"{np.real(m.nk(mid)):.4f}) to follow that light, or pass transmission=False to leave "
                             f"it out")
        return False
    return True


def _fringes_need(stack, nodes_nm, bound: float) -> float:
    """cos nodes a linear table needs across the stack's angular interference fringes: about
    2 sum(n d) / lambda fringes over cos in [0, 1], each sampled finely enough that a unit
    sinusoid interpolates within ``bound`` (spacing <= period sqrt(8 bound) / pi)."""
    optical_nm = sum(float(np.real(l.material.nk(np.asarray(nodes_nm)).max())) * l.thickness_nm
                     for l in stack.layers)
    fringes = 2.0 * optical_nm / float(np.min(nodes_nm))
    return fringes * math.pi / math.sqrt(8.0 * bound)


def _progress_bar(enabled: bool, total: int):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc="forward", unit="ray", unit_scale=True, file=sys.stderr)


def forward_spectrum(sample: ForwardSample, source: Source, detector: Detector, rays: int = 2 ** 20,
                     batches: int = 8, seed: int = 0, **options) -> MeasuredSpectrum:
    """One-call forward measurement (see :class:`ForwardEngine` for ``options``)."""
    return ForwardEngine(sample, source, detector, **options).run(rays, batches, seed)

