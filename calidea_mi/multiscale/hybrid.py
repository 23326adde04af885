"""The dips' BRDF where light comes back out of a lossless substrate (the paper's own chitin),
as the sum of two disjoint parts (``BrdfSetup(method="hybrid")``):

- the light that stays in the air (reflections inside one dip): the closed form of
  :mod:`~calidea_mi.multiscale.analytic`, without noise;
- the light that went through the substrate (into it through a wall, back out through a
  neighbour's wall or the ground): the forward engine on the mesh with ``paths="substrate"``.

Every detected path either has a refraction among its hits or not, so the two parts add up to
the whole lobe (the engine's own two parts of one run add up to its ``paths="all"`` exactly).
At the paper's 15 deg, the substrate light is 2 % of the lobe's albedo, 65 % of it beyond
70 deg: the Monte Carlo's noise is left only where that light is.

That light starts from a small part of the cell (at 15 deg: rings of the opening that send
their reflections into the wall at the angles that reach a neighbour, ~3 % of it). A pilot run
of ``PILOT_RAYS`` uniform entry points counts, on a ``PILOT_GRID`` x ``PILOT_GRID`` grid over
the cell, where the substrate paths' source rays entered; the measurement then draws its entry
points from that density mixed with a ``UNIFORM_SHARE`` of the uniform one (every entry point
keeps a chance, so the estimate stays unbiased whatever the pilot missed), each ray weighted
by uniform / density (:class:`~calidea_mi.spectrometer.rays.EntryDensity`). The pilot is seeded
apart from the batches, which stay independent: the standard error over them is honest.

The error bar of a bin is the closed form's (an estimate of its quadrature error) and the
Monte Carlo's standard error added in quadrature. The air part is measured on exact spherical
caps, the substrate part on the engine's mesh (20 000 triangles, interpolated normals: its
r* t T paths' albedo 3.687e-4 against 3.688e-4 traced on exact spheres). Both parts stop at
``max_bounces`` (default :data:`~calidea_mi.multiscale.brdf.MAX_BOUNCES`, 32; a refraction
counts as one). At 16 the paths cut carried 1.3e-4 of the power at 380-400 nm, more than the
albedo's error bars (the forward engine checks the cut rays against them); 24 cuts
2.1e-5, 32 3e-6.
"""
from __future__ import annotations

import time
import warnings

import numpy as np

__all__ = ["hybrid_brdf", "check_hybrid", "substrate_entry_density", "PILOT_RAYS", "PILOT_GRID",
           "UNIFORM_SHARE"]

#: uniform entry points of the pilot run that finds where the substrate light starts (at most;
#: no more than the measurement's own rays)
PILOT_RAYS = 2 ** 17
#: cells per side of the entry density over the cell's parallelogram (4.2 um at the paper's 133)
PILOT_GRID = 32
#: share of the entry points drawn uniformly over the cell (the rest where the pilot saw them)
UNIFORM_SHARE = 0.1
#: the coarsest mesh whose substrate light goes with the exact spheres' air light (the paper's
#: lattice: its flat share 7.5e-4 above the sphere's; 20000 triangles: 8e-5; 20: 0.034)
MIN_TRIANGLES = 2000
#: fewer substrate paths than this seen by the pilot: the substrate part's error bars are
#: unreliable (a bin's few hits can all fall in one batch, or none at all), and it says so
MIN_PILOT_PATHS = 100
#: engine options the hybrid sets itself
_FIXED = ("paths", "entry_density")


