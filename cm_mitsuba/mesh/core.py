"""Triangle meshes as arrays: checks, normals, and conversion to Mitsuba meshes.

Mitsuba is imported only inside :func:`to_mitsuba`, so the array helpers serve
the pure-numpy stages too.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


def to_mitsuba(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh",
               vertex_normals: np.ndarray | None = None, uv: np.ndarray | None = None,
               vertex_attributes: dict[str, np.ndarray] | None = None,
               face_attributes: dict[str, np.ndarray] | None = None,
               bsdf=None):
    """A Mitsuba mesh holding ``vertices`` (V,3), ``faces`` (F,3) and optional data.

    Attributes are per-vertex (V,k) or per-face (F,k) arrays, stored as
    ``vertex_<name>`` / ``face_<name>`` so ``mesh_attribute`` textures and
    ``Mesh.eval_attribute`` can read them.
    """
    import mitsuba as mi

    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1, 3)
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = bsdf
    mesh = mi.Mesh(name, len(v), len(f), has_vertex_normals=vertex_normals is not None,
                   has_vertex_texcoords=uv is not None, props=props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.ravel())
    params["faces"] = mi.UInt32(f.ravel())
    if vertex_normals is not None:
        params["vertex_normals"] = mi.Float(np.asarray(vertex_normals, np.float32).ravel())
    if uv is not None:
        params["vertex_texcoords"] = mi.Float(np.asarray(uv, np.float32).ravel())
    params.update()
    for prefix, attrs, count in (("vertex_", vertex_attributes, len(v)), ("face_", face_attributes, len(f))):
        for key, value in (attrs or {}).items():
            a = np.asarray(value, np.float32).reshape(count, -1)
            mesh.add_attribute(prefix + key, a.shape[1], mi.Float(a.ravel()))
    return mesh


def unique_rows(rows: np.ndarray, return_index: bool = False, return_inverse: bool = False,
                return_counts: bool = False):
    """``np.unique(rows, axis=0, ...)`` with the same outputs, several times faster.

    Rows come back in lexicographic order; ``index`` is each row's first occurrence,
    ``inverse`` is 1-D. numpy compares rows as structured records, which is slow on
    100k-face meshes (edges, positions, faces); here integer rows whose value ranges fit
    are packed into one int64 key, other rows are lexsorted column by column.
    """
    a = np.asarray(rows)
    if a.ndim != 2:
        raise ValueError(f"unique_rows takes a 2-D array, got shape {a.shape}")
    n, k = a.shape
    key = None
    if np.issubdtype(a.dtype, np.integer) and n:
        cols = [a[:, c] for c in range(k)]
        low = [int(c.min()) for c in cols]
        span = [int(c.max()) - lo + 1 for c, lo in zip(cols, low)]
        if np.prod([float(s) for s in span]) >= 2.0 ** 62:
            # wide values (a float's bits): each column by its rank among its distinct values, which
            # keeps the order; three sorts of one column beat a lexsort of all of them
            cols = [np.unique(c, return_inverse=True)[1].reshape(-1) for c in cols]
            low = [0] * k
            span = [int(c.max()) + 1 for c in cols]
        if np.prod([float(s) for s in span]) < 2.0 ** 62:
            key = np.zeros(n, np.int64)
            for c in range(k):     # mixed radix, first column most significant: lexicographic order
                key = key * span[c] + (cols[c].astype(np.int64) - low[c])
    if key is not None:
        # numpy's unstable sorts are SIMD and several times faster than its stable one on int64 keys;
        # the first occurrences are taken as each group's smallest index
        total = int(np.prod([float(s) for s in span]))
        order = stable_order(key, total) if float(total) * n < 2.0 ** 62 else np.argsort(key)
        sorted_key = key[order]
        new = np.concatenate([[True], sorted_key[1:] != sorted_key[:-1]])
        first = np.minimum.reduceat(order, np.flatnonzero(new))
    else:
        order = np.lexsort(a.T[::-1]) if k else np.arange(n)
        s = a[order]
        new = np.concatenate([[True], (s[1:] != s[:-1]).any(axis=1)]) if n else np.zeros(0, bool)
        first = order[new]
    out = [a[first]]
    if return_index:
        out.append(first)
    if return_inverse:
        inverse = np.empty(n, np.int64)
        inverse[order] = np.cumsum(new) - 1
        out.append(inverse)
    if return_counts:
        out.append(np.diff(np.flatnonzero(np.concatenate([new, [True]]))))
    return out[0] if len(out) == 1 else tuple(out)


def stable_order(keys: np.ndarray, span: int) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` for integer keys in [0, span) (or as far below 0): the same
    permutation, from a sort of the keys made distinct by their index (numpy's vectorised sort). The
    remesher sorts every round, the checks of a large mesh a dozen times."""
    n = len(keys)
    if n < 2 or int(span) * n >= 2 ** 62:
        return np.argsort(keys, kind="stable")
    # sorting the values is ~4x faster than arg-sorting them, and each value carries its index
    return np.sort(keys.astype(np.int64) * n + np.arange(n)) % n


