"""The edited-region mesh M_r: the part of the generated mesh that the edit changed.

Given the generated reference mesh M_e, already aligned to the original M_o
(:func:`cm_mitsuba.edit.align.align_similarity`), :func:`extract_region` cuts out a closed,
outward-oriented solid M_r that a Boolean with M_o turns into the edit:

* ``'insert'`` (M_o ∪ M_r): M_r is what M_e adds.  The part of M_e lying more than ``tau``
  outside M_o, plus a *plug* under it: M_e restricted to a slab from ``sink`` below M_o's
  surface to 2 ``tau`` above it, over the edit's footprint, where M_e stands at least
  1.75 ``tau`` above M_o.  The plug overlaps M_o, so the union has a proper intersection curve
  where the plug's walls cross M_o's surface; ending the footprint there keeps M_e's own copy
  of the body surface (which nearly coincides with M_o's) out of M_r.  What the part has
  beyond the footprint (the thin outer edge of a fillet, between ``tau`` and 1.75 ``tau`` above
  M_o) is cut off: it would hover over M_o as a flap with a slot under it.
* ``'delete'`` (M_o − M_r): M_r is what M_e removes.  The same construction with the roles
  swapped, applied to M_o inflated by ``sink`` along its normals, over the footprint grown
  by ``tau / 2`` (and by the connected fillet where M_o still stands ``tau / 2`` above M_e)
  and reaching ``sink`` below M_e's filled surface: slightly larger than the removed volume
  on every side, so the difference leaves no skin of the old surface.

"More than ``tau`` outside" is a Boolean with the ``tau``-offset surface of the other mesh
(marching cubes of its distance field); pieces smaller than ``min_volume`` are noise and
dropped.  The footprint test lifts each slab point to its closest surface point plus
1.5 ``tau`` (insert, inside M_e by a quarter ``tau``) or 2 ``tau`` (delete, inside the piece
or within ``tau / 2`` of it) along the normal.  Distances come
from dense surface samples (k-d tree) with libigl's fast winding number for the sign.
Solids are manifold3d Booleans in float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import manifold3d
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from ..errors import BadInput
from ..mesh.checks import clean_mesh, mesh_defects
from ..mesh.core import signed_volume, vertex_normals
from ..spec import Operation



class ExtractionError(BadInput):
    """Bad input to the extraction, or nothing to extract."""


@dataclass(repr=False)
class Extraction:
    """The edited-region mesh M_r and where the edit sits on the reference mesh.

    ==================  ===============================================================
    ``vertices``        (V,3) float64 vertices of M_r (closed, outward-oriented solid).
    ``faces``           (F,3) int64 faces of M_r.
    ``changed_mask``    (N,) bool per vertex of the reference mesh M_e: farther than
                        ``tau`` from M_o and next to M_r (the generated edit).
    ``operation``       ``'insert'`` (union with M_o) or ``'delete'`` (subtract from M_o).
    ``tau``             change threshold used, in M_o units.
    ``sink``            overlap depth used (see :func:`extract_region`).
    ``pieces``          number of connected changed pieces kept.
    ``extra_genus``     how many more handles M_o ∪ M_r (M_o − M_r for a delete) has than
                        M_e: a handle of M_o that the generated mesh lacks, or a tunnel M_r
                        leaves over a thin part of M_o; the geometry blend cannot lay such a
                        band onto M_e (0 when the topology agrees).
    ==================  ===============================================================
    """

    vertices: np.ndarray
    faces: np.ndarray
    changed_mask: np.ndarray
    operation: Operation
    tau: float
    sink: float
    pieces: int
    extra_genus: int = 0

    @property
    def volume(self) -> float:
        return signed_volume(self.vertices, self.faces)

    def __repr__(self) -> str:
        return (f"Extraction({self.operation}, vertices={len(self.vertices)}, faces={len(self.faces)}, "
                f"volume={self.volume:.4g}, pieces={self.pieces}, changed={int(self.changed_mask.sum())}/"
                f"{len(self.changed_mask)}, tau={self.tau:.4g}, sink={self.sink:.4g}"
                + (f", extra_genus={self.extra_genus}" if self.extra_genus else "") + ")")


# ----------------------------------------------------------------------------------------
# Inputs and conversions
# ----------------------------------------------------------------------------------------

def _closed_mesh(vertices, faces, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A welded, outward-oriented copy of a closed manifold mesh, or ExtractionError."""
    try:
        v, f = clean_mesh(vertices, faces)
    except (TypeError, ValueError) as exc:
        raise ExtractionError(f"{name}: {exc}") from None
    if len(f) and not np.isfinite(v).all():
        raise ExtractionError(f"{name}: vertices contain NaN or inf; clean the mesh first")
    if len(f) and signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    defects = mesh_defects(v, f, check_self_intersections=False)
    if defects:
        raise ExtractionError(f"{name} must be a closed (watertight) solid: " + "; ".join(defects))
    return v, f


