"""The reciprocal engine: the spectrometer measured through Mitsuba's own integrators.

A delta BSDF never connects to a collimated emitter in Mitsuba's ``path`` / ``ptracer``, so the
measurement is run backwards (reciprocity): a ``distant`` sensor whose rays travel along the
source's beam and are sampled over the source's cross-section, and an ``area`` emitter of
uniform spectral radiance 1 with the detector's shape and size, where the detector is. The
distant sensor's radiance is then the fraction of the source's power that reaches the detector
(the reflection factor). A ``specfilm`` of box bands integrates each detector bin.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from typing import Mapping

import numpy as np

from ..spectral import MEASURE_RANGE_NM
from ..validate import MAX_SEED, finite_number
from ..variants import check_spectral_variant, check_spp
from .setup import Detector, SpectralBins, Source, check_polarization
from .spectrum import MeasuredSpectrum, merge_batches

__all__ = ["reciprocal_spectrum", "flat_spectrum", "reciprocal_scene"]

UNIFORM_ONE = {"type": "uniform", "value": 1.0}


def reciprocal_scene(mi, sample: Mapping, source: Source, detector: Detector, max_depth: int = 16,
                     sampler: str = "ldsampler") -> dict:
    """The Mitsuba scene dict of the reciprocal measurement of ``sample`` (shape dicts/objects)."""
    if source.focus_um is not None:
        raise ValueError("the reciprocal engine models collimated sources only (a distant sensor); "
                         "use the forward engine for a focused source")
    from ..scenes import polygon_mesh
    target = polygon_mesh(mi, source.outline_um(), name="source_target")
    u, v, w = detector.frame(source)
    corners_uv = _detector_corners_uv(detector)
    corners = detector.center_um(source) + corners_uv[:, :1] * u + corners_uv[:, 1:] * v
    # a null BSDF: the sensor's rays pass through it where the beam crosses the detector
    # (beam_crosses_detector); one-sided, it emits nothing to them from behind
    emitter = polygon_mesh(mi, corners, name="detector", emitter={"type": "area", "radiance": UNIFORM_ONE},
                           bsdf={"type": "null"})
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth), "rr_depth": 1000},
        "sensor": {"type": "distant", "direction": source.beam_direction.tolist(), "target": target,
                   "film": detector.bins.specfilm(),
                   "sampler": {"type": sampler, "sample_count": 4}},
        "detector": emitter,
    }
    for key, shape in sample.items():
        if key in scene:
            raise ValueError(f"sample shape key {key!r} clashes with the scene's own keys")
        scene[key] = shape
    return scene


def _detector_corners_uv(detector: Detector) -> np.ndarray:
    """(N, 2) corners of the detector's outline in its frame's (u, v) [um]: the forward engine's
    hexagon (corners at 0, 60, ... deg from u; a disk: 64), wound so that the polygon's normal
    points back at the sample (-w)."""
    n = 6 if detector.shape == "hexagon" else 64
    phi = 2 * np.pi * np.arange(n) / n
    return detector.radius_um * np.stack([np.cos(phi), -np.sin(phi)], axis=1)


def check_beam_on_sample(source: Source, box_um, through_depth: bool = False, fix: str = "a larger sample") -> None:
    """Refuse a beam that lights more than the sample, whose (x, y) extent is the box
    ``box_um`` ((x, y, z) min, max): the sensor's rays past its edge are lost, not refused (the
    paper's hexagon lights 200 / cos(theta) um on either side: at 75 deg a 7 x 7 patch read
    0.24 +- 0.01 for the forward engine's 0.30, at 89 deg the flat 10-mm square 0.56 for 0.92).
    The footprint is checked on the box's top plane, and with ``through_depth`` (a dimpled
    patch, whose dips the light reaches below its top) on its bottom plane too; ``fix`` says
    what makes a sample larger."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in box_um)
    source.check_above(float(hi[2]))
    if beam_fits(source, box_um, through_depth=through_depth):
        return
    lit = _lit_um(source, box_um, through_depth)
    raise ValueError(f"engine='reciprocal': at incidence_deg={source.incidence_deg:g} the beam lights x "
                     f"{lit[:, 0].min():.4g}..{lit[:, 0].max():.4g}, y {lit[:, 1].min():.4g}..{lit[:, 1].max():.4g} "
                     f"um, beyond the sample's x {lo[0]:.4g}..{hi[0]:.4g}, y {lo[1]:.4g}..{hi[1]:.4g} um: the light "
                     f"past its edge would be lost; use {fix}, engine='forward' or a smaller incidence")


