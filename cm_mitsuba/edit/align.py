"""Similarity registration of a generated mesh onto the original one.

An image-to-3D generator returns the edited reference mesh M_e in its own frame (any
scale, rotation and translation) and with its own tessellation.  :func:`align_similarity`
finds the similarity ``x -> s R x + t`` that lays M_e onto the original mesh M_o while
ignoring the edited part, which has no counterpart on the other mesh:

1. both meshes are sampled on their surfaces (area-uniform points with face normals) and
   normalised by centroid and RMS radius, so the search is scale free;
2. many starting rotations are tried: every axis permutation / sign flip of the principal
   axes (24 proper rotations), the identity and seeded random rotations;
3. each start runs a few iterations of *robust, symmetric* point-to-point ICP with scale:
   Umeyama's weighted closed form on nearest-neighbour pairs taken in both directions (so
   shrinking M_e onto a patch of M_o never pays), the worst ``1 - trim`` of each direction
   dropped and the rest weighted by a Cauchy kernel whose width anneals down;
4. starts are ranked by a truncated error over *all* pairs, which, unlike a trimmed error,
   still sees a small distinctive feature a wrong (e.g. flipped) fit leaves unmatched;
5. the leading starts are refined by robust symmetric point-to-plane ICP with scale (a
   linearised 7-parameter least-squares step), which converges to the surface-to-surface
   fit rather than to the sample lattice.

Everything is numpy/scipy; no Dr.Jit kernels run here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import BadInput
from ..mesh.core import checked_arrays, face_normals, sample_surface


class AlignmentError(BadInput):
    """Bad input to the alignment, or an alignment that leaves the meshes apart."""


# ----------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True, repr=False)
class Alignment:
    """A similarity ``x -> scale * rotation @ x + translation`` from source to target.

    ===================  ================================================================
    ``scale``            uniform scale factor s > 0.
    ``rotation``         (3,3) proper rotation R.
    ``translation``      (3,) translation t, in target units.
    ``rms``              robust (Cauchy-weighted) RMS point-to-plane distance of the kept
                         pairs, in target units.
    ``inlier_fraction``  share of all sample pairs (both directions) closer than the
                         inlier tolerance; 1 - inlier_fraction estimates the edited area.
    ===================  ================================================================
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    rms: float
    inlier_fraction: float

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix ``[s R | t; 0 0 0 1]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points) -> np.ndarray:
        """``points`` (N,3) mapped into the target frame (a new array)."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise AlignmentError(f"points must be an (N,3) array, got shape {p.shape}")
        return self.scale * p @ self.rotation.T + self.translation

    def __repr__(self) -> str:
        angle = np.degrees(Rotation.from_matrix(self.rotation).magnitude())
        return (f"Alignment(scale={self.scale:.6g}, rotation={angle:.3f}deg, "
                f"translation={np.round(self.translation, 5).tolist()}, rms={self.rms:.4g}, "
                f"inlier_fraction={self.inlier_fraction:.3f})")


# ----------------------------------------------------------------------------------------
# Input checks and surface samples
# ----------------------------------------------------------------------------------------

def _checked_mesh(vertices, faces, name: str) -> tuple[np.ndarray, np.ndarray]:
    """float64/int64 copies of a triangle mesh with a positive surface area, or AlignmentError."""
    v, f = checked_arrays(vertices, faces, name, AlignmentError)
    if _face_areas(v, f).sum() <= 0:
        raise AlignmentError(f"{name}: every face is degenerate (zero surface area)")
    return v, f


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


@dataclass(repr=False)
class _Cloud:
    """Normalised surface samples of one mesh with their normals and a k-d tree."""

    points: np.ndarray
    normals: np.ndarray
    centre: np.ndarray
    radius: float
    tree: cKDTree

    @classmethod
    def of(cls, v: np.ndarray, f: np.ndarray, count: int, rng: np.random.Generator) -> "_Cloud":
        s = sample_surface(v, f, count, rng)
        p, n = s.points, face_normals(v, f)[s.faces]
        centre = p.mean(0)
        radius = float(np.sqrt(((p - centre) ** 2).sum(1).mean()))
        if radius <= 0:
            raise AlignmentError("a mesh collapses to a point; pass a mesh with extent")
        p = (p - centre) / radius
        return cls(p, n, centre, radius, cKDTree(p))

    def subset(self, count: int) -> "_Cloud":
        """The first ``count`` samples (already random) as a cloud of their own: far-off
        queries of a badly placed start cost much less in a small tree."""
        p, n = self.points[:count], self.normals[:count]
        return _Cloud(p, n, self.centre, self.radius, cKDTree(p))

    @property
    def spacing(self) -> float:
        """Typical distance between neighbouring samples (normalised units)."""
        return float(np.median(self.tree.query(self.points[:200], k=2)[0][:, 1]))


# ----------------------------------------------------------------------------------------
# Robust symmetric ICP in normalised coordinates
# ----------------------------------------------------------------------------------------

def umeyama(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity (s, R, t) with ``s R x + t ~ y`` (Umeyama 1991)."""
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    u, sig, vt = np.linalg.svd((yc * w[:, None]).T @ xc)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rot = u @ np.diag(d) @ vt
    s = float((sig * d).sum() / max(w @ (xc ** 2).sum(1), 1e-300))
    return s, rot, my - s * rot @ mx


