"""The one place that says whether a mesh is usable: array coercion and welding, edge topology,
orientation, volume, self-intersections (a box-grid broad phase and a separating-axis test), as
messages (:func:`mesh_defects`, :func:`surface_defects`) or as counts (:func:`mesh_validity`).

Every stage asks these questions with these functions; numpy and scipy only.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import BadInput
from .core import isin, row_norms, signed_volume, stable_order, unique_rows, unique_values

__all__ = ["MeshDefectError", "as_mesh_arrays", "weld", "clean_mesh", "self_intersecting_face_pairs", "box_pairs", "triangles_intersect",
           "directed_edges", "edge_keys", "edge_report", "describe_where", "mesh_defects", "surface_defects",
           "mesh_validity", "manifold_vertices"]


class MeshDefectError(BadInput):
    """An input mesh cannot enter a Boolean: open, non-manifold, self-intersecting, ..."""



# ----------------------------------------------------------------------------
#  Input coercion and hygiene
# ----------------------------------------------------------------------------

def as_mesh_arrays(mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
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


def weld(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`clean_mesh` plus, per kept vertex, the index of its first copy in ``v``."""
    # Texture seams split one position into several vertices; weld exact duplicates,
    # keeping the order of first appearance so indices stay recognisable.
    _, first, inverse = unique_rows(v, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    kept = first[order]
    f = rank[inverse.reshape(-1)][f]
    v = v[kept]
    # Faces that repeat an index (often created by the weld) or span no area.
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area2 = row_norms(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))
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
    v, f = as_mesh_arrays((vertices, faces), "mesh")
    v, f, _ = weld(v, f)
    return v, f


# ----------------------------------------------------------------------------
#  Validation
# ----------------------------------------------------------------------------

def triangles_intersect(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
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
    slack = tol * row_norms(axes)
    separated = (pa.max(2) < pb.min(2) + slack) | (pb.max(2) < pa.min(2) + slack)
    return ~separated.any(axis=1)


def _range_pairs(first: np.ndarray, end: np.ndarray, max_pairs: int = 250_000):
    """Chunks ``(i, j)`` of every pair with ``first[i] <= j < end[i]``, at most ~``max_pairs`` a chunk.

    (The separating-axis test holds ~1 kB of temporaries per pair: bigger chunks spend more
    on fresh memory than they save in calls, 2x on the first search of a 100k-face mesh.)"""
    counts = np.maximum(end - first, 0)
    cum = np.cumsum(counts)
    start, n = 0, len(counts)
    while start < n:
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_pairs, side="right")), start + 1)
        ii = np.arange(start, min(stop, n))
        i = np.repeat(ii, counts[ii])
        if len(i):
            j = np.repeat(first[ii] - (np.cumsum(counts[ii]) - counts[ii]), counts[ii]) + np.arange(len(i))
            yield i, j
        start = min(stop, n)


def box_pairs(lo: np.ndarray, hi: np.ndarray, tol: float, interest: np.ndarray | None = None):
    """Chunks ``(i, j)``, i < j, of the boxes that overlap (within ``tol``), at least one of each
    pair in ``interest`` if given: a uniform grid of cells about twice the median box, boxes
    listed under every cell they touch, each pair taken once, in the cell of its overlap's corner."""
    n = len(lo)
    if n < 2:
        return
    if interest is not None:
        # only boxes near the boxes of interest can pair with them
        if not interest.any():
            return
        reach = np.all((lo <= hi[interest].max(axis=0) + tol) & (hi >= lo[interest].min(axis=0) - tol), axis=1)
        sub = np.flatnonzero(reach)
        if len(sub) < n:
            for a, b in box_pairs(lo[sub], hi[sub], tol, interest[sub]):
                yield sub[a], sub[b]
            return
    owner, key, c_lo, dims, big = _cell_entries(lo, hi, tol, interest)
    group_end = np.searchsorted(key, key, side="right")
    # per-axis columns: millions of candidate pairs are tested one axis at a time (reductions over
    # rows of three cost 4x as much)
    cx, cy, cz = (np.ascontiguousarray(c_lo[:, d]) for d in range(3))
    lx, ly, lz = (np.ascontiguousarray(lo[:, d]) for d in range(3))
    hx, hy, hz = (np.ascontiguousarray(hi[:, d] + tol) for d in range(3))
    for i, j in _range_pairs(np.arange(len(owner)) + 1, group_end):
        a, b = np.minimum(owner[i], owner[j]), np.maximum(owner[i], owner[j])
        # a pair is listed by the one cell holding the lower corner of the two boxes' overlap (the
        # cells' keys are one-to-one: dims leaves a spare index on each axis)
        corner = (np.maximum(cx[a], cx[b]) * dims[1] + np.maximum(cy[a], cy[b])) * dims[2] + np.maximum(cz[a], cz[b])
        keep = (key[i] == corner) & (a != b)
        if interest is not None:
            keep &= interest[a] | interest[b]
        a, b = a[keep], b[keep]
        overlap = ((lx[b] <= hx[a]) & (lx[a] <= hx[b]) & (ly[b] <= hy[a]) & (ly[a] <= hy[b])
                   & (lz[b] <= hz[a]) & (lz[a] <= hz[b]))
        yield a[overlap], b[overlap]
    for g in np.flatnonzero(big):
        others = np.flatnonzero(np.all((lo <= hi[g] + tol) & (lo[g] <= hi + tol), axis=1))
        others = others[(others != g) & (big[others] <= (others > g))]    # big-big pairs once
        if interest is not None:
            others = others[interest[others] | interest[g]]
        yield np.minimum(g, others), np.maximum(g, others)


