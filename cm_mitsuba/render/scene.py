"""Stage "render" for scene edits: one object taken out of a Mitsuba scene, the scene rendered
as its author made it, and the object's mask in that render.

An edit of a scene names the scene XML and the ``id`` of one shape in it (``"object"`` in the
edit spec). That shape's triangle mesh in world space (Mitsuba has applied its ``to_world``)
and its BSDF's base colour, roughness and metallic become M_o, as the package reads any
mesh; the reference image is the scene's own render (its sensor, integrator, emitters and
other objects, so occlusion and shadows are the author's), and the object's mask in it goes
to the editor with it. The XML helpers at the end (a scene's text with one shape element
replaced, PLYs Mitsuba writes itself, principled BSDF elements) render an edited reference in
its scene here and write ``scene_edited.xml`` in :mod:`cm_mitsuba.render.scene_export`.

=====================  =====================================================================
shape plugins          ``obj``, ``ply``, ``serialized`` and ``cube`` are triangle meshes;
                       ``sphere`` is tessellated (an icosphere through its ``to_world``);
                       open primitives (``rectangle``, ``disk``, ``cylinder``) are refused:
                       the edit needs a closed object.
materials              ``principled`` (base_color, roughness, metallic), ``diffuse``
                       (reflectance), conductors and plastics (their colour and roughness),
                       each possibly inside ``twosided``/``bumpmap``/``normalmap``/``mask``;
                       bitmap textures are read as Mitsuba loaded them.
=====================  =====================================================================
"""
from __future__ import annotations

import os
import re
import xml.parsers.expat
from xml.sax.saxutils import quoteattr
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import drjit as dr
import mitsuba as mi

from ..io.color import to_linear, to_srgb
from ..io.files import atomic_path, write_image
from ..mesh.core import to_mitsuba, unique_rows, vertex_normals
from ..mesh.objects import TexturedMesh
from ..spec import SpecError

#: Mitsuba shape plugins whose triangles are the object as drawn
MESH_PLUGINS = ("obj", "ply", "serialized", "cube")
#: closed analytic shapes the edit can start from once tessellated
TESSELLATED = {"sphere": 4}
#: folder (beside a scene file the package writes) of the meshes and textures it references
ASSETS = "scene_edited"
#: children of the shape element that say how it looks, not where its geometry is: kept verbatim
KEPT_CHILDREN = ("bsdf", "ref", "emitter", "medium")


@dataclass(frozen=True)
class ShapeElement:
    """Where one ``<shape>`` sits in the scene file's text, and its children that describe its look."""

    start: int                      # byte offset of "<shape"
    end: int                        # byte offset just past its closing tag
    plugin: str                     # its type attribute
    looks: tuple[str, ...]          # the text of its <bsdf>/<ref>/<emitter>/<medium> children, verbatim

    def __repr__(self) -> str:
        return f"ShapeElement({self.plugin}, bytes {self.start}:{self.end}, {len(self.looks)} look element(s))"


@dataclass(frozen=True)
class SceneObject:
    """The object of a scene edit: its scene file, its id, its mesh (M_o) and its element."""

    path: Path
    shape_id: str
    mesh: TexturedMesh
    element: ShapeElement

    def __repr__(self) -> str:
        return (f"SceneObject({self.shape_id!r} in {self.path.name}: {len(self.mesh.vertices)} vertices, "
                f"{len(self.mesh.faces)} faces, {self.element.plugin})")


