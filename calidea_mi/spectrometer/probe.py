"""The point probe of a microspectrophotometer: the specular spectrum seen along one ray.

A Mitsuba ``radiancemeter`` (one ray, no footprint) looks at a chosen point of the surface (the
dip bottom, the R / sqrt(2) ring, the flat ground) from ``incidence_deg`` off the normal of the
flat cuticle; its ``specfilm`` records the radiance in box bands. The scene is lit by a
``constant`` environment of uniform spectral radiance 1 (``{'type': 'uniform', 'value': 1}``:
a float or RGB radiance would become D65 in a spectral variant), so the recorded radiance is
the reflection factor of that one specular path: the product of the multilayer's R at each of
its reflections (paper, Eq. 4 for two). With ``polarization="stokes"`` (the default, a
polarized variant) the unpolarized light keeps s and p apart along the path, as it does: k
reflections in one plane give (R_s^k + R_p^k) / 2; ``"average"`` is the paper's polarization-free
model, each reflection's (R_s + R_p) / 2, whose product is ~17 % low at the ring's two
reflections at 45 deg. Noise comes only from the wavelength samples within a band.

Why the spectrometer (:mod:`~calidea_mi.spectrometer.reciprocal`) uses a ``distant`` sensor
and the probe a ``radiancemeter``: the paper's spectrometer illuminates a 200-um spot with a
collimated beam and collects into a 5-cm aperture; by reciprocity that is a sensor whose rays
all travel along the (reversed) beam, spread over the spot: a ``distant`` sensor, averaging
over every point of the lattice that the beam lights. A microspectrophotometer's probe sees one
point along one direction: one ray, a ``radiancemeter``.

From XML: ``scenes/probe.xml`` (``<default>`` parameters ``x_um``, ``y_um``, ``z_um``,
``incidence_deg``, ``azimuth_deg``); from Python: :func:`probe`.
"""
from __future__ import annotations

import time

import numpy as np

from ..optics import Stack
from ..validate import MAX_SEED, MAX_SPP, boolean, finite_number, whole_number
from .setup import SpectralBins
from .spectrum import MeasuredSpectrum, merge_batches

__all__ = ["probe", "probe_scene", "probe_ray", "SAMPLES"]

#: Samples :func:`probe` knows by name: the shipped 5 x 5 dimple mesh, or a flat square.
SAMPLES = ("dimples", "flat")
UNIFORM_ONE = {"type": "uniform", "value": 1.0}
_ORIGIN_HEIGHT_UM = 1000.0  # the probe's origin above the aimed point (any height above the mesh)


def probe_ray(x_um: float, y_um: float, z_um: float, incidence_deg: float, azimuth_deg: float = 0.0):
    """Origin and unit direction of the probe ray through (x, y, z) [um], coming from polar angle
    ``incidence_deg`` off +z towards azimuth ``azimuth_deg`` (0: the probe on the +x side)."""
    x, y, z = (finite_number(n, v) for n, v in (("x_um", x_um), ("y_um", y_um), ("z_um", z_um)))
    theta = np.radians(finite_number("incidence_deg", incidence_deg, 0.0, 89.0))
    phi = np.radians(finite_number("azimuth_deg", azimuth_deg))
    up = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    origin = np.array([x, y, z]) + (_ORIGIN_HEIGHT_UM - z) / up[2] * up
    return origin, -up


def _sample_shapes(mi, sample, stack: Stack) -> dict:
    from ..scenes import SCENES_DIR, multilayer_bsdf
    if isinstance(sample, dict):
        return sample
    if sample not in SAMPLES:
        raise ValueError(f"sample must be one of {SAMPLES} or a dict of Mitsuba shapes, got {sample!r}")
    bsdf = multilayer_bsdf(stack, transmission=False, method="exact")
    if sample == "flat":
        return {"sample": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(1e4), "bsdf": bsdf}}
    return {"sample": {"type": "ply", "filename": str(SCENES_DIR / "dimples_5x5.ply"), "bsdf": bsdf}}


def probe_scene(mi, sample: dict, origin, direction, bins: SpectralBins, spp: int, max_depth: int = 16) -> dict:
    """The Mitsuba scene dict of the probe: ``sample`` (shapes) under a uniform sky of radiance
    1, seen by a ``radiancemeter`` at ``origin`` looking along ``direction``."""
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth), "rr_depth": 1000},
        "sensor": {"type": "radiancemeter", "origin": [float(v) for v in origin],
                   "direction": [float(v) for v in direction], "film": bins.specfilm(),
                   "sampler": {"type": "independent", "sample_count": int(spp)}},
        "sky": {"type": "constant", "radiance": UNIFORM_ONE},
    }
    for key, shape in sample.items():
        if key in scene:
            raise ValueError(f"sample shape key {key!r} clashes with the probe scene's own keys")
        scene[key] = shape
    return scene


