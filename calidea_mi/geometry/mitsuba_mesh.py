"""Hand-over of dimple meshes to Mitsuba 3: in memory (``mi.Mesh``) and on disk (PLY / OBJ).

In memory, :func:`to_mitsuba` fills an ``mi.Mesh`` through ``mi.traverse`` (Mitsuba 3's way of
building a mesh from arrays): no file, any variant (scalar, LLVM, CUDA). On disk,
:func:`export_mesh` writes PLY (binary) or OBJ for XML scenes (atomically), and :func:`shape_dict` /
:func:`shape_xml` give the matching Mitsuba shape.

Shading: a mesh without vertex normals is flat-shaded by ``mi.Mesh`` (face normals), but
Mitsuba's ``ply`` / ``obj`` loaders *compute* smooth vertex normals when a file has none, which
would round off the sharp crease at every rim. :func:`shape_dict` therefore sets
``face_normals = true`` for files written without normals; files written with
``smooth_normals`` carry the exact normals and need nothing.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from ..files import atomic_write

FORMATS = (".ply", ".obj")


def _has_smooth_normals(mesh: trimesh.Trimesh, smooth_normals: bool | None) -> bool:
    if smooth_normals is not None:
        return bool(smooth_normals)
    return bool(mesh.metadata.get("calidea", {}).get("smooth_normals", False))


def _active_mitsuba():
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError("no Mitsuba variant is set: call mitsuba.set_variant(...) first, "
                           "e.g. mi.set_variant('llvm_ad_rgb') or 'scalar_spectral'")
    return mi


def to_mitsuba(mesh: trimesh.Trimesh, bsdf=None, name: str = "dimples",
               smooth_normals: bool | None = None, flip_normals: bool = False):
    """An ``mi.Mesh`` built from the arrays of ``mesh`` in memory, in the active variant.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Positions in um (Mitsuba stores float32; the scene's unit is then the micrometre).
    bsdf : dict or mitsuba.BSDF, optional
        The BSDF to attach: a ``mi.load_dict`` dictionary (e.g. ``{"type": "multilayer",
        ...}``) or a BSDF object. Default: Mitsuba's default (diffuse).
    name : str
        The shape's id in the scene.
    smooth_normals : bool, optional
        Pass the mesh's vertex normals (shading normals). Default: as the mesh was built
        (``build_mesh(..., smooth_normals=True)``); without, Mitsuba uses face normals.
    flip_normals : bool
        Mitsuba's ``flip_normals`` (the faces already face +z; leave False).

    Returns
    -------
    mitsuba.Mesh

    Raises
    ------
    RuntimeError
        If no Mitsuba variant is set.
    TypeError
        If ``mesh`` is not a trimesh or ``bsdf`` neither a dict nor a BSDF.
    """
    mi = _active_mitsuba()
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if not isinstance(name, str) or not name:
        raise TypeError(f"name must be a non-empty str, got {name!r}")
    smooth = _has_smooth_normals(mesh, smooth_normals)
    props = mi.Properties()
    props["flip_normals"] = bool(flip_normals)
    if bsdf is not None:
        if isinstance(bsdf, dict):
            bsdf = mi.load_dict(bsdf)
        if not isinstance(bsdf, mi.BSDF):
            raise TypeError(f"bsdf must be a dict for mi.load_dict or a mitsuba BSDF, got "
                            f"{type(bsdf).__name__}")
        props["bsdf"] = bsdf
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    f = np.ascontiguousarray(mesh.faces, dtype=np.uint32)
    m = mi.Mesh(name, len(v), len(f), props, has_vertex_normals=smooth)
    params = mi.traverse(m)
    params["vertex_positions"] = type(params["vertex_positions"])(v.ravel())
    params["faces"] = type(params["faces"])(f.ravel())
    params.update()  # recomputes the bbox (and vertex normals, overwritten next)
    if smooth:
        n = np.ascontiguousarray(mesh.vertex_normals, dtype=np.float32)
        params["vertex_normals"] = type(params["vertex_normals"])(n.ravel())
        params.update()
    return m


def export_mesh(mesh: trimesh.Trimesh, path, smooth_normals: bool | None = None, name: str = "path") -> Path:
    """Write ``mesh`` to ``path`` as binary PLY or OBJ (by extension) for Mitsuba XML scenes,
    atomically (``name``: the flag or parameter an error names).

    Vertex normals are written only with ``smooth_normals`` (default: as the mesh was built);
    see :func:`shape_dict` for loading the file with the right shading. Positions are
    float32 in PLY (Mitsuba's own precision), 9 significant digits in OBJ.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise ValueError(f"mesh file must end in {' or '.join(FORMATS)}, got {str(path)!r}")
    smooth = _has_smooth_normals(mesh, smooth_normals)
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.faces, dtype=np.int32)
    n = np.asarray(mesh.vertex_normals, dtype=np.float32) if smooth else None
    if ext == ".ply":
        _write_ply(path, v, f, n, name)
    else:
        _write_obj(path, v, f, n, name)
    return path


def _write_ply(path: Path, v, f, n, name: str):
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if n is not None else [])
    header = ["ply", "format binary_little_endian 1.0", "comment calidea_mi dimple mesh (um)",
              f"element vertex {len(v)}", *[f"property float {p}" for p in props],
              f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = v if n is None else np.concatenate([v, n], axis=1)
    face = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    with atomic_write(path, "wb", name=name) as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(np.ascontiguousarray(vert, dtype="<f4").tobytes())
        fh.write(face.tobytes())


def _write_obj(path: Path, v, f, n, name: str):
    with atomic_write(path, "w", name=name) as fh:
        fh.write("# calidea_mi dimple mesh (um)\n")
        np.savetxt(fh, v, fmt="v %.9g %.9g %.9g")
        if n is not None:
            np.savetxt(fh, n, fmt="vn %.9g %.9g %.9g")
            g = f + 1
            np.savetxt(fh, np.repeat(g, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(fh, f + 1, fmt="f %d %d %d")


def shape_dict(path, smooth_normals: bool = False, bsdf=None) -> dict:
    """The ``mi.load_dict`` shape for a file from :func:`export_mesh`; ``face_normals`` is
    true unless the file carries smooth normals (Mitsuba would invent them otherwise)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise ValueError(f"mesh file must end in {' or '.join(FORMATS)}, got {str(path)!r}")
    d = {"type": ext[1:], "filename": str(path), "face_normals": not smooth_normals}
    if bsdf is not None:
        d["bsdf"] = bsdf
    return d


def shape_xml(path, smooth_normals: bool = False, bsdf_ref: str | None = None) -> str:
    """The XML ``<shape>`` element for a file from :func:`export_mesh`."""
    d = shape_dict(path, smooth_normals)
    lines = [f'<shape type="{d["type"]}">',
             f'    <string name="filename" value="{d["filename"]}"/>',
             f'    <boolean name="face_normals" value="{str(d["face_normals"]).lower()}"/>']
    if bsdf_ref:
        lines.append(f'    <ref id="{bsdf_ref}"/>')
    lines.append("</shape>")
    return "\n".join(lines)
