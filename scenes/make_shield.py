"""Regenerate the shield meshes of ``shield.xml`` (run from anywhere).

    .venv/bin/python scenes/make_shield.py            # writes next to this file

The insect's shield (scutellum) at the macro scale: an elongated dome, a half ellipsoid of
semi-axes 4 x 2.5 mm and height 1.5 mm (units: mm), with smooth vertex normals, cut into two
meshes: ``shield_dome.ply`` (the iridescent cuticle, the ``dimpled_multilayer`` material) and
``shield_bands.ply`` (three black bands across the long axis, as the dark markings across the
insect's iridescent areas in the paper's Fig. 1). Deterministic: rerunning rewrites identical files.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

#: semi-axes (x, y) and height [mm]
A_MM, B_MM, H_MM = 4.0, 2.5, 1.5
#: black bands: x ranges [mm] across the long axis
BANDS_MM = ((-2.4, -1.8), (-0.3, 0.3), (1.8, 2.4))
#: rings (in r) and segments (in azimuth) of the grid
RINGS, SEGMENTS = 48, 128


def dome():
    """(vertices, normals, faces) of the half ellipsoid, a polar grid in elliptic coordinates."""
    r = np.sin(0.5 * np.pi * np.linspace(0.0, 1.0, RINGS + 1)[1:]) * 0.995     # denser at the rim
    psi = np.linspace(0.0, 2 * np.pi, SEGMENTS, endpoint=False)
    R, P = np.meshgrid(r, psi, indexing="ij")
    x, y = A_MM * R * np.cos(P), B_MM * R * np.sin(P)
    z = H_MM * np.sqrt(1.0 - R ** 2)
    v = np.concatenate([[[0.0, 0.0, H_MM]], np.stack([x, y, z], -1).reshape(-1, 3)])
    n = v / np.array([A_MM ** 2, B_MM ** 2, H_MM ** 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    idx = 1 + np.arange(RINGS * SEGMENTS).reshape(RINGS, SEGMENTS)
    nxt = np.roll(idx, -1, axis=1)
    fan = np.stack([np.zeros(SEGMENTS, int), idx[0], nxt[0]], -1)
    quads_a = np.stack([idx[:-1], idx[1:], nxt[1:]], -1).reshape(-1, 3)
    quads_b = np.stack([idx[:-1], nxt[1:], nxt[:-1]], -1).reshape(-1, 3)
    return v, n, np.concatenate([fan, quads_a, quads_b])


def split_bands(v, f):
    """Face mask: True for faces whose centroid lies in a black band."""
    cx = v[f].mean(axis=1)[:, 0]
    return np.any([(cx >= lo) & (cx <= hi) for lo, hi in BANDS_MM], axis=0)


def main() -> int:
    import trimesh
    from calidea_mi.geometry import export_mesh
    v, n, f = dome()
    band = split_bands(v, f)
    for name, faces in (("shield_dome.ply", f[~band]), ("shield_bands.ply", f[band])):
        mesh = trimesh.Trimesh(v, faces, vertex_normals=n, process=False)
        path = export_mesh(mesh, HERE / name, smooth_normals=True)
        print(f"{name}: {len(faces)} triangles, {path.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