def _pairs(src: _Cloud, tgt: _Cloud, s: float, rot: np.ndarray, t: np.ndarray, i_src: np.ndarray,
           i_tgt: np.ndarray, trim: float, width: float):
    """Nearest-neighbour pairs both ways with robust weights.

    Each direction keeps its best ``trim`` share; kept pairs are weighted by the Cauchy
    kernel 1 / (1 + (d / width)^2), so an edited part (far off) barely pulls while a small
    feature that is matched a little wrong (d ~ width) still does, which plain trimming
    would throw away.  Returns x, y, normals n (target frame), weights w of the kept
    pairs, and the distances of all pairs.
    """
    fwd_d, j = tgt.tree.query(s * src.points[i_src] @ rot.T + t)
    bwd_d, k = src.tree.query((tgt.points[i_tgt] - t) @ rot / s)
    bwd_d = bwd_d * s
    x = np.concatenate([src.points[i_src], src.points[k]])
    y = np.concatenate([tgt.points[j], tgt.points[i_tgt]])
    n = np.concatenate([tgt.normals[j], src.normals[k] @ rot.T])
    d = np.concatenate([fwd_d, bwd_d])
    keep = np.concatenate([_best(fwd_d, trim), len(fwd_d) + _best(bwd_d, trim)])
    return x[keep], y[keep], n[keep], 1.0 / (1.0 + (d[keep] / width) ** 2), d


def _best(d: np.ndarray, trim: float) -> np.ndarray:
    """Indices of the ``trim`` share of smallest entries of ``d``."""
    k = max(3, int(round(trim * len(d))))
    return np.argpartition(d, k - 1)[:k]


def _truncated_error(d: np.ndarray, cap: float) -> float:
    """Mean of min(d, cap)^2 over *all* pairs: a fit that leaves a small distinctive feature
    unmatched (e.g. a flipped one) scores worse, where a trimmed error would not see it."""
    return float((np.minimum(d, cap) ** 2).mean())


@dataclass
class _ColourCheck:
    """Colour disagreement of a fit: breaks ties between geometrically equivalent poses."""

    src_points: np.ndarray
    src_colors: np.ndarray
    tgt: cKDTree
    tgt_colors: np.ndarray

    @classmethod
    def of(cls, sv, source_colors, tv, target_colors, src: "_Cloud", tgt: "_Cloud") -> "_ColourCheck | None":
        if source_colors is None or target_colors is None:
            return None
        sc, tc = (np.asarray(c, np.float64).reshape(-1, 3) for c in (source_colors, target_colors))
        if len(sc) != len(sv) or len(tc) != len(tv):
            raise AlignmentError("source_colors / target_colors need one RGB row per vertex")
        # colours of the normalised samples, from their nearest vertices
        s_idx = cKDTree(sv).query(src.points * src.radius + src.centre)[1]
        t_idx = cKDTree(tv).query(tgt.points * tgt.radius + tgt.centre)[1]
        return cls(src.points, sc[s_idx], tgt.tree, tc[t_idx])

    def error(self, s: float, rot: np.ndarray, t: np.ndarray) -> float:
        mapped = s * self.src_points @ rot.T + t
        return float(np.abs(self.src_colors - self.tgt_colors[self.tgt.query(mapped)[1]]).mean())

    def rank(self, candidates: list, geometric, pose, slack: float) -> list:
        """Candidates within ``slack`` x the best geometric score first, by colour error."""
        best = geometric(candidates[0])
        close = [c for c in candidates if geometric(c) <= slack * best + 1e-12]
        close.sort(key=lambda c: self.error(*pose(c)))
        return close + [c for c in candidates if not any(c is k for k in close)]


def _coarse_icp(src: _Cloud, tgt: _Cloud, rot: np.ndarray, i_src, i_tgt, trim: float, iterations: int,
                cap: float):
    """Robust symmetric point-to-point ICP with scale from rotation ``rot``; (score, s, R, t).

    The kernel width anneals from half the normalised radius down to ``cap``: wide at
    first so the start can travel, narrow at the end so edits stop pulling.
    """
    s, t = 1.0, np.zeros(3)
    for width in np.geomspace(0.5, cap, iterations):
        x, y, _, w, _ = _pairs(src, tgt, s, rot, t, i_src, i_tgt, trim, width)
        s, rot, t = umeyama(x, y, w)
    d_all = _pairs(src, tgt, s, rot, t, i_src, i_tgt, trim, cap)[4]
    return _truncated_error(d_all, cap), s, rot, t