def _cell_entries(lo: np.ndarray, hi: np.ndarray, tol: float, interest: np.ndarray | None):
    """:func:`box_pairs`' grid: one entry per (box, cell it touches), sorted by the cell's key
    (``owner``, ``key``), each box's lowest cell (``c_lo``), the grid's ``dims``, and the boxes too
    big to list (``big``, more than 27 cells), which are paired by a direct test instead."""
    extent = np.maximum((hi - lo).max(axis=1), tol)
    cell = 2.0 * float(np.median(extent)) or 1.0
    origin = lo.min(axis=0)
    c_lo = np.floor((lo - tol - origin) / cell).astype(np.int64)
    c_hi = np.floor((hi + tol - origin) / cell).astype(np.int64)
    span = c_hi - c_lo + 1
    dims = c_hi.max(axis=0) + 2
    count = span.prod(axis=1)
    big = count > 27
    small = np.flatnonzero(~big)
    owner = np.repeat(small, count[small])
    start = np.repeat(np.cumsum(count[small]) - count[small], count[small])
    k = np.arange(len(owner)) - start                       # which of its cells this entry is
    sp = span[owner]
    offset = np.stack([k % sp[:, 0], (k // sp[:, 0]) % sp[:, 1], k // (sp[:, 0] * sp[:, 1])], axis=1)
    c = c_lo[owner] + offset
    key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    if interest is not None:   # only cells that hold a box of interest
        keep = isin(key, unique_values(key[interest[owner]]))
        owner, key = owner[keep], key[keep]
    order = stable_order(key, int(np.prod(dims.astype(np.float64))) + 1)
    return owner[order], key[order], c_lo, dims, big


def self_intersecting_face_pairs(vertices: np.ndarray, faces: np.ndarray,
                                 among: np.ndarray | None = None) -> np.ndarray:
    """Index pairs (P,2) of faces that intersect each other without sharing a vertex.

    Broad phase: a uniform grid of face bounding boxes (:func:`box_pairs`); narrow phase: a
    vectorised separating-axis triangle test with a touching tolerance of 1e-9 of the
    bounding-box diagonal. Pairs that share a vertex are not tested, so a fold between
    neighbouring faces is not reported. ``among`` (F,) bool limits the search to pairs with
    at least one of those faces (the part of a mesh that changed), which is much faster.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri = v[f]
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 1.0
    tol = 1e-9 * (diag or 1.0)
    lo, hi = tri.min(1), tri.max(1)
    found = []
    for i, j in box_pairs(lo, hi, tol, None if among is None else np.asarray(among, bool)):
        shares = (f[i][:, :, None] == f[j][:, None, :]).any(axis=(1, 2))
        i, j = i[~shares], j[~shares]
        hit = triangles_intersect(tri[i], tri[j], tol)
        found.append(np.stack([i[hit], j[hit]], axis=1))
    pairs = np.concatenate(found) if found else np.zeros((0, 2), np.int64)
    return unique_rows(np.sort(pairs, axis=1)) if len(pairs) else pairs


def directed_edges(f: np.ndarray) -> np.ndarray:
    return f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def edge_keys(e: np.ndarray, n: int) -> np.ndarray:
    return e[:, 0] * n + e[:, 1]


def describe_where(points: np.ndarray) -> str:
    c = points.reshape(-1, 3).mean(axis=0)
    return f"({c[0]:.4g}, {c[1]:.4g}, {c[2]:.4g})"


def edge_report(f: np.ndarray) -> tuple[int, int, int]:
    """(boundary edges, non-manifold edges, manifold edges whose two faces agree in direction)."""
    he = directed_edges(np.asarray(f, np.int64))
    n = int(he.max()) + 1 if len(he) else 1
    und_keys, und_counts = np.unique(edge_keys(np.sort(he, axis=1), n), return_counts=True)
    dir_keys, dir_counts = np.unique(edge_keys(he, n), return_counts=True)
    # an edge of two faces that run it the same way; edges of more faces are non-manifold instead
    manifold = und_keys[und_counts == 2]
    twice = dir_keys[dir_counts > 1]
    twice_und = np.minimum(twice // n, twice % n) * n + np.maximum(twice // n, twice % n)
    return int((und_counts == 1).sum()), int((und_counts > 2).sum()), int(isin(twice_und, manifold).sum())


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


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
    boundary, nonmanifold, misoriented = edge_report(f)
    if boundary:
        defects.append(f"open boundary: {_count(boundary, 'boundary edge')} (the surface has holes; "
                       "close it, e.g. fill the holes, before a Boolean)")
    if nonmanifold:
        defects.append(f"non-manifold edges: {_count(nonmanifold, 'edge')} shared by more than two faces")
    if misoriented:
        defects.append(f"inconsistent orientation: {_count(misoriented, 'edge')} traversed in the same "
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


def manifold_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n_vertices,) bool: the faces round each vertex form one fan (a disk, or a half-disk on a
    boundary), libigl's ``is_vertex_manifold`` test. Vertices no face uses count as manifold.

    Each face's corner at a vertex is joined to the corners of the other faces that share an
    edge with it at that vertex; the vertex is manifold when its corners form one connected
    component. One sparse connected-components pass instead of libigl's per-vertex walk: the
    same answers (a test compares them), 3x faster on 100k faces, where it is asked of every
    candidate band and of both meshes in the report.
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not len(f):
        return np.ones(int(n_vertices), bool)
    corner = f.ravel()                                  # corner 3 i + k of face i, at vertex f[i, k]
    m = int(max(f.max() + 1, n_vertices))
    # a corner's two edges, keyed (its vertex, the edge's other end): the corners of one vertex
    # whose faces share an edge there have a key in common
    key = np.concatenate([corner * m + f[:, [1, 2, 0]].ravel(), corner * m + f[:, [2, 0, 1]].ravel()])
    ids = np.tile(np.arange(len(corner)), 2)
    order = stable_order(key, len(corner) * m)
    key, ids = key[order], ids[order]
    same = key[1:] == key[:-1]
    joins = coo_matrix((np.ones(int(same.sum())), (ids[:-1][same], ids[1:][same])), shape=(len(corner),) * 2)
    _, label = connected_components(joins, directed=False)
    fans = np.bincount(unique_values(corner * len(corner) + label) // len(corner), minlength=m)
    return fans[: int(n_vertices)] <= 1                 # an unused vertex has no fan: manifold


def surface_defects(vertices: np.ndarray, faces: np.ndarray, closed: bool = True) -> list[str]:
    """What keeps a mesh from being a valid surface: a list of messages, empty when it is valid.

    Checks degenerate faces (repeated vertex or near-zero area), duplicate faces, non-manifold edges and
    vertices, inconsistent orientation and, if ``closed``, boundary edges.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    out = []
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        return ["face indices out of range"]
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    twice_area = row_norms(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))
    longest = np.max(row_norms(v[f] - v[f[:, [1, 2, 0]]]), axis=1) if len(f) else twice_area
    degenerate = repeated | (twice_area <= 1e-10 * longest ** 2)
    if degenerate.any():
        out.append(f"{degenerate.sum()} degenerate faces")
    if len(unique_rows(np.sort(f, axis=1))) < len(f):
        out.append("duplicate faces")
    boundary, nonmanifold, misoriented = edge_report(f)
    if nonmanifold:
        out.append(f"{nonmanifold} non-manifold edges")
    if closed and boundary:
        out.append(f"{boundary} boundary edges (mesh not closed)")
    if misoriented:
        out.append("inconsistent face orientation")
    if not manifold_vertices(f, len(v)).all():
        out.append("non-manifold vertices")
    return out


def mesh_validity(vertices: np.ndarray, faces: np.ndarray,
                  check_self_intersections: bool = True) -> dict:
    """Is the mesh a valid closed solid? A dict of counts and flags.

    ``self_intersecting_pairs`` comes from
    :func:`self_intersecting_face_pairs` (own separating-axis test;
    faces sharing a vertex are not tested); ``vertex_manifold`` from
    :func:`manifold_vertices`; degenerate faces repeat an index or have an area below
    1e-12 of the squared bounding-box diagonal.
    """
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V,3) and faces (F,3), got {v.shape} and {f.shape}")
    boundary, nonmanifold, misoriented = edge_report(f)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area = 0.5 * row_norms(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0
    degenerate = repeated | (area < 1e-12 * diag ** 2)
    volume = signed_volume(v, f)
    out = {
        "boundary_edges": boundary, "nonmanifold_edges": nonmanifold,
        "nonmanifold_vertices": int((~manifold_vertices(f, len(v))).sum()),
        "misoriented_edges": misoriented, "degenerate_faces": int(degenerate.sum()),
        "volume": volume,
    }
    out["edge_manifold"] = nonmanifold == 0
    out["vertex_manifold"] = out["nonmanifold_vertices"] == 0
    out["watertight"] = boundary == 0 and nonmanifold == 0
    out["consistently_oriented"] = misoriented == 0
    out["positive_volume"] = volume > 0
    if check_self_intersections:
        out["self_intersecting_pairs"] = int(len(self_intersecting_face_pairs(v, f)))
    return out
