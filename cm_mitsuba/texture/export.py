"""GLB writing: the fused mesh as one textured PBR GLB, the preserved part exact, the new part baked.

The fused mesh leaves as one GLB with two meshes (one primitive and one glTF
metallic-roughness material each):

- ``preserved``: the faces of M_t^pr with the original UVs and the original
  texture images. 8-bit sources are written as lossless PNG, so the texels are
  bit-identical. glTF (and trimesh's writer) carry 8-bit PNG only, so 16-bit or
  float sources are quantised for the GLB and *also* written at full precision
  next to it (16-bit PNG if the values are exact 16-bit steps, else EXR).
- ``new``: the faces of M_t^new with an xatlas atlas baked from a colour field
  (:func:`cm_mitsuba.texture.bake.bake_new_region`).

Both materials always carry ``baseColorTexture`` and ``metallicRoughnessTexture``
(G = roughness, B = metallic). A constant roughness/metallic becomes a 4x4 white
texture with the exact values as ``roughnessFactor``/``metallicFactor``; a constant
colour becomes a 4x4 texture of that colour (``baseColorFactor`` is linear in glTF,
our colours are sRGB). A source without a texture is baked: from its vertex
colours when it has them, else it gets the constant grey of
:data:`cm_mitsuba.texture.regions.GREY`.

The GLB is read back by glTF's rules with :func:`cm_mitsuba.io.files.load_glb_parts`
and rendered with :func:`cm_mitsuba.render.passes.render_glb`.
"""
from __future__ import annotations

from dataclasses import dataclass, field as dataclass_field
from pathlib import Path

import numpy as np

from ..errors import Failure
from ..io.glb import constant_channel_problems, glb_problems
from ..io.files import atomic_path, write_image
from ..mesh.core import unique_rows, unit_rows, vertex_normals
from ..mesh.objects import TexturedMesh
from .bake import bake_new_region
from .regions import (GREY, TextureDataError, TextureRegions, _checked_mesh, _mesh_arrays, closest_surface_points,
                      corner_uv, transfer_colors)

__all__ = ["GLBExport", "TEXTURE_FORMATS", "export_glb", "pbr_factors", "shading_normals"]

#: new surface lying on M_o takes M_o's shading normal where its own is turned by less than the
#: first angle (degrees) from it, its own beyond the second, a linear fade between
KEPT_NORMAL_DEGREES = (5.0, 15.0)

#: Side-file formats for the texture images: 8-bit PNG, 16-bit PNG, float EXR.
TEXTURE_FORMATS = {"png8": (".png", 8), "png16": (".png", 16), "exr": (".exr", 32)}
_UNIFORM = 4  # side of the uniform textures that stand in for constants


# ----------------------------------------------------------------------------
#  Materials
# ----------------------------------------------------------------------------

@dataclass
class _Part:
    """One primitive: faces of the fused mesh, per-corner UVs and its two textures."""

    name: str
    faces: np.ndarray
    uv: np.ndarray
    base_color: np.ndarray
    metallic_roughness: np.ndarray
    roughness: float = 1.0
    metallic: float = 1.0
    from_source: bool = False  # images are the original's texels (kept exact where the GLB allows)


def _uniform(rgb) -> np.ndarray:
    return np.broadcast_to(np.asarray(rgb, np.float32), (_UNIFORM, _UNIFORM, 3)).copy()


def _metallic_roughness_of(mesh: TexturedMesh) -> tuple[np.ndarray, float, float]:
    """The mesh's MR texture and factors, or a white texture carrying the factors."""
    if mesh.metallic_roughness is not None:
        return mesh.metallic_roughness, mesh.roughness, mesh.metallic
    return _uniform(1.0), mesh.roughness, mesh.metallic


def _check_image(image, name: str, channels: tuple[int, ...]) -> np.ndarray:
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] not in channels or min(img.shape[:2]) < 1:
        raise TextureDataError(f"{name} must be an (H, W, {' or '.join(map(str, channels))}) image, got {img.shape}")
    if not np.isfinite(img).all():
        raise TextureDataError(f"{name} holds NaN or infinite texels")
    return img


