"""Triangle meshes as arrays, and their conversion to Mitsuba meshes."""
from __future__ import annotations

import numpy as np
import drjit as dr
import mitsuba as mi


def to_mitsuba(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh",
               vertex_normals: np.ndarray | None = None, uv: np.ndarray | None = None,
               vertex_attributes: dict[str, np.ndarray] | None = None,
               face_attributes: dict[str, np.ndarray] | None = None,
               bsdf: mi.BSDF | None = None) -> mi.Mesh:
    """A Mitsuba mesh holding ``vertices`` (V,3), ``faces`` (F,3) and optional data.

    Attributes are per-vertex (V,k) or per-face (F,k) arrays, stored as
    ``vertex_<name>`` / ``face_<name>`` so ``mesh_attribute`` textures and
    ``Mesh.eval_attribute`` can read them.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1, 3)
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = bsdf
    mesh = mi.Mesh(name, len(v), len(f), has_vertex_normals=vertex_normals is not None,
                   has_vertex_texcoords=uv is not None, props=props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.ravel())
    params["faces"] = mi.UInt32(f.ravel())
    if vertex_normals is not None:
        params["vertex_normals"] = mi.Float(np.asarray(vertex_normals, np.float32).ravel())
    if uv is not None:
        params["vertex_texcoords"] = mi.Float(np.asarray(uv, np.float32).ravel())
    params.update()
    for prefix, attrs, count in (("vertex_", vertex_attributes, len(v)), ("face_", face_attributes, len(f))):
        for key, value in (attrs or {}).items():
            a = np.asarray(value, np.float32).reshape(count, -1)
            mesh.add_attribute(prefix + key, a.shape[1], mi.Float(a.ravel()))
    return mesh


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V,3) of a triangle mesh."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
