"""One call for the product's main job: the paper's measurement of the dimpled shield (or of the
flat stack), with either engine."""
from __future__ import annotations

import numpy as np

from ..optics import Stack
from .forward import ForwardEngine
from .reciprocal import reciprocal_spectrum
from .sample import ForwardSample
from ..validate import boolean, finite_number, one_of, whole_number
from .setup import Detector, Source, paper_setup
from .spectrum import MeasuredSpectrum

__all__ = ["measure", "check_inputs", "check_mesh", "ENGINES"]

ENGINES = ("forward", "reciprocal")


def measure(incidence_deg: float | None = None, *, engine: str = "forward", rays: int = 2 ** 20, batches: int = 8,
            seed: int = 0, flat: bool = False, surface=None, stack: Stack | None = None,
            triangles_per_cell: int | None = None, preset: str | None = None, cells=None,
            bin_width_nm: float | None = None, polarization: str = "stokes", progress: bool = False,
            source: Source | None = None, detector: Detector | None = None, on_batch=None,
            **engine_options) -> MeasuredSpectrum:
    """The reflection-factor spectrum of the paper's setup (Sec. V).

    Parameters
    ----------
    incidence_deg : float
        Polar angle of the source [deg] (default 15, or ``source``'s); the detector is specular.
    bin_width_nm : float
        Width of the detector's bins [nm] (default 1, or ``detector``'s).
    source, detector : Source, Detector, optional
        Default those of :func:`~calidea_mi.spectrometer.setup.paper_setup`; ``incidence_deg`` and
        ``bin_width_nm`` given with them must agree with them.
    progress, on_batch : forward engine only
        A progress bar, and ``on_batch(i, partial_result)`` after each batch.
    engine : {"forward", "reciprocal"}
        The paper's forward Monte Carlo, or Mitsuba's path tracer in reciprocal form.
    rays : int
        Source rays (forward) or total samples (reciprocal: ``rays / batches`` spp per batch).
    flat : bool
        Measure the flat stack instead of the dimpled surface.
    surface : DimpleLattice, optional
        Default ``DimpleLattice.paper()``. Forward: one periodic cell (or ``cells=(n, m)``
        for a finite patch); reciprocal: a finite patch (default 7 x 7 cells, grown along the
        plane of incidence to hold the beam's footprint: 17 x 7 at 75 deg for the paper's beam;
        refused beyond 2^22 triangles).
    triangles_per_cell, preset : mesh resolution: one of them, or neither (20000 triangles with
        smooth normals); ``preset="paper"``: the paper's 352 facets. A flat sample has no mesh.
    polarization : {"stokes", "average"}
        Stokes vectors along each path (exact for the unpolarized source) or each reflection's
        s/p average (the paper's "polarization effects discarded"); the reciprocal engine runs
        in the variant that models it (:func:`~calidea_mi.variants.spectral_variant`).
    """
    c = check_inputs(incidence_deg, engine=engine, rays=rays, batches=batches, seed=seed, flat=flat,
                     surface=surface, stack=stack, triangles_per_cell=triangles_per_cell, preset=preset,
                     cells=cells, bin_width_nm=bin_width_nm, polarization=polarization, progress=progress,
                     source=source, detector=detector, on_batch=on_batch, **engine_options)
    from ..variants import require_jit_variant, use_variant
    args = (c["stack"], c["source"], c["detector"], c["surface"], c["flat"], c["cells"], c["triangles_per_cell"],
            preset)
    if engine == "forward":
        # the engine needs a JIT variant for its ray casts: the caller's gets set again afterwards
        with use_variant(require_jit_variant()):
            return _forward(*args, c["polarization"], c["rays"], c["batches"], c["seed"], c["progress"], on_batch,
                            c["engine_options"])
    with use_variant(c["variant"]):
        return _reciprocal(*args, c["rays"], c["batches"], c["seed"], c["variant"], c["engine_options"])


