"""Isotropic remeshing of a band of a triangle mesh; everything outside the band stays bit-identical.

In geometry blending the band is the optimisation region around a Boolean seam. Its free vertices follow
an SDF's zero level set, and :func:`remesh_band` keeps that region's triangles near a target edge length
(Botsch & Kobbelt 2004: split, collapse, flip, tangential relaxation, projection) so the output keeps a
natural topology.

Which edits are allowed (*free* = the vertex is in ``free_vertex_mask``, *frozen* otherwise):

- **split** an edge with at least one free endpoint (its two faces both hold that free vertex); the new
  midpoint vertex is free;
- **collapse** an edge only if both endpoints are free: the survivor moves to the midpoint, so a frozen
  vertex never moves or disappears and an edge that touches a frozen vertex stays frozen for collapse;
- **flip** an edge only if at least one endpoint is free and each of the two new faces holds a free vertex;
- **relax / project** free vertices only.

No edit ever touches an edge between two frozen vertices, so the band's outer ring (its frozen vertices
and the frozen-frozen edges between them) keeps its positions and connectivity, and a face whose three
vertices are frozen is never edited. Free vertices on an open mesh boundary are treated as frozen, so
the boundary stays exact too.

Each phase runs as rounds of independent batches (splits share no face; no collapse has an endpoint in
the closed 1-ring of another's endpoints; flips share no vertex), so the checks made before a batch still
hold after it and a round is a handful of numpy operations. As in Botsch & Kobbelt, one iteration splits
each edge that was long when the iteration began at most once; edges it creates wait for the next one.
"""
from __future__ import annotations

import copy
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .checks import manifold_vertices
from .core import isin, row_norms, stable_order, unit_rows

__all__ = ["BandRemesher", "RemeshResult", "remesh_band", "project_to_sdf", "unique_edges", "edge_lengths", "valences",
           ]

# A collapse or flip may turn a face's normal by at most ~72 degrees (cos 0.3): more is a fold in making.
_MIN_NORMAL_COS = 0.3
# New faces need 2 * area > _MIN_AREA * target**2, i.e. no slivers on the way to degenerate.
_MIN_AREA = 1e-4
# Each phase repeats independent batches until nothing is left to do; this only guards against cycling.
_MAX_ROUNDS = 200
# Lengths within one bin (this fraction of the target) count as equal when ordering splits and collapses.
_LENGTH_BIN = 0.1
_NONE = np.iinfo(np.int64).max


# ---- mesh queries ------------------------------------------------------------------------------------------

def _edge_keys(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """One int64 per undirected edge (lo < hi): sorting keys groups the half-edges of an edge."""
    return (lo.astype(np.int64) << 32) | hi.astype(np.int64)


@dataclass
class _Edges:
    """Undirected edges of a face array and their half-edges (half-edge h = 3 * face + corner)."""
    lo: np.ndarray        # (E,) smaller vertex id
    hi: np.ndarray        # (E,) larger vertex id
    key: np.ndarray       # (E,) sorted edge keys
    count: np.ndarray     # (E,) half-edges per edge: 1 boundary, 2 manifold, >2 non-manifold
    he: np.ndarray        # (E, 2) the first two half-edges, -1 where missing
    he_edge: np.ndarray   # (3F,) edge of every half-edge


def _edges(faces: np.ndarray) -> _Edges:
    src = faces.ravel()
    dst = faces[:, [1, 2, 0]].ravel()
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    key = _edge_keys(lo, hi)
    n = int(hi.max()) + 1 if len(hi) else 1
    order = stable_order(lo.astype(np.int64) * n + hi, n * n)   # the order of (lo, hi), as of key
    sk = key[order]
    first = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]]) if len(sk) else np.zeros(0, np.int64)
    count = np.diff(np.r_[first, len(sk)])
    he_edge = np.empty(len(sk), np.int64)
    he_edge[order] = np.repeat(np.arange(len(first)), count)
    second = np.where(count >= 2, order[np.minimum(first + 1, max(len(sk) - 1, 0))], -1)
    ek = sk[first]
    return _Edges(ek >> 32, ek & 0xFFFFFFFF, ek, count, np.stack([order[first], second], 1), he_edge)


