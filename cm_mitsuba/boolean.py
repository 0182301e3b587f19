"""Mesh Boolean merge of the original mesh M_o with an edited-region mesh M_r (paper Sec. 3.2).

Insertion is a union, deletion a difference, and a replacement cuts a solid out of
M_o and unites a new part with the rest. The Boolean runs in manifold3d's float64
``Mesh64`` path; every output vertex is traced back to the input vertex it came
from (through two extra vertex-property channels: input index and source tag), and
vertices that come from M_o unchanged carry the caller's float64 coordinates
bit for bit.

Inputs are cleaned (:func:`clean_mesh`) and validated (:func:`mesh_defects`)
first, so bad meshes fail with one :class:`MeshDefectError` naming the defect
instead of an empty manifold or a deep library error. Pure numpy + manifold3d.
"""
from __future__ import annotations

from dataclasses import dataclass

import manifold3d
import numpy as np

__all__ = [
    "ORIGINAL", "REGION", "CUT", "CREATED", "OPERATIONS",
    "MeshDefectError", "BooleanMergeError", "BooleanResult",
    "clean_mesh", "self_intersecting_face_pairs", "signed_volume", "mesh_defects", "validate_mesh",
    "boolean_merge",
]

#: ``face_source`` / ``vertex_source`` codes. REGION is the inserted / subtracted
#: mesh, or the new part of a replacement; CUT is the solid a replacement removes.
ORIGINAL, REGION, CUT = 0, 1, 2
#: ``vertex_source`` of vertices the Boolean created (they lie on the intersection curve).
CREATED = -1
OPERATIONS = ("union", "difference", "replace")

_SOURCE_NAMES = {ORIGINAL: "original", REGION: "region", CUT: "cut"}


class MeshDefectError(ValueError):
    """An input mesh cannot enter a Boolean: open, non-manifold, self-intersecting, ..."""


class BooleanMergeError(ValueError):
    """The Boolean is ill-posed: unknown operation, or the meshes do not intersect."""


# ----------------------------------------------------------------------------
#  Input coercion and hygiene
# ----------------------------------------------------------------------------