def load_scene(path: str | Path, params: dict | None = None) -> mi.Scene:
    """``mi.load_file`` (``params``: values of the scene's ``<default>`` elements) with one-line
    :class:`SpecError` messages for a missing or broken file."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"scene file not found: {path}")
    exr = [p.name for p in scene_files(path)[1:] if p.suffix.lower() == ".exr"]
    if exr and dr.thread_count() < 2:
        # Mitsuba 3.9's OpenEXR reader and writer wait forever on a one-thread pool (measured)
        raise SpecError(f"scene {path.name} has OpenEXR textures ({', '.join(exr[:3])}), which Mitsuba cannot read "
                        f"with one thread (CM_MITSUBA_THREADS={dr.thread_count()}): set CM_MITSUBA_THREADS to 2 "
                        "or more, or convert them to PNG")
    try:
        return mi.load_file(str(path), **{k: str(v).lower() if isinstance(v, bool) else str(v)
                                          for k, v in (params or {}).items()})
    except RuntimeError as exc:
        raise SpecError(f"cannot load scene {path}: {str(exc).strip().splitlines()[-1]}") from None


def scene_files(path: str | Path) -> list[Path]:
    """The scene file and the files its ``filename`` strings name (meshes, textures), where they
    exist beside it: the inputs a scene edit must not overwrite."""
    path = Path(path)
    names = re.findall(rb'<string\s+name="filename"\s+value="([^"]+)"', path.read_bytes())
    found = [path.parent / n.decode() for n in names]
    return [path] + [p for p in found if p.is_file()]


def shape_elements(text: bytes) -> dict[str, ShapeElement]:
    """Every ``<shape id=...>`` written in the scene file (not in files it includes), by id."""
    parser = xml.parsers.expat.ParserCreate()
    found: dict[str, ShapeElement] = {}
    stack: list[list] = []          # [tag, id, start, type, children spans]

    def start(tag, attrs):
        stack.append([tag, attrs.get("id"), parser.CurrentByteIndex, attrs.get("type", ""), []])

    def end(tag):
        name, ident, begin, plugin, children = stack.pop()
        stop = _element_end(text, parser.CurrentByteIndex)
        if stack:
            stack[-1][4].append((name, begin, stop))
        if name == "shape" and ident:
            looks = tuple(text[a:b].decode() for n, a, b in children if n in KEPT_CHILDREN)
            found[ident] = ShapeElement(begin, stop, plugin, looks)

    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.Parse(text, True)
    return found


def _element_end(text: bytes, index: int) -> int:
    """The offset just past the element whose end tag (or empty tag) starts at ``index``."""
    return text.index(b">", index) + 1


def scene_object(path: str | Path, shape_id: str, params: dict | None = None) -> SceneObject:
    """The shape ``shape_id`` of the scene at ``path`` (loaded with ``params``) as the object to edit.

    Raises :class:`SpecError` naming the ids there are when ``shape_id`` is not one of them,
    and for shapes the edit cannot start from (open primitives, shapes from included files).
    """
    path = Path(path)
    shapes = {s.id(): s for s in load_scene(path, params).shapes()}
    elements = shape_elements(path.read_bytes())
    named = sorted(elements)
    if shape_id not in shapes:
        listed = ", ".join(named) or '(none has an id: add id="..." to the <shape> to edit)'
        raise SpecError(f"scene {path.name} has no shape with id {shape_id!r}; its shapes: {listed}")
    if shape_id not in elements:
        raise SpecError(f"shape {shape_id!r} is not written in {path.name} itself (an included file?); "
                        "edit the file that defines it")
    element = elements[shape_id]
    shape = shapes[shape_id]
    if element.plugin in TESSELLATED:
        vertices, faces = _tessellate(shape, element.plugin)
        mesh = TexturedMesh(vertices, faces)
    elif shape.is_mesh() and element.plugin in MESH_PLUGINS:
        mesh = _mesh_of(shape)
    else:
        raise SpecError(f"shape {shape_id!r} is a {element.plugin!r}, not a closed triangle mesh; the edit needs "
                        f"one: use an obj/ply/serialized mesh (or one of: {', '.join(TESSELLATED)})")
    mesh = _with_material(mesh, shape.bsdf())
    return SceneObject(path, shape_id, mesh, element)


def _tessellate(shape, plugin: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=TESSELLATED[plugin])
    m = np.array(mi.traverse(shape)["to_world"].matrix, np.float64).reshape(4, 4)
    return sphere.vertices @ m[:3, :3].T + m[:3, 3], np.asarray(sphere.faces)


def _mesh_of(shape) -> TexturedMesh:
    """A Mitsuba mesh, welded where its loader split vertices (UV or normal seams): positions that
    are equal become one vertex, and UVs keep their own indexing (``uv_faces``)."""
    params = mi.traverse(shape)
    v = np.array(params["vertex_positions"], np.float64).reshape(-1, 3)
    f = np.array(params["faces"], np.int64).reshape(-1, 3)
    welded, index = unique_rows(v, return_inverse=True)
    faces = index.reshape(-1)[f]
    uv = None
    if shape.has_vertex_texcoords():
        uv = np.array(params["vertex_texcoords"], np.float64).reshape(-1, 2)
        uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)   # Mitsuba's v runs down the bitmap; the package's up
    return TexturedMesh(welded, faces, uv=uv, uv_faces=f if uv is not None else None)


#: how each glTF-style channel is found in a BSDF's parameters (first match wins)
_CHANNELS = {"color": ("base_color", "reflectance", "diffuse_reflectance", "specular_reflectance"),
             "roughness": ("roughness", "alpha", "alpha_u"), "metallic": ("metallic",)}


def _with_material(mesh: TexturedMesh, bsdf) -> TexturedMesh:
    """``mesh`` with the base colour (a texture or a constant as vertex colours), roughness and
    metallic of ``bsdf`` as the package's materials hold them (sRGB colours, glTF factors)."""
    params = mi.traverse(bsdf)

    def find(names):
        for name in names:
            for key in params.keys():
                if re.search(rf"(^|\.){name}(\.(data|value))?$", key):
                    return key, name
        return None, None

    key, _ = find(_CHANNELS["color"])
    texture, colors = None, None
    if key is not None and key.endswith(".data") and mesh.uv is not None:
        texture = _bitmap_srgb(params[key])
        transform = params.get(key[:-len("data")] + "to_uv")
        if transform is not None:
            mesh = _uv_transformed(mesh, np.array(transform.matrix, np.float64).reshape(3, 3))
    else:
        rgb = _constant_rgb(params[key]) if key is not None else np.full(3, 0.5)
        colors = np.tile(to_srgb(rgb.astype(np.float32)), (len(mesh.vertices), 1))
    kind = _material_kind(bsdf)
    key, name = find(_CHANNELS["roughness"])
    if key is not None and not key.endswith(".data"):
        roughness = _scalar(params[key])
        if name in ("alpha", "alpha_u"):
            roughness = float(np.sqrt(max(roughness, 0.0)))  # principled/glTF: alpha = roughness^2
    else:   # a smooth lobe is glTF roughness ~0; a diffuse one is fully rough
        roughness = {"diffuse": 1.0, "smooth": 0.05}.get(kind, 0.5)
    key, _ = find(_CHANNELS["metallic"])
    metallic = _scalar(params[key]) if key is not None and not key.endswith(".data") else \
        (1.0 if "Conductor[" in str(bsdf) else 0.0)
    return TexturedMesh(mesh.vertices, mesh.faces, uv=mesh.uv if texture is not None else None,
                        uv_faces=mesh.uv_faces if texture is not None else None, texture=texture,
                        vertex_colors=colors, roughness=float(np.clip(roughness, 0, 1)),
                        metallic=float(np.clip(metallic, 0, 1)))


