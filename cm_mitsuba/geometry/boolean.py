"""Mesh Boolean merge of the original mesh M_o with an edited-region mesh M_r (paper Sec. 3.2).

Insertion is a union, deletion a difference, and a replacement cuts a solid out of
M_o and unites a new part with the rest. The Boolean runs in manifold3d's float64
``Mesh64`` path, but preservation does not depend on how manifold3d tessellates:

* only the faces of M_o within a tiny gap of an operand's surface (:func:`near_faces`)
  are handed to the library as themselves; the rest of M_o is replaced by a proxy sunk
  behind a thin, bent wall along the loop L between the two (:func:`boolean_proxy`), so
  no Boolean that respects geometry can move or remove a vertex of L;
* the library's triangles that do not touch the proxy's far part are stitched to M_o's
  far faces, copied verbatim, along L (:func:`_stitched`); if the two do not meet edge
  for edge the merge raises instead of returning a changed mesh.

Every output vertex is traced back to the input vertex it came from (two extra vertex
property channels: input index and source tag), and vertices that come from an input
unchanged carry the caller's float64 coordinates bit for bit.

Inputs are cleaned (:func:`clean_mesh`); operands are re-oriented (:func:`orient_outward`)
and validated; M_o's defects are judged by where they are (:func:`original_defects`; its
self-intersections are looked for beside the Boolean).
Bad meshes fail with one :class:`MeshDefectError` naming the defect instead of an empty
manifold or a deep library error. numpy, scipy, libigl and manifold3d.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import manifold3d
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import BadInput, CMError
from ..parallel import Beside
from ..spec import Operation
from ..mesh.checks import (MeshDefectError, as_mesh_arrays, box_pairs, describe_where, directed_edges,
                           edge_keys, edge_report, mesh_defects, self_intersecting_face_pairs, triangles_intersect,
                           weld)
from ..mesh.core import (isin, position_ids, row_norms, signed_volume, stable_order, unique_rows, unit_rows, verbatim_faces, vertex_normals,
                         winding_numbers)

__all__ = [
    "ORIGINAL", "REGION", "CUT", "CREATED",
    "BooleanMergeError", "BooleanResult", "validate_mesh",
    "validate_operand", "new_defects", "orient_outward", "faces_near", "near_faces", "original_defects",
    "boolean_proxy", "boolean_merge", "refine_mesh",
]

#: ``face_source`` / ``vertex_source`` codes. REGION is the inserted / subtracted
#: mesh, or the new part of a replacement; CUT is the solid a replacement removes.
ORIGINAL, REGION, CUT = 0, 1, 2
#: ``vertex_source`` of vertices the Boolean created (they lie on the intersection curve).
CREATED = -1

_SOURCE_NAMES = {ORIGINAL: "original", REGION: "region", CUT: "cut"}


class BooleanMergeError(BadInput):
    """The Boolean is ill-posed: unknown operation, or the meshes do not intersect."""


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh",
                  check_self_intersections: bool = True) -> None:
    """Raise :class:`MeshDefectError` listing every defect :func:`mesh_defects` finds."""
    defects = mesh_defects(vertices, faces, check_self_intersections)
    if defects:
        raise MeshDefectError(f"{name} cannot enter a Boolean: " + "; ".join(defects))


def new_defects(vertices: np.ndarray, faces: np.ndarray, original_vertices: np.ndarray,
                original_faces: np.ndarray, check_self_intersections: bool = True,
                embedded: tuple[np.ndarray, np.ndarray] | None = None) -> list[str]:
    """What makes an edit's result an invalid solid, not counting what it kept from M_o: messages.

    The result must be closed, edge-manifold, consistently oriented and free of
    self-intersections, except for defects copied from M_o untouched: a boundary edge
    of a verbatim M_o face that is a boundary edge of M_o too, and an intersecting pair
    of two verbatim M_o faces (see :func:`~cm_mitsuba.mesh.core.verbatim_faces`). Empty if valid.
    ``embedded`` is a mesh whose faces are known not to cross each other (the Boolean result
    a band was re-made in): pairs of faces both copied from it are not tested either, which
    leaves the band's faces against everything instead of all new faces (seconds at 100k).
    """
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if len(v) == 0 or len(f) == 0:
        return ["empty result"]
    if not np.isfinite(v).all():
        return [f"non-finite coordinates in {int((~np.isfinite(v).all(axis=1)).sum())} vertices"]
    v_o, f_o = np.asarray(original_vertices, np.float64), np.asarray(original_faces, np.int64)
    # one id per position over the result, M_o and the embedding mesh: one sort for both matches
    ids = position_ids(v, v_o) if embedded is None else position_ids(v, v_o, embedded[0])
    id_t, id_o = ids[:2]
    kept = verbatim_faces(v, f, v_o, f_o, ids=[id_t, id_o])[0] >= 0
    he = directed_edges(f)
    n = int(max(id_t.max(initial=0), id_o.max(initial=0))) + 1
    key = edge_keys(id_t[he], n)
    open_edge = ~isin(edge_keys(id_t[he[:, ::-1]], n), key)
    he_o = directed_edges(f_o)
    key_o = edge_keys(id_o[he_o], n)
    open_o = key_o[~isin(edge_keys(id_o[he_o[:, ::-1]], n), key_o)]
    inherited = np.repeat(kept, 3) & isin(key, open_o)
    defects = []
    new_open = open_edge & ~inherited
    if new_open.any():
        defects.append(f"not watertight: {int(new_open.sum())} new boundary edges (e.g. at "
                       f"{describe_where(v[he[new_open][0]])})")
    _, nonmanifold, misoriented = edge_report(f)
    if nonmanifold:
        defects.append(f"non-manifold: {nonmanifold} edges shared by more than two faces")
    if misoriented:
        defects.append(f"inconsistent orientation: {misoriented} edges traversed twice in one direction")
    if check_self_intersections:
        changed = ~kept if embedded is None else \
            ~kept & (verbatim_faces(v, f, *embedded, ids=[id_t, ids[2]])[0] < 0)
        pairs = self_intersecting_face_pairs(v, f, among=changed)
        if len(pairs):
            defects.append(f"self-intersecting: {len(pairs)} face pairs (e.g. faces {pairs[0, 0]} and "
                           f"{pairs[0, 1]} at {describe_where(v[f[pairs[0]]])})")
    return defects


# ----------------------------------------------------------------------------
#  Boolean
# ----------------------------------------------------------------------------

@dataclass(frozen=True, repr=False)
class BooleanResult:
    """The merged mesh M_t of :func:`boolean_merge` and where each part came from.

    ============== =============================================================
    vertices       (V,3) float64; vertices from an input keep its exact coordinates
    faces          (F,3) int64, outward-oriented, closed
    face_source    (F,) int8: ORIGINAL, REGION, or CUT (walls of a replace cut)
    vertex_source  (V,) int8: the input a vertex comes from unchanged, or CREATED
    source_index   (V,) int64: index into that input's vertex array as passed by
                   the caller (-1 for CREATED)
    seam_vertices  (S,) int64: V_in, the vertices whose incident faces come from
                   more than one source, i.e. the intersection curve(s); every
                   CREATED vertex is one of them
    operation      the :class:`~cm_mitsuba.spec.Operation` (insert: union, delete: difference,
                   replace or drag: the cut removed, then the new part united)
    notes          what the inputs needed and got: re-oriented operands, defects
                   of M_o far from the edit that were left as they are
    ============== =============================================================
    """
    vertices: np.ndarray
    faces: np.ndarray
    face_source: np.ndarray
    vertex_source: np.ndarray
    source_index: np.ndarray
    seam_vertices: np.ndarray
    operation: Operation
    notes: tuple[str, ...] = ()

    @property
    def original_index(self) -> np.ndarray:
        """(V,) index of the M_o vertex each output vertex copies, -1 where none."""
        return np.where(self.vertex_source == ORIGINAL, self.source_index, -1)

    @property
    def seam_points(self) -> np.ndarray:
        """(S,3) positions of V_in."""
        return self.vertices[self.seam_vertices]

    def __repr__(self) -> str:
        counts = {name: int((self.vertex_source == code).sum())
                  for code, name in (*_SOURCE_NAMES.items(), (CREATED, "created"))}
        return (f"BooleanResult(operation={str(self.operation)!r}, vertices={len(self.vertices)}, "
                f"faces={len(self.faces)}, seam_vertices={len(self.seam_vertices)}, "
                f"vertex_source={counts})")


def _popcount(bits: np.ndarray) -> np.ndarray:
    return sum((bits >> s) & 1 for s in (ORIGINAL, REGION, CUT))


_CODE = {"region": REGION, "cut": CUT}


# ----------------------------------------------------------------------------
#  Edit operands: cleaning and orientation
# ----------------------------------------------------------------------------

def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """A re-wound copy of ``faces`` that bounds a solid the right way out, and the number of
    faces whose winding changed.

    Image-to-3D output is often inside-out, or has patches wound against the rest; a
    Boolean with such a mesh silently adds where it should cut. Each connected piece is
    made consistent (libigl's ``bfs_orient``), then faces outward if it is an outer shell
    and inward if it is a cavity: a piece nested inside an odd number of others (winding
    numbers of the other pieces at one of its vertices).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    oriented, piece = igl.bfs_orient(f)
    oriented = np.array(oriented, np.int64)
    piece = np.asarray(piece).ravel()
    ids = np.unique(piece)
    for p in ids:
        sel = piece == p
        if signed_volume(v, oriented[sel]) < 0:
            oriented[sel] = oriented[sel][:, ::-1]
    if len(ids) > 1:
        probe = v[oriented[np.unique(piece, return_index=True)[1], 0]]
        for k, p in enumerate(ids):
            w = winding_numbers(v, oriented[piece != p], probe[k:k + 1])[0]
            if int(round(w)) % 2 == 1:
                oriented[piece == p] = oriented[piece == p][:, ::-1]
    same = np.zeros(len(f), bool)   # bfs_orient may also rotate a face's corners: that keeps its winding
    for r in range(3):
        same |= (np.roll(oriented, r, axis=1) == f).all(axis=1)
    return oriented, int((~same).sum())


def _prepared_operand(mesh, name: str, check_self_intersections: bool) -> tuple[np.ndarray, np.ndarray,
                                                                             np.ndarray, list[str]]:
    """Cleaned, outward-oriented, validated arrays of one edit operand, its cleaned→caller
    vertex index map, and notes on what was repaired."""
    raw_v, raw_f = as_mesh_arrays(mesh, name)
    v, f, kept = weld(raw_v, raw_f)
    if edge_report(f)[1] and not edge_report(raw_f)[1]:
        # An edit operand may touch itself at a point (two sheets meeting): welding coincident
        # vertices would pinch it into a non-manifold mesh, while as given it is a valid solid.
        v, f, kept = raw_v, raw_f, np.arange(len(raw_v))
    notes = []
    boundary, nonmanifold, _ = edge_report(f)
    if not boundary and not nonmanifold:
        f, flipped = orient_outward(v, f)
        if flipped:
            notes.append(f"{name}: re-oriented {flipped} of {len(f)} faces that were wound inward "
                         "(inside-out or inconsistently oriented input)")
    validate_mesh(v, f, name, check_self_intersections)
    return v, f, kept, notes


def validate_operand(mesh, name: str) -> None:
    """The checks :func:`boolean_merge` makes of an operand (welded and re-oriented first),
    self-intersections included; raises :class:`MeshDefectError` naming ``name``. For callers
    that refine an operand by splitting edges at their midpoints (which cannot make a surface
    cross itself) before the Boolean: the small unrefined mesh is the one worth testing."""
    _prepared_operand(mesh, name, True)


# ----------------------------------------------------------------------------
#  Where the Boolean works on M_o
# ----------------------------------------------------------------------------

#: Faces of M_o farther than this (× M_o's diagonal) from every operand's surface are never
#: handed to the Boolean library: they are copied into the result verbatim.
NEAR_GAP = 5e-5
#: Depth (× diagonal) by which the far part of M_o is sunk in the Boolean's proxy of M_o.
PROXY_DEPTH = 1e-5
#: Defects of M_o (holes, self-intersections) closer than this (× diagonal) to an operand's
#: surface block the edit; farther ones are reported and preserved as they are.
WORK_RADIUS = 0.1


def _distance_to(points: np.ndarray, meshes: list[tuple[np.ndarray, np.ndarray]], reach: float = np.inf
                 ) -> np.ndarray:
    """(N,) distance from each point to the nearest of several triangle meshes' surfaces; inf where it
    exceeds ``reach`` (points that far from a mesh's bounding box are not measured against it)."""
    d = np.full(len(points), np.inf)
    for v, f in meshes:
        sel = np.flatnonzero(np.all((points >= v.min(0) - reach) & (points <= v.max(0) + reach), axis=1))
        if len(sel):
            d[sel] = np.minimum(d[sel], np.sqrt(igl.point_mesh_squared_distance(points[sel], v, f)[0]))
    return d


def faces_near(vertices_a: np.ndarray, faces_a: np.ndarray, vertices_b: np.ndarray, faces_b: np.ndarray,
               gap: float) -> np.ndarray:
    """(Fa,) bool: the faces of mesh A that may come within ``gap`` of mesh B's surface.

    Box sweep, then the separating-axis test with every axis widened by ``gap``: a
    face marked False is certainly farther than ``gap`` from every face of B (the
    test can only err toward True).
    """
    ta = np.asarray(vertices_a, np.float64)[np.asarray(faces_a, np.int64)]
    tb = np.asarray(vertices_b, np.float64)[np.asarray(faces_b, np.int64)]
    near = np.zeros(len(ta), bool)
    if len(ta) == 0 or len(tb) == 0:
        return near
    lo_b, hi_b = tb.min(axis=(0, 1)) - gap, tb.max(axis=(0, 1)) + gap
    cand = np.flatnonzero(np.all((ta.min(1) <= hi_b) & (ta.max(1) >= lo_b), axis=1))
    both = np.concatenate([ta[cand], tb])
    of_a = np.arange(len(both)) < len(cand)
    for i, j in box_pairs(both.min(1), both.max(1), gap, of_a):
        i, j = i[~of_a[j]], j[~of_a[j]]      # i < j: a face of A, then one of B
        hit = triangles_intersect(both[i], both[j], -gap)
        near[cand[i[hit]]] = True
    return near


def _loop_edges(f: np.ndarray, near: np.ndarray, n: int) -> np.ndarray:
    """Directed edges (a, b) of near faces whose twin (b, a) belongs to a far face: the loop L."""
    he_near = directed_edges(f[near])
    he_far = directed_edges(f[~near])
    twin = isin(edge_keys(he_near[:, ::-1], n), edge_keys(he_far, n))
    return he_near[twin]


def near_faces(vertices: np.ndarray, faces: np.ndarray, operands: list[tuple[np.ndarray, np.ndarray]],
               gap: float) -> np.ndarray:
    """(F,) bool: the faces of M_o that the Boolean is given, the rest are copied verbatim.

    Faces within ``gap`` of an operand's surface (the only ones it may cut or touch), and
    every face around a vertex where the loop L between near and far faces would pinch.
    """
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    near = np.zeros(len(f), bool)
    for vb, fb in operands:
        near |= faces_near(v, f, vb, fb, gap)
    while True:
        loop = _loop_edges(f, near, len(v))
        pinched = np.flatnonzero(np.bincount(loop[:, 0], minlength=len(v)) > 1)
        if len(pinched) == 0:
            return near
        near |= isin(f, pinched).any(axis=1)


def _boundary_loops(f: np.ndarray, n: int) -> list[np.ndarray]:
    """Directed boundary edges (edges without a twin), grouped into connected loops."""
    he = directed_edges(f)
    keys = edge_keys(he, n)
    boundary = he[~isin(edge_keys(he[:, ::-1], n), keys)]
    if len(boundary) == 0:
        return []
    _, label = connected_components(coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])),
                                               shape=(n, n)), directed=False)
    group = label[boundary[:, 0]]
    return [boundary[group == g] for g in np.unique(group)]


