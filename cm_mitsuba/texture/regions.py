"""Which faces of the fused mesh keep the original texture, and initial colours for the rest.

CraftMesh (Sec. 3.2.2) splits the fused mesh M_t into the preserved region
M_t^pr, faces copied unchanged from the original M_o (their UVs and texels carry
over untouched), and the new region M_t^new: the edited-region faces M_r, the
faces the Boolean cut, and the re-meshed band. The new region starts from colours
transferred from a textured mesh (:func:`transfer_colors`) or projected from the
edited reference image (:func:`project_reference_image`) and is then harmonised.

Colours are display (sRGB) values in [0, 1], as in
:class:`~cm_mitsuba.mesh.objects.TexturedMesh`; UVs follow its convention (v up, so
image row = (1 - v) * H). Pure numpy + libigl; Mitsuba is imported only for the
optional occlusion test.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import BadInput
from ..mesh.core import closest_points, verbatim_faces
from ..mesh.objects import GREY, TexturedMesh

__all__ = ["TextureDataError", "TextureRegions", "texture_regions", "corner_uv", "sample_texture", "bilinear_texels",
           "closest_surface_points", "transfer_colors", "project_reference_image", "GREY"]

#: Colour given to meshes without texture or vertex colours (render.py's default grey).


class TextureDataError(BadInput):
    """Texture data cannot be used as given; the message says why and what to pass instead."""


# ----------------------------------------------------------------------------
#  Input checks
# ----------------------------------------------------------------------------

def _points(points, name: str = "points") -> np.ndarray:
    p = np.array(points, dtype=np.float64, copy=True)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TextureDataError(f"{name} must have shape (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise TextureDataError(f"{name} holds NaN or infinite values; pass finite coordinates")
    return p


def _mesh_arrays(vertices, faces, name: str) -> tuple[np.ndarray, np.ndarray]:
    v = _points(vertices, f"{name} vertices")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise TextureDataError(f"{name} faces must be an integer array of shape (F, 3), got {f.dtype} {f.shape}")
    f = f.astype(np.int64)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise TextureDataError(f"{name} faces index outside [0, {len(v)})")
    return v, f


def _checked_mesh(mesh, name: str) -> TexturedMesh:
    if not isinstance(mesh, TexturedMesh):
        raise TypeError(f"{name} must be a cm_mitsuba.mesh.objects.TexturedMesh (see io.load_mesh), "
                        f"got {type(mesh).__name__}")
    if (mesh.texture is not None or mesh.metallic_roughness is not None) and mesh.uv is None:
        raise TextureDataError(f"{name} has a texture image but no UVs, so texels cannot be placed on the "
                               "surface; give it UVs or drop the texture (vertex colours work without UVs)")
    return mesh


# ----------------------------------------------------------------------------
#  Preserved / new faces
# ----------------------------------------------------------------------------

@dataclass(frozen=True, repr=False)
class TextureRegions:
    """The fused mesh's faces split into M_t^pr (texture carries over) and M_t^new.

    =================  ==============================================================
    preserved_faces    (P,) int64 indices of fused faces that are exactly faces of M_o
    original_faces     (P,) int64 the M_o face each preserved face copies
    corner_map         (P,3) int64: corner k of fused face ``preserved_faces[p]`` is corner
                       ``corner_map[p, k]`` of ``original_faces[p]`` (faces may be rotated)
    new_faces          (N,) int64 indices of every other fused face
    n_faces            number of fused faces (P + N)
    =================  ==============================================================
    """
    preserved_faces: np.ndarray
    original_faces: np.ndarray
    corner_map: np.ndarray
    new_faces: np.ndarray
    n_faces: int

    @property
    def preserved_mask(self) -> np.ndarray:
        """(F,) bool over the fused faces."""
        mask = np.zeros(self.n_faces, bool)
        mask[self.preserved_faces] = True
        return mask

    def __repr__(self) -> str:
        return (f"TextureRegions(faces={self.n_faces}, preserved={len(self.preserved_faces)}, "
                f"new={len(self.new_faces)})")


def texture_regions(fused_vertices, fused_faces, original: TexturedMesh) -> TextureRegions:
    """Preserved faces of the fused mesh (exact copies of original faces) and the new ones.

    A fused face is preserved when its three corner positions equal, bit for bit (``-0.0``
    counts as ``0.0``), the corners of an M_o face in the same cyclic order. Positions are
    compared, not indices, so UV-seam vertex splits and the Boolean's re-indexing do not
    matter; a Boolean or re-meshing step that moved a vertex by one ulp makes its faces new.
    """
    v_t, f_t = _mesh_arrays(fused_vertices, fused_faces, "fused mesh")
    v_o, f_o = _mesh_arrays(original.vertices, original.faces, "original")
    match, corner_map = verbatim_faces(v_t, f_t, v_o, f_o)
    preserved = np.flatnonzero(match >= 0)
    return TextureRegions(preserved, match[preserved], corner_map[preserved], np.flatnonzero(match < 0), len(f_t))


def corner_uv(mesh: TexturedMesh, faces: np.ndarray | None = None) -> np.ndarray:
    """(F,3,2) UV of every face corner (``uv_faces`` respected), for all faces or ``faces``."""
    if mesh.uv is None:
        raise TextureDataError("this mesh has no UVs; give it UVs or bake its colours instead")
    idx = mesh.uv_faces if mesh.uv_faces is not None else mesh.faces
    return mesh.uv[idx if faces is None else idx[np.asarray(faces, np.int64)]]


# ----------------------------------------------------------------------------
#  Texture lookups and colour transfer
# ----------------------------------------------------------------------------

def bilinear_texels(x: np.ndarray, y: np.ndarray, w: int, h: int, wrap: str = "clamp"):
    """The texels a bilinear lookup at image coordinates ``x`` (right) and ``y`` (row), in texels,
    reads: ``((x0, x1), (y0, y1), fx, fy)``, column and row indices and the weights of the second
    ones. ``wrap`` is ``'repeat'`` or ``'clamp'``."""
    x, y = np.asarray(x, np.float64) - 0.5, np.asarray(y, np.float64) - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    if wrap == "repeat":
        return (x0 % w, (x0 + 1) % w), (y0 % h, (y0 + 1) % h), fx, fy
    return (np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)), (np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)), fx, fy


def sample_texture(image: np.ndarray, uv: np.ndarray, wrap: str = "repeat") -> np.ndarray:
    """Bilinear lookup of ``image`` (H,W[,C]) at ``uv`` (N,2) (v up; texel centres at half
    integers): (N,C) float32. ``wrap`` is ``'repeat'`` (glTF's and OBJ's default) or ``'clamp'``."""
    img = np.asarray(image, np.float32)
    img = img[..., None] if img.ndim == 2 else img
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise TextureDataError(f"texture must be an (H,W) or (H,W,C) image, got shape {img.shape}")
    if wrap not in ("repeat", "clamp"):
        raise TextureDataError(f"wrap must be 'repeat' or 'clamp', got {wrap!r}")
    h, w = img.shape[:2]
    xs, ys, fx, fy = bilinear_texels(uv[:, 0] * w, (1.0 - uv[:, 1]) * h, w, h, wrap)
    fx, fy = fx[:, None], fy[:, None]
    top = img[ys[0], xs[0]] * (1 - fx) + img[ys[0], xs[1]] * fx
    bottom = img[ys[1], xs[0]] * (1 - fx) + img[ys[1], xs[1]] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def closest_surface_points(points, vertices, faces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point, ``(face index (N,), barycentrics (N,3), squared distance (N,))`` of the closest
    point on the triangle mesh (libigl's AABB tree)."""
    p = _points(points)
    v, f = _mesh_arrays(vertices, faces, "surface")
    if len(f) == 0:
        raise TextureDataError("the source mesh has no faces")
    c = closest_points(p, v, f)
    return c.face, c.bary, c.squared


