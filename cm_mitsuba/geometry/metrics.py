"""Seam metrics of a fused mesh: sharpness, fidelity, the step at the band edge, frozen vertices, validity.

All functions take plain numpy arrays and return numpy arrays or dicts of plain
Python numbers (JSON-ready; NaN where a quantity has no samples). Pure numpy + igl.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..mesh.checks import mesh_validity
from ..mesh.core import Surface, closest_points, corner_sums, row_norms, sample_surface, unit_rows, within
from ..mesh.remesh import interior_edges, unique_edges

__all__ = ["EdgeAngles", "dihedral_angles", "sample_surface", "chamfer_distance",
           "boundary_step", "identical_vertex_mask", "seam_metrics"]


def _arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V,3) and faces (F,3), got {v.shape} and {f.shape}")
    return v, f


def _face_normals(v: np.ndarray, f: np.ndarray, unit: bool = True) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if unit:
        n = unit_rows(n)
    return n


def _diagonal(v: np.ndarray) -> float:
    return float(np.linalg.norm(v.max(0) - v.min(0)))


# ----------------------------------------------------------------------------
#  Sharpness
# ----------------------------------------------------------------------------

class EdgeAngles(NamedTuple):
    """Interior edges (E,2) (sorted vertex pairs) and their dihedral angles (E,) in degrees."""
    edges: np.ndarray
    degrees: np.ndarray

    def __repr__(self) -> str:
        return f"EdgeAngles(edges={len(self.edges)}, max={self.degrees.max(initial=0):.3g} deg)"


def dihedral_angles(vertices: np.ndarray, faces: np.ndarray) -> EdgeAngles:
    """Angle between the normals of the two faces at each interior edge: 0 deg = flat.

    Only edges shared by exactly two faces count (boundary and non-manifold edges are
    left out). A zero-area face has no normal and reads as flat against its neighbours.
    """
    v, f = _arrays(vertices, faces)
    edges, fa, fb = interior_edges(f)
    n = _face_normals(v, f)
    cos = np.einsum("ij,ij->i", n[fa], n[fb])
    sin = row_norms(np.cross(n[fa], n[fb]))
    return EdgeAngles(edges, np.degrees(np.arctan2(sin, cos)))


# ----------------------------------------------------------------------------
#  Fidelity
# ----------------------------------------------------------------------------

def _distance_to_surface(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return closest_points(points, v, f).distance


def chamfer_distance(vertices_a, faces_a, vertices_b, faces_b, samples: int = 10_000,
                     seed: int = 0) -> tuple[float, float, float]:
    """Symmetric surface Chamfer distance: ``(mean, a_to_b, b_to_a)``.

    ``samples`` points are drawn by area on each surface; ``a_to_b`` is the mean
    (unsquared) distance from A's samples to the surface of B (point-to-triangle, not
    point-to-point, so identical surfaces give exactly 0), and ``mean`` the average of
    both directions.
    """
    va, fa = _arrays(vertices_a, faces_a)
    vb, fb = _arrays(vertices_b, faces_b)
    ab = float(_distance_to_surface(sample_surface(va, fa, samples, seed).points, vb, fb).mean())
    ba = float(_distance_to_surface(sample_surface(vb, fb, samples, seed + 1).points, va, fa).mean())
    return 0.5 * (ab + ba), ab, ba


# ----------------------------------------------------------------------------
#  The band against the reference (tessellation-independent)
# ----------------------------------------------------------------------------

#: M_e within this (x diagonal) of M_o, and its face turned by less than COINCIDENT_DEGREES from
#: M_o's there, counts as the same surface
COINCIDENT = 0.002
COINCIDENT_DEGREES = 5.0


def angles_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between rows of two arrays of vectors (not necessarily unit)."""
    a, b = unit_rows(a), unit_rows(b)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def band_faces(v: np.ndarray, f: np.ndarray, seam: np.ndarray, radius: float) -> np.ndarray:
    """(F,) bool: faces whose centroid lies within ``radius`` of a seam point."""
    return within(v[f].mean(axis=1), seam, radius)


