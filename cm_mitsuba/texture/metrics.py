"""Texture-fusion metrics on coloured surface samples (numpy + colour-science).

- :func:`seam_delta_e`: median / p95 CIEDE2000 between each new sample within
  ``seam_width`` of the preserved region and its nearest preserved sample.
- :func:`distribution_distance`: sliced Wasserstein-1 distance between the CIELAB
  colour sets of the two regions, in Delta-E-like Lab units. It sees both a shift of the
  mean and a mismatch of spread, needs no bandwidth, and compares sets of
  different sizes through their quantiles.
- :func:`detail_retention`: gradient energy of L* over the new region after /
  before (1 = detail kept, -> 0 = flattened, > 1 = gradients added), and
  :func:`detail_kept`, the share of the original gradients still present.
- :func:`preserved_unchanged`: bit-identical check of the preserved colours.

Colours are (n, C) arrays in [0, 1] with sRGB in the first three channels.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..io.color import delta_e2000, lab_from_srgb  # noqa: F401  (lab_from_srgb: re-exported for notebooks)


def default_seam_width(pr_points: np.ndarray) -> float:
    """2 x the median nearest-neighbour spacing of the preserved samples."""
    d = cKDTree(pr_points).query(pr_points, k=2)[0][:, 1]
    return 2.0 * float(np.median(d))


def seam_pairs(new_points: np.ndarray, pr_points: np.ndarray, seam_width: float | None = None):
    """Indices (new_idx, pr_idx) of new samples within ``seam_width`` of a preserved one and that one."""
    width = default_seam_width(pr_points) if seam_width is None else float(seam_width)
    d, j = cKDTree(pr_points).query(new_points)
    i = np.flatnonzero(d <= width)
    return i, j[i]


def seam_delta_e(new_points, new_colors, pr_points, pr_colors, seam_width: float | None = None) -> dict:
    """Median and p95 CIEDE2000 across the seam, and the number of pairs."""
    i, j = seam_pairs(new_points, pr_points, seam_width)
    if len(i) == 0:
        raise ValueError("no new sample lies within seam_width of the preserved region; widen seam_width")
    de = delta_e2000(lab_from_srgb(np.asarray(new_colors)[i]), lab_from_srgb(np.asarray(pr_colors)[j]))
    return {"median": float(np.median(de)), "p95": float(np.percentile(de, 95)), "pairs": int(len(i))}


def distribution_distance(colors_a, colors_b, projections: int = 128, quantiles: int = 256, seed: int = 0) -> float:
    """Sliced Wasserstein-1 distance between two Lab colour sets (mean over random unit directions)."""
    a, b = lab_from_srgb(colors_a), lab_from_srgb(colors_b)
    dirs = np.random.default_rng(seed).normal(size=(projections, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    levels = (np.arange(quantiles) + 0.5) / quantiles
    qa = np.quantile(a @ dirs.T, levels, axis=0)
    qb = np.quantile(b @ dirs.T, levels, axis=0)
    return float(np.mean(np.abs(qa - qb)))


def lightness_differences(points: np.ndarray, colors: np.ndarray, k: int = 6) -> np.ndarray:
    """(L*_i - L*_j) / |p_i - p_j| over the edges of the k-nearest-neighbour graph of ``points``."""
    p = np.asarray(points, np.float64)
    light = lab_from_srgb(colors)[:, 0]
    d, j = cKDTree(p).query(p, k=min(k, len(p) - 1) + 1)
    d, j = d[:, 1:], j[:, 1:]
    ok = d > 0
    return ((light[:, None] - light[j]) / np.where(ok, d, 1.0))[ok]


def lightness_gradient_energy(points: np.ndarray, colors: np.ndarray, k: int = 6) -> float:
    """Mean squared numerical gradient of L* over the sample graph."""
    return float(np.mean(np.square(lightness_differences(points, colors, k))))


def detail_retention(points, colors_before, colors_after, k: int = 6) -> float:
    """Gradient energy of L* after / before on the same samples (1 = unchanged; noise also raises it)."""
    before = lightness_gradient_energy(points, colors_before, k)
    if before == 0:
        raise ValueError("colors_before have no lightness variation; detail retention is undefined")
    return lightness_gradient_energy(points, colors_after, k) / before


#: below this spread of L* (standard deviation) the colours have no detail one could see
#: (about one just-noticeable difference): there is none to keep
VISIBLE_DETAIL_LIGHTNESS = 1.0


def detail_kept(points, colors_before, colors_after, k: int = 6) -> float:
    """Share of the original L* gradients still present: sum(g_after . g_before) / sum(g_before^2).

    Unlike :func:`detail_retention` it ignores gradients the harmonisation added
    (noise, ramps) and only measures what is left of the original detail. Undefined (ValueError)
    where ``colors_before`` vary by less than :data:`VISIBLE_DETAIL_LIGHTNESS`: the ratio then
    divides by gradients nobody sees (bob-2's box: L* spread 0.46, "kept" 0.55 of it while the
    part changed by a median dE00 of 0.5).
    """
    spread = float(np.std(lab_from_srgb(colors_before)[:, 0])) if len(colors_before) else 0.0
    if spread < VISIBLE_DETAIL_LIGHTNESS:
        raise ValueError(f"colors_before vary by {spread:.2g} L* (< {VISIBLE_DETAIL_LIGHTNESS}): "
                         "no visible detail to keep")
    gb = lightness_differences(points, colors_before, k)
    return float(np.dot(lightness_differences(points, colors_after, k), gb) / np.dot(gb, gb))


def extra_channel_gap(new_colors, pr_colors) -> list[float]:
    """|mean_new - mean_pr| of each channel after the first three (e.g. roughness, metallic)."""
    a, b = np.asarray(new_colors, np.float64), np.asarray(pr_colors, np.float64)
    return [float(abs(a[:, c].mean() - b[:, c].mean())) for c in range(3, a.shape[1])]


def preserved_unchanged(before: np.ndarray, after: np.ndarray) -> bool:
    """Whether ``after`` equals ``before`` bit for bit (same shape, dtype and bytes)."""
    a, b = np.asarray(before), np.asarray(after)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def texture_report(new_points, colors_before, colors_after, pr_points, pr_colors,
                   seam_width: float | None = None) -> dict:
    """All metrics before and after harmonisation, as a JSON-ready dict."""
    out = {}
    for tag, c in (("before", colors_before), ("after", colors_after)):
        seam = seam_delta_e(new_points, c, pr_points, pr_colors, seam_width)
        out[f"seam_de2000_median_{tag}"] = seam["median"]
        out[f"seam_de2000_p95_{tag}"] = seam["p95"]
        out[f"distribution_distance_{tag}"] = distribution_distance(c, pr_colors)
        if np.asarray(c).shape[1] > 3:
            out[f"extra_channel_gap_{tag}"] = extra_channel_gap(c, pr_colors)
    out["seam_pairs"] = seam["pairs"]
    out["distribution_reduction"] = 1.0 - out["distribution_distance_after"] / max(out["distribution_distance_before"], 1e-12)
    out["detail_retention"] = detail_retention(new_points, colors_before, colors_after)
    try:
        out["detail_kept"] = detail_kept(new_points, colors_before, colors_after)
    except ValueError:      # no visible detail to keep: None in the JSON report
        out["detail_kept"] = None
    return out


def striped_fusion_case(seed: int = 0, pr_count: int = 6000, new_count: int = 3600, pbr: bool = False) -> dict:
    """The built-in evaluation case: a sphere body with a cylinder sticking out of it.

    Body (preserved): smooth base colour varying along z, a darker smooth patch
    around the attachment, and mild noise (std 0.008). Inserted part (new): ring stripes along the cylinder's axis, shifted
    brighter and warmer than the body. With ``pbr`` two channels follow: roughness
    and metallic, also shifted on the cylinder. Returns points, face normals and
    colours of both regions (union surface: the sphere cap inside the cylinder
    and the cylinder part inside the sphere are dropped).
    """
    import trimesh

    rng = np.random.default_rng(seed)
    radius, x0, x1 = 0.3, 0.6, 1.9
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    cylinder = trimesh.creation.cylinder(radius=radius, segment=[[x0, 0, 0], [x1, 0, 0]], sections=64)
    # trimesh's sampler, not the package's: these points are the texture bench's fixed instrument
    p_pr, f_pr = trimesh.sample.sample_surface(sphere, pr_count, seed=seed)
    keep = ~((p_pr[:, 0] > x0) & (p_pr[:, 1] ** 2 + p_pr[:, 2] ** 2 < radius ** 2))
    p_pr, n_pr = p_pr[keep], sphere.face_normals[f_pr[keep]]
    p_new, f_new = trimesh.sample.sample_surface(cylinder, new_count, seed=seed + 1)
    keep = np.linalg.norm(p_new, axis=1) > 1.0
    p_new, n_new = p_new[keep], cylinder.face_normals[f_new[keep]]

    base = np.array([0.42, 0.47, 0.55])
    # A darker, cooler smooth patch around the attachment: the seam colour is not the body's typical
    # colour, so matching the seam alone (gradient-domain propagation) cannot normalise the part.
    angle = np.arccos(np.clip(p_pr[:, :1] / np.linalg.norm(p_pr, axis=1, keepdims=True), -1, 1))
    patch = np.exp(-0.5 * np.square(angle / 0.35)) * np.array([-0.2, -0.16, -0.06])
    body = base + 0.04 * p_pr[:, 2:3] + patch + rng.normal(0, 0.008, (len(p_pr), 3))
    stripes = 0.5 * np.tanh(np.sin(2 * np.pi * (p_new[:, :1] - x0) / 0.2) / 0.3)  # in [-0.5, 0.5]
    part = base + 0.12 * stripes + np.array([0.22, 0.10, -0.12])
    if pbr:
        body = np.hstack([body, 0.6 + rng.normal(0, 0.01, (len(p_pr), 1)), np.full((len(p_pr), 1), 0.1)])
        part = np.hstack([part, 0.3 + 0.1 * stripes, np.full((len(p_new), 1), 0.5)])
    return {"new_points": p_new, "new_normals": n_new, "new_colors": np.clip(part, 0, 1),
            "pr_points": p_pr, "pr_normals": n_pr, "pr_colors": np.clip(body, 0, 1)}