def _pbr_channels(source: TexturedMesh, face: np.ndarray, bary: np.ndarray, wrap: str) -> np.ndarray:
    """(N,2) roughness, metallic: the glTF texture (G, B) times the factors, or the factors."""
    n = len(face)
    if source.metallic_roughness is not None:
        uv = (bary[:, :, None] * corner_uv(source, face)).sum(1)
        mr = sample_texture(source.metallic_roughness, uv, wrap)
        return np.stack([mr[:, 1] * source.roughness, mr[:, 2] * source.metallic], axis=1)
    return np.tile(np.float32([source.roughness, source.metallic]), (n, 1))


def transfer_colors(points, source: TexturedMesh, pbr: bool = False, wrap: str = "repeat") -> np.ndarray:
    """Colours (N,3), or (N,5) = RGB + roughness + metallic with ``pbr``, of the closest surface points.

    The colour is the source's texture at the barycentric blend of the closest face's corner
    UVs (bilinear), else its interpolated vertex colours, else constant :data:`GREY`.
    """
    src = _checked_mesh(source, "source")
    p = _points(points)
    face, bary, _ = closest_surface_points(p, src.vertices, src.faces)
    if src.texture is not None:
        uv = (bary[:, :, None] * corner_uv(src, face)).sum(1)
        rgb = sample_texture(src.texture, uv, wrap)
    elif src.vertex_colors is not None:
        rgb = (bary[:, :, None] * src.vertex_colors[src.faces[face]]).sum(1)
    else:
        rgb = np.full((len(p), 3), GREY)
    rgb = np.asarray(rgb, np.float32)
    return np.concatenate([rgb, _pbr_channels(src, face, bary, wrap)], axis=1) if pbr else rgb


