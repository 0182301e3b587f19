"""Procedural edits with ground truth, standing in for a real image-to-3D generator.

For a closed mesh M_o this module builds the three meshes CraftMesh's fusion consumes:

* ``region`` M_r: a closed primitive (cylinder, cone, sphere, torus handle) placed at a
  surface point along its normal, sunk into the body so a Boolean union has a proper
  intersection curve; for deletions, a closed cutter enclosing a protrusion.
* ``reference`` M_e: the *edited reference mesh*, i.e. what a generator would return for
  the edited image: the smooth union (or the filled body) re-meshed from a signed distance
  grid by marching cubes, so its tessellation differs from M_o everywhere.
* ``original`` M_o (for deletions: the input with a smooth bump added, so the filled
  surface, the input itself, is known exactly).

Signed distances come from analytic formulas for primitives and from libigl (pseudo-normal
sign, exact on closed manifolds) for meshes, evaluated on a narrow band around the surface
only.  Everything is numpy/scipy/trimesh/skimage/igl; no Dr.Jit.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from skimage import measure

from ..errors import BadInput
from ..fields.sdfgrid import MeshDistance, narrow_band_distance, signed_distance
from ..mesh import objects
from ..mesh.core import checked_arrays, signed_volume, vertex_normals
from ..spec import Operation

Mesh = tuple[np.ndarray, np.ndarray]


class ProceduralError(BadInput):
    """Bad input to a procedural edit (open, empty, non-finite mesh, impossible placement)."""


# ----------------------------------------------------------------------------------------
# Mesh checks and helpers
# ----------------------------------------------------------------------------------------

def check_closed_mesh(vertices, faces, name: str = "mesh") -> Mesh:
    """Validated float64/int64 copies of a closed, edge-manifold, consistently oriented mesh.

    Inward-oriented meshes are flipped (outward normals, positive volume); anything else
    that is wrong raises :class:`ProceduralError` naming the problem and the fix.
    """
    v, f = checked_arrays(vertices, faces, name, ProceduralError)
    if (f[:, 0] == f[:, 1]).any() or (f[:, 1] == f[:, 2]).any() or (f[:, 0] == f[:, 2]).any():
        raise ProceduralError(f"{name}: degenerate faces repeat a vertex; remove them (trimesh process=True)")
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    lo, hi = directed.min(1), directed.max(1)
    _, counts = np.unique(lo * len(v) + hi, return_counts=True)
    if (counts == 1).any():
        raise ProceduralError(f"{name}: the mesh is open ({int((counts == 1).sum())} boundary edges); "
                              "fill the holes (trimesh.repair.fill_holes) or pass a watertight mesh")
    if (counts > 2).any():
        raise ProceduralError(f"{name}: {int((counts > 2).sum())} non-manifold edges; repair the mesh first")
    if len(np.unique(directed[:, 0] * len(v) + directed[:, 1])) != len(directed):
        raise ProceduralError(f"{name}: faces are not consistently oriented; run trimesh.repair.fix_winding")
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f


def bounding_diagonal(vertices: np.ndarray) -> float:
    """Length of the axis-aligned bounding box diagonal."""
    return float(np.linalg.norm(vertices.max(0) - vertices.min(0)))


def mesh_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) from ``points`` (N,3) to a closed mesh."""
    return signed_distance(vertices, faces, points, "pseudonormal")


#: a signed distance (N,3) -> (N,) evaluated exactly at any point, not sampled on a grid
Field = Callable[[np.ndarray], np.ndarray]


def exact_distance(vertices: np.ndarray, faces: np.ndarray) -> Field:
    """A closed mesh's exact signed distance (pseudonormal sign); its tree is built on first use."""
    tree: list[MeshDistance] = []

    def distance(points: np.ndarray) -> np.ndarray:
        if not tree:
            tree.append(MeshDistance(vertices, faces, sign="pseudonormal"))
        return tree[0](np.asarray(points, np.float64))
    return distance


def exact_union(body: Field, part: "Primitive", k: float) -> Field:
    """The exact field of ``body`` smooth-unioned with ``part`` (radius ``k``), as :func:`smooth_union`."""
    return lambda x: smooth_union(body(x), part.signed_distance(x), k)