def band_figures(v, f, band, reference, original, samples: int = 20_000, seed: int = 0,
                 trees: tuple[Surface, Surface] | None = None) -> dict:
    """The band (faces ``band``) against the reference, on area-uniform samples:

    ``normal_p95`` / ``normal_mean``: degrees between the band's face normal and the
    reference's interpolated vertex normal at the closest point; ``chamfer``: mean distance to
    the reference's surface (x the original's diagonal); ``coincident_mean``: where the
    reference coincides with the original (its closest point within ``COINCIDENT`` of the
    original, its face there turned by less than ``COINCIDENT_DEGREES`` from the original's),
    degrees between the band's normal and the normal of the original's face there: the band
    should reproduce those faces, and a verbatim copy scores 0 (against interpolated vertex
    normals it scored the original's own faceting, 1.7 deg on the built-in cube).
    ``near_original_mean``: the same where the reference only lies within ``COINCIDENT`` of the
    original, whatever its orientation: that takes in a fillet's foot, which meets M_o
    tangentially but turns away from it (on the fidelity suite M_e's own normals there are
    4-16 deg from M_o's), where the band should follow M_e. ``reference`` is
    ``(vertices, faces, vertex normals)``, ``original`` ``(vertices, faces)``; ``trees``: their
    :class:`~cm_mitsuba.mesh.core.Surface` (the same two meshes), kept by a caller that asks often.
    """
    from ..mesh.core import face_normals

    nan = float("nan")
    if not band.any():
        return {"normal_p95": nan, "normal_mean": nan, "chamfer": nan, "coincident_mean": nan,
                "near_original_mean": nan}
    ref_v, ref_f, ref_n = reference
    o_v, o_f = original
    diag = _diagonal(o_v)
    fb = f[band]
    s = sample_surface(v, fb, samples, seed)
    n = face_normals(v, fb)[s.faces]
    ref_tree, o_tree = trees or (Surface(ref_v, ref_f), Surface(o_v, o_f))
    c = ref_tree.closest_points(s.points)
    dist, face, bary, on_ref = c.distance, c.face, c.bary, c.point
    dev = angles_between(n, np.einsum("nk,nkd->nd", bary, ref_n[ref_f[face]]))
    c_o = o_tree.closest_points(on_ref)
    d_eo, face_o = c_o.distance, c_o.face
    o_n = face_normals(o_v, o_f)[face_o]
    near = d_eo < COINCIDENT * diag
    same = near & (angles_between(face_normals(ref_v, ref_f)[face], o_n) < COINCIDENT_DEGREES)
    to_original = angles_between(n, o_n)

    def mean_over(where: np.ndarray) -> float:
        return float(to_original[where].mean()) if where.sum() >= 20 else nan

    return {"normal_p95": float(np.percentile(dev, 95)), "normal_mean": float(dev.mean()),
            "chamfer": float(dist.mean() / diag), "coincident_mean": mean_over(same),
            "near_original_mean": mean_over(near)}


# ----------------------------------------------------------------------------
#  The step where the band meets the frozen surface
# ----------------------------------------------------------------------------

def boundary_step(vertices: np.ndarray, faces: np.ndarray, band_vertex_mask: np.ndarray) -> np.ndarray:
    """Normal offset across each edge that leaves the band: (E_b,) distances.

    For every edge (u, w) with u in the band and w outside it, the step is
    ``|(p_u - p_w) . n|`` with ``n`` the normalised sum of the unit normal at u over
    u's faces inside the band and the unit normal at w over w's faces outside it
    (each falls back to all of the vertex's faces when it has none of that kind).
    The two one-sided normals ignore the faces bridging a step, and their sum cancels
    the curvature term (on a sphere a chord is orthogonal to the sum of its end
    normals): a smooth continuation gives ~0, a band lifted off the frozen surface
    by d gives ~d.
    """
    v, f = _arrays(vertices, faces)
    band = np.asarray(band_vertex_mask, bool)
    if band.shape != (len(v),):
        raise ValueError(f"band_vertex_mask must have shape ({len(v)},), got {band.shape}")
    edges = unique_edges(f)
    inside = band[edges]
    cross = inside[:, 0] != inside[:, 1]
    u = np.where(inside[cross, 0], edges[cross, 0], edges[cross, 1])
    w = np.where(inside[cross, 0], edges[cross, 1], edges[cross, 0])
    area_n = _face_normals(v, f, unit=False)

    def one_sided(vertex: np.ndarray, use: np.ndarray) -> np.ndarray:
        n = corner_sums(f[use], area_n[use], len(v))[vertex]
        none = row_norms(n) == 0
        n[none] = corner_sums(f, area_n, len(v))[vertex[none]]
        return unit_rows(n)

    n = unit_rows(one_sided(u, band[f].all(axis=1)) + one_sided(w, ~band[f].any(axis=1)))
    return np.abs(np.einsum("ij,ij->i", v[u] - v[w], n))


# ----------------------------------------------------------------------------
#  Frozen vertices and validity
# ----------------------------------------------------------------------------

