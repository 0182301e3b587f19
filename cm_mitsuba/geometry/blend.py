"""Poisson Geometry Blending: a seamless seam between the Boolean result and the reference.

The band ``M_t^opt`` around the Boolean seam is re-made from a local dense SDF
whose rendered normals are optimised toward Poisson-blended normal maps
``n_p = Γ(n_t, n_e, mask^opt)`` (M_t's normals outside the mask, the aligned
reference M_e's inside, seamlessly), with smoothness and Eikonal terms:

    L_geo = L_poisson + λ1 L_smooth + λ2 L_eik

The band's mesh is bound to the SDF: free vertices are projected onto its
zero level set and the band is remeshed toward a target edge length
(:func:`cm_mitsuba.mesh.remesh.remesh_band`), so the output keeps mesh topology.
Every vertex outside ``M_t^opt`` keeps its Boolean coordinates bit for bit.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import igl
import numpy as np
import drjit as dr
import mitsuba as mi
from scipy import ndimage
from scipy.spatial import cKDTree

from ..mesh.checks import MeshDefectError, self_intersecting_face_pairs, weld
from ..config import GeometryConfig
from ..spec import Operation
from .boolean import (ORIGINAL, BooleanMergeError, BooleanResult, boolean_merge, new_defects, original_self_intersections,
                      refine_mesh, validate_operand)
from ..render.cameras import View, rig
from ..errors import InvalidResult, ctrl_c_stops
from ..parallel import Beside, concurrently
from ..mesh.core import Surface, barycentric, checked_arrays, isin, position_ids, row_norms, unit_rows, vertex_normals, within
from .poisson import poisson_blend
from .region import EPS0_FRACTION, EPS1_FRACTION, IntersectionRegions, intersection_regions
from .metrics import angles_between
from ..render.passes import render_mesh_passes
from ..mesh.remesh import BandRemesher, edge_lengths, project_to_sdf, unique_edges
from ..fields.sdfgrid import MeshDistance, SDFGrid
from ..plugins.sdf_normal import integrator_dict, outputs as sdf_outputs


@dataclass
class ViewTargets:
    """Supervision of one view, computed once: (H,W,3) normal maps and (H,W) masks."""

    view: View
    n_t: np.ndarray
    n_e: np.ndarray
    n_p: np.ndarray
    mask_opt: np.ndarray
    weight: np.ndarray      # pixels that take part in L_poisson
    depth_t: np.ndarray

    def __repr__(self) -> str:
        return f"ViewTargets({self.view!r}, mask={int(self.mask_opt.sum())} px, weight={int(self.weight.sum())} px)"


@dataclass
class BlendResult:
    """The fused mesh and what it took to make it."""

    vertices: np.ndarray
    faces: np.ndarray
    band_mask: np.ndarray           # free (re-made) vertices of the output
    regions: IntersectionRegions
    grid: SDFGrid
    targets: list[ViewTargets]
    boolean_free: np.ndarray        # the Boolean result's vertices that were free (M_t^opt and new surface)
    losses: list[float] = field(default_factory=list)
    iterations_run: int = 0
    seconds: float = 0.0
    interrupted: bool = False
    timings: dict = field(default_factory=dict)
    rejected: list[str] = field(default_factory=list)   # why the blended mesh was not used (see fuse_geometry)
    refrozen: int = 0                                    # Boolean vertices frozen again by bind_valid_band
    frame: "UnitFrame | None" = None                     # grid and targets live in this frame (fuse_geometry)
    validated: bool = False                              # fuse_geometry checked the output (new_defects)
    attempts: list[dict] = field(default_factory=list)  # each try of fuse_geometry: settings changed, defects
    warm: "BlendResult | None" = None                    # the warm start bound without optimising, a candidate
    bound_to: str = "grid"                               # the field the band was bound to: "grid" or "mesh"

    def __repr__(self) -> str:
        return (f"BlendResult(vertices={len(self.vertices)}, faces={len(self.faces)}, "
                f"band={int(self.band_mask.sum())}, iterations={self.iterations_run}, {self.seconds:.1f} s"
                f"{', interrupted' if self.interrupted else ''}{', REJECTED' if self.rejected else ''})")

    def rejected_for(self, boolean: BooleanResult, reasons: list[str]) -> "BlendResult":
        """This result with the Boolean's mesh in place of the blended one, and why."""
        return replace(self, vertices=boolean.vertices, faces=boolean.faces, band_mask=self.boolean_free.copy(),
                       rejected=list(reasons))


# ----------------------------------------------------------------- rendering

def all_view_targets(merged: tuple[np.ndarray, np.ndarray], reference: tuple[np.ndarray, np.ndarray],
                     opt_faces: np.ndarray, in_faces: np.ndarray, views: list[View]) -> list[ViewTargets]:
    """:func:`view_targets` of every view (each mesh rendered from one scene)."""
    passes_t = render_mesh_passes(*merged, views, opt_faces.astype(np.float32) * 2 + in_faces)
    passes_e = render_mesh_passes(*reference, views)
    return [view_targets(t, e, view) for t, e, view in zip(passes_t, passes_e, views)]


def view_targets(t: dict[str, np.ndarray], e: dict[str, np.ndarray], view: View) -> ViewTargets:
    """n_t, n_e, mask^opt and the blended target n_p = Γ(n_t, n_e, mask^opt) for one view, from
    its mesh passes of M_t (faces tagged 2 on M_t^opt, +1 on M_t^in) and of the reference."""
    cov_t, cov_e = t["coverage"][..., 0] > 0.999, e["coverage"][..., 0] > 0.999
    tag = t["mask"][..., 0]
    # mask^opt: pixels fully on M_t^opt faces (tag 3) where the reference is seen too
    # one pixel in (4-neighbourhood; the image's border is not an edge): Γ's boundary stays on
    # pixels both meshes cover
    mask_opt = ndimage.binary_erosion(cov_t & cov_e & (tag > 2.999), ndimage.generate_binary_structure(2, 1),
                                      border_value=1)
    n_t, n_e = t["normal"], e["normal"]
    if mask_opt.any() and not mask_opt.all():
        n_p = poisson_blend(n_t, n_e, mask_opt, normalize=True)
    else:
        n_p = n_t.copy()
    weight = cov_t & (tag > 0.999)
    return ViewTargets(view, n_t, n_e, n_p.astype(np.float32), mask_opt, weight, t["depth"][..., 0])


# ------------------------------------------------------------------ the SDF

