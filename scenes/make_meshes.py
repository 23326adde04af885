"""Regenerate the PLY meshes that the bundled XML scenes load (run from anywhere).

    .venv/bin/python scenes/make_meshes.py            # writes next to this file
    .venv/bin/python scenes/make_meshes.py --check    # only report sizes / triangle counts

The meshes are shipped (each < 2 MB) so that ``mi.load_file("scenes/microscope.xml")`` works from
a fresh clone after ``import calidea_mi``; this script is how they were made, and they are
deterministic (fixed seeds), so rerunning it rewrites identical files.

Meshes (units: micrometres, normals out of the cuticle, +z on the flat part)
-------------------------------------------------------------------------
``dimples_5x5.ply``
    The paper's surface (Sec. V, Fig. 7: square lattice a = 133 um, hemispherical dips
    r = 44 um), 5 x 5 cells centred on the origin (a dip centre), flat between the dips,
    2000 triangles per cell with exact smooth vertex normals (``microscope.xml``,
    ``microscope_lateral45.xml``). With smooth normals the shading error is ~(h / R)^2 / 8
    ~ 1e-3 rad for ~5 um edges on R = 44 um: far below the light's angular size.
``shield_7x5.ply``
    A wider, realistic patch (``shield_patch.xml``): 7 x 5 cells of the same lattice with a
    random corrugation of the flat part (RMS 2.5 um, correlation length 25 um: peak-to-valley
    18.6 um, the paper's "bumpy" flat part, 10-20 um), dip centres jittered by up to 4 um and radii by
    +-2 um, seed 7, 1400 triangles per cell, smooth normals.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:  # a source checkout: import the package beside scenes/
    sys.path.insert(0, str(HERE.parent))

#: file name -> (DimpleLattice.paper() overrides, triangles per cell)
MESHES = {
    "dimples_5x5.ply": (dict(cells=(5, 5)), 2000),
    "shield_7x5.ply": (dict(cells=(7, 5), corrugation_um=2.5, corrugation_length_um=25.0,
                            center_jitter_um=4.0, radius_jitter_um=2.0, seed=7), 1400),
}

#: Size limit of a shipped mesh [bytes].
MAX_BYTES = 2_000_000


def build(name: str):
    """The trimesh of mesh ``name`` (a key of :data:`MESHES`)."""
    from calidea_mi.geometry import DimpleLattice, build_mesh

    fields, tpc = MESHES[name]
    return build_mesh(DimpleLattice.paper(**fields), triangles_per_cell=tpc, smooth_normals=True)


def main(argv=None) -> int:
    from calidea_mi.geometry import export_mesh

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE, help="output folder (default: scenes/)")
    p.add_argument("--check", action="store_true", help="build only, print sizes, write nothing")
    args = p.parse_args(argv)
    status = 0
    for name in MESHES:
        mesh = build(name)
        surface = mesh.metadata["calidea"]["surface"]
        line = f"{name}: {len(mesh.faces)} triangles, {len(mesh.vertices)} vertices; {surface.describe()}"
        if not args.check:
            path = export_mesh(mesh, args.out / name, smooth_normals=True)
            size = path.stat().st_size
            line += f"; {size / 1e6:.2f} MB"
            if size > MAX_BYTES:
                line += f" (over the {MAX_BYTES / 1e6:g} MB limit)"
                status = 1
        print(line)
    return status


if __name__ == "__main__":
    sys.exit(main())
