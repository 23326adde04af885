"""What the forward engine measures: specular multilayer surfaces in a Mitsuba scene, optionally
one cell of an infinite periodic lattice (rays wrap across the cell's sides)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..optics import Stack

__all__ = ["PeriodicCell", "ForwardSample"]


@dataclass(frozen=True)
class PeriodicCell:
    """A centrally symmetric cell (a rectangle patch, a hexagonal Wigner-Seitz cell) in the
    xy-plane: ``polygon_um`` (N, 2), counter-clockwise. A ray leaving through edge e re-enters
    through the opposite edge, shifted by ``2 (h_e - n_e . c) n_e`` (n_e: outward normal, h_e:
    the edge's offset, c: the centroid)."""

    polygon_um: np.ndarray

    def __post_init__(self):
        p = np.asarray(self.polygon_um, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
            raise ValueError(f"polygon_um must be (N >= 3, 2), got shape {p.shape}")
        object.__setattr__(self, "polygon_um", p)

    def edges(self):
        """(normals (N, 2), offsets h (N,), translations (N, 2))."""
        p = self.polygon_um
        q = np.roll(p, -1, axis=0)
        t = q - p
        n = np.stack([t[:, 1], -t[:, 0]], axis=1)            # outward for counter-clockwise order
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        h = np.einsum("ij,ij->i", n, p)
        c = p.mean(axis=0)
        depth = h - n @ c
        if np.any(depth <= 0):
            raise ValueError("the cell polygon must be convex and counter-clockwise")
        return n, h, 2 * depth[:, None] * n

    def contains(self, xy) -> np.ndarray:
        n, h, _ = self.edges()
        return np.all(np.asarray(xy) @ n.T <= h[None, :] + 1e-9, axis=-1)

    @property
    def area_um2(self) -> float:
        x, y = self.polygon_um.T
        return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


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
    """

    scene: object
    stacks: list
    z_top_um: float
    z_bottom_um: float
    cell: PeriodicCell | None = None
    normals: str = "geometric"
    description: str = ""
    meta: dict = field(default_factory=dict)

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
    def flat(cls, stack: Stack, size_um: float = 1.0e4) -> "ForwardSample":
        """A flat square sample of side ``size_um`` at z = 0."""
        import mitsuba as mi
        _require_jit(mi)
        scene = mi.load_dict({"type": "scene", "sample": {
            "type": "rectangle", "to_world": mi.ScalarTransform4f().scale(0.5 * size_um)}})
        return cls(scene, [stack], z_top_um=1.0, z_bottom_um=-1.0, description=f"flat {size_um:g} um")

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
            kwargs["triangles_per_cell"] = triangles_per_cell or 20000
        mesh = build_mesh(surface, **kwargs)
        shape = to_mitsuba(mesh, name="sample")
        scene = mi.load_dict({"type": "scene", "sample": shape})
        zmin, zmax = float(mesh.bounds[0][2]), float(mesh.bounds[1][2])
        margin = 1e-3 * max(1.0, zmax - zmin)
        cell = None
        if periodic:
            if surface.n_cells == 1:
                cell = PeriodicCell(np.asarray(surface.cell_polygon_um)[:, :2])
            elif surface.lattice == "square":
                (x0, y0), (x1, y1) = mesh.bounds[0][:2], mesh.bounds[1][:2]
                cell = PeriodicCell(np.array([[x1, y0], [x1, y1], [x0, y1], [x0, y0]]))
            else:
                raise ValueError("a periodic hexagonal patch of several cells has a zigzag outline: use one "
                                 "cell (cells=(1, 1)) or a finite tiling (periodic=False)")
        return cls(scene, [stack], z_top_um=zmax + margin, z_bottom_um=zmin - margin, cell=cell,
                   normals=normals or ("shading" if smooth_normals else "geometric"),
                   description=f"{len(mesh.faces)} triangles, {surface.n_cells} cell(s)"
                               + (", periodic" if cell else ", finite"),
                   meta={"triangles": int(len(mesh.faces))})


def _require_jit(mi):
    v = mi.variant()
    if v is None or v.startswith("scalar"):
        from .._llvm import check_llvm
        check_llvm(strict=True)
        mi.set_variant("llvm_ad_rgb")
