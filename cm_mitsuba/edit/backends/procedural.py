"""The embedded backend: a procedural stand-in for a 2D editor plus an image-to-3D generator.

For any closed mesh M_o and edit spec it builds the edited reference mesh M_e from signed
distance grids (:mod:`cm_mitsuba.edit.shapes`), colours it, and plays both generator roles:

* as the **editor** it returns M_e (in M_o's frame) rendered from the reference camera, the
  "edited image" a 2D model would have produced;
* as the **lifter** it returns M_e the way a generator would: re-meshed everywhere, placed in
  a frame of its own by a seeded random similarity (rotation <= 45 deg, scale 0.5-2,
  translation <= half the bounding diagonal), with per-vertex colours that follow M_o's
  texture on the kept surface and are *shifted* (hue rotated, brighter, striped) on the new
  surface, so alignment and texture harmonisation both have real work to do.

Editor and lifter share one cached build per (mesh, spec), and the ground truth (the
similarity, the :class:`~cm_mitsuba.edit.shapes.ProceduralEdit` steps) is exposed as
:attr:`ProceduralBackend.ground_truth`.  The image passed to the lifter is not looked at.

Operations (``direction`` / ``point`` pick the spot; by default the surface point facing
the camera, so the edit shows in the reference view; ``mismatch`` offsets the generated
surface as an imperfect generator would):

==========  ================================================================================
insert      :func:`cm_mitsuba.edit.shapes.insertion` of a primitive ``kind`` of tip ``size``.
delete      the *part* at the spot is cut away: everything above the plane through the lowest
            surface point of the rim (``radius`` around the local mean normal), and at least
            ``depth`` deep, is removed with a rounded (smooth-maximum) edge.  On a protrusion
            this removes it; on a smooth body it leaves a shallow flat facet or pocket.  With no
            spot given, the spot is the most prominent protrusion tip facing the camera
            (:func:`~cm_mitsuba.edit.shapes.protrusion_tips`); with no ``radius``, the largest
            radius that removes one part (:func:`part_radius`).
replace     delete as above, then insert a primitive ``kind`` (default cone) on the cut facet.
drag        per arrow, as in the paper a deletion followed by an insertion: the part under the
            arrow's start is cut away as for delete and re-attached, rigidly carried, where the
            arrow ends (its flat base sunk by the same depth, its axis turned by the minimal
            rotation between the two local normals).  Both ends are found by casting the
            pixels' camera rays onto M_o; an end off the object snaps to the surface vertex
            closest to its ray.
==========  ================================================================================

Approximations: the removed part is a cylinder-bounded cap, not a segmented semantic part;
on a curved body the spot a part leaves is flattened rather than restored; colours on M_e
are nearest-surface lookups into M_o, so sharp texture edges are resampled at M_e's vertices.
"""
from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
from scipy import ndimage

from .. import shapes as P
from ...mesh.core import closest_points, unique_rows
from ...mesh.objects import TexturedMesh
from ...config import typed_config
from ...spec import EditSpec, Operation, SpecError
from ...render.cameras import camera_rays
from ...render.passes import ray_cast
from .base import check_options, check_reference_image, reference_view

NEW_SURFACE_FRAC = 0.01   # M_e vertices farther than this (x diagonal) from M_o are new surface
STRIPE_FRAC = 0.025       # stripe period on the new surface (x diagonal)
HUE_SHIFT_DEG = 60.0
BRIGHTNESS = 1.25
CACHE_SIZE = 4  # builds hold their distance grids (tens of MB each)


@dataclass(repr=False)
class ProceduralResult:
    """One procedural build, with its ground truth.

    ===============  ==================================================================
    ``reference``    M_e in M_o's frame, with ``vertex_colors``.
    ``lifted``       M_e in the generator's frame (``transform`` applied): the lift.
    ``transform``    4x4 similarity from M_o's frame to the generator's frame.
    ``edits``        the :class:`~cm_mitsuba.edit.shapes.ProceduralEdit` steps: one for
                     insert/delete, deletion then insertion for replace and per drag arrow.
    ``new_mask``     (V,) bool per M_e vertex: new surface (its colours are shifted).
    ``operation``    the spec's operation.
    ``image``        the edited image (sRGB), once the editor has rendered it.
    ===============  ==================================================================
    """

    reference: TexturedMesh
    lifted: TexturedMesh
    transform: np.ndarray
    edits: list
    new_mask: np.ndarray
    operation: Operation
    image: np.ndarray | None = None

    def __repr__(self) -> str:
        return (f"ProceduralResult({self.operation}, reference={len(self.reference.vertices)}v, "
                f"new={int(self.new_mask.sum())}v, steps={[e.operation for e in self.edits]}, "
                f"scale={np.cbrt(np.linalg.det(self.transform[:3, :3])):.3g})")