def band_box(points: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box around ``points`` grown by ``margin``."""
    return points.min(axis=0) - margin, points.max(axis=0) + margin


def numpy_field(grid: SDFGrid):
    """(sdf, grad) callables over (N,3) numpy arrays, for projecting vertices onto the level set."""

    def as_points(p):
        return mi.Point3f(np.ascontiguousarray(np.asarray(p, np.float32).T))

    def sdf(p):
        if len(p) == 0:
            return np.zeros(0)
        with dr.suspend_grad():
            return np.array(grid.eval(as_points(p)), np.float64)

    def grad(p):
        if len(p) == 0:
            return np.zeros((0, 3))
        with dr.suspend_grad():
            return np.array(grid.gradient(as_points(p)), np.float64).T

    return sdf, grad


class MeshBlendField:
    """The warm start's field without a grid: ``f = (1 - w) d_t + w d_e``, with the exact signed
    distances to the Boolean (``d_t``) and to the reference (``d_e``) and the freedom ``w`` of
    :func:`freedom` evaluated at each query point, not interpolated between nodes.

    A trilinear grid rounds off what is thinner than a few voxels (a fin, an ear, the rim of a
    thin wall); the meshes' own distances keep such parts exactly. Bound to this field, the band
    keeps sharper seams than on the grid and is not more often valid, but some bands that broke
    on the grid bind cleanly on it (finding 13 of ``docs/geometry_fidelity.md``): it is the
    second try of a warm start whose band broke (``GeometryConfig.exact_rebind``). Both
    meshes are cut down to the faces within ``box`` first, so each query's AABB tree is small;
    distances are signed by pseudonormals, which hold on a cut-down (open) mesh wherever the
    closest point is not on the cut, i.e. for points well inside ``box``. ``sdf`` and ``grad``
    take and return numpy arrays, as :func:`~cm_mitsuba.mesh.remesh.project_to_sdf` wants.
    """

    def __init__(self, boolean: tuple[np.ndarray, np.ndarray], reference: tuple[np.ndarray, np.ndarray],
                 free: np.ndarray, ramp: float, box: tuple[np.ndarray, np.ndarray]):
        lo, hi = box
        pad = 0.5 * (hi - lo)
        self._meshes = [MeshDistance(*_cropped(*mesh, lo - pad, hi + pad), sign="pseudonormal")
                        for mesh in (boolean, reference)]
        vt = boolean[0]
        inside = np.all((vt > lo - pad) & (vt < hi + pad), axis=1)
        frozen = vt[~free & inside] if (~free & inside).any() else np.full((1, 3), 1e30)
        self._trees = (cKDTree(vt[free]), cKDTree(frozen))   # (free, frozen) vertices, for freedom()
        self.ramp = float(ramp)
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __repr__(self) -> str:
        return (f"MeshBlendField(faces={len(self._meshes[0].faces)}+{len(self._meshes[1].faces)}, "
                f"ramp={self.ramp:.3g})")

    def _evaluate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # project_to_sdf asks for the value and then the gradient at the same points: one query for both
        if self._last is not None and self._last[0].shape == p.shape and np.array_equal(self._last[0], p):
            return self._last[1], self._last[2]
        (d_t, g_t), (d_e, g_e) = (_signed_distance_gradient(mesh, p) for mesh in self._meshes)
        free, frozen = self._trees
        w = freedom(free.query(p)[0], frozen.query(p)[0], self.ramp)
        value = (1.0 - w) * d_t + w * d_e
        # Not the exact gradient: the fade's own, (d_e - d_t) grad w, is left out. It is constant over
        # each free/frozen vertex pair's Voronoi cell and jumps between cells (|grad w| ~ 1 / ramp);
        # projecting along it drifted vertices sideways and tangled the band (spot-0: 972 vertices
        # given back to the Boolean with it, none without). The blend of the two unit normals still
        # leads each Newton step to the zero set, whose value above is exact.
        gradient = (1.0 - w)[:, None] * g_t + w[:, None] * g_e
        self._last = (p.copy(), value, gradient)
        return value, gradient

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return self._evaluate(np.asarray(p, np.float64).reshape(-1, 3))[0]

    def grad(self, p: np.ndarray) -> np.ndarray:
        return self._evaluate(np.asarray(p, np.float64).reshape(-1, 3))[1]


def _cropped(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray, hi: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """The faces with a corner inside the box [lo, hi] (all vertices kept: indices stay valid)."""
    inside = np.all((vertices > lo) & (vertices < hi), axis=1)
    f = np.asarray(faces, np.int64)
    return np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(f[inside[f].any(axis=1)])


def _signed_distance_gradient(distance: MeshDistance, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) signed distance to the mesh (pseudonormal sign) and its (N,3) gradient: the unit
    direction from the closest point, or the pseudonormal there for points on the surface."""
    s, c, n = distance.signed(p)
    away = p - c
    length = row_norms(away)
    on = length < 1e-12
    g = np.where(on[:, None], n, np.sign(s)[:, None] * away / np.maximum(length, 1e-300)[:, None])
    return s, unit_rows(g)


def freedom(d_free: np.ndarray, d_frozen: np.ndarray, ramp: float) -> np.ndarray:
    """Freedom in [0, 1] from the distances to the nearest free and frozen vertices: 0 nearer the
    frozen surface, rising to 1 over ``ramp`` into the band (the grid's nodes, :func:`node_weights`,
    and :class:`MeshBlendField`'s query points)."""
    return np.clip((d_frozen - d_free) / ramp, 0.0, 1.0)


@dataclass(frozen=True)
class BandNodes:
    """The grid nodes free to move (freedom > 0), where L_smooth and L_eikonal are evaluated: every
    other node's term is weighted 0, and over the whole grid the two losses took two thirds of an
    iteration on the built-in case.

    ============ =============================================================
    index        storage indices of the free nodes (L_eikonal)
    weight       their freedom
    positions    their world positions
    inner        the free nodes off the box's faces (the Laplacian's stencil fits)
    inner_weight their freedom
    total        the sum of every node's freedom (both losses' normaliser)
    ============ =============================================================
    """

    index: mi.UInt32
    weight: mi.Float
    positions: mi.Point3f
    inner: mi.UInt32
    inner_weight: mi.Float
    total: mi.Float

    @classmethod
    def of(cls, grid: SDFGrid, node_free: np.ndarray) -> "BandNodes":
        rz, ry, rx = grid.shape
        w = np.asarray(node_free, np.float64).reshape(-1)
        z, y, x = np.unravel_index(np.arange(len(w)), (rz, ry, rx))
        on_face = (x == 0) | (x == rx - 1) | (y == 0) | (y == ry - 1) | (z == 0) | (z == rz - 1)
        free, inner = np.flatnonzero(w > 0), np.flatnonzero((w > 0) & ~on_face)
        nodes = np.array(grid.node_positions().numpy(), np.float64).T[free]
        with dr.suspend_grad():
            out = cls(mi.UInt32(free.astype(np.uint32)), mi.Float(w[free].astype(np.float32)),
                      mi.Point3f(*(np.ascontiguousarray(nodes[:, k], np.float32) for k in range(3))),
                      mi.UInt32(inner.astype(np.uint32)), mi.Float(w[inner].astype(np.float32)),
                      dr.opaque(mi.Float, max(float(w.astype(np.float32).sum()), 1.0)))
            dr.eval(out.index, out.weight, out.positions, out.inner, out.inner_weight)
        return out

    def __repr__(self) -> str:
        return f"BandNodes(free={dr.width(self.index)}, inner={dr.width(self.inner)})"


def laplacian_energy(values: mi.TensorXf, shape: tuple[int, int, int], nodes: BandNodes) -> mi.Float:
    """Mean weighted squared 6-neighbour Laplacian of the grid at the free interior nodes, L_smooth.

    Besides smoothness this damps the node checkerboard, which one-voxel central
    differences (the normals) cannot see and so would let grow unchecked.
    """
    rz, ry, rx = shape
    data, idx = values.array, nodes.inner
    lap = -6.0 * dr.gather(mi.Float, data, idx)
    for off in (1, rx, rx * ry):
        lap += dr.gather(mi.Float, data, idx + off)
        lap += dr.gather(mi.Float, data, idx - off)
    return dr.sum(nodes.inner_weight * dr.square(lap)) / nodes.total


def optimisation_vertices(boolean: BooleanResult, regions: IntersectionRegions) -> np.ndarray:
    """The free vertices: M_t^opt (within eps1 of the seam) plus the new surface inside M_t^in.

    The paper's M_t^opt is a distance band around V_in. Surface that the Boolean
    took from the edited region (a deletion's cut cap, an inserted part's foot)
    has no original to preserve, so inside M_t^in it is freed too; otherwise the
    middle of a wide cut would stay flat while its rim follows M_e.
    """
    new_surface = np.zeros(len(boolean.vertices), bool)
    new_surface[boolean.faces[boolean.face_source != ORIGINAL].ravel()] = True
    new_surface &= boolean.vertex_source != ORIGINAL
    return regions.t_opt | (new_surface & regions.t_in)


#: Where M_e leaves M_o by more than this share of the local edge length, M_o's faces are re-made:
#: a frozen face beside a re-made one that follows M_e makes a step of up to that over one edge
#: (a fifth: a kink of ~11 deg; a tenth broke the bands of finer suite meshes, finding 32).
EDGE_STEP = 0.2
#: ... and M_e farther than this share of the diagonal from M_o re-makes them too. The fidelity
#: suite's "coincident" zone (0.2%, ``metrics.COINCIDENT``) takes in a smooth union's tail, M_e
#: 0.05-0.2% off M_o: frozen there, the band's freedom ramp started inside the fillet, and the
#: band went only part of the way to M_e (finding 39).
FREEZE_GAP = 0.0005
#: :func:`settle` hands a free vertex to M_o's surface where M_e is within half of this (x the
#: diagonal) of it, and fades over to the level set by twice this: at the coincident zone's 0.2%
#: it pulled the same tail back onto M_o (finding 39).
SETTLE_GAP = 0.001
#: :func:`follow` moves a bound vertex onto M_e where the level set lies within this (x the
#: diagonal) of it: the grid's rounding of M_e's fillet is ~0.1%.
FOLLOW_GAP = 0.003
#: ... up to a spread of its vertex normals over the face below (degrees): fully, then fading out
FOLLOW_SPREAD = (5.0, 15.0)
#: The band's other candidates are settled within this: M_e's tail 0.05-0.1% off M_o is followed,
#: not handed back to M_o (followed, then settled within SETTLE_GAP, bob-2-fine's band scored 8.27
#: deg p95 against 7.89).
FOLLOW_SETTLE_GAP = 0.0005


def coincident_original(boolean: BooleanResult, reference: tuple[np.ndarray, np.ndarray], among: np.ndarray,
                        near_seam: float, tolerance: float = FREEZE_GAP, rings: int = 1) -> np.ndarray:
    """Vertices of ``among`` that the band can leave as they are: M_o's own vertices (all their
    faces M_o's) farther than ``near_seam`` from V_in, on which the reference lies (within
    ``tolerance`` x the diagonal and :data:`EDGE_STEP` x the mean length of their edges), and so
    does every vertex within ``rings`` edges.

    Re-made faces never reproduce M_o exactly (another tessellation of a curved surface differs in
    normal by a share of its dihedral angles: 5-10 deg on a scan), so where M_e keeps M_o's shape
    the band keeps M_o's faces; the ``rings`` margin leaves the remesher room where M_e departs.
    The edge-relative bound matters on fine meshes: with edges of 0.3% of the diagonal, M_e
    0.2% off M_o beside a frozen face was a 30-40 deg crease (finding 32).
    """
    vt, ft = boolean.vertices, boolean.faces
    diag = float(np.linalg.norm(vt.max(0) - vt.min(0)))
    candidate = among & (boolean.vertex_source == ORIGINAL)
    candidate[ft[boolean.face_source != ORIGINAL].ravel()] = False
    candidate[candidate] = cKDTree(boolean.seam_points).query(vt[candidate])[0] > near_seam
    ok = ~among                                   # frozen anyway
    a, b = unique_edges(ft).T
    idx = np.flatnonzero(candidate)
    if len(idx):
        length = row_norms(vt[a] - vt[b])
        mean_edge = np.bincount(np.r_[a, b], np.r_[length, length], len(vt)) / np.maximum(
            np.bincount(np.r_[a, b], minlength=len(vt)), 1)
        gap = np.sqrt(igl.point_mesh_squared_distance(vt[idx], *reference)[0])
        ok[idx] = gap < np.minimum(tolerance * diag, EDGE_STEP * mean_edge[idx])
    ok[among & ~candidate] = False
    for _ in range(rings):
        bad = np.zeros(len(vt), bool)
        bad[a[~ok[b]]] = True
        bad[b[~ok[a]]] = True
        ok &= ~bad
    return ok & among


def band_edge_length(vt, ft, regions: IntersectionRegions, ve, fe) -> float:
    """Target edge of the re-made band: the reference's resolution, within [0.5, 1] x M_t^in's."""
    merged = float(np.median(edge_lengths(vt, ft[regions.t_in_faces])))
    e_in = regions.e_in_faces
    reference = float(np.median(edge_lengths(ve, fe[e_in]))) if e_in.any() else merged
    return float(np.clip(reference, 0.5 * merged, merged))


def _default_eps0(boolean: BooleanResult, cfg: GeometryConfig) -> float | None:
    """eps0 for a deletion grows to take in its whole cut surface (a cap has no original to keep)."""
    if cfg.eps0 is not None or boolean.operation is not Operation.DELETE:
        return cfg.eps0
    diag = float(np.linalg.norm(boolean.vertices.max(0) - boolean.vertices.min(0)))
    cut = np.unique(boolean.faces[boolean.face_source != ORIGINAL])
    reach = float(cKDTree(boolean.seam_points).query(boolean.vertices[cut])[0].max()) if len(cut) else 0.0
    return max(0.08 * diag, 1.1 * reach)


def node_weights(grid: SDFGrid, free_points: np.ndarray, frozen_points: np.ndarray, ramp: float) -> np.ndarray:
    """Per-node freedom in [0, 1]: 0 nearer the frozen surface, rising to 1 over ``ramp`` into the band.

    Nodes next to frozen vertices stay put, which anchors the level set where
    the band meets the frozen surface, so the bound mesh meets it without a step.
    """
    nodes = np.array(grid.node_positions().numpy(), np.float64).T
    # Only nodes near the band can move its level set; the rest stay at 0, which also keeps
    # both distance queries short. Nodes farther than the reach from every free vertex's cell
    # are not queried at all (a far node's bounded query costs more than a near one's).
    reach = ramp + 3.0 * float(grid.voxel_size.max())
    d_free = np.full(len(nodes), np.inf)
    candidate = _nodes_near(grid, free_points, reach)
    d_free[candidate] = cKDTree(free_points).query(nodes[candidate], distance_upper_bound=reach, workers=-1)[0]
    weight = np.zeros(len(nodes))
    near = np.isfinite(d_free)
    if len(frozen_points) and near.any():
        lo, hi = nodes[near].min(axis=0) - reach - ramp, nodes[near].max(axis=0) + reach + ramp
        frozen_points = frozen_points[np.all((frozen_points > lo) & (frozen_points < hi), axis=1)]
    if len(frozen_points):
        d_frozen = cKDTree(frozen_points).query(nodes[near], distance_upper_bound=reach + ramp, workers=-1)[0]
    else:
        d_frozen = np.full(int(near.sum()), np.inf)
    weight[near] = freedom(d_free[near], d_frozen, ramp)
    return weight


def _nodes_near(grid: SDFGrid, points: np.ndarray, reach: float) -> np.ndarray:
    """(nodes,) bool in storage order: a superset of the nodes within ``reach`` of some point (a node is
    within a cell's diagonal of the corner of each point's cell; points outside the box count at
    its nearest cell, which is nearer every node)."""
    res = np.asarray(grid.resolution)
    vs = np.asarray(grid.voxel_size, np.float64)
    mark = np.ones(res[::-1], bool)                      # storage order (z, y, x); False: a point's cell
    if len(points):
        cell = np.clip(np.floor((points - grid.bbox_min) / vs), 0, res - 1).astype(np.int64)
        mark[cell[:, 2], cell[:, 1], cell[:, 0]] = False
    away = ndimage.distance_transform_edt(mark, sampling=vs[::-1])
    return (away <= reach + 1.5 * float(np.linalg.norm(vs))).ravel()      # 1.5: float32 node positions


# --------------------------------------------------------------- the binding


@dataclass(frozen=True, repr=False)
class BandReference:
    """What a bound band is settled against and may follow: the Boolean's and M_e's surfaces,
    M_e's vertex normals (computed once for every binding), the seam ``(V_in, r0, r1)`` that
    :func:`settle` keeps clear of, and the freedom's ``ramp`` (None: never :func:`follow` M_e)."""

    boolean: Surface
    reference: Surface
    normals: np.ndarray
    seam: tuple[np.ndarray, float, float]
    ramp: float | None

    def __repr__(self) -> str:
        return (f"BandReference(boolean={len(self.boolean.faces)} faces, reference={len(self.reference.faces)} faces, "
                f"ramp={self.ramp})")


def bind_band(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, field: SDFGrid | MeshBlendField,
              target_edge: float, iterations: int, reference: BandReference | None = None,
              remesher: BandRemesher | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remesh the free band toward ``target_edge`` with its vertices projected onto the field's zero
    set (a grid or a :class:`MeshBlendField`); with a :class:`BandReference`, then :func:`follow`
    M_e where that brings the band closer to its normals and :func:`settle` it where the reference
    keeps the Boolean's shape. ``remesher``: this band's :class:`~cm_mitsuba.mesh.remesh.BandRemesher`,
    shared by the fields it is bound to (ignored if it is another band's)."""
    sdf, grad = numpy_field(field) if isinstance(field, SDFGrid) else (field.sdf, field.grad)
    if remesher is None or not remesher.serves(vertices, faces, free, target_edge):
        remesher = BandRemesher(vertices, faces, free, target_edge)
    result = remesher.remeshed(iterations, project=lambda p: project_to_sdf(p, sdf, grad, steps=4))
    v = result.vertices
    if reference is not None:
        boolean, surface, normals, seam = reference.boolean, reference.reference, reference.normals, reference.seam
        f, band = result.faces, result.free_mask
        settled = settle(v, f, band, boolean, surface, seam)
        if reference.ramp is None:
            v = settled
        else:
            # Following M_e, or leaving its tail 0.05-0.1% off M_o on the level set, suits a
            # reference finer than the grid and lost ~1 deg p95 on a coarse, misaligned one (finding
            # 45): of the three, the band takes the one closest to M_e's normals (p95 first) among
            # those no farther than the settled one on either figure.
            weight = np.zeros(len(v))      # read at the band's vertices only (5.6k of 78k at 100k faces)
            weight[band] = freedom(_nearest(vertices[free], v[band]), _nearest(vertices[~free], v[band]),
                                   reference.ramp)
            options = [settled] + [settle(x, f, band, boolean, surface, seam, tolerance=FOLLOW_SETTLE_GAP)
                                   for x in (v, follow(v, band, surface, normals, weight))]
            figures = [normal_deviation(x, f, band, surface, normals) for x in options]
            no_worse = [k for k in range(3) if np.all(figures[k] <= figures[0])]
            v = options[min(no_worse, key=lambda k: tuple(figures[k]))]
    v = untangle(v, result.faces, result.free_mask, sdf, grad)
    return v, result.faces, result.free_mask


def _nearest(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(N,) distance from each query to the nearest of ``points`` (inf when there are none)."""
    return cKDTree(points).query(queries)[0] if len(points) else np.full(len(queries), np.inf)


def follow(vertices: np.ndarray, free: np.ndarray, reference: Surface, normals: np.ndarray, weight: np.ndarray,
           reach: float = FOLLOW_GAP) -> np.ndarray:
    """Free vertices moved onto their closest point on the reference, by ``weight`` (their freedom).

    The grid's level set is a trilinear reading of M_e's distances: it rounds M_e's fillet and
    curved edges by up to ~0.1% of the diagonal, and a band bound to it was 0.6-0.9 deg (mean) off
    M_e's normals beyond M_e's own facets all across the band (finding 45). Where the level set
    lies within half of ``reach`` (x the diagonal) of M_e, and M_e's vertex ``normals`` turn little
    over the face there (:data:`FOLLOW_SPREAD`), the band takes M_e's surface, fading out to ``reach``;
    the freedom fades it toward the frozen surface, as the warm start's field does.
    """
    v = vertices.copy()
    idx = np.flatnonzero(free & (weight > 0))
    if len(idx) == 0:
        return v
    vr, fr = reference.vertices, reference.faces
    sq, face, on_reference = reference.closest(v[idx])
    n = normals[fr[face]]
    # where M_e's normals turn by more than its facets follow, the grid's rounding is the better surface
    spread = np.max([angles_between(n[:, k], n[:, (k + 1) % 3]) for k in range(3)], axis=0)
    lo, hi = FOLLOW_SPREAD
    diag = float(np.linalg.norm(vr.max(0) - vr.min(0)))
    w = (weight[idx] * np.clip(2.0 - 2.0 * np.sqrt(sq) / (reach * diag), 0.0, 1.0)
         * np.clip((hi - spread) / (hi - lo), 0.0, 1.0))
    v[idx] += w[:, None] * (on_reference - v[idx])
    return v


def normal_deviation(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, reference: Surface,
                     normals: np.ndarray) -> np.ndarray:
    """(p95, area-weighted mean) degrees between the normals of the faces with a free vertex and the
    reference's interpolated vertex ``normals`` at their centroids' closest points."""
    f = faces[free[faces].any(axis=1)]
    if len(f) == 0:
        return np.zeros(2)
    tri = vertices[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    _, face, point = reference.closest(tri.mean(axis=1))
    corners = reference.faces[face]
    smooth = np.einsum("nk,nkd->nd", barycentric(point, reference.vertices[corners]), normals[corners])
    angle = angles_between(n, smooth)
    return np.array([np.percentile(angle, 95), np.average(angle, weights=row_norms(n) + 1e-30)])


def settle(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, boolean: Surface, reference: Surface,
           seam: tuple[np.ndarray, float, float],
           tolerance: float = SETTLE_GAP, smoothing: int = 8) -> np.ndarray:
    """Free vertices moved onto the Boolean's surface where the reference coincides with it.

    For each free vertex, the reference's closest point is measured against the Boolean's
    surface: within half of ``tolerance`` (x the diagonal) the reference keeps that shape (a
    smooth union acts only near the seam), so the vertex takes its closest point on the
    Boolean's surface; beyond twice the tolerance it stays on the SDF's level set. Near the
    seam ``seam = (V_in points, r0, r1)`` nothing is settled (closer than r0: the Boolean's
    crease is there, and closest points on a crease jump between its sides), fully from r1
    on. In between, and over ``smoothing`` rounds of averaging along the mesh, the two
    positions are blended, so the hand-over spans several edges and leaves no crease. The
    grid's level set is only a trilinear approximation of M_o: where nothing changes the
    result then keeps M_o's surface.
    """
    v = vertices.copy()
    idx = np.flatnonzero(free)
    if len(idx) == 0:
        return v
    vb = boolean.vertices
    diag = float(np.linalg.norm(vb.max(0) - vb.min(0)))
    on_reference = reference.closest(v[idx])[2]
    gap = boolean.distance(on_reference) / (tolerance * diag)
    t = np.clip((gap - 0.5) / 1.5, 0.0, 1.0)
    w = np.zeros(len(v))                    # frozen vertices are the Boolean's own: weight 0
    w[idx] = t * t * (3.0 - 2.0 * t)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    count = np.maximum(np.bincount(edges[:, 0], minlength=len(v)), 1)
    for _ in range(smoothing):
        avg = np.bincount(edges[:, 0], weights=w[edges[:, 1]], minlength=len(v)) / count
        w[idx] = 0.5 * (w[idx] + avg[idx])
    points, r0, r1 = seam                   # after the smoothing, so it cannot leak toward the seam
    near_seam = np.clip((r1 - cKDTree(points).query(v[idx])[0]) / (r1 - r0), 0.0, 1.0)
    w[idx] = np.maximum(w[idx], near_seam * near_seam * (3.0 - 2.0 * near_seam))
    moving = idx[w[idx] < 1.0]              # weight 1 keeps the level set's position: no query needed
    on_boolean = boolean.along(v[moving], vertex_normals(v, faces)[moving])
    v[moving] = (1.0 - w[moving, None]) * on_boolean + w[moving, None] * v[moving]
    return v


def bind_valid_band(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, field: SDFGrid | MeshBlendField,
                    target_edge: float, iterations: int, rounds: int = 4,
                    reference: BandReference | None = None, remesher: BandRemesher | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """:func:`bind_band`, then where the bound band is still folded or crosses itself (a part
    thinner than the grid resolves, a crease the level set rounds off), the Boolean's vertices
    around it are frozen and the band is bound again, in a neighbourhood that grows each round.

    Returns ``(vertices, faces, free mask, vertices frozen here)``. Frozen surface is the
    Boolean's, which is valid, so the band gives up fidelity locally instead of validity.
    """
    v, f, band = bind_band(vertices, faces, free, field, target_edge, iterations, reference, remesher)
    initial, free = free, free.copy()
    radius, frozen = 3.0 * target_edge, 0
    for _ in range(rounds):
        bad = broken_faces(v, f, band)
        if not bad.any():
            break
        candidates = np.flatnonzero(free)
        centres = v[f[bad]].mean(axis=1)
        near = within(vertices[candidates], centres, radius)
        # and always the Boolean's free vertices nearest each broken face, so every round freezes some
        nearest = cKDTree(vertices[candidates]).query(centres, k=min(8, len(candidates)))[1]
        near[np.asarray(nearest).ravel()] = True
        idx = candidates[near]
        free[idx] = False
        frozen += len(idx)
        if not free.any():    # nothing could be re-made validly: the Boolean's mesh, its band as the band
            return vertices.copy(), faces.copy(), initial.copy(), frozen
        v, f, band = bind_band(vertices, faces, free, field, target_edge, iterations, reference)
        radius *= 1.5
    else:
        if broken_faces(v, f, band).any():   # still broken after the last round: the Boolean's mesh
            return vertices.copy(), faces.copy(), initial.copy(), int(initial.sum())
    return v, f, band, frozen


#: Two adjacent faces of the band bent by more than this (degrees) are a fold, not a crease.
FOLD_DEGREES = 150.0


def broken_faces(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(F,) bool: faces touching the band that cross another face, or fold back onto a neighbour
    (:data:`FOLD_DEGREES`): what would make the output invalid, judged on the mesh alone."""
    from .metrics import dihedral_angles

    in_band = free[faces].any(axis=1)
    bad = _crossing(vertices, faces, in_band)
    # every edge of a band face lies between faces that touch the band's vertices: only those are read
    touched = np.zeros(len(vertices), bool)
    touched[faces[in_band].ravel()] = True
    near = np.flatnonzero(touched[faces].any(axis=1))
    angles = dihedral_angles(vertices, faces[near])
    folded = angles.edges[angles.degrees > FOLD_DEGREES]
    if len(folded):
        hit = np.zeros(len(faces), bool)
        hit[near[isin(faces[near], folded).sum(axis=1) >= 2]] = True
        bad |= hit & in_band
    return bad


def tangled_faces(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, grad) -> np.ndarray:
    """(F,) bool: faces touching the band (``free`` vertices) that are folded against the SDF's
    gradient, or cross another face of the band or of the frozen surface around it."""
    in_band = free[faces].any(axis=1)
    f = faces[in_band]
    bad = np.zeros(len(faces), bool)
    folded = folded_faces(vertices, f, grad)
    if folded.any():
        bad[np.flatnonzero(in_band)[folded]] = True
        return bad
    return _crossing(vertices, faces, in_band)


def _crossing(vertices: np.ndarray, faces: np.ndarray, in_band: np.ndarray) -> np.ndarray:
    """(F,) bool: band faces that intersect another face (of the band or of the frozen surface)."""
    hit = self_intersecting_face_pairs(vertices, faces, among=in_band).ravel()
    bad = np.zeros(len(faces), bool)
    bad[hit[in_band[hit]]] = True
    return bad


def folded_faces(vertices: np.ndarray, faces: np.ndarray, grad, min_cos: float = 0.3) -> np.ndarray:
    """Faces whose normal turns away from the SDF gradient (folds of the bound mesh)."""
    p = vertices[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    g = grad(p.mean(axis=1))
    cos = np.einsum("ij,ij->i", n, g) / np.maximum(row_norms(n) * row_norms(g), 1e-30)
    return cos < min_cos


def untangle(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, sdf, grad, rounds: int = 20) -> np.ndarray:
    """Move free vertices of folded or self-intersecting faces until there are none.

    Tangential relaxation next to the frozen ring can push a vertex past its
    neighbours while it stays on the level set: the surface is then folded
    although every vertex lies on it (or two sheets of the band cross). First each
    such vertex goes to its 1-ring centroid, re-projected onto the level set; where
    that does not settle (a rounded sharp rim of the SDF can keep folding the mesh
    back), the faces around what is left are smoothed without re-projection, over
    a neighbourhood that grows until the surface is clean: a slightly smoothed
    patch is better than a folded one (what is still tangled after that,
    :func:`bind_valid_band` freezes).
    """
    v = vertices.copy()
    in_band = free[faces].any(axis=1)
    f = faces[in_band]
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    count = np.bincount(edges[:, 0], minlength=len(v)).astype(np.float64)

    def centroids(moving: np.ndarray) -> np.ndarray:
        total = np.zeros_like(v)
        np.add.at(total, edges[:, 0], v[edges[:, 1]])
        return total[moving] / count[moving, None]

    bad = tangled_faces(v, faces, free, grad)
    for _ in range(rounds):
        moving = np.unique(faces[bad].ravel())
        moving = moving[free[moving]]
        if len(moving) == 0:
            return v
        v[moving] = project_to_sdf(centroids(moving), sdf, grad, steps=4)
        bad = tangled_faces(v, faces, free, grad)
    for ring in range(1, 6):
        if not bad.any():
            break
        region = np.zeros(len(v), bool)
        region[faces[bad].ravel()] = True
        for _ in range(ring):
            region[f[region[f].any(axis=1)].ravel()] = True
        moving = np.flatnonzero(region & free)
        for _ in range(10):
            v[moving] = centroids(moving)
        bad = tangled_faces(v, faces, free, grad)
    return v


# ---------------------------------------------------------- the optimisation

def blend_geometry(boolean: BooleanResult, reference_vertices: np.ndarray, reference_faces: np.ndarray,
                   config: GeometryConfig | None = None, regions: IntersectionRegions | None = None) -> BlendResult:
    """Fuse the Boolean result with the aligned reference mesh M_e around the seam.

    Returns the band re-made from the optimised SDF; all vertices outside
    M_t^opt keep the Boolean's coordinates. Ctrl-C stops the optimisation and
    returns the mesh bound at the best loss seen so far.
    """
    cfg = config or GeometryConfig()
    start = time.perf_counter()
    vt, ft = boolean.vertices, boolean.faces
    ve, fe = np.asarray(reference_vertices, np.float64), np.asarray(reference_faces, np.int64)
    if regions is None:
        regions = intersection_regions(vt, ft, ve, fe, boolean.seam_points, eps0=_default_eps0(boolean, cfg),
                                       eps1=cfg.eps1)
    opt = optimisation_vertices(boolean, regions)
    free = opt & ~coincident_original(boolean, (ve, fe), opt, 0.3 * regions.eps1) if cfg.keep_coincident else opt
    if not free.any():
        raise ValueError("blend_geometry: the optimisation region M_t^opt is empty; increase eps1")
    target_edge = cfg.target_edge or band_edge_length(vt, ft, regions, ve, fe)

    # The band's first remeshing pass is the same whatever field it is bound to: made once, beside
    # the grids and the supervision renders (which leave part of the second core idle), and ended
    # before the loop, which keeps both cores busy
    remesher = BandRemesher(vt, ft, free, target_edge)
    with Beside(remesher.prepare) if cfg.remesh_iterations else Beside.done(None) as first_pass:
        grid, box, node_free, surfaces = _band_grid((vt, ft), (ve, fe), free, regions, target_edge, cfg)
        # mask^opt is M_t^opt's (the paper's), the frozen coincident faces included: Γ's boundary is then
        # M_t^opt's edge, where M_e has rejoined M_o. Cut at the frozen faces, it sat on the fillet's
        # foot, where n_e and n_t differ, and n_p bent the fillet back toward the Boolean's crease: the
        # optimisation then moved away from M_e and lost to its own warm start (finding 27).
        targets = _supervision((vt, ft), (ve, fe), opt, opt[ft].all(axis=1), regions, cfg)
    first_pass.result()
    binder = _Binder(boolean, (ve, fe), free, regions, grid, box, targets, target_edge, cfg, start, surfaces,
                     remesher)
    timings = {"setup": time.perf_counter() - start}
    loop_start = time.perf_counter()
    best_values, losses, interrupted = _optimise(grid, node_free, targets, regions, cfg)
    timings["loop"] = time.perf_counter() - loop_start

    if cfg.iterations == 0:
        return binder.warm(losses, interrupted, timings) if cfg.warm_start else binder.bound(
            best_values, losses, interrupted, timings)
    if not cfg.warm_start:
        return binder.bound(best_values, losses, interrupted, timings)
    # the warm start needs nothing from the loop: it is bound beside the optimised band
    t0 = time.perf_counter()
    result, result.warm = concurrently(lambda: binder.bound(best_values, losses, interrupted, timings),
                                       lambda: binder.warm([], False, {"setup": timings["setup"], "loop": 0.0}))
    result.timings["bind"] = time.perf_counter() - t0
    return result


def _optimise(grid: SDFGrid, node_free: mi.Float, targets: list[ViewTargets], regions: IntersectionRegions,
              cfg: GeometryConfig) -> tuple[np.ndarray, list[float], bool]:
    """Adam on the grid's values against the views' targets, one view per step: the values at the
    lowest recent loss (checked every ``bind_every`` steps; the mesh is bound to them once, at the
    end), every step's loss, and whether Ctrl-C stopped it. ``grid`` is left at the warm start."""
    voxel = float(grid.voxel_size.min())
    sensors = [t.view.sensor(1) for t in targets]
    tgt = [(mi.TensorXf(t.n_p), mi.TensorXf(t.weight.astype(np.float32)), mi.TensorXf(t.depth_t)) for t in targets]
    integrator = mi.load_dict(integrator_dict(grid, max_steps=128))
    params = mi.traverse(integrator)
    opt = dr.opt.Adam(lr=cfg.learning_rate * voxel)
    opt["grid"] = params["grid"]
    params.update(opt)
    scene = mi.load_dict({"type": "scene"})
    depth_tol = max(0.5 * regions.eps0, 4 * voxel)
    best_loss, best_values = math.inf, grid.to_numpy()
    initial = mi.TensorXf(best_values)
    nodes = BandNodes.of(grid, node_free.numpy())
    losses: list[float] = []
    bar = _progress(cfg)
    interrupted = False
    try:
        with ctrl_c_stops() as stop:
            for it in range(cfg.iterations):
                if stop:
                    interrupted = True
                    break
                k = it % len(sensors)
                image = mi.render(scene, params, sensor=sensors[k], integrator=integrator, spp=1, seed=it)
                aov = sdf_outputs(image)
                n_hat, cov, depth = aov["normal"], aov["coverage"][:, :, 0], aov["depth"][:, :, 0]
                l_poisson = poisson_normal_loss(n_hat, cov, depth, *tgt[k], depth_tol)
                grid.values = params["grid"]
                l_smooth = smoothness_loss(grid, initial, nodes)
                l_eik = eikonal_band_loss(grid, nodes)
                loss = l_poisson + cfg.smooth_weight * l_smooth + cfg.eikonal_weight * l_eik
                dr.backward(loss)
                # Adam normalises gradient magnitudes, so the fade-out must scale the *step*.
                before = mi.TensorXf(dr.detach(opt["grid"].array), grid.shape)
                opt.step()
                opt["grid"] = mi.TensorXf(before.array + node_free * (opt["grid"].array - before.array), grid.shape)
                params.update(opt)
                value = float(loss.array[0])
                losses.append(value)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{value:.4f}")
                if (it + 1) % cfg.bind_every == 0 or it + 1 == cfg.iterations:
                    recent = float(np.mean(losses[-len(sensors):]))
                    if recent <= best_loss:
                        best_loss, best_values = recent, np.array(params["grid"].array, np.float32).reshape(grid.shape)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    grid.values = initial
    return best_values, losses, interrupted


class _Binder:
    """Binds the Boolean's band to a field: the optimised grid's, or the warm start's."""

    def __init__(self, boolean: BooleanResult, reference, free, regions, grid: SDFGrid, box, targets,
                 target_edge: float, cfg: GeometryConfig, start: float, surfaces: tuple[Surface, Surface],
                 remesher: BandRemesher):
        self.boolean, self.reference, self.free, self.regions = boolean, reference, free, regions
        self.grid, self.box, self.targets, self.target_edge = grid, box, targets, target_edge
        self.cfg, self.start, self.remesher = cfg, start, remesher
        self.initial = grid.to_numpy()
        seam = (boolean.seam_points, 0.3 * regions.eps1, 0.6 * regions.eps1)
        self.surfaces = BandReference(*surfaces, vertex_normals(*reference), seam,
                                      cfg.falloff * regions.eps1 if cfg.follow else None) if cfg.settle else None

    def bound(self, values: np.ndarray, run: list[float], stopped: bool, spent: dict,
              exact: MeshBlendField | None = None, rounds: int = 4) -> BlendResult:
        vt, ft, cfg = self.boolean.vertices, self.boolean.faces, self.cfg
        field_ = SDFGrid(values, self.grid.bbox_min, self.grid.bbox_max)
        t0 = time.perf_counter()
        v_out, f_out, band, frozen = bind_valid_band(vt, ft, self.free, exact or field_, self.target_edge,
                                                     cfg.remesh_iterations, rounds, reference=self.surfaces,
                                                     remesher=self.remesher)
        result = BlendResult(v_out, f_out, band, self.regions, field_, self.targets, self.free, run, len(run),
                             time.perf_counter() - self.start, stopped, {**spent, "bind": time.perf_counter() - t0})
        result.refrozen, result.bound_to = frozen, "mesh" if exact else "grid"
        return result

    def warm(self, run: list[float], stopped: bool, spent: dict) -> BlendResult:
        """The warm start bound without optimising. Its field is known without its grid, from
        the two meshes' distances. Bound to that instead, the band keeps a sharper seam where the
        grid's band was clean, and where the grid's band broke it mostly breaks as well, but not
        always (finding 13 of docs/geometry_fidelity.md): so where the grid's band had to give
        vertices back, the exact field is tried as it is (no refreezing rounds: a band it breaks
        costs one bind) and a clean band it gives is the candidate."""
        values = np.array(self.initial, np.float32).reshape(self.grid.shape)
        on_grid = self.bound(values, run, stopped, spent)
        if not (self.cfg.exact_rebind and on_grid.refrozen):
            return on_grid
        exact = MeshBlendField((self.boolean.vertices, self.boolean.faces), self.reference, self.free,
                               self.cfg.falloff * self.regions.eps1, self.box)
        on_mesh = self.bound(values, run, stopped, spent, exact, rounds=0)
        on_mesh.timings["bind"] += on_grid.timings["bind"]
        return on_mesh if on_mesh.refrozen == 0 else replace(on_grid, timings=on_mesh.timings)


def _band_grid(boolean_mesh, reference_mesh, free: np.ndarray, regions: IntersectionRegions, target_edge: float,
               cfg: GeometryConfig) -> tuple[SDFGrid, tuple[np.ndarray, np.ndarray], mi.Float, tuple[Surface, Surface]]:
    """The local SDF grid around M_t^in, its box, each node's freedom (:func:`node_weights`) and
    the two meshes' surfaces (their trees, built once for the grid and the binding).
    With ``warm_start`` the grid starts as M_t's field outside and M_e's inside, blended along
    the same fade: the normal loss then refines a nearby surface instead of integrating the whole
    offset from normals alone."""
    (vt, ft), (ve, fe) = boolean_mesh, reference_mesh
    tin_points = vt[regions.t_in | free]
    extent = float(np.max(tin_points.max(0) - tin_points.min(0)))
    lo, hi = band_box(tin_points, 0.06 * extent + 3 * target_edge)
    surface_t = MeshDistance(vt, ft)
    grid = SDFGrid.from_mesh(vt, ft, cfg.grid_resolution, bbox=(lo, hi), distance=surface_t)
    weight = node_weights(grid, vt[free], vt[~free], cfg.falloff * regions.eps1)
    if cfg.warm_start:
        surface_e = MeshDistance(ve, fe)
        reference_grid = SDFGrid.from_mesh(ve, fe, cfg.grid_resolution, bbox=(lo, hi), distance=surface_e)
        w = weight.reshape(grid.shape)  # node_positions() is in storage order
        grid.values = mi.TensorXf(((1 - w) * grid.to_numpy() + w * reference_grid.to_numpy()).astype(np.float32))
    else:
        surface_e = Surface(ve, fe)
    return grid, (lo, hi), mi.Float(weight.astype(np.float32)), (surface_t, surface_e)


def _supervision(boolean_mesh, reference_mesh, free: np.ndarray, free_faces: np.ndarray,
                 regions: IntersectionRegions, cfg: GeometryConfig) -> list[ViewTargets]:
    """The views round the band and their targets; a view that sees none of the band supervises
    nothing, and its iterations go to the others."""
    vt, ft = boolean_mesh
    axis = _mean_normal(vt, ft, free_faces)
    views = rig(vt[free], n_views=cfg.views, elevations=cfg.elevations, axis=tuple(axis),
                resolution=cfg.image_size, fill=0.8)
    targets = all_view_targets(boolean_mesh, reference_mesh, free_faces, regions.t_in_faces, views)
    return [t for t in targets if t.weight.any()] or targets


# ------------------------------------------------------------------ the losses

def poisson_normal_loss(n_hat: mi.TensorXf, coverage: mi.TensorXf, depth: mi.TensorXf, n_p: mi.TensorXf,
                        weight: mi.TensorXf, depth_t: mi.TensorXf, depth_tol: float) -> mi.Float:
    """L_poisson: the rendered normals ``n_hat`` against the Poisson-blended ``n_p``, over the
    target's pixels that the SDF covers at about M_t's depth (a pixel whose ray hits another part
    of the surface compares two different points)."""
    w = weight * coverage * dr.select(dr.abs(dr.detach(depth) - depth_t) < depth_tol, 1.0, 0.0)
    diff = n_hat - n_p
    return dr.sum(w * dr.sum(dr.square(diff), axis=-1)) / dr.maximum(dr.sum(w.array), 1.0)


def smoothness_loss(grid: SDFGrid, initial: mi.TensorXf, nodes: BandNodes) -> mi.Float:
    """L_smooth: the Laplacian energy of the change from the warm start, in voxel units. On the
    change, not on the field: the field's own Laplacian is large at the seam's fillet and along
    medial ridges, and smoothing it flattened the fillet and pulled the band off M_e (the loss
    started 40x above L_poisson); on the change it still damps noise and the node checkerboard."""
    return laplacian_energy(grid.values - initial, grid.shape, nodes) / float(grid.voxel_size.min()) ** 2


def eikonal_band_loss(grid: SDFGrid, nodes: BandNodes) -> mi.Float:
    """L_eikonal: (|∇f| − 1)² averaged over the band's nodes, weighted by their freedom."""
    g = dr.norm(grid.gradient(nodes.positions))
    return dr.sum(nodes.weight * dr.square(g - 1.0)) / nodes.total


def _mean_normal(vertices: np.ndarray, faces: np.ndarray, face_mask: np.ndarray) -> np.ndarray:
    """Unit vector area of the faces ``face_mask``: it depends only on the patch's boundary loop,
    not on how densely its parts are meshed. (A per-vertex mean is dominated by the refined
    faces at the seam, which face *down* under a protruding part: it put the cameras inside.)"""
    tri = vertices[faces[face_mask]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    norm = np.linalg.norm(n)
    return n / norm if norm > 1e-12 else np.array([0.0, 1.0, 0.0])


def _progress(cfg: GeometryConfig):
    """A progress bar on a terminal; in a log (no TTY), one line saying what runs."""
    import sys

    if not cfg.progress or cfg.iterations == 0:
        return None
    if not sys.stderr.isatty():
        print(f"geometry blend: {cfg.iterations} iterations (Ctrl-C stops and keeps the best so far)",
              file=sys.stderr, flush=True)
        return None
    from tqdm.auto import tqdm
    return tqdm(total=cfg.iterations, desc="geometry blend", unit="it")


#: M_r is refined to M_o's edge length within this many eps0 of M_o
REFINE_MARGIN = 3.0


def fuse_geometry(original: tuple[np.ndarray, np.ndarray], region, reference: tuple[np.ndarray, np.ndarray],
                  operation: Operation | str = Operation.INSERT, config: GeometryConfig | None = None,
                  check_region: bool = True) -> tuple[BooleanResult, BlendResult]:
    """Boolean merge (region refined to M_o's resolution first), then Poisson geometry blending.

    ``region`` is M_r, or ``(cut, new)`` for a replace or a drag (:class:`~cm_mitsuba.spec.Operation`); ``check_region=False``
    skips its self-intersection check (see :func:`~cm_mitsuba.geometry.boolean.boolean_merge`).

    Fails closed: a blended mesh with new defects (:func:`~cm_mitsuba.geometry.boolean.new_defects`),
    or whose seam is worse than the plain Boolean's (:func:`seam_figures`, :func:`worse_than`),
    is made again with safer settings (:func:`retry_settings`). Each setting's warm start bound
    without optimising is a candidate too (``BlendResult.warm``), and of the valid tries the one
    with the best seam (:func:`seam_score`) is kept: the optimisation never ships a band worse
    than its own starting point. If every try fails, the Boolean's mesh takes its place and
    ``BlendResult.rejected`` says why (callers write the outputs and then report the failure);
    ``BlendResult.attempts`` lists the tries (``kept`` marks the one used). If the Boolean
    itself is invalid, raises :class:`~cm_mitsuba.errors.InvalidResult`.
    """
    start = time.perf_counter()
    operation = Operation.of(operation, error=BooleanMergeError)
    # before measuring it: empty or NaN meshes get a clear error (defects are judged by the Boolean)
    v_o, f_o = checked_arrays(*original, "original", MeshDefectError)
    # M_o's tree serves the region's refinement and the guard; what the guard measures candidates
    # against needs nothing from the Boolean: made beside it
    surface_o = Surface(v_o, f_o)
    with Beside(lambda: _Guard.references(reference, surface_o)) as references:
        boolean = _checked_boolean(surface_o, region, operation, config, check_region)
    boolean_seconds = time.perf_counter() - start
    # The blend runs in a unit frame (centred, unit diagonal), so nothing in it depends on the
    # mesh's scale or position; results come back with the Boolean's exact coordinates.
    frame = UnitFrame.of(boolean.vertices)
    unit_boolean = replace(boolean, vertices=frame.to_unit(boolean.vertices))
    unit_reference = (frame.to_unit(np.asarray(reference[0], np.float64)), reference[1])
    base = frame.config_to_unit(config or GeometryConfig())
    guard = _Guard(boolean, references, (v_o, f_o))
    attempts = []
    valid = []                  # (score, order, blend) of the attempts that passed
    interrupted = False
    spent: dict = {}            # time of all the attempts, not only the kept one's
    losses: list[float] = []    # the last optimisation's, shown even when its warm start is kept
    for changes in retry_settings(base, 1.0):
        # The exact field is the same for the finer grid of the second setting, and with the third's
        # narrower band its bands broke as often as the grid's (finding 13): it is tried once.
        first = not attempts
        optimised = blend_geometry(unit_boolean, *unit_reference,
                                   replace(base, **changes, exact_rebind=base.exact_rebind and first))
        # Of all valid candidates the best seam is kept, so the optimisation never ships a band
        # worse than the one it started from. A setting whose valid candidates all had to give
        # parts of the band back to the Boolean (refrozen) keeps the Boolean's crease there:
        # then the safer settings are tried too.
        clean = False
        candidates = [(frame.from_unit(replace(blend, warm=None), boolean), settings) for blend, settings in
                      ((optimised.warm, {**changes, "iterations": 0}), (optimised, changes)) if blend is not None]
        verdicts = guard.judge([blend for blend, _ in candidates])
        for (blend, settings), (defects, score, figures) in zip(candidates, verdicts):
            attempts.append({"settings": frame.settings_from_unit(settings), "defects": defects,
                             "refrozen": int(blend.refrozen), "iterations": blend.iterations_run,
                             "field": blend.bound_to, "kept": False, "figures": figures})
            if not defects:
                valid.append((score, len(attempts) - 1, blend))
                attempts[-1]["score"] = score
                clean |= blend.refrozen == 0
        interrupted |= blend.interrupted
        losses = blend.losses or losses
        # the optimised band's binding time is the wall-clock of both candidates' (bound side by side)
        spent = {k: spent.get(k, 0.0) + blend.timings.get(k, 0.0) for k in ("setup", "loop", "bind")}
        if clean or interrupted:
            break
    if valid:
        _, kept, blend = min(valid, key=lambda item: item[:2])
        attempts[kept]["kept"], defects = True, []
        blend = replace(blend, losses=blend.losses or losses)
    blend.interrupted = interrupted
    blend.attempts = attempts
    blend.timings = {**blend.timings, **spent, "boolean": boolean_seconds, "checks": guard.seconds}
    blend = blend.rejected_for(boolean, defects) if defects else blend
    blend.validated = True
    return boolean, blend


def _checked_boolean(surface_o: Surface, region, operation: Operation,
                     config: GeometryConfig | None, check_region: bool) -> BooleanResult:
    """The Boolean of M_o (``surface_o``: its arrays and tree) and the region refined to M_o's
    resolution near M_o, or :class:`~cm_mitsuba.errors.InvalidResult` when it is not a valid solid."""
    v_o, f_o = surface_o.vertices, surface_o.faces
    # M_o's own self-intersections (1 s at 100k faces) are looked for beside all that follows
    with original_self_intersections(*weld(v_o, f_o)[:2]) as original_pairs:
        edge = float(np.median(edge_lengths(v_o, f_o)))
        parts = region if operation.two_parts else (region,)
        if check_region:
            # Midpoint splits cannot make a surface cross itself: the unrefined parts are tested for
            # self-intersections, not their refined copies (seconds on a 100k-face original).
            for name, part in zip(("cut", "new") if operation.two_parts else ("region",), parts):
                validate_operand(part, name)
        # M_o's resolution is needed where the band will be and a margin around it (coarse faces
        # right next to the band leave the remesher slivers that cross), not on the whole part
        diag = float(np.linalg.norm(v_o.max(0) - v_o.min(0)))
        reach = REFINE_MARGIN * ((config or GeometryConfig()).eps0 or EPS0_FRACTION * diag)
        near = lambda p: surface_o.distance(p) < reach  # noqa: E731
        refined = tuple(refine_mesh(*part, max_edge=edge, where=near) for part in parts)
        boolean = boolean_merge((v_o, f_o), refined if operation.two_parts else refined[0], operation,
                                check_region_self_intersections=False, original_pairs=original_pairs)
    # With the region checked for self-intersections, the Boolean of two clean solids has none
    # (manifold3d guarantees it); the other checks are cheap.
    boolean_defects = new_defects(boolean.vertices, boolean.faces, v_o, f_o,
                                  check_self_intersections=not check_region)
    if boolean_defects:
        raise InvalidResult("the Boolean of the original and the edited region is not a valid solid ("
                            + "; ".join(boolean_defects) + "); check the edited region (regions.ply) for "
                            "self-intersections or thin slivers")
    return boolean


class _Guard:
    """What :func:`fuse_geometry` asks of each candidate: no new defects, and a seam no worse than
    the plain Boolean's (whose figures are measured once per band radius)."""

    def __init__(self, boolean: BooleanResult, references: Beside[tuple], original):
        self.boolean, self.references, self.original = boolean, references, original
        self.plain: dict[float, dict] = {}
        self.seconds = 0.0

    @staticmethod
    def references(reference, surface_o: Surface) -> tuple:
        """The reference with its vertex normals, and the reference's and M_o's trees: made once for
        every candidate's :func:`seam_figures` (asked for at the first judgement, so a bad reference
        fails where it failed before)."""
        ref = (np.asarray(reference[0], np.float64), np.asarray(reference[1], np.int64))
        return (*ref, vertex_normals(*ref)), (Surface(*ref), surface_o)

    def judge(self, blends: list[BlendResult]) -> list[tuple[list[str], float | None, dict]]:
        """Per candidate (of one setting: one band radius), side by side: why it is refused, its
        :func:`seam_score` when it is not, and its :func:`seam_figures`."""
        t0 = time.perf_counter()
        b, eps1 = self.boolean, blends[0].regions.eps1

        references = self.references.result()

        def figures_of(v, f) -> dict:
            return seam_figures(v, f, b, eps1, *references, self.original)

        def checked(blend: BlendResult) -> tuple[list[str], dict]:
            defects = new_defects(blend.vertices, blend.faces, *self.original, embedded=(b.vertices, b.faces))
            return defects, {} if defects else figures_of(blend.vertices, blend.faces)

        plain = [] if eps1 in self.plain else [lambda: figures_of(b.vertices, b.faces)]
        done = concurrently(*plain, *(lambda blend=blend: checked(blend) for blend in blends))
        if plain:
            self.plain[eps1] = done.pop(0)
        verdicts = []
        for defects, figures in done:
            defects = defects or worse_than(figures, self.plain[eps1])
            verdicts.append((defects, None if defects else seam_score(figures, self.plain[eps1]), figures))
        self.seconds += time.perf_counter() - t0
        return verdicts


def seam_figures(vertices, faces, boolean: BooleanResult, eps1: float, reference, trees, original) -> dict:
    """The seam figures the guard compares: the largest dihedral angle within 2% of V_in, and the
    band's (within eps1 of V_in) deviation from the reference (:func:`~cm_mitsuba.geometry.metrics.band_figures`:
    ``reference`` with its vertex normals, ``trees`` the reference's and the original's)."""
    from .metrics import band_faces, band_figures, dihedral_angles

    diag = float(np.linalg.norm(boolean.vertices.max(0) - boolean.vertices.min(0)))
    # An edge whose midpoint is within the radius has both its faces' centroids within the radius
    # plus the longest edge: the angles are taken on those faces only (the same angles, a fraction
    # of the work on a large mesh).
    tri = vertices[faces]
    longest = float(row_norms(tri - np.roll(tri, 1, axis=1)).max()) if len(faces) else 0.0
    around = faces[within(tri.mean(axis=1), boolean.seam_points, 0.02 * diag + longest)]
    angles = dihedral_angles(vertices, around)
    near = within(vertices[angles.edges].mean(axis=1), boolean.seam_points, 0.02 * diag)
    figures = band_figures(vertices, faces, band_faces(vertices, faces, boolean.seam_points, eps1),
                           reference, original, samples=6000, trees=trees)
    return {"dihedral_seam_max": float(angles.degrees[near].max()) if near.any() else 0.0,
            "band_normal_p95": figures["normal_p95"], "band_normal_mean": figures["normal_mean"],
            "band_chamfer": figures["chamfer"]}


def seam_score(fused: dict, plain: dict) -> float:
    """One number to rank valid attempts by: the mean of the seam figures as shares of the Boolean's."""
    shares = [fused[k] / plain[k] for k in fused if np.isfinite(fused[k]) and np.isfinite(plain[k]) and plain[k] > 0]
    return float(np.mean(shares)) if shares else 0.0


def worse_than(fused: dict, plain: dict, slack: float = 1.02) -> list[str]:
    """Why the blended seam is worse than the plain Boolean's (a figure larger by more than 2%)."""
    return [f"worse than the plain Boolean on {k} ({fused[k]:.3g} against {plain[k]:.3g})"
            for k in fused if np.isfinite(fused[k]) and np.isfinite(plain[k]) and fused[k] > slack * plain[k] + 1e-12]


@dataclass(frozen=True)
class UnitFrame:
    """A similarity to a frame where a mesh's bounding box is centred with a unit diagonal."""

    centre: np.ndarray
    scale: float

    @classmethod
    def of(cls, vertices: np.ndarray) -> "UnitFrame":
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        return cls(0.5 * (lo + hi), float(np.linalg.norm(hi - lo)) or 1.0)

    def to_unit(self, v: np.ndarray) -> np.ndarray:
        return (np.asarray(v, np.float64) - self.centre) / self.scale

    _LENGTHS = ("eps0", "eps1", "target_edge")

    def config_to_unit(self, config: GeometryConfig) -> GeometryConfig:
        return replace(config, **{k: getattr(config, k) / self.scale for k in self._LENGTHS
                                  if getattr(config, k) is not None})

    def settings_from_unit(self, changes: dict) -> dict:
        return {k: (v * self.scale if k in self._LENGTHS else v) for k, v in changes.items()}

    def from_unit(self, blend: BlendResult, boolean: BooleanResult) -> BlendResult:
        """The blend in the Boolean's frame: vertices it kept are the Boolean's, bit for bit."""
        ids_out, ids_in = position_ids(blend.vertices, self.to_unit(boolean.vertices))
        first = np.full(max(ids_out.max(initial=-1), ids_in.max(initial=-1)) + 1, -1, np.int64)
        first[ids_in[::-1]] = np.arange(len(ids_in) - 1, -1, -1)      # the first of equal positions
        source = first[ids_out]
        v = blend.vertices * self.scale + self.centre
        kept = source >= 0
        v[kept] = boolean.vertices[source[kept]]
        r = blend.regions
        regions = replace(r, t_distance=r.t_distance * self.scale, e_distance=r.e_distance * self.scale,
                          eps0=r.eps0 * self.scale, eps1=r.eps1 * self.scale)
        return replace(blend, vertices=v, regions=regions, frame=self)


def retry_settings(config: GeometryConfig, diagonal: float) -> list[dict]:
    """The settings :func:`fuse_geometry` optimises with in turn: as given, then safer ones (a finer
    grid and smaller steps; then a narrower band, smaller steps and more remeshing)."""
    eps1 = config.eps1 if config.eps1 is not None else EPS1_FRACTION * diagonal
    return [{},
            {"grid_resolution": min(128, int(round(1.5 * config.grid_resolution))),
             "learning_rate": 0.5 * config.learning_rate},
            {"eps1": 0.6 * eps1, "learning_rate": 0.5 * config.learning_rate,
             "remesh_iterations": config.remesh_iterations + 2}]