def _volume_centroid(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = (v[f[:, k]] for k in range(3))
    w = np.einsum("ij,ij->i", a, np.cross(b, c))
    return ((a + b + c) * w[:, None]).sum(0) / (4.0 * w.sum())


def _clean_surface(v: np.ndarray, f: np.ndarray, what: str) -> Mesh:
    """Merged, largest-component, outward-oriented marching-cubes output, checked closed."""
    m = trimesh.Trimesh(v, f, process=True)
    m.update_faces(m.nondegenerate_faces())
    m.remove_unreferenced_vertices()
    n, labels = csgraph.connected_components(sparse.coo_matrix(
        (np.ones(m.faces.size), (np.repeat(m.faces[:, 0], 3), m.faces.ravel())), shape=(len(m.vertices),) * 2))
    if n > 1:
        face_label = labels[m.faces[:, 0]]
        m.update_faces(face_label == np.bincount(face_label).argmax())
        m.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(m)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    try:
        return check_closed_mesh(v, f, what)
    except ProceduralError as exc:
        raise RuntimeError(f"re-meshing produced an invalid surface ({exc}); try another resolution") from None


# ----------------------------------------------------------------------------------------
# Surface points
# ----------------------------------------------------------------------------------------

@dataclass(repr=False)
class SurfacePoint:
    """A point on a surface and its outward unit normal."""

    point: np.ndarray
    normal: np.ndarray

    def __repr__(self) -> str:
        return f"SurfacePoint(point={np.round(self.point, 4).tolist()}, normal={np.round(self.normal, 4).tolist()})"


def _ray_hits(v: np.ndarray, f: np.ndarray, origin: np.ndarray, d: np.ndarray):
    """Möller–Trumbore against every face: (t, face, barycentrics) of the hits with t > 0."""
    a, e1, e2 = v[f[:, 0]], v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
    return t[hit], np.nonzero(hit)[0], np.stack([1 - u[hit] - w[hit], u[hit], w[hit]], 1)


def surface_point(vertices, faces, direction=None, seed: int = 0) -> SurfacePoint:
    """The outermost point where a ray from the volume centroid along ``direction`` leaves the mesh.

    When that ray misses (the centroid lies outside the body), the extreme vertex along
    ``direction`` is used. ``direction=None`` draws a uniformly random direction from ``seed`` (retrying when the
    ray misses).  The normal is the barycentric blend of area-weighted vertex normals.
    """
    v, f = check_closed_mesh(vertices, faces)
    origin = _volume_centroid(v, f)
    rng = np.random.default_rng(seed)
    for _ in range(64):
        d = rng.normal(size=3) if direction is None else np.asarray(direction, np.float64).ravel()
        if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) == 0:
            raise ProceduralError(f"direction must be a finite non-zero 3-vector, got {direction}")
        d = d / np.linalg.norm(d)
        t, face, bary = _ray_hits(v, f, origin, d)
        if len(t):
            k = int(np.argmax(t))
            vn = vertex_normals(v, f)
            n = (vn[f[face[k]]] * bary[k][:, None]).sum(0)
            fn = np.cross(v[f[face[k], 1]] - v[f[face[k], 0]], v[f[face[k], 2]] - v[f[face[k], 0]])
            n = n if n @ fn > 0 else fn
            return SurfacePoint(origin + t[k] * d, n / np.linalg.norm(n))
        if direction is not None:
            # The centroid can lie outside the body (a torus, Bob): take the surface's extreme
            # vertex along the direction instead, where the normal faces that way.
            vn = vertex_normals(v, f)
            k = int(np.argmax((v - origin) @ d))
            if vn[k] @ d > 0:
                return SurfacePoint(v[k].copy(), vn[k] / np.linalg.norm(vn[k]))
            break
    raise ProceduralError(f"the ray from the centroid along {direction} misses the mesh; pick another direction")


