"""Regenerate the shield meshes of ``shield.xml`` (run from anywhere).

    .venv/bin/python scenes/make_shield.py            # the meshes, next to this file
    .venv/bin/python scenes/make_shield.py --table    # also the BRDF table (~15 s on 2 cores)

The insect's shield (scutellum) at the macro scale: an elongated dome, a half ellipsoid of
semi-axes 4 x 2.5 mm and height 1.5 mm (units: mm), with smooth vertex normals, cut into two
meshes: ``shield_dome.ply`` (the iridescent cuticle, the ``dimpled_multilayer`` material) and
``shield_bands.ply`` (three black bands across the long axis, as the dark markings across the
insect's iridescent areas in the paper's Fig. 1). Deterministic: rerunning rewrites identical files.

``shield_brdf.nc``: the coarse BRDF table of the paper's lattice and 12-layer stack that the
scene's ``dimpled_multilayer`` reads, from the forward engine (``calidea_mi.multiscale``):
incidence 0-80 deg every 10 deg x azimuths 0, 22.5, 45 deg, 5 x 10 deg outgoing bins, 2^16 rays
per incidence, 10-nm bins then averaged in pairs to 20-nm bins (a file under 3 MB).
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
BANDS_MM = ((-2.9, -2.3), (-1.3, -0.8), (1.5, 2.1))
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


def rebin_wavelengths(ds, factor: int = 2):
    """Average ``factor`` consecutive (equal-width) wavelength bins: bin means stay bin means,
    standard errors combine in quadrature."""
    n = ds.sizes["wavelength_nm"] // factor * factor
    edges = ds["wavelength_edge_nm"].values[: n + 1][::factor]
    ds = ds.isel(wavelength_nm=slice(0, n)).drop_dims("wavelength_edge_nm")
    out = ds.coarsen(wavelength_nm=factor).mean()
    for v in ("brdf_stderr", "albedo_stderr"):
        out[v] = np.sqrt((ds[v].astype(np.float64) ** 2).coarsen(wavelength_nm=factor).sum()) / factor
    out["brdf"] = out["brdf"].astype(np.float32)
    out["brdf_stderr"] = out["brdf_stderr"].astype(np.float32)
    out = out.assign_coords(wavelength_edge_nm=edges)
    out.attrs = dict(ds.attrs, wavelength_rebinned=factor)
    return out


def build_table(path):
    """The scene's BRDF table (see the module docstring) written to ``path``."""
    from calidea_mi.multiscale.table import brdf_table, write_brdf
    ds = brdf_table(np.arange(0.0, 81.0, 10.0), (0.0, 22.5, 45.0), rays=2 ** 16, batches=4, seed=0, workers=2,
                    theta_step_deg=5.0, phi_step_deg=10.0, bin_width_nm=10.0, triangles_per_cell=2000)
    drop = [v for v in ds.data_vars if v not in ("brdf", "brdf_stderr", "delta_weight", "albedo",
                                                 "albedo_stderr", "flat_share")]
    write_brdf(rebin_wavelengths(ds.drop_vars(drop)), path, overwrite=True)


def main() -> int:
    import trimesh
    from calidea_mi.geometry import export_mesh
    v, n, f = dome()
    band = split_bands(v, f)
    for name, faces in (("shield_dome.ply", f[~band]), ("shield_bands.ply", f[band])):
        mesh = trimesh.Trimesh(v, faces, vertex_normals=n, process=False)
        path = export_mesh(mesh, HERE / name, smooth_normals=True)
        print(f"{name}: {len(faces)} triangles, {path.stat().st_size / 1e6:.2f} MB")
    if "--table" in sys.argv[1:]:
        build_table(HERE / "shield_brdf.nc")
        print(f"shield_brdf.nc: {(HERE / 'shield_brdf.nc').stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
