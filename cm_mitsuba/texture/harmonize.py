"""Poisson Texture Harmonization (CraftMesh Sec. 3.2.2) on surface point samples.

The new region M_t^new is given as points with initial colours (e.g. from a
texture generator), the preserved region M_t^pr as points with fixed colours.
:func:`harmonize_texture` optimises a colour field of the new region with

    L_tex = w_d L_distribution + theta_1 L_grad + theta_2 L_boundary + theta_i L_image

(``L_image``, optional: the field's rendered passes at pixels around the seam against
their Γ-blended targets, :mod:`cm_mitsuba.texture.targets`; the design card's image-space
supervision, as the geometry stage's normals) and returns the harmonised colours of the new samples; the preserved colours
are never touched. Channels: 3 (sRGB base colour) or more (e.g. 5 = sRGB +
roughness + metallic, the PBR case); all channels live in [0, 1].

Design choices (the paper leaves them open):

- **Residual field.** ``C_new(p) = C_init(p) + R(p)`` with ``R`` a
  :class:`~cm_mitsuba.fields.colorfield.GridField` (default) or
  :class:`~cm_mitsuba.fields.colorfield.HashGridField` that starts at 0. At the
  samples ``C_init`` is the given colour, so nothing is lost to fitting, and
  the frozen copy ``C_new^ori`` is ``C_init`` itself. Fitting the colours
  directly first would blur the detail that L_grad is meant to keep.
- **Numerical gradients.** Central differences at ``p +- h t`` along two
  tangents of the surface normal (or the 3 axes when no normals are given).
  ``C_init`` between samples is a Gaussian-weighted 8-nearest-neighbour
  average; its differences are computed once, since it is frozen.
- **Distribution loss.** KDE of the batch's new colours and of a batch of
  preserved colours, compared at the new colours (``q_i = r_i``); gradients
  flow through both, because through ``r_i`` alone the new colours only repel
  each other and never learn where the preserved colours are. Computed in
  CIELAB / 100 by default (``space="lab"``, Dr.Jit sRGB -> XYZ -> Lab), extra
  channels as they are.
- **Boundary weight.** ``w_i = max(0, 1 - d_i / delta)^2`` with ``d_i`` the
  distance to the nearest preserved sample: 1 at the seam, 0 from ``delta`` on.
  The paper prints ``(1 - delta/d)^2``, which is undefined at the seam and
  grows with distance. The sum is divided by the number of band samples, so
  ``theta_2`` does not depend on the sampling density.
- **Image term.** ``mean_j |C_init(x_j) + freedom_j R(x_j) - T_j|^2`` over a batch of
  target pixels (first hits ``x_j``, Γ-blended passes ``T_j``): the albedo pass of a mesh
  at a pixel is the colour at its first hit, so this is the render's loss, differentiated
  exactly, without a visibility term (the geometry is fixed here).

Defaults (:class:`TextureConfig`), tuned on the built-in striped case
(:func:`cm_mitsuba.texture.metrics.striped_fusion_case`): sigma = 0.1 in
Lab/100 (10 Delta-E), gamma = 2 x RMS of the initial gradients (so stripe edges
do not saturate the sigmoid), delta = 0.1 x box diagonal, h = mean sample
spacing, theta_1 = 80, theta_2 = 100, Adam lr 1e-2, batches 512 new / 512
preserved / 512 seam samples per step. Runs are reproducible per seed up to
float rounding: multi-threaded gradient accumulation sums in varying order.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import numpy as np
import drjit as dr
import mitsuba as mi
from scipy.spatial import cKDTree
from tqdm import tqdm

from ..config import TextureConfig
from ..errors import BadInput, ctrl_c_stops
from ..fields.colorfield import GridField, HashGridField


class TextureInputError(BadInput):
    """Inputs to texture harmonisation are malformed (shape, range, emptiness, finiteness)."""


# ----------------------------------------------------------------- colour space

# IEC 61966-2-1 sRGB -> XYZ matrix and the D65 white of CIELAB (xy 0.3127, 0.3290),
# the values colour-science uses, so Lab here and in texture_metrics agree.
SRGB_TO_XYZ = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
_WHITE_XYZ = np.array([0.3127 / 0.3290, 1.0, (1.0 - 0.3127 - 0.3290) / 0.3290])


def srgb_to_lab(r: mi.Float, g: mi.Float, b: mi.Float) -> list[mi.Float]:
    """CIELAB (D65, L in [0, 100]) of sRGB colours, differentiable in Dr.Jit.

    Inputs are clamped to [0, 1] first (a residual may briefly overshoot).
    """
    lin = []
    for c in (r, g, b):
        c = dr.clip(c, 0.0, 1.0)
        lin.append(dr.select(c <= 0.04045, c / 12.92, dr.power((c + 0.055) / 1.055, 2.4)))
    eps = (6.0 / 29.0) ** 3
    f = []
    for row, white in zip(SRGB_TO_XYZ, _WHITE_XYZ):
        t = (float(row[0]) * lin[0] + float(row[1]) * lin[1] + float(row[2]) * lin[2]) / float(white)
        # cbrt of max(t, eps): the unused branch must not produce an infinite derivative at 0.
        f.append(dr.select(t > eps, dr.cbrt(dr.maximum(t, eps)), t / (3 * (6.0 / 29.0) ** 2) + 4.0 / 29.0))
    return [116.0 * f[1] - 16.0, 500.0 * (f[0] - f[1]), 200.0 * (f[1] - f[2])]


def _to_loss_space(colors: list[mi.Float], space: str) -> list[mi.Float]:
    if space == "rgb":
        return colors
    return [v / 100.0 for v in srgb_to_lab(*colors[:3])] + colors[3:]


# ------------------------------------------------------------------------ losses

def kernel_sums(points: list[mi.Float], refs: list[mi.Float], weights: mi.Float,
                sigma: float) -> tuple[mi.Float, list[mi.Float]]:
    """For each point x: ``sum_j w_j K(x, r_j)`` and, per channel c, ``sum_j w_j K(x, r_j) (r_j - x)_c``,
    with ``K(x, r) = exp(-|x - r|^2 / 2 sigma^2)`` over all pairs (block sums: no atomics)."""
    nq, nr = dr.width(points[0]), dr.width(refs[0])
    idx = dr.arange(mi.UInt32, nq * nr)
    qi, rj = idx // nr, idx % nr
    d = [dr.gather(mi.Float, r, rj) - dr.gather(mi.Float, x, qi) for r, x in zip(refs, points)]
    w = dr.gather(mi.Float, weights, rj) * dr.exp((-0.5 / sigma ** 2) * sum(a * a for a in d))
    parts = [w] + [w * a for a in d]
    dr.eval(parts)     # one kernel for all the pairs' terms, then one block sum each
    sums = [dr.block_sum(a, nr) for a in parts]
    return sums[0], sums[1:]


def distribution_loss(new: list[mi.Float], preserved: list[mi.Float], sigma: float,
                      queries: str = "both") -> mi.Float:
    """mean_q |rho_new(q) - rho_pr(q)| over the new colours (paper), or new and preserved ones.

    ``queries="new"`` is the paper's literal form; ``"both"`` adds the preserved
    colours as query points (see the module docstring for why that is the default).
    Its gradient with respect to ``new`` (as queries and as rho_new's references) is
    computed in closed form by :func:`kernel_sums` and attached with ``dr.replace_grad``:
    automatic differentiation of the pairwise gathers scatters every pair's adjoint
    atomically into a few hundred colours, which took 60% longer (the same gradient to 4e-7).
    """
    n, p = [dr.detach(a) for a in new], [dr.detach(b) for b in preserved]
    q = n if queries == "new" else [dr.concat([a, b]) for a, b in zip(n, p)]
    nn, npr, nq = dr.width(n[0]), dr.width(p[0]), dr.width(q[0])
    rho_n, m_n = kernel_sums(q, n, dr.full(mi.Float, 1.0 / nn, nn), sigma)
    rho_p, m_p = kernel_sums(q, p, dr.full(mi.Float, 1.0 / npr, npr), sigma)
    diff = rho_n - rho_p
    value = dr.mean(dr.abs(diff))
    # d|diff_q|/nq = s_q d(diff_q), and d rho(q) / dq = sum_j w_j K (r_j - q) / sigma^2
    s, inv = dr.sign(diff) / nq, 1.0 / sigma ** 2
    first = dr.arange(mi.UInt32, nn)          # the new colours are the first nn queries
    as_query = [dr.gather(mi.Float, s * (a - b), first) for a, b in zip(m_n, m_p)]
    # as rho_new's references: d rho(q) / dr_j = w_j K (q - r_j) / sigma^2, summed over the queries
    _, as_ref = kernel_sums(n, q, s / nn, sigma)
    grads = [(a + b) * inv for a, b in zip(as_query, as_ref)]
    dr.eval(value, grads)
    return dr.replace_grad(value, sum(dr.sum(g * x) for g, x in zip(grads, new)))


def _sigmoid(x: mi.Float) -> mi.Float:
    return 1.0 / (1.0 + dr.exp(-x))


def gradient_loss(grad_new: list[mi.Float], grad_ori: list[mi.Float], gamma: float) -> mi.Float:
    """MSE(sigmoid(grad C_new / gamma), sigmoid(grad C_ori / gamma)) over all entries."""
    total = mi.Float(0.0)
    for gn, go in zip(grad_new, grad_ori):
        total += dr.mean(dr.square(_sigmoid(gn / gamma) - _sigmoid(go / gamma)))
    return total / len(grad_new)


def boundary_loss(colors: list[mi.Float], targets: list[mi.Float], weights: mi.Float) -> mi.Float:
    """mean_i w_i |C_new(p_i) - C_pr(p_i^pr)|^2 over the seam band."""
    d2 = mi.Float(0.0)
    for c, t in zip(colors, targets):
        d2 += dr.square(c - t)
    return dr.mean(weights * d2)


def boundary_weights(distances: np.ndarray, delta: float) -> np.ndarray:
    """w = max(0, 1 - d/delta)^2: 1 at the seam, 0 from ``delta`` on (see module docstring)."""
    return np.square(np.maximum(0.0, 1.0 - np.asarray(distances, np.float64) / delta))


# ------------------------------------------------------------------ setup helpers

def tangent_frames(normals: np.ndarray | None, count: int) -> np.ndarray:
    """(count, K, 3) finite-difference directions: 2 tangents per normal, or the 3 axes."""
    if normals is None:
        return np.broadcast_to(np.eye(3), (count, 3, 3)).copy()
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return np.stack([t1, np.cross(n, t1)], axis=1)


def smooth_interpolate(query: np.ndarray, points: np.ndarray, values: np.ndarray, bandwidth: float,
                       k: int = 8, tree: cKDTree | None = None) -> np.ndarray:
    """Gaussian-weighted k-nearest-neighbour average of ``values`` at ``query``."""
    tree = tree or cKDTree(points)
    k = min(k, len(points))
    d, i = tree.query(query, k=k)
    d, i = d.reshape(len(query), k), i.reshape(len(query), k)
    w = np.exp(-0.5 * np.square(d / bandwidth)) + 1e-12
    return np.einsum("qk,qkc->qc", w / w.sum(axis=1, keepdims=True), values[i])


def _check_array(name: str, a, columns: int | None) -> np.ndarray:
    try:
        arr = np.array(a, dtype=np.float64)  # copy: inputs are never modified
    except (TypeError, ValueError) as exc:
        raise TextureInputError(f"{name} must be a numeric array ({exc})") from None
    if arr.ndim != 2 or (columns is not None and arr.shape[1] != columns):
        want = f"(n, {columns})" if columns is not None else "(n, channels)"
        raise TextureInputError(f"{name} must have shape {want}, got {arr.shape}")
    if len(arr) == 0:
        raise TextureInputError(f"{name} is empty; the region needs at least one sample")
    if not np.all(np.isfinite(arr)):
        raise TextureInputError(f"{name} contains NaN or infinite values; drop or repair those samples")
    return arr


# ---------------------------------------------------------------------- driver

@dataclass
class HarmonizationResult:
    """Output of :func:`harmonize_texture`."""

    colors: np.ndarray              # (N, C) harmonised colours of the new samples, in [0, 1]
    preserved_colors: np.ndarray    # (M, C) the preserved colours, bit-identical to the input
    residual: GridField | HashGridField
    history: dict[str, list[float]]
    seconds: float
    config: TextureConfig
    interrupted: bool = False       # stopped by Ctrl-C before the last iteration
    _base: tuple = field(repr=False, default=())

    def evaluate(self, points: np.ndarray) -> np.ndarray:
        """Harmonised colour at arbitrary points near the new region (interpolated C_init + R)."""
        p = _check_array("points", points, 3)
        pts, cols, bw, tree = self._base
        base = smooth_interpolate(p, pts, cols, bw, tree=tree)
        return np.clip(base + self.residual.eval_numpy(p), 0.0, 1.0)

    def __repr__(self) -> str:
        return (f"HarmonizationResult(samples={len(self.colors)}, channels={self.colors.shape[1]}, "
                f"residual={self.residual!r}, seconds={self.seconds:.1f})")


def _check_image_targets(image, channels: int):
    """``harmonize_texture``'s ``image`` checked: (points, colors, freedom, targets), or None."""
    if image is None:
        return None
    try:
        points, colors, free, targets = image
    except (TypeError, ValueError):
        raise TextureInputError("image must be (points, colors, freedom, targets)") from None
    if len(np.asarray(points)) == 0:        # no view saw new surface: no image term
        return None
    points = _check_array("image points", points, 3)
    colors = _check_array("image colors", colors, channels)
    targets = _check_array("image targets", targets, channels)
    free = np.asarray(free, np.float64).reshape(-1)
    if not len(points) == len(colors) == len(free) == len(targets):
        raise TextureInputError(f"image arrays differ in length: {len(points)} points, {len(colors)} colours, "
                                f"{len(free)} freedom weights, {len(targets)} targets")
    if not (np.isfinite(free).all() and (free >= 0).all() and (free <= 1).all()):
        raise TextureInputError("image freedom must be weights in [0, 1]")
    return points, colors, free, targets


def _floats(a: np.ndarray) -> list[mi.Float]:
    return [mi.Float(np.ascontiguousarray(a[:, c], np.float32)) for c in range(a.shape[1])]


def _take(values: list[mi.Float], idx: mi.UInt32) -> list[mi.Float]:
    return [dr.gather(mi.Float, v, idx) for v in values]


def _indices(a: np.ndarray) -> mi.UInt32:
    return mi.UInt32(np.ascontiguousarray(a, np.uint32))


def _checked_inputs(new_points, new_colors, pr_points, pr_colors, new_normals, freedom, image, cfg: TextureConfig):
    """:func:`harmonize_texture`'s arrays, each checked (one :class:`TextureInputError` naming the
    problem): ``(p_new, c_new, p_pr, c_pr, freedom, normals or None, image arrays or None)``."""
    p_new = _check_array("new_points", new_points, 3)
    c_new = _check_array("new_colors", new_colors, None)
    p_pr = _check_array("pr_points", pr_points, 3)
    c_pr = _check_array("pr_colors", pr_colors, c_new.shape[1])
    if len(c_new) != len(p_new) or len(c_pr) != len(p_pr):
        raise TextureInputError(f"points and colours differ in length: new {len(p_new)} vs {len(c_new)}, "
                                f"preserved {len(p_pr)} vs {len(c_pr)}")
    if c_new.shape[1] < 3:
        raise TextureInputError(f"colours need >= 3 channels (sRGB first), got {c_new.shape[1]}")
    for name, c in (("new_colors", c_new), ("pr_colors", c_pr)):
        if c.min() < 0.0 or c.max() > 1.0:
            raise TextureInputError(f"{name} must lie in [0, 1] (got [{c.min():.3g}, {c.max():.3g}]); "
                                    "rescale 8-bit colours by 1/255")
    free = np.ones(len(p_new)) if freedom is None else np.asarray(freedom, np.float64).reshape(-1)
    if free.shape != (len(p_new),) or not (np.isfinite(free).all() and (free >= 0).all() and (free <= 1).all()):
        raise TextureInputError(f"freedom must be ({len(p_new)},) weights in [0, 1]")
    normals = None
    if new_normals is not None:
        normals = _check_array("new_normals", new_normals, 3)
        if len(normals) != len(p_new) or np.any(np.linalg.norm(normals, axis=1) < 1e-12):
            raise TextureInputError("new_normals must be (N, 3) with one non-zero normal per new sample")
    image_arrays = _check_image_targets(image, c_new.shape[1])
    if cfg.w_distribution == cfg.theta_grad == cfg.theta_boundary == 0 and image_arrays is None:
        raise TextureInputError("the only loss term enabled is L_image and no image targets were given; "
                                "pass image=... or enable another term")
    return p_new, c_new, p_pr, c_pr, free, normals, image_arrays


def _frozen_gradients(p_new: np.ndarray, c_new: np.ndarray, normals: np.ndarray | None, h: float, spacing: float,
                      tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """The tangent frames (N, K, 3) of the new samples and the central differences (N, K, C) of
    their initial colours C_new^ori along them, step ``h``: L_grad's frozen reference."""
    n, channels = c_new.shape
    frames = tangent_frames(normals, n)
    k_dirs = frames.shape[1]
    offs = (p_new[:, None, :] + h * frames).reshape(-1, 3)
    offs_m = (p_new[:, None, :] - h * frames).reshape(-1, 3)
    grad_ori = (smooth_interpolate(offs, p_new, c_new, spacing, tree=tree)
                - smooth_interpolate(offs_m, p_new, c_new, spacing, tree=tree)).reshape(n, k_dirs, channels) / (2 * h)
    return frames, grad_ori


def _seam_band(p_new: np.ndarray, c_new: np.ndarray, p_pr: np.ndarray, c_pr: np.ndarray, free: np.ndarray,
               delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """L_boundary's samples: the free new samples within ``delta`` of a fixed colour, their
    weights and the fixed colour they must meet, ``(indices, weights, targets)``.

    The boundary is where the colours become free: the preserved samples and the new samples
    that keep their colours (freedom 0: new surface on M_o keeps M_o's texture) are the fixed
    colours the free ones must meet. Measured from the preserved samples alone, the part's
    foot lay a band's width away, and it met M_o's surface 5-9 L* darker (albedo, in renders)."""
    fixed = free == 0
    anchor_p, anchor_c = np.vstack([p_pr, p_new[fixed]]), np.vstack([c_pr, c_new[fixed]])
    dist, nearest = cKDTree(anchor_p).query(p_new)
    band = np.flatnonzero((dist < delta) & ~fixed)
    return band, boundary_weights(dist[band], delta), anchor_c[nearest[band]]


class _Problem:
    """Everything one harmonisation step reads, on the device once: a step uploads only index
    arrays. (Kernels bake in the alignment of every input buffer, so fresh uploads per step
    would multiply kernel variants and recompilations.) Data-dependent constants enter the
    kernels as opaque values, not literals, so that a new edit reuses the compiled kernels."""

    def __init__(self, p_new, c_new, p_pr, c_pr, free, frames, grad_ori, band, band_w, band_target,
                 image_arrays, h: float, gamma: float, cfg: TextureConfig):
        self.n, self.n_pr, self.band = len(p_new), len(c_pr), band
        self.k_dirs = frames.shape[1]
        self.h, self.inv_2h, self.gamma = (dr.opaque(mi.Float, x) for x in (h, 1.0 / (2 * h), gamma))
        with dr.suspend_grad():
            self.pr_loss_space = _to_loss_space(_floats(c_pr), cfg.space)
            self.p, self.c = _floats(p_new), _floats(c_new)
            self.free = mi.Float(free.astype(np.float32))
            self.frames = [_floats(frames[:, k]) for k in range(self.k_dirs)]
            self.g0 = [_floats(grad_ori[:, k]) for k in range(self.k_dirs)]
            self.band_c, self.band_w = _floats(band_target), mi.Float(band_w.astype(np.float32))
            dr.eval(self.pr_loss_space, self.p, self.c, self.free, self.frames, self.g0, self.band_c, self.band_w)
            self.image = None
            if cfg.theta_image > 0 and image_arrays is not None:
                self.image = [_floats(a) if a.ndim == 2 else mi.Float(a.astype(np.float32)) for a in image_arrays]
                self.n_image = len(image_arrays[0])
                dr.eval(self.image)

    def colors(self, residual, idx: mi.UInt32) -> list[mi.Float]:
        """C_init + freedom x R at the samples ``idx``."""
        w = dr.gather(mi.Float, self.free, idx)
        return [c + w * r for c, r in zip(_take(self.c, idx), residual.eval(*_take(self.p, idx)))]


def _distribution_term(problem: _Problem, colors, rng, cfg: TextureConfig) -> mi.Float:
    pidx = _indices(rng.choice(problem.n_pr, min(cfg.pr_batch, problem.n_pr), replace=False))
    return distribution_loss(_to_loss_space(colors, cfg.space), _take(problem.pr_loss_space, pidx),
                             cfg.sigma, cfg.kde_queries)


def _gradient_term(problem: _Problem, residual, idx: mi.UInt32, p: list[mi.Float], w: mi.Float) -> mi.Float:
    """L_grad: central differences of C_init + freedom x R along the tangents against the frozen
    ones, at the batch's points ``p`` with freedom ``w``."""
    g_new, g_ori = [], []
    for k in range(problem.k_dirs):
        t = _take(problem.frames[k], idx)
        plus = residual.eval(*[a + problem.h * d for a, d in zip(p, t)])
        minus = residual.eval(*[a - problem.h * d for a, d in zip(p, t)])
        g0 = _take(problem.g0[k], idx)
        g_ori += g0
        g_new += [g + w * (rp - rm) * problem.inv_2h for g, rp, rm in zip(g0, plus, minus)]
    return gradient_loss(g_new, g_ori, problem.gamma)


def _boundary_term(problem: _Problem, residual, rng, cfg: TextureConfig) -> mi.Float:
    band = problem.band
    bidx = rng.choice(len(band), min(cfg.boundary_batch, len(band)), replace=False)
    sel, bsel = _indices(band[bidx]), _indices(bidx)
    return boundary_loss(problem.colors(residual, sel), _take(problem.band_c, bsel),
                         dr.gather(mi.Float, problem.band_w, bsel))


def _image_term(problem: _Problem, residual, rng, cfg: TextureConfig) -> mi.Float:
    """L_image: the colour field's albedo (and PBR) passes at the target pixels, i.e. the field at their hits."""
    iidx = _indices(rng.choice(problem.n_image, min(cfg.image_batch, problem.n_image), replace=False))
    i_p, i_c, i_t = (_take(a, iidx) for a in (problem.image[0], problem.image[1], problem.image[3]))
    i_w = dr.gather(mi.Float, problem.image[2], iidx)
    shown = [c + i_w * r for c, r in zip(i_c, residual.eval(*i_p))]
    return boundary_loss(shown, i_t, mi.Float(1.0))


def _loss_terms(problem: _Problem, residual, rng, cfg: TextureConfig) -> dict[str, mi.Float]:
    """One step's enabled loss terms on fresh batches (drawn in a fixed order: runs repeat per seed)."""
    n, b = problem.n, min(cfg.batch, problem.n)
    idx = _indices(rng.choice(n, b, replace=False) if b < n else np.arange(n))
    p = _take(problem.p, idx)
    w = dr.gather(mi.Float, problem.free, idx)
    # One field evaluation per point group: slicing a joint drjit.nn output with
    # gathers breaks its backward pass in Dr.Jit 1.5 ("dirty variable").
    colors = [c + w * r for c, r in zip(_take(problem.c, idx), residual.eval(*p))]
    terms = {}
    if cfg.w_distribution > 0:
        terms["distribution"] = _distribution_term(problem, colors, rng, cfg)
    if cfg.theta_grad > 0:
        terms["grad"] = _gradient_term(problem, residual, idx, p, w)
    if cfg.theta_boundary > 0 and len(problem.band) > 0:
        terms["boundary"] = _boundary_term(problem, residual, rng, cfg)
    if problem.image is not None:
        terms["image"] = _image_term(problem, residual, rng, cfg)
    return terms


def _optimise(problem: _Problem, residual, cfg: TextureConfig) -> tuple[dict[str, list[float]], bool]:
    """Adam on the residual field's parameters; the loss history and whether Ctrl-C stopped it
    (the field keeps what it learnt so far; the caller reports it)."""
    opt = dr.opt.Adam(lr=cfg.lr)
    residual.register(opt)
    rng = np.random.default_rng(cfg.seed)
    weights = {"distribution": cfg.w_distribution, "grad": cfg.theta_grad, "boundary": cfg.theta_boundary,
               "image": cfg.theta_image}
    history: dict[str, list[float]] = {"iteration": [], "total": [], **{key: [] for key in weights}}
    # a bar on a terminal only (disable=None: quiet when stderr is a log)
    bar = tqdm(range(cfg.iterations), disable=None if cfg.progress else True, desc="texture", leave=False)
    interrupted = False
    try:
        with ctrl_c_stops() as stop:
            for it in bar:
                if stop:
                    interrupted = True
                    break
                terms = _loss_terms(problem, residual, rng, cfg)
                total = sum(weights[k] * v for k, v in terms.items())
                dr.backward(total)
                opt.step()
                residual.pull(opt)
                if it % cfg.log_every == 0 or it == cfg.iterations - 1:
                    history["iteration"].append(it)
                    history["total"].append(float(total[0]))
                    for key in weights:
                        history[key].append(float(terms[key][0]) if key in terms else 0.0)
                    bar.set_postfix(loss=f"{history['total'][-1]:.4g}")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    return history, interrupted


def harmonize_texture(new_points, new_colors, pr_points, pr_colors, new_normals=None,
                      config: TextureConfig | None = None, freedom=None, image=None,
                      **overrides) -> HarmonizationResult:
    """Harmonise the colours of a new region against a preserved region.

    ============ ==============================================================
    new_points   (N, 3) samples on M_t^new.
    new_colors   (N, C) their initial colours in [0, 1] (C >= 3, sRGB first).
    pr_points    (M, 3) samples on M_t^pr.
    pr_colors    (M, C) their colours (fixed).
    new_normals  optional (N, 3) surface normals (tangent finite differences).
    config       :class:`TextureConfig`; keyword ``overrides`` replace fields.
    freedom      optional (N,) weights in [0, 1] of the residual per sample: a new
                 sample's colour is C_init + freedom x R. 0 keeps a sample's initial
                 colour (new surface that still lies on M_o keeps M_o's texture);
                 default 1 everywhere.
    image        optional ``(points, colors, freedom, targets)``: (P, 3) pixels' first
                 hits on new surface, their initial colours and freedom as above,
                 and the Γ-blended target passes there (P, C) (L_image;
                 :func:`cm_mitsuba.texture.targets.albedo_targets`).
    ============ ==============================================================
    """
    cfg = config or TextureConfig()
    if overrides:
        unknown = set(overrides) - {f.name for f in fields(TextureConfig)}
        if unknown:
            raise TextureInputError(f"unknown setting(s) {sorted(unknown)}; see TextureConfig")
        cfg = TextureConfig(**{**cfg.__dict__, **overrides})
    p_new, c_new, p_pr, c_pr, free, normals, image_arrays = _checked_inputs(
        new_points, new_colors, pr_points, pr_colors, new_normals, freedom, image, cfg)
    pr_out = np.array(pr_colors, copy=True)
    start = time.perf_counter()

    # the region's scales: sample spacing (the finite-difference step), seam band, residual box
    lo, hi = p_new.min(axis=0), p_new.max(axis=0)
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    tree_new = cKDTree(p_new)
    spacing = float(np.mean(tree_new.query(p_new, k=2)[0][:, 1])) if len(p_new) > 1 else diag * 1e-2
    h = cfg.h_rel * max(spacing, 1e-6 * diag)
    pad = 0.05 * diag + 2 * h
    frames, grad_ori = _frozen_gradients(p_new, c_new, normals, h, spacing, tree_new)
    rms = float(np.sqrt(np.mean(np.square(grad_ori))))
    gamma = cfg.gamma_scale * (rms if rms > 0 else 1.0 / diag)
    band = _seam_band(p_new, c_new, p_pr, c_pr, free, cfg.delta_rel * diag)

    channels = c_new.shape[1]
    residual = (GridField(lo - pad, hi + pad, channels) if cfg.field == "grid"
                else HashGridField(lo - pad, hi + pad, channels, seed=cfg.seed))
    problem = _Problem(p_new, c_new, p_pr, c_pr, free, frames, grad_ori, *band, image_arrays, h, gamma, cfg)
    history, interrupted = _optimise(problem, residual, cfg)

    out = np.clip(c_new + free[:, None] * residual.eval_numpy(p_new), 0.0, 1.0)  # float64, like the inputs
    return HarmonizationResult(colors=out, preserved_colors=pr_out, residual=residual, history=history,
                               seconds=time.perf_counter() - start, config=cfg, interrupted=interrupted,
                               _base=(p_new, c_new, spacing, tree_new))
