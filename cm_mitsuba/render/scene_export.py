"""Stage "export" for scene edits: the input scene written back with its object edited.

``scene_edited.xml`` is the input scene's text with the edited ``<shape>`` element replaced by
two shapes, and nothing else changed but one ``<path>`` element (so the scene's own relative
file names still resolve from where it is written):

=====================  =====================================================================
``<id>``               the preserved part (M_o's faces, bit for bit, with M_o's UVs) with the
                       shape's own BSDF, emitter and media elements copied verbatim, so its
                       material and texture are the author's.
``<id>_new``           the new part with a principled BSDF fed by the baked textures (base
                       colour, roughness and metallic as the GLB has them, by glTF's rules).
=====================  =====================================================================

The meshes are PLY files Mitsuba writes itself (positions in world space, smooth normals
over the whole fused surface, UVs), under ``scene_edited/`` beside the XML.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.files import atomic_path
from ..mesh.core import unique_rows, vertex_normals
from ..mesh.objects import TexturedMesh
from .scene import ASSETS, SceneObject, principled_xml, scene_with, shape_xml, write_mesh_ply


def fused_normals(parts: list[TexturedMesh]) -> list[np.ndarray]:
    """Smooth vertex normals of each part computed over all parts together (welded by position),
    so the boundary between the preserved and the new part shades without a line."""
    vertices = np.vstack([p.vertices for p in parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    welded, index = unique_rows(vertices, return_inverse=True)
    index = index.reshape(-1)
    faces = np.vstack([index[p.faces + o] for p, o in zip(parts, offsets[:-1])])
    n = vertex_normals(welded, faces)
    return [n[index[o:o + len(p.vertices)]] for p, o in zip(parts, offsets[:-1])]


def write_edited_scene(out: str | Path, obj: SceneObject, parts: dict[str, TexturedMesh]) -> Path:
    """``out/scene_edited.xml``: ``obj``'s scene with the object replaced by the GLB's
    ``preserved`` and ``new`` parts (see the module docstring). Returns its path."""
    out = Path(out)
    folder = out / ASSETS
    names = [n for n in ("preserved", "new") if n in parts]
    normals = dict(zip(names, fused_normals([parts[n] for n in names])))
    shapes = []
    if "preserved" in parts:
        ply = write_mesh_ply(folder / f"{obj.shape_id}_preserved.ply", parts["preserved"], normals["preserved"])
        looks = "\n".join(f"        {look}" for look in obj.element.looks)
        shapes.append(shape_xml(obj.shape_id, ply.name, looks))
    if "new" in parts:
        ply = write_mesh_ply(folder / f"{obj.shape_id}_new.ply", parts["new"], normals["new"])
        shapes.append(shape_xml(f"{obj.shape_id}_new", ply.name, principled_xml(f"{obj.shape_id}_new", parts["new"],
                                                                           folder)))
    text = scene_with(obj, "\n    ".join(shapes), out)
    path = out / "scene_edited.xml"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path