def _solid(v: np.ndarray, f: np.ndarray, what: str) -> manifold3d.Manifold:
    m = manifold3d.Manifold(manifold3d.Mesh64(np.ascontiguousarray(v, np.float64),
                                              np.ascontiguousarray(f, np.uint64)))
    if m.status() != manifold3d.Error.NoError:
        raise ExtractionError(f"{what} is not a manifold solid ({m.status().name}); repair it first")
    return m


def _arrays(m: manifold3d.Manifold) -> tuple[np.ndarray, np.ndarray]:
    mesh = m.to_mesh64()
    return np.asarray(mesh.vert_properties, np.float64)[:, :3].copy(), np.asarray(mesh.tri_verts, np.int64)


def _surface_area(v: np.ndarray, f: np.ndarray) -> float:
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


# ----------------------------------------------------------------------------------------
# Distances from dense surface samples
# ----------------------------------------------------------------------------------------

class _Distance:
    """Signed distance to a closed mesh, approximated from dense surface samples.

    The unsigned part is the distance to the nearest sample (``spacing`` apart, so it
    overestimates by at most about spacing^2 / (8 d) away from the surface); the sign is
    libigl's fast winding number, which is robust for closed meshes.
    """

    def __init__(self, v: np.ndarray, f: np.ndarray, spacing: float, seed: int = 0):
        self.v, self.f = v, f
        n = int(np.clip(_surface_area(v, f) / spacing ** 2, 2000, 400_000))
        rng = np.random.default_rng(seed)
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        area = np.linalg.norm(fn, axis=1)
        face = rng.choice(len(f), n, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
        self.points = np.einsum("nk,nkd->nd", w, v[f[face]])
        self.normals = fn[face] / np.maximum(area[face], 1e-300)[:, None]
        self.tree = cKDTree(self.points)

    def inside(self, points: np.ndarray) -> np.ndarray:
        return _inside(self.v, self.f, points)

    def unsigned(self, points: np.ndarray, band: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Distances (inf beyond ``band``) and nearest-sample indices of ``points``."""
        d, i = self.tree.query(points, distance_upper_bound=band)
        return d, np.minimum(i, len(self.points) - 1)

    def signed(self, points: np.ndarray) -> np.ndarray:
        return np.where(self.inside(points), -1.0, 1.0) * self.unsigned(points)[0]

    def grid(self, origin: np.ndarray, h: float, shape: tuple, band: float):
        """Signed distance clamped to ±band on a grid (indexed [x, y, z]) and per node the
        index of the nearest sample (-1 beyond the band).

        Only nodes within ``band`` get a winding-number query; the far nodes take the sign
        of their connected far region, one query per region.
        """
        axes = [origin[a] + h * np.arange(shape[a]) for a in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        d, nearest = self.unsigned(pts, band)
        near = np.isfinite(d)
        sign = np.ones(len(pts))
        sign[near] = np.where(self.inside(pts[near]), -1.0, 1.0)
        labels, count = ndimage.label(~near.reshape(shape))
        if count:
            first = ndimage.minimum_position(np.arange(labels.size).reshape(shape), labels, range(1, count + 1))
            reps = np.array([np.ravel_multi_index(p, shape) for p in first])
            region_sign = np.where(self.inside(pts[reps]), -1.0, 1.0)
            far = ~near
            sign[far] = region_sign[labels.ravel()[far] - 1]
        values = sign * np.where(near, d, band)
        return values.reshape(shape), np.where(near, nearest, -1).reshape(shape)


def _inside(v: np.ndarray, f: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Whether ``points`` lie inside the closed mesh (v, f), by the fast winding number."""
    if len(points) == 0:
        return np.zeros(0, bool)
    return igl.fast_winding_number(v, f, np.ascontiguousarray(points, np.float64)) > 0.5


def _grid_shape(lo: np.ndarray, hi: np.ndarray, h: float) -> tuple:
    """Node counts of a grid of spacing ``h`` covering [lo, hi]."""
    return tuple(int(np.ceil(e / h)) + 1 for e in hi - lo)


def _marching_solid(values: np.ndarray, origin: np.ndarray, h: float, what: str) -> manifold3d.Manifold | None:
    """The solid {values < 0} as a manifold (None if empty); the grid border counts as outside."""
    vol = np.pad(values, 1, constant_values=h)
    vol[vol == 0] = 1e-9 * h  # nodes exactly on the level create zero-area triangles
    if vol.min() >= 0:
        return None
    verts, faces, _, _ = measure.marching_cubes(vol, 0.0, spacing=(h, h, h))
    verts = verts + origin - h
    faces = faces.astype(np.int64)
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return _solid(verts, faces, what)


# ----------------------------------------------------------------------------------------
# Extraction
# ----------------------------------------------------------------------------------------

def _footprint_plug(piece: manifold3d.Manifold, base: _Distance, tau: float, depth: float, lift: float,
                    margin: float, h: float, grow_into: tuple[np.ndarray, np.ndarray] | None = None,
                    with_lip: bool = False, lift_into: "_Distance | None" = None
                    ) -> tuple[manifold3d.Manifold | None, manifold3d.Manifold | None]:
    """The slab from ``depth`` under ``base``'s surface to 2 tau (and half a node) above it, over
    the edit's footprint on that surface, and (``with_lip``) the *lip*: the slab's part up to
    2 tau outside the footprint, where the mesh tested ends below ``lift`` + tau (else None).

    The footprint is where a surface point lifted ``lift`` along its normal lands inside
    ``piece`` (or the mesh of ``lift_into``) by more than ``margin`` (a negative margin: within
    -margin outside it).  With
    ``grow_into`` it also takes every connected stretch where the point lifted tau / 2 lies
    inside that mesh (v, f): the thin fillet of a deleted part, thinner than tau, goes too.
    The lip reaches a quarter node into the footprint, so that what it cuts off a piece ends
    inside the plug, never flush with the plug's wall.
    """
    pv, pf = _arrays(piece)
    # The grid reaches past the piece far enough for the slab and a deleted part's fillet.
    origin, hi = pv.min(0) - (depth + 6 * tau + 3 * h), pv.max(0) + (depth + 6 * tau + 3 * h)
    shape = _grid_shape(origin, hi, h)
    phi, nearest = base.grid(origin, h, shape, max(depth, 2 * tau) + 3 * h)
    phi, nearest = phi.ravel(), nearest.ravel()
    slab = (phi > -depth - 2 * h) & (phi < 2 * tau + 3 * h) & (nearest >= 0)
    c, n = base.points[nearest[slab]], base.normals[nearest[slab]]
    tested = lift_into or _Distance(pv, pf, h / 2)
    inside_slab = slab.reshape(shape).astype(np.float64)

    def lifted(height: float, offset: float) -> np.ndarray:
        # Where M_e hovers near the lifted height over a stretch, the sign flickers from node to
        # node and the footprint breaks into islands a node or two wide; smoothing over the slab
        # (a normalised Gaussian, one node) keeps its edge where it clearly is.
        values = np.full(phi.shape, h)
        values[slab] = tested.signed(c + height * n) + offset
        smooth = ndimage.gaussian_filter((values * slab).reshape(shape), 1.0) / np.maximum(
            ndimage.gaussian_filter(inside_slab, 1.0), 1e-6)
        values[slab] = smooth.ravel()[slab]
        return values

    foot = lifted(lift, margin)
    if grow_into is not None:
        grown = np.zeros(phi.shape, bool)
        grown[slab] = _inside(*grow_into, c + 0.5 * tau * n)
        labels, _ = ndimage.label(grown.reshape(shape) | (foot < 0).reshape(shape), np.ones((3, 3, 3)))
        touching = np.unique(labels.ravel()[foot < 0])
        keep = np.isin(labels.ravel(), touching[touching > 0])
        foot = np.where(keep, np.minimum(foot, -0.5 * h), foot)

    def solid(inside: np.ndarray, top: float, what: str) -> manifold3d.Manifold | None:
        field = np.full(phi.shape, h)
        field[slab] = np.maximum.reduce([-(phi[slab] + depth), phi[slab] - top, inside[slab]])
        return _marching_solid(field.reshape(shape), origin, h, what)

    # The plug stands half a node above the lip, so that where the lip cut a piece the plug
    # overlaps what is left: no two faces of M_r's parts ever coincide.
    if not with_lip:
        return solid(foot, 2 * tau + 0.5 * h, "the footprint plug"), None
    # The lip is only where the piece ends under lift + tau: a flap. Where it goes on above that
    # (it closes over a thin part of M_o, the edge of a fin), cutting it would open a tunnel.
    above = lifted(lift + tau, 0.0)
    return (solid(foot, 2 * tau + 0.5 * h, "the footprint plug"),
            solid(np.maximum(-(foot + 0.25 * h), -above), 2 * tau, "the footprint's lip"))


def _voids(solid: manifold3d.Manifold) -> list[manifold3d.Manifold]:
    """The closed cavities inside ``solid`` (its inner shells), each as a solid."""
    voids = []
    for shell in solid.decompose():
        if shell.volume() < 0:
            v, f = _arrays(shell)
            voids.append(_solid(v, f[:, ::-1], "a cavity"))
    return voids


def _new_voids(original: manifold3d.Manifold, region: manifold3d.Manifold, h: float) -> manifold3d.Manifold:
    """The cavities that M_o ∪ M_r has and M_o has not (where M_r closes over a thin part of
    M_o, a horn or the tip of a fin, and the tau-shell carved around it is left empty), grown by
    half a grid node so that adding them to M_r leaves no face of theirs flush with M_o's or M_r's."""
    old = _voids(original)
    grown = []
    for void in _voids(original + region):
        if any((void ^ o).volume() > 0 for o in old):
            continue
        v, f = _arrays(void)
        lo, hi = v.min(0) - 3 * h, v.max(0) + 3 * h
        shape = _grid_shape(lo, hi, h / 2)
        sd = _Distance(v, f, h / 4).grid(lo, h / 2, shape, 2 * h)[0]
        piece = _marching_solid(sd - h / 2, lo, h / 2, "a grown cavity")
        if piece is not None:
            grown.append(piece)
    return manifold3d.Manifold.batch_boolean(grown, manifold3d.OpType.Add) if grown else manifold3d.Manifold()


def extract_region(aligned_reference_v, aligned_reference_f, original_v, original_f,
                   operation: Operation | str = Operation.INSERT,
                   tau: float | None = None, sink: float | None = None, min_volume: float | None = None,
                   max_grid: int = 96) -> Extraction:
    """The edited-region solid M_r of an aligned generated mesh, for a union or a difference.

    =======================  =================================================================
    ``aligned_reference_*``  M_e in M_o's frame (closed mesh), e.g. from ``Alignment.apply``.
    ``original_*``           M_o, the original closed mesh.
    ``operation``            ``'insert'`` (M_e adds a part; M_r is for M_o ∪ M_r) or
                             ``'delete'`` (M_e removes a part; M_r is for M_o − M_r).
    ``tau``                  change threshold: M_e and M_o count as different where they are
                             farther apart; default 1% of M_o's bounding-box diagonal.
    ``sink``                 insert: how deep M_r reaches below M_o's surface (default 2 tau);
                             delete: how far M_r reaches past M_o's surface and below M_e's
                             filled surface (default tau / 10).
    ``min_volume``           changed pieces smaller than this are noise; default (3 tau)^3.
    ``max_grid``             largest distance-grid size along an axis (cost vs. fidelity of
                             the offset surface and of the plug walls).
    =======================  =================================================================

    A piece that does not touch the other mesh (a floating part) gets no plug and stays
    disjoint from M_o.

    Raises :class:`ExtractionError` for an unknown operation, meshes that are not closed
    solids, bad parameters, and when nothing differs (the generated mesh matches the
    original).
    """
    operation = Operation.of(operation, (Operation.INSERT, Operation.DELETE), ExtractionError)
    ev, ef = _closed_mesh(aligned_reference_v, aligned_reference_f, "the aligned reference mesh")
    ov, of = _closed_mesh(original_v, original_f, "the original mesh")
    tau, sink, min_volume = _thresholds(operation, ov, tau, sink, min_volume)

    # insert: M_e has it over M_o.  delete: M_o (inflated by sink) has it over M_e.
    if operation is Operation.INSERT:
        extra_v, extra_f, base_v, base_f = ev, ef, ov, of
    else:
        extra_v, extra_f, base_v, base_f = ov + sink * vertex_normals(ov, of), of, ev, ef
    extra = _solid(extra_v, extra_f, "the mesh with the extra part")
    h = max(tau / 2.5, float((base_v.max(0) - base_v.min(0)).max()) / max_grid)
    base = _Distance(base_v, base_f, min(h, tau) / 2)

    pieces = _pieces_outside(extra, base, base_v, operation, tau, min_volume, max_grid)
    parts = _plugged(pieces, extra, base, (extra_v, extra_f), (ev, ef), operation, tau, sink, min_volume, h)
    if not parts:
        raise ExtractionError(f"the reference adds nothing thicker than {1.75 * tau:.4g} (1.75 tau) over the original: "
                              "nothing to extract; check the alignment, or lower tau")
    region = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)
    original = _solid(ov, of, "the original mesh")
    if operation is Operation.INSERT:
        region = region + _new_voids(original, region, h)
    edited = original + region if operation is Operation.INSERT else original - region
    reference = extra if operation is Operation.INSERT else _solid(ev, ef, "the aligned reference mesh")
    extra_genus = max(0, edited.genus() - reference.genus())
    rv, rf = _arrays(region)
    changed = _changed_vertices(ev, (ov, of), (rv, rf), tau, sink)
    return Extraction(rv, rf, changed, operation, tau, sink, len(parts), extra_genus)


def _thresholds(operation: Operation, ov: np.ndarray, tau: float | None, sink: float | None,
                min_volume: float | None) -> tuple[float, float, float]:
    """``extract_region``'s tau, sink and min_volume, defaults filled in from M_o's size, or ExtractionError."""
    diag = float(np.linalg.norm(ov.max(0) - ov.min(0)))
    tau = 0.01 * diag if tau is None else float(tau)
    sink = (2 * tau if operation is Operation.INSERT else 0.1 * tau) if sink is None else float(sink)
    min_volume = (3 * tau) ** 3 if min_volume is None else float(min_volume)
    if not (np.isfinite(tau) and tau > 0 and np.isfinite(sink) and sink > 0 and min_volume >= 0):
        raise ExtractionError(f"need tau > 0, sink > 0 and min_volume >= 0, got {tau}, {sink}, {min_volume}")
    return tau, sink, min_volume


def _pieces_outside(extra: manifold3d.Manifold, base: _Distance, base_v: np.ndarray, operation: Operation,
                    tau: float, min_volume: float, max_grid: int) -> list[manifold3d.Manifold]:
    """The pieces of ``extra`` more than tau outside ``base`` and of at least ``min_volume``, or
    ExtractionError when there are none."""
    hg = max(tau, float((base_v.max(0) - base_v.min(0)).max() + 4 * tau) / max_grid)
    origin, hi = base_v.min(0) - 2 * tau - 2 * hg, base_v.max(0) + 2 * tau + 2 * hg
    shape = _grid_shape(origin, hi, hg)
    phi = base.grid(origin, hg, shape, tau + 3 * hg)[0]
    offset = _marching_solid(phi - tau, origin, hg, f"the {tau:.3g}-offset surface")
    pieces = [p for p in (extra - offset).decompose() if p.volume() >= min_volume]
    if not pieces:
        raise ExtractionError(
            f"the generated mesh matches the original: nothing to extract (no part of the "
            f"{'reference' if operation is Operation.INSERT else 'original'} lies more than tau={tau:.4g} outside "
            f"the {'original' if operation is Operation.INSERT else 'reference'} in a piece of volume >= {min_volume:.3g}); "
            "check the alignment and the operation, or lower tau")
    return pieces


def _plugged(pieces: list[manifold3d.Manifold], extra: manifold3d.Manifold, base: _Distance,
             extra_mesh: tuple[np.ndarray, np.ndarray], reference: tuple[np.ndarray, np.ndarray],
             operation: Operation, tau: float, sink: float, min_volume: float, h: float
             ) -> list[manifold3d.Manifold]:
    """Each piece joined to its footprint plug (an insert's lip cut off first); pieces that were
    all lip are dropped, so the list may be empty."""
    # insert: the footprint reaches out to where M_e stands 1.75 tau above M_o (lifted 1.5 tau,
    # a quarter tau inside), and the piece's tapering lip beyond it (M_e between tau and 1.75 tau
    # above M_o) is cut off: left on, that lip is a flap hovering over M_o with a slot under it, a
    # sheet the union keeps and the geometry blend cannot lay onto M_e's single surface (the
    # band folds there).  delete: the footprint is grown by tau / 2 instead, and has no lip.
    lift, margin = (1.5 * tau, 0.25 * tau) if operation is Operation.INSERT else (2.0 * tau, -0.5 * tau)
    grow = None if operation is Operation.INSERT else extra_mesh
    # insert: the lifted points are tested against M_e itself, not the piece: the piece is M_e
    # minus a coarse offset of M_o, which round a thin part of M_o (a fin) is wider than the
    # lift, and the plug then left the carved shell open there (tunnels through M_r).
    lift_into = _Distance(*reference, h / 2) if operation is Operation.INSERT else None
    parts = []
    for piece in pieces:
        plug, lip = _footprint_plug(piece, base, tau, sink, lift, margin, h, grow, with_lip=operation is Operation.INSERT,
                                    lift_into=lift_into)
        if lip is not None:   # a piece that is all lip (a loose flap of fillet) goes entirely
            kept = [p for p in (piece - lip).decompose() if p.volume() >= min_volume]
            if not kept:
                continue
            piece = manifold3d.Manifold.batch_boolean(kept, manifold3d.OpType.Add)
        if plug is not None:   # islands of footprint that hold none of the piece are noise
            piece = manifold3d.Manifold.batch_boolean(
                [piece] + [p for p in (extra ^ plug).decompose() if (p ^ piece).volume() > 0], manifold3d.OpType.Add)
        parts.append(piece)
    return parts


def _changed_vertices(ev: np.ndarray, original: tuple[np.ndarray, np.ndarray], region: tuple[np.ndarray, np.ndarray],
                      tau: float, sink: float) -> np.ndarray:
    """(N,) bool per vertex of M_e: farther than tau from M_o and next to M_r (the generated edit)."""
    to_original = _Distance(*original, tau / 4).unsigned(ev)[0]
    near_region = _Distance(*region, tau / 4).unsigned(ev, band=sink + 3 * tau)[0]
    return (to_original > tau) & np.isfinite(near_region)