def identical_vertex_mask(vertices: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(V,) whether each vertex equals some row of ``candidates`` exactly (all 64 bits of x, y, z).

    -0.0 and 0.0 count as equal; nothing else is rounded.
    """
    def rows(a):
        a = np.ascontiguousarray(np.asarray(a, np.float64).reshape(-1, 3) + 0.0)  # -0.0 -> 0.0
        return a.view(np.dtype((np.void, 24))).ravel()
    return np.isin(rows(vertices), rows(candidates))


def _percentile_max(x: np.ndarray) -> tuple[float, float]:
    return (float(np.percentile(x, 95)), float(x.max())) if len(x) else (float("nan"), float("nan"))


def seam_metrics(result_vertices: np.ndarray, result_faces: np.ndarray, band_vertex_mask: np.ndarray,
                 reference_vertices: np.ndarray, reference_faces: np.ndarray,
                 boolean_vertices: np.ndarray | None = None, original_vertices: np.ndarray | None = None,
                 *, seam_points: np.ndarray | None = None, seam_radius: float | None = None,
                 samples: int = 10_000, seed: int = 0, check_self_intersections: bool = True) -> dict:
    """Every seam metric of a fused mesh, as one flat dict.

    ================== ===============================================================
    result_*           the fused mesh (V,3) / (F,3)
    band_vertex_mask   (V,) bool, the vertices that were free to move (e.g. M_t^opt)
    reference_*        the reference region mesh the band should match (e.g. the
                       submesh of M_e^in)
    boolean_vertices   vertices of the Boolean result M_t (optional)
    original_vertices  vertices of the original mesh M_o (optional)
    seam_points        the Boolean's seam vertices V_in (optional), with
    seam_radius        the distance from them that counts as "at the seam"
    ================== ===============================================================

    Keys (lengths in mesh units, ``*_rel`` divided by the result's bounding-box diagonal):

    * ``dihedral_{band,outside}_{p95,max}``: degrees; an edge is in the band when
      either end is (so the band's boundary ring counts as band).
    * ``dihedral_seam_{p95,max}`` (with ``seam_points``): edges whose midpoint lies
      within ``seam_radius`` of the seam: where the Boolean's crease was. The band
      figures dilute a crease with the band's flat edges; these do not.
    * ``chamfer``, ``chamfer_rel``, ``chamfer_band_to_reference``,
      ``chamfer_reference_to_band``: :func:`chamfer_distance` between the band's faces
      (all three vertices in the band) and the reference.
    * ``step_{max,p95,mean}`` (+ ``_rel``): :func:`boundary_step` over the band's boundary.
    * ``frozen_vertices``: vertices outside the band; ``frozen_identical_to_{boolean,
      original}`` and ``..._fraction``: how many of them equal a vertex of M_t / M_o
      bit for bit (:func:`identical_vertex_mask`; matched by value, so reindexing is fine).
    * everything :func:`mesh_validity` returns.
    """
    v, f = _arrays(result_vertices, result_faces)
    band = np.asarray(band_vertex_mask, bool)
    if band.shape != (len(v),):
        raise ValueError(f"band_vertex_mask must have shape ({len(v)},), got {band.shape}")
    if not band.any():
        raise ValueError("band_vertex_mask selects no vertex: pass the optimisation region's mask")
    diag = _diagonal(v)
    out: dict = {"diagonal": diag, "band_vertices": int(band.sum())}

    angles = dihedral_angles(v, f)
    in_band = band[angles.edges].any(axis=1)
    for name, sel in (("band", in_band), ("outside", ~in_band)):
        out[f"dihedral_{name}_p95"], out[f"dihedral_{name}_max"] = _percentile_max(angles.degrees[sel])
    if seam_points is not None:
        if seam_radius is None or not seam_radius > 0:
            raise ValueError("seam_metrics: seam_points needs a seam_radius > 0")
        mid = v[angles.edges].mean(axis=1)
        near = within(mid, seam_points, seam_radius)
        out["dihedral_seam_p95"], out["dihedral_seam_max"] = _percentile_max(angles.degrees[near])

    band_faces = band[f].all(axis=1)
    if band_faces.any():
        mean, ab, ba = chamfer_distance(v, f[band_faces], reference_vertices, reference_faces,
                                        samples, seed)
    else:
        mean = ab = ba = float("nan")
    out.update(chamfer=mean, chamfer_rel=mean / diag, chamfer_band_to_reference=ab,
               chamfer_reference_to_band=ba)

    step = boundary_step(v, f, band)
    nan = float("nan")
    out["step_max"], out["step_p95"], out["step_mean"] = (
        (float(step.max()), float(np.percentile(step, 95)), float(step.mean())) if len(step) else (nan, nan, nan))
    for key in ("step_max", "step_p95", "step_mean"):
        out[key + "_rel"] = out[key] / diag

    frozen = v[~band]
    out["frozen_vertices"] = len(frozen)
    for name, ref in (("boolean", boolean_vertices), ("original", original_vertices)):
        if ref is not None:
            same = int(identical_vertex_mask(frozen, ref).sum())
            out[f"frozen_identical_to_{name}"] = same
            out[f"frozen_identical_to_{name}_fraction"] = same / max(len(frozen), 1)

    out.update(mesh_validity(v, f, check_self_intersections))
    return out
