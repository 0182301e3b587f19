"""Poisson Geometry Blending: a seamless seam between the Boolean result and the reference.

The band ``M_t^opt`` around the Boolean seam is re-made from a local dense SDF
whose rendered normals are optimised toward Poisson-blended normal maps
``n_p = Γ(n_t, n_e, mask^opt)`` (M_t's normals outside the mask, the aligned
reference M_e's inside, seamlessly), with smoothness and Eikonal terms:

    L_geo = L_poisson + λ1 L_smooth + λ2 L_eik

The band's mesh is bound to the SDF: free vertices are projected onto its
zero level set and the band is remeshed toward a target edge length
(:func:`cm_mitsuba.remesh.remesh_band`), so the output keeps mesh topology.
Every vertex outside ``M_t^opt`` keeps its Boolean coordinates bit for bit.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import drjit as dr
import mitsuba as mi
from scipy.spatial import cKDTree

from .boolean import (ORIGINAL, BooleanResult, MeshDefectError, boolean_merge, new_defects, refine_mesh,
                      self_intersecting_face_pairs)
from .cameras import View, rig
from .errors import InvalidResult
from .mesh import checked_arrays, vertex_normals
from .poisson import poisson_blend
from .region import EPS1_FRACTION, IntersectionRegions, intersection_regions
from .render import render_mesh_pass
from .remesh import edge_lengths, project_to_sdf, remesh_band
from .sdfgrid import SDFGrid
from .plugins.sdf_normal import integrator_dict


@dataclass
class BlendConfig:
    """Settings of :func:`blend_geometry`; distances are fractions of the merged mesh's diagonal."""

    iterations: int = 1000
    views: int = 8
    elevations: tuple[float, ...] = (35.0, 65.0)
    image_size: int = 96
    grid_resolution: int = 64
    learning_rate: float = 0.05       # × voxel size per step (Adam)
    smooth_weight: float = 0.1        # λ1: Laplacian energy (in voxel units) of the grid inside the band
    eikonal_weight: float = 0.1       # λ2
    eps0: float | None = None         # M_t^in / M_e^in radius (default: region.py's 0.08)
    eps1: float | None = None         # M_t^opt radius (default: region.py's 0.05)
    target_edge: float | None = None  # band edge length; default: band_edge_length()
    falloff: float = 0.4              # fraction of eps1 over which the SDF's freedom fades to 0
    warm_start: bool = True           # initialise the band's SDF as a blend of M_t's and M_e's
    remesh_iterations: int = 4
    bind_every: int = 250             # bind the mesh (and keep the best) every so many iterations
    seed: int = 0
    progress: bool = True

    def __post_init__(self):
        if self.iterations < 0 or self.views < 1 or self.image_size < 8 or self.grid_resolution < 8:
            raise ValueError("BlendConfig: need iterations >= 0, views >= 1, image_size >= 8, grid_resolution >= 8")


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
    attempts: list[dict] = field(default_factory=list)  # each try of fuse_geometry: settings changed, defects

    def __repr__(self) -> str:
        return (f"BlendResult(vertices={len(self.vertices)}, faces={len(self.faces)}, "
                f"band={int(self.band_mask.sum())}, iterations={self.iterations_run}, {self.seconds:.1f} s"
                f"{', interrupted' if self.interrupted else ''}{', REJECTED' if self.rejected else ''})")

    def rejected_for(self, boolean: BooleanResult, reasons: list[str]) -> "BlendResult":
        """This result with the Boolean's mesh in place of the blended one, and why."""
        return replace(self, vertices=boolean.vertices, faces=boolean.faces, band_mask=self.boolean_free.copy(),
                       rejected=list(reasons))


# ----------------------------------------------------------------- rendering

