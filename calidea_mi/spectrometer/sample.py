"""What the forward engine measures: specular multilayer surfaces in a Mitsuba scene, optionally
one cell of an infinite periodic lattice (rays wrap across the cell's sides, see
:mod:`calidea_mi.geometry.periodic`)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.periodic import PeriodicCell
from ..optics import Stack
from ..validate import finite_number

__all__ = ["PeriodicCell", "ForwardSample"]  # PeriodicCell re-exported from geometry.periodic


@dataclass
class ForwardSample:
    """Specular surfaces to trace, each with its multilayer.

    Attributes
    ----------
    scene : mi.Scene
        Mitsuba scene of the sample shapes only (no emitters or sensors needed).
    stacks : list of Stack
        The multilayer of each shape, in ``scene.shapes()`` order (one stack: all shapes).
    z_top_um, z_bottom_um : float
        Above ``z_top_um`` a ray going up is free (it can only meet the detector); below
        ``z_bottom_um`` a ray going down is lost in the substrate.
    cell : PeriodicCell or None
        Infinite lattice of this cell (rays wrap), or None for a finite sample.
    normals : {"geometric", "shading"}
        Reflect on the triangles' own normals (the paper's facets) or on interpolated vertex
        normals (for meshes built with exact smooth normals).
    flat_dips_um : (K, 3) array or None
        Where the sample is flat ground at z = 0 with normal +z: everywhere in the cell outside
        these dip disks (x, y, radius) [um] (an empty array: everywhere); None if unknown.
        Lets the engine treat the flat part exactly (:mod:`.flat_part`).
    is_flat : bool
        The sample is one plane (:meth:`flat`): light refracted into its substrate never comes
        back out.
    substrate_path_um : float or None
        The shortest path through the substrate on which refracted light could come back out
        (a lattice's gap between neighbouring dips), which an absorbing substrate must absorb
        it over to count as losing it; None: unknown (not checked).
    """

    scene: object
    stacks: list
    z_top_um: float
    z_bottom_um: float
    cell: PeriodicCell | None = None
    normals: str = "geometric"
    description: str = ""
    meta: dict = field(default_factory=dict)
    flat_dips_um: object = None
    is_flat: bool = False
    substrate_path_um: float | None = None

    def __post_init__(self):
        if self.normals not in ("geometric", "shading"):
            raise ValueError(f"normals must be 'geometric' or 'shading', got {self.normals!r}")
        if isinstance(self.stacks, Stack):
            self.stacks = [self.stacks]
        if not self.stacks or not all(isinstance(s, Stack) for s in self.stacks):
            raise TypeError("stacks must be a Stack or a non-empty list of Stack")
        if not self.z_top_um > self.z_bottom_um:
            raise ValueError(f"z_top_um must be > z_bottom_um, got {self.z_top_um} <= {self.z_bottom_um}")

    # ------------------------------------------------------------------ builders
    @classmethod
    def flat(cls, stack: Stack, size_um: float | None = None) -> "ForwardSample":
        """A flat sample at z = 0: infinite by default (one periodic 100-um cell: every ray of
        any beam meets it), or a finite square of side ``size_um``."""
        import mitsuba as mi
        _require_jit(mi)
        side = 100.0 if size_um is None else finite_number("size_um", size_um, 0.0, strict_min=True)
        scene = mi.load_dict({"type": "scene", "sample": {
            "type": "rectangle", "to_world": mi.ScalarTransform4f().scale(0.5 * side)}})
        cell = None if size_um is not None else PeriodicCell.rectangle(-0.5 * side, -0.5 * side, 0.5 * side, 0.5 * side)
        return cls(scene, [stack], z_top_um=FLAT_TOP_UM, z_bottom_um=-FLAT_TOP_UM, cell=cell,
                   description="flat, infinite" if cell else f"flat {side:g} um square",
                   flat_dips_um=np.zeros((0, 3)) if cell else None, is_flat=True)

    @classmethod
    def from_lattice(cls, surface, stack: Stack, triangles_per_cell: int | None = None, preset: str | None = None,
                     periodic: bool = True, smooth_normals: bool = False, normals: str | None = None) -> "ForwardSample":
        """A dimple lattice (``calidea_mi.geometry.DimpleLattice``, its ``cells`` patch) as a
        mesh: ``periodic`` repeats the patch without end (rays wrap across its sides); otherwise
        the patch is a finite sample."""
        import mitsuba as mi
        from ..geometry import build_mesh, to_mitsuba
        _require_jit(mi)
        kwargs = {"smooth_normals": smooth_normals}
        if preset is not None:
            kwargs["preset"] = preset
        else:
            from ..geometry.mesh import MEASURE_TRIANGLES_PER_CELL
            kwargs["triangles_per_cell"] = triangles_per_cell or MEASURE_TRIANGLES_PER_CELL
        mesh = build_mesh(surface, **kwargs)
        shape = to_mitsuba(mesh, name="sample")
        scene = mi.load_dict({"type": "scene", "sample": shape})
        zmin, zmax = float(mesh.bounds[0][2]), float(mesh.bounds[1][2])
        cell = surface.periodic_cell() if periodic else None
        return cls(scene, [stack], z_top_um=zmax + _margin(zmin, zmax), z_bottom_um=zmin - _margin(zmin, zmax), cell=cell,
                   normals=normals or ("shading" if smooth_normals else "geometric"),
                   description=f"{len(mesh.faces)} triangles, {surface.n_cells} cell(s)"
                               + (", periodic" if cell else ", finite"),
                   meta={"triangles": int(len(mesh.faces))}, substrate_path_um=substrate_path_um(surface),
                   flat_dips_um=(np.column_stack([surface.dip_centers_um, surface.dip_radii_um])
                                 if cell is not None and surface.corrugation_um == 0 else None))


#: the flat sample's top [um]: rays start above it
FLAT_TOP_UM = 1.0


def _margin(zmin: float, zmax: float) -> float:
    """How far above a mesh's top (and below its bottom) a sample's rays start and end [um]."""
    return 1e-3 * max(1.0, zmax - zmin)


def substrate_path_um(surface) -> float:
    """The shortest path [um] through a dip lattice's substrate between two dips: twice the
    narrowest rim-to-cell-edge clearance (the walls curve apart below the ground)."""
    return 2.0 * float(np.min(surface.dip_clearances_um))


def sample_top_um(surface, flat: bool) -> float:
    """The z [um] above which a sample's source rays start, before it is built: the flat
    sample's, or the lattice's rigorous top (its mesh lies below) with the mesh's margin."""
    if flat:
        return FLAT_TOP_UM
    (_, _, zmin), (_, _, zmax) = surface.bounds_um
    return float(zmax) + _margin(float(zmin), float(zmax))


def _require_jit(mi):
    """The sample's Mitsuba scene needs a JIT variant: keep the caller's if it is one, else set
    the default (LLVM-checked by :mod:`calidea_mi.variants`); the scene lives in that variant."""
    from ..variants import require_jit_variant
    variant = require_jit_variant()
    if mi.variant() != variant:
        mi.set_variant(variant)