def beam_fits(source: Source, box_um, margin_um: float = 0.0, through_depth: bool = False) -> bool:
    """Whether the beam's footprint lies inside the (x, y) box of ``box_um`` with ``margin_um``
    to spare (on its top plane; with ``through_depth`` on its bottom plane too)."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in box_um)
    lit = _lit_um(source, box_um, through_depth)
    return bool(np.all(lit - margin_um >= lo[:2]) and np.all(lit + margin_um <= hi[:2]))


def square_for_beam(source: Source, half_side_um: float) -> float:
    """Half-side [um] of a flat square sample centred on the origin, at least ``half_side_um``,
    that holds the beam's footprint (about its target, wherever that is) with 10 % to spare."""
    return max(float(half_side_um), 1.1 * float(np.max(np.abs(source.footprint_um(source.target_um[2])))))


def _lit_um(source: Source, box_um, through_depth: bool) -> np.ndarray:
    """Footprint corners (N, 2) on the box's top plane (and bottom plane)."""
    (_, _, z_lo), (_, _, z_hi) = box_um
    planes = (z_hi, z_lo) if through_depth else (z_hi,)
    return np.vstack([source.footprint_um(float(z)) for z in planes])


def _sample_bounds(scene) -> np.ndarray:
    """((x, y, z) min, max) [um] of the scene's shapes but the detector."""
    boxes = [s.bbox() for s in scene.shapes() if s.id() != "detector"]
    if not boxes:
        raise ValueError("the reciprocal engine's sample has no shape: give it one (a rectangle, a mesh)")
    lo = np.min([[b.min.x, b.min.y, b.min.z] for b in boxes], axis=0)
    hi = np.max([[b.max.x, b.max.y, b.max.z] for b in boxes], axis=0)
    return np.array([lo, hi], dtype=np.float64)


def beam_crosses_detector(source: Source, detector: Detector, components: bool = True) -> bool:
    """Whether the source's beam passes through the detector on its way to the sample (the
    source's direction within the detector's angular extent: below ~7 deg incidence with the
    paper's 5-cm detector at 10 cm). The forward engine's detector occludes nothing; the
    reciprocal scene's is a null-BSDF emitter that the sensor's rays then cross, one more path
    vertex for Mitsuba's max_depth (it had blocked them: R = 0 +- 0 below 7 deg). A beam that
    the detector's rim cuts counts as crossing (some of its paths may then take one bounce
    more than asked), and is refused for the depth ``components``: its rays differ in their
    vertex counts, so depth-limited passes would not split them by reflections."""
    d = np.asarray(source.beam_direction, dtype=np.float64)
    u, v, w = detector.frame(source)
    c = detector.center_um(source)
    corners = _detector_corners_uv(detector)                  # (the scene's polygon)
    edges = np.roll(corners, -1, axis=0) - corners
    along = float(np.dot(d, w))
    inside = []
    for p in np.vstack([source.outline_um(), source.center_um]):
        t_plane = np.dot(c - p, w) / along if abs(along) > 1e-12 else np.inf
        t_sample = (float(source.target_um[2]) - p[2]) / d[2]
        if not np.isfinite(t_plane) or t_plane >= t_sample:
            inside.append(False)
            continue
        q = p + t_plane * d - c
        q2 = np.array([np.dot(q, u), np.dot(q, v)])
        cross = edges[:, 0] * (q2[1] - corners[:, 1]) - edges[:, 1] * (q2[0] - corners[:, 0])
        inside.append(bool(np.all(cross <= 0) or np.all(cross >= 0)))
    if any(inside) and not all(inside) and components:
        raise ValueError(f"engine='reciprocal': at incidence_deg={source.incidence_deg:g} the detector's rim cuts the "
                         f"source's beam (the beam reaches the sample through the detector's plane, partly inside "
                         f"it), so its paths cannot be split by reflections: use components=False, "
                         f"engine='forward', or another incidence")
    return any(inside)