def unique_values(values: np.ndarray) -> np.ndarray:
    """``np.unique(values)`` (sorted, flattened) by one sort: numpy 2's hash-based unique is 5-20x
    slower on the 100k-1M vertex and edge ids of large meshes."""
    s = np.sort(np.asarray(values).ravel())
    return s[np.concatenate([[True], s[1:] != s[:-1]])] if len(s) else s


def isin(values: np.ndarray, test: np.ndarray) -> np.ndarray:
    """``np.isin(values, test)`` for numbers, by sorting ``test`` and searching it: edge and vertex
    keys of large meshes are tested this way several times per edit, ~2.5x faster than numpy's."""
    values, test = np.asarray(values), np.sort(np.asarray(test).ravel())
    if len(test) == 0:
        return np.zeros(values.shape, bool)
    flat = values.ravel()
    return (test[np.minimum(np.searchsorted(test, flat), len(test) - 1)] == flat).reshape(values.shape)


def barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N,3) of points ``p`` (N,3) in triangles ``tri`` (N,3,3), clipped to the
    triangle; degenerate triangles give equal weights."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e0, e1, d = b - a, c - a, p - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (d * e0).sum(1), (d * e1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-30 * np.maximum(d00 * d11, 1e-300)
    safe = np.where(ok, den, 1.0)
    w1 = np.where(ok, (d11 * d20 - d01 * d21) / safe, 1 / 3)
    w2 = np.where(ok, (d00 * d21 - d01 * d20) / safe, 1 / 3)
    bary = np.clip(np.stack([1 - w1 - w2, w1, w2], axis=1), 0.0, None)
    return bary / np.maximum(bary.sum(1, keepdims=True), 1e-300)


class Closest(NamedTuple):
    """The closest surface point of each query point: :func:`closest_points`."""

    point: np.ndarray      # (N,3)
    face: np.ndarray       # (N,) int64
    bary: np.ndarray       # (N,3) in that face
    squared: np.ndarray    # (N,) squared distance

    @property
    def distance(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.squared, 0.0))


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> Closest:
    """The closest point on a triangle mesh of each of ``points`` (libigl's AABB tree, built for this
    one query; :class:`Surface` keeps its tree for many)."""
    return Surface(vertices, faces).closest_points(points)


