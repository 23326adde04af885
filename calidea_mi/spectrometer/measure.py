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

__all__ = ["measure", "check_inputs", "ENGINES"]

ENGINES = ("forward", "reciprocal")


def measure(incidence_deg: float | None = None, *, engine: str = "forward", rays: int = 2 ** 20, batches: int = 8,
            seed: int = 0, flat: bool = False, surface=None, stack: Stack | None = None,
            triangles_per_cell: int = 20000, preset: str | None = None, cells=None,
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
        for a finite patch); reciprocal: a finite patch (default 7 x 7 cells, which contains
        the paper's 200-um beam).
    triangles_per_cell, preset : mesh resolution (``preset="paper"``: 352 triangles).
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
                 triangles_per_cell: int = 20000, preset: str | None = None, cells=None,
                 bin_width_nm: float | None = None, polarization: str = "stokes", progress: bool = False,
                 source: Source | None = None, detector: Detector | None = None, on_batch=None,
                 **engine_options) -> dict:
    """:func:`measure`'s arguments checked and completed, before any work (no mesh, no JIT): a
    dict of them (``variant`` added for the reciprocal engine); a sweep checks its settings so
    before it makes a store."""
    from ..geometry import DimpleLattice
    from ..geometry.mesh import PRESETS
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
    triangles_per_cell = whole_number("triangles_per_cell", triangles_per_cell, 1)
    if preset is not None:
        one_of("preset", preset, sorted(PRESETS))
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
    surface = DimpleLattice.paper() if surface is None else surface
    return dict(out, engine=engine, rays=rays, batches=batches, seed=seed, flat=flat, surface=surface, stack=stack,
                triangles_per_cell=triangles_per_cell, preset=preset, cells=cells, polarization=polarization,
                progress=progress, source=source, detector=detector, on_batch=on_batch,
                engine_options=engine_options)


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


def _reciprocal(stack, source, detector, surface, flat, cells, triangles_per_cell, preset, rays, batches,
                seed, variant, engine_options):
    import mitsuba as mi
    from ..geometry import build_mesh, to_mitsuba
    from ..scenes import multilayer_bsdf
    lossless = stack.substrate.is_constant() and stack.substrate.k == 0
    bsdf = multilayer_bsdf(stack, transmission=lossless)
    if flat:
        shapes = {"sample": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(5e3), "bsdf": bsdf}}
    else:
        s = surface.replace(cells=(7, 7) if cells is None else cells)
        kw = {"preset": preset} if preset else {"triangles_per_cell": triangles_per_cell}
        mesh = build_mesh(s, smooth_normals=preset is None, **kw)
        shapes = {"sample": to_mitsuba(mesh, bsdf=bsdf, name="sample")}
    spp = rays // batches
    return reciprocal_spectrum(shapes, source, detector, spp=spp, batches=batches, variant=variant, seed=seed,
                               components=engine_options.pop("components", True), flat=stack,
                               **engine_options)