def original_defects(vertices: np.ndarray, faces: np.ndarray, operands: list[tuple[np.ndarray, np.ndarray]],
                     work_radius: float) -> tuple[list[str], list[str], list[np.ndarray], np.ndarray | None]:
    """Defects of M_o judged by where they are: ``(errors, notes, far_holes, near)``.

    Empty, non-finite, non-manifold or inconsistently oriented meshes are errors
    anywhere (the Boolean cannot take them). A hole (a loop of boundary edges) closer than
    ``work_radius`` to an operand's surface is an error naming where it is; farther ones are
    notes: they stay in the result as they are. ``far_holes`` are the far loops' directed
    edges, ``near`` (F,) the faces within ``work_radius`` of an operand (None after a fatal
    defect): M_o's self-intersecting pairs are judged by it in the same way, once they are
    found (:func:`boolean_merge` looks for them beside the Boolean).
    """
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    defects = mesh_defects(v, f, check_self_intersections=False)
    fatal = [d for d in defects if not d.startswith(("open boundary", "negative volume", "zero volume"))]
    if fatal:
        return fatal, [], [], None
    errors, notes, far_holes = [], [], []
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    tri = v[f]
    longest = row_norms(tri - np.roll(tri, 1, axis=1)).max(axis=1)
    # Only vertices within the work radius of a face near the edit are judged by their distance;
    # those farther than that plus two edges are not near (they could not be even a hole's nearest)
    dist = _distance_to(v, operands, work_radius + 2.0 * float(longest.max(initial=0.0)))
    face_near = dist[f].min(axis=1) - longest < work_radius
    vertex_near = np.zeros(len(v), bool)
    vertex_near[f[face_near].ravel()] = True
    for loop in _boundary_loops(f, len(v)):
        pts = v[loop[:, 0]]
        extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        simple = np.bincount(loop[:, 0], minlength=len(v)).max() == 1
        if vertex_near[loop].any():
            errors.append(f"open boundary: a hole of {len(loop)} boundary edges at {describe_where(pts)}, "
                          f"{dist[loop].min():.3g} from the edit; close it (fill the hole) before editing here")
        elif extent > 0.25 * diag or not simple:
            errors.append(f"open boundary: {len(loop)} boundary edges around {describe_where(pts)} spanning "
                          f"{100 * extent / diag:.0f}% of the mesh (the surface is not closed); close it, e.g. "
                          "fill the holes, before a Boolean")
        else:
            notes.append(f"original: a hole of {len(loop)} boundary edges at {describe_where(pts)}, far from the edit, "
                         "is left as it is")
            far_holes.append(loop)
    if not errors and not far_holes:
        errors += [d for d in defects if d.startswith(("negative volume", "zero volume"))]
    return errors, notes, far_holes, face_near