# ----------------------------------------------------------------------------
#  Projection of the edited reference image
# ----------------------------------------------------------------------------

def _pixel_coordinates(points: np.ndarray, view) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (x right, y down, in the crop if any) and camera depth.

    Mirrors Mitsuba's ``look_at`` frame (x = left, y = up, z = forward) and its perspective
    sensor with ``fov_axis='smaller'``.
    """
    o = np.asarray(view.origin, np.float64)
    d = np.asarray(view.target, np.float64) - o
    d /= np.linalg.norm(d)
    left = np.cross(np.asarray(view.up, np.float64), d)
    left /= np.linalg.norm(left)
    up = np.cross(d, left)
    q = points - o
    xc, yc, zc = q @ left, q @ up, q @ d
    aspect = view.width / view.height
    tan = np.tan(np.radians(view.fov) / 2)
    tan_x, tan_y = (tan * aspect, tan) if aspect > 1 else (tan, tan / aspect)
    with np.errstate(divide="ignore", invalid="ignore"):
        px = view.width * (0.5 - 0.5 * xc / (zc * tan_x))
        py = view.height * (0.5 - 0.5 * yc / (zc * tan_y))
    if view.crop is not None:
        px, py = px - view.crop[0], py - view.crop[1]
    return px, py, zc


def _unoccluded(points: np.ndarray, view, occluder) -> np.ndarray:
    """Shadow rays from each point to the camera against the occluder mesh (Mitsuba ray tests)."""
    import mitsuba as mi

    from ..mesh.core import to_mitsuba

    v, f = _mesh_arrays(*occluder, "occluder")
    scene = mi.load_dict({"type": "scene", "occluder": to_mitsuba(v, f)})
    o = np.asarray(view.origin, np.float64)
    to_cam = o - points
    dist = np.linalg.norm(to_cam, axis=1)
    d = to_cam / np.maximum(dist, 1e-300)[:, None]
    # Start a little off the surface: the points usually lie on the occluder itself.
    eps = 1e-4 * float(np.linalg.norm(v.max(0) - v.min(0)))
    start = points + eps * d
    ray = mi.Ray3f(mi.Point3f(*(start[:, k].astype(np.float32) for k in range(3))),
                   mi.Vector3f(*(d[:, k].astype(np.float32) for k in range(3))))
    ray.maxt = mi.Float(np.maximum(dist - 2 * eps, 0.0).astype(np.float32))
    return ~np.asarray(scene.ray_test(ray), bool)


def project_reference_image(points, normals, image: np.ndarray, view,
                            occluder: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Colours of the points seen in ``image`` through ``view``'s pinhole: ``(colors (N,C), visible (N,))``.

    =========  ================================================================
    points     (N,3) surface points
    normals    (N,3) their outward normals (need not be unit length)
    image      (H,W,C) the reference render/edit as seen by ``view`` (its crop, if set)
    view       :class:`cm_mitsuba.render.cameras.View` the image was made with
    occluder   optional ``(vertices, faces)``: points hidden behind it (a ray test from
               the point to the camera) are not visible
    =========  ================================================================

    A point is visible when it lies in front of the camera, inside the image, its normal
    faces the camera and (with ``occluder``) nothing lies between it and the camera.
    Colours are bilinear (clamped at the border); rows of points that are not visible are 0.
    """
    p = _points(points)
    n = _points(normals, "normals")
    if len(n) != len(p):
        raise TextureDataError(f"normals has {len(n)} rows for {len(p)} points")
    img = np.asarray(image, np.float32)
    img = img[..., None] if img.ndim == 2 else img
    w, h = (view.crop[2], view.crop[3]) if view.crop is not None else (view.width, view.height)
    if img.ndim != 3 or img.shape[:2] != (h, w):
        raise TextureDataError(f"image must be ({h}, {w}, C) for this view (its film or crop), got {img.shape}")
    px, py, z = _pixel_coordinates(p, view)
    facing = np.einsum("ij,ij->i", n, np.asarray(view.origin) - p) > 0
    visible = (z > view.near_clip) & facing & (px >= 0) & (px < w) & (py >= 0) & (py < h)
    if occluder is not None and visible.any():
        visible[visible] = _unoccluded(p[visible], view, occluder)
    colors = np.zeros((len(p), img.shape[2]), np.float32)
    if visible.any():
        uv = np.stack([px[visible] / w, 1.0 - py[visible] / h], axis=1)
        colors[visible] = sample_texture(img, uv, wrap="clamp")
    return colors, visible