def check_hybrid(setup, options: dict, batches: int, incidences_deg=()) -> int:
    """Refuse, before any work, what the hybrid cannot measure at ``incidences_deg`` (the
    closed form's own limits; a substrate that sends no light back: then it is
    ``method="analytic"``); returns max_bounces (both parts follow paths up to it)."""
    from .analytic import check_analytic
    from .brdf import _check_engine_options, check_memory
    if "transmission" in options:
        raise ValueError(f"method='hybrid' follows the transmitted light itself (the substrate's light is its "
                         f"Monte Carlo part): leave transmission unset, got {options['transmission']!r} (calidea "
                         f"brdf: no --no-transmission); without that light, method='analytic' measures the rest")
    if "wavelengths_per_bin" in options:
        raise ValueError(f"method='hybrid' bins its closed-form and Monte Carlo parts alike (nodes_per_bin of the "
                         f"bins): leave wavelengths_per_bin unset, got {options['wavelengths_per_bin']!r}")
    fixed = [k for k in options if k in _FIXED]
    if fixed:
        raise TypeError(f"method='hybrid' sets {fixed[0]} itself (the substrate's light is its Monte Carlo part), "
                        f"got {fixed[0]}={options[fixed[0]]!r}")
    from ..spectrometer.forward import _refuse_weak, substrate_kind
    from ..spectrometer.sample import substrate_path_um
    sub = setup.stack.substrate
    path = None if setup.flat else substrate_path_um(setup.surface)
    kind = substrate_kind(sub, setup.spectral_bins(), path)
    if not setup.flat and kind == "weak":
        _refuse_weak(sub, setup.spectral_bins(), path)
    if not setup.flat and kind == "dispersive":
        raise ValueError(f"method='hybrid' follows the light that comes back out of a lossless substrate of constant "
                         f"index (one refraction direction per path); this stack's substrate {sub.name} is "
                         f"dispersive: give it a constant index (at 550 nm it is {np.real(sub.nk(550.0)):.4f}), or "
                         f"leave that light out with method='analytic' and transmission=False")
    if setup.flat or kind == "absorbing":
        what = "the flat stack sends none back" if setup.flat else f"this stack's substrate {sub.name} absorbs it"
        raise ValueError(f"method='hybrid' adds the light that comes back out of a lossless substrate; {what}: "
                         f"use method='analytic'")
    if setup.preset is None and setup.triangles_per_cell < MIN_TRIANGLES:
        raise ValueError(f"method='hybrid' adds a mesh's substrate light to exact spheres' air light: "
                         f"triangles_per_cell must be >= {MIN_TRIANGLES} (a coarser rim's flat share is off the "
                         f"sphere's), got {setup.triangles_per_cell}")
    _check_engine_options(options)
    closed = {k: v for k, v in options.items() if k == "max_bounces"}
    max_bounces = check_analytic(setup, dict(closed, transmission=False), method="hybrid",
                                 incidences_deg=incidences_deg)
    check_memory(setup, batches)
    return max_bounces


def _uv(rays, cell) -> np.ndarray:
    """Entry points (N, 2) of source rays in the lattice coordinates of the cell's primitive
    parallelogram, [0, 1)^2 (the sampler's own coordinates, before the wrap into the cell)."""
    a = np.asarray(cell.lattice_vectors_um, dtype=np.float64)
    xy = rays.origins_um[:, :2] - np.asarray(cell.center_um, dtype=np.float64)    # (mod 1: the wrap drops out)
    return np.mod(np.linalg.solve(a.T, xy.T).T + 0.5, 1.0)


def substrate_entry_density(engine, seed: int, rays: int = PILOT_RAYS, grid: int = PILOT_GRID,
                            uniform_share: float = UNIFORM_SHARE) -> tuple:
    """(the entry density (grid, grid) over the cell's parallelogram for ``engine``'s substrate
    paths, the source rays whose substrate paths were detected): where the detected substrate
    paths of ``rays`` uniform source rays entered (counted per source ray, once), mixed with
    ``uniform_share`` of the uniform density; uniform where the pilot saw no such path. Values
    average to 1. (Weighting each path by 1 / the pilot's paths into its outgoing bin, to even
    out the bins, measured no better: the worst bin's error bar at 15 and 45 deg went from 3.9
    and 14 % to 4.6 and 15 %; nor did a 4x larger pilot: 3.6 % at 15 deg.)"""
    import drjit as dr

    from ..spectrometer.rays import SourceSampler
    from ..spectrometer.tree import only_paths
    sampler = SourceSampler(engine.source, engine.sample, "cell", seed)
    counts = np.zeros((grid, grid))
    for start in range(0, rays, engine.chunk_rays):
        chunk = sampler.next(min(engine.chunk_rays, rays - start))
        tree = only_paths(engine.mi, engine.tracer.trace(chunk), "substrate", engine.max_bounces + 1)
        if not len(tree.leaves):
            continue
        roots = np.unique(np.asarray(tree.leaves.root, dtype=np.int64))
        cell = np.minimum((_uv(chunk.subset(roots), engine.sample.cell) * grid).astype(np.int64), grid - 1)
        np.add.at(counts, (cell[:, 0], cell[:, 1]), 1.0)
        dr.eval()
    seen = int(counts.sum())
    if seen == 0:
        return np.ones((grid, grid)), 0
    return (1.0 - uniform_share) * counts / counts.mean() + uniform_share, seen