def _face_normals(points: np.ndarray) -> np.ndarray:
    """Cross products (k,3) of triangles given as corner positions (k,3,3); length = twice the area."""
    u, v = points[:, 1] - points[:, 0], points[:, 2] - points[:, 0]
    # Written out: np.cross costs more in argument handling than in arithmetic at these sizes.
    return np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                     u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], 1)


def _sorted_isin(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), bool)
    i = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    return sorted_keys[i] == keys


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """The undirected edges (E,2) of a triangle mesh, each once with the smaller vertex id first."""
    e = _edges(np.asarray(faces, np.int64).reshape(-1, 3))
    return np.stack([e.lo, e.hi], 1)


def interior_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edges of exactly two faces: ``(edges (I,2) as in unique_edges, first face (I,), second face (I,))``,
    each edge's faces in face order."""
    e = _edges(np.asarray(faces, np.int64).reshape(-1, 3))
    two = e.count == 2
    return np.stack([e.lo[two], e.hi[two]], 1), e.he[two, 0] // 3, e.he[two, 1] // 3


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Lengths (E,) of the edges returned by :func:`unique_edges`, in the same order."""
    v = np.asarray(vertices, np.float64)
    e = unique_edges(faces)
    return row_norms(v[e[:, 0]] - v[e[:, 1]])


def valences(faces: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """Number of distinct neighbours (V,) of every vertex."""
    e = unique_edges(faces)
    n = int(n_vertices if n_vertices is not None else (e.max() + 1 if len(e) else 0))
    return np.bincount(e.ravel(), minlength=n)


# ---- projection --------------------------------------------------------------------------------------------

def project_to_sdf(points: np.ndarray, sdf: Callable[[np.ndarray], np.ndarray],
                   grad: Callable[[np.ndarray], np.ndarray], steps: int = 3) -> np.ndarray:
    """``points`` (N,3) moved onto the zero level set of ``sdf`` by Newton steps p -= f ∇f / |∇f|².

    ``sdf(p) -> (N,)`` and ``grad(p) -> (N,3)`` take numpy arrays. Points where the gradient vanishes stay.
    Pass ``lambda p: project_to_sdf(p, sdf, grad)`` as ``project`` to :func:`remesh_band`.
    """
    p = np.array(points, np.float64).reshape(-1, 3)
    for _ in range(int(steps)):
        f = np.asarray(sdf(p), np.float64).reshape(-1)
        g = np.asarray(grad(p), np.float64).reshape(-1, 3)
        if len(f) != len(p) or len(g) != len(p):
            raise ValueError(f"project_to_sdf: sdf/grad returned {len(f)}/{len(g)} values for {len(p)} points; "
                             "they must return (N,) and (N,3)")
        g2 = np.einsum("ij,ij->i", g, g)
        step = np.where(g2 > 1e-20, f / np.maximum(g2, 1e-20), 0.0)
        p -= step[:, None] * g
    return p


# ---- remeshing ---------------------------------------------------------------------------------------------

@dataclass(repr=False)
class RemeshResult:
    """The remeshed mesh and how it relates to the input.

    ``faces[:len(kept_faces)]`` are the input faces ``kept_faces`` (untouched by the band), their vertices
    mapped through ``old_to_new``; the band's faces follow. Preserved input vertices come first, in input
    order, then the vertices created by splits.
    """
    vertices: np.ndarray      # (V', 3) same float dtype as the input
    faces: np.ndarray         # (F', 3)
    free_mask: np.ndarray     # (V',) input mask for preserved vertices, True for created ones
    old_to_new: np.ndarray    # (V,) new index of every input vertex, -1 where a collapse removed it
    kept_faces: np.ndarray    # (K,) indices of the input faces copied unchanged to faces[:K]
    n_splits: int
    n_collapses: int
    n_flips: int

    def __repr__(self) -> str:
        return (f"RemeshResult(vertices={len(self.vertices)}, faces={len(self.faces)}, "
                f"free={int(self.free_mask.sum())}, kept_faces={len(self.kept_faces)}, splits={self.n_splits}, "
                f"collapses={self.n_collapses}, flips={self.n_flips})")


class _Band:
    """Mutable band state: positions, free flags and the band's faces; vertex ids stay stable until the end."""

    def __init__(self, v: np.ndarray, band_faces: np.ndarray, free: np.ndarray, outer_faces: np.ndarray,
                 on_boundary: np.ndarray, target: float, feature_tol: float | None):
        """``outer_faces``: at least every face outside the band that shares a vertex with it."""
        self.P = v.copy()
        self.F = band_faces.copy()
        self.free = free.copy()                      # movable and editable (alive, interior, in the mask)
        self.alive = np.ones(len(v), bool)
        self.target = target
        self.rng = np.random.default_rng(0)          # tie-breaks only: results are reproducible
        self.feature_cos = None if feature_tol is None else np.cos(np.radians(feature_tol))
        # The faces outside the band never change: their share of valences, areas and edges is fixed.
        n = len(v)
        self.outer_count = np.bincount(outer_faces.ravel(), minlength=n) + on_boundary
        twice_area = row_norms(_face_normals(v[outer_faces]))
        self.outer_area = np.bincount(outer_faces.ravel(), np.repeat(twice_area / 6, 3), n)
        self.outer_keys = _edges(outer_faces).key
        self.on_boundary = on_boundary

    def copy(self) -> "_Band":
        """A band that goes on from this one's state (the fixed outer ring's arrays shared)."""
        other = copy.copy(self)
        other.P, other.F, other.free, other.alive = self.P.copy(), self.F.copy(), self.free.copy(), self.alive.copy()
        other.rng = copy.deepcopy(self.rng)
        return other

    def iteration_before_projection(self) -> tuple[int, int, int]:
        """One remeshing iteration up to its projection: (splits, collapses, flips)."""
        counts = (self.split_long(4 / 3 * self.target), self.collapse_short(4 / 5 * self.target, 4 / 3 * self.target),
                  self.flip_to_valence())
        self.relax()
        return counts

    def _grow(self, a: np.ndarray) -> np.ndarray:
        return np.r_[a, np.zeros(len(self.P) - len(a), a.dtype)]

    def valence(self) -> np.ndarray:
        """Neighbour count per vertex (faces around it, +1 on an open boundary)."""
        return np.bincount(self.F.ravel(), minlength=len(self.P)) + self._grow(self.outer_count)

    def features(self, e: _Edges) -> tuple[np.ndarray, np.ndarray]:
        """Feature edges (dihedral above ``feature_tol``) and the vertices on them (pinned)."""
        sharp = np.zeros(len(e.key), bool)
        if self.feature_cos is not None:
            inner = np.flatnonzero(e.count == 2)
            n = unit_rows(_face_normals(self.P[self.F]))
            cos = np.einsum("ij,ij->i", n[e.he[inner, 0] // 3], n[e.he[inner, 1] // 3])
            sharp[inner] = cos < self.feature_cos
        pinned = np.zeros(len(self.P), bool)
        pinned[e.lo[sharp]] = pinned[e.hi[sharp]] = True
        return sharp, pinned

    # ---- split ---------------------------------------------------------------------------------------------
    def split_long(self, max_len: float) -> int:
        n_split = 0
        todo = None
        for _ in range(_MAX_ROUNDS):
            e = _edges(self.F)
            length = row_norms(self.P[e.lo] - self.P[e.hi])
            cand = (self.free[e.lo] | self.free[e.hi]) & (e.count == 2) & (length > max_len)
            # One sweep over the edges long at the start, as in Botsch & Kobbelt: edges made by this sweep wait
            # for the next iteration, else a frozen ring edge longer than the target spawns endless slivers.
            if todo is None:
                todo = e.key[cand]
            cand &= _sorted_isin(e.key, todo)
            if not cand.any():
                break
            # Longest first; an edge goes in this batch if it is the best candidate of both its faces.
            rank = _rank(-np.floor(length / (_LENGTH_BIN * self.target)), cand, self.rng)
            face_best = rank[e.he_edge].reshape(-1, 3).min(1)
            sel = cand & (face_best[e.he[:, 0] // 3] == rank) & (face_best[e.he[:, 1] // 3] == rank)
            s = np.flatnonzero(sel)
            mid_id = np.full(len(e.key), -1)
            mid_id[s] = np.arange(len(self.P), len(self.P) + len(s))
            self.P = np.r_[self.P, 0.5 * (self.P[e.lo[s]] + self.P[e.hi[s]])]
            self.free = np.r_[self.free, np.ones(len(s), bool)]
            self.alive = np.r_[self.alive, np.ones(len(s), bool)]
            # Face (a, b, c) split on edge a-b becomes (a, m, c) and (m, b, c): same orientation.
            h = np.flatnonzero(sel[e.he_edge])
            f, k = h // 3, h % 3
            a, b, c = self.F[f, k], self.F[f, (k + 1) % 3], self.F[f, (k + 2) % 3]
            m = mid_id[e.he_edge[h]]
            self.F[f] = np.stack([a, m, c], 1)
            self.F = np.r_[self.F, np.stack([m, b, c], 1)]
            n_split += len(s)
        return n_split

    # ---- collapse ------------------------------------------------------------------------------------------
    def collapse_short(self, min_len: float, max_len: float) -> int:
        n_collapse = 0
        rejected = np.zeros(0, np.int64)
        for _ in range(_MAX_ROUNDS):
            e = _edges(self.F)
            a, b = e.lo, e.hi
            length = row_norms(self.P[a] - self.P[b])
            _, pinned = self.features(e)
            cand = np.flatnonzero(self.free[a] & self.free[b] & ~pinned[a] & ~pinned[b] & (e.count == 2)
                                  & (length < min_len) & ~isin(e.key, rejected))
            # New edges longer than max_len are the usual reason to refuse; filter them before choosing, so a
            # refused collapse does not block its neighbours' turn.
            corners = _csr(self.F.ravel(), np.arange(self.F.size), len(self.P))
            own, w = self._collapse_ring(corners, a[cand], b[cand])
            mid = 0.5 * (self.P[a[cand]] + self.P[b[cand]])
            too_long = np.zeros(len(cand), bool)
            too_long[own[row_norms(mid[own] - self.P[w]) > max_len]] = True
            cand = cand[~too_long]
            if not len(cand):
                break
            # Shortest first; a collapse goes in this batch if no better one has an endpoint in the closed
            # 1-rings of its endpoints. Then no batch-mate changes the neighbours, faces or positions its
            # checks read, except for a shared opposite vertex, which may lose one neighbour per collapse.
            is_cand = np.zeros(len(e.key), bool)
            is_cand[cand] = True
            rank = _rank(np.floor(length / (_LENGTH_BIN * self.target)), is_cand, self.rng)
            m = np.full(len(self.P), _NONE)
            np.minimum.at(m, a[cand], rank[cand])
            np.minimum.at(m, b[cand], rank[cand])
            m = _spread_min(m, a, b)
            s = cand[(m[a[cand]] == rank[cand]) & (m[b[cand]] == rank[cand])]
            ok = self._collapse_ok(e, s, corners)
            rejected = np.r_[rejected, e.key[s[~ok]]]
            s = s[ok]
            opp = _opposite(self.F, e.he[s])
            lost = np.bincount(opp.ravel(), minlength=len(self.P))
            s = s[(self.valence()[opp] - lost[opp] >= 3).all(1) | (rank[s] == rank[s].min(initial=_NONE))]
            keep, gone = a[s], b[s]
            self.P[keep] = 0.5 * (self.P[keep] + self.P[gone])
            self.alive[gone] = self.free[gone] = False
            remap = np.arange(len(self.P))
            remap[gone] = keep
            F = remap[self.F]
            self.F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
            n_collapse += len(keep)
        return n_collapse

    def _collapse_ring(self, corners: tuple[np.ndarray, np.ndarray], a: np.ndarray, b: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (i, w): w is a neighbour of a[i] or b[i], other than a[i] and b[i].

        ``corners`` groups corner ids by vertex; around an interior vertex each outgoing half-edge (one per
        corner) ends at a different neighbour.
        """
        which = np.r_[np.arange(len(a)), np.arange(len(a))]
        own, h = _gather(*corners, np.r_[a, b], which)
        w = self.F.ravel()[3 * (h // 3) + (h % 3 + 1) % 3]
        other = (w != a[own]) & (w != b[own])
        return own[other], w[other]

    def _collapse_ok(self, e: _Edges, s: np.ndarray, corners: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Which collapses of edges ``s``, each on its own, keep the link condition, valences >= 3, and the
        orientation and some area of every surviving face."""
        P, F, n, S = self.P, self.F, len(self.P), len(s)
        a, b = e.lo[s], e.hi[s]
        mid = 0.5 * (P[a] + P[b])
        own, w = self._collapse_ring(corners, a, b)
        pair, times = np.unique(own * n + w, return_counts=True)
        bad = np.bincount(pair[times == 2] // n, minlength=S) != 2
        val = self.valence()
        bad |= (val[_opposite(F, e.he[s])] < 4).any(1) | (val[a] + val[b] - 4 < 3)
        own, corner = _gather(*corners, np.r_[a, b], np.r_[np.arange(S), np.arange(S)])
        tri = F[corner // 3]
        stays = ((tri == a[own, None]) | (tri == b[own, None])).sum(1) == 1
        own, corner = own[stays], corner[stays]
        Q = P[F[corner // 3]]
        n_old = _face_normals(Q)
        Q[np.arange(len(own)), corner % 3] = mid[own]
        n_new = _face_normals(Q)
        cos = np.einsum("ij,ij->i", unit_rows(n_old), unit_rows(n_new))
        sliver = row_norms(n_new) < _MIN_AREA * self.target ** 2
        bad[own[(cos < _MIN_NORMAL_COS) | sliver]] = True
        return ~bad

    # ---- flip ----------------------------------------------------------------------------------------------
    def flip_to_valence(self) -> int:
        n_flip = 0
        for _ in range(_MAX_ROUNDS):
            e = _edges(self.F)
            sharp, _ = self.features(e)
            inner = np.flatnonzero((e.count == 2) & ~sharp)
            h0, h1 = e.he[inner, 0], e.he[inner, 1]
            src = self.F.ravel()
            a, b = src[h0], src[3 * (h0 // 3) + (h0 % 3 + 1) % 3]
            c, d = src[3 * (h0 // 3) + (h0 % 3 + 2) % 3], src[3 * (h1 // 3) + (h1 % 3 + 2) % 3]
            fa, fb, fc, fd = (self.free[x] for x in (a, b, c, d))
            ok = (fa | fb) & (fa | fc | fd) & (fb | fc | fd)
            val = self.valence()
            goal = np.where(self._grow(self.on_boundary), 4, 6)
            dev = lambda x, dv: (val[x] + dv - goal[x]) ** 2  # noqa: E731
            gain = (dev(a, 0) + dev(b, 0) + dev(c, 0) + dev(d, 0)
                    - dev(a, -1) - dev(b, -1) - dev(c, 1) - dev(d, 1))
            ok &= (gain > 0) & (val[a] > 3) & (val[b] > 3) & (c != d)
            cd = _edge_keys(np.minimum(c, d), np.maximum(c, d))
            ok &= ~_sorted_isin(cd, e.key) & ~_sorted_isin(cd, self.outer_keys)
            ok[ok] = self._flip_keeps_shape(a[ok], b[ok], c[ok], d[ok])
            if not ok.any():
                break
            # Largest gain first; a flip goes in this batch if it is the best of all four of its vertices.
            rank = _rank(-gain.astype(np.float64), ok, self.rng)
            m = np.full(len(self.P), _NONE)
            for x in (a, b, c, d):
                np.minimum.at(m, x, rank)
            sel = ok & (m[a] == rank) & (m[b] == rank) & (m[c] == rank) & (m[d] == rank)
            # Faces (a, b, c) and (b, a, d) become (a, d, c) and (c, d, b): the quad a-d-b-c keeps its winding.
            self.F[h0[sel] // 3] = np.stack([a[sel], d[sel], c[sel]], 1)
            self.F[h1[sel] // 3] = np.stack([c[sel], d[sel], b[sel]], 1)
            n_flip += int(sel.sum())
        return n_flip

    def _flip_keeps_shape(self, a, b, c, d) -> np.ndarray:
        P = self.P
        normal = lambda *corners: _face_normals(P[np.stack(corners, 1)])  # noqa: E731
        dot = lambda x, y: np.einsum("ij,ij->i", x, y)                    # noqa: E731
        ua = unit_rows(unit_rows(normal(a, b, c)) + unit_rows(normal(b, a, d)))
        n2, n3 = normal(a, d, c), normal(c, d, b)
        u2, u3 = unit_rows(n2), unit_rows(n3)
        big = _MIN_AREA * self.target ** 2
        return ((row_norms(n2) > big) & (row_norms(n3) > big)
                & (np.minimum(dot(u2, u3), np.minimum(dot(u2, ua), dot(u3, ua))) > _MIN_NORMAL_COS))

    # ---- relax & project -----------------------------------------------------------------------------------
    def relax(self) -> None:
        """Move free vertices toward their area-weighted neighbour centroid, within their tangent plane."""
        P, F, n = self.P, self.F, len(self.P)
        e = _edges(F)
        _, pinned = self.features(e)
        fn = _face_normals(P[F])
        corners = F.ravel()
        area = np.bincount(corners, np.repeat(row_norms(fn) / 6, 3), n)
        area += self._grow(self.outer_area)
        normal = unit_rows(np.stack([np.bincount(corners, np.repeat(fn[:, j], 3), n) for j in range(3)], 1))
        a, b = e.lo, e.hi
        wsum = np.bincount(a, area[b], n) + np.bincount(b, area[a], n)
        centroid = np.stack([np.bincount(a, area[b] * P[b, j], n) + np.bincount(b, area[a] * P[a, j], n)
                             for j in range(3)], 1) / np.maximum(wsum, 1e-300)[:, None]
        move = np.flatnonzero(self.free & ~pinned & (wsum > 0))
        d = centroid[move] - P[move]
        d -= np.einsum("ij,ij->i", d, normal[move])[:, None] * normal[move]
        P[move] += d

    def project(self, project: Callable[[np.ndarray], np.ndarray]) -> None:
        idx = np.flatnonzero(self.free)
        q = np.asarray(project(self.P[idx].copy()), np.float64)
        if q.shape != (len(idx), 3) or not np.isfinite(q).all():
            raise ValueError(f"remesh_band: project must map ({len(idx)}, 3) points to finite ({len(idx)}, 3) "
                             f"points; it returned shape {q.shape}")
        self.P[idx] = q


def _rank(score: np.ndarray, cand: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Distinct priorities (0 = best = lowest score) for candidates, _NONE for the others.

    Ties break at random: a smooth score ordered by edge index makes few local optima, hence tiny batches.
    """
    idx = np.flatnonzero(cand)
    rank = np.full(len(score), _NONE)
    rank[idx[np.lexsort((rng.random(len(idx)), score[idx]))]] = np.arange(len(idx))
    return rank


def _opposite(faces: np.ndarray, he: np.ndarray) -> np.ndarray:
    """The vertex opposite each half-edge in its face."""
    return faces.ravel()[3 * (he // 3) + (he % 3 + 2) % 3]


def _csr(keys: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``values`` grouped by ``keys`` in [0, n): (row pointers (n+1,), grouped values)."""
    order = stable_order(keys, n)
    return np.r_[0, np.cumsum(np.bincount(keys, minlength=n))], values[order]


def _gather(ptr: np.ndarray, data: np.ndarray, rows: np.ndarray, owner: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Entries of CSR ``rows``, each with the ``owner`` of its row: (owners, entries)."""
    deg = ptr[rows + 1] - ptr[rows]
    offset = np.arange(deg.sum()) - np.repeat(np.cumsum(deg) - deg, deg)
    return np.repeat(owner, deg), data[np.repeat(ptr[rows], deg) + offset]


def _spread_min(m: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per vertex, the minimum of ``m`` over its closed 1-ring (edges a-b)."""
    out = m.copy()
    np.minimum.at(out, a, m[b])
    np.minimum.at(out, b, m[a])
    return out


def _check_run(iterations, project) -> None:
    if not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"remesh_band: iterations must be an integer >= 0, got {iterations!r}")
    if project is not None and not callable(project):
        raise TypeError("remesh_band: project must be a callable points (N,3) -> points (N,3), or None")


def _check_inputs(vertices, faces, free_vertex_mask, target_length, feature_tol):
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.number):
        raise ValueError(f"remesh_band: vertices must be a numeric (V, 3) array, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("remesh_band: vertices contain NaN or infinite coordinates; clean them first")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"remesh_band: faces must be an integer (F, 3) array, got {f.dtype} shape {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"remesh_band: face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    mask = np.asarray(free_vertex_mask)
    if mask.shape != (len(v),):
        raise ValueError(f"remesh_band: free_vertex_mask must have one entry per vertex ({len(v)}), "
                         f"got shape {mask.shape}")
    if mask.dtype != bool:
        raise TypeError(f"remesh_band: free_vertex_mask must be a bool array, got {mask.dtype}")
    if not (np.isscalar(target_length) and np.isfinite(target_length) and target_length > 0):
        raise ValueError(f"remesh_band: target_length must be a finite number > 0, got {target_length!r}")
    if feature_tol is not None and not 0 < feature_tol < 180:
        raise ValueError(f"remesh_band: feature_tol is a dihedral angle in degrees, in (0, 180); "
                         f"got {feature_tol!r}")
    return v, f.astype(np.int64), mask


def remesh_band(vertices: np.ndarray, faces: np.ndarray, free_vertex_mask: np.ndarray, target_length: float,
                iterations: int = 3, project: Callable[[np.ndarray], np.ndarray] | None = None,
                feature_tol: float | None = None) -> RemeshResult:
    """Isotropic remeshing of the faces around ``free_vertex_mask``; the rest of the mesh stays bit-identical.

    Each iteration splits edges longer than 4/3 ``target_length``, collapses edges shorter than 4/5 of it,
    flips edges toward valence 6, relaxes free vertices tangentially and finally applies ``project``.
    See the module docstring for which edges each operation may edit.

    .. list-table::
       :widths: 25 75

       * - ``vertices``, ``faces``
         - (V,3) float and (F,3) int arrays; the mesh must be manifold and consistently oriented around free
           vertices (it may be open; free vertices on its boundary are kept fixed).
       * - ``free_vertex_mask``
         - (V,) bool; True marks the band's vertices that may move, be removed, and gain or lose edges.
       * - ``target_length``
         - desired edge length (> 0) inside the band.
       * - ``iterations``
         - remeshing passes (default 3).
       * - ``project``
         - optional ``points (N,3) -> points (N,3)`` applied to the free vertices after each relaxation,
           e.g. ``lambda p: project_to_sdf(p, sdf, grad)``.
       * - ``feature_tol``
         - optional dihedral angle in degrees: edges sharper than this are never flipped, their vertices
           never collapsed or relaxed (keeps creases when nothing projects). ``None`` (default): no features.

    Returns a :class:`RemeshResult`. Raises ValueError / TypeError on malformed input. One band
    remeshed toward several fields (``project``) is :class:`BandRemesher`'s work.
    """
    _check_run(iterations, project)
    return BandRemesher(vertices, faces, free_vertex_mask, target_length, feature_tol).remeshed(iterations, project)


class BandRemesher:
    """:func:`remesh_band` of one band, for any number of projections.

    The first iteration's split, collapse, flip and relaxation do not depend on ``project``: they
    are made once (:meth:`prepare`, which another thread may run ahead of time), and each
    :meth:`remeshed` goes on from a copy of that state, with the same tie-breaks, so its result is
    :func:`remesh_band`'s to the last bit. Binding a band of the Boolean to two fields (the
    optimised one and the warm start) then remeshes its fine region once, not twice (~1.5 s of a
    26k-vertex band at 100k faces).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, free_vertex_mask: np.ndarray,
                 target_length: float, feature_tol: float | None = None):
        v_in, f, mask = _check_inputs(vertices, faces, free_vertex_mask, target_length, feature_tol)
        n = len(v_in)
        free = mask & (np.bincount(f.ravel(), minlength=n) > 0)
        # Only the band's faces and the ring of faces around them are read, never the whole mesh: every face of a
        # band vertex (a vertex of a face with a free vertex) is in ``near``.
        band_vertex = np.zeros(n, bool)
        band_vertex[f[free[f].any(1)].ravel()] = True
        near = f[band_vertex[f].any(1)]
        e = _edges(near)
        on_boundary = np.zeros(n, bool)
        on_boundary[e.lo[e.count == 1]] = on_boundary[e.hi[e.count == 1]] = True
        on_boundary &= band_vertex
        free &= ~on_boundary
        # The band must be a manifold, consistently oriented surface around its free vertices.
        touches = free[e.lo] | free[e.hi]
        pair = e.he[touches & (e.count == 2)]
        if (touches & (e.count > 2)).any() or (near.ravel()[pair[:, 0]] == near.ravel()[pair[:, 1]]).any():
            raise ValueError("remesh_band: the mesh is non-manifold or inconsistently oriented at free vertices; "
                             "repair it (e.g. trimesh.repair.fix_normals) or freeze those vertices")
        if not manifold_vertices(near, n)[free].all():
            raise ValueError("remesh_band: some free vertices are non-manifold (several face fans); freeze them")

        in_band = free[f].any(1)
        self.target, self.feature_tol = float(target_length), feature_tol
        self._v_in, self._f, self._mask, self._free, self._in_band = v_in, f, mask, free, in_band
        self._near, self._on_boundary = near, on_boundary
        self._given = (vertices, faces)
        self._faces_dtype = np.asarray(faces).dtype
        self._first: tuple[_Band, list[int]] | None = None
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return (f"BandRemesher(vertices={len(self._v_in)}, free={int(self._free.sum())}, target={self.target:.4g}, "
                f"first pass {'made' if self._first else 'to make'})")

    def serves(self, vertices: np.ndarray, faces: np.ndarray, free_vertex_mask: np.ndarray, target_length: float
               ) -> bool:
        """Whether this is the remesher of that band: the same arrays, mask and target."""
        return (vertices is self._given[0] and faces is self._given[1] and float(target_length) == self.target
                and np.array_equal(free_vertex_mask, self._mask))

    def prepare(self) -> None:
        """Make the first iteration's field-independent part (once; later calls wait for it)."""
        with self._lock:
            if self._first is not None or not self._free.any():
                return
            f, free, near = self._f, self._free, self._near
            band = _Band(self._v_in.astype(np.float64), f[self._in_band], free, near[~free[near].any(1)],
                         self._on_boundary, self.target, self.feature_tol)
            self._first = (band, band.iteration_before_projection())

    def remeshed(self, iterations: int = 3, project: Callable[[np.ndarray], np.ndarray] | None = None
                 ) -> RemeshResult:
        """The band remeshed ``iterations`` times, ``project`` applied after each."""
        _check_run(iterations, project)
        v_in, f, mask, free = self._v_in, self._f, self._mask, self._free
        n = len(v_in)
        kept = np.flatnonzero(~self._in_band)
        counts = [0, 0, 0]
        if free.any() and iterations > 0:
            self.prepare()
            first, made = self._first
            band, counts = first.copy(), list(made)
            for k in range(int(iterations)):
                if k:
                    counts = [c + done for c, done in zip(counts, band.iteration_before_projection())]
                if project is not None:
                    band.project(project)
            P, band_faces, alive = band.P, band.F, band.alive
        else:
            P, band_faces, alive = v_in, f[self._in_band], np.ones(n, bool)

        # ---- compact -------------------------------------------------------------------------------------------
        ids = np.flatnonzero(alive)                      # input vertices first, then created ones, in order
        new_index = np.full(len(P), -1)
        new_index[ids] = np.arange(len(ids))
        dtype = v_in.dtype if np.issubdtype(v_in.dtype, np.floating) else np.float64
        out_v = P[ids].astype(dtype)
        old_to_new = new_index[:n]
        frozen = np.flatnonzero(~free)
        out_v[old_to_new[frozen]] = v_in[frozen]         # bit-identical, whatever the working precision
        out_f = new_index[np.r_[f[kept], band_faces]]
        fdtype = self._faces_dtype
        if np.iinfo(fdtype).max >= len(out_v):
            out_f = out_f.astype(fdtype)
        free_mask = np.r_[mask, np.ones(len(P) - n, bool)][ids]
        return RemeshResult(out_v, out_f, free_mask, old_to_new, kept, *counts)