def _exposed(v: np.ndarray, f: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,) whether a ray leaving each surface point along its normal escapes the mesh."""
    out = np.zeros(len(points), bool)
    eps = 1e-4 * bounding_diagonal(v)
    for k, (p, n) in enumerate(zip(points, normals)):
        out[k] = len(_ray_hits(v, f, p + eps * n, n)[0]) == 0
    return out


def protrusion_tips(vertices, faces, count: int = 8, radius_frac: float = 0.12, separation_frac: float = 0.15,
                    candidates: int = 3000, seed: int = 0) -> list[tuple[SurfacePoint, float]]:
    """Tips of the parts that stick out of a body (horns, ears, a tail, fins), most prominent first.

    A vertex's prominence is how far it stands out of the centroid of the surface around it
    (within ``radius_frac`` of the diagonal), along its normal, in units of that radius; tips
    are local maxima at least ``separation_frac`` apart whose normal ray leaves the body.
    Returns ``(SurfacePoint, prominence)`` pairs (at most ``count``).
    """
    from scipy.spatial import cKDTree

    v, f = check_closed_mesh(vertices, faces)
    diag = bounding_diagonal(v)
    normals = vertex_normals(v, f)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(v), size=min(candidates, len(v)), replace=False)
    tree = cKDTree(v)
    radius = radius_frac * diag
    score = np.empty(len(pick))
    for k, i in enumerate(pick):
        around = v[tree.query_ball_point(v[i], radius)]
        score[k] = (v[i] - around.mean(axis=0)) @ normals[i] / radius
    order = pick[np.argsort(-score)]
    prominence = dict(zip(pick, score))
    tips: list[tuple[SurfacePoint, float]] = []
    for i in order:
        if prominence[i] <= 0 or len(tips) >= count:
            break
        if any(np.linalg.norm(v[i] - t.point) < separation_frac * diag for t, _ in tips):
            continue
        n = normals[i] / np.linalg.norm(normals[i])
        if _exposed(v, f, v[i][None], n[None])[0]:
            tips.append((SurfacePoint(v[i].copy(), n), float(prominence[i])))
    return tips


# ----------------------------------------------------------------------------------------
# Primitives: analytic signed distances and closed meshes in a local frame (z = normal)
# ----------------------------------------------------------------------------------------

KINDS = ("cylinder", "cone", "sphere", "box", "handle")
MAX_OFFSET_FRAC = 0.02  # largest |offset_frac| mismatched() supports (the grids' exact band)


def _frame(normal: np.ndarray) -> np.ndarray:
    """Rotation whose columns (t, b, n) are a right-handed frame with n = ``normal``."""
    n = normal / np.linalg.norm(normal)
    t = np.cross(n, np.eye(3)[np.argmin(np.abs(n))])
    t /= np.linalg.norm(t)
    return np.stack([t, np.cross(n, t), n], axis=1)


@dataclass(repr=False)
class Primitive:
    """A closed primitive standing on a surface point, its local z along the normal.

    ``height`` is how far its tip stands above the tangent plane and ``sink`` how deep its
    base reaches below it; ``radius`` is the (base / tube) radius, ``major_radius`` and
    ``arc`` (half-angle past the half circle, radians) describe the torus handle.
    """

    kind: str
    origin: np.ndarray
    rotation: np.ndarray
    height: float
    radius: float
    sink: float
    major_radius: float = 0.0
    arc: float = 0.0

    def local(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, np.float64) - self.origin) @ self.rotation

    def world(self, local_points: np.ndarray) -> np.ndarray:
        return local_points @ self.rotation.T + self.origin

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance (negative inside) at ``points`` (N,3)."""
        q = self.local(points)
        rho, z = np.hypot(q[:, 0], q[:, 1]), q[:, 2]
        if self.kind == "cylinder":
            half = (self.height + self.sink) / 2
            dx, dz = rho - self.radius, np.abs(z - (self.height - self.sink) / 2) - half
            return np.minimum(np.maximum(dx, dz), 0) + np.hypot(np.maximum(dx, 0), np.maximum(dz, 0))
        if self.kind == "cone":
            return _cone_distance(rho, z + self.sink, self.radius, self.height + self.sink)
        if self.kind == "sphere":
            r = (self.height + self.sink) / 2
            return np.linalg.norm(q - [0, 0, self.height - r], axis=1) - r
        if self.kind == "box":
            half = np.array([self.radius, self.radius, (self.height + self.sink) / 2])
            d = np.abs(q - [0, 0, (self.height - self.sink) / 2]) - half
            return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)
        # Handle: distance to a circular arc in the (t, n) plane, minus the tube radius.
        x, y, zc = q[:, 0], q[:, 1], q[:, 2] + self.sink
        on_arc = np.abs(np.arctan2(zc, x) + np.pi / 2) >= np.pi / 2 - self.arc
        to_circle = np.hypot(np.hypot(x, zc) - self.major_radius, y)
        ends = [self.major_radius * np.array([c, 0, -np.sin(self.arc)]) for c in (np.cos(self.arc), -np.cos(self.arc))]
        local = np.stack([x, y, zc], 1)
        to_end = np.minimum(*(np.linalg.norm(local - e, axis=1) for e in ends))
        return np.where(on_arc, to_circle, to_end) - self.radius

    def anchor_points(self) -> np.ndarray:
        """Points that must lie inside the body (base rim / handle ends) for a clean union."""
        if self.kind in ("cylinder", "cone", "box"):
            a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
            reach = self.radius * (np.sqrt(2.0) if self.kind == "box" else 1.0)   # a box's base corners
            if self.kind == "box":
                a = a[::3] + np.pi / 4
            rim = np.stack([reach * np.cos(a), reach * np.sin(a), np.full(len(a), -self.sink)], 1)
            return self.world(np.vstack([rim, [0, 0, -self.sink]]))
        if self.kind == "sphere":
            return self.world(np.array([[0, 0, -self.sink]]))
        c, s = np.cos(self.arc), np.sin(self.arc)
        return self.world(self.major_radius * np.array([[c, 0, -s], [-c, 0, -s]]) + [0, 0, -self.sink])

    def tip_points(self) -> np.ndarray:
        """Points on the outermost part of the primitive's surface (its tip)."""
        if self.kind in ("cylinder", "box"):
            a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
            ring = np.stack([0.5 * self.radius * np.cos(a), 0.5 * self.radius * np.sin(a), np.full(8, self.height)], 1)
            return self.world(np.vstack([[0, 0, self.height], ring]))
        return self.world(np.array([[0.0, 0.0, self.height]]))

    def mesh(self, sections: int = 48) -> Mesh:
        """A closed, outward-oriented triangle mesh of the primitive in world space."""
        if self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.radius, height=self.height + self.sink, sections=sections)
            m.apply_translation([0, 0, (self.height - self.sink) / 2])
        elif self.kind == "cone":
            m = trimesh.creation.cone(radius=self.radius, height=self.height + self.sink, sections=sections)
            m.apply_translation([0, 0, -self.sink])
        elif self.kind == "sphere":
            r = (self.height + self.sink) / 2
            m = trimesh.creation.icosphere(subdivisions=3, radius=r)
            m.apply_translation([0, 0, self.height - r])
        elif self.kind == "box":
            m = trimesh.creation.box(extents=[2 * self.radius, 2 * self.radius, self.height + self.sink])
            m.apply_translation([0, 0, (self.height - self.sink) / 2])
        else:
            m = trimesh.Trimesh(*_arc_capsule(self.major_radius, self.radius, self.arc, sections), process=False)
            m.apply_translation([0, 0, -self.sink])
        v = self.world(np.asarray(m.vertices, np.float64))
        return check_closed_mesh(v, np.asarray(m.faces, np.int64), f"{self.kind} primitive")

    def __repr__(self) -> str:
        extra = "" if self.kind != "handle" else \
            f", major_radius={self.major_radius:.4g}, arc={np.degrees(self.arc):.1f}deg"
        return (f"Primitive({self.kind}, at={np.round(self.origin, 4).tolist()}, height={self.height:.4g}, "
                f"radius={self.radius:.4g}, sink={self.sink:.4g}{extra})")