def _plane_icp(src: _Cloud, tgt: _Cloud, s: float, rot: np.ndarray, t: np.ndarray, i_src, i_tgt,
               trim: float, width: float, iterations: int):
    """Robust symmetric point-to-plane ICP with scale; (rms, s, R, t, all distances)."""
    for _ in range(iterations):
        x, y, n, w, _ = _pairs(src, tgt, s, rot, t, i_src, i_tgt, trim, width)
        p = s * x @ rot.T + t
        r = ((p - y) * n).sum(1)
        # Linearised update p -> (1 + sigma) (p + omega x p) + tau: the residual is linear in it.
        jac = np.concatenate([(p * n).sum(1, keepdims=True), np.cross(p, n), n], 1)
        # A tiny ridge keeps the step finite where a direction is unobservable (symmetries).
        jw = jac * w[:, None]
        delta = np.linalg.solve(jw.T @ jac + 1e-9 * w.sum() * np.eye(7), -jw.T @ r)
        step_scale, step_rot = 1.0 + delta[0], Rotation.from_rotvec(delta[1:4]).as_matrix()
        s, rot, t = step_scale * s, step_rot @ rot, step_scale * step_rot @ t + delta[4:]
        if np.abs(delta).max() < 1e-7:
            break
    x, y, n, w, d_all = _pairs(src, tgt, s, rot, t, i_src, i_tgt, trim, width)
    r = ((s * x @ rot.T + t - y) * n).sum(1)
    return float(np.sqrt((w * r ** 2).sum() / w.sum())), s, rot, t, d_all