# ----------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------

def _doc(default, text: str):
    return field(default=default, metadata={"doc": text})


def _check_fraction(name: str, value: float, hi: float, zero: bool = False) -> None:
    if not (0 <= value if zero else 0 < value) or not value <= hi:
        raise ValueError(f"{name} must lie in {'[' if zero else '('}0, {hi}] (a fraction of the bounding diagonal), "
                         f"got {value}")


@dataclass(frozen=True)
class ProceduralConfig:
    """The procedural edit's parameters (lengths as fractions of M_o's bounding diagonal), checked.

    ===========  ====================================================================
    kind         primitive to insert: cylinder, cone, sphere, box or handle
                 (default: cone for a replace, else cylinder)
    direction    3-vector from the centroid towards the edit spot (default: towards the camera)
    point        3D point, snapped to the surface, where the edit sits (overrides direction)
    size         the inserted part's height (default 0.2)
    radius       radius of the removed part (delete/replace/drag); default: the largest that
                 removes one protrusion (:func:`part_radius`; 0.15 for a drag)
    depth        least cut depth below the spot (delete/replace/drag) (default 0.03)
    blend        fillet radius (default 0.03)
    resolution   marching-cubes cells along the longest axis, 16-512 (default 96)
    spp          samples per pixel of the edited image (default 16)
    mismatch     offset of the generated surface from the exact edit, |mismatch| <= 0.02
                 (default 0): a generator that does not reproduce the kept surface exactly
    ===========  ====================================================================

    Read from JSON by the package's one parser (:func:`~cm_mitsuba.config.typed_config`):
    ``spec.fusion``'s procedural keys merged with the options of the ``procedural`` editor and
    lifter (:meth:`of`).
    """

    kind: str | None = _doc(None, "primitive to insert: cylinder, cone, sphere, box or handle "
                                  "(insert: cylinder, replace: cone)")
    direction: tuple[float, float, float] | None = _doc(
        None, "3-vector from the centroid towards the edit spot (default: towards the camera)")
    point: tuple[float, float, float] | None = _doc(
        None, "3D point, snapped to the surface, where the edit sits (overrides direction)")
    size: float = _doc(0.2, "inserted part's height over the bounding diagonal (default 0.2)")
    radius: float | None = _doc(None, "radius of the removed part (delete/replace/drag) over the diagonal "
                                      "(default: the largest that removes one protrusion, see part_radius)")
    depth: float = _doc(0.03, "least cut depth below the spot (delete/replace/drag) over the diagonal (default 0.03)")
    blend: float = _doc(0.03, "fillet radius over the diagonal (default 0.03)")
    resolution: int = _doc(96, "marching-cubes cells along the longest axis (default 96)")
    spp: int = _doc(16, "samples per pixel of the edited image (default 16)")
    mismatch: float = _doc(0.0, "offset of the generated surface from the exact edit, over the diagonal "
                                "(default 0; |mismatch| <= 0.02): a generator that does not reproduce the "
                                "kept surface exactly")

    def __post_init__(self):
        if self.kind is not None and self.kind not in P.KINDS:
            raise ValueError(f"kind {self.kind!r} is not one of {', '.join(P.KINDS)}")
        for name in ("direction", "point"):
            v = getattr(self, name)
            if v is not None and (not np.isfinite(v).all() or (name == "direction" and not np.linalg.norm(v) > 0)):
                raise ValueError(f"{name} must be a finite{' non-zero' if name == 'direction' else ''} 3-vector, "
                                 f"got {list(v)}")
        _check_fraction("size", self.size, 1.0)
        if self.radius is not None:
            _check_fraction("radius", self.radius, 0.5)
        _check_fraction("depth", self.depth, 0.5, zero=True)
        _check_fraction("blend", self.blend, 0.2)
        if not abs(self.mismatch) <= P.MAX_OFFSET_FRAC:
            raise ValueError(f"mismatch must lie in [-{P.MAX_OFFSET_FRAC}, {P.MAX_OFFSET_FRAC}] (a fraction of the "
                             f"bounding diagonal), got {self.mismatch}")
        if not 16 <= self.resolution <= 512 or self.spp < 1:
            raise ValueError("resolution must lie in [16, 512] and spp be >= 1")

    @classmethod
    def parse(cls, data: dict, operation: Operation) -> "ProceduralConfig":
        """Checked parameters from JSON values (absent keys take their defaults; ``kind``
        defaults by ``operation``); one :class:`SpecError` naming the problem."""
        config = typed_config(cls, data, "procedural")
        if config.kind is None:
            config = replace(config, kind="cone" if operation is Operation.REPLACE else "cylinder")
        return config

    @classmethod
    def of(cls, spec: EditSpec, own: dict | None = None) -> "ProceduralConfig":
        """The edit's parameters: ``spec.fusion``'s procedural keys, then the options of
        ``spec.editor`` / ``spec.lifter`` where they name ``'procedural'``, then ``own``; two
        sources giving one key different values is a :class:`SpecError`."""
        merged: dict = dict(spec.fusion.procedural)     # unknown keys: typed_config names them
        sources = [b.options for b in (spec.editor, spec.lifter) if b.name == "procedural"] + [own or {}]
        for options in sources:
            for key, value in check_options("procedural", options, PARAMETERS).items():
                if key in merged and json.dumps(merged[key]) != json.dumps(value):
                    raise SpecError(f"procedural option {key!r} is {merged[key]!r} in one place and {value!r} in "
                                    "another; the editor and lifter must describe the same edit")
                merged[key] = value
        return cls.parse(merged, spec.operation)

    def __repr__(self) -> str:
        given = {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}
        return "ProceduralConfig(" + ", ".join(f"{k}={v!r}" for k, v in given.items()) + ")"