def view_targets(merged: tuple[np.ndarray, np.ndarray], reference: tuple[np.ndarray, np.ndarray],
                 opt_faces: np.ndarray, in_faces: np.ndarray, view: View) -> ViewTargets:
    """n_t, n_e, mask^opt and the blended target n_p = Γ(n_t, n_e, mask^opt) for one view."""
    vt, ft = merged
    t = render_mesh_pass(vt, ft, view, opt_faces.astype(np.float32) * 2 + in_faces)
    e = render_mesh_pass(*reference, view)
    cov_t, cov_e = t["coverage"][..., 0] > 0.999, e["coverage"][..., 0] > 0.999
    tag = t["mask"][..., 0]
    # mask^opt: pixels fully on M_t^opt faces (tag 3) where the reference is seen too
    mask_opt = _erode(cov_t & cov_e & (tag > 2.999))
    n_t, n_e = t["normal"], e["normal"]
    if mask_opt.any() and not mask_opt.all():
        n_p = poisson_blend(n_t, n_e, mask_opt, normalize=True)
    else:
        n_p = n_t.copy()
    weight = cov_t & (tag > 0.999)
    return ViewTargets(view, n_t, n_e, n_p.astype(np.float32), mask_opt, weight, t["depth"][..., 0])


def _erode(mask: np.ndarray) -> np.ndarray:
    """One-pixel erosion (4-neighbourhood); keeps Γ's boundary on pixels both meshes cover."""
    m = mask.copy()
    m[1:] &= mask[:-1]
    m[:-1] &= mask[1:]
    m[:, 1:] &= mask[:, :-1]
    m[:, :-1] &= mask[:, 1:]
    return m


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