def hybrid_brdf(theta_i_deg, phi_i_deg, rays, batches, seed, setup, components: bool, progress: bool,
                options: dict):
    """One incidence of the BRDF file (the layout of :func:`~calidea_mi.multiscale.brdf.brdf`):
    the closed form's air lobe plus the forward engine's substrate lobe (module docstring)."""
    from ..spectrometer.forward import AccuracyWarning, bin_mean_reflectance
    from ..spectrometer.rays import EntryDensity
    from ..variants import require_jit_variant, use_variant
    from .analytic import _lobe, nominal_flat_share
    from .brdf import (COMPONENTS, _ledger_attrs, check_paths, engine_for, floor_by_paths, lobes_of_run, one_incidence,
                       paths_of_run)
    t0 = time.perf_counter()
    max_bounces = check_hybrid(setup, options, batches, (theta_i_deg,))
    pilot = min(PILOT_RAYS, rays // batches * batches)
    parts, err, per_axis = _lobe(setup, float(theta_i_deg), float(phi_i_deg), max_bounces)
    psa = setup.directions.projected_solid_angle()
    closed_floor = float(np.max(err.sum(axis=0) * psa))         # the closed form's largest error bar [power]
    closed_err = (err.sum(axis=0) * psa).sum(axis=(1, 2))        # ... and its albedo's, per wavelength
    with use_variant(require_jit_variant()):
        engine, _, triangles = engine_for(theta_i_deg, phi_i_deg, setup, dict(options, paths="substrate"), progress)
        density, seen = substrate_entry_density(engine, seed=seed * 1000003 + 999_983, rays=pilot,
                                                uniform_share=UNIFORM_SHARE)
        if seen < MIN_PILOT_PATHS:
            warnings.warn(f"method='hybrid': of the pilot's {pilot} rays, {seen} only brought back substrate "
                          f"light: the substrate part's error bars are unreliable with rays {rays} (a bin's few "
                          f"hits can all fall in one batch or none); use more rays", AccuracyWarning, stacklevel=3)
        engine.entry_density = EntryDensity(density)
        run = engine.run_binned(rays, batches, seed, progress=progress, error_floor=closed_floor,
                                albedo_floor=closed_err)
    mc, mc_albedo_stderr = lobes_of_run(run, setup, components)
    paths, effective = paths_of_run(run, setup)
    mc = floor_by_paths(mc, effective)
    f = parts.sum(axis=0) + mc["brdf"][0]
    f_err = np.hypot(err.sum(axis=0), mc["brdf"][1])
    few = check_paths(f, mc["brdf"][0], effective, setup.directions, theta_i_deg, phi_i_deg, run.rays)
    lobes = {"brdf": (f, f_err)}
    if components:
        lobes.update({f"brdf_{name}": (parts[c] + mc[f"brdf_{name}"][0], np.hypot(err[c], mc[f"brdf_{name}"][1]))
                      for c, name in enumerate(COMPONENTS)})
    share = nominal_flat_share(setup)
    R_bins = bin_mean_reflectance(setup.stack, setup.spectral_bins(), theta_i_deg)
    ds = one_incidence(setup, theta_i_deg, phi_i_deg, lobes, share * R_bins, share,
                       np.hypot(closed_err, mc_albedo_stderr), options, paths=paths)
    ds.attrs.update(max_per_axis=int(per_axis), max_bounces=int(max_bounces), triangles_per_cell=triangles,
                    rays_per_incidence=int(run.rays), pilot_rays=int(pilot), seed=int(seed), few_path_bins=few,
                    wall_s=round(time.perf_counter() - t0, 3), **_ledger_attrs(run))
    return ds
