"""How far a dimple mesh is from its analytic surface, and how well shaped its triangles are.

For a triangle whose vertices lie on a sphere of radius R, everything follows from its
circumradius rho (in its own plane): the plane's normal points at the sphere's centre through the
circumcentre, so

* the largest distance to the sphere is ``R - sqrt(R^2 - g)``, with ``g = rho^2`` when the
  circumcentre lies in the triangle (non-obtuse) and ``g = (longest edge / 2)^2`` otherwise;
* the largest angle between the face normal and the sphere's normal is ``asin(rho / R)``,
  reached at the vertices.

Both are exact, and fall as h^2 and h (h the edge length) -- i.e. as 1/N and 1/sqrt(N) with N
triangles. Interpolated exact vertex normals (``smooth_normals=True``) are exact on a sphere:
the sphere's normal (C - p)/R is linear in p, so the barycentric blend of the vertex normals at
a point of the triangle is the true normal at its radial projection (checked by sampling).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import trimesh

from .mesh import DIP, mesh_info


class GeometricError(NamedTuple):
    """Deviation of a mesh from its analytic surface (flat part and dips)."""
    max_distance_um: float        #: largest distance from the dips' triangles (and the flat
    #: part's circular segments along the rims) to the spheres [um]
    max_normal_error_deg: float   #: largest face-normal vs true-normal angle, dips [deg]
    max_smooth_normal_error_deg: float  #: same for interpolated vertex normals (NaN if none)
    max_flat_height_error_um: float  #: largest |z - height(x, y)| on the flat part, sampled
    #: at vertices, edge midpoints and centroids [um] (0 without corrugation)
    area_um2: float               #: the mesh's area [um^2]
    area_rel_error: float         #: (mesh area - exact) / exact (NaN with corrugation)


class TriangleQuality(NamedTuple):
    min_angle_deg: float
    max_angle_deg: float
    min_area_um2: float
    max_aspect: float  #: longest edge / shortest altitude * sqrt(3)/2 (1 for equilateral)


def triangle_quality(mesh: trimesh.Trimesh, faces=None) -> TriangleQuality:
    """Angles, areas and aspect ratios of the (selected) triangles."""
    v = mesh.vertices[mesh.faces if faces is None else mesh.faces[faces]]
    e = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], axis=1)
    length = np.linalg.norm(e, axis=2)
    area = 0.5 * np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    cos = np.stack([np.sum(-e[:, 2] * e[:, 0], 1) / (length[:, 2] * length[:, 0]),
                    np.sum(-e[:, 0] * e[:, 1], 1) / (length[:, 0] * length[:, 1]),
                    np.sum(-e[:, 1] * e[:, 2], 1) / (length[:, 1] * length[:, 2])], axis=1)
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    lmax = length.max(1)
    aspect = lmax / (2 * area / lmax) * (np.sqrt(3) / 2)
    return TriangleQuality(float(ang.min()), float(ang.max()), float(area.min()),
                           float(aspect.max()))


def _circumradius_and_g(v):
    a = np.linalg.norm(v[:, 1] - v[:, 2], axis=1)
    b = np.linalg.norm(v[:, 2] - v[:, 0], axis=1)
    c = np.linalg.norm(v[:, 0] - v[:, 1], axis=1)
    area2 = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)  # 2 area
    rho = a * b * c / (2 * area2)
    s = np.sort(np.stack([a, b, c], 1), axis=1)
    obtuse = s[:, 2] ** 2 > s[:, 0] ** 2 + s[:, 1] ** 2
    g = np.where(obtuse, (s[:, 2] / 2) ** 2, rho * rho)
    return rho, g


def geometric_error(mesh: trimesh.Trimesh) -> GeometricError:
    """Exact deviation of a :func:`~calidea_mi.geometry.build_mesh` mesh from its surface."""
    info = mesh_info(mesh)
    surface = info["surface"]
    part, cell = info["face_part"], info["face_cell"]
    dip = part == DIP
    v = mesh.vertices[mesh.faces[dip]]
    R = surface.dip_sphere_radii_um[cell[dip]]
    rho, g = _circumradius_and_g(v)
    dist = R - np.sqrt(np.maximum(R * R - g, 0.0))
    nerr = np.degrees(np.arcsin(np.minimum(rho / R, 1.0)))

    smooth = np.nan
    if info["smooth_normals"]:
        n = mesh.vertex_normals[mesh.faces[dip]]
        C = surface.dip_sphere_centers_um[cell[dip]]
        bary = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1],
                         [4, 1, 1], [1, 4, 1], [1, 1, 4]], float)
        bary /= bary.sum(1, keepdims=True)
        worst = np.zeros(len(v))
        for w in bary:
            p = np.einsum("k,fkc->fc", w, v)
            ni = np.einsum("k,fkc->fc", w, n)
            ni /= np.linalg.norm(ni, axis=1, keepdims=True)
            nt = C - p
            nt /= np.linalg.norm(nt, axis=1, keepdims=True)
            ang = np.arctan2(np.linalg.norm(np.cross(ni, nt), axis=1), np.sum(ni * nt, 1))
            worst = np.maximum(worst, ang)
        smooth = float(np.degrees(worst.max()))

    # the flat triangles on a rim chord cover the circular segment between chord and arc,
    # whose farthest point from the dip's sphere is the chord's midpoint
    fv = mesh.faces[dip]
    zdip = mesh.vertices[fv, 2]
    for k in range(3):
        a, b = fv[:, k], fv[:, (k + 1) % 3]
        on_rim = (zdip[:, k] == 0) & (zdip[:, (k + 1) % 3] == 0)
        if not on_rim.any():
            continue
        c = cell[dip][on_rim]
        mid = 0.5 * (mesh.vertices[a[on_rim], :2] + mesh.vertices[b[on_rim], :2])
        rho = np.linalg.norm(mid - surface.dip_centers_um[c], axis=1)
        zc = surface.dip_sphere_centers_um[c, 2]
        Rr = surface.dip_sphere_radii_um[c]
        dist = np.concatenate([dist, Rr - np.sqrt(rho * rho + zc * zc)])

    # flat part: vertices, edge midpoints and centroids against the height field
    fl = mesh.faces[~dip]
    vf = mesh.vertices[fl]
    samples = [vf[:, 0], vf[:, 1], vf[:, 2], vf.mean(1), 0.5 * (vf[:, 0] + vf[:, 1]),
               0.5 * (vf[:, 1] + vf[:, 2]), 0.5 * (vf[:, 2] + vf[:, 0])]
    pv = np.concatenate(samples)
    loc = surface.locate(pv[:, 0], pv[:, 1])
    dx = pv[:, 0] - loc.shift_um[:, 0] - surface.dip_centers_um[loc.cell, 0]
    dy = pv[:, 1] - loc.shift_um[:, 1] - surface.dip_centers_um[loc.cell, 1]
    inside_rim = dx * dx + dy * dy < surface.dip_radii_um[loc.cell] ** 2  # as height_um
    pv = pv[~inside_rim]  # the circular segments are covered above
    flat_err = float(np.max(np.abs(pv[:, 2] - surface.height_um(pv[:, 0], pv[:, 1])))) \
        if len(pv) else 0.0

    area = float(mesh.area)
    if surface.corrugation_um:
        rel = np.nan
    else:
        exact = surface.surface_area_um2
        rel = (area - exact) / exact
    return GeometricError(float(dist.max()) if len(dist) else 0.0,
                          float(nerr.max()) if len(nerr) else 0.0, smooth, flat_err, area,
                          rel)