def laplacian_energy(values: mi.TensorXf, shape: tuple[int, int, int], weight: mi.Float) -> mi.Float:
    """Mean weighted squared 6-neighbour Laplacian of the grid (interior nodes), L_smooth.

    Besides smoothness this damps the node checkerboard, which one-voxel central
    differences (the normals) cannot see and so would let grow unchecked.
    """
    rz, ry, rx = shape
    idx = dr.arange(mi.UInt32, rx * ry * rz)
    x, y, z = idx % rx, (idx // rx) % ry, idx // (rx * ry)
    inner = (x > 0) & (x < rx - 1) & (y > 0) & (y < ry - 1) & (z > 0) & (z < rz - 1)
    data = values.array
    lap = -6.0 * data
    for off in (1, rx, rx * ry):
        lap += dr.gather(mi.Float, data, dr.select(inner, idx + off, idx))
        lap += dr.gather(mi.Float, data, dr.select(inner, idx - off, idx))
    return dr.sum(dr.select(inner, weight * dr.square(lap), 0.0)) / dr.maximum(dr.sum(weight), 1.0)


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


def band_edge_length(vt, ft, regions: IntersectionRegions, ve, fe) -> float:
    """Target edge of the re-made band: the reference's resolution, within [0.5, 1] x M_t^in's."""
    merged = float(np.median(edge_lengths(vt, ft[regions.t_in_faces])))
    e_in = regions.e_in_faces
    reference = float(np.median(edge_lengths(ve, fe[e_in]))) if e_in.any() else merged
    return float(np.clip(reference, 0.5 * merged, merged))


def _default_eps0(boolean: BooleanResult, cfg: BlendConfig) -> float | None:
    """eps0 for a deletion grows to take in its whole cut surface (a cap has no original to keep)."""
    if cfg.eps0 is not None or boolean.operation != "difference":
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
    d_free = cKDTree(free_points).query(nodes)[0]
    d_frozen = cKDTree(frozen_points).query(nodes)[0] if len(frozen_points) else np.full(len(nodes), np.inf)
    return np.clip((d_frozen - d_free) / ramp, 0.0, 1.0)


# --------------------------------------------------------------- the binding

def bind_band(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray, grid: SDFGrid,
              target_edge: float, iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remesh the free band toward ``target_edge`` with its vertices projected onto the SDF's zero set."""
    sdf, grad = numpy_field(grid)
    result = remesh_band(vertices, faces, free, target_edge, iterations=iterations,
                         project=lambda p: project_to_sdf(p, sdf, grad, steps=4))
    v = untangle(result.vertices, result.faces, result.free_mask, sdf, grad)
    return v, result.faces, result.free_mask


def folded_faces(vertices: np.ndarray, faces: np.ndarray, grad, min_cos: float = 0.3) -> np.ndarray:
    """Faces whose normal turns away from the SDF gradient (folds of the bound mesh)."""
    p = vertices[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    g = grad(p.mean(axis=1))
    cos = np.einsum("ij,ij->i", n, g) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(g, axis=1), 1e-30)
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
    patch is better than a folded one.
    """
    v = vertices.copy()
    in_band = free[faces].any(axis=1)
    f = faces[in_band]
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    count = np.bincount(edges[:, 0], minlength=len(v)).astype(np.float64)
    # frozen faces near the band can be crossed too: test the band against its surroundings
    lo, hi = v[free].min(axis=0), v[free].max(axis=0)
    pad = 0.1 * float(np.max(hi - lo))
    centre = v[faces].mean(axis=1)
    near = ~in_band & np.all((centre > lo - pad) & (centre < hi + pad), axis=1)
    checked = np.concatenate([f, faces[near]])

    def bad_faces() -> np.ndarray:
        bad = folded_faces(v, f, grad)
        if bad.any():   # folds first: the (slower) intersection test only once they are gone
            return bad
        pairs = self_intersecting_face_pairs(v, checked)
        hit = pairs[(pairs < len(f)).any(axis=1)].ravel()
        bad[hit[hit < len(f)]] = True
        return bad

    def centroids(moving: np.ndarray) -> np.ndarray:
        total = np.zeros_like(v)
        np.add.at(total, edges[:, 0], v[edges[:, 1]])
        return total[moving] / count[moving, None]

    bad = bad_faces()
    for _ in range(rounds):
        moving = np.unique(f[bad].ravel())
        moving = moving[free[moving]]
        if len(moving) == 0:
            return v
        v[moving] = project_to_sdf(centroids(moving), sdf, grad, steps=4)
        bad = bad_faces()
    for ring in range(1, 6):
        if not bad.any():
            break
        region = np.zeros(len(v), bool)
        region[f[bad].ravel()] = True
        for _ in range(ring):
            region[f[region[f].any(axis=1)].ravel()] = True
        moving = np.flatnonzero(region & free)
        for _ in range(10):
            v[moving] = centroids(moving)
        bad = bad_faces()
    return v


# ---------------------------------------------------------- the optimisation

def blend_geometry(boolean: BooleanResult, reference_vertices: np.ndarray, reference_faces: np.ndarray,
                   config: BlendConfig | None = None, regions: IntersectionRegions | None = None) -> BlendResult:
    """Fuse the Boolean result with the aligned reference mesh M_e around the seam.

    Returns the band re-made from the optimised SDF; all vertices outside
    M_t^opt keep the Boolean's coordinates. Ctrl-C stops the optimisation and
    returns the mesh bound at the best loss seen so far.
    """
    cfg = config or BlendConfig()
    start = time.perf_counter()
    vt, ft = boolean.vertices, boolean.faces
    ve, fe = np.asarray(reference_vertices, np.float64), np.asarray(reference_faces, np.int64)
    if regions is None:
        regions = intersection_regions(vt, ft, ve, fe, boolean.seam_points, eps0=_default_eps0(boolean, cfg),
                                       eps1=cfg.eps1)
    free = optimisation_vertices(boolean, regions)
    if not free.any():
        raise ValueError("blend_geometry: the optimisation region M_t^opt is empty; increase eps1")
    free_faces = free[ft].all(axis=1)
    target_edge = cfg.target_edge or band_edge_length(vt, ft, regions, ve, fe)

    # ------------------------- Local SDF around M_t^in -------------------------
    tin_points = vt[regions.t_in | free]
    extent = float(np.max(tin_points.max(0) - tin_points.min(0)))
    lo, hi = band_box(tin_points, 0.06 * extent + 3 * target_edge)
    grid = SDFGrid.from_mesh(vt, ft, cfg.grid_resolution, bbox=(lo, hi))
    voxel = float(grid.voxel_size.min())
    weight = node_weights(grid, vt[free], vt[~free], cfg.falloff * regions.eps1)
    node_free = mi.Float(weight.astype(np.float32))
    if cfg.warm_start:
        # Start from M_t's field outside, M_e's inside, blended along the same fade: the normal loss
        # then refines a nearby surface instead of integrating the whole offset from normals alone.
        reference_grid = SDFGrid.from_mesh(ve, fe, cfg.grid_resolution, bbox=(lo, hi))
        w = weight.reshape(grid.shape)  # node_positions() is in storage order
        grid.values = mi.TensorXf(((1 - w) * grid.to_numpy() + w * reference_grid.to_numpy()).astype(np.float32))

    # ---------------------------- Supervision ---------------------------------
    axis = _mean_normal(vt, ft, free)
    views = rig(vt[free], n_views=cfg.views, elevations=cfg.elevations, axis=tuple(axis),
                resolution=cfg.image_size, fill=0.8)
    targets = [view_targets((vt, ft), (ve, fe), free_faces, regions.t_in_faces, v) for v in views]
    sensors = [v.sensor(1) for v in views]
    tgt = [(mi.TensorXf(t.n_p), mi.TensorXf(t.weight.astype(np.float32)), mi.TensorXf(t.depth_t)) for t in targets]

    # ---------------------------- Optimisation --------------------------------
    integrator = mi.load_dict(integrator_dict(grid, max_steps=128))
    params = mi.traverse(integrator)
    opt = mi.ad.Adam(lr=cfg.learning_rate * voxel)
    opt["grid"] = params["grid"]
    params.update(opt)
    scene = mi.load_dict({"type": "scene"})
    depth_tol = max(0.5 * regions.eps0, 4 * voxel)

    timings = {"setup": time.perf_counter() - start}
    best = (math.inf, *bind_band(vt, ft, free, grid, target_edge, cfg.remesh_iterations))
    timings["bind"] = time.perf_counter() - start - timings["setup"]
    loop_start = time.perf_counter()
    losses: list[float] = []
    bar = _progress(cfg)
    interrupted = False
    try:
        for it in range(cfg.iterations):
            k = it % len(views)
            image = mi.render(scene, params, sensor=sensors[k], integrator=integrator, spp=1, seed=it)
            n_hat, cov, depth = _sdf_channels(image)
            n_p, weight, depth_t = tgt[k]
            w = weight * cov * dr.select(dr.abs(dr.detach(depth) - depth_t) < depth_tol, 1.0, 0.0)
            diff = n_hat - n_p
            l_poisson = dr.sum(w * dr.sum(dr.square(diff), axis=-1)) / dr.maximum(dr.sum(w.array), 1.0)
            grid.values = params["grid"]
            l_smooth = laplacian_energy(grid.values, grid.shape, node_free) / voxel ** 2
            l_eik = _band_eikonal(grid, node_free, it)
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
                grid.values = mi.TensorXf(dr.detach(params["grid"].array), grid.shape)
                recent = float(np.mean(losses[-len(views):]))
                if recent <= best[0]:
                    best = (recent, *bind_band(vt, ft, free, grid, target_edge, cfg.remesh_iterations))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    grid.values = mi.TensorXf(dr.detach(params["grid"].array), grid.shape)
    timings["loop"] = time.perf_counter() - loop_start
    _, v_out, f_out, band = best
    return BlendResult(v_out, f_out, band, regions, grid, targets, free, losses, len(losses),
                       time.perf_counter() - start, interrupted, timings)


def _sdf_channels(image: mi.TensorXf) -> tuple[mi.TensorXf, mi.TensorXf, mi.TensorXf]:
    """Normal (H,W,3), coverage (H,W) and depth (H,W) of a ``cm_sdf_normal`` render."""
    c = image.shape[2] - 5
    return image[:, :, c:c + 3], image[:, :, c + 3], image[:, :, c + 4]


def _band_eikonal(grid: SDFGrid, node_free: mi.Float, it: int) -> mi.Float:
    """(|∇f| − 1)² averaged over the band's nodes."""
    g = dr.norm(grid.gradient(grid.node_positions()))
    return dr.sum(node_free * dr.square(g - 1.0)) / dr.maximum(dr.sum(node_free), 1.0)


def _mean_normal(vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    n = vertex_normals(vertices, faces)[mask].sum(axis=0)
    norm = np.linalg.norm(n)
    return n / norm if norm > 1e-9 else np.array([0.0, 1.0, 0.0])


def _progress(cfg: BlendConfig):
    if not cfg.progress or cfg.iterations == 0:
        return None
    from tqdm.auto import tqdm
    return tqdm(total=cfg.iterations, desc="geometry blend", unit="it")


def fuse_geometry(original: tuple[np.ndarray, np.ndarray], region, reference: tuple[np.ndarray, np.ndarray],
                  operation: str = "union", config: BlendConfig | None = None,
                  check_region: bool = True) -> tuple[BooleanResult, BlendResult]:
    """Boolean merge (region refined to M_o's resolution first), then Poisson geometry blending.

    ``region`` is M_r, or ``(cut, new)`` for ``operation='replace'``; ``check_region=False``
    skips its self-intersection check (see :func:`~cm_mitsuba.boolean.boolean_merge`).

    Fails closed: a blended mesh with new defects (:func:`~cm_mitsuba.boolean.new_defects`)
    is made again with safer settings (:func:`retry_settings`); if every try fails, the
    Boolean's mesh takes its place and ``BlendResult.rejected`` says why (callers write the
    outputs and then report the failure); ``BlendResult.attempts`` lists the tries. If the
    Boolean itself is invalid, raises :class:`~cm_mitsuba.errors.InvalidResult`.
    """
    # before measuring it: empty or NaN meshes get a clear error (defects are judged by the Boolean)
    v_o, f_o = checked_arrays(*original, "original", MeshDefectError)
    edge = float(np.median(edge_lengths(v_o, f_o)))
    parts = region if operation == "replace" else (region,)
    refined = tuple(refine_mesh(*part, max_edge=edge) for part in parts)
    boolean = boolean_merge((v_o, f_o), refined if operation == "replace" else refined[0], operation,
                            check_region_self_intersections=check_region)
    boolean_defects = new_defects(boolean.vertices, boolean.faces, v_o, f_o)
    if boolean_defects:
        raise InvalidResult("the Boolean of the original and the edited region is not a valid solid ("
                            + "; ".join(boolean_defects) + "); check the edited region (regions.ply) for "
                            "self-intersections or thin slivers")
    diag = float(np.linalg.norm(boolean.vertices.max(0) - boolean.vertices.min(0)))
    attempts = []
    for changes in retry_settings(config or BlendConfig(), diag):
        blend = blend_geometry(boolean, *reference, replace(config or BlendConfig(), **changes))
        defects = new_defects(blend.vertices, blend.faces, v_o, f_o)
        attempts.append({"settings": changes, "defects": defects})
        if not defects or blend.interrupted:
            break
    blend.attempts = attempts
    return boolean, (blend.rejected_for(boolean, defects) if defects else blend)


def retry_settings(config: BlendConfig, diagonal: float) -> list[dict]:
    """The settings :func:`fuse_geometry` tries in turn: as given, then safer ones (a finer grid
    and smaller steps; then a narrower band, smaller steps and more remeshing)."""
    eps1 = config.eps1 if config.eps1 is not None else EPS1_FRACTION * diagonal
    return [{},
            {"grid_resolution": min(128, int(round(1.5 * config.grid_resolution))),
             "learning_rate": 0.5 * config.learning_rate},
            {"eps1": 0.6 * eps1, "learning_rate": 0.5 * config.learning_rate,
             "remesh_iterations": config.remesh_iterations + 2}]
