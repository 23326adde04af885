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
from typing import Mapping

import numpy as np

from .setup import Detector, SpectralBins, Source
from .spectrum import MeasuredSpectrum, merge_batches

__all__ = ["reciprocal_spectrum", "flat_spectrum", "reciprocal_scene"]

UNIFORM_ONE = {"type": "uniform", "value": 1.0}


def _use_variant(variant: str):
    import mitsuba as mi
    from .._llvm import check_llvm
    if variant.startswith("llvm"):
        check_llvm(strict=True)
    if not (variant.endswith("spectral") or variant.endswith("spectral_polarized")):
        raise ValueError(f"variant must be a spectral Mitsuba variant (spectra need wavelengths), got {variant!r}")
    if mi.variant() != variant:
        mi.set_variant(variant)
    return mi


def reciprocal_scene(mi, sample: Mapping, source: Source, detector: Detector, max_depth: int = 16,
                     sampler: str = "ldsampler") -> dict:
    """The Mitsuba scene dict of the reciprocal measurement of ``sample`` (shape dicts/objects)."""
    if source.focus_um is not None:
        raise ValueError("the reciprocal engine models collimated sources only (a distant sensor); "
                         "use the forward engine for a focused source")
    from ..scenes import polygon_mesh
    target = polygon_mesh(mi, source.outline_um(), name="source_target")
    u, v, w = detector.frame(source)
    n = 6 if detector.shape == "hexagon" else 64
    phi = 2 * np.pi * np.arange(n) / n
    center = detector.center_um(source)
    # the forward engine's hexagon (corners at 0, 60, ... deg from u), wound so that the
    # polygon's normal points back at the sample (-w)
    corners = center + detector.radius_um * (np.cos(phi)[:, None] * u - np.sin(phi)[:, None] * v)
    emitter = polygon_mesh(mi, corners, name="detector", emitter={"type": "area", "radiance": UNIFORM_ONE})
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


def reciprocal_spectrum(sample: Mapping, source: Source, detector: Detector, *, spp: int = 2 ** 16,
                        batches: int = 8, variant: str = "llvm_ad_spectral", seed: int = 0,
                        max_depth: int = 16, sampler: str = "independent",
                        components: bool = False, flat=None) -> MeasuredSpectrum:
    """Measure ``sample`` with Mitsuba's path tracer in reciprocal form.

    ``batches`` renders with different seeds give the standard error. The default
    ``independent`` sampler keeps the BSDF's lobe choice uncorrelated with the wavelength
    sample (``ldsampler`` correlates those dimensions and biased the transmitted lobe by 15 %
    in a test here); without a transmitted lobe ``ldsampler`` is safe and much quieter. ``components`` adds the split into paths with one,
    two and three or more reflections (renders with max_depth 2, 3 and full). ``flat`` (a
    Stack) adds its R at the source's incidence, averaged over each bin.
    """
    mi = _use_variant(variant)
    if batches < 1 or spp < 1:
        raise ValueError(f"spp and batches must be >= 1, got spp={spp}, batches={batches}")
    t0 = time.perf_counter()
    bins = detector.bins
    widths = bins.widths_nm

    def run(depth):
        scene = mi.load_dict(reciprocal_scene(mi, sample, source, detector, depth, sampler))
        out = []
        for b in range(batches):
            img = mi.render(scene, spp=spp, seed=seed * 1000003 + b * 7919 + depth)
            out.append(np.asarray(img, dtype=np.float64).reshape(-1)[: len(bins)] / widths)
        return np.array(out)

    full = run(max_depth)
    values, stderr = merge_batches(full)
    comps = {}
    if components:
        one = run(2)
        upto_two = run(3)
        comps = {"one_bounce": one.mean(axis=0), "two_bounce": (upto_two - one).mean(axis=0),
                 "three_plus": (full - upto_two).mean(axis=0)}
    flat_values = None
    if flat is not None:
        flat_values = bins.average(lambda wl: flat.reflectance(wl, source.incidence_deg))
    meta = {"engine": "reciprocal", "variant": variant, "spp": spp, "batches": batches, "seed": seed,
            "sampler": sampler, "incidence_deg": source.incidence_deg,
            "wall_s": round(time.perf_counter() - t0, 3)}
    return MeasuredSpectrum(bins.centers_nm, values, stderr, flat_values, comps, meta)


def flat_spectrum(stack, incidence_deg: float, spp: int = 2 ** 16, variant: str = "llvm_ad_spectral",
                  bin_width_nm: float = 5.0, wavelength_range_nm=(380.0, 780.0), batches: int = 1,
                  seed: int = 0, method: str = "exact", size_um: float = 2000.0):
    """Specular reflection factor of a flat multilayer sample measured through Mitsuba.

    Returns ``(wavelength_nm, reflectance)`` NumPy arrays (bin centres, bin means). The sample
    is a square of ``size_um`` carrying ``multilayer`` with ``transmission`` off: light refracted
    into a semi-infinite substrate never reaches the detector, so that lobe is work the
    measurement does not need (and noise). ``method="exact"`` (default) runs the layer
    recursion per sample: for one flat BSDF that is faster than building a response table
    and free of its interpolation error (2e-5 in R, 0.2 % relative where R is 0.01).
    """
    from ..scenes import multilayer_bsdf
    mi = _use_variant(variant)
    source = Source(incidence_deg=incidence_deg, radius_um=200.0, distance_um=1e5)
    detector = Detector(distance_um=1e5, aperture_um=5e4,
                        bins=SpectralBins.uniform(*wavelength_range_nm, bin_width_nm))
    sample = {"sample": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(0.5 * size_um),
                         "bsdf": multilayer_bsdf(stack, transmission=False, method=method)}}
    result = reciprocal_spectrum(sample, source, detector, spp=spp, batches=batches, variant=variant,
                                 seed=seed, max_depth=3, sampler="ldsampler")
    return result.wavelength_nm, result.values
