"""Intersection regions around the Boolean seam V_in (paper Sec. 3.2, Eqs. 1-3).

M_t^in and M_e^in are the vertices of the merged mesh M_t and of the aligned edited
reference mesh M_e closer than eps0 to a seam vertex; the optimisation region
M_t^opt is the part of M_t^in closer than eps1 < eps0. Distances are Euclidean to the
seam *vertices* (the paper's min over u in V_in), found with a k-d tree.
Pure numpy + scipy.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ..errors import BadInput

__all__ = ["EPS0_FRACTION", "EPS1_FRACTION", "RegionError", "IntersectionRegions", "Submesh",
           "distance_to_seam", "intersection_regions", "submesh"]

#: Default eps0 / eps1 as fractions of the merged mesh's bounding-box diagonal.
EPS0_FRACTION = 0.08
EPS1_FRACTION = 0.05


class RegionError(BadInput):
    """Bad region parameters: empty seam, non-positive or misordered eps, mismatched masks."""


def _points(a, name: str) -> np.ndarray:
    p = np.asarray(a, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise RegionError(f"{name} must be a non-empty (N, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise RegionError(f"{name} contains NaN/inf coordinates")
    return p


def distance_to_seam(points: np.ndarray, seam_points: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distance from each point to the nearest seam vertex."""
    p = _points(points, "points")
    seam = _points(seam_points, "seam_points")
    return cKDTree(seam).query(p, k=1)[0]


def _face_mask(vertex_mask: np.ndarray, faces: np.ndarray, rule: str) -> np.ndarray:
    inside = vertex_mask[faces]
    return inside.all(axis=1) if rule == "all" else inside.any(axis=1)


@dataclass(frozen=True, repr=False)
class IntersectionRegions:
    """Vertex and face masks of M_t^in, M_t^opt (on M_t) and M_e^in (on M_e).

    Face masks follow ``face_rule``: ``'all'`` (default) puts a face in a region when all
    three of its vertices are, so a region's faces never touch a vertex outside it;
    ``'any'`` when at least one is (the faces a moving vertex deforms).
    ``t_distance`` / ``e_distance`` are each vertex's distance to the nearest seam
    vertex, ``inf`` where it is at least eps0 (the search stops there).
    """
    t_in: np.ndarray
    t_opt: np.ndarray
    e_in: np.ndarray
    t_in_faces: np.ndarray
    t_opt_faces: np.ndarray
    e_in_faces: np.ndarray
    t_distance: np.ndarray
    e_distance: np.ndarray
    eps0: float
    eps1: float
    face_rule: str

    def __repr__(self) -> str:
        return (f"IntersectionRegions(eps0={self.eps0:.4g}, eps1={self.eps1:.4g}, "
                f"face_rule={self.face_rule!r}, t_in={int(self.t_in.sum())}/{len(self.t_in)}, "
                f"t_opt={int(self.t_opt.sum())}, e_in={int(self.e_in.sum())}/{len(self.e_in)} vertices)")


def intersection_regions(merged_vertices: np.ndarray, merged_faces: np.ndarray,
                         reference_vertices: np.ndarray, reference_faces: np.ndarray,
                         seam_points: np.ndarray, eps0: float | None = None,
                         eps1: float | None = None,
                         face_rule: Literal["all", "any"] = "all") -> IntersectionRegions:
    """The regions M_t^in, M_t^opt and M_e^in of Eqs. (1)-(3).

    ================== ===========================================================
    merged_*           M_t, the Boolean result (V,3) / (F,3)
    reference_*        M_e, the edited reference mesh, already aligned with M_t
    seam_points        (S,3) positions of V_in (``BooleanResult.seam_points``)
    eps0               extent of the intersection regions; default
                       ``EPS0_FRACTION`` (0.08) x the bounding-box diagonal of M_t
    eps1               extent of the optimisation region, ``eps1 < eps0``; default
                       ``EPS1_FRACTION`` (0.05) x the same diagonal
    face_rule          ``'all'`` or ``'any'``: see :class:`IntersectionRegions`
    ================== ===========================================================

    Distances are strict (``d < eps``), as in the paper.
    """
    vt = _points(merged_vertices, "merged_vertices")
    ve = _points(reference_vertices, "reference_vertices")
    ft = np.asarray(merged_faces, np.int64).reshape(-1, 3)
    fe = np.asarray(reference_faces, np.int64).reshape(-1, 3)
    if face_rule not in ("all", "any"):
        raise RegionError(f"face_rule must be 'all' or 'any', got {face_rule!r}")
    diag = float(np.linalg.norm(vt.max(0) - vt.min(0)))
    eps0 = EPS0_FRACTION * diag if eps0 is None else float(eps0)
    eps1 = EPS1_FRACTION * diag if eps1 is None else float(eps1)
    if not (np.isfinite(eps0) and np.isfinite(eps1) and eps0 > 0 and eps1 > 0):
        raise RegionError(f"eps0 and eps1 must be positive and finite, got eps0={eps0}, eps1={eps1}")
    if not eps1 < eps0:
        raise RegionError(f"eps1 ({eps1:.4g}) must be smaller than eps0 ({eps0:.4g}): the "
                          "optimisation region is a subset of the intersection region")

    tree = cKDTree(_points(seam_points, "seam_points"))
    # Points beyond eps0 are never needed exactly: bounding the query keeps it fast.
    d_t = tree.query(vt, k=1, distance_upper_bound=eps0)[0]
    d_e = tree.query(ve, k=1, distance_upper_bound=eps0)[0]
    t_in, t_opt, e_in = d_t < eps0, d_t < eps1, d_e < eps0
    return IntersectionRegions(
        t_in, t_opt, e_in,
        _face_mask(t_in, ft, face_rule), _face_mask(t_opt, ft, face_rule), _face_mask(e_in, fe, face_rule),
        d_t, d_e, eps0, eps1, face_rule)


class Submesh(NamedTuple):
    """A compact piece of a mesh: ``vertex_index[i]`` / ``face_index[j]`` are the parent's indices."""
    vertices: np.ndarray
    faces: np.ndarray
    vertex_index: np.ndarray
    face_index: np.ndarray

    def __repr__(self) -> str:
        return f"Submesh(vertices={len(self.vertices)}, faces={len(self.faces)})"


def submesh(vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray) -> Submesh:
    """The faces selected by ``face_mask`` (F,) bool and the vertices they use, re-indexed."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    mask = np.asarray(face_mask)
    if mask.dtype != bool or mask.shape != (len(f),):
        raise RegionError(f"face_mask must be a bool array of shape ({len(f)},), got "
                          f"{mask.dtype} {mask.shape}")
    face_index = np.flatnonzero(mask)
    vertex_index, local = np.unique(f[face_index].ravel(), return_inverse=True)
    return Submesh(v[vertex_index].copy(), local.reshape(-1, 3).astype(np.int64),
                   vertex_index, face_index)