def batch_seed(seed: int, batch: int) -> int:
    """Mitsuba's render seed of batch ``batch`` of a run seeded ``seed`` (0 <= seed <= MAX_SEED):
    within 32 bits, and distinct for distinct seeds at the same batch (1000003 is odd, so
    invertible modulo 2^32)."""
    return (int(seed) * 1000003 + int(batch) * 7919) % 2 ** 32


def reciprocal_spectrum(sample: Mapping, source: Source, detector: Detector, *, spp: int = 2 ** 16,
                        batches: int = 8, variant: str | None = None, seed: int = 0,
                        max_depth: int = 16, sampler: str = "independent",
                        components: bool = False, flat=None) -> MeasuredSpectrum:
    """Measure ``sample`` with Mitsuba's path tracer in reciprocal form.

    ``batches`` renders with different seeds give the standard error. The default
    ``independent`` sampler keeps the BSDF's lobe choice uncorrelated with the wavelength
    sample (``ldsampler`` correlates those dimensions and biased the transmitted lobe by 15 %
    in a test here); without a transmitted lobe ``ldsampler`` is safe and much quieter (its 2D
    dimensions, from which the ``multilayer`` table's stochastic interpolation draws, are not
    tied to the wavelength sample: tests/test_spectrometer.py compares it with the bilinear
    table).
    ``components`` adds the split into paths with one, two and three or more reflections, each
    with its standard error (``component_stderr``): see :func:`_depth_components`. ``flat`` (a
    Stack) adds its R at the source's incidence, averaged over each bin. ``variant`` defaults to
    the one that models polarization as every measurement does (Stokes vectors:
    :func:`~calidea_mi.variants.spectral_variant`; it was the s/p average's, 17 % low on a dip's
    blue sideband at 45 deg). The caller's Mitsuba variant is active again on return
    (:func:`calidea_mi.variants.use_variant`).
    """
    from ..validate import MAX_SPP, boolean, whole_number
    from ..variants import spectral_variant, use_variant
    variant = spectral_variant() if variant is None else variant
    check_spectral_variant(variant)
    seed = whole_number("seed", seed, 0, MAX_SEED)
    components = boolean("components", components)
    batches, spp = whole_number("batches", batches, 1), whole_number("spp", spp, 1, MAX_SPP)
    check_spp(variant, spp)
    t0 = time.perf_counter()
    bins = detector.bins
    source.check_above(source.target_um[2])          # (the sample's own top: once its scene is loaded)
    check_polarization("reciprocal", source, detector, "average")
    crossing = int(beam_crosses_detector(source, detector, components))     # (a vertex more on its paths)
    with use_variant(variant) as mi:
        def run(depth):
            scene = mi.load_dict(reciprocal_scene(mi, sample, source, detector, depth + crossing, sampler))
            check_beam_on_sample(source, _sample_bounds(scene))
            # the same seeds at every depth: a depth-limited pass traces the same path prefixes
            return np.array([np.asarray(mi.render(scene, spp=spp, seed=batch_seed(seed, b)),
                                        dtype=np.float64).reshape(-1)[: len(bins)] / bins.widths_nm
                             for b in range(batches)])

        full = run(max_depth)
        values, stderr = merge_batches(full)
        comps, comp_err = _depth_components(full, run(2), run(3)) if components else ({}, {})
    flat_values = None
    if flat is not None:
        flat_values = bins.average(lambda wl: flat.reflectance(wl, source.incidence_deg))
    meta = {"engine": "reciprocal", "variant": variant, "rays": spp * batches, "spp": spp, "batches": batches,
            "seed": seed,
            "sampler": sampler, "incidence_deg": source.incidence_deg, "beam_crosses_detector": bool(crossing),
            "wall_s": round(time.perf_counter() - t0, 3)}
    return MeasuredSpectrum(bins.centers_nm, values, stderr, flat_values, comps, meta, comp_err)


#: Relative size of a negative depth difference that is float32 rounding (film accumulation).
ROUNDING = 1e-5