def _starting_rotations(src: _Cloud, tgt: _Cloud, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Identity, the 24 principal-axes matchings, then seeded random rotations: ``count`` in all."""
    def axes(c: _Cloud) -> np.ndarray:
        return np.linalg.eigh(c.points.T @ c.points)[1]

    es, et = axes(src), axes(tgt)
    starts = [np.eye(3)]
    for perm in ([0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]):
        for signs in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1], [-1, -1, -1], [-1, 1, 1],
                      [1, -1, 1], [1, 1, -1]):
            r = et @ (np.eye(3)[:, perm] * signs) @ es.T
            if np.linalg.det(r) > 0:
                starts.append(r)
    if count > len(starts):
        starts += list(Rotation.random(count - len(starts), random_state=rng).as_matrix())
    return starts[:count]


# ----------------------------------------------------------------------------------------
# Public entry point
# ----------------------------------------------------------------------------------------

def align_similarity(source_v, source_f, target_v, target_f, n_starts: int = 64, trim: float = 0.9,
                     seed: int = 0, samples: int = 20000, inlier_tol: float = 0.01,
                     max_rms: float = 0.015, min_inliers: float = 0.5,
                     source_colors=None, target_colors=None) -> Alignment:
    """The similarity that lays the source mesh (M_e) onto the target mesh (M_o).

    =================  ======================================================================
    ``source_v/_f``    M_e, the generated (edited) mesh in its own frame: (V,3), (F,3).
    ``target_v/_f``    M_o, the original mesh.  Neither needs to be watertight.
    ``n_starts``       starting rotations tried (identity, 24 principal-axes matchings, then
                       random ones); fewer is faster but may miss large rotations.
    ``trim``           share of nearest-neighbour pairs (per direction) the fit uses; must
                       exceed the share of surface that the edit changed on either mesh.
    ``seed``           seeds sampling and random starts (the result is deterministic).
    ``samples``        surface samples per mesh.
    ``inlier_tol``     inlier distance as a fraction of M_o's bounding-box diagonal.
    ``max_rms``        largest accepted robust RMS, as a fraction of that diagonal.
    ``min_inliers``    smallest accepted ``inlier_fraction``.
    =================  ======================================================================

    Raises :class:`AlignmentError` on empty, non-finite or degenerate meshes, bad
    parameters, and when even the best fit leaves the meshes apart (rms above ``max_rms``
    or fewer inliers than ``min_inliers``).  Measured on re-tessellated procedural edits
    the rms is 0.03-0.05% of the diagonal and the inlier share above 0.95 (a generator 1% off
    the kept surface: 0.6-0.7% and 0.64); unrelated
    shapes (capsule, torus or Spot onto a box) give 1.6-2.1% and 0.12-0.20.
    """
    sv, sf = _checked_mesh(source_v, source_f, "source mesh")
    tv, tf = _checked_mesh(target_v, target_f, "target mesh")
    if not 0.2 <= float(trim) <= 1.0:
        raise AlignmentError(f"trim must lie in [0.2, 1] (share of pairs kept), got {trim}")
    if int(n_starts) < 1 or int(samples) < 3000:
        raise AlignmentError(f"need n_starts >= 1 and samples >= 3000, got {n_starts} and {samples}")
    rng = np.random.default_rng(seed)
    src, tgt = _Cloud.of(sv, sf, int(samples), rng), _Cloud.of(tv, tf, int(samples), rng)

    diag = float(np.linalg.norm(tv.max(0) - tv.min(0)))
    tol = inlier_tol * diag / tgt.radius  # inlier tolerance in normalised units

    # ---------------------------- Coarse search over starts -----------------------------
    small_src, small_tgt = src.subset(3000), tgt.subset(3000)
    cap = max(tol, 2 * small_tgt.spacing)
    i_src, i_tgt = rng.choice(3000, 400, False), rng.choice(3000, 400, False)
    coarse = [_coarse_icp(small_src, small_tgt, r, i_src, i_tgt, trim, 15, cap)
              for r in _starting_rotations(src, tgt, int(n_starts), rng)]
    coarse.sort(key=lambda c: c[0])
    colours = _ColourCheck.of(sv, source_colors, tv, target_colors, small_src, small_tgt)
    if colours is not None:  # symmetric bodies: among geometric near-ties the colours decide
        coarse = colours.rank(coarse, lambda c: c[0], lambda c: c[1:4], 1.5)

    # ---------------------------- Point-to-plane refinement -----------------------------
    big = min(4000, int(samples))
    i_src, i_tgt = rng.choice(len(src.points), big, False), rng.choice(len(tgt.points), big, False)
    cap = max(tol, 2 * tgt.spacing)
    # A few steps pick the best of the leading starts; only the winner runs to convergence.
    tried = [_plane_icp(src, tgt, s, r, t, i_src, i_tgt, trim, cap, 6) for _, s, r, t in coarse[:6]]
    tried.sort(key=lambda c: _truncated_error(c[4], cap))
    if colours is not None:
        tried = colours.rank(tried, lambda c: _truncated_error(c[4], cap), lambda c: c[1:4], 1.3)
    _, s, rot, t, _ = tried[0]
    rms, s, rot, t, d_all = _plane_icp(src, tgt, s, rot, t, i_src, i_tgt, trim, cap, 50)

    # ---------------------------- Back to world units -----------------------------------
    scale = s * tgt.radius / src.radius
    translation = tgt.centre + tgt.radius * t - scale * rot @ src.centre
    rms_world = rms * tgt.radius
    inliers = float((d_all * tgt.radius < inlier_tol * diag).mean())
    if not np.isfinite(rms_world) or rms_world > max_rms * diag or inliers < min_inliers:
        raise AlignmentError(
            f"the generated mesh does not overlap the original after alignment: robust rms "
            f"{rms_world:.4g} is {rms_world / diag:.2%} of the diagonal (limit {max_rms:.2%}) and "
            f"{inliers:.0%} of the sample pairs are inliers (need {min_inliers:.0%}); check that the "
            "source shows the same object, or relax max_rms / min_inliers")
    return Alignment(float(scale), rot, translation, float(rms_world), inliers)


#: Share of the reference's surface that must lie near the original once aligned (an edit
#: changes a part; most of the generated mesh is the object itself).
MIN_OVERLAP = 0.25


def check_overlap(reference_v, reference_f, original_v, original_f, what: str = "the reference mesh",
                  tol: float = 0.02, samples: int = 4000) -> float:
    """The share of the reference's surface within ``tol`` (x the original's diagonal) of the
    original's; AlignmentError naming the measured overlap when it is below :data:`MIN_OVERLAP`
    (a reference in another frame, or one that alignment could not fit)."""
    import igl


    rv, rf = _checked_mesh(reference_v, reference_f, what)
    ov, of = _checked_mesh(original_v, original_f, "the original mesh")
    diag = float(np.linalg.norm(ov.max(0) - ov.min(0)))
    points = sample_surface(rv, rf, samples, seed=0).points
    d = np.sqrt(igl.point_mesh_squared_distance(points, ov, of)[0])
    share = float((d < tol * diag).mean())
    if share < MIN_OVERLAP:
        raise AlignmentError(f"{what} overlaps the original only {100 * share:.0f}% (median distance "
                             f"{np.median(d) / diag:.2f} of the original's diagonal): it is not in the original's "
                             "frame; align it first (cm-mitsuba edit does) or check that it is the right mesh")
    return share
