"""Stage "render": Mitsuba renders of (textured, PBR) meshes through the package's passes.

Colours: textures and vertex colours are stored as display (sRGB) values in
[0, 1]; they are linearised for Mitsuba and renders come back linear, so use
:func:`to_srgb` before writing PNGs.
"""
from __future__ import annotations

import numpy as np
import drjit as dr
import mitsuba as mi

from .cameras import View, rig
from ..io.color import to_linear
from ..io.files import load_glb_parts
from ..mesh.core import to_mitsuba, vertex_normals
from ..mesh.objects import GREY, TexturedMesh
from ..plugins.mesh_aov import MeshAOVIntegrator, split_aovs
from ..plugins.pbr_aov import PBRAOVIntegrator


def _bitmap(image: np.ndarray) -> dict:
    """A Mitsuba bitmap texture of linear data; glTF's default sampler wraps (REPEAT)."""
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(image, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "repeat"}


def base_color_texture(mesh: TexturedMesh) -> dict | float:
    """The ``base_color`` input of a principled BSDF for this mesh: bitmap, vertex colours or grey."""
    if mesh.texture is not None and mesh.uv is not None:
        return _bitmap(to_linear(mesh.texture))
    if mesh.vertex_colors is not None:
        return {"type": "mesh_attribute", "name": "vertex_color"}
    # the package's grey for uncoloured meshes is a display value, as on export (mesh.objects.GREY)
    return {"type": "rgb", "value": [float(to_linear(np.float32(GREY)))] * 3}


def metallic_roughness_inputs(mesh: TexturedMesh) -> dict:
    """``roughness`` and ``metallic`` of a principled BSDF as glTF defines them: the
    metallic-roughness texture's G and B channels times the factors (a scalar where a channel
    is constant or there is no texture)."""
    out = {}
    for name, channel, factor in (("roughness", 1, mesh.roughness), ("metallic", 2, mesh.metallic)):
        if mesh.metallic_roughness is None or mesh.uv is None:
            out[name] = float(factor)
            continue
        data = mesh.metallic_roughness[..., channel] * factor
        out[name] = float(data.flat[0]) if np.ptp(data) == 0 else _bitmap(data[..., None])
    return out


def mitsuba_mesh(mesh: TexturedMesh, face_attributes: dict[str, np.ndarray] | None = None) -> mi.Mesh:
    """A Mitsuba mesh with smooth normals and a principled BSDF made from the mesh's material.

    The material follows glTF's rules, so a render shows what a glTF viewer shows: base
    colour from the (sRGB) texture, else the vertex colours, else grey; roughness and
    metallic from :func:`metallic_roughness_inputs`. UVs follow the OBJ/glTF-in-trimesh
    convention (v up) and are flipped for Mitsuba, whose bitmaps put v = 0 on the first
    (top) row.
    """
    colors = None
    if mesh.uv is not None and (mesh.texture is not None or mesh.metallic_roughness is not None):
        v, f, uv, copied = mesh.per_vertex_uv(with_index=True)
        uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)  # faces keep their order: face attributes stay valid
    else:
        (v, f, uv), copied = (mesh.vertices, mesh.faces, None), np.arange(len(mesh.vertices))
    if mesh.vertex_colors is not None and mesh.texture is None:
        colors = {"color": to_linear(mesh.vertex_colors[copied])}
    bsdf = mi.load_dict({"type": "principled", "base_color": base_color_texture(mesh),
                         **metallic_roughness_inputs(mesh)})
    # The file's normals where it has them (a GLB part shades continuously into the next part);
    # else from the welded geometry, so UV seams do not show as shading creases.
    if mesh.normals is not None:
        n = mesh.normals[copied]
    else:
        n = vertex_normals(mesh.vertices, mesh.faces)
        if len(v) != len(mesh.vertices):
            n = _normals_for_split(mesh, v)
    return to_mitsuba(v, f, vertex_normals=n, uv=uv, vertex_attributes=colors,
                      face_attributes=face_attributes, bsdf=bsdf)