#: The procedural backend's options: name -> meaning (from :class:`ProceduralConfig`).
PARAMETERS = {f.name: f.metadata["doc"] for f in fields(ProceduralConfig)}


# ----------------------------------------------------------------------------------------
# Surface queries
# ----------------------------------------------------------------------------------------

def welded(mesh: TexturedMesh) -> tuple[np.ndarray, np.ndarray]:
    """The geometry with vertices of equal position merged (files split them on UV seams)."""
    v, inverse = unique_rows(mesh.vertices, return_inverse=True)
    f = inverse.reshape(-1)[mesh.faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return P.check_closed_mesh(v, f[keep], "the original mesh")


def surface_colors(mesh: TexturedMesh, points: np.ndarray) -> np.ndarray:
    """sRGB colours (N,3) of ``mesh``'s surface at the points closest to ``points``.

    Texture (bilinear, v up as in trimesh/OBJ) if the mesh has one, else barycentric vertex
    colours, else a plain grey.
    """
    if mesh.texture is None and mesh.vertex_colors is None:
        return np.full((len(points), 3), 0.6, np.float32)
    c = closest_points(points, mesh.vertices, mesh.faces)
    face, bary = c.face, c.bary
    if mesh.texture is not None and mesh.uv is not None:
        uv_faces = mesh.uv_faces if mesh.uv_faces is not None else mesh.faces
        uv = np.einsum("nk,nkj->nj", bary, mesh.uv[uv_faces[face]])
        h, w = mesh.texture.shape[:2]
        rows, cols = (1.0 - uv[:, 1]) * h - 0.5, uv[:, 0] * w - 0.5
        return np.stack([ndimage.map_coordinates(mesh.texture[..., k], [rows, cols], order=1, mode="nearest")
                         for k in range(3)], 1).astype(np.float32)
    if mesh.vertex_colors is not None:
        return np.einsum("nk,nkj->nj", bary, mesh.vertex_colors[mesh.faces[face]]).astype(np.float32)
    return np.full((len(points), 3), 0.6, np.float32)


def shifted_colors(colors: np.ndarray, distance: np.ndarray, period: float) -> np.ndarray:
    """What a generator paints on new surface: hue rotated, brighter, striped by ``distance``."""
    axis = np.ones(3) / np.sqrt(3.0)
    t = np.radians(HUE_SHIFT_DEG)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    hue = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k
    stripe = (np.floor(distance / period) % 2)[:, None]
    return np.clip(colors @ hue.T * BRIGHTNESS * (1.0 - 0.25 * stripe), 0, 1).astype(np.float32)


# ----------------------------------------------------------------------------------------
# Parts: what delete / replace / drag remove
# ----------------------------------------------------------------------------------------

def _frame(n: np.ndarray) -> np.ndarray:
    """Rotation whose third column is ``n`` (columns t, b, n, right-handed)."""
    t = np.cross(n, np.eye(3)[np.argmin(np.abs(n))])
    t /= np.linalg.norm(t)
    return np.stack([t, np.cross(n, t), n], 1)


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    axis, c = np.cross(a, b), float(np.clip(a @ b, -1, 1))
    s = np.linalg.norm(axis)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = _frame(a)[:, 0]  # opposite: half a turn about any perpendicular
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def _part_extent(vertices: np.ndarray, faces: np.ndarray, point: np.ndarray, radius: float
                 ) -> tuple[np.ndarray, float, float]:
    """Around ``point``: the mean face normal within ``radius``, and the heights (along it) of
    the rim's lowest point and of the highest point within the radius."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)
    near = np.linalg.norm((a + b + c) / 3 - point, axis=1) < radius
    n = fn[near].sum(0) if near.any() else fn[np.argmin(np.linalg.norm((a + b + c) / 3 - point, axis=1))]
    n = n / np.linalg.norm(n)
    q = vertices - point
    h = q @ n
    rho = np.linalg.norm(q - h[:, None] * n, axis=1)
    inside = (rho <= radius) & (h > -radius)  # this sheet only, not the far side of the body
    rim = inside & (rho >= 0.75 * radius)
    low = float(h[rim if rim.any() else inside].min()) if inside.any() else 0.0
    top = float(h[inside].max()) if inside.any() else 0.0
    return n, low, top


def part_cutter(vertices: np.ndarray, faces: np.ndarray, point: np.ndarray, radius: float,
                depth: float) -> P.Primitive:
    """The cylinder that bounds the part at ``point``: axis along the mean face normal within
    ``radius``, radius ``radius``, flat base at the lowest rim point (and >= ``depth`` deep)."""
    n, low, top = _part_extent(vertices, faces, point, radius)
    base = min(low, -depth)
    return P.Primitive("cylinder", point + base * n, _frame(n), top - base + 0.5 * radius, radius, 0.0)


#: A part that delete may remove: at most this share of the body's volume, standing at least
#: this many radii above its base (a slab of a smooth body stands far less).
PART_MAX_VOLUME = 0.04
PART_MIN_HEIGHT = 0.6
#: Prominence (procedural.protrusion_tips) from which a spot counts as a protrusion's tip.
TIP_PROMINENCE = 0.35


def part_radius(vertices: np.ndarray, faces: np.ndarray, point: np.ndarray, depth: float) -> float:
    """The radius of the part to delete at ``point``: the largest that removes one protrusion.

    Radii from 3% to 20% of the diagonal are tried; a radius qualifies when the cut
    (:func:`part_cutter`) removes at most ``PART_MAX_VOLUME`` of the body and what it removes
    stands at least ``PART_MIN_HEIGHT`` radii above its base. Where nothing sticks out (a
    smooth body), the cut is a facet: the largest radius up to 15% within the volume bound.
    """
    import manifold3d

    def solid(v, f):
        return manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.ascontiguousarray(v, np.float64),
                                                     tri_verts=np.ascontiguousarray(f, np.uint64)))

    diag = P.bounding_diagonal(vertices)
    body = solid(vertices, faces)
    volume = body.volume()
    part, facet = None, 0.03 * diag
    for frac in (0.03, 0.04, 0.055, 0.075, 0.1, 0.13, 0.15, 0.2):
        cutter = part_cutter(vertices, faces, point, frac * diag, depth)
        if (body ^ solid(*cutter.mesh(48))).volume() > PART_MAX_VOLUME * volume:
            break
        _, low, top = _part_extent(vertices, faces, point, frac * diag)
        if top - low >= PART_MIN_HEIGHT * frac * diag:      # it stands out of the rim: a part
            part = frac * diag
        if frac <= 0.15:
            facet = frac * diag
    return part if part is not None else facet


def _smooth_cut(values: np.ndarray, cutter: np.ndarray, k: float) -> np.ndarray:
    """``values`` minus the solid ``cutter`` with a rounded edge (smooth maximum)."""
    return -P.smooth_union(-values, cutter, k)


def _grid(v, f, pad: float, resolution: int, blend: float) -> P.DistanceGrid:
    return P.body_grid_sdf(v, f, v.min(0) - pad, v.max(0) + pad, resolution, blend)


def _spot(v: np.ndarray, f: np.ndarray, params: ProceduralConfig, spec: EditSpec) -> P.SurfacePoint:
    """Where the edit sits: ``point`` snapped, the ray along ``direction``; else, for a deletion,
    the most prominent protrusion tip facing the camera, and the camera's side otherwise."""
    if params.point is not None:
        c = closest_points(np.asarray(params.point)[None], v, f)
        closest, face, bary = c.point, c.face, c.bary
        n = (P.vertex_normals(v, f)[f[face[0]]] * bary[0][:, None]).sum(0)
        return P.SurfacePoint(closest[0], n / np.linalg.norm(n))
    direction = params.direction
    if direction is None:
        camera = np.asarray(spec.camera.origin, np.float64)
        if spec.operation in (Operation.DELETE, Operation.REPLACE):
            facing = [t for t, prominence in P.protrusion_tips(v, f) if prominence >= TIP_PROMINENCE
                      and (camera - t.point) @ t.normal > 0]
            if facing:
                return facing[0]
        direction = camera - v.mean(0)
    return P.surface_point(v, f, direction=direction)


def edit_focus(original: TexturedMesh, spec: EditSpec, params: ProceduralConfig) -> P.SurfacePoint | None:
    """Where an edit of ``spec`` will sit before any camera is known (for framing one): the
    ``point`` or ``direction`` given, or a deletion's most prominent protrusion; else None."""
    v, f = welded(original)
    if params.point is not None or params.direction is not None:
        return _spot(v, f, params, spec)
    if spec.operation in (Operation.DELETE, Operation.REPLACE):
        tips = [t for t, prominence in P.protrusion_tips(v, f) if prominence >= TIP_PROMINENCE]
        return tips[0] if tips else None
    return None


def _render_in_scene(spec: EditSpec, reference: TexturedMesh, spp: int) -> np.ndarray:
    """The spec's scene, rendered with its object replaced by ``reference`` (linear RGB)."""
    import tempfile

    from ...render.scene import load_scene, render_scene, scene_object, write_reference_scene

    with tempfile.TemporaryDirectory(prefix="cm_scene_") as tmp:
        path = write_reference_scene(tmp, scene_object(spec.scene, spec.object, spec.scene_params), reference)
        return render_scene(load_scene(path, spec.scene_params), spp)


def _edit(original, region, reference_sdf: P.DistanceGrid, operation: Operation, at: P.SurfacePoint, part: P.Primitive,
          blend: float, exact: P.Field | None = None) -> P.ProceduralEdit:
    reference = reference_sdf.extract()
    reach = float(np.linalg.norm(region[0] - at.point, axis=1).max())
    return P.ProceduralEdit(original, region, reference, operation, at, part,
                            reach + 2 * blend + 2 * reference_sdf.spacing, reference_sdf, exact=exact)


# ----------------------------------------------------------------------------------------
# Operations (each returns the ProceduralEdit steps and a map from M_e points to the
# M_o points whose colours they carry)
# ----------------------------------------------------------------------------------------

def _insert(v, f, params, spec, diag):
    edit = P.insertion(v, f, params.kind, point=_spot(v, f, params, spec), size=params.size,
                       blend=params.blend, resolution=params.resolution)
    return [edit], None


def _cut_step(v, f, body: P.DistanceGrid, cutter: P.Primitive, at, k: float,
              exact_body: P.Field | None = None) -> P.ProceduralEdit:
    """``body`` cut by ``cutter``; ``exact_body``, the field ``body`` samples, gives the step's exact one."""
    cut = _smooth_cut(body.values, cutter.signed_distance(body.points()).reshape(body.values.shape), k)
    exact = None if exact_body is None else (lambda x: _smooth_cut(exact_body(x), cutter.signed_distance(x), k))
    return _edit((v, f), cutter.mesh(64), P.DistanceGrid(cut, body.origin, body.spacing, body.band), Operation.DELETE,
                 at, cutter, k, exact)


def _delete(v, f, params, spec, diag, then_insert: bool = False):
    at = _spot(v, f, params, spec)
    radius = params.radius * diag if params.radius is not None else \
        part_radius(v, f, at.point, params.depth * diag)
    cutter = part_cutter(v, f, at.point, radius, params.depth * diag)
    k = params.blend * diag
    extra = params.size * diag if then_insert else 0.0
    body = _grid(v, f, 0.06 * diag + k + extra, params.resolution, k)
    steps = [_cut_step(v, f, body, cutter, at, k, P.exact_distance(v, f))]
    if then_insert:
        cut = steps[0]
        base = P.SurfacePoint(cutter.origin.copy(), cutter.rotation[:, 2].copy())
        prim = P.place_primitive(params.kind, *cut.reference, base, params.size * diag)
        sdf = cut.reference_sdf.union(prim, k)
        steps.append(_edit(cut.reference, prim.mesh(), sdf, Operation.INSERT, base, prim, k,
                           P.exact_union(cut.exact, prim, k)))
    return steps, None


def _replace(v, f, params, spec, diag):
    return _delete(v, f, params, spec, diag, then_insert=True)


def _drag(v, f, params, spec, diag):
    view = reference_view(spec.camera)
    pixels = np.array([[a.start, a.end] for a in spec.arrows], np.float64).reshape(-1, 2)
    origins, directions = camera_rays(view, pixels)
    hits, valid = ray_cast(v, f, origins, directions)
    r = (params.radius if params.radius is not None else 0.15) * diag
    depth, k = params.depth * diag, params.blend * diag
    moves = []
    for i, arrow in enumerate(spec.arrows):
        if not valid[2 * i]:
            raise SpecError(f"drag arrow {i} starts at pixel {tuple(arrow.start)}, which is off the object in the "
                            "reference view; start each arrow on the part to move")
        start = hits[2 * i]
        end = hits[2 * i + 1]
        if not valid[2 * i + 1]:  # dragged into the air: the surface vertex nearest the ray
            o, d = origins[2 * i + 1], directions[2 * i + 1]
            q = v - o
            end = v[np.argmin(np.linalg.norm(q - np.maximum(q @ d, 0)[:, None] * d, axis=1))]
        source = part_cutter(v, f, start, r, depth)
        target = part_cutter(v, f, end, r, depth)
        rot = minimal_rotation(source.rotation[:, 2], target.rotation[:, 2])
        moves.append((source, target, rot))
    body = _grid(v, f, 0.06 * diag + k + max(s.height for s, _, _ in moves), params.resolution, k)
    points = body.points()
    field, original, steps, carried = body, (v, f), [], []
    for source, target, rot in moves:
        at = P.SurfacePoint(source.origin, source.rotation[:, 2])
        cut = _cut_step(*original, field, source, at, k)
        # The part, carried rigidly: x -> rot (x - source.origin) + target.origin.
        back = (points - target.origin) @ rot + source.origin
        part = np.maximum(field.sample(back), source.signed_distance(back)).reshape(field.values.shape)
        part_sdf = P.DistanceGrid(part, field.origin, field.spacing, field.band)
        moved = P.Primitive("cylinder", target.origin, rot @ source.rotation, source.height, source.radius, 0.0)
        union = P.DistanceGrid(P.smooth_union(cut.reference_sdf.values, part, k), field.origin, field.spacing, field.band)
        seam = P.SurfacePoint(target.origin, target.rotation[:, 2])
        steps += [cut, _edit(cut.reference, part_sdf.extract(), union, Operation.INSERT, seam, moved, k)]
        carried.append((part_sdf, cut.reference_sdf, source.origin, target.origin, rot))
        field, original = union, steps[-1].reference

    def colour_points(x: np.ndarray) -> np.ndarray:
        """Points on the moved parts take their colours from where the parts came from."""
        src = x.copy()
        for part_sdf, rest_sdf, s0, t0, rot in carried:
            on_part = part_sdf.sample(x) < rest_sdf.sample(x)
            src[on_part] = (x[on_part] - t0) @ rot + s0
        return src

    return steps, colour_points


_STEPS = {Operation.INSERT: _insert, Operation.DELETE: _delete, Operation.REPLACE: _replace, Operation.DRAG: _drag}


# ----------------------------------------------------------------------------------------
# Build (cached) and the backend object
# ----------------------------------------------------------------------------------------

_CACHE: OrderedDict[str, ProceduralResult] = OrderedDict()


def _key(original: TexturedMesh, spec: EditSpec, params: ProceduralConfig) -> str:
    h = hashlib.blake2b(digest_size=20)
    for a in (original.vertices, original.faces, original.uv, original.uv_faces, original.texture,
              original.vertex_colors):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    h.update(json.dumps({"params": asdict(params), "operation": spec.operation, "seed": spec.seed,
                         "arrows": [[a.start, a.end] for a in spec.arrows], "camera": vars(spec.camera)},
                        sort_keys=True, default=lambda x: np.asarray(x).tolist()).encode())
    return h.hexdigest()


def build(original: TexturedMesh, spec: EditSpec, params: ProceduralConfig) -> ProceduralResult:
    """The procedural M_e for ``original`` and ``spec`` (parameters from :meth:`ProceduralConfig.of`),
    cached so that the editor and the lifter see the same build."""
    key = _key(original, spec, params)
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    v, f = welded(original)
    diag = P.bounding_diagonal(v)
    steps, colour_points = _STEPS[spec.operation](v, f, params, spec, diag)
    if params.mismatch:
        steps[-1] = P.mismatched(steps[-1], params.mismatch, "offset")
    ev, ef = steps[-1].reference
    # ---- colours: M_o's on kept surface, shifted and striped on new surface ------------
    distance = closest_points(ev, v, f).distance
    new = distance > NEW_SURFACE_FRAC * diag
    colors = surface_colors(original, ev if colour_points is None else colour_points(ev))
    colors[new] = shifted_colors(colors[new], distance[new], STRIPE_FRAC * diag)
    reference = TexturedMesh(ev, ef, vertex_colors=colors)
    # ---- the generator's own frame ------------------------------------------------------
    transform = P.random_similarity(spec.seed, diagonal=diag)
    lifted = TexturedMesh(P.apply_transform(ev, transform), ef, vertex_colors=colors)
    result = ProceduralResult(reference, lifted, transform, steps, new, spec.operation)
    _CACHE[key] = result
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return result


class ProceduralBackend:
    """The procedural editor *and* lifter (one class: both roles read the same cached build).

    Options (also read from ``spec.fusion``): :class:`ProceduralConfig`.  After ``edit`` or
    ``lift``, :attr:`ground_truth` holds the :class:`ProceduralResult` used.
    """

    name = "procedural"
    OPTIONS = PARAMETERS

    def __init__(self, options: dict | None = None):
        self.options = check_options(self.name, options or {}, PARAMETERS)
        self.ground_truth: ProceduralResult | None = None

    def result(self, spec: EditSpec, original: TexturedMesh) -> ProceduralResult:
        """The (cached) build for this mesh and spec; also stored as :attr:`ground_truth`."""
        self.ground_truth = build(original, spec, ProceduralConfig.of(spec, self.options))
        return self.ground_truth

    def focus(self, spec: EditSpec, original: TexturedMesh) -> P.SurfacePoint | None:
        """Where the edit will sit, for framing a reference camera the spec leaves open."""
        return edit_focus(original, spec, ProceduralConfig.of(spec, self.options))

    def edit(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh,
             mask: np.ndarray | None = None) -> np.ndarray:
        check_reference_image(image, spec)
        result = self.result(spec, original)
        if result.image is None:
            from ...io.color import to_srgb
            from ...render.passes import mitsuba_mesh, render_pbr

            spp = ProceduralConfig.of(spec, self.options).spp
            if spec.object:     # the edit as it looks in its scene: M_e in place of the object
                result.image = to_srgb(_render_in_scene(spec, result.reference, spp))
            else:
                result.image = to_srgb(render_pbr(mitsuba_mesh(result.reference), reference_view(spec.camera),
                                                  spp=spp)["rgb"])
        return result.image.copy()

    def lift(self, image: np.ndarray, spec: EditSpec, original: TexturedMesh) -> TexturedMesh:
        lifted = self.result(spec, original).lifted
        return TexturedMesh(lifted.vertices, lifted.faces, vertex_colors=lifted.vertex_colors)

    def __repr__(self) -> str:
        return f"ProceduralBackend(options={self.options})"
