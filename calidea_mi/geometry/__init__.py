"""Geometry of the dimpled shield (paper Sec. V, Fig. 7): the analytic periodic surface, its
triangle meshes, their quality, and the hand-over to Mitsuba.

>>> from calidea_mi.geometry import DimpleLattice, build_mesh, to_mitsuba
>>> surface = DimpleLattice.paper()             # square lattice, a = 133 um, r = 44 um
>>> cell = build_mesh(surface, preset="paper")  # 352 triangles, as in the paper
>>> fine = build_mesh(surface, triangles_per_cell=100_000, smooth_normals=True)

Units: micrometres. Normals point out of the cuticle (+z on the flat part).
"""
from .dimples import LATTICES, DimpleLattice, Location, RayHits, parse_cells
from .mesh import (DIP, FLAT, PRESETS, CellPlan, build_mesh, mesh_info, min_triangles_per_cell,
                   plan_cell)
from .mitsuba_mesh import export_mesh, shape_dict, shape_xml, to_mitsuba
from .quality import GeometricError, TriangleQuality, geometric_error, triangle_quality

__all__ = ["DimpleLattice", "Location", "RayHits", "LATTICES", "parse_cells",
           "build_mesh", "plan_cell", "CellPlan", "PRESETS", "mesh_info",
           "min_triangles_per_cell", "DIP", "FLAT",
           "to_mitsuba", "export_mesh", "shape_dict", "shape_xml",
           "geometric_error", "GeometricError", "triangle_quality", "TriangleQuality"]