def _intersections_judged(pairs: np.ndarray, tri: np.ndarray, near: np.ndarray, work_radius: float
                          ) -> tuple[list[str], list[str]]:
    """M_o's self-intersecting face ``pairs`` as (errors: those with a face ``near`` the edit, notes: the others)."""
    errors, notes = [], []
    close = near[pairs].any(axis=1)
    if close.any():
        p = pairs[close]
        errors.append(f"self-intersection: {len(p)} pairs of non-adjacent faces intersect within "
                      f"{work_radius:.3g} of the edit (e.g. faces {p[0, 0]} and {p[0, 1]} at "
                      f"{describe_where(tri[p[0]])}); repair the surface there or move the edit")
    if (~close).any():
        p = pairs[~close]
        notes.append(f"original: {len(p)} self-intersecting face pairs far from the edit (e.g. faces "
                     f"{p[0, 0]} and {p[0, 1]} at {describe_where(tri[p[0]])}) are left as they are")
    return errors, notes


def boolean_proxy(vertices: np.ndarray, faces: np.ndarray, near: np.ndarray, far_holes: list[np.ndarray],
                  depth: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The closed solid handed to the Boolean library in place of M_o.

    Near faces keep M_o's vertices. The far part is sunk by 1-1.75 ``depth`` along the
    vertex normals, joined to the near faces by a thin wall along the loop L, and its
    holes are capped. The wall leans a little at every loop vertex, so the surface has a
    true corner there: whatever the library re-tessellates, it cannot remove a vertex of
    L or move an edge across it. Far vertices are new vertices (indices >= V), so every
    triangle of the result that touches one is known to come from the far part.
    """
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    far = ~near
    if not far.any():
        return v, f
    rng = np.random.default_rng(seed)
    normal = vertex_normals(v, f)
    far_v = np.unique(f[far])
    copy = np.full(len(v), -1)
    copy[far_v] = len(v) + np.arange(len(far_v))
    sunk = v[far_v] - (depth * (1.0 + 0.75 * rng.random(len(far_v))))[:, None] * normal[far_v]
    loop = _loop_edges(f, near, len(v))
    on_loop = np.unique(loop)
    k = copy[on_loop] - len(v)
    side = rng.normal(size=(len(on_loop), 3))
    side -= np.einsum("ij,ij->i", side, normal[on_loop])[:, None] * normal[on_loop]
    side = unit_rows(side)
    sunk[k] += 0.5 * depth * side
    a, b = loop[:, 0], loop[:, 1]
    wall = np.concatenate([np.stack([b, a, copy[a]], 1), np.stack([b, copy[a], copy[b]], 1)])
    parts_v, parts_f = [v, sunk], [f[near], copy[f[far]], wall]
    n = len(v) + len(sunk)
    for hole in far_holes:
        centre = sunk[copy[hole[:, 0]] - len(v)].mean(axis=0)
        parts_v.append(centre[None])
        parts_f.append(np.stack([copy[hole[:, 1]], copy[hole[:, 0]], np.full(len(hole), n)], 1))
        n += 1
    return np.concatenate(parts_v), np.concatenate(parts_f)


# ----------------------------------------------------------------------------
#  Boolean
# ----------------------------------------------------------------------------

def _to_manifold(v: np.ndarray, f: np.ndarray, tag: int) -> manifold3d.Manifold:
    # Channels 3/4 (input index, source tag) are interpolated on created vertices,
    # so an exact integer index whose position matches is a surviving input vertex.
    # One face ID per triangle: manifold3d then never merges coplanar input triangles
    # (4.0 does when IDs are absent); the proxy's wall is what makes it structural.
    props = np.column_stack([v, np.arange(len(v), dtype=np.float64), np.full(len(v), float(tag))])
    solid = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(props),
        tri_verts=np.ascontiguousarray(f, dtype=np.uint64),
        run_index=np.array([0, 3 * len(f)], np.uint64),
        run_original_id=np.array([manifold3d.Manifold.reserve_ids(1)], np.uint32),
        face_id=np.arange(len(f), dtype=np.uint64)))
    if solid.status() != manifold3d.Error.NoError:
        raise MeshDefectError(f"{_SOURCE_NAMES[tag]}: manifold3d rejected the mesh "
                              f"({solid.status().name}); check it with mesh_defects()")
    return solid


@dataclass(frozen=True)
class _Piece:
    """Triangles of a Boolean result taken from the library, welded, with provenance."""
    vertices: np.ndarray
    faces: np.ndarray
    face_source: np.ndarray
    vertex_source: np.ndarray
    source_index: np.ndarray      # index into the (cleaned) input of vertex_source


def _near_piece(solid: manifold3d.Manifold, inputs: dict[int, np.ndarray], n_original: int) -> _Piece:
    """The triangles of ``solid`` that do not come from the proxy's far part, welded.

    ``inputs[source]`` are the (cleaned) vertex arrays the library was given for each
    source; for ORIGINAL only M_o's own ``n_original`` vertices count.
    """
    if solid.is_empty():
        nothing = np.zeros(0, np.int64)
        return _Piece(np.zeros((0, 3)), np.zeros((0, 3), np.int64), nothing.astype(np.int8),
                      nothing.astype(np.int8), nothing)
    mesh = solid.to_mesh64()
    props = np.asarray(mesh.vert_properties, np.float64)
    tri = np.asarray(mesh.tri_verts, np.int64).reshape(-1, 3)
    # Property vertices split where channels differ, so a triangle's corners all carry its
    # source's tag (also on created vertices: they interpolate within the triangle).
    tri_source = np.rint(props[tri[:, 0], 4]).astype(np.int8)
    if len(tri):
        far = (tri_source == ORIGINAL) & (props[tri, 3] > n_original - 0.5).any(axis=1)
        tri, tri_source = tri[~far], tri_source[~far]
    # Property vertices split where channels differ (always across sources); the
    # merge vectors say which of them share a position.
    root = np.arange(len(props))
    root[np.asarray(mesh.merge_from_vert, np.int64)] = np.asarray(mesh.merge_to_vert, np.int64)
    used, compact = np.unique(root[tri.ravel()], return_inverse=True)
    faces = compact.reshape(-1, 3)
    out_of_prop = np.full(len(props), -1)
    out_of_prop[used] = np.arange(len(used))
    out_of_prop = out_of_prop[root]

    vertices = props[used, :3].copy()
    vertex_source = np.full(len(used), CREATED, np.int8)
    source_index = np.full(len(used), -1, np.int64)
    tag = np.rint(props[:, 4]).astype(np.int64)
    index = props[:, 3]
    k = np.rint(index).astype(np.int64)
    # Later sources never overwrite ORIGINAL: a position shared by M_o wins.
    for source in sorted(inputs, reverse=True):
        v_in = inputs[source][:n_original] if source == ORIGINAL else inputs[source]
        cand = np.flatnonzero((tag == source) & (index == k) & (k >= 0) & (k < len(v_in)) & (out_of_prop >= 0))
        diag = float(np.linalg.norm(v_in.max(0) - v_in.min(0)))
        cand = cand[np.all(np.abs(props[cand, :3] - v_in[k[cand]]) <= 1e-12 * diag, axis=1)]
        out = out_of_prop[cand]
        vertices[out] = v_in[k[cand]]      # the caller's float64 bits, not a round trip
        vertex_source[out] = source
        source_index[out] = k[cand]
    return _Piece(vertices, faces, tri_source, vertex_source, source_index)


def _far_kept(v_o: np.ndarray, f_o: np.ndarray, near: np.ndarray, removers: list[tuple[np.ndarray, np.ndarray]]
              ) -> np.ndarray:
    """(F,) bool: far faces of M_o that the result keeps (outside every solid in ``removers``).

    No far face comes near an operand's surface, so each connected piece of far faces lies
    wholly inside or wholly outside each operand: one winding number per piece decides.
    """
    far = np.flatnonzero(~near)
    kept = np.zeros(len(f_o), bool)
    if len(far) == 0:
        return kept
    he = directed_edges(f_o[far])
    owner = np.repeat(np.arange(len(far)), 3)
    keys = np.minimum(he[:, 0], he[:, 1]) * len(v_o) + np.maximum(he[:, 0], he[:, 1])
    order = stable_order(keys, len(v_o) ** 2)
    same = keys[order][1:] == keys[order][:-1]
    a, b = owner[order][:-1][same], owner[order][1:][same]
    n_pieces, piece = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(len(far),) * 2),
                                           directed=False)
    first = np.unique(piece, return_index=True)[1]
    probe = v_o[f_o[far[first]]].mean(axis=1)
    outside = np.ones(n_pieces, bool)
    for v, f in removers:
        outside &= winding_numbers(v, f, probe) < 0.5
    kept[far] = outside[piece]
    return kept


def _stitched(piece: _Piece, v_o: np.ndarray, f_o: np.ndarray, near: np.ndarray, far_kept: np.ndarray,
              kept_o: np.ndarray) -> tuple[np.ndarray, ...]:
    """The library's near triangles joined to M_o's kept far faces along the loop L.

    Raises :class:`BooleanMergeError` if the two do not meet edge for edge (the library
    moved or removed a loop vertex), so a broken result never leaves this module.
    """
    n_o = len(v_o)
    orig = piece.vertex_source == ORIGINAL
    # output vertices: the piece's, then M_o's vertices used only by kept far faces
    to_out = np.full(n_o, -1)
    to_out[piece.source_index[orig]] = np.flatnonzero(orig)
    far_f = f_o[far_kept]
    extra = np.setdiff1d(np.unique(far_f), piece.source_index[orig])
    to_out[extra] = len(piece.vertices) + np.arange(len(extra))
    vertices = np.concatenate([piece.vertices, v_o[extra]])
    faces = np.concatenate([piece.faces, to_out[far_f]])
    face_source = np.concatenate([piece.face_source, np.full(len(far_f), ORIGINAL, np.int8)])
    vertex_source = np.concatenate([piece.vertex_source, np.full(len(extra), ORIGINAL, np.int8)])
    source_index = np.concatenate([piece.source_index, extra])
    # the seam between the two parts must be exactly the loop edges whose far face is kept
    loop = _loop_edges(f_o, near | ~far_kept, n_o) if far_kept.any() else np.zeros((0, 2), np.int64)
    he_piece = directed_edges(piece.faces)
    n = len(vertices)
    keys_piece = edge_keys(he_piece, n)
    open_piece = he_piece[~isin(edge_keys(he_piece[:, ::-1], n), keys_piece)]
    want = np.sort(edge_keys(to_out[loop], n)) if len(loop) else np.zeros(0, np.int64)
    got = np.sort(edge_keys(open_piece, n))
    if not np.array_equal(want, got):
        raise BooleanMergeError(
            f"the Boolean library's result does not meet the preserved surface: {len(np.setdiff1d(want, got))} "
            f"loop edges missing, {len(np.setdiff1d(got, want))} unexpected open edges (manifold3d "
            f"{getattr(manifold3d, '__version__', '?')}); please report this with the meshes")
    from_o = vertex_source == ORIGINAL
    source_index[from_o] = kept_o[source_index[from_o]]
    return vertices, faces, face_source, vertex_source, source_index


def _boolean(a: manifold3d.Manifold, b: manifold3d.Manifold, operation: str) -> manifold3d.Manifold:
    """The library call, in one place (the preservation tests swap in a re-tessellating one)."""
    return a + b if operation is Operation.INSERT else a - b


def _check_difference(face_source, bits, cutter: str) -> None:
    if len(face_source) == 0:
        raise BooleanMergeError(f"{cutter} encloses the whole original: the difference is empty")
    if not ((bits & 1) & (bits >> _CODE[cutter] & 1)).any():
        if not (face_source == _CODE[cutter]).any():
            raise BooleanMergeError(f"no intersection: the {cutter} does not overlap the original, so "
                                    "the difference equals the input; move it onto the surface")
        raise BooleanMergeError(f"no intersection: the {cutter} lies strictly inside the original and "
                                "would only carve an internal cavity; move it so it crosses the surface")


def _operands(region, operation: Operation, check_region: bool
              ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]], list[str]]:
    """Per source tag, the prepared arrays of the region (or of a replacement's cut and new part)
    and their cleaned→caller vertex map, and the notes on what was repaired."""
    if operation.two_parts:
        if not (isinstance(region, (tuple, list)) and len(region) == 2
                and not isinstance(region[0], np.ndarray)):
            raise TypeError("replace takes region=(cut, new): two meshes, the solid to remove "
                            "from the original and the part to unite with the rest")
        named = (("cut", CUT, region[0]), ("new", REGION, region[1]))
    else:
        named = (("region", REGION, region),)
    notes: list[str] = []
    operands: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for name, tag, mesh in named:
        v, f, kept, repaired = _prepared_operand(mesh, name, check_region)
        operands[tag] = (v, f, kept)
        notes += repaired
    return operands, notes


def _check_union(face_source, bits, operation: Operation) -> None:
    """Raise unless the region (a replacement's new part) meets the original along a seam."""
    if ((bits >> REGION & 1) & (_popcount(bits) >= 2)).any():
        return
    # no seam: say which way the operands miss each other, so the caller knows how to move them
    part = "new part" if operation.two_parts else "region"
    if not (face_source == REGION).any():
        raise BooleanMergeError(f"no intersection: the {part} lies entirely inside the "
                                f"{'rest of the ' if operation.two_parts else ''}original, so the "
                                "union adds nothing; move it so it crosses the surface")
    if operation is Operation.INSERT and not (face_source == ORIGINAL).any():
        raise BooleanMergeError("no intersection: the region encloses the whole original, "
                                "so the union is just the region")
    raise BooleanMergeError(f"no intersection: the {part} does not touch the original; "
                            "move it so it overlaps the surface")


def _source_bits(faces: np.ndarray, face_source: np.ndarray, n: int) -> np.ndarray:
    """Per vertex, the set of face sources around it as bits (1 << source)."""
    bits = np.zeros(n, np.int64)
    for c in range(3):
        np.bitwise_or.at(bits, faces[:, c], 1 << face_source.astype(np.int64))
    return bits


def boolean_merge(original, region, operation: Operation | str = Operation.INSERT, *,
                  check_self_intersections: bool = True,
                  check_region_self_intersections: bool | None = None,
                  work_radius: float | None = None,
                  original_pairs: Beside | None = None) -> BooleanResult:
    """The merged mesh M_t of the original M_o and an edited region, with V_in and provenance.

    ========================= ================================================
    original                  M_o: ``(vertices, faces)`` or a trimesh-like object;
                              closed and oriented near the edit; holes and
                              self-intersections far from it are reported in
                              ``notes`` and kept as they are
    region                    insert (union) and delete (difference): the region
                              mesh M_r. Replace and drag: a
                              pair ``(cut, new)``; the result is
                              ``(M_o - cut) ∪ new``. Inside-out or
                              inconsistently wound operands are re-oriented
                              (a note says so)
    operation                 an :class:`~cm_mitsuba.spec.Operation` or its word
                              (``'union'`` and ``'difference'`` name insert and delete)
    check_self_intersections  look for self-intersections of M_o (those within
                              ``work_radius`` of the edit are errors)
    check_region_self_intersections
                              the same for the region / cut / new meshes
                              (default: as ``check_self_intersections``). Regions
                              extracted from a generated mesh can carry a few
                              touching slivers that manifold3d resolves; the
                              fused output is validated instead
    work_radius               how close to an operand's surface a defect of M_o
                              blocks the edit; default ``WORK_RADIUS`` (0.1) x
                              M_o's diagonal
    original_pairs            :func:`self_intersecting_face_pairs` of ``weld(original)``
                              already being looked for (:class:`~cm_mitsuba.parallel.Beside`)
                              by a caller that started it before its own work on the
                              inputs; by default the search starts here
    ========================= ================================================

    Preservation does not rest on the Boolean library: the library is given a proxy of
    M_o (:func:`boolean_proxy`) in which only the faces near the operands are M_o's own;
    the result is its near triangles stitched, along a loop of M_o's edges, to M_o's far
    faces copied verbatim (same vertex bits, same connectivity). The arrays passed in are
    never modified. Raises :class:`MeshDefectError` for bad meshes and
    :class:`BooleanMergeError` for an unknown operation or meshes that do not intersect.
    """
    operation = Operation.of(operation, error=BooleanMergeError)
    check_region = check_self_intersections if check_region_self_intersections is None \
        else check_region_self_intersections
    raw_v, raw_f = as_mesh_arrays(original, "original")
    v_o, f_o, kept_o = weld(raw_v, raw_f)
    # The Boolean needs only M_o's holes: its self-intersections (1 s of a 100k-face mesh) are
    # looked for beside everything else it does and judged after it, and where they are near the
    # edit they are named even when they made the Boolean fail. (Not on NaNs: those are an error.)
    search = (original_pairs or original_self_intersections(v_o, f_o)) if check_self_intersections \
        else Beside.done(np.zeros((0, 2), np.int64))
    with search:
        operands, notes = _operands(region, operation, check_region)
        surfaces = [(v, f) for v, f, _ in operands.values()]
        diag = float(np.linalg.norm(v_o.max(0) - v_o.min(0))) if len(v_o) else 0.0
        radius = WORK_RADIUS * diag if work_radius is None else float(work_radius)
        errors, found, far_holes, near_edit = original_defects(v_o, f_o, surfaces, radius)
        if errors:
            raise MeshDefectError("original cannot enter a Boolean: " + "; ".join(errors))
        merged, failure = _caught(lambda: _merged(v_o, f_o, kept_o, operands, operation, far_holes, diag))
        pairs = search.result()
    errors, more = _intersections_judged(pairs, v_o[f_o], near_edit, radius)
    if errors:
        raise MeshDefectError("original cannot enter a Boolean: " + "; ".join(errors))
    if failure is not None:
        raise failure
    vertices, faces, face_source, vertex_source, source_index, seam = merged
    return BooleanResult(vertices, faces, face_source, vertex_source, source_index, seam, operation,
                         tuple(notes + found + more))


def original_self_intersections(welded_vertices: np.ndarray, welded_faces: np.ndarray) -> Beside:
    """M_o's self-intersecting face pairs (of ``weld(original)``), looked for beside the caller's own
    work, for :func:`boolean_merge`'s ``original_pairs``; none looked for on NaNs (an error anyway)."""
    if not len(welded_faces) or not np.isfinite(welded_vertices).all():
        return Beside.done(np.zeros((0, 2), np.int64))
    return Beside(lambda: self_intersecting_face_pairs(welded_vertices, welded_faces))


def _caught(call):
    """``(call(), None)``, or ``(None, the package's error it raised)``."""
    try:
        return call(), None
    except CMError as exc:
        return None, exc


def _merged(v_o, f_o, kept_o, operands: dict, operation: Operation, far_holes, diag: float):
    """:func:`boolean_merge` once M_o's defects are judged: the merged arrays and the seam."""
    surfaces = [(v, f) for v, f, _ in operands.values()]
    near = near_faces(v_o, f_o, surfaces, NEAR_GAP * diag)
    proxy_v, proxy_f = boolean_proxy(v_o, f_o, near, far_holes, PROXY_DEPTH * diag)

    solid_o = _to_manifold(proxy_v, proxy_f, ORIGINAL)
    solids, inputs = {}, {ORIGINAL: proxy_v}
    for tag, (v, f, _) in operands.items():
        solids[tag] = _to_manifold(v, f, tag)
        inputs[tag] = v
    kept = {ORIGINAL: kept_o, **{tag: k for tag, (_, _, k) in operands.items()}}

    def result_of(solid, removers):
        piece = _near_piece(solid, inputs, len(v_o))
        parts = _stitched(piece, v_o, f_o, near, _far_kept(v_o, f_o, near, removers), kept_o)
        return parts, _source_bits(parts[1], parts[2], len(parts[0]))

    if operation.two_parts:
        rest = _boolean(solid_o, solids[CUT], Operation.DELETE)
        (_, _, fs, _, _), bits = result_of(rest, [operands[CUT][:2]])
        _check_difference(fs, bits, "cut")
        merged, removers = _boolean(rest, solids[REGION], Operation.INSERT), [operands[CUT][:2], operands[REGION][:2]]
    else:
        merged, removers = _boolean(solid_o, solids[REGION], operation), [operands[REGION][:2]]
    (vertices, faces, face_source, vertex_source, source_index), bits = result_of(merged, removers)
    for tag in (REGION, CUT):
        sel = vertex_source == tag
        if sel.any():
            source_index[sel] = kept[tag][source_index[sel]]

    if operation is Operation.DELETE:
        _check_difference(face_source, bits, "region")
    else:
        _check_union(face_source, bits, operation)
    return vertices, faces, face_source, vertex_source, source_index, np.flatnonzero(_popcount(bits) >= 2)


def refine_mesh(vertices: np.ndarray, faces: np.ndarray, max_edge: float,
                max_rounds: int = 12, where=None) -> tuple[np.ndarray, np.ndarray]:
    """The mesh with edges longer than ``max_edge`` split at their midpoints until none is (shape unchanged).

    An edited-region mesh M_r often has long triangles (a cylinder's sides): the
    band around the seam then holds too few of its vertices to re-make. Its
    vertices need not survive bit for bit, so it is refined before the Boolean.
    Every face next to a split edge is re-triangulated with it (1, 2 or 3 split
    edges per face), so the result stays conforming: no T-junctions, still closed.
    ``where`` (a callable from (E,3) edge midpoints to (E,) bool) limits the splits to
    edges it accepts, e.g. those near the other mesh, where the band will be.
    """
    if not max_edge > 0:
        raise ValueError(f"refine_mesh needs max_edge > 0, got {max_edge}")
    v = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64).copy()
    for _ in range(int(max_rounds)):
        corners = np.stack([f, np.roll(f, -1, axis=1)], axis=2)          # (F,3,2): edge k = (f[k], f[k+1])
        keys = np.sort(corners, axis=2).reshape(-1, 2)
        edges, inverse = unique_rows(keys, return_inverse=True)
        length = row_norms(v[edges[:, 0]] - v[edges[:, 1]])
        long = length > max_edge
        if where is not None and long.any():
            long[long] = where(0.5 * (v[edges[long, 0]] + v[edges[long, 1]]))
        if not long.any():
            break
        mid = np.full(len(edges), -1)
        mid[long] = len(v) + np.arange(long.sum())
        v = np.concatenate([v, 0.5 * (v[edges[long, 0]] + v[edges[long, 1]])])
        m = mid[inverse.reshape(-1, 3)]                                   # (F,3) midpoint of edge k or -1
        f = np.concatenate([_split_faces(f, m, n) for n in range(4)])
    return v, f


def _split_faces(f: np.ndarray, m: np.ndarray, n_split: int) -> np.ndarray:
    """Faces with ``n_split`` split edges re-triangulated (orientation kept)."""
    sel = (m >= 0).sum(axis=1) == n_split
    f, m = f[sel], m[sel]
    if n_split == 0 or len(f) == 0:
        return f
    if n_split == 3:
        a, b, c = f.T
        ab, bc, ca = m.T
        return np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    # rotate each face so that edge 0 is split (and, with two splits, edge 1 too)
    out = []
    for r in range(3):
        fr, mr = np.roll(f, -r, axis=1), np.roll(m, -r, axis=1)
        if n_split == 1:
            ok = mr[:, 0] >= 0
        else:
            ok = (mr[:, 0] >= 0) & (mr[:, 1] >= 0)
        a, b, c = fr[ok].T
        ab, bc = mr[ok, 0], mr[ok, 1]
        if n_split == 1:
            out += [np.stack([a, ab, c], 1), np.stack([ab, b, c], 1)]
        else:
            out += [np.stack([a, ab, c], 1), np.stack([ab, b, bc], 1), np.stack([ab, bc, c], 1)]
        f, m = fr[~ok], mr[~ok]
        f, m = np.roll(f, r, axis=1), np.roll(m, r, axis=1)
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)