def _material_kind(bsdf) -> str:
    """'diffuse', 'smooth' (a smooth conductor, plastic or dielectric), or
    'other' (principled and the rest), read from the plugin names in the BSDF's description
    (wrappers such as twosided or bumpmap name the wrapped BSDF there too)."""
    text = str(bsdf)
    if re.search(r"\b(Smooth|Rough)Diffuse\[", text):
        return "diffuse"
    if re.search(r"\bSmooth(Conductor|Plastic|Dielectric)\[", text):
        return "smooth"
    return "other"


def _bitmap_srgb(data) -> np.ndarray:
    """A bitmap texture's data as display (sRGB) RGB in [0, 1]: 8-bit data is kept encoded by
    Mitsuba (sRGB), float data is linear."""
    array = np.array(data)
    if array.ndim == 2:
        array = array[..., None]
    array = np.repeat(array, 3, axis=2) if array.shape[2] == 1 else array[..., :3]
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    return to_srgb(np.clip(array.astype(np.float32), 0.0, None))


def _constant_rgb(value) -> np.ndarray:
    rgb = np.array(value, np.float64).reshape(-1)
    return np.repeat(rgb[:1], 3) if rgb.size == 1 else rgb[:3]


def _scalar(value) -> float:
    return float(np.array(value, np.float64).reshape(-1)[0])


def _uv_transformed(mesh: TexturedMesh, m: np.ndarray) -> TexturedMesh:
    """UVs through a bitmap's ``to_uv`` (which acts in Mitsuba's convention, v down)."""
    uv = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1], np.ones(len(mesh.uv))], axis=1) @ m.T
    uv = np.stack([uv[:, 0] / uv[:, 2], 1.0 - uv[:, 1] / uv[:, 2]], axis=1)
    return TexturedMesh(mesh.vertices, mesh.faces, uv=uv, uv_faces=mesh.uv_faces)


def render_scene(scene: mi.Scene, spp: int | None = None, seed: int = 0) -> np.ndarray:
    """The scene through its own sensor and integrator: (H,W,3) linear RGB."""
    with dr.suspend_grad():
        image = mi.render(scene, spp=spp or 0, seed=seed)
    return np.array(image)[..., :3]