def probe(x_um: float, y_um: float, incidence_deg: float = 0.0, azimuth_deg: float = 0.0, *,
          z_um: float | None = None, sample="dimples", stack: Stack | None = None,
          bins: SpectralBins | None = None, spp: int = 2 ** 16, batches: int = 4, seed: int = 0,
          max_depth: int = 16, components: bool = False, polarization: str = "stokes",
          variant: str | None = None) -> MeasuredSpectrum:
    """The specular spectrum seen along one ray aimed at the point (x, y) of the surface.

    Parameters
    ----------
    x_um, y_um : float
        Where the probe aims [um]; the shipped mesh has a dip centred at the origin (radius
        44 um, lattice 133 um): (0, 0) is the dip bottom, (31.1, 0) the R / sqrt(2) ring,
        (60, 60) the flat ground.
    incidence_deg, azimuth_deg : float
        Direction the probe looks from [deg]: polar angle from +z (0 to 89) and azimuth from +x.
    z_um : float, optional
        Height of the aimed point [um]; default the surface's own height there (the paper's
        lattice, :meth:`~calidea_mi.geometry.DimpleLattice.height_um`), 0 on a flat sample.
    sample : {"dimples", "flat"} or dict
        The shipped 5 x 5 dimple mesh (exact smooth normals), a flat square, or Mitsuba
        shapes (with their BSDFs) keyed by name.
    stack : Stack, optional
        The multilayer of a named sample (default :meth:`Stack.paper`); transmission is off
        (light refracted into the cuticle is absorbed there).
    bins : SpectralBins, optional
        Recorder bands (default 380-780 nm, 5 nm).
    spp, batches, seed : int
        Samples per batch, independent batches (their spread gives the standard error), base
        seed. The path is deterministic: the noise is that of the wavelength samples falling
        in each band, a relative error ~ sqrt(bands / (4 spp)) per batch (4 wavelengths per
        sample): 1.7 % for 80 bands at the default 2^16.
    max_depth : int
        Longest path in Mitsuba's vertices (2: one reflection; at least 2).
    components : bool
        Add the split into paths of one, two and three or more reflections.
    polarization : {"stokes", "average"}
        Stokes vectors along the path (exact for unpolarized light) or each reflection's s/p
        average (the paper's model); ``variant`` (default the one that models it,
        :func:`~calidea_mi.variants.spectral_variant`) must agree.

    Returns
    -------
    MeasuredSpectrum
        Band means of the reflection factor; ``flat`` holds the flat stack's R at
        ``incidence_deg`` (where ``stack`` is known); ``meta`` the ray.
    """
    from ..variants import spectral_variant, use_variant
    variant = spectral_variant(polarization, variant)
    with use_variant(variant) as mi:
        return _probe(mi, x_um, y_um, incidence_deg, azimuth_deg, z_um, sample, stack, bins, spp, batches,
                      seed, max_depth, components, variant)


def _probe(mi, x_um, y_um, incidence_deg, azimuth_deg, z_um, sample, stack, bins, spp, batches, seed,
           max_depth, components, variant) -> MeasuredSpectrum:
    """:func:`probe` in its (active) spectral variant."""
    from ..variants import check_spp
    from .reciprocal import batch_seed
    spp, batches = whole_number("spp", spp, 1, MAX_SPP), whole_number("batches", batches, 1)
    max_depth = whole_number("max_depth", max_depth, 2)     # 1 sees the sky only: the ray meets the sample
    check_spp(variant, spp)
    components = boolean("components", components)
    seed = whole_number("seed", seed, 0, MAX_SEED)
    stack = Stack.paper() if stack is None else stack
    if not isinstance(stack, Stack):
        raise TypeError(f"stack must be a Stack (e.g. Stack.paper()), got {stack!r}")
    bins = SpectralBins.uniform(380.0, 780.0, 5.0) if bins is None else bins
    if not isinstance(bins, SpectralBins):
        raise TypeError(f"bins must be a SpectralBins (e.g. SpectralBins.uniform(380, 780, 5)), got {bins!r}")
    x_um, y_um = (finite_number(n, v, -MAX_AIM_UM, MAX_AIM_UM) for n, v in (("x_um", x_um), ("y_um", y_um)))
    aimed = z_um is not None or not isinstance(sample, dict)   # a custom sample's height is not known
    if z_um is None:
        z_um = _surface_height(sample, x_um, y_um)
    origin, direction = probe_ray(x_um, y_um, z_um, incidence_deg, azimuth_deg)
    shift = _onto_mesh(sample, origin, direction)
    origin = origin - shift
    shapes = _check_variant_of(mi, _sample_shapes(mi, sample, stack))
    t0 = time.perf_counter()

    def run(depth):
        scene = mi.load_dict(probe_scene(mi, shapes, origin, direction, bins, spp, depth))
        if depth == max_depth:
            _check_the_ray_meets_the_point(mi, scene, origin, direction, np.array([x_um, y_um, z_um]), shift,
                                           aimed)
        return np.array([np.asarray(mi.render(scene, spp=int(spp), seed=batch_seed(seed, b)),
                                    dtype=np.float64).reshape(-1)[: len(bins)] / bins.widths_nm
                         for b in range(int(batches))])

    full = run(max_depth)
    values, stderr = merge_batches(full)
    comps = {}
    if components:
        one, upto_two = run(2), run(3)
        comps = {"one_bounce": one.mean(axis=0), "two_bounce": (upto_two - one).mean(axis=0),
                 "three_plus": (full - upto_two).mean(axis=0)}
    flat = None if isinstance(sample, dict) else bins.average(lambda wl: stack.reflectance(wl, incidence_deg))
    meta = {"engine": "probe", "variant": variant, "sample": "custom" if isinstance(sample, dict) else sample,
            "x_um": float(x_um), "y_um": float(y_um), "z_um": float(z_um),
            "incidence_deg": float(incidence_deg), "azimuth_deg": float(azimuth_deg),
            "rays": int(spp) * int(batches), "spp": int(spp),
            "batches": int(batches), "seed": seed, "wall_s": round(time.perf_counter() - t0, 3)}
    return MeasuredSpectrum(bins.centers_nm, values, stderr, flat, comps, meta)