def _as_arrays(mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Float64 (V,3) / int64 (F,3) copies of a ``(vertices, faces)`` pair or a trimesh-like object."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        vertices, faces = mesh
    else:
        raise TypeError(f"{name}: expected a (vertices, faces) pair or an object with "
                        f".vertices/.faces, got {type(mesh).__name__}")
    v = np.array(vertices, dtype=np.float64, copy=True)
    f = np.array(faces, copy=True)
    if v.size == 0 or f.size == 0:
        raise MeshDefectError(f"{name}: empty mesh ({v.size // 3} vertices, {f.size // 3} faces); "
                              "pass a closed triangle mesh")
    if v.ndim != 2 or v.shape[1] != 3:
        raise TypeError(f"{name}: vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise TypeError(f"{name}: faces must be an integer array of shape (F, 3), got "
                        f"{f.dtype} {f.shape} (triangulate quads first)")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshDefectError(f"{name}: face indices out of range [0, {len(v)}) "
                              f"(min {f.min()}, max {f.max()})")
    return v, f


def _clean(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`clean_mesh` plus, per kept vertex, the index of its first copy in ``v``."""
    # Texture seams split one position into several vertices; weld exact duplicates,
    # keeping the order of first appearance so indices stay recognisable.
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    kept = first[order]
    f = rank[inverse.reshape(-1)][f]
    v = v[kept]
    # Faces that repeat an index (often created by the weld) or span no area.
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    with np.errstate(invalid="ignore"):
        zero = area2 == 0.0
    f = f[~(repeated | zero)]
    # Drop vertices no face uses any more.
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f], kept[used]


def clean_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A welded copy of a triangle mesh: ``(vertices (V',3) float64, faces (F',3) int64)``.

    Merges exactly duplicate vertex positions (texture-seam splits), drops faces with a
    repeated index or exactly zero area, and drops unreferenced vertices. Vertex order
    follows first appearance. Does not repair anything else: see :func:`mesh_defects`.
    """
    v, f = _as_arrays((vertices, faces), "mesh")
    v, f, _ = _clean(v, f)
    return v, f


# ----------------------------------------------------------------------------
#  Validation
# ----------------------------------------------------------------------------

def _triangle_pairs_intersect(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Per pair, whether triangles ``a[k]`` and ``b[k]`` (k,3,3) overlap by more than ``tol``.

    Separating-axis test on 17 axes: both normals, the 9 edge-edge cross products
    and the 6 in-plane edge normals (the last ones decide coplanar pairs).
    """
    ea = np.roll(a, -1, axis=1) - a
    eb = np.roll(b, -1, axis=1) - b
    na = np.cross(ea[:, 0], ea[:, 1])
    nb = np.cross(eb[:, 0], eb[:, 1])
    axes = [na, nb]
    axes += [np.cross(ea[:, i], eb[:, j]) for i in range(3) for j in range(3)]
    axes += [np.cross(na, ea[:, i]) for i in range(3)] + [np.cross(nb, eb[:, i]) for i in range(3)]
    axes = np.stack(axes, axis=1)                                   # (k,17,3)
    pa = np.einsum("kad,kvd->kav", axes, a)
    pb = np.einsum("kad,kvd->kav", axes, b)
    slack = tol * np.linalg.norm(axes, axis=2)
    separated = (pa.max(2) < pb.min(2) + slack) | (pb.max(2) < pa.min(2) + slack)
    return ~separated.any(axis=1)


def self_intersecting_face_pairs(vertices: np.ndarray, faces: np.ndarray,
                                 max_pairs_per_chunk: int = 2_000_000) -> np.ndarray:
    """Index pairs (P,2) of faces that intersect each other without sharing a vertex.

    Broad phase: sweep-and-prune of face bounding boxes along x, then y/z box overlap;
    narrow phase: a vectorised separating-axis triangle test with a touching tolerance
    of 1e-9 of the bounding-box diagonal. Pairs that share a vertex are not tested, so
    a fold between neighbouring faces is not reported.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri = v[f]
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    tol = 1e-9 * diag
    lo, hi = tri.min(1), tri.max(1)
    order = np.argsort(lo[:, 0], kind="stable")
    lo, hi, fs, tri = lo[order], hi[order], f[order], tri[order]
    n = len(fs)
    end = np.searchsorted(lo[:, 0], hi[:, 0] + tol, side="right")
    counts = np.maximum(end - np.arange(n) - 1, 0)
    found = []
    start = 0
    cum = np.cumsum(counts)
    while start < n:
        # Chunk the sweep so the candidate list stays bounded in memory.
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_pairs_per_chunk, side="right")), start + 1)
        ii = np.arange(start, min(stop, n))
        i = np.repeat(ii, counts[ii])
        if len(i):
            offsets = np.arange(len(i)) - np.repeat(np.cumsum(counts[ii]) - counts[ii], counts[ii])
            j = i + 1 + offsets
            keep = np.all((lo[j, 1:] <= hi[i, 1:] + tol) & (lo[i, 1:] <= hi[j, 1:] + tol), axis=1)
            i, j = i[keep], j[keep]
            shares = (fs[i][:, :, None] == fs[j][:, None, :]).any(axis=(1, 2))
            i, j = i[~shares], j[~shares]
            hit = _triangle_pairs_intersect(tri[i], tri[j], tol)
            found.append(np.stack([order[i[hit]], order[j[hit]]], axis=1))
        start = min(stop, n)
    pairs = np.concatenate(found) if found else np.zeros((0, 2), np.int64)
    return np.sort(pairs, axis=1)


