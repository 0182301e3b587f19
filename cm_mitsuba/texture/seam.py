"""The texture seam as it is seen: renders of a fused GLB next to the original, and what they show.

The fused GLB is read back by glTF's rules (:func:`cm_mitsuba.io.files.load_glb_parts`) and rendered
with Mitsuba from close-up views around the seam, under the same lights as the original M_o;
a label pass says which pixels show the new material. From these:

* :func:`seam_figures`: CIEDE2000 between adjacent pixels on either side of the preserved/new
  boundary (same surface: their depths agree), the same pixel pairs on the original's
  render, and the L* gap between rings just inside and just outside the new region along
  that boundary (:func:`seam_rings`), in the result's render and in the original's: on a
  patterned texture the rings differ by several L* with no edit at all (spot's patches: -9.9),
  so ``ring_gap_added``, their difference, is what the edit changed; the same across the
  material boundary in albedo (``seam_albedo_*``: the texture alone; shaded, the seam also
  shows the new shape's shading and shadow, which no texture should undo); and the same figures
  across the part's foot, where the result's surface leaves M_o (:func:`departed`: where the
  new colours take over from M_o's texture), shaded and as albedo (``foot_albedo_*``, the
  material alone: the part's shadow and shading left out). ``docs/texture_seam.md`` says why;
* :func:`speckle_share`: the share of the new material's pixels that are isolated dots of
  another colour in the albedo pass (``albedo_speckle``), which no figure across a boundary sees;
* :func:`delta_e_map`: a per-pixel CIEDE2000 map of the result against the original.

The texture stage reports these for every edit, ``cm-mitsuba metrics`` for a GLB, and the
fidelity suite for every case.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..io.color import delta_e2000, lab_from_srgb, to_srgb
from ..mesh.core import vertex_normals, within
from ..mesh.objects import TexturedMesh


def closeup_views(seam: np.ndarray, vertices: np.ndarray, faces: np.ndarray, views: int = 3, size: int = 256,
                  elevations: tuple[float, ...] = (55.0,), azimuth_offset: float = 0.0):
    """Cameras around the seam, looking at it from outside along its mean normal
    (``elevations`` above the seam's tangent plane, as :func:`cameras.rig`)."""
    from ..render.cameras import rig

    normal = vertex_normals(vertices, faces)[cKDTree(vertices).query(seam)[1]].sum(axis=0)
    normal = normal / max(np.linalg.norm(normal), 1e-12)
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    around = vertices[within(vertices, seam, 0.12 * diag)]
    return rig(around if len(around) else seam, n_views=views, elevations=elevations, axis=tuple(normal),
               resolution=size, fill=0.8, azimuth_offset=azimuth_offset)


def render_closeups(parts: dict[str, TexturedMesh], original: TexturedMesh, views, spp: int = 32) -> list[dict]:
    """Per view: sRGB renders of the result and of M_o, the new-region label, coverage and depth."""
    from ..render.passes import mitsuba_mesh, render_mesh_passes, render_pbr

    names = [n for n in ("preserved", "new") if n in parts]
    offsets = np.cumsum([0] + [len(parts[n].vertices) for n in names])
    v = np.vstack([parts[n].vertices for n in names])
    f = np.vstack([parts[n].faces + o for n, o in zip(names, offsets)])
    is_new = np.concatenate([np.full(len(parts[n].faces), float(n == "new")) for n in names])
    meshes, before = [mitsuba_mesh(parts[n]) for n in names], mitsuba_mesh(original)
    out = []
    for view, label, orig in zip(views, render_mesh_passes(v, f, views, face_mask=is_new, spp=1),
                                 render_mesh_passes(original.vertices, original.faces, views, spp=1)):
        after, shown = render_pbr(meshes, view, spp=spp), render_pbr(before, view, spp=spp)
        out.append({"after": to_srgb(after["rgb"]), "before": to_srgb(shown["rgb"]),
                    "after_albedo": to_srgb(after["albedo"]), "before_albedo": to_srgb(shown["albedo"]),
                    "new": label["mask"][..., 0] > 0.5, "covered": label["coverage"][..., 0] > 0.5,
                    "depth": label["depth"][..., 0], "covered_before": orig["coverage"][..., 0] > 0.5,
                    "depth_before": orig["depth"][..., 0]})
    return out


#: The result's surface is M_o's at a pixel where its depth is within this share of M_o's there
#: (about 0.002 of the diagonal at the close-ups' distance: ``fuse_texture``'s ``on_original``)
ON_ORIGINAL_DEPTH = 0.005


def departed(render: dict, tol: float = ON_ORIGINAL_DEPTH) -> np.ndarray:
    """(H,W) bool: pixels where the result's surface is not M_o's (the inserted part, the re-made
    surface off M_o): where the new material's colours take over from M_o's texture."""
    same = render["covered_before"] & (np.abs(render["depth"] - render["depth_before"])
                                       < tol * np.maximum(render["depth_before"], 1e-12))
    return render["covered"] & ~same


def seam_pixel_pairs(new: np.ndarray, covered: np.ndarray, depth: np.ndarray, tol: float = 0.01):
    """Index pairs ((rows, cols), (rows, cols)) of 4-neighbour pixels on either side of the
    new-region boundary, both on the surface and at (nearly) the same depth."""
    pairs = []
    for dy, dx in ((0, 1), (1, 0)):
        a = (slice(0, new.shape[0] - dy), slice(0, new.shape[1] - dx))
        b = (slice(dy, None), slice(dx, None))
        ok = covered[a] & covered[b] & (new[a] != new[b]) & \
            (np.abs(depth[a] - depth[b]) < tol * np.maximum(depth[a], 1e-12))
        r, c = np.nonzero(ok)
        pairs.append(((r, c), (r + dy, c + dx)))
    rows_a = np.concatenate([p[0][0] for p in pairs])
    cols_a = np.concatenate([p[0][1] for p in pairs])
    rows_b = np.concatenate([p[1][0] for p in pairs])
    cols_b = np.concatenate([p[1][1] for p in pairs])
    return (rows_a, cols_a), (rows_b, cols_b)


def seam_rings(new: np.ndarray, covered: np.ndarray, depth: np.ndarray, width: int = 4,
               tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """(inside, outside) ring masks: the pixels within ``width`` px of the new region's boundary
    where that boundary is a seam on the surface (:func:`seam_pixel_pairs`: both sides at the same
    depth), on the surface of that seam (depth within ``tol`` x ``width`` of the nearest seam
    pixel's). Where the new part's silhouette lies over the surface behind it, the two sides are
    different surfaces and not a seam: counted, its rim read as a lightness gap of 10-20 L* on the
    suite's inserted spheres, whatever the texture."""
    (ra, ca), (rb, cb) = seam_pixel_pairs(new, covered, depth)
    edge = np.zeros(new.shape, bool)
    edge[ra, ca] = edge[rb, cb] = True
    if not edge.any():
        return edge, edge
    dist, (iy, ix) = ndimage.distance_transform_edt(~edge, return_indices=True)
    nearest = depth[iy, ix]
    on_seam = covered & (dist < width) & (np.abs(depth - nearest) < tol * width * np.maximum(nearest, 1e-12))
    return on_seam & new, on_seam & ~new


def ring_gap(image: np.ndarray, rings: tuple[np.ndarray, np.ndarray]) -> float:
    """Mean rendered L* of the inside ring minus the outside ring (:func:`seam_rings`); NaN when
    either has fewer than 10 pixels."""
    ring_in, ring_out = rings
    if ring_in.sum() < 10 or ring_out.sum() < 10:
        return float("nan")
    lightness = lab_from_srgb(image)[..., 0]
    return float(lightness[ring_in].mean() - lightness[ring_out].mean())


def _largest(values: list[float]) -> float:
    finite = [x for x in values if np.isfinite(x)]
    return max(finite, key=abs) if finite else float("nan")


def _boundary_figures(renders: list[dict], inside, image: str) -> dict:
    """Across the boundary of ``inside(render)`` in the ``image`` renders: CIEDE2000 of adjacent
    pixel pairs (after, the same pairs before, and per pair what the edit added: after minus
    before, on a patterned texture the part of the step the pattern does not explain), and per
    view the ring gap after, before and added (the largest magnitude over the views;
    ``ring_gap_original`` is the worst view's)."""
    de, de_orig, de_added, gaps, gaps_orig = [], [], [], [], []
    for r in renders:
        mask = inside(r)
        after, before = r[image], r[image.replace("after", "before")]
        (ra, ca), (rb, cb) = seam_pixel_pairs(mask, r["covered"], r["depth"])
        if len(ra):
            lab_after, lab_before = lab_from_srgb(after), lab_from_srgb(before)
            de.append(delta_e2000(lab_after[ra, ca], lab_after[rb, cb]))
            both = r["covered_before"][ra, ca] & r["covered_before"][rb, cb]
            de_orig.append(delta_e2000(lab_before[ra, ca][both], lab_before[rb, cb][both]))
            de_added.append(de[-1][both] - de_orig[-1])
        rings = seam_rings(mask, r["covered"], r["depth"])
        gaps.append(ring_gap(after, rings))
        # the same rings in the original's render: what the texture itself differs by there
        gaps_orig.append(ring_gap(before, tuple(ring & r["covered_before"] for ring in rings)))
    finite = [k for k, g in enumerate(gaps) if np.isfinite(g)]
    worst = max(finite, key=lambda k: abs(gaps[k])) if finite else None
    nan = float("nan")
    out = {"pixel_pairs": int(sum(len(d) for d in de))}
    for name, parts in (("de", de), ("de_original", de_orig), ("de_added", de_added)):
        values = np.concatenate(parts) if parts else np.zeros(0)
        out[f"{name}_median"] = float(np.median(values)) if len(values) else nan
        out[f"{name}_p95"] = float(np.percentile(values, 95)) if len(values) else nan
    return {**out,
            "ring_gap": gaps[worst] if worst is not None else nan,
            "ring_gap_original": gaps_orig[worst] if worst is not None else nan,
            "ring_gap_added": _largest([g - o for g, o in zip(gaps, gaps_orig)])}


#: A speckle pixel differs from the median of its 5x5 neighbourhood by more than SPECKLE_DE (CIEDE2000)
#: and is within SPECKLE_NEAR of fewer than three of its 8 neighbours: an isolated dot, not an edge.
SPECKLE_DE, SPECKLE_NEAR = 10.0, 5.0


def speckle_share(renders: list[dict], key: str = "after_albedo") -> float:
    """Share of the new material's interior pixels (all 8 neighbours new and on the surface) that
    are isolated dots of another colour in ``key`` (default the albedo pass): what a bake does
    where its colour field is free between the samples it was fitted to. Edges of the texture
    itself are not dots (their pixels have similar neighbours along the edge); a clean
    generated texture scores a few thousandths, from the corners of its pattern."""
    dots = inner = 0
    for render in renders:
        lab = lab_from_srgb(render[key][..., :3])
        new = render["new"] & render["covered"]
        h, w = new.shape
        padded, inside = np.pad(lab, ((1, 1), (1, 1), (0, 0)), mode="edge"), np.pad(new, 1)
        similar, neighbours = np.zeros((h, w), int), np.zeros((h, w), int)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if dy == dx == 1:
                    continue
                ok = inside[dy:dy + h, dx:dx + w]
                de = delta_e2000(lab, padded[dy:dy + h, dx:dx + w])
                similar += ok & (de < SPECKLE_NEAR)
                neighbours += ok
        median = np.stack([ndimage.median_filter(lab[..., c], size=5) for c in range(3)], axis=-1)
        interior = new & (neighbours == 8)
        dots += int((interior & (delta_e2000(lab, median) > SPECKLE_DE) & (similar < 3)).sum())
        inner += int(interior.sum())
    return dots / inner if inner else float("nan")


def seam_figures(renders: list[dict]) -> dict:
    """Image-space seam figures over all close-up renders (see the module docstring): across the
    preserved/new material boundary (``seam_*``, ``ring_gap*``), and across the foot where the
    surface leaves M_o (``foot_*``), shaded and, for the foot, as albedo (the material alone)."""
    seam = _boundary_figures(renders, lambda r: r["new"], "after")
    seam_albedo = _boundary_figures(renders, lambda r: r["new"], "after_albedo")
    foot = _boundary_figures(renders, departed, "after")
    albedo = _boundary_figures(renders, departed, "after_albedo")
    out = {"seam_pixel_pairs": seam["pixel_pairs"]}
    out.update({f"seam_{k}": seam[k] for k in ("de_median", "de_p95", "de_original_median", "de_original_p95",
                                               "de_added_median", "de_added_p95")})
    out.update({k: seam[k] for k in ("ring_gap", "ring_gap_original", "ring_gap_added")})
    out.update({f"seam_albedo_{k}": seam_albedo[k] for k in ("de_median", "de_p95", "ring_gap_added")})
    out.update({f"foot_{k}": foot[k] for k in ("pixel_pairs", "de_median", "de_p95", "ring_gap_added")})
    out.update({f"foot_albedo_{k}": albedo[k] for k in ("de_median", "de_p95", "ring_gap", "ring_gap_added")})
    out["albedo_speckle"] = speckle_share(renders)
    return out


def delta_e_map(after: np.ndarray, before: np.ndarray, covered: np.ndarray, top: float = 10.0) -> np.ndarray:
    """Per-pixel CIEDE2000 between two renders as a colour map (blue 0 -> red ``top``), white elsewhere."""
    de = delta_e2000(lab_from_srgb(after), lab_from_srgb(before))
    t = np.clip(de / top, 0.0, 1.0)
    rgb = np.stack([np.clip(2 * t, 0, 1), 1 - np.abs(2 * t - 1), np.clip(1 - 2 * t, 0, 1)], axis=-1)
    return np.where(covered[..., None], rgb, 1.0).astype(np.float32)