#: how far from the origin the probe may aim [um] (float64 keeps the point to 1e-7 um there)
MAX_AIM_UM = 1e9


def _onto_mesh(sample, origin, direction) -> np.ndarray:
    """The lattice translation (3,) that brings the probe ray onto a named sample's mesh: where
    it crosses the surface plane z = 0 (its first contact: nothing stands above it) goes into
    the shipped 5 x 5 patch's central cell, or to the flat square's centre. The paper's lattice
    is periodic, so that is the same ray (aimed as given three cells out, it had missed the patch
    and measured the sky, 1.0; at 85 deg, passed under the patch's edge into a wall's back).
    A custom sample's ray stays as given."""
    if isinstance(sample, dict):
        return np.zeros(3)
    crossing = origin - origin[2] / direction[2] * direction
    if sample == "flat":
        return np.array([crossing[0], crossing[1], 0.0])
    from ..geometry import DimpleLattice
    _, shift = DimpleLattice.paper().periodic_cell().wrap(crossing[:2])
    return np.array([shift[0], shift[1], 0.0])


def _check_variant_of(mi, shapes: dict) -> dict:
    """Refuse Mitsuba objects of another variant among the sample's shapes (Mitsuba drops them
    silently: the probe then saw no sample)."""
    import sys
    own = tuple(getattr(mi, n) for n in ("Shape", "BSDF", "Emitter", "Texture", "Medium", "Sensor"))
    for key, shape in shapes.items():
        if isinstance(shape, mi.Object) and not isinstance(shape, own):
            made = [v for v in mi.variants() if f"mitsuba.{v}" in sys.modules
                    and isinstance(shape, (sys.modules[f"mitsuba.{v}"].Shape, sys.modules[f"mitsuba.{v}"].BSDF))]
            where = f"Mitsuba variant {made[0]!r}" if made else "another Mitsuba variant"
            raise ValueError(f"sample {key!r} was made in {where}, the probe runs in {mi.variant()!r}: make it "
                             f"there (or give polarization / variant to match)")
    return shapes


#: how far the probe ray's first hit may lie from the aimed point [um]: a facet of the shipped
#: mesh (2 000 triangles a cell) displaces it by ~0.1 um along the normal, more along a ray
#: that grazes the wall (60 random points of a dip at 0-89 deg: the visible ones within 0.54 um,
#: the hidden ones 5.8 um and more)
HIT_TOLERANCE_UM = 2.0


def _check_the_ray_meets_the_point(mi, scene, origin, direction, aim, shift, aimed: bool = True):
    """Refuse a probe ray whose first hit is not the aimed point ``aim`` (the ray is traced
    moved by ``shift``): it misses the sample (it would measure the sky), or, where the point's
    height is known (``aimed``: a named sample, or ``z_um`` given), meets the surface elsewhere
    first (the point is hidden from that incidence, or ``z_um`` is not the surface's height)."""
    ray = mi.Ray3f(mi.Point3f(*map(float, origin)), mi.Vector3f(*map(float, direction)))
    si = scene.ray_intersect(ray)
    where = tuple(round(float(v), 3) for v in aim)
    if not bool(np.asarray(si.is_valid()).ravel()[0]):
        raise ValueError(f"the probe ray aimed at (x_um, y_um, z_um) = {where} misses the sample's shapes (it would "
                         f"measure the sky): aim at a point of the sample")
    hit = np.array([float(np.asarray(c).ravel()[0]) for c in (si.p.x, si.p.y, si.p.z)]) + shift
    if aimed and np.linalg.norm(hit - aim) > HIT_TOLERANCE_UM:
        raise ValueError(f"the probe ray aimed at (x_um, y_um, z_um) = {where} meets the sample first at "
                         f"{tuple(round(float(v), 3) for v in hit)}: that point is hidden from this incidence_deg, "
                         f"or z_um is not the surface's height there")


def _surface_height(sample, x_um, y_um) -> float:
    if sample == "dimples":
        from ..geometry import DimpleLattice
        return float(DimpleLattice.paper().height_um(float(x_um), float(y_um)))
    return 0.0