def _normals_for_split(mesh: TexturedMesh, split_vertices: np.ndarray) -> np.ndarray:
    """Welded-mesh normals carried to the UV-split vertices (same positions)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(mesh.vertices).query(split_vertices)
    return vertex_normals(mesh.vertices, mesh.faces)[idx]


def studio_lights(scale: float = 1.0) -> dict:
    """A dim environment plus a key and a fill light: enough to read shape and colour."""
    return {
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.35 * scale}},
        "key": {"type": "directional", "direction": [-0.5, -1.0, -0.7], "irradiance": {"type": "rgb", "value": 2.2 * scale}},
        "fill": {"type": "directional", "direction": [0.8, -0.3, 0.4], "irradiance": {"type": "rgb", "value": 0.6 * scale}},
    }


def render_pbr(meshes: list[mi.Mesh] | mi.Mesh, view: View, spp: int = 16, max_depth: int = 2,
               seed: int = 0, lights: dict | None = None) -> dict[str, np.ndarray]:
    """Shaded image (linear RGB) and the albedo / roughness / metallic AOVs, as numpy arrays."""
    meshes = meshes if isinstance(meshes, (list, tuple)) else [meshes]
    scene = {"type": "scene", "sensor": view.to_dict(spp), **(lights or studio_lights())}
    scene.update({f"mesh_{k}": m for k, m in enumerate(meshes)})
    props = mi.Properties()
    props["max_depth"] = int(max_depth)
    integrator = PBRAOVIntegrator(props)
    with dr.suspend_grad():
        image = mi.render(mi.load_dict(scene), integrator=integrator, spp=spp, seed=seed)
    out = {k: np.array(v) for k, v in split_aovs(image, integrator.aov_names()).items()}
    out["rgb"] = np.array(image)[..., :3]
    return out


def render_glb(path, resolution: int = 32, spp: int = 4) -> np.ndarray:
    """A Mitsuba render (H,W,3 linear RGB) of a GLB read back by glTF's rules
    (:func:`cm_mitsuba.io.files.load_glb_parts`), framed by one rig view.

    Each part renders with its own glTF material (base colour texture x factor, roughness
    and metallic from the metallic-roughness texture's G and B x factors).
    """
    parts = load_glb_parts(path)
    points = np.vstack([m.vertices for m in parts.values()])
    view = rig(points, n_views=1, elevations=(30.0,), resolution=int(resolution))[0]
    return render_pbr([mitsuba_mesh(m) for m in parts.values()], view, spp=spp)["rgb"]


def render_mesh_pass(vertices: np.ndarray, faces: np.ndarray, view: View, face_mask: np.ndarray | None = None,
                     spp: int = 4) -> dict[str, np.ndarray]:
    """The ``cm_mesh_aov`` pass of a mesh (smooth normals) as numpy arrays: normal, mask, depth, coverage."""
    return render_mesh_passes(vertices, faces, [view], face_mask, spp)[0]


def render_mesh_passes(vertices: np.ndarray, faces: np.ndarray, views, face_mask: np.ndarray | None = None,
                       spp: int = 4) -> list[dict[str, np.ndarray]]:
    """:func:`render_mesh_pass` from several views of one scene: the mesh is converted and its
    BVH built once (a large mesh's set-up costs more than a small render)."""
    attrs = None if face_mask is None else {"mask": np.asarray(face_mask, np.float32)}
    mesh = to_mitsuba(vertices, faces, vertex_normals=vertex_normals(vertices, faces), face_attributes=attrs)
    scene = mi.load_dict({"type": "scene", "mesh": mesh})
    props = mi.Properties()
    props["mask_attribute"] = "face_mask" if attrs else ""
    integrator = MeshAOVIntegrator(props)
    out = []
    with dr.suspend_grad():
        for view in views:
            image = mi.render(scene, integrator=integrator, sensor=mi.load_dict(view.to_dict(spp)), spp=spp)
            out.append({k: np.array(v) for k, v in split_aovs(image, integrator.aov_names()).items()})
    return out


def ray_cast(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray,
             return_faces: bool = False):
    """First hits (N,3) of rays on a mesh and a (N,) bool of which rays hit; with
    ``return_faces``, also the (N,) index of the face hit (-1 for a miss)."""
    scene = mi.load_dict({"type": "scene", "mesh": to_mitsuba(vertices, faces)})
    o, d = origins.astype(np.float32), directions.astype(np.float32)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2])))
    hit = np.array(si.is_valid(), bool).reshape(-1)
    points = np.array(si.p, np.float64).reshape(3, -1).T
    if not return_faces:
        return points, hit
    return points, hit, np.where(hit, np.array(si.prim_index, np.int64).reshape(-1), -1)


def normal_to_rgb(normal: np.ndarray, coverage: np.ndarray | None = None) -> np.ndarray:
    """A normal map as an image: 0.5 n + 0.5, white background where nothing was hit."""
    img = 0.5 * np.asarray(normal, np.float32)[..., :3] + 0.5
    if coverage is not None:
        cov = np.asarray(coverage, np.float32).reshape(img.shape[:2] + (1,))
        img = img * cov + (1 - cov)
    return img


def captioned(image: np.ndarray, caption: str, height: int) -> np.ndarray:
    """``image`` (sRGB floats) resized to ``height`` pixels, its caption on a white strip at the top."""
    from PIL import Image, ImageDraw

    img = np.clip(np.asarray(image, np.float32)[..., :3], 0, 1)
    width = max(1, int(round(img.shape[1] * height / img.shape[0])))
    pil = Image.fromarray((img * 255).astype(np.uint8)).resize((width, height), Image.LANCZOS)
    draw = ImageDraw.Draw(pil)
    draw.rectangle([0, 0, width, 13], fill=(255, 255, 255))
    draw.text((3, 1), caption, fill=(0, 0, 0))
    return np.asarray(pil, np.float32) / 255.0


def camera_from_scene(path: str, params: dict | None = None):
    """The first sensor of a Mitsuba scene XML (loaded with ``params``, its ``<default>``
    values) as a :class:`~cm_mitsuba.spec.Camera`."""
    from .scene import load_scene
    from ..spec import Camera, SpecError

    scene = load_scene(path, params)
    if not scene.sensors():
        raise SpecError(f"scene {path} has no sensor; add the reference camera as a <sensor>")
    sensor = scene.sensors()[0]
    params = mi.traverse(sensor)
    m = np.array(params["to_world"].matrix, np.float64).reshape(4, 4)
    origin = m[:3, 3]
    forward, up = m[:3, 2], m[:3, 1]
    width, height = (int(x) for x in sensor.film().crop_size())
    x_fov = float(np.asarray(params["x_fov"]).ravel()[0])
    # View uses the smaller side's field of view
    fov = x_fov if width <= height else float(np.degrees(2 * np.arctan(np.tan(np.radians(x_fov) / 2) * height / width)))
    as_tuple = lambda a: tuple(float(x) for x in a)  # noqa: E731
    return Camera(as_tuple(origin), as_tuple(origin + forward), as_tuple(up), fov, width, height)