def _edge_report(f: np.ndarray) -> tuple[int, int, int]:
    """(boundary edges, non-manifold edges, manifold edges whose two faces agree in direction)."""
    he = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    und, und_counts = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    _, dir_counts = np.unique(he, axis=0, return_counts=True)
    return int((und_counts == 1).sum()), int((und_counts > 2).sum()), int((dir_counts > 1).sum())


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem; negative for inward-facing winding."""
    t = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def mesh_defects(vertices: np.ndarray, faces: np.ndarray,
                 check_self_intersections: bool = True) -> list[str]:
    """Why a mesh is not a closed, oriented, embedded solid: a list of messages, empty if fine.

    Checks, in order: empty, NaN/inf coordinates, open boundary, non-manifold edges,
    inconsistent orientation, zero or negative volume, and (optionally)
    self-intersections (:func:`self_intersecting_face_pairs`).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(v) == 0 or len(f) == 0:
        return ["empty mesh: no vertices or no faces"]
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        return [f"non-finite coordinates: {int(bad.sum())} vertices are NaN/inf (first: "
                f"{int(np.flatnonzero(bad)[0])}); fix or remove them"]
    defects = []
    boundary, nonmanifold, misoriented = _edge_report(f)
    if boundary:
        defects.append(f"open boundary: {boundary} boundary edges (the surface has holes; "
                       "close it, e.g. fill the holes, before a Boolean)")
    if nonmanifold:
        defects.append(f"non-manifold edges: {nonmanifold} edges are shared by more than two faces")
    if misoriented:
        defects.append(f"inconsistent orientation: {misoriented} edges are traversed in the same "
                       "direction by both faces (re-orient the faces consistently)")
    if not defects:
        diag = float(np.linalg.norm(v.max(0) - v.min(0)))
        vol = signed_volume(v, f)
        if abs(vol) <= 1e-9 * diag ** 3:
            defects.append(f"zero volume ({vol:.3g}): the surface encloses no solid")
        elif vol < 0:
            defects.append(f"negative volume ({vol:.3g}): faces point inward; reverse the "
                           "winding (faces[:, ::-1])")
    if check_self_intersections:
        pairs = self_intersecting_face_pairs(v, f)
        if len(pairs):
            defects.append(f"self-intersection: {len(pairs)} pairs of non-adjacent faces intersect "
                           f"(e.g. faces {pairs[0, 0]} and {pairs[0, 1]}); remesh or repair the surface")
    return defects


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh",
                  check_self_intersections: bool = True) -> None:
    """Raise :class:`MeshDefectError` listing every defect :func:`mesh_defects` finds."""
    defects = mesh_defects(vertices, faces, check_self_intersections)
    if defects:
        raise MeshDefectError(f"{name} cannot enter a Boolean: " + "; ".join(defects))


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
    operation      'union', 'difference' or 'replace'
    ============== =============================================================
    """
    vertices: np.ndarray
    faces: np.ndarray
    face_source: np.ndarray
    vertex_source: np.ndarray
    source_index: np.ndarray
    seam_vertices: np.ndarray
    operation: str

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
        return (f"BooleanResult(operation={self.operation!r}, vertices={len(self.vertices)}, "
                f"faces={len(self.faces)}, seam_vertices={len(self.seam_vertices)}, "
                f"vertex_source={counts})")


def _prepared(mesh, name: str, check_self_intersections: bool):
    """Cleaned, validated arrays of one input and its cleaned→caller vertex index map."""
    raw_v, raw_f = _as_arrays(mesh, name)
    v, f, kept = _clean(raw_v, raw_f)
    if name != "original" and mesh_defects(v, f, False) and not mesh_defects(raw_v, raw_f, False):
        # An edit operand may touch itself at a point (two sheets meeting): welding coincident
        # vertices would pinch it into a non-manifold mesh, while as given it is a valid solid.
        v, f, kept = raw_v, raw_f, np.arange(len(raw_v))
    validate_mesh(v, f, name, check_self_intersections)
    return v, f, kept


def _to_manifold(v: np.ndarray, f: np.ndarray, tag: int) -> tuple[manifold3d.Manifold, int]:
    # Channels 3/4 (input index, source tag) are interpolated on created vertices,
    # so an exact integer index whose position matches is a surviving input vertex.
    props = np.column_stack([v, np.arange(len(v), dtype=np.float64), np.full(len(v), float(tag))])
    solid = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(props),
        tri_verts=np.ascontiguousarray(f, dtype=np.uint64))).as_original()
    if solid.status() != manifold3d.Error.NoError:
        raise MeshDefectError(f"{_SOURCE_NAMES[tag]}: manifold3d rejected the mesh "
                              f"({solid.status().name}); check it with mesh_defects()")
    return solid, solid.original_id()


def _extract(solid: manifold3d.Manifold, ids: dict[int, int], inputs: dict[int, tuple]):
    """Welded output arrays plus provenance, from a manifold built by :func:`_to_manifold` inputs."""
    if solid.is_empty():
        empty = np.zeros(0, np.int64)
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), empty.astype(np.int8), \
            empty.astype(np.int8), empty, empty
    mesh = solid.to_mesh64()
    props = np.asarray(mesh.vert_properties, np.float64)
    tri = np.asarray(mesh.tri_verts, np.int64).reshape(-1, 3)
    run_index = np.asarray(mesh.run_index, np.int64)
    run_source = np.array([ids[int(i)] for i in np.asarray(mesh.run_original_id)], np.int8)
    face_source = np.repeat(run_source, np.diff(run_index) // 3)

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
    # Later sources never overwrite ORIGINAL: a position shared by M_o wins.
    for source in sorted(inputs, reverse=True):
        v_in, kept = inputs[source]
        k = np.rint(index).astype(np.int64)
        cand = (tag == source) & (index == k) & (k >= 0) & (k < len(v_in)) & (out_of_prop >= 0)
        cand_idx = np.flatnonzero(cand)
        diag = float(np.linalg.norm(v_in.max(0) - v_in.min(0)))
        same = np.all(np.abs(props[cand_idx, :3] - v_in[k[cand_idx]]) <= 1e-12 * diag, axis=1)
        cand_idx = cand_idx[same]
        out = out_of_prop[cand_idx]
        vertices[out] = v_in[k[cand_idx]]      # the caller's float64 bits, not a round trip
        vertex_source[out] = source
        source_index[out] = kept[k[cand_idx]]

    bits = np.zeros(len(used), np.int64)
    for c in range(3):
        np.bitwise_or.at(bits, faces[:, c], 1 << face_source.astype(np.int64))
    return vertices, faces, face_source, vertex_source, source_index, bits


def _popcount(bits: np.ndarray) -> np.ndarray:
    return sum((bits >> s) & 1 for s in (ORIGINAL, REGION, CUT))


_CODE = {"region": REGION, "cut": CUT}


def _check_difference(face_source, bits, cutter: str) -> None:
    if len(face_source) == 0:
        raise BooleanMergeError(f"{cutter} encloses the whole original: the difference is empty")
    if not ((bits & 1) & (bits >> _CODE[cutter] & 1)).any():
        if not (face_source == _CODE[cutter]).any():
            raise BooleanMergeError(f"no intersection: the {cutter} does not overlap the original, so "
                                    "the difference equals the input; move it onto the surface")
        raise BooleanMergeError(f"no intersection: the {cutter} lies strictly inside the original and "
                                "would only carve an internal cavity; move it so it crosses the surface")


def boolean_merge(original, region, operation: str = "union", *,
                  check_self_intersections: bool = True,
                  check_region_self_intersections: bool | None = None) -> BooleanResult:
    """The merged mesh M_t of the original M_o and an edited region, with V_in and provenance.

    ========================= ================================================
    original                  M_o: ``(vertices, faces)`` or a trimesh-like object;
                              closed, oriented, not self-intersecting
    region                    ``'union'`` (insertion) and ``'difference'``
                              (deletion): the region mesh M_r. ``'replace'``: a
                              pair ``(cut, new)``; the result is
                              ``(M_o - cut) ∪ new``
    operation                 ``'union'``, ``'difference'`` or ``'replace'``
    check_self_intersections  validate inputs for self-intersections too (the
                              slowest check; manifold3d assumes there are none)
    check_region_self_intersections
                              the same for the region / cut / new meshes only
                              (default: as ``check_self_intersections``). Regions
                              extracted from a generated mesh can carry a few
                              touching slivers that manifold3d resolves; the
                              fused output is validated instead
    ========================= ================================================

    Inputs are welded and cleaned (:func:`clean_mesh`) and validated; the arrays
    passed in are never modified. Raises :class:`MeshDefectError` for bad meshes and
    :class:`BooleanMergeError` for an unknown operation or meshes that do not
    intersect (the result would be disjoint or unchanged).
    """
    if operation not in OPERATIONS:
        raise BooleanMergeError(f"unknown operation {operation!r}; use one of {OPERATIONS}")
    check_region = check_self_intersections if check_region_self_intersections is None \
        else check_region_self_intersections
    v_o, f_o, kept_o = _prepared(original, "original", check_self_intersections)
    solid_o, id_o = _to_manifold(v_o, f_o, ORIGINAL)
    ids, inputs = {id_o: ORIGINAL}, {ORIGINAL: (v_o, kept_o)}

    if operation == "replace":
        if not (isinstance(region, (tuple, list)) and len(region) == 2
                and not isinstance(region[0], np.ndarray)):
            raise TypeError("replace takes region=(cut, new): two meshes, the solid to remove "
                            "from the original and the part to unite with the rest")
        v_c, f_c, kept_c = _prepared(region[0], "cut", check_region)
        v_n, f_n, kept_n = _prepared(region[1], "new", check_region)
        solid_c, id_c = _to_manifold(v_c, f_c, CUT)
        solid_n, id_n = _to_manifold(v_n, f_n, REGION)
        ids.update({id_c: CUT, id_n: REGION})
        inputs.update({CUT: (v_c, kept_c), REGION: (v_n, kept_n)})
        rest = solid_o - solid_c
        _, _, fs, _, _, bits = _extract(rest, ids, inputs)
        _check_difference(fs, bits, "cut")
        merged = rest + solid_n
    else:
        v_r, f_r, kept_r = _prepared(region, "region", check_region)
        solid_r, id_r = _to_manifold(v_r, f_r, REGION)
        ids[id_r] = REGION
        inputs[REGION] = (v_r, kept_r)
        merged = solid_o + solid_r if operation == "union" else solid_o - solid_r

    vertices, faces, face_source, vertex_source, source_index, bits = _extract(merged, ids, inputs)
    if operation == "difference":
        _check_difference(face_source, bits, "region")
    elif not ((bits >> REGION & 1) & (_popcount(bits) >= 2)).any():
        part = "new part" if operation == "replace" else "region"
        if not (face_source == REGION).any():
            raise BooleanMergeError(f"no intersection: the {part} lies entirely inside the "
                                    f"{'rest of the ' if operation == 'replace' else ''}original, so the "
                                    "union adds nothing; move it so it crosses the surface")
        if operation == "union" and not (face_source == ORIGINAL).any():
            raise BooleanMergeError("no intersection: the region encloses the whole original, "
                                    "so the union is just the region")
        raise BooleanMergeError(f"no intersection: the {part} does not touch the original; "
                                "move it so it overlaps the surface")
    seam = np.flatnonzero(_popcount(bits) >= 2)
    return BooleanResult(vertices, faces, face_source, vertex_source, source_index, seam, operation)


def refine_mesh(vertices: np.ndarray, faces: np.ndarray, max_edge: float,
                max_rounds: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """The mesh with edges longer than ``max_edge`` split at their midpoints until none is (shape unchanged).

    An edited-region mesh M_r often has long triangles (a cylinder's sides): the
    band around the seam then holds too few of its vertices to re-make. Its
    vertices need not survive bit for bit, so it is refined before the Boolean.
    Every face next to a split edge is re-triangulated with it (1, 2 or 3 split
    edges per face), so the result stays conforming: no T-junctions, still closed.
    """
    if not max_edge > 0:
        raise ValueError(f"refine_mesh needs max_edge > 0, got {max_edge}")
    v = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64).copy()
    for _ in range(int(max_rounds)):
        corners = np.stack([f, np.roll(f, -1, axis=1)], axis=2)          # (F,3,2): edge k = (f[k], f[k+1])
        keys = np.sort(corners, axis=2).reshape(-1, 2)
        edges, inverse = np.unique(keys, axis=0, return_inverse=True)
        length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
        long = length > max_edge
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