def _cone_distance(rho, z, radius, height):
    """Signed distance to a solid cone with base disc (radius, z=0) and apex at z=height."""
    def to_segment(px, pz, ax, az, bx, bz):
        ex, ez = bx - ax, bz - az
        s = np.clip(((px - ax) * ex + (pz - az) * ez) / (ex * ex + ez * ez), 0, 1)
        return np.hypot(px - ax - s * ex, pz - az - s * ez)
    d = np.minimum(to_segment(rho, z, 0, 0, radius, 0), to_segment(rho, z, radius, 0, 0, height))
    inside = (z >= 0) & (rho <= radius * (1 - z / height))
    return np.where(inside, -d, d)


def _arc_capsule(major: float, minor: float, arc: float, sections: int) -> Mesh:
    """A tube of radius ``minor`` along the arc [-arc, pi+arc] of a circle in the xz-plane,
    closed by hemispherical caps: a torus handle whose ends can sink into a body."""
    ring_n = max(8, sections // 3)
    phi = np.linspace(0, np.pi / 2, max(3, sections // 12) + 1)[1:-1]
    # Rings from the first pole to the last: cap, tube along the arc, cap.
    theta = np.concatenate([np.full(len(phi), -arc), np.linspace(-arc, np.pi + arc, sections),
                            np.full(len(phi), np.pi + arc)])
    along = np.concatenate([-minor * np.cos(phi), np.zeros(sections), minor * np.cos(phi[::-1])])
    radius = np.concatenate([minor * np.sin(phi), np.full(sections, minor), minor * np.sin(phi[::-1])])
    radial = np.stack([np.cos(theta), np.zeros_like(theta), np.sin(theta)], 1)
    tangent = np.stack([-np.sin(theta), np.zeros_like(theta), np.cos(theta)], 1)
    psi = np.linspace(0, 2 * np.pi, ring_n, endpoint=False)[None, :, None]
    rings = (major * radial + along[:, None] * tangent)[:, None] \
        + radius[:, None, None] * (np.cos(psi) * radial[:, None] + np.sin(psi) * np.array([0.0, 1.0, 0.0]))
    poles = major * radial[[0, -1]] + minor * tangent[[0, -1]] * np.array([[-1.0], [1.0]])
    verts = np.vstack([poles[:1], rings.reshape(-1, 3), poles[1:]])
    k = np.arange(ring_n)
    nxt = (k + 1) % ring_n
    ring = 1 + np.arange(len(theta))[:, None] * ring_n + k
    a, b = ring[:-1].ravel(), ring[1:].ravel()
    an, bn = ring[:-1][:, nxt].ravel(), ring[1:][:, nxt].ravel()
    f = np.concatenate([np.stack([np.zeros(ring_n, np.int64), ring[0][nxt], ring[0]], 1),
                        np.stack([a, an, bn], 1), np.stack([a, bn, b], 1),
                        np.stack([np.full(ring_n, len(verts) - 1), ring[-1], ring[-1][nxt]], 1)]).astype(np.int64)
    return verts, (f if signed_volume(verts, f) > 0 else f[:, ::-1].copy())


def place_primitive(kind: str, vertices: np.ndarray, faces: np.ndarray, at: SurfacePoint, height: float) -> Primitive:
    """A primitive of tip ``height`` at ``at``, sunk until its anchors sit inside the body.

    Sinking adapts to the local curvature: the base rim (or the handle's ends) must lie at
    least a quarter radius (a tube radius for the handle) below the body surface.
    """
    if kind not in KINDS:
        raise ProceduralError(f"unknown primitive kind {kind!r}; choose one of {KINDS}")
    rot = _frame(at.normal)
    shape = {"cylinder": (0.3, 0.15), "cone": (0.45, 0.15), "sphere": (0.0, 0.25), "box": (0.25, 0.15),
             "handle": (0.15, 0.0)}
    radius_frac, sink_frac = shape[kind]
    radius, sink = radius_frac * height, sink_frac * height
    candidates = []                     # deeper and deeper: the first whose anchors are all inside
    for step in range(10):
        if kind == "sphere":
            prim = Primitive(kind, at.point, rot, height, (height + sink) / 2, sink)
            need = 0.15 * prim.radius
        elif kind == "handle":
            arc = np.radians(10.0 + 8.0 * step)
            prim = Primitive(kind, at.point, rot, height, radius, 0.0, height - radius, arc)
            need = 1.3 * radius
        else:
            prim = Primitive(kind, at.point, rot, height, radius, sink)
            need = 0.25 * radius
        candidates.append((prim, need, prim.anchor_points()))
        sink *= 1.4
    # one signed-distance query for all of them: each query builds libigl's tree of the body
    # (20 ms on the suite's meshes, most of the suite's case set-up when asked per step)
    distances = np.split(mesh_signed_distance(vertices, faces, np.vstack([c[2] for c in candidates])),
                         np.cumsum([len(c[2]) for c in candidates])[:-1])
    for (prim, need, _), d in zip(candidates, distances):
        if (d < -need).all():
            break
    else:
        raise ProceduralError(f"could not sink a {kind} of height {height:.4g} into the body at {at}; "
                              "use a smaller size or another point")
    if (mesh_signed_distance(vertices, faces, prim.tip_points()) <= 0).any():
        raise ProceduralError(f"the {kind} tip at {at} stays inside the body; use a larger size or another point")
    return prim


# ----------------------------------------------------------------------------------------
# Signed distance grids and re-meshing
# ----------------------------------------------------------------------------------------

@dataclass(repr=False)
class DistanceGrid:
    """Signed distances on a regular grid, in numpy: ``values[i,j,k]`` at ``origin + spacing*(i,j,k)``.

    Values are exact within ``band`` of the zero level set and interpolated (sign-correct)
    farther away. The procedural edits' ground truth; the Dr.Jit-traced grid the geometry stage
    optimises is :class:`~cm_mitsuba.fields.sdfgrid.SDFGrid`.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    band: float

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear samples at ``points`` (N,3); outside the grid the border value repeats."""
        idx = ((np.asarray(points, np.float64) - self.origin) / self.spacing).T
        return ndimage.map_coordinates(self.values, idx, order=1, mode="nearest")

    def extract(self, level: float = 0.0) -> Mesh:
        """The ``level`` iso-surface, marching-cubed and cleaned to a closed oriented mesh."""
        if abs(level) > self.band - 2 * self.spacing + 1e-9:
            raise ProceduralError(f"level {level:.4g} lies outside the exact band ±{self.band:.4g} of this grid")
        v, f, _, _ = measure.marching_cubes(self.values, level=level, spacing=(self.spacing,) * 3)
        return _clean_surface(v + self.origin, f.astype(np.int64), "re-meshed surface")

    def points(self) -> np.ndarray:
        """World positions of all samples, (N,3) in ``values`` order."""
        axes = [self.origin[a] + self.spacing * np.arange(n) for a, n in enumerate(self.values.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def union(self, part: "Primitive", blend: float) -> "DistanceGrid":
        """This field smooth-unioned (radius ``blend``) with a primitive's exact distance."""
        other = part.signed_distance(self.points()).reshape(self.values.shape)
        return DistanceGrid(smooth_union(self.values, other, blend), self.origin, self.spacing, self.band)

    def shifted(self, shift) -> "DistanceGrid":
        """The field resampled (trilinearly) on the lattice moved by ``shift`` cells, so its
        marching-cubes surface has new vertices everywhere while its geometry barely moves."""
        shift = np.asarray(shift, np.float64)
        idx = np.meshgrid(*(np.arange(n) + s for n, s in zip(self.values.shape, shift)), indexing="ij")
        values = ndimage.map_coordinates(self.values, idx, order=1, mode="nearest")
        return DistanceGrid(values, self.origin + shift * self.spacing, self.spacing, self.band)

    def __repr__(self) -> str:
        return f"DistanceGrid(shape={self.values.shape}, spacing={self.spacing:.4g}, band={self.band:.4g})"


def grid_points(lo: np.ndarray, hi: np.ndarray, resolution: int):
    """(origin, spacing, shape) of a cubic-voxel grid over [lo, hi] with ``resolution`` cells
    along the longest axis."""
    spacing = float((hi - lo).max()) / resolution
    shape = tuple(int(np.ceil(e / spacing)) + 1 for e in hi - lo)
    return np.asarray(lo, np.float64), spacing, shape


def mesh_grid_sdf(vertices, faces, origin, spacing, shape, band: float, coarse: int = 3) -> np.ndarray:
    """Signed distance of a closed mesh on a grid, exact within ``band`` of its surface (the
    pseudonormal sign, exact for a closed mesh); beyond, a coarse grid's trilinear estimate:
    :func:`~cm_mitsuba.fields.sdfgrid.narrow_band_distance`."""
    axes = [origin[a] + spacing * np.arange(n) for a, n in enumerate(shape)]
    return narrow_band_distance(vertices, faces, axes, spacing, band, coarse, sign="pseudonormal", conservative=False)


def smooth_union(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial (quadratic) smooth minimum of two distance fields with blend radius ``k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k / 4.0


def body_grid_sdf(vertices, faces, lo, hi, resolution: int, blend: float) -> DistanceGrid:
    """Grid SDF of a closed mesh over [lo, hi], exact where blends act and offsets re-extract."""
    origin, spacing, shape = grid_points(lo, hi, resolution)
    band = max(blend, MAX_OFFSET_FRAC * bounding_diagonal(vertices)) + 2 * spacing
    return DistanceGrid(mesh_grid_sdf(vertices, faces, origin, spacing, shape, band), origin, spacing, band)


# ----------------------------------------------------------------------------------------
# Edits
# ----------------------------------------------------------------------------------------

@dataclass(repr=False)
class ProceduralEdit:
    """One procedural edit with ground truth.

    ===================  ================================================================
    ``original``         M_o (vertices, faces): the mesh being edited.
    ``region``           M_r: the closed part to Boolean with M_o.
    ``reference``        M_e: the edited reference mesh (generator stand-in), same frame.
    ``operation``        :class:`~cm_mitsuba.spec.Operation` ``INSERT`` or ``DELETE``.
    ``seam_hint``        :class:`SurfacePoint` where the edit sits.
    ``part``             the :class:`Primitive` inserted (or the bump deleted).
    ``edit_radius``      radius around ``seam_hint.point`` outside which M_e follows M_o.
    ``reference_sdf``    :class:`DistanceGrid` that M_e was extracted from.
    ``mismatch``         how M_e was perturbed on purpose: ``{'mode': 'none'|'offset'|'scale',
                         'offset': distance, 'offset_frac': distance / diagonal, 'scale': s}``.
    ``exact``            the signed distance M_e's grid samples, evaluated exactly at any
                         point (M_o's own facets, the part's edges, the fillet), perturbation
                         included; ``None`` where it is not known. M_e is its marching-cubes
                         approximation: what a perfect fusion reproduces, M_e within the
                         re-meshing's error (the fidelity suite scores both).
    ===================  ================================================================
    """

    original: Mesh
    region: Mesh
    reference: Mesh
    operation: Operation
    seam_hint: SurfacePoint
    part: Primitive
    edit_radius: float
    reference_sdf: DistanceGrid
    mismatch: dict = field(default_factory=lambda: {"mode": "none", "offset": 0.0, "offset_frac": 0.0, "scale": 1.0})
    exact: Field | None = None

    @property
    def diagonal(self) -> float:
        return bounding_diagonal(self.original[0])

    def __repr__(self) -> str:
        n = lambda m: f"{len(m[0])}v/{len(m[1])}f"  # noqa: E731
        return (f"ProceduralEdit({self.operation}, part={self.part.kind}, original={n(self.original)}, "
                f"region={n(self.region)}, reference={n(self.reference)}, edit_radius={self.edit_radius:.4g}, "
                f"mismatch={self.mismatch['mode']})")


def _placed(v, f, kind, point, direction, seed, height) -> tuple[SurfacePoint, Primitive]:
    """Surface point and primitive; a fully random choice (no point, no direction) retries
    up to 8 directions from ``seed`` so thin or concave spots do not end the edit."""
    if point is not None:
        if not isinstance(point, SurfacePoint):
            raise ProceduralError("point must be a SurfacePoint (see surface_point) or None")
        at = SurfacePoint(np.array(point.point, np.float64), np.array(point.normal, np.float64))
        at.normal /= np.linalg.norm(at.normal)
        return at, place_primitive(kind, v, f, at, height)
    error = None
    for k in range(1 if direction is not None else 8):
        at = surface_point(v, f, direction=direction, seed=seed + 7919 * k)
        try:
            return at, place_primitive(kind, v, f, at, height)
        except ProceduralError as exc:
            error = exc
    raise error


def _check_fraction(name: str, value: float, hi: float) -> float:
    value = float(value)
    if not 0.0 < value <= hi:
        raise ProceduralError(f"{name} must lie in (0, {hi}] (a fraction of the bounding diagonal), got {value}")
    return value


def insertion(vertices, faces, kind: str = "cylinder", point: SurfacePoint | None = None, size: float = 0.2,
              blend: float = 0.03, resolution: int = 96, direction=None, seed: int = 0) -> ProceduralEdit:
    """Insert a primitive ``kind`` at a surface point; M_e is the smooth union re-meshed.

    ==============  ========================================================================
    ``kind``        ``'cylinder'``, ``'cone'``, ``'sphere'``, ``'box'`` or ``'handle'`` (half torus).
    ``point``       where to insert; ``None``: :func:`surface_point` with ``direction``/``seed``.
    ``size``        tip height above the surface, as a fraction of the bounding diagonal.
    ``blend``       smooth-union radius as a fraction of the diagonal (the fillet M_e has).
    ``resolution``  marching-cubes cells along the longest axis of the edited bounding box.
    ==============  ========================================================================
    """
    v, f = check_closed_mesh(vertices, faces)
    diag = bounding_diagonal(v)
    size, blend = _check_fraction("size", size, 1.0), _check_fraction("blend", blend, 0.2)
    at, prim = _placed(v, f, kind, point, direction, seed, size * diag)
    region = prim.mesh()
    allv = np.vstack([v, region[0]])
    pad = blend * diag + 0.06 * diag
    body = body_grid_sdf(v, f, allv.min(0) - pad, allv.max(0) + pad, int(resolution), blend * diag)
    sdf = body.union(prim, blend * diag)
    reach = np.linalg.norm(region[0] - at.point, axis=1).max()
    return ProceduralEdit((v, f), region, sdf.extract(), Operation.INSERT, at, prim,
                          float(reach + 2 * blend * diag + 2 * sdf.spacing), sdf,
                          exact=exact_union(exact_distance(v, f), prim, blend * diag))


def deletion(vertices, faces, kind: str = "sphere", point: SurfacePoint | None = None, size: float = 0.12,
             blend: float = 0.04, resolution: int = 96, direction=None, seed: int = 0) -> ProceduralEdit:
    """Delete a protrusion: the input is the filled body, so the ground truth is exact.

    M_o is the input smooth-unioned with a bump (a primitive ``kind`` of tip ``size``) and
    re-meshed; M_r is a closed cylinder along the normal enclosing the bump and its fillet,
    its flat bottom just under the body surface so M_o - M_r slices the bump off; M_e is the
    input's distance grid resampled on a shifted lattice and re-meshed (the smoothly filled
    surface, tessellated unlike M_o everywhere).
    Parameters as in :func:`insertion`.
    """
    v, f = check_closed_mesh(vertices, faces)
    diag = bounding_diagonal(v)
    size, blend = _check_fraction("size", size, 1.0), _check_fraction("blend", blend, 0.2)
    at, bump = _placed(v, f, kind, point, direction, seed, size * diag)
    bv = bump.mesh()[0]
    pad = blend * diag + 0.06 * diag
    lo, hi = np.minimum(v.min(0), bv.min(0)) - pad, np.maximum(v.max(0), bv.max(0)) + pad
    body = body_grid_sdf(v, f, lo, hi, int(resolution), blend * diag)
    original = body.union(bump, blend * diag).extract()
    reference_sdf = body.shifted((0.37, 0.61, 0.23))

    # The cutter: wide enough for every vertex the bump moved off the body, its bottom where
    # the body surface sits at 85% of that width, so the cut is a shallow flat slice.
    near = original[0][np.linalg.norm(original[0] - at.point, axis=1) < np.linalg.norm(bv - at.point, axis=1).max()
                       + 3 * blend * diag]
    moved = near[np.abs(mesh_signed_distance(v, f, near)) > 0.002 * diag]
    q = bump.local(moved)
    width = 1.15 * np.hypot(q[:, 0], q[:, 1]).max() + 2 * reference_sdf.spacing
    a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = bump.world(np.stack([0.85 * width * np.cos(a), 0.85 * width * np.sin(a), np.zeros(16)], 1))
    depth = max(float(np.median(mesh_signed_distance(v, f, ring))), 0.01 * diag)
    cutter = Primitive("cylinder", at.point, bump.rotation, float(q[:, 2].max() + 0.02 * diag), width, depth)
    reach = np.hypot(width, max(cutter.height, depth))
    return ProceduralEdit(original, cutter.mesh(64), reference_sdf.extract(), Operation.DELETE, at, bump,
                          float(reach + 2 * reference_sdf.spacing), reference_sdf, exact=exact_distance(v, f))


def mismatched(edit: ProceduralEdit, offset_frac: float = 0.01, mode: str = "offset") -> ProceduralEdit:
    """The edit with M_e perturbed by about ``offset_frac`` of the diagonal everywhere.

    ``'offset'`` re-extracts M_e at level +offset (moved outward along its normals);
    ``'scale'`` scales M_e about M_o's centroid so its median surface point moves by the
    offset.  Copying M_e's region verbatim would then leave a step at the band boundary.
    """
    if not isinstance(edit, ProceduralEdit):
        raise ProceduralError(f"mismatched needs a ProceduralEdit, got {type(edit).__name__}")
    offset_frac = float(offset_frac)
    if not 0 < abs(offset_frac) <= MAX_OFFSET_FRAC:
        raise ProceduralError(f"|offset_frac| must lie in (0, {MAX_OFFSET_FRAC}] (a fraction of the diagonal), "
                              f"got {offset_frac}")
    offset = offset_frac * edit.diagonal
    exact = edit.exact
    if mode == "offset":
        reference, scale = edit.reference_sdf.extract(level=offset), 1.0
        moved = None if exact is None else (lambda x: exact(x) - offset)
    elif mode == "scale":
        centre = _volume_centroid(*edit.original)
        scale = 1.0 + offset / float(np.median(np.linalg.norm(edit.reference[0] - centre, axis=1)))
        reference = ((edit.reference[0] - centre) * scale + centre, edit.reference[1].copy())
        moved = None if exact is None else (lambda x: scale * exact((np.asarray(x) - centre) / scale + centre))
    else:
        raise ProceduralError(f"mode must be 'offset' or 'scale', got {mode!r}")
    info = {"mode": mode, "offset": offset, "offset_frac": offset_frac, "scale": scale}
    return ProceduralEdit(edit.original, edit.region, reference, edit.operation, edit.seam_hint, edit.part,
                          edit.edit_radius, edit.reference_sdf, info, moved)


# ----------------------------------------------------------------------------------------
# Random similarity transforms (for the later alignment stage)
# ----------------------------------------------------------------------------------------

def random_similarity(seed: int, max_rotation_deg: float = 45.0, scale_range=(0.5, 2.0),
                      max_translation_frac: float = 0.5, diagonal: float = 1.0) -> np.ndarray:
    """A seeded random 4x4 similarity ``[s R | t]``.

    Rotation about a uniform axis by an angle uniform in [0, max_rotation_deg]; scale
    log-uniform in ``scale_range``; translation of length uniform in
    [0, max_translation_frac * diagonal] along a uniform direction.
    """
    lo, hi = (float(x) for x in scale_range)
    if not 0 < lo <= hi or max_rotation_deg < 0 or max_translation_frac < 0 or diagonal <= 0:
        raise ProceduralError("need 0 < scale_range[0] <= scale_range[1], non-negative rotation/translation "
                              "bounds and a positive diagonal")
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0, max_rotation_deg))
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    scale = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    t = np.eye(4)
    t[:3, :3] = scale * rot
    t[:3, 3] = direction * rng.uniform(0, max_translation_frac * diagonal)
    return t


def apply_transform(vertices, transform) -> np.ndarray:
    """``vertices`` (N,3) mapped by a 4x4 affine ``transform`` (a new array)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(transform, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or t.shape != (4, 4):
        raise ProceduralError(f"need vertices (N,3) and a 4x4 transform, got {v.shape} and {t.shape}")
    return v @ t[:3, :3].T + t[:3, 3]


# ----------------------------------------------------------------------------------------
# Built-in cases
# ----------------------------------------------------------------------------------------

BUILTIN_CASES = ("sphere_cylinder_insert", "sphere_cone_insert", "sphere_handle_insert", "box_sphere_insert",
                 "bump_delete", "mismatched_insert", "mismatched_scale_insert")


def builtin_case(name: str) -> ProceduralEdit:
    """A deterministic edit on a built-in object; ``name`` is one of :data:`BUILTIN_CASES`."""
    ball = objects.sphere(subdivisions=4)
    tilted = (0.25, 0.35, 1.0)
    if name == "sphere_cylinder_insert":
        return insertion(ball.vertices, ball.faces, "cylinder", direction=tilted)
    if name == "sphere_cone_insert":
        return insertion(ball.vertices, ball.faces, "cone", direction=tilted)
    if name == "sphere_handle_insert":
        return insertion(ball.vertices, ball.faces, "handle", direction=tilted, size=0.25)
    if name == "box_sphere_insert":
        box = objects.rounded_box((1.6, 1.2, 1.0), radius=0.2)
        return insertion(box.vertices, box.faces, "sphere", direction=(0.0, 0.0, 1.0), size=0.15)
    if name == "bump_delete":
        return deletion(ball.vertices, ball.faces, "sphere", direction=tilted)
    if name == "mismatched_insert":
        return mismatched(builtin_case("sphere_cylinder_insert"), 0.01, "offset")
    if name == "mismatched_scale_insert":
        return mismatched(builtin_case("sphere_cylinder_insert"), 0.01, "scale")
    raise ProceduralError(f"unknown built-in case {name!r}; choose one of {BUILTIN_CASES}")