def check_inputs(incidence_deg: float | None = None, *, engine: str = "forward", rays: int = 2 ** 20,
                 batches: int = 8, seed: int = 0, flat: bool = False, surface=None, stack: Stack | None = None,
                 triangles_per_cell: int | None = None, preset: str | None = None, cells=None,
                 bin_width_nm: float | None = None, polarization: str = "stokes", progress: bool = False,
                 source: Source | None = None, detector: Detector | None = None, on_batch=None,
                 **engine_options) -> dict:
    """:func:`measure`'s arguments checked and completed, before any work (no mesh, no JIT): a
    dict of them (``variant`` added for the reciprocal engine); a sweep checks its settings so
    before it makes a store."""
    from ..geometry import DimpleLattice
    from ..validate import MAX_SEED, ray_count
    from ..variants import POLARIZATIONS, spectral_variant
    engine = one_of("engine", engine, ENGINES)
    polarization = one_of("polarization", polarization, POLARIZATIONS)
    flat, progress = boolean("flat", flat), boolean("progress", progress)
    batches = whole_number("batches", batches, 1)
    rays, seed = ray_count("rays", rays, batches, batches=batches), whole_number("seed", seed, 0, MAX_SEED)
    stack = Stack.paper() if stack is None else stack
    if not isinstance(stack, Stack):
        raise TypeError(f"stack must be a Stack, got {type(stack).__name__}")
    surface = DimpleLattice.paper() if surface is None else surface
    if not isinstance(surface, DimpleLattice):
        raise TypeError(f"surface must be a DimpleLattice, got {type(surface).__name__}")
    triangles_per_cell, preset = check_mesh(flat, triangles_per_cell, preset, surface.lattice)
    if cells is not None:
        from ..geometry.dimples import parse_cells    # the lattice's own reading: 3, (3, 3), "3x3"
        if flat:
            raise ValueError(f"cells={cells!r}: a flat sample has no cells (drop cells or flat=True)")
        cells = parse_cells(cells)
    engine_options = dict(engine_options)
    out = {}
    if engine == "reciprocal":
        from ..variants import check_spp
        if progress or on_batch is not None:
            raise ValueError(f"progress={progress!r} / on_batch={on_batch!r}: the reciprocal engine reports "
                             f"neither (it renders all batches in Mitsuba); use engine='forward' or drop them")
        out["variant"] = spectral_variant(polarization, engine_options.pop("variant", None))
        check_spp(out["variant"], rays // batches, f" (spp = rays // batches: rays={rays}, batches={batches})")
    _check_options(engine, engine_options)
    if bin_width_nm is not None:        # (named as the caller gave it; the bins' own check says width_nm)
        bin_width_nm = finite_number("bin_width_nm", bin_width_nm, 0.0, strict_min=True)
    source, detector = _setup(incidence_deg, bin_width_nm, source, detector)
    _check_beam(engine, flat, surface, cells, source, detector, triangles_per_cell, preset,
                dict(engine_options, polarization=polarization))
    from .forward import substrate_light_followed      # (both engines follow or lose that light alike)
    from .sample import substrate_path_um
    substrate_light_followed([stack], detector.bins, engine_options.get("transmission"), flat,
                             None if flat else substrate_path_um(surface))
    return dict(out, engine=engine, rays=rays, batches=batches, seed=seed, flat=flat, surface=surface, stack=stack,
                triangles_per_cell=triangles_per_cell, preset=preset, cells=cells, polarization=polarization,
                progress=progress, source=source, detector=detector, on_batch=on_batch,
                engine_options=engine_options)


def check_mesh(flat: bool, triangles_per_cell, preset, lattice: str = "square"):
    """(triangles_per_cell, preset) as the sample is built: a preset or a count (at least the
    lattice's fewest), the default count where neither is given; refused where one would be
    ignored (both given: the preset fixes the mesh; any with a flat sample, which has none)."""
    from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL, PRESETS, min_triangles_per_cell
    if triangles_per_cell is not None:       # (a sweep's store was made before the mesh refused 5)
        triangles_per_cell = whole_number("triangles_per_cell", triangles_per_cell, min_triangles_per_cell(lattice))
    if preset is not None:
        one_of("preset", preset, sorted(PRESETS))
    given = [f"{n}={v!r}" for n, v in (("triangles_per_cell", triangles_per_cell), ("preset", preset)) if v is not None]
    if flat and given:
        raise ValueError(f"{given[0]}: a flat sample has no mesh (drop it, or drop flat=True to measure the dips)")
    if len(given) == 2:
        raise ValueError(f"{given[1]} fixes the mesh ({PRESETS[preset]} triangles per cell): drop {given[0]}")
    if flat or preset is not None:
        return None, preset
    return (MEASURE_TRIANGLES_PER_CELL if triangles_per_cell is None else triangles_per_cell), None


def _check_options(engine: str, options: dict) -> None:
    """Refuse, before any work (a sweep: before its store), an option the engine does not take
    (a reciprocal sweep with max_bounces failed at its first point, leaving a store that then
    refused the corrected command), or a forward-engine option's bad value (collapse=2)."""
    import inspect
    if engine == "forward":
        from .forward import engine_options
        taken = engine_options(fixed=("polarization", "progress"))
    else:
        from .reciprocal import reciprocal_spectrum
        taken = [k for k in inspect.signature(reciprocal_spectrum).parameters
                 if k not in ("sample", "source", "detector", "spp", "batches", "variant", "seed", "flat")]
    bad = [k for k in options if k not in taken]
    if bad:
        raise ValueError(f"engine={engine!r} takes no option {bad[0]!r}; its options: {', '.join(taken)}")
    if engine == "forward":
        from .forward import check_engine_options
        check_engine_options(options)                    # (and their values, as the engine will)


def _setup(incidence_deg, bin_width_nm, source, detector):
    """The source and detector: those given, else the paper's at ``incidence_deg`` (15 deg) and
    ``bin_width_nm`` (1 nm); a value given with a source / detector must agree with it (it was
    ignored)."""
    from ..validate import finite_number
    if source is not None and incidence_deg is not None:
        if finite_number("incidence_deg", incidence_deg) != source.incidence_deg:
            raise ValueError(f"incidence_deg={incidence_deg!r} contradicts the source given (incidence_deg="
                             f"{source.incidence_deg!r}): give one of them")
    if detector is not None and bin_width_nm is not None:
        w = finite_number("bin_width_nm", bin_width_nm, 0.0, strict_min=True)
        made = paper_setup(15.0, bin_width_nm=w)[1].bins.edges     # (the last bin may be narrower)
        if len(made) != len(detector.bins.edges) or not np.allclose(detector.bins.edges, made, rtol=1e-9, atol=0.0):
            raise ValueError(f"bin_width_nm={bin_width_nm!r} contradicts the detector given (bins "
                             f"{np.unique(np.round(detector.bins.widths_nm, 9)).tolist()} nm wide): give one of them")
    src, det = paper_setup(15.0 if incidence_deg is None else incidence_deg,
                           bin_width_nm=1.0 if bin_width_nm is None else bin_width_nm)
    return (src if source is None else source), (det if detector is None else detector)


def _forward(stack, source, detector, surface, flat, cells, triangles_per_cell, preset, polarization,
             rays, batches, seed, progress, on_batch, engine_options):
    if flat:
        sample = ForwardSample.flat(stack)
    else:
        s = surface if cells is None else surface.replace(cells=cells)
        sample = ForwardSample.from_lattice(s, stack, triangles_per_cell=triangles_per_cell, preset=preset,
                                            periodic=cells is None, smooth_normals=preset is None)
    eng = ForwardEngine(sample, source, detector, polarization=polarization, progress=progress, **engine_options)
    return eng.run(rays, batches, seed, progress=progress, on_batch=on_batch)


#: the most triangles of the reciprocal engine's default patch (29 x 7 cells of 20000: the
#: paper's beam up to 82 deg incidence; the 352-triangle preset much further)
MAX_PATCH_TRIANGLES = 2 ** 22


def reciprocal_patch(surface, source, triangles_per_cell: int):
    """The reciprocal engine's default finite sample: ``surface`` on 7 x 7 cells, grown by two
    cells at a time along x or y (the dip at the origin stays central) until it holds the beam's
    footprint with a period to spare (200 / cos(theta) um on either side of the target, along
    the plane of incidence); refused beyond MAX_PATCH_TRIANGLES. A random surface (jitter,
    corrugation) is its own cells, which must hold the beam."""
    from .reciprocal import _lit_um, beam_fits, check_beam_on_sample
    source.check_above(float(surface.bounds_um[1][2]))
    if surface.corrugation_um or surface.center_jitter_um or surface.radius_jitter_um:
        # one realisation, drawn on the surface's own cells: more cells would draw another
        # (the forward engine repeats these; a 7 x 7 patch had measured other dips, 9.6 errors off)
        check_beam_on_sample(source, patch_box_um(surface), through_depth=True,
                             fix=f"a surface of more cells than its {surface.cells[0]} x {surface.cells[1]} (its "
                                 f"realisation is drawn on them)")
        return surface
    n = [7, 7]
    while True:
        patch = surface.replace(cells=tuple(n))
        box = patch_box_um(patch)
        fits = beam_fits(source, box, surface.period_um, through_depth=True)
        if n[0] * n[1] * triangles_per_cell > MAX_PATCH_TRIANGLES:
            off = np.hypot(*source.target_um[:2])
            raise ValueError(f"engine='reciprocal': at incidence_deg={source.incidence_deg:g} the beam"
                             + (f", aimed {off:.4g} um from the patch's centre," if off > 0 else "")
                             + f" needs more than {n[0]} x {n[1]} cells of {triangles_per_cell} triangles (> "
                             f"{MAX_PATCH_TRIANGLES} triangles): use engine='forward' (a periodic sample), a coarser "
                             f"mesh (triangles_per_cell, preset) or a smaller incidence")
        if fits:
            return patch
        lit = _lit_um(source, box, through_depth=True)
        for axis in (0, 1):
            if lit[:, axis].min() - surface.period_um < box[0, axis] or lit[:, axis].max() + surface.period_um > box[1, axis]:
                n[axis] += 2


def patch_box_um(patch) -> np.ndarray:
    """The (x, y) box a lattice patch covers everywhere, with its z range: its bounds, less the
    jagged edge of a hexagonal lattice's rows (a/2 in x, a / (2 sqrt 3) in y: the bounds held
    half-cell gaps, where a beam given there missed the patch)."""
    box = np.array(patch.bounds_um, dtype=np.float64)
    if patch.lattice == "hexagonal":
        inset = np.array([0.5, 0.5 / np.sqrt(3.0)]) * patch.period_um
        box[0, :2] += inset
        box[1, :2] -= inset
    return box


def _check_beam(engine: str, flat: bool, surface, cells, source, detector, triangles_per_cell, preset,
                options: dict) -> None:
    """What the engine's run would refuse about the beam, before any work (a sweep: before its
    store): a beam that starts inside the sample (the forward engine's illumination="cell"
    uses no source position), a reciprocal sample that cannot hold it, a polarization that
    the chosen model would ignore."""
    from ..geometry.mesh import PRESETS
    from .reciprocal import check_beam_on_sample
    from .sample import sample_top_um
    from .setup import check_polarization
    check_polarization(engine, source, detector, options.get("polarization", "stokes"))
    if engine == "forward":
        if options.get("illumination", "source") == "source":
            source.check_above(sample_top_um(surface, flat))
    elif flat:
        source.check_above(0.0)                       # (the square grows to hold the beam)
    elif cells is None:
        reciprocal_patch(surface, source, PRESETS.get(preset, triangles_per_cell))
    else:
        check_beam_on_sample(source, patch_box_um(surface.replace(cells=cells)), through_depth=True,
                             fix="a larger patch (cells=)")


def _reciprocal(stack, source, detector, surface, flat, cells, triangles_per_cell, preset, rays, batches,
                seed, variant, engine_options):
    import mitsuba as mi
    from ..geometry import build_mesh, to_mitsuba
    from ..geometry.mesh import PRESETS
    from ..scenes import multilayer_bsdf
    from .reciprocal import check_beam_on_sample, square_for_beam
    lossless = stack.substrate.is_constant() and stack.substrate.k == 0
    bsdf = multilayer_bsdf(stack, transmission=lossless)
    if flat:
        half = square_for_beam(source, 5e3)
        shapes = {"sample": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(half), "bsdf": bsdf}}
    else:
        kw = {"preset": preset} if preset else {"triangles_per_cell": triangles_per_cell}
        s = reciprocal_patch(surface, source, PRESETS.get(preset, triangles_per_cell)) if cells is None else \
            surface.replace(cells=cells)
        check_beam_on_sample(source, patch_box_um(s), through_depth=True, fix="a larger patch (cells=)")
        mesh = build_mesh(s, smooth_normals=preset is None, **kw)
        shapes = {"sample": to_mitsuba(mesh, bsdf=bsdf, name="sample")}
    spp = rays // batches
    return reciprocal_spectrum(shapes, source, detector, spp=spp, batches=batches, variant=variant, seed=seed,
                               components=engine_options.pop("components", True), flat=stack,
                               **engine_options)