def pbr_factors(image: np.ndarray, uv: np.ndarray, roughness: float, metallic: float
                ) -> tuple[np.ndarray | None, float, float]:
    """The metallic-roughness texture and factors to write for a part whose faces have corner UVs ``uv``.

    glTF multiplies the texture's G (roughness) and B (metallic) by the factors, and viewers
    that ignore the texture show the factors alone; so a channel that is constant where the
    part's faces sample it is written as its factor (its texels set to 1), and a texture
    whose channels are both constant is not written at all. Constant means within half an
    8-bit step; the texels the faces never sample (an atlas's empty space) do not count.
    """
    from .regions import sample_texture

    if image is None:
        return None, float(roughness), float(metallic)
    corners = np.asarray(uv, np.float64).reshape(-1, 3, 2)
    points = np.concatenate([corners.reshape(-1, 2), corners.mean(axis=1)])
    seen = sample_texture(image, points)
    out, factors = np.array(image, np.float32), [float(roughness), float(metallic)]
    constant = []
    for k, channel in enumerate((1, 2)):
        values = seen[:, channel] * factors[k]
        if np.ptp(values) <= 0.5 / 255:
            factors[k] = float(np.round(np.median(values), 6))
            out[..., channel] = 1.0
            constant.append(True)
        else:
            constant.append(False)
    return (None if all(constant) else out), factors[0], factors[1]


def _preserved_part(v, f, regions: TextureRegions, original: TexturedMesh, bake_size: int) -> _Part:
    faces = f[regions.preserved_faces]
    if original.texture is not None:
        rows = np.arange(len(faces))[:, None]
        uv = corner_uv(original, regions.original_faces)[rows, regions.corner_map]
        mr, rough, metal = _metallic_roughness_of(original)
        return _Part("preserved", faces, uv, original.texture, mr, rough, metal, from_source=True)
    if original.vertex_colors is not None:
        baked = bake_new_region(v, faces, lambda p: transfer_colors(p, original, pbr=True), bake_size,
                                max_size=4 * bake_size)
        img = baked.image
        mr = np.concatenate([np.zeros_like(img[..., :1]), img[..., 3:5]], axis=2)
        return _Part("preserved", faces, baked.uv, img[..., :3], mr)
    mr, rough, metal = _metallic_roughness_of(original)
    return _Part("preserved", faces, np.full((len(faces), 3, 2), 0.5), _uniform(GREY), mr, rough, metal)


def _new_part(f, regions: TextureRegions, original: TexturedMesh, new_uv, base, mr) -> _Part:
    faces = f[regions.new_faces]
    uv = np.asarray(new_uv, np.float64)
    if uv.shape != (len(faces), 3, 2):
        raise TextureDataError(f"new_uv must be per corner, shape ({len(faces)}, 3, 2) for the "
                               f"{len(faces)} new faces (BakedAtlas.uv), got {uv.shape}")
    if not np.isfinite(uv).all():
        raise TextureDataError("new_uv holds NaN or infinite values")
    base = _check_image(base, "new_base_color", (3, 5))
    if mr is not None:
        return _Part("new", faces, uv, base[..., :3], _check_image(mr, "new_metallic_roughness", (3,)))
    if base.shape[2] == 5:
        # A 5-channel bake holds absolute roughness and metallic values: factors 1.
        mr = np.concatenate([np.zeros_like(base[..., :1]), base[..., 3:5]], axis=2)
        return _Part("new", faces, uv, base[..., :3], mr)
    # No PBR bake: the new part takes the original's constant factors.
    return _Part("new", faces, uv, base, _uniform(1.0), original.roughness, original.metallic)


# ----------------------------------------------------------------------------
#  GLB
# ----------------------------------------------------------------------------

@dataclass(repr=False)
class GLBExport:
    """What :func:`export_glb` wrote: the GLB, side textures, and which textures the GLB quantised."""

    path: Path
    parts: dict[str, int]                                   # primitive name -> face count
    textures: dict[str, Path] = dataclass_field(default_factory=dict)
    quantised: list[str] = dataclass_field(default_factory=list)

    def __repr__(self) -> str:
        return (f"GLBExport({self.path.name}, parts={self.parts}, side_textures={len(self.textures)}, "
                f"quantised={self.quantised})")