def object_mask(scene: mi.Scene, shape_id: str, samples: int = 2) -> np.ndarray:
    """(H,W) float32 in [0, 1]: how much of each pixel of the scene's first sensor sees the shape
    ``shape_id`` first (``samples`` x ``samples`` rays per pixel, so edges are anti-aliased)."""
    sensor = scene.sensors()[0]
    width, height = (int(x) for x in sensor.film().crop_size())
    target = next(s for s in scene.shapes() if s.id() == shape_id)
    n = width * height * samples * samples
    idx = dr.arange(mi.UInt32, n)
    pixel, sub = idx // (samples * samples), idx % (samples * samples)
    x = (mi.Float(pixel % width) + (mi.Float(sub % samples) + 0.5) / samples) / width
    y = (mi.Float(pixel // width) + (mi.Float(sub // samples) + 0.5) / samples) / height
    with dr.suspend_grad():
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(x, y), mi.Point2f(0.5, 0.5))
        hit = scene.ray_intersect(ray).shape == mi.ShapePtr(target)
    return np.array(hit, np.float32).reshape(height, width, samples * samples).mean(axis=2)


def scene_with(obj: SceneObject, shapes_xml: str, where: Path) -> str:
    """The text of ``obj``'s scene with its shape element replaced by ``shapes_xml``, for a
    file written in the folder ``where``: a ``<path>`` to the scene's folder is added after
    the ``<scene>`` tag so the scene's relative file names resolve as before."""
    raw = obj.path.read_bytes()
    head, tail = raw[:obj.element.start].decode(), raw[obj.element.end:].decode()
    tag_end = head.index(">", head.index("<scene")) + 1
    folder = os.path.relpath(obj.path.parent.resolve(), Path(where).resolve())
    path = f"\n    <path value={quoteattr(folder)}/>"
    return head[:tag_end] + path + head[tag_end:] + shapes_xml + tail


def write_mesh_ply(path: Path, mesh: TexturedMesh, normals: np.ndarray | None = None,
                   colors: bool = False) -> Path:
    """``mesh`` as a PLY written by Mitsuba (atomically): per-vertex UVs in Mitsuba's convention,
    ``normals`` (per vertex of ``mesh``) or its own smooth ones, linear vertex colours with
    ``colors``."""
    n = normals if normals is not None else vertex_normals(mesh.vertices, mesh.faces)
    if mesh.uv is not None:
        v, f, uv, copied = mesh.per_vertex_uv(with_index=True)
        uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)
    else:
        v, f, uv, copied = mesh.vertices, mesh.faces, None, np.arange(len(mesh.vertices))
    attributes = None
    if colors and mesh.vertex_colors is not None:
        attributes = {"color": to_linear(mesh.vertex_colors[copied]).astype(np.float32)}
    mi_mesh = to_mitsuba(v, f, vertex_normals=n[copied], uv=uv, vertex_attributes=attributes)
    with atomic_path(path) as tmp:
        mi_mesh.write_ply(str(tmp))
    return Path(path)


def principled_xml(name: str, part: TexturedMesh, folder: Path) -> str:
    """A principled BSDF element for ``part`` (its textures written into ``folder``)."""
    lines = ['        <bsdf type="principled">']
    if part.texture is not None and part.uv is not None:
        file = write_image(folder / f"{name}_base_color.png", part.texture)
        lines.append(f'            <texture type="bitmap" name="base_color">'
                     f'<string name="filename" value="{ASSETS}/{file.name}"/></texture>')
    elif part.vertex_colors is not None:
        lines.append('            <texture type="mesh_attribute" name="base_color">'
                     '<string name="name" value="vertex_color"/></texture>')
    for channel, index, factor in (("roughness", 1, part.roughness), ("metallic", 2, part.metallic)):
        data = None if part.metallic_roughness is None or part.uv is None else \
            part.metallic_roughness[..., index] * factor
        if data is None or np.ptp(data) == 0:
            value = factor if data is None else float(data.flat[0])
            lines.append(f'            <float name="{channel}" value="{value:.6g}"/>')
        else:   # linear data: raw, no sRGB decoding
            file = write_image(folder / f"{name}_{channel}.png", np.repeat(data[..., None], 3, axis=2))
            lines.append(f'            <texture type="bitmap" name="{channel}"><string name="filename" '
                         f'value="{ASSETS}/{file.name}"/><boolean name="raw" value="true"/></texture>')
    lines.append("        </bsdf>")
    return "\n".join(lines)


def shape_xml(shape_id: str, ply: str, body: str) -> str:
    """A ``<shape type="ply">`` element for ``ASSETS/ply`` holding ``body`` (its BSDF elements)."""
    return (f'<shape type="ply" id="{shape_id}">\n        <string name="filename" value="{ASSETS}/{ply}"/>\n'
            f"{body}\n    </shape>")


def write_reference_scene(folder: str | Path, obj: SceneObject, mesh: TexturedMesh) -> Path:
    """A scene file in ``folder`` with ``obj`` replaced by ``mesh`` in its vertex colours (an
    edited reference M_e, in the scene's frame): how the edit looks in its scene."""
    folder = Path(folder)
    ply = write_mesh_ply(folder / ASSETS / f"{obj.shape_id}_reference.ply", mesh, colors=True)
    body = principled_xml(f"{obj.shape_id}_reference", TexturedMesh(mesh.vertices, mesh.faces,
                                                                 vertex_colors=mesh.vertex_colors,
                                                                 roughness=mesh.roughness,
                                                                 metallic=mesh.metallic), folder / ASSETS)
    path = folder / "scene_reference.xml"
    with atomic_path(path) as tmp:
        tmp.write_text(scene_with(obj, shape_xml(obj.shape_id, ply.name, body), folder))
    return path