class Surface:
    """A triangle mesh with its AABB tree (libigl), built once for many closest-point queries:
    the tree of a 100k-face mesh costs as much as 10k queries."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import igl

        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.faces = np.ascontiguousarray(faces, np.int64)
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.faces)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(squared distance (N,), face (N,), closest point (N,3)) per point."""
        p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        return self._tree.squared_distance(self.vertices, self.faces, p)

    def closest_points(self, points: np.ndarray) -> Closest:
        """:func:`closest_points` on this tree (the same bits as libigl's one-query call)."""
        sq, face, closest = self.closest(points)
        face = np.asarray(face, np.int64)
        return Closest(np.asarray(closest), face, barycentric(closest, self.vertices[self.faces[face]]), np.asarray(sq))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance from each point to the surface."""
        return np.sqrt(self.closest(points)[0])

    def along(self, points: np.ndarray, directions: np.ndarray, reach: float = 4.0) -> np.ndarray:
        """(N,3): each point moved onto the surface along its line ``directions`` (either way, the
        nearer hit), or to its closest point where the line meets the surface only farther than
        ``reach`` times the closest distance. Closest points collapse every point above a convex
        edge of a faceted surface onto that edge; along a smooth field of directions neighbours
        stay neighbours."""
        p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        d = np.ascontiguousarray(directions, np.float64).reshape(-1, 3)
        d = unit_rows(d)
        sq, _, closest = self.closest(p)
        limit = reach * np.sqrt(sq) + 1e-12
        best, out = np.full(len(p), np.inf), closest.copy()
        for sign in (1.0, -1.0):
            _, t, _ = self._tree.intersect_ray_first(self.vertices, self.faces, p, sign * d)
            t = np.where(np.isfinite(t), t, np.inf)
            take = (t < best) & (t <= limit)
            out[take] = p[take] + sign * t[take, None] * d[take]
            best = np.where(take, t, best)
        return out

    def __repr__(self) -> str:
        return f"Surface(vertices={len(self.vertices)}, faces={len(self.faces)})"


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem; negative for inward-facing winding."""
    t = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) generalised winding number of a triangle mesh at each of a few ``points``: the sum of its
    triangles' signed solid angles over 4π (Van Oosterom & Strackee), ~1 inside a closed outward
    mesh, ~0 outside.

    The exact sum, as ``igl.winding_number`` makes it, for the handful of probe points of a
    Boolean's pieces: libigl spends ~0.5 s on a 100k-face mesh whatever the number of points,
    this ~20 ms per point. For many points, use libigl's fast (hierarchical) winding number.
    """
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    out = np.zeros(len(points))
    for k, p in enumerate(np.asarray(points, np.float64).reshape(-1, 3)):
        a, b, c = tri[:, 0] - p, tri[:, 1] - p, tri[:, 2] - p
        la, lb, lc = (np.sqrt(np.einsum("ij,ij->i", x, x)) for x in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
               + np.einsum("ij,ij->i", c, a) * lb)
        out[k] = np.arctan2(det, den).sum() / (2.0 * np.pi)
    return out


def within(points: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """(N,) bool: the points closer than ``radius`` to some centre. The KD-tree search stops at
    ``radius``, so points far from every centre cost little (most of a large mesh, seen
    from a seam)."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64).reshape(-1, 3)
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    out = np.zeros(len(points), bool)
    if len(points) == 0 or len(centres) == 0:
        return out
    # only points in the centres' box grown by the radius can be that close: the rest is not queried
    lo, hi = centres.min(axis=0) - radius, centres.max(axis=0) + radius
    x, y, z = points.T
    box = np.flatnonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2]))
    out[box] = cKDTree(centres).query(points[box], distance_upper_bound=radius)[0] < radius
    return out


