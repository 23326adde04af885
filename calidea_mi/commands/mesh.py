"""``calidea mesh``: write a triangle mesh of the dimpled shield (PLY or OBJ) for XML scenes.

Examples::

    calidea mesh --preset paper --out cell.ply              # the paper's cell, 352 triangles
    calidea mesh --period-um 133 --radius-um 44 --triangles 100000 --smooth-normals --out f.ply
    calidea mesh --lattice hexagonal --cells 4x4 --jitter-um 5 --corrugation-um 3 --out s.obj
"""
from __future__ import annotations

from . import _common

HELP = "write a triangle mesh (PLY/OBJ) of the dimpled shield: one cell or an NxM tiling"

_PAPER = {"period_um": 133.0, "radius_um": 44.0, "depth_um": None, "lattice": "square",
          "triangles": 352}


def add_arguments(p) -> None:
    """The flags of ``calidea mesh`` (``calidea mesh -h`` lists them)."""
    p.add_argument("--out", required=True, help="output file, .ply (binary) or .obj")
    p.add_argument("--preset", choices=["paper"],
                   help="the paper's cell (Sec. V): square lattice, a = 133 um, hemispheres "
                        "r = 44 um, 352 triangles per cell")
    _common.add_dip_geometry(p)
    p.add_argument("--triangles", metavar="N",
                   help="target triangles per cell (exact when even; default 352)")
    p.add_argument("--cells", default="1x1", metavar="NxM",
                   help="tile N cells along x by M rows along y (default 1x1)")
    p.add_argument("--smooth-normals", action="store_true",
                   help="write the exact vertex normals (sphere in the dips, flat part "
                        "elsewhere); rim vertices are duplicated to keep the crease")
    p.add_argument("--corrugation-um", type=float, default=0.0,
                   help="RMS height [um] of a smooth random corrugation of the flat part "
                        "(default 0)")
    p.add_argument("--corrugation-length-um", type=float, default=25.0,
                   help="correlation length [um] of the corrugation (default 25)")
    p.add_argument("--jitter-um", type=float, default=0.0,
                   help="dip centres displaced uniformly within this radius [um] (default 0)")
    p.add_argument("--radius-jitter-um", type=float, default=0.0,
                   help="dip radii uniform in r +- this [um] (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random realisation")


#: DimpleLattice / build_mesh parameter -> the flag that sets it (for the library's errors)
FLAGS = {**_common.GEOMETRY_FLAGS, "triangles_per_cell": "--triangles", "cells": "--cells",
         "corrugation_um": "--corrugation-um", "corrugation_length_um": "--corrugation-length-um",
         "center_jitter_um": "--jitter-um", "radius_jitter_um": "--radius-jitter-um",
         "seed": "--seed"}


def _cell_count(text: str) -> int:
    """Cells of ``--cells NxM`` (1 where the library will refuse the text)."""
    n, sep, m = str(text).lower().partition("x")
    return int(n) * int(m) if sep and n.isdigit() and m.isdigit() else 1


def _geometry(args) -> tuple[dict, int]:
    given = _common.dip_geometry(args)
    if args.triangles is not None:
        given["triangles"] = args.triangles
    if args.preset == "paper":
        if given:
            flags = ", ".join("--" + k.replace("_", "-") for k in given)
            raise ValueError(f"--preset paper fixes the geometry and resolution; drop {flags}")
        g = dict(_PAPER)
    else:
        g = {**_PAPER, **given}
    triangles = _common.triangles(g.pop("triangles"), cells=_cell_count(args.cells),
                                  lattice=g["lattice"])
    return g, triangles


def run(args) -> int:
    """Run ``calidea mesh`` on the parsed ``args``; returns the exit status."""
    from .. import files
    from ..geometry import DimpleLattice, build_mesh, export_mesh
    from ..geometry.mitsuba_mesh import FORMATS

    out = files.check_outputs({"--out": args.out})["--out"]
    if out.suffix.lower() not in FORMATS:
        raise ValueError(f"--out must end in {' or '.join(FORMATS)}, got {args.out!r}")
    g, triangles = _geometry(args)
    with _common.flag_names(FLAGS):
        surface = DimpleLattice(**g, cells=args.cells, corrugation_um=args.corrugation_um,
                                corrugation_length_um=args.corrugation_length_um,
                                center_jitter_um=args.jitter_um,
                                radius_jitter_um=args.radius_jitter_um, seed=args.seed)
        mesh = build_mesh(surface, triangles_per_cell=triangles, smooth_normals=args.smooth_normals)
    with files.output_lock(out, "--out"):
        export_mesh(mesh, out, name="--out")          # (atomically)
    _report(surface, mesh, out, args.smooth_normals)
    return 0


def _report(surface, mesh, path, smooth_normals: bool) -> None:
    from ..geometry import geometric_error, shape_xml, triangle_quality

    err = geometric_error(mesh)
    q = triangle_quality(mesh)
    per_cell = len(mesh.faces) // surface.n_cells
    print(f"# {surface.describe()}")
    print(f"wrote {path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} triangles "
          f"({per_cell} per cell), bounds {mesh.bounds.round(3).tolist()} um")
    area = f"area {err.area_um2:.6g} um^2"
    if err.area_rel_error == err.area_rel_error:  # not NaN
        area += f" (exact {surface.surface_area_um2:.6g}, rel. error {err.area_rel_error:.2e})"
    print(f"{area}; max distance to the spheres {err.max_distance_um:.3g} um, max face-normal "
          f"error {err.max_normal_error_deg:.3g} deg; min angle {q.min_angle_deg:.1f} deg")
    print("Mitsuba XML:\n" + shape_xml(path, smooth_normals=smooth_normals))