def _depth_components(full: np.ndarray, one: np.ndarray, upto_two: np.ndarray):
    """One / two / three-plus reflection components and their standard errors from per-batch
    renders (batches, bins) with max_depth 2 (one reflection), 3 and full.

    The passes use the same seeds and sampler, and Mitsuba's ``path`` integrator draws the same
    sample dimensions at every vertex whatever ``max_depth`` is (emitter sampling, BSDF, Russian
    roulette: all drawn, masked when unused), so a depth-limited pass traces exactly the first
    vertices of the full pass's paths. Each difference is then, sample by sample, the deeper
    paths' contribution: non-negative up to the film's float32 rounding, which is clamped
    (larger negatives mean the prefixes did not coincide: a RuntimeError).
    """
    two = upto_two - one
    three = full - upto_two
    scale = ROUNDING * max(float(np.max(np.abs(full))), 1e-30)
    for name, d in (("two_bounce", two), ("three_plus", three)):
        if np.min(d) < -scale:
            raise RuntimeError(f"reciprocal engine: the {name} component is negative ({np.min(d):.3g}): "
                               f"the depth-limited passes did not trace the same paths")
    parts = {"one_bounce": one, "two_bounce": np.maximum(two, 0.0), "three_plus": np.maximum(three, 0.0)}
    comps, errs = {}, {}
    for name, per_batch in parts.items():
        comps[name], errs[name] = merge_batches(per_batch)
    return comps, errs


def flat_spectrum(stack, incidence_deg: float, spp: int = 2 ** 16, variant: str = "llvm_ad_spectral",
                  bin_width_nm: float = 5.0, wavelength_range_nm=MEASURE_RANGE_NM, batches: int = 1,
                  seed: int = 0, method: str = "exact", size_um: float | None = None):
    """Specular reflection factor of a flat multilayer sample measured through Mitsuba.

    Returns ``(wavelength_nm, reflectance)`` NumPy arrays (bin centres, bin means). The sample
    is a square of ``size_um`` (default 2 mm, or more to hold the beam's footprint: 200 / cos(theta)
    um on either side) carrying ``multilayer`` with ``transmission`` off: light refracted
    into a semi-infinite substrate never reaches the detector, so that lobe is work the
    measurement does not need (and noise). ``method="exact"`` (default) runs the layer
    recursion per sample: for one flat BSDF that is faster than building a response table
    and free of its interpolation error (2e-5 in R, 0.2 % relative where R is 0.01).
    """
    from ..variants import use_variant
    check_spectral_variant(variant)
    import dataclasses

    from .setup import paper_setup
    source, detector = paper_setup(incidence_deg)                 # (the paper's source and detector)
    detector = dataclasses.replace(detector, bins=SpectralBins.uniform(*wavelength_range_nm, bin_width_nm))
    with use_variant(variant) as mi:
        half = square_for_beam(source, 1e3) if size_um is None else 0.5 * finite_number("size_um", size_um, 0.0,
                                                                                         strict_min=True)
        sample = {"sample": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(half),
                             "bsdf": _flat_bsdf(mi, stack, method)}}
        result = reciprocal_spectrum(sample, source, detector, spp=spp, batches=batches, variant=variant,
                                     seed=seed, max_depth=3, sampler="ldsampler")
    return result.wavelength_nm, result.values


#: loaded BSDFs of :func:`flat_spectrum` kept per (variant, stack, method): a ``method="table"``
#: BSDF builds its response table when it is loaded (~1.3 s for the paper's stack), and an
#: angle sweep would rebuild the same table at every angle. Bounded: each holds its tables.
FLAT_BSDF_CACHE_SIZE = 4
_FLAT_BSDFS: "OrderedDict[tuple, object]" = OrderedDict()


def _flat_bsdf(mi, stack, method: str):
    """The ``multilayer`` BSDF of ``flat_spectrum`` (no transmitted lobe), loaded once per
    (variant, stack JSON, method) and then shared (a scene only reads it); a dict (loaded
    with the scene) for a stack without a JSON form."""
    from ..scenes import multilayer_bsdf
    spec = multilayer_bsdf(stack, transmission=False, method=method)
    try:
        key = (mi.variant(), stack.to_json(indent=None), str(method))
    except (AttributeError, NotImplementedError, TypeError, ValueError):
        return spec
    bsdf = _FLAT_BSDFS.get(key)
    if bsdf is None:
        bsdf = _FLAT_BSDFS[key] = mi.load_dict(spec)
        while len(_FLAT_BSDFS) > FLAT_BSDF_CACHE_SIZE:
            _FLAT_BSDFS.popitem(last=False)
    _FLAT_BSDFS.move_to_end(key)
    return bsdf