def corner_sums(faces: np.ndarray, values: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n_vertices, C): per vertex, the sum of ``values`` (F, C) over the faces at it. The same bits as
    ``np.add.at`` over corners 0, 1, 2 in turn (bincount adds in the same order), ~10x faster."""
    index = np.asarray(faces, np.int64).T.ravel()
    values = np.asarray(values, np.float64)
    return np.stack([np.bincount(index, np.tile(values[:, c], 3), n_vertices)
                     for c in range(values.shape[1])], axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V,3) of a triangle mesh.

    Every row is unit length (glTF requires it): where the area-weighted sum cancels (a
    vertex on a fin or spike), the sum of unit face normals is used, and where that cancels
    too, or a vertex has no face, +z.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = corner_sums(f, fn, len(v))
    length = row_norms(n)
    scale = max(float(np.abs(fn).max()) if len(fn) else 0.0, 1e-300)
    weak = length <= 1e-9 * scale
    if weak.any():
        n[weak] = corner_sums(f, unit_rows(fn), len(v))[weak]
        length = row_norms(n)
        weak = length <= 1e-9
        n[weak], length[weak] = (0.0, 0.0, 1.0), 1.0
    return n / length[:, None]


def checked_arrays(vertices, faces, name: str, error: type[Exception] = ValueError) -> tuple[np.ndarray, np.ndarray]:
    """float64 / int64 copies of a non-empty triangle mesh with finite vertices and faces in range.

    Raises ``error`` (the caller's error class) with a message naming ``name``
    and the fix; the inputs are never modified.
    """
    try:
        v = np.array(vertices, dtype=np.float64)
        f_raw = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise error(f"{name}: vertices must be a numeric (V,3) array ({exc})") from None
    if v.ndim != 2 or v.shape[1] != 3 or f_raw.ndim != 2 or f_raw.shape[1] != 3:
        raise error(f"{name}: need vertices (V,3) and faces (F,3), got {v.shape} and {f_raw.shape}")
    if len(v) == 0 or len(f_raw) == 0:
        raise error(f"{name}: the mesh is empty; pass a triangle mesh with faces")
    if not np.issubdtype(f_raw.dtype, np.integer):
        raise error(f"{name}: faces must be integer indices, got dtype {f_raw.dtype}")
    f = f_raw.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise error(f"{name}: face indices out of range [0, {len(v)})")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if not np.isfinite(v[used]).all():
        raise error(f"{name}: vertices contain NaN or inf; clean the mesh first")
    return v, f


def _canonical_rotation(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triplet rotated to its lexicographically smallest rotation, and the shift ``r`` used
    (``canonical[j] = ids[(j + r) % 3]``). Rotations keep the winding; a flipped face differs."""
    ids = np.asarray(ids, np.int64).reshape(-1, 3)
    a, b, c = ids.T
    # three distinct ids: the smallest rotation starts at the smallest id
    best = np.where((b < a) & (b < c), 1, np.where((c < a) & (c < b), 2, 0))
    tied = np.flatnonzero((a == b) | (b == c) | (c == a))
    if len(tied):
        rots = np.stack([np.roll(ids[tied], -r, axis=1) for r in range(3)], axis=1)   # (T,3 rotations,3)
        rows, tied_best = np.arange(len(tied)), np.zeros(len(tied), np.int64)
        for r in (1, 2):
            cand, cur = rots[:, r], rots[rows, tied_best]
            diff = cand != cur
            first = np.argmax(diff, axis=1)
            tied_best[diff.any(axis=1) & (cand[rows, first] < cur[rows, first])] = r
        best[tied] = tied_best
    return np.take_along_axis(ids, (np.arange(3)[None, :] + best[:, None]) % 3, axis=1), best


def position_ids(*vertex_arrays: np.ndarray) -> list[np.ndarray]:
    """One integer id per distinct position over all the arrays, from the exact float64 bits
    (``-0.0`` counts as ``0.0``): equal ids mean bit-identical coordinates."""
    stacked = np.vstack([np.asarray(v, np.float64).reshape(-1, 3) for v in vertex_arrays]) + 0.0
    _, ids = unique_rows(np.ascontiguousarray(stacked).view(np.uint64), return_inverse=True)
    ids = ids.reshape(-1)
    bounds = np.cumsum([0] + [len(np.asarray(v).reshape(-1, 3)) for v in vertex_arrays])
    return [ids[bounds[k]:bounds[k + 1]] for k in range(len(vertex_arrays))]


def verbatim_faces(vertices: np.ndarray, faces: np.ndarray, original_vertices: np.ndarray,
                   original_faces: np.ndarray, ids: list[np.ndarray] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Which faces of a mesh are exact copies of faces of an original: ``(match (F,), corner_map (F,3))``.

    A face matches when its three corner positions equal, bit for bit, the corners of an
    original face in the same cyclic order (``match`` is that face's index, -1 if none;
    the first of duplicate original faces wins). Corner k of face i is corner
    ``corner_map[i, k]`` of the original face. Positions are compared, not indices, so
    vertex splits (UV seams) and re-indexing do not matter; a flipped face or a vertex
    moved by one ulp does not match. ``ids``: ``position_ids(vertices, original_vertices)``, where
    the caller has them already.
    """
    v_t, f_t = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    v_o, f_o = np.asarray(original_vertices, np.float64), np.asarray(original_faces, np.int64)
    id_t, id_o = position_ids(v_t, v_o) if ids is None else ids
    key_t, rot_t = _canonical_rotation(id_t[f_t])
    key_o, rot_o = _canonical_rotation(id_o[f_o])
    _, key_id = unique_rows(np.vstack([key_o, key_t]), return_inverse=True)
    key_id = key_id.reshape(-1)
    first = np.full(key_id.max() + 1 if len(key_id) else 0, -1, np.int64)
    first[key_id[:len(f_o)][::-1]] = np.arange(len(f_o))[::-1]      # duplicates: the first original face wins
    match = first[key_id[len(f_o):]]
    k = np.arange(3)[None, :]
    corner_map = ((k - rot_t[:, None]) % 3 + rot_o[np.maximum(match, 0), None]) % 3
    corner_map[match < 0] = -1
    return match, corner_map


class SurfaceSamples(NamedTuple):
    """Points drawn on a triangle mesh: ``points`` (N,3), the ``faces`` (N,) they lie on and their
    ``barycentric`` (N,3) coordinates there."""
    points: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray

    def interpolate(self, faces: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Per-vertex ``values`` (V,C) of the sampled mesh (faces ``faces``) at the samples."""
        return np.einsum("nk,nkc->nc", self.barycentric, np.asarray(values)[np.asarray(faces)[self.faces]])


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int,
                   seed: int | np.random.Generator = 0) -> SurfaceSamples:
    """``count`` points uniform by area over the faces (reproducible by ``seed``, or drawn from a
    generator). The package's one surface sampler: metrics, alignment and texture all use it."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    p = v[f]
    area = row_norms(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    if len(f) == 0 or not area.sum() > 0:
        raise ValueError("cannot sample a mesh with no faces or zero area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(f), size=int(count), p=area / area.sum())
    r1, r2 = rng.random(int(count)), rng.random(int(count))
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return SurfaceSamples(np.einsum("nk,nkd->nd", bary, p[face]), face, bary)


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """``vectors`` (..., 3) scaled to unit length along the last axis; zero vectors stay zero."""
    return vectors / np.maximum(row_norms(vectors, keepdims=True), 1e-300)


def row_norms(vectors: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """``np.linalg.norm(vectors, axis=-1)``, the same bits (numpy adds two or three squares in turn,
    as here), ~4x faster: numpy reduces rows of three slowly, and meshes ask for millions of them."""
    x = np.asarray(vectors)
    if np.issubdtype(x.dtype, np.complexfloating) or not 1 <= x.shape[-1] <= 3:
        return np.linalg.norm(x, axis=-1, keepdims=keepdims)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    total = x[..., 0] * x[..., 0]
    for k in range(1, x.shape[-1]):
        total = total + x[..., k] * x[..., k]
    out = np.sqrt(total)
    return out[..., None] if keepdims else out


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals (F,3); zero-area faces get (0, 0, 0)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    return unit_rows(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))