def _exact_steps(image: np.ndarray, levels: int) -> bool:
    """Whether the float texels are exactly k / levels (as io.read/load make them from integers)."""
    img = np.asarray(image, np.float32)
    return bool(np.array_equal(np.round(img.astype(np.float64) * levels).astype(np.float32) / float(levels), img))


def _pil8(image: np.ndarray):
    from PIL import Image

    # float64, so k/255 texels of 8-bit sources round back to k exactly
    return Image.fromarray(np.round(np.clip(np.asarray(image, np.float64), 0.0, 1.0) * 255).astype(np.uint8))


def shading_normals(vertices: np.ndarray, faces: np.ndarray, regions: TextureRegions, original: TexturedMesh,
                    within: float) -> np.ndarray:
    """(V,3) unit normals the GLB stores for the fused mesh: M_o's where the surface is M_o's.

    The preserved faces' corners take M_o's normals at the same vertices (the file's own where M_o
    has them, else :func:`~cm_mitsuba.mesh.core.vertex_normals` of M_o, as M_o is rendered), so
    what was not edited also shades as before. New surface within ``within`` of M_o (the band
    re-made where the reference keeps M_o's shape) takes M_o's normal at its closest point,
    fading to its own from ``within`` to twice that and as its own turns away from M_o's
    (:data:`KEPT_NORMAL_DEGREES`: a fillet leaving M_o keeps its own shading). Its own
    normals, averaged over re-made faces a few degrees off M_o's, shaded a ring darker than M_o
    beside the material boundary (spot-2's ring L* gap, with the same albedo on both sides).
    The rest: the fused mesh's own area-weighted normals."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    ov, of = original.vertices, original.faces
    shape = vertex_normals(ov, of)
    theirs = original.normals if original.normals is not None else shape
    out = vertex_normals(v, f)
    if len(regions.new_faces):
        ids = np.unique(f[regions.new_faces])
        face, bary, squared = closest_surface_points(v[ids], ov, of)
        at = lambda normals: unit_rows(np.einsum("nk,nkc->nc", bary, normals[of[face]]))  # noqa: E731
        own, full, none = out[ids], *KEPT_NORMAL_DEGREES
        # whether the surface follows M_o's shape there: against M_o's geometric normal, not its
        # shading one (authored normals may be turned from the faces by design)
        turned = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", own, at(shape)), -1.0, 1.0)))
        near = np.clip(2.0 - np.sqrt(squared) / max(within, 1e-300), 0.0, 1.0)
        w = (near * np.clip((none - turned) / (none - full), 0.0, 1.0))[:, None]
        out[ids] = unit_rows((1.0 - w) * own + w * at(theirs))
    if len(regions.preserved_faces):
        source = of[regions.original_faces[:, None], regions.corner_map]
        out[f[regions.preserved_faces].ravel()] = theirs[source.ravel()]
    return out


def _vertices_of_corners(v, normals, faces, uv):
    """Split vertices where a position carries several UVs: (positions, normals, faces, uv)."""
    corner_uv_ = np.ascontiguousarray(uv.reshape(-1, 2), np.float64)
    key = np.column_stack([faces.reshape(-1), corner_uv_.view(np.int64)])
    uniq, first, inverse = unique_rows(key, return_index=True, return_inverse=True)
    return v[uniq[:, 0]], normals[uniq[:, 0]], inverse.reshape(-1, 3), corner_uv_[first]


def _write_side(name: str, image: np.ndarray, stem: Path, fmt: str) -> Path:
    suffix, bits = TEXTURE_FORMATS[fmt]
    return write_image(stem.with_name(f"{stem.name}_{name}{suffix}"), image, bits=bits)


def export_glb(path, fused_vertices, fused_faces, regions: TextureRegions, original: TexturedMesh,
               new_uv=None, new_base_color=None, new_metallic_roughness=None, *,
               texture_format: str | None = None, texture_dir=None, bake_size: int = 1024,
               on_original: float = 0.002) -> GLBExport:
    """Write the fused mesh as a GLB: the preserved part with the original textures, the new part baked.

    ======================  ==========================================================
    path                    output ``.glb`` (written atomically)
    fused_vertices/faces    the fused mesh M_t
    regions                 :func:`~cm_mitsuba.texture.regions.texture_regions` of it
    original                M_o as a TexturedMesh (texture, vertex colours or neither)
    new_uv                  (N,3,2) per-corner UVs of ``fused_faces[regions.new_faces]``
    new_base_color          (H,W,3) sRGB atlas, or (H,W,5) with roughness and metallic
    new_metallic_roughness  optional (H,W,3) glTF layout (G roughness, B metallic)
    texture_format          also write every texture as ``'png8'``, ``'png16'`` or ``'exr'``
    texture_dir             folder of those side files (default: next to ``path``)
    bake_size               atlas size when the preserved part must be baked (vertex colours)
    on_original             new surface this close to M_o (x the fused mesh's diagonal)
                            shades with M_o's normals (:func:`shading_normals`)
    ======================  ==========================================================

    Primitives without faces are left out. Source textures that are not 8-bit are quantised
    in the GLB and written at full precision as ``<stem>_preserved_<kind>_full.png|exr``.
    """
    import trimesh

    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise TextureDataError(f"export_glb writes binary glTF: give a .glb path, got {path.name}")
    if texture_format is not None and texture_format not in TEXTURE_FORMATS:
        raise TextureDataError(f"texture_format must be one of {sorted(TEXTURE_FORMATS)} or None, "
                               f"got {texture_format!r}")
    v, f = _mesh_arrays(fused_vertices, fused_faces, "fused mesh")
    original = _checked_mesh(original, "original")
    if not isinstance(regions, TextureRegions) or regions.n_faces != len(f):
        raise TextureDataError("regions must be texture_regions() of these fused faces "
                               f"({len(f)} faces, got {regions!r})")
    parts = []
    if len(regions.preserved_faces):
        parts.append(_preserved_part(v, f, regions, original, bake_size))
    if len(regions.new_faces):
        if new_uv is None or new_base_color is None:
            raise TextureDataError(f"{len(regions.new_faces)} new faces need new_uv and new_base_color "
                                   "(bake_new_region gives both)")
        parts.append(_new_part(f, regions, original, new_uv, new_base_color, new_metallic_roughness))

    # ---------------- scene: one mesh + material per part ----------------
    # one set for the whole mesh, so shading is continuous across the parts
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    normals = shading_normals(v, f, regions, original, on_original * diag)
    scene = trimesh.Scene()
    for part in parts:
        pv, pn, pf, puv = _vertices_of_corners(v, normals, part.faces, part.uv)
        mr_image, roughness, metallic = pbr_factors(part.metallic_roughness, part.uv, part.roughness, part.metallic)
        material = trimesh.visual.material.PBRMaterial(
            name=part.name, baseColorTexture=_pil8(part.base_color),
            metallicRoughnessTexture=None if mr_image is None else _pil8(mr_image),
            roughnessFactor=roughness, metallicFactor=metallic)
        mesh = trimesh.Trimesh(pv, pf, vertex_normals=pn, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=puv, material=material))
        scene.add_geometry(mesh, geom_name=part.name, node_name=part.name)
    with atomic_path(path) as tmp:
        tmp.write_bytes(scene.export(file_type="glb", include_normals=True))
        # never put a broken GLB in place, nor one whose new material reads wrong in viewers
        problems = glb_problems(tmp) + constant_channel_problems(tmp, materials=("new",))
        if problems:
            raise Failure(f"the GLB written for {path.name} is malformed: {'; '.join(problems[:3])}")
    result = GLBExport(path, {p.name: len(p.faces) for p in parts})

    # ---------------- side files ----------------
    stem = Path(texture_dir) / path.stem if texture_dir is not None else path.with_suffix("")
    for part in parts:
        for kind, image in (("base_color", part.base_color), ("metallic_roughness", part.metallic_roughness)):
            name = f"{part.name}_{kind}"
            if texture_format is not None:
                result.textures[name] = _write_side(name, image, stem, texture_format)
            if part.from_source and not _exact_steps(image, 255):
                result.quantised.append(name)
                full = "png16" if _exact_steps(image, 65535) else "exr"
                result.textures[name + "_full"] = _write_side(name + "_full", image, stem, full)
    return result
